"""`dsdrive-edge profile`: drive the run loop on a bundle and verify it against a profile.

Exit codes: 0 every target holds, 1 a target is missed, 2 a usage, profile or bundle
error (one line). No torch; counting the graphs needs the `onnx` package.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

DESCRIPTION = ("Measure time and peak memory per stage on this host with the same loop as "
               "`run`, project them onto the profile's device when this host is not it, and "
               "verify every target.")


def add_profile_parser(subparsers):
    p = subparsers.add_parser("profile", help="verify a bundle against a device profile",
                              description=DESCRIPTION)
    p.add_argument("--profile", required=True,
                   help="device profile: a shipped name (orin, cpu-2core, ...), a .toml path, "
                        "or auto (the shipped profile that matches this host)")
    p.add_argument("--bundle", metavar="DIR", help="bundle directory (default: the default bundle)")
    p.add_argument("--ticks", type=int, default=60, metavar="N",
                   help="ticks measured after warm-up (default 60)")
    p.add_argument("--warmup-ticks", type=int, default=3, metavar="N",
                   help="ticks run first and left out of every figure (default 3)")
    p.add_argument("--source", default="synthetic", metavar="SPEC",
                   help="synthetic | synthetic:SEED | replay:DIR")
    p.add_argument("--report", metavar="FILE", help="write the JSON report here")
    p.add_argument("--trace", metavar="FILE", help="write a Chrome/Perfetto trace here")
    p.add_argument("--plots", metavar="PREFIX",
                   help="write PREFIX.hist.png and PREFIX.timeline.png (needs matplotlib)")
    p.add_argument("--no-reasoning", action="store_true", help="plan only")
    return p


class TraceObserver:
    """Each tick's spans onto the planning and reasoning threads of a Chrome trace."""

    def __init__(self, writer):
        self.w = writer

    def __call__(self, rec) -> None:
        self.w.complete(f"tick {rec.tick}", "tick", rec.t_start, rec.latency_ms / 1e3
                        - rec.late_ms / 1e3, "planning",
                        {"action": rec.action, "missed": rec.missed, "fault": rec.fault})
        for name, t0, t1 in rec.spans:
            thread = "reasoning" if name.startswith("reason") else "planning"
            self.w.complete(name, "stage", t0, t1 - t0, thread)
        for e in rec.events:
            self.w.instant(f"reasoning {e.kind}", "reasoning", rec.t_start, "reasoning",
                           {"tokens": e.tokens, "detail": e.detail})
        self.w.counter("resident memory", rec.t_start, {"MB": rec.rss_mb})


def _err(msg: str) -> int:
    print(f"dsdrive-edge profile: {msg}", file=sys.stderr)
    return 2


def profile_main(args) -> int:
    from runtime.loop import Loop
    from runtime.profiler import Collector, count_stages
    from runtime.run_cli import SetupError, host_note, prepare

    if args.ticks < 1 or args.warmup_ticks < 0:
        return _err("--ticks must be >= 1 and --warmup-ticks >= 0")
    try:
        p = prepare(args.profile, args.bundle, args.source)
    except SetupError as e:
        return _err(str(e))
    try:
        costs = count_stages(p.bundle)
    except (ImportError, ValueError, OSError) as e:
        return _err(f"cannot count the bundle's graphs: {e}")
    log = lambda msg: print(msg, file=sys.stderr, flush=True)   # progress off stdout
    for line in (p.profile_why, host_note(p.profile)):
        if line:
            log(line)
    collector = Collector(warmup_ticks=args.warmup_ticks)
    loop = Loop(p.stages, p.source, p.profile, cfg=p.bundle.config, tokenizer=p.tokenizer,
                embeddings=p.bundle.embeddings, reasoning=not args.no_reasoning,
                observers=[collector], frame_feed=True)
    try:
        return _profile_loop(args, p, loop, collector, costs, log)
    finally:
        loop.close()


def _profile_loop(args, p, loop, collector, costs, log) -> int:
    from runtime.memory import MemoryBudgetError
    from runtime.profiler import build_report, markdown, write_plots
    from runtime.trace import TraceWriter

    trace = None
    try:
        if args.trace:
            Path(args.trace).parent.mkdir(parents=True, exist_ok=True)
            trace = TraceWriter(args.trace)
            loop.add_observer(TraceObserver(trace))
    except OSError as e:
        return _err(f"--trace {args.trace}: {e}")
    log(f"warming up {p.bundle_dir} ...")
    try:
        start = loop.start(p.bundle.weight_bytes, check_memory=False)
    except MemoryBudgetError as e:      # measured below as a failed target instead
        return _err(str(e))
    total = args.warmup_ticks + args.ticks
    log(f"profiling {total} ticks at {p.profile.loop.tick_hz:g} Hz "
        f"({args.warmup_ticks} warm-up ticks left out) ...")
    try:
        loop.run(ticks=total)
    except KeyboardInterrupt:
        log("interrupted: reporting the ticks measured so far")
    finally:
        if trace is not None:
            trace.close()
    report = build_report(p.profile, p.bundle, collector, loop.summary, costs, start)
    print(markdown(report))
    if args.report:
        Path(args.report).parent.mkdir(parents=True, exist_ok=True)
        Path(args.report).write_text(json.dumps(report, indent=2, default=float))
    if args.plots:
        for path in write_plots(report, collector, args.plots):
            log(f"wrote {path}")
    return 0 if report["passed"] else 1
