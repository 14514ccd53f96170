"""Soak: `dsdrive-edge run` for 20,000 ticks with reasoning on, then its --log read back.

The real CLI in a fresh process (onnxruntime only, as on the device) on a bundle: by
default the small hand-made one of tests/test_bundle_loader (tiny graphs, real sessions,
the real tokenizer path), so the ticks are cheap and a high tick rate fits. Everything
else is what `run` does: the synthetic source read on the frame-feed thread, the real
preprocessing, the scheduler, reasoning every few ticks, the --log writer. From the
per-tick log it reports: resident memory growth after warm-up (goal <= 1 MB), unhandled
exceptions (the run must finish every tick with exit 0), faults, deadline misses, and
planning p50/p99 of the first vs the last 1000 ticks.

    python bench/soak.py                               # 20,000 ticks at 40 Hz, ~9 min
    python bench/soak.py --ticks 3000 --json soak.json
    python bench/soak.py --bundle ~/.cache/dsdrive-edge/bundles/... --tick-hz 10
"""
from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def build_tiny_bundle(where: Path) -> Path:
    import quantize.bundle_writer as writer
    from tests.test_bundle_loader import make_bundle
    writer.versions = lambda: {"torch": "n/a"}           # importing torch only to name it
    return make_bundle(where / "bundle")


def write_profile(where: Path, base: str, tick_hz: float, deadline_ms: float,
                  reason_every: int) -> Path:
    """The shipped `base` profile with the soak's [loop] rates."""
    text = (ROOT / "profiles" / f"{base}.toml").read_text()
    for key, value in (("tick_hz", tick_hz), ("planning_deadline_ms_p99", deadline_ms),
                       ("reasoning_every_ticks", reason_every)):
        text, n = re.subn(rf"(?m)^{key}\s*=\s*[^#\n]*", f"{key} = {value}  ", text)
        assert n == 1, key
    path = where / f"soak-{base}.toml"
    path.write_text(text)
    return path


def read_log(path: Path, ticks: int) -> dict:
    """Per-tick figures from the --log lines, into preallocated arrays."""
    lat, rss = np.full(ticks, np.nan), np.full(ticks, np.nan)
    pre, ort = np.full(ticks, np.nan), np.full(ticks, np.nan)   # ms: preprocess, the 3 stages
    missed = np.zeros(ticks, bool)
    actions: dict[str, int] = {}
    faults: dict[str, int] = {}
    answers = tokens = n = 0
    with open(path, encoding="utf-8") as f:
        for line in f:
            row = json.loads(line)
            i = row["tick"]
            lat[i], rss[i], missed[i] = row["latency_ms"], row["rss_mb"], not row["deadline_kept"]
            st = row["stage_ms"]
            if "encode" in st:
                pre[i] = st.get("preprocess", np.nan)
                ort[i] = st["encode"] + st.get("backbone", 0.0) + st.get("plan", 0.0)
            actions[row["action"]] = actions.get(row["action"], 0) + 1
            if row["fault"]:
                kind = row["fault"].split(":")[0]
                faults[kind] = faults.get(kind, 0) + 1
            for e in row["events"]:
                if e["kind"] == "answer":
                    answers += 1
                    tokens += e["tokens"]
            n += 1
    return dict(n=n, latency_ms=lat[:n], rss_mb=rss[:n], missed=missed[:n], actions=actions,
                preprocess_ms=pre[:n], stages_ms=ort[:n],
                faults=faults, answers=answers, tokens=tokens)


def figures(log: dict, warmup: int, window: int) -> dict:
    lat, rss = log["latency_ms"], log["rss_mb"]
    first, last = lat[:window], lat[-window:]
    base = float(rss[warmup]) if len(rss) > warmup else float("nan")
    pct = lambda a, q: round(float(np.nanpercentile(a, q)), 3)
    ends = lambda a: {"first": {"p50": pct(a[:window], 50), "p99": pct(a[:window], 99)},
                      "last": {"p50": pct(a[-window:], 50), "p99": pct(a[-window:], 99)}}
    windows = [lat[i:i + window] for i in range(0, len(lat) - window + 1, window)]
    return {
        "ticks_logged": log["n"],
        "rss_mb": {"after_warmup": round(base, 2), "end": round(float(rss[-1]), 2),
                   "peak": round(float(np.nanmax(rss)), 2),
                   "growth_after_warmup": round(float(rss[-1]) - base, 3),
                   "max_growth_after_warmup": round(float(np.nanmax(rss[warmup:])) - base, 3)},
        "planning_ms": {"first": {"p50": pct(first, 50), "p99": pct(first, 99)},
                        "last": {"p50": pct(last, 50), "p99": pct(last, 99)},
                        "all": {"p50": pct(lat, 50), "p99": pct(lat, 99),
                                "max": round(float(lat.max()), 3)},
                        "p99_by_window": [pct(w, 99) for w in windows]},
        # where planning time goes: preprocessing (numpy) and the three ORT stages
        "preprocess_ms": ends(log["preprocess_ms"]), "stages_ms": ends(log["stages_ms"]),
        "deadline_misses": int(log["missed"].sum()),
        "actions": log["actions"], "faults": log["faults"],
        "answers": log["answers"], "tokens": log["tokens"],
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ticks", type=int, default=20_000)
    ap.add_argument("--tick-hz", type=float, default=40.0)
    ap.add_argument("--deadline-ms", type=float, help="default: 0.8 of the tick period")
    ap.add_argument("--reason-every", type=int, default=5, help="start an answer every N ticks")
    ap.add_argument("--warmup", type=int, default=1000, help="ticks before the RSS baseline")
    ap.add_argument("--window", type=int, default=1000, help="first/last ticks compared")
    ap.add_argument("--profile", default="cpu-2core", help="shipped profile to start from")
    ap.add_argument("--bundle", help="bundle directory (default: build the tiny test bundle)")
    ap.add_argument("--work", help="keep the profile, bundle and log here")
    ap.add_argument("--json", help="write the figures here")
    ap.add_argument("--from-log", metavar="FILE", help="only read back an earlier run's log")
    args = ap.parse_args(argv)
    if args.from_log:
        got = read_log(Path(args.from_log), args.ticks)
        print(json.dumps(figures(got, args.warmup, args.window), indent=2))
        return 0

    work = Path(args.work) if args.work else Path(tempfile.mkdtemp(prefix="dsdrive-soak-"))
    work.mkdir(parents=True, exist_ok=True)
    bundle = Path(args.bundle) if args.bundle else build_tiny_bundle(work)
    deadline = args.deadline_ms or 0.8 * 1e3 / args.tick_hz
    profile = write_profile(work, args.profile, args.tick_hz, deadline, args.reason_every)
    log = work / "ticks.jsonl"
    cmd = [sys.executable, "-m", "cli.main", "run", "--profile", str(profile), "--bundle",
           str(bundle), "--ticks", str(args.ticks), "--log", str(log), "--quiet"]
    print(f"soak: {args.ticks} ticks at {args.tick_hz:g} Hz (deadline {deadline:g} ms), an "
          f"answer every {args.reason_every} ticks, bundle {bundle}", flush=True)
    load0 = os.getloadavg()
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    load = [round(x, 2) for x in load0 + os.getloadavg()]      # others' work shares the host
    got = read_log(log, args.ticks) if log.exists() else None
    unhandled = int(proc.returncode != 0 or got is None or got["n"] != args.ticks)
    report = {"command": " ".join(["python", "bench/soak.py"] + (argv or sys.argv[1:])),
              "ticks": args.ticks, "tick_hz": args.tick_hz, "deadline_ms": deadline,
              "reason_every": args.reason_every, "warmup_ticks": args.warmup,
              "window_ticks": args.window, "wall_s": round(wall, 1),
              "loadavg_1_5_15_start_end": load,
              "exit_code": proc.returncode, "unhandled_exceptions": unhandled,
              "stderr": proc.stderr.strip()[-2000:], "summary": proc.stdout.strip()}
    if got is not None and got["n"] > args.window:
        report.update(figures(got, args.warmup, args.window))
    print(json.dumps(report, indent=2))
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2))
    rss = report.get("rss_mb", {})
    ok = not unhandled and rss.get("max_growth_after_warmup", 99) <= 1.0
    print(f"soak: {'PASS' if ok else 'FAIL'} (unhandled exceptions {unhandled}, resident "
          f"growth after warm-up {rss.get('growth_after_warmup')} MB, max "
          f"{rss.get('max_growth_after_warmup')} MB; goal <= 1 MB)")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
