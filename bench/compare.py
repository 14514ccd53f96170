"""Side by side (issue 6): the naive deployment vs our bundles, and against this host's limits.

One invocation, the same frames (SyntheticSource(seed=0, tick_hz=10)) for every variant:

1. reference: edge.model.dsdrive.ReferenceAgent (PyTorch fp32, the whole sequence
   recomputed every step) on --threads threads, and the same under bf16 autocast (the
   peer), each timed per step around --frames frames of history. P(end) resets are off
   (HistoryConfig end_threshold 1.1), so every variant keeps the same history length.
2. ours at fp32 / int8 / int4 / default through the real runtime.loop.Loop (built by
   runtime.loop.build_loop: BundleStages, frame feed thread, reasoning on, a Collector
   observer) at a relaxed tick rate (period 1.5 x the measured planning cost + 0.3 s;
   the ticks before the window run back to back) so no measured tick is skipped or
   late: planning p50/p99 over the ticks around --frames, peak RSS (each variant in a
   fresh subprocess), bundle size, speed-up over (1).
3. backbone alone (one 4-token frame step, one reasoning decode token) as tokens/s and GB/s
   of weights read (runtime.flops.count_graph), next to a numpy memory-bandwidth probe;
   the encoder's GFLOP/s next to an onnxruntime GEMM probe at the encoder's precision.

Bundles come from quantize.pipeline.build_bundle (bench/compare_bundles.py) in
bench/out/bundles/, reused when their manifest matches. Results: bench/out/compare-<preset>
.json and .md. A step that fails records its error and the run goes on; --reuse keeps the
steps an earlier run of the same preset finished.

    python bench/compare.py --preset smol
    python bench/compare.py --preset llama-1b --mixes int4 --reuse
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
import traceback
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))
OUT = ROOT / "bench" / "out"

PAPER_ROWS = [   # the paper's efficiency table, desktop GPU
    ("LMDrive (LLaVA-7B), paper, GPU", 0.06, 14263),
    ("LMDrive (LLaMA-1B), paper, GPU", 0.05, 6682),
    ("DSDrive (LLaMA-1B), paper, GPU", 0.05, 8082),
]
SOURCE = dict(seed=0, tick_hz=10.0)


def peak_rss_mb() -> float:
    """This process's resident high-water mark (VmHWM), MB. Not getrusage's ru_maxrss: that
    one survives fork + exec, so a worker would report its parent's peak."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def pct(xs, q) -> float | None:
    return float(np.percentile(np.asarray(xs, np.float64), q)) if len(xs) else None


# ----------------------------------------------------------------------------- host + probes

def host_info() -> dict:
    lscpu = subprocess.run(["lscpu"], capture_output=True, text=True).stdout
    kv = dict(line.split(":", 1) for line in lscpu.splitlines() if ":" in line)
    kv = {k.strip(): v.strip() for k, v in kv.items()}
    flags = kv.get("Flags", "").split()
    return {"model_name": kv.get("Model name"), "cpus": os.cpu_count(),
            "threads_per_core": kv.get("Thread(s) per core"),
            "isa": [f for f in ("avx2", "avx512f", "avx512_vnni", "avx512_fp16", "amx_int8",
                                "amx_bf16") if f in flags],
            "mem_total_gb": os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 1e9,
            "machine": platform.machine(), "python": platform.python_version()}


def loadavg() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def probe_bandwidth(threads: int, mb: int = 512, reps: int = 7) -> dict:
    """GB/s (1e9 B/s) of a large fp32 read (sum) and copy (read + write counted), split
    over `threads` numpy threads (ufunc loops release the GIL); median of `reps`."""
    from concurrent.futures import ThreadPoolExecutor
    n = mb * 2**20 // 4
    a, b = np.ones(n, np.float32), np.empty(n, np.float32)
    sl = [slice(i * n // threads, (i + 1) * n // threads) for i in range(threads)]
    pool = ThreadPoolExecutor(threads)

    def timed(fn) -> float:          # s, median after one warm-up call
        return _median_call(fn, reps) / 1e3

    read_s = timed(lambda: list(pool.map(lambda s: a[s].sum(), sl)))
    copy_s = timed(lambda: list(pool.map(lambda s: np.copyto(b[s], a[s]), sl)))
    read1_s = timed(lambda: a.sum())
    pool.shutdown()
    return {"array_mb": mb, "threads": threads, "read_gbs": a.nbytes / read_s / 1e9,
            "copy_gbs": 2 * a.nbytes / copy_s / 1e9, "read_1thread_gbs": a.nbytes / read1_s / 1e9}


def _gemm_model(op: str, m: int, k: int, n: int):
    from onnx import TensorProto, helper, numpy_helper
    rng = np.random.default_rng(0)
    if op == "MatMul":
        a = helper.make_tensor_value_info("a", TensorProto.FLOAT, [m, k])
        w = numpy_helper.from_array(rng.standard_normal((k, n)).astype(np.float32), "w")
        y = helper.make_tensor_value_info("y", TensorProto.FLOAT, [m, n])
        node = helper.make_node("MatMul", ["a", "w"], ["y"])
    else:   # u8 activations x s8 weights, the form MLAS runs on VNNI / AMX
        a = helper.make_tensor_value_info("a", TensorProto.UINT8, [m, k])
        w = numpy_helper.from_array(rng.integers(-127, 127, (k, n), dtype=np.int8), "w")
        y = helper.make_tensor_value_info("y", TensorProto.INT32, [m, n])
        node = helper.make_node("MatMulInteger", ["a", "w"], ["y"])
    g = helper.make_graph([node], "probe", [a], [y], [w])
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    m.ir_version = 8          # what every onnxruntime of the last years loads
    return m


def probe_gemm(threads: int, size: int = 1024, reps: int = 9) -> dict:
    """Achieved GFLOP/s (2*M*N*K / median s) of onnxruntime fp32 MatMul and int8
    MatMulInteger at size^3, `threads` intra-op threads; numpy fp32 matmul beside."""
    import onnxruntime as ort
    out = {"size": size, "threads": threads}
    flops = 2.0 * size ** 3
    for op, key, dt in (("MatMul", "ort_fp32_gflops", np.float32),
                        ("MatMulInteger", "ort_int8_gops", np.uint8)):
        so = ort.SessionOptions()
        so.intra_op_num_threads, so.inter_op_num_threads = threads, 1
        so.log_severity_level = 3
        s = ort.InferenceSession(_gemm_model(op, size, size, size).SerializeToString(), so,
                                 providers=["CPUExecutionProvider"])
        x = (np.random.default_rng(1).random((size, size)) * (255 if dt == np.uint8 else 1)).astype(dt)
        s.run(None, {"a": x})
        ts = []
        for _ in range(reps):
            t = time.perf_counter()
            s.run(None, {"a": x})
            ts.append(time.perf_counter() - t)
        out[key] = flops / statistics.median(ts) / 1e9
    a = np.random.default_rng(2).standard_normal((size, size)).astype(np.float32)
    a @ a
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        a @ a
        ts.append(time.perf_counter() - t)
    out["numpy_fp32_gflops"] = flops / statistics.median(ts) / 1e9
    return out


# ----------------------------------------------------------------------------- workers

def reference_worker(preset: str, frames: int, window: int, threads: int,
                     bf16: bool = False) -> dict:
    """(1): ReferenceAgent steps 1..frames+window//2; median/p99 of the `window` steps
    centred on `frames`. Runs in its own process (peak RSS is this process's). bf16: each
    step under torch.autocast("cpu", bfloat16), the low-effort peer (slow where the CPU
    has no bf16 arithmetic, as AVX2 hosts do: that is the peer such a host gets)."""
    import contextlib
    import dataclasses

    import torch

    from edge.config import get_preset
    from edge.model.build import build_model
    from edge.model.dsdrive import ReferenceAgent
    from world.source import SyntheticSource
    from quantize.pipeline import load_tokenizer
    torch.set_num_threads(threads)
    cfg = get_preset(preset)
    t0 = time.perf_counter()
    model, prov = build_model(cfg)
    build_s = time.perf_counter() - t0
    tok = load_tokenizer(None, cfg)
    history = dataclasses.replace(cfg.history, end_threshold=1.1)   # no resets: same history
    agent = ReferenceAgent(model, tok, history=history)
    src = iter(SyntheticSource(**SOURCE))
    lo, hi = frames - window // 2, frames + (window - 1) // 2
    times, seq = {}, {}
    for i in range(1, hi + 1):
        frame = next(src)
        t = time.perf_counter()
        with (torch.autocast("cpu", dtype=torch.bfloat16) if bf16 else contextlib.nullcontext()):
            r = agent.step(frame)
        times[i] = (time.perf_counter() - t) * 1e3
        seq[i] = r.sequence_length
        if i % 10 == 0 or i >= lo:
            print(f"    reference step {i}: {times[i]:.0f} ms (sequence {r.sequence_length})",
                  file=sys.stderr, flush=True)
    w = [times[i] for i in range(lo, hi + 1)]
    return {"threads": threads, "steps_timed": [lo, hi], "step_ms_median": statistics.median(w),
            "step_ms_p99": pct(w, 99), "step_ms": w, "sequence_tokens_at_frames": seq.get(frames),
            "first_step_ms": times[1], "peak_rss_mb": peak_rss_mb(), "model_build_s": build_s,
            "weights": prov, "autocast": "bf16" if bf16 else None}


def _relaxed_profile(threads: int, tick_hz: float, tmp: Path) -> Path:
    """profiles/cpu-2core.toml with this host's threads and a tick rate nothing misses."""
    import re
    text = (ROOT / "profiles" / "cpu-2core.toml").read_text()
    for key, value in (("tick_hz", round(tick_hz, 4)), ("planning_deadline_ms_p99", round(1000.0 / tick_hz, 3)),
                       ("memory_budget_mb", 20000), ("reasoning_every_ticks", 10),
                       ("reasoning_answer_s", 3600), ("intra_op_threads", threads)):
        text, n = re.subn(rf"(?m)^{key}\s*=\s*[^#\n]*", f"{key} = {value}  ", text)
        assert n == 1, key
    path = tmp / "bench-relaxed.toml"
    path.write_text(text)
    return path


def _median_call(fn, reps: int) -> float:
    fn()
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts) * 1e3


def ours_worker(bundle_dir: str, frames: int, window: int, threads: int, reps: int) -> dict:
    """(2)+(3) for one bundle, in its own process: the real Loop (runtime.prepare: profile,
    verified bundle, sessions, golden check), then the backbone/reason steps alone."""
    import dataclasses

    from world.source import SyntheticSource
    from runtime.kvcache import KVCache
    from runtime.loop import LoopOptions, build_loop
    from runtime.profiler import Collector
    from world.source import open_source
    from runtime.prepare import prepare
    from edge.contract import stage_specs
    tmp = Path(tempfile.mkdtemp(prefix="dsdrive-compare-"))
    t0 = time.perf_counter()
    p = prepare(str(_relaxed_profile(threads, 1.0, tmp)), bundle_dir, "synthetic:0",
                open_source)
    load_s = time.perf_counter() - t0
    cfg, stages = p.bundle.config, p.stages
    d = cfg.backbone.dim
    specs = stage_specs(cfg)
    # Planning cost estimate -> a tick period with room for it and a reasoning step.
    enc_in = {t.name: np.zeros(t.shape, t.dtype) for t in specs["encoder"].inputs}
    cache = KVCache(specs["backbone"].inputs[2].shape)
    est_ms = (_median_call(lambda: stages.encode(enc_in), 2)
              + _median_call(lambda: stages.backbone(np.zeros((4, d), np.float32), 60, cache), 2))
    period_s = 1.5 * est_ms / 1e3 + 0.3
    profile = dataclasses.replace(p.profile, loop=dataclasses.replace(
        p.profile.loop, tick_hz=1.0 / period_s, planning_deadline_ms_p99=period_s * 1e3))
    lo, hi = frames - window // 2, frames + (window - 1) // 2     # tick index = frame index
    col = Collector(warmup_ticks=lo)
    planning_ms, frame_index, resets = [], [], []

    # Ticks before the window run back to back: their slack is skipped by moving the clock
    # on instead of sleeping (only between ticks; times inside a tick stay real).
    pace, offset = {"on": False}, [0.0]

    def clock() -> float:
        return time.perf_counter() + offset[0]

    def sleep(dt: float) -> None:
        if pace["on"]:
            time.sleep(dt)
        elif dt > 0:
            offset[0] += dt

    def extra(rec):
        pace["on"] = rec.tick >= lo - 3        # two paced ticks settle the slot before lo
        if rec.tick >= lo:
            planning_ms.append(rec.planning_ms)
            frame_index.append(rec.frame_index)
            resets.append(rec.reset)

    src = SyntheticSource(**SOURCE)
    loop = build_loop(p.bundle, profile, stages, src, p.tokenizer, LoopOptions(
        observers=(col, extra), frame_feed=True, clock=clock, sleep=sleep,
        history=dataclasses.replace(cfg.history, end_threshold=1.1)))
    try:
        start = loop.start()
        loop.run(ticks=hi + 1)
    finally:
        loop.close()
    rss_loop = col.rss_peak_mb
    rss_proc = peak_rss_mb()
    spans = {k: {"calls": r.seen, "median_ms": statistics.median(r.values()),
                 "p99_ms": pct(r.values(), 99)} for k, r in col.spans().items()}
    latency = col.planning_ms.values()
    summ = loop.summary.to_dict()
    # (3) the decoders alone, at the sequence the loop had at `frames`.
    past = min(cache.slots - 4, cfg.history.max_instruction_tokens // 4 + 4 * (frames // 4 + 1))
    past = int(loop.planner.cache.length) or past
    x4 = np.random.default_rng(0).standard_normal((4, d)).astype(np.float32) * 0.02
    bb4 = _median_call(lambda: stages.backbone(x4, past, cache), reps)
    rcache = KVCache(specs["reason"].inputs[2].shape)
    ctx = 4 * cfg.reasoning.context_frames + 1
    dec = _median_call(lambda: stages.reason_step(x4[:1], ctx, rcache), reps)
    return {"bundle": bundle_dir, "load_s": load_s, "tick_period_s": period_s,
            "ticks_run": hi + 1, "ticks_measured": [lo, hi],
            "frame_index_measured": [min(frame_index), max(frame_index)] if frame_index else None,
            "resets_in_window": [r for r in resets if r],
            "latency_ms": {"p50": pct(latency, 50), "p99": pct(latency, 99),
                           "max": col.planning_ms.total_max},
            "planning_ms": {"p50": pct(planning_ms, 50), "p99": pct(planning_ms, 99)},
            "misses": col.misses, "faults": col.faults, "skipped_slots": summ["skipped_slots"],
            "spans": spans, "answers": col.answers, "tokens": col.tokens,
            "peak_rss_mb_loop": rss_loop, "peak_rss_mb_process": rss_proc, "rss_source": "VmHWM",
            "rss_after_warmup_mb": start.rss_after_mb, "warmup_s": start.warmup_s,
            "backbone_frame_step_ms": bb4, "backbone_past_len": past,
            "reason_decode_ms": dec, "reason_past_len": ctx,
            "golden_max_err": max(p.golden_errors.values()), "notes": list(stages.notes)}


def run_worker(kind: str, args: list[str], timeout_s: float) -> dict:
    """A worker in a fresh python process; its JSON comes back on the last stdout line."""
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", kind, *args]
    t = time.perf_counter()
    try:
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s, cwd=ROOT,
                           stdin=subprocess.DEVNULL)
    except subprocess.TimeoutExpired:
        return {"error": f"timed out after {timeout_s:.0f} s"}
    wall = time.perf_counter() - t
    sys.stderr.write(r.stderr[-3000:] if r.returncode else "")
    lines = [l for l in r.stdout.splitlines() if l.startswith("{")]
    if r.returncode or not lines:
        tail = (r.stderr.strip().splitlines() or ["(no output)"])[-1]
        return {"error": f"worker exit {r.returncode}: {tail}", "wall_s": wall}
    out = json.loads(lines[-1])
    out["wall_s"] = wall
    return out


# ----------------------------------------------------------------------------- graph counts

def stage_costs(bundle_dir: str) -> dict:
    """Per stage: count_graph at the per-tick shapes (profiler.stage_shapes) + file bytes."""
    from runtime.bundle import load_bundle
    from runtime.profiler import count_stages
    b = load_bundle(Path(bundle_dir))
    costs = count_stages(b)
    files = json.loads((Path(bundle_dir) / "manifest.json").read_text())["files"]
    return {"bundle_bytes": sum(f["bytes"] for f in files.values()),
            "weight_bytes": b.weight_bytes,
            "precisions": {n: s.precision for n, s in b.stages.items()},
            "stages": {n: {"flops": c.flops, "weight_bytes": c.weight_bytes,
                           "weight_bytes_read": c.weight_bytes_read,
                           "flops_by_precision": dict(c.flops_by_precision),
                           "uncounted": len(c.uncounted)} for n, c in costs.items()}}


# ----------------------------------------------------------------------------- the run

def peak_rss(o: dict) -> float:
    """A variant's peak RSS, MB: VmHWM; for results of the first version of this script
    (its ru_maxrss carried the parent's peak), the loop's per-tick samples."""
    if o.get("rss_source") == "VmHWM":
        return o["peak_rss_mb_process"]
    return max(o.get("peak_rss_mb_loop") or 0, o.get("rss_after_warmup_mb") or 0)


def derive(res: dict) -> None:
    """Ratios and roofline figures from what was measured (in place)."""
    ref = res["steps"].get("reference", {})
    ref16 = res["steps"].get("reference_bf16", {})
    bw = res["steps"].get("probe_bandwidth", {})
    gemm = res["steps"].get("probe_gemm", {})
    bw_gbs = max(bw.get("read_gbs", 0), bw.get("copy_gbs", 0)) or None
    for mix, v in res["variants"].items():
        o, c = v.get("ours", {}), v.get("costs", {})
        if "error" in o or "latency_ms" not in o or "stages" not in c:
            continue
        d = v.setdefault("derived", {})
        p50, p99 = o["latency_ms"]["p50"], o["latency_ms"]["p99"]
        if "step_ms_median" in ref:
            d["speedup_p50"] = ref["step_ms_median"] / p50
            d["speedup_p99_vs_ref_median"] = ref["step_ms_median"] / p99
        if "step_ms_median" in ref16:
            d["speedup_p50_vs_bf16"] = ref16["step_ms_median"] / p50
        bb, rs, enc = (c["stages"][n] for n in ("backbone", "reason", "encoder"))
        d["backbone_tokens_per_s"] = 4 / (o["backbone_frame_step_ms"] / 1e3)
        d["backbone_gbs"] = bb["weight_bytes_read"] / (o["backbone_frame_step_ms"] / 1e3) / 1e9
        d["reason_tokens_per_s"] = 1e3 / o["reason_decode_ms"]
        d["reason_gbs"] = rs["weight_bytes_read"] / (o["reason_decode_ms"] / 1e3) / 1e9
        if bw_gbs:
            d["probe_gbs"] = bw_gbs
            d["backbone_bw_fraction"] = d["backbone_gbs"] / bw_gbs
            d["reason_bw_fraction"] = d["reason_gbs"] / bw_gbs
            d["backbone_bound_ms"] = bb["weight_bytes_read"] / bw_gbs / 1e6
            d["reason_bound_ms"] = rs["weight_bytes_read"] / bw_gbs / 1e6
        scale = res.get("depth_scale")
        if scale:
            k = scale["full_layers"] / scale["measured_layers"]
            bb_ms = o["spans"].get("backbone", {}).get("median_ms", 0.0)
            extra_bytes = (k - 1) * bb["weight_bytes"]
            d["full_depth_estimate"] = {
                "layers": [scale["measured_layers"], scale["full_layers"]],
                "planning_p50_ms": p50 + (k - 1) * bb_ms,
                "planning_p99_ms": p99 + (k - 1) * bb_ms,
                "backbone_frame_step_ms": k * o["backbone_frame_step_ms"],
                "backbone_weight_bytes_read": k * bb["weight_bytes_read"],
                "peak_rss_mb": peak_rss(o) + extra_bytes / 2**20,
                "bundle_bytes": c["bundle_bytes"] + extra_bytes,
                "how": f"backbone time and weights x {k:g} (per-layer cost; the final norm is "
                       f"negligible); tick + {k - 1:g} x the loop's backbone median; RSS and "
                       f"bundle + {k - 1:g} x the measured backbone's weight bytes"}
            if "step_ms_median" in ref:
                d["full_depth_estimate"]["speedup_p50"] = (
                    ref["step_ms_median"] / d["full_depth_estimate"]["planning_p50_ms"])
        enc_ms = o["spans"].get("encode", {}).get("median_ms")
        if enc_ms:
            d["encoder_gflops"] = enc["flops"] / (enc_ms / 1e3) / 1e9
            fp = enc["flops_by_precision"]
            main = max(fp, key=fp.get) if fp else "fp32"
            d["encoder_main_precision"] = main
            d["encoder_flops_share"] = {k: v / enc["flops"] for k, v in fp.items()}
            peak = gemm.get("ort_int8_gops" if main in ("int8", "int4") else "ort_fp32_gflops")
            if peak:
                d["gemm_peak_gflops"] = peak
                d["encoder_peak_fraction"] = d["encoder_gflops"] / peak


def goals(res: dict) -> list[str]:
    """Issue 6's goals against what this run measured, one line each (met / missed by)."""
    out, preset = [], res["preset"]
    verdict = lambda ok: "met" if ok else "MISSED"
    for mix, v in res["variants"].items():
        o, d = v.get("ours", {}), v.get("derived", {})
        if "latency_ms" not in o or v.get("ours", {}).get("same_as"):
            continue
        p99, rss = o["latency_ms"]["p99"], peak_rss(o)
        if preset == "smol" and mix == "int8":
            sp = d.get("speedup_p50")
            if sp is not None:
                out.append(f"smol int8 >= 10x faster than naive: {sp:.2f}x, {verdict(sp >= 10)}"
                           + ("" if sp >= 10 else f" (short by {10 / sp:.1f}x)"))
            out.append(f"smol int8 planning p99 <= 50 ms: {p99:.0f} ms, {verdict(p99 <= 50)}"
                       + ("" if p99 <= 50 else f" ({p99 / 50:.1f}x over)"))
        e = d.get("full_depth_estimate")
        if e:
            p99, rss, mix = e["planning_p99_ms"], e["peak_rss_mb"], f"{mix} (full-depth estimate)"
        if preset == "llama-1b":
            out.append(f"llama-1b {mix} planning p99 <= 100 ms: {p99:.0f} ms, {verdict(p99 <= 100)}"
                       + ("" if p99 <= 100 else f" ({p99 / 100:.1f}x over)"))
            out.append(f"llama-1b {mix} peak RSS <= 1536 MB: {rss:.0f} MB, {verdict(rss <= 1536)}"
                       + ("" if rss <= 1536 else f" ({rss / 1536:.2f}x over)"))
        for part in ("backbone", "reason"):
            frac = d.get(f"{part}_bw_fraction")
            if frac is not None:
                out.append(f"{mix} {part} {'frame step' if part == 'backbone' else 'decode'} within "
                           f"2x of the bandwidth bound ({d[f'{part}_bound_ms']:.1f} ms at "
                           f"{d['probe_gbs']:.1f} GB/s): {o[f'{part}_frame_step_ms' if part == 'backbone' else 'reason_decode_ms']:.1f} ms = "
                           f"{1 / frac:.1f}x the bound, {verdict(frac >= 0.5)}")
    return out


def markdown(res: dict) -> str:
    f = lambda x, n=1: "-" if x is None else f"{x:.{n}f}"
    h, ref = res["host"], res["steps"].get("reference", {})
    est = {m: v["derived"]["full_depth_estimate"] for m, v in res["variants"].items()
           if "full_depth_estimate" in v.get("derived", {}) and not v["ours"].get("same_as")}
    bw, gemm = res["steps"].get("probe_bandwidth", {}), res["steps"].get("probe_gemm", {})
    L = [f"## dsdrive-edge vs the naive deployment: preset `{res['preset']}`", "",
         f"Host: {h.get('model_name')}, {h.get('cpus')} cores ({', '.join(h.get('isa', []))}), "
         f"{h.get('mem_total_gb', 0):.1f} GB; shared host, load average before/after "
         f"{res['loadavg_start']} / {res.get('loadavg_end')}.  ",
         f"Command: `{res['command']}` ({res['started']}, {res.get('wall_s', 0):.0f} s).  ",
         f"History {res['frames']} frames, SyntheticSource(seed=0); P(end) resets off "
         f"(end_threshold 1.1: every variant keeps the same history). Weights: {res.get('weights_note')}.",
         ""]
    if "error" in ref:
        L.append(f"Reference: **failed**: {ref['error']}\n")
    ref16 = res["steps"].get("reference_bf16", {})
    L += ["| variant | planning p50 ms | p99 ms | speed-up (p50) | vs bf16 peer (p50) | peak RSS MB | "
          "bundle MB | encode ms | backbone ms | plan ms | ticks (late) |",
          "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    if "step_ms_median" in ref:
        L.append(f"| naive: PyTorch fp32 reference, {ref['threads']} threads | "
                 f"{f(ref['step_ms_median'])} | {f(ref['step_ms_p99'])} | 1.0x | - | "
                 f"{f(ref['peak_rss_mb'], 0)} | - | - | - | - | {len(ref['step_ms'])} steps |")
    if "step_ms_median" in ref16:
        L.append(f"| peer: the same under bf16 autocast, {ref16['threads']} threads | "
                 f"{f(ref16['step_ms_median'])} | {f(ref16['step_ms_p99'])} | "
                 f"{f(ref.get('step_ms_median', 0) / ref16['step_ms_median'] if ref else None)}x | "
                 f"1.0x | {f(ref16['peak_rss_mb'], 0)} | - | - | - | - | {len(ref16['step_ms'])} steps |")
    for mix, v in res["variants"].items():
        o, c, d = v.get("ours", {}), v.get("costs", {}), v.get("derived", {})
        label = v.get("label", mix)
        if "latency_ms" not in o:
            err = o.get("error") or v.get("build", {}).get("error") or c.get("error") or "not run"
            L.append(f"| {label} | failed: {err[:120]} | | | | | | | | |")
            continue
        sp = o["spans"]
        L.append(f"| {label} | {f(o['latency_ms']['p50'])} | {f(o['latency_ms']['p99'])} | "
                 f"{f(d.get('speedup_p50'))}x | {f(d.get('speedup_p50_vs_bf16'))}x | "
                 f"{f(peak_rss(o), 0)} | {f(c.get('bundle_bytes', 0) / 2**20, 0)} | "
                 f"{f(sp.get('encode', {}).get('median_ms'))} | "
                 f"{f(sp.get('backbone', {}).get('median_ms'))} | "
                 f"{f(sp.get('plan', {}).get('median_ms'))} | "
                 f"{len(o.get('frame_index_measured') or []) and o['ticks_measured'][1] - o['ticks_measured'][0] + 1} "
                 f"({o['misses']}) |")
    L += ["", "Planning = slot to published control in the real Loop (frame feed thread, "
          "reasoning on every 10 ticks, relaxed tick rate; late = ticks past their period, "
          "whose latency includes the wait), ticks around the history length; peak RSS = the variant's own process (VmHWM, "
          "warm-up and golden check included; where the JSON has no rss_source, the loop's per-tick samples).", ""]
    L += [f"Probes: memory read {f(bw.get('read_gbs'))} GB/s, copy {f(bw.get('copy_gbs'))} GB/s "
          f"({bw.get('threads')} threads; 1 thread read {f(bw.get('read_1thread_gbs'))}); "
          f"onnxruntime GEMM {gemm.get('size')}^3: fp32 {f(gemm.get('ort_fp32_gflops'))} GFLOP/s, "
          f"int8 MatMulInteger {f(gemm.get('ort_int8_gops'))} GOP/s; numpy fp32 "
          f"{f(gemm.get('numpy_fp32_gflops'))} GFLOP/s.", "",
          "| variant | backbone frame step ms | tokens/s | weights MB | GB/s | of probe | "
          "decode token ms | tokens/s | weights MB | GB/s | of probe | encoder GFLOP/s | GEMM peak | of peak |",
          "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for mix, v in res["variants"].items():
        o, c, d = v.get("ours", {}), v.get("costs", {}), v.get("derived", {})
        if "backbone_gbs" not in d:
            continue
        st = c["stages"]
        L.append(f"| {v.get('label', mix)} | {f(o['backbone_frame_step_ms'])} | "
                 f"{f(d['backbone_tokens_per_s'], 0)} | {f(st['backbone']['weight_bytes_read'] / 1e6, 0)} | "
                 f"{f(d['backbone_gbs'])} | {f(100 * d.get('backbone_bw_fraction', 0), 0)}% | "
                 f"{f(o['reason_decode_ms'])} | {f(d['reason_tokens_per_s'], 0)} | "
                 f"{f(st['reason']['weight_bytes_read'] / 1e6, 0)} | {f(d['reason_gbs'])} | "
                 f"{f(100 * d.get('reason_bw_fraction', 0), 0)}% | {f(d.get('encoder_gflops'))} "
                 f"({d.get('encoder_main_precision')}) | {f(d.get('gemm_peak_gflops'))} | "
                 f"{f(100 * d.get('encoder_peak_fraction', 0), 0)}% |")
    L += ["", "Backbone: 4 tokens (one frame) against the cached prefix the loop had; decode: "
          "one token of the reasoning head after a context of 4 x context_frames + 1 rows. "
          "Weights = runtime.flops.count_graph weight_bytes_read at those shapes.", "",
          "Efficiency, laid out as the paper's table:", "",
          "| method | hardware | time per step (s) | peak memory (MB) |", "| --- | --- | ---: | ---: |"]
    for name, s, mb in PAPER_ROWS:
        L.append(f"| {name} | desktop GPU | {s:.2f} | {mb} |")
    cpu = f"this CPU ({h.get('cpus')} cores)"
    if "step_ms_median" in ref:
        L.append(f"| DSDrive {res['preset']}, PyTorch fp32 reference | {cpu} | "
                 f"{ref['step_ms_median'] / 1e3:.3f} | {ref['peak_rss_mb']:.0f} |")
    for mix, v in res["variants"].items():
        o = v.get("ours", {})
        if "latency_ms" in o:
            L.append(f"| DSDrive {res['preset']}, dsdrive-edge {v.get('label', mix)} | {cpu} | "
                     f"{o['latency_ms']['p50'] / 1e3:.3f} | {peak_rss(o):.0f} |")
    for m, e in est.items():
        L.append(f"| DSDrive {res['preset']}, dsdrive-edge {m}, full depth (estimate) | {cpu} | "
                 f"{e['planning_p50_ms'] / 1e3:.3f} | {e['peak_rss_mb']:.0f} |")
    if est:
        ds = res["depth_scale"]
        L += ["", f"Full depth estimate ({res['preset']}: the bundles above are "
              f"`{res['bundle_preset']}`, {ds['measured_layers']} of {ds['full_layers']} backbone "
              f"layers, built because the full fp32 export does not fit this host next to the "
              f"other jobs; random weights):", "",
              "| variant | planning p50 ms | p99 ms | speed-up (p50) | backbone frame step ms | "
              "backbone weights MB | peak RSS MB | bundle MB |",
              "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
        for m, e in est.items():
            L.append(f"| {res['variants'][m].get('label', m)} (estimate) | {f(e['planning_p50_ms'])} | "
                     f"{f(e['planning_p99_ms'])} | {f(e.get('speedup_p50'))}x | "
                     f"{f(e['backbone_frame_step_ms'])} | {f(e['backbone_weight_bytes_read'] / 1e6, 0)} | "
                     f"{f(e['peak_rss_mb'], 0)} | {f(e['bundle_bytes'] / 2**20, 0)} |")
        L += ["", "How: " + next(iter(est.values()))["how"] + "."]
    L += ["", "Goals (issue 6):", ""] + [f"- {g}" for g in goals(res)]
    builds = {m: v.get("build", {}) for m, v in res["variants"].items()}
    L += ["", "Bundle builds (quantize.pipeline.build_bundle, minimal accuracy evaluation): "
          + "; ".join(f"{m}: " + ("reused" if b.get("reused") else
                                  f"{b.get('wall_s', 0):.0f} s" + (" FAILED" if b.get("error") else ""))
                      for m, b in builds.items()), ""]
    return "\n".join(L)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="smol")
    # MIX@TARGET (edge.targets): int8@orin is every stage on onnxruntime; a mix without a
    # target is this host's (x86: OpenVINO for the stages where it measures faster)
    ap.add_argument("--mixes", nargs="+", default=["fp32", "int8@orin", "int8", "int4", "default"])
    ap.add_argument("--frames", type=int, default=40, help="history length (frames)")
    ap.add_argument("--window", type=int, default=16, help="ticks measured around --frames")
    ap.add_argument("--ref-window", type=int, default=5, help="reference steps around --frames")
    ap.add_argument("--threads", type=int, default=os.cpu_count())
    ap.add_argument("--reps", type=int, default=15, help="calls per backbone/decode median")
    ap.add_argument("--bundle-preset", default=None,
                    help="build and run bundles of this preset instead (e.g. llama-1b-2L: the "
                         "preset at 2 backbone layers; results are scaled to the full depth)")
    ap.add_argument("--skip", nargs="*", default=[],
                    help="steps to skip: reference reference_bf16 probes build")
    ap.add_argument("--reuse", action="store_true",
                    help="keep the steps an earlier compare-<preset>.json finished")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    ap.add_argument("--bf16", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--bundle", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker == "reference":
        print(json.dumps(reference_worker(args.preset, args.frames, args.ref_window, args.threads,
                                          args.bf16)))
        return 0
    if args.worker == "ours":
        print(json.dumps(ours_worker(args.bundle, args.frames, args.window, args.threads, args.reps)))
        return 0

    from compare_bundles import SHALLOW, build, split_mix
    from quantize.precision import DEFAULT_MIX
    OUT.mkdir(parents=True, exist_ok=True)
    jpath, mpath = OUT / f"compare-{args.preset}.json", OUT / f"compare-{args.preset}.md"
    old = json.loads(jpath.read_text()) if args.reuse and jpath.exists() else {}
    t_all = time.perf_counter()
    res = {"preset": args.preset, "frames": args.frames, "threads": args.threads,
           "command": "python bench/compare.py " + " ".join(argv if argv is not None else sys.argv[1:]),
           "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "host": host_info(),
           "loadavg_start": loadavg(), "steps": {}, "variants": {},
           "bundle_preset": args.bundle_preset or args.preset,
           "weights_note": ("SmolLM2-135M backbone from its GGUF; perception and heads as "
                            "shipped (edge/model/weights)") if args.preset == "smol" else
                           "all random (seed 0): speed and memory only"}
    print(f"host: {res['host']['model_name']}, {res['host']['cpus']} cores; load average "
          f"{res['loadavg_start']}", flush=True)

    def save():
        derive(res)
        res["loadavg_end"] = loadavg()
        res["wall_s"] = time.perf_counter() - t_all
        jpath.write_text(json.dumps(res, indent=2, default=str))

    def step(store: dict, key: str, fn):
        prev = old.get("steps", {}).get(key) if store is res["steps"] else None
        if prev and "error" not in prev:
            store[key] = prev
            return prev
        t = time.perf_counter()
        try:
            store[key] = fn()
        except Exception as e:
            store[key] = {"error": f"{type(e).__name__}: {e}", "trace": traceback.format_exc(limit=4)}
        store[key].setdefault("wall_s", time.perf_counter() - t)
        store[key]["loadavg"] = loadavg()
        print(f"[{key}] {'FAILED: ' + store[key]['error'] if 'error' in store[key] else 'ok'} "
              f"({store[key]['wall_s']:.0f} s, load {store[key]['loadavg']})", flush=True)
        save()
        return store[key]

    # Bundles first (not timed against anything); 'default' is the default mix's bundle.
    built = {}
    for mix in args.mixes:
        base, at, target = mix.partition("@")
        src = (DEFAULT_MIX + at + target) if base == "default" else mix
        label = f"{mix} (= {src} mix, same bundle)" if base == "default" else mix
        label += "" if at else f" @{split_mix(mix)[1]}"
        if res["bundle_preset"] != args.preset:
            label += f" [{res['bundle_preset']}, measured]"
        v = res["variants"].setdefault(mix, {"label": label, "bundle_mix": src})
        prev = old.get("variants", {}).get(mix, {})
        if src not in built:
            built[src] = build(res["bundle_preset"], src, log=lambda m: print(m, flush=True))
            print(f"[build {res['bundle_preset']}-{src}] {built[src].get('error', 'ok')}", flush=True)
        v["build"] = built[src]
        if "error" in built[src]:
            continue
        v["costs"] = prev.get("costs") if prev.get("costs") and "error" not in prev["costs"] else None
        if v["costs"] is None:
            try:
                v["costs"] = stage_costs(built[src]["dir"])
            except Exception as e:
                v["costs"] = {"error": f"{type(e).__name__}: {e}"}
        save()
    if "probes" not in args.skip:
        step(res["steps"], "probe_bandwidth", lambda: probe_bandwidth(args.threads))
        step(res["steps"], "probe_gemm", lambda: probe_gemm(args.threads))
    ref_args = ["--preset", args.preset, "--frames", str(args.frames), "--ref-window",
                str(args.ref_window), "--threads", str(args.threads)]
    if "reference" not in args.skip:
        step(res["steps"], "reference", lambda: run_worker("reference", ref_args, 3600))
    if "reference_bf16" not in args.skip:
        step(res["steps"], "reference_bf16",
             lambda: run_worker("reference", [*ref_args, "--bf16"], 3600))
    measured = {}
    for mix, v in res["variants"].items():
        if "error" in v["build"]:
            continue
        prev = old.get("variants", {}).get(mix, {}).get("ours")
        src = v["bundle_mix"]
        if prev and "error" not in prev:
            v["ours"] = prev
        elif src in measured:
            v["ours"] = dict(measured[src], same_as=src)
        else:
            print(f"[ours {mix}] loop + decoders ...", flush=True)
            v["ours"] = run_worker("ours", ["--bundle", v["build"]["dir"], "--frames",
                                            str(args.frames), "--window", str(args.window),
                                            "--threads", str(args.threads), "--reps",
                                            str(args.reps)], 1800)
            v["ours"]["loadavg"] = loadavg()
            print(f"[ours {mix}] {v['ours'].get('error', 'ok')} ({v['ours'].get('wall_s', 0):.0f} s)",
                  flush=True)
        if "error" not in v["ours"]:
            measured[src] = v["ours"]
        save()
    save()
    if res["bundle_preset"] != args.preset:
        from edge.config import get_preset
        base, layers = SHALLOW[res["bundle_preset"]]
        res["depth_scale"] = {"measured_layers": layers,
                              "full_layers": get_preset(base).backbone.n_layers}
        save()
    md = markdown(res)
    mpath.write_text(md + "\n")
    print("\n" + md)
    print(f"\nwrote {jpath} and {mpath}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
