"""The profiler's report: measured stage and tick times, counted work, projections, verdicts.

It observes the same `runtime.loop.Loop` that `run` drives (no second implementation):
a `Collector` (runtime.stats.TickStats, fixed memory) aggregates each TickRecord after the
warm-up ticks, `build_report` turns it plus the bundle's graph counts into one JSON-able
dict, `markdown` renders it. Percentiles are over the samples the rings hold: every tick
of any run the CLI allows (PLANNING_WINDOW), the last SPAN_WINDOW calls of each span.
No torch.
"""
from __future__ import annotations

import platform
from dataclasses import asdict

import numpy as np

from edge.contract import ReasonPhase, Span, stage_specs
from runtime.flops import GraphCost, count_graph
from runtime.profiles import Profile, host_fingerprint, host_matches
from runtime.stages import STEP_T
from runtime.stats import SPAN_WINDOW, TickStats, summarize
from runtime.verdict import Target, achieved, check, overall, project

REPORT_SCHEMA = "dsdrive-edge-profile-report"
REPORT_VERSION = 1
PS = (50, 90, 99, 99.9)

# Loop span name -> bundle stage whose graph did the work (per call).
SPAN_STAGE = {Span.ENCODE: "encoder", Span.BACKBONE: "backbone", Span.PLAN: "plan_heads",
              Span.reason(ReasonPhase.DECODE): "reason"}
HOST_SPANS = (Span.PREPROCESS, Span.reason(ReasonPhase.PREFILL))   # rows without a graph count


class Collector(TickStats):
    """Loop observer: TickStats with per-span rings, after the first `warmup_ticks` ticks."""

    def __init__(self, warmup_ticks: int = 0):
        super().__init__(warmup_ticks=warmup_ticks, span_window=SPAN_WINDOW)


# Tokens per call at which the cached stages are counted: the per-tick work is one
# 4-token frame step of the backbone and one decode token of the reasoning head.
COUNTED_T = STEP_T


def stage_shapes(cfg) -> dict[str, dict[str, tuple]]:
    """Concrete input shapes at which each stage's graph is counted, from the stage I/O
    table (symbol "T" set by COUNTED_T); fixed-shape stages need none."""
    out = {}
    for name, spec in stage_specs(cfg).items():
        t = COUNTED_T.get(name)
        out[name] = {} if t is None else {
            x.name: tuple(t if d == "T" else d for d in x.shape) for x in spec.inputs}
    return out


def count_stages(bundle) -> dict[str, GraphCost]:
    shapes = stage_shapes(bundle.config)
    return {name: count_graph(str(bundle.stages[name].path), shapes[name]) for name in shapes}


def build_report(profile: Profile, bundle, collector: Collector,
                 costs: dict[str, GraphCost], start_report=None,
                 backends: dict[str, str] | None = None,
                 openvino_precision: dict[str, str] | None = None) -> dict:
    """Everything the profile command prints and writes, with verdicts per target.
    backends: the backend each stage ran on (BundleStages.backends; default: the
    manifest's); openvino_precision: the precision each OpenVINO stage computes at
    (BundleStages.openvino_precision)."""
    host_is_device = host_matches(profile)
    stages = stage_rows(collector, costs, profile)
    tick = summarize(collector.planning_ms.values(), PS)
    answer_s = collector.answer_ticks.values() * profile.tick_period_ms / 1e3   # spanned x period
    memory = _memory(collector, profile, start_report)
    if host_is_device:
        projection = None
        plan_p99, answer_latency = tick["p99"], float(answer_s.max()) if answer_s.size else None
    else:
        projection = _project_tick(stages, profile, bundle.config.reasoning.max_new_tokens)
        plan_p99, answer_latency = projection["planning_ms"], projection["answer_s"]
    verdicts = check(_targets(profile, host_is_device, plan_p99, memory["peak_rss_mb"],
                              answer_latency))
    return {
        "schema": REPORT_SCHEMA, "version": REPORT_VERSION,
        "profile": profile.name, "device": profile.device.name,
        "host": {"matches_profile": host_is_device, "machine": platform.machine(),
                 "processor": platform.processor() or platform.machine(),
                 "fingerprint": asdict(host_fingerprint())},
        "bundle": {"dir": str(bundle.root), "preset": bundle.config.name,
                   "precisions": {n: s.precision for n, s in bundle.stages.items()},
                   "target": bundle.target,
                   "backends": dict(backends or {n: s.backend for n, s in bundle.stages.items()}),
                   "openvino_precision": dict(openvino_precision or {}),
                   "weight_bytes": bundle.weight_bytes},
        "ticks": {"measured": collector.ticks, "warmup_excluded": collector.warmup_ticks,
                  "deadline_misses_on_host": collector.misses, "faults": collector.faults,
                  "tick_hz": profile.loop.tick_hz},
        "tick_ms_on_host": tick,
        "stages": stages,
        "reasoning": _reasoning(collector, answer_s),
        "memory": memory,
        "projection": projection,
        "targets": [v.to_dict() for v in verdicts],
        "overall": overall(verdicts),
        "passed": all(v.passed for v in verdicts),
    }


def stage_rows(collector: Collector, costs: dict[str, GraphCost], profile: Profile) -> dict:
    """Per bundle stage: calls, ms percentiles, counted work, achieved rate on this host
    and the roofline projection on the device; then the host-only spans that ran."""
    spans = collector.spans()
    stages = {}
    for span, stage in SPAN_STAGE.items():
        ring = spans.get(span)
        times = ring.values() if ring is not None else np.zeros(0)
        row = {"calls": ring.seen if ring is not None else 0, "ms": summarize(times, PS)}
        cost = costs.get(stage)
        if cost is not None:
            row.update(flops=cost.flops, bytes_moved=cost.bytes_moved,
                       weight_bytes=cost.weight_bytes)
            if times.size:
                row["achieved_on_host"] = achieved(cost, float(np.median(times)),
                                                   profile.device, profile.projection)
            proj = project(cost, profile.device, profile.projection)   # the graph's own precision split
            row["projected_ms"] = {"ms": proj.ms, "compute_ms": proj.compute_ms,
                                   "memory_ms": proj.memory_ms, "bound": proj.bound}
        stages[stage] = row
    for span in HOST_SPANS:
        if span in spans:
            stages[span] = {"calls": spans[span].seen, "ms": summarize(spans[span].values(), PS)}
    return stages


def _memory(collector: Collector, profile: Profile, start_report) -> dict:
    """Peak and growth (last - first) of the measured ticks' resident set, MB."""
    growth = collector.rss_last_mb - collector.rss_first_mb if collector.ticks > 1 else 0.0
    memory = {"peak_rss_mb": collector.rss_peak_mb, "growth_mb": growth,
              "budget_mb": profile.loop.memory_budget_mb}
    if start_report is not None:
        memory["after_warmup_mb"] = start_report.rss_after_mb
        memory["need"] = start_report.need.describe()
    return memory


def _reasoning(collector: Collector, answer_s: np.ndarray) -> dict:
    compute_s = collector.answer_compute_ms / 1e3
    return {"answers": collector.answers, "tokens": collector.tokens,
            "tokens_per_s": collector.tokens / compute_s if compute_s > 0 else None,
            "answer_latency_s": summarize(answer_s, PS)}


def _targets(profile: Profile, host_is_device: bool, plan_p99, peak_rss_mb,
             answer_latency) -> list[Target]:
    ls, kind = profile.loop, "verified" if host_is_device else "projected"
    return [
        Target("planning p99", plan_p99, ls.planning_deadline_ms_p99, "ms", kind),
        Target("peak resident memory", peak_rss_mb, ls.memory_budget_mb, "MB", "verified"),
        Target("reasoning answer latency", answer_latency, ls.reasoning_answer_s, "s", kind),
    ]


def _project_tick(stages: dict, profile: Profile, max_new_tokens: int) -> dict:
    """Device figures from the counted work: one planning tick = preprocess (host p99,
    the device CPU is not modelled) + encoder + backbone frame step + plan heads; an
    answer = prefill + max_new_tokens decode steps spread over the slack of each tick."""
    pre = stages.get(Span.PREPROCESS, {}).get("ms", {}).get("p99") or 0.0
    parts = {s: stages[s]["projected_ms"]["ms"] for s in ("encoder", "backbone", "plan_heads")
             if "projected_ms" in stages.get(s, {})}
    planning = pre + sum(parts.values())
    decode = stages.get("reason", {}).get("projected_ms", {}).get("ms")
    period = profile.tick_period_ms
    answer_s = None
    if decode is not None and planning < period:
        slack = 1.0 - planning / period
        answer_s = (max_new_tokens + 1) * decode / slack / 1e3
    return {"planning_ms": planning, "parts_ms": parts, "preprocess_ms_host": pre,
            "decode_ms": decode, "answer_s": answer_s,
            "note": "roofline projection from counted graph work and the profile's peaks "
                    "and efficiency factors; not a measurement"}


def _fmt(x, nd=1) -> str:
    return "-" if x is None else f"{x:.{nd}f}"


def markdown(report: dict) -> str:
    """The summary printed on stdout."""
    r, out = report, []
    host = "this host is the profile's device" if r["host"]["matches_profile"] else \
        "this host is NOT the profile's device: times below are this host's; device times are projected"
    out.append(f"# dsdrive-edge profile: {r['profile']} ({r['device']})\n")
    out.append(f"bundle {r['bundle']['dir']} ({r['bundle']['preset']}: "
               + ", ".join(f"{k} {v} on {r['bundle']['backends'][k]}"
                           + (f" at {r['bundle']['openvino_precision'][k]}"
                              if k in r["bundle"].get("openvino_precision", {}) else "")
                           for k, v in r["bundle"]["precisions"].items()) + ")  ")
    out.append(f"{host}; {r['ticks']['measured']} ticks measured after "
               f"{r['ticks']['warmup_excluded']} warm-up ticks\n")
    out.append("## Stage times on this host (ms per call)\n")
    out.append("| stage | calls | p50 | p90 | p99 | p99.9 | max | GFLOP | GB moved | "
               "achieved GFLOP/s | projected ms on device | bound |")
    out.append("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | --- |")
    for name, s in r["stages"].items():
        m = s["ms"]
        ach = s.get("achieved_on_host", {}).get("flops_per_s")
        pj = s.get("projected_ms", {})
        out.append(f"| {name} | {s['calls']} | {_fmt(m.get('p50'))} | {_fmt(m.get('p90'))} | "
                   f"{_fmt(m.get('p99'))} | {_fmt(m.get('p99.9'))} | {_fmt(m.get('max'))} | "
                   f"{_fmt(s['flops'] / 1e9 if 'flops' in s else None, 2)} | "
                   f"{_fmt(s['bytes_moved'] / 1e9 if 'bytes_moved' in s else None, 3)} | "
                   f"{_fmt(ach / 1e9 if ach else None)} | {_fmt(pj.get('ms'), 2)} | "
                   f"{pj.get('bound', '-')} |")
    t = r["tick_ms_on_host"]
    out.append(f"\nplanning tick on this host (slot to control): p50 {_fmt(t['p50'])}  "
               f"p90 {_fmt(t['p90'])}  p99 {_fmt(t['p99'])}  p99.9 {_fmt(t['p99.9'])}  "
               f"max {_fmt(t['max'])} ms; deadline misses {r['ticks']['deadline_misses_on_host']}; "
               f"ticks that did not plan (a late or bad frame, a stage fault: held or safe "
               f"stop) {r['ticks']['faults']} of {r['ticks']['measured']}")
    rs = r["reasoning"]
    out.append(f"reasoning on this host: {rs['answers']} answers, {rs['tokens']} tokens, "
               f"{_fmt(rs['tokens_per_s'])} tokens/s, answer latency p50 "
               f"{_fmt(rs['answer_latency_s'].get('p50'), 2)} s")
    m = r["memory"]
    out.append(f"memory: peak resident {_fmt(m['peak_rss_mb'], 0)} MB, growth "
               f"{_fmt(m['growth_mb'], 2)} MB over the run, budget {m['budget_mb']:.0f} MB")
    if r["projection"]:
        p = r["projection"]
        out.append(f"\nprojected on {r['device']}: planning tick {_fmt(p['planning_ms'], 2)} ms "
                   f"(preprocess on this host {_fmt(p['preprocess_ms_host'], 1)} ms + "
                   + " + ".join(f"{k} {v:.2f}" for k, v in p["parts_ms"].items())
                   + f"), decode token {_fmt(p['decode_ms'], 2)} ms, full answer "
                   f"{_fmt(p['answer_s'], 2)} s. {p['note']}.")
    out.append("\n## Targets\n")
    out.append("| target | figure | limit | margin | verdict |")
    out.append("| --- | ---: | ---: | ---: | --- |")
    for v in r["targets"]:
        mp = v.get("margin_pct")
        out.append(f"| {v['name']} | {_fmt(v['measured'], 2)} {v['unit']} | {v['limit']:g} "
                   f"{v['unit']} | {_fmt(v['margin'], 2)} {v['unit']}"
                   f"{'' if mp is None else f' ({mp:+.0f}%)'} | {v['label']} |")
    out.append(f"\n**{r['overall']}**")
    return "\n".join(out)


def write_plots(report: dict, collector: Collector, prefix: str) -> list[str]:
    """Latency histogram and timeline as PNG when matplotlib is installed; [] otherwise."""
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return []
    lat = collector.planning_ms.values()          # ms, the measured ticks (the ring's window)
    if lat.size == 0:
        return []

    def save(fig, suffix: str) -> str:
        fig.tight_layout()
        fig.savefig(prefix + suffix)
        plt.close(fig)
        return prefix + suffix

    fig, ax = plt.subplots(figsize=(7, 4))
    ax.hist(lat, bins=min(60, max(10, lat.size // 5)))
    ax.set(xlabel="planning latency, ms (slot to control)", ylabel="ticks",
           title=f"{report['profile']}: planning latency on this host")
    paths = [save(fig, ".hist.png")]
    fig, ax = plt.subplots(figsize=(9, 3.5))
    ax.plot(lat, lw=0.8)
    ax.axhline(report["targets"][0]["limit"], color="r", lw=0.8, ls="--", label="deadline p99")
    ax.set(xlabel="tick", ylabel="ms")
    ax.legend()
    return paths + [save(fig, ".timeline.png")]
