"""`dsdrive-edge profile`: drive the run loop on a bundle and verify it against a profile.

Exit codes: 0 every target holds, 1 a target is missed, 2 a usage, profile or bundle
error, or an output path refused up front or whose write failed at the end (one line).
No torch; counting the graphs needs the `onnx` package.
"""
from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

from cli.args import MAX_PROFILE_TICKS as MAX_TICKS, OutputError, count

DESCRIPTION = ("Measure time and peak memory per stage on this host with the same loop as "
               "`run`, project them onto the profile's device when this host is not it, and "
               "verify every target.")


def add_profile_parser(subparsers):
    from cli.args import add_device
    p = subparsers.add_parser("profile", help="verify a bundle against a device profile",
                              description=DESCRIPTION)
    add_device(p)
    p.add_argument("--ticks", type=count(1, MAX_TICKS), default=60, metavar="N",
                   help="ticks measured after warm-up (default 60)")
    p.add_argument("--warmup-ticks", type=count(0, MAX_TICKS), default=3, metavar="N",
                   help="ticks run first and left out of every figure (default 3)")
    p.add_argument("--allowance-reference", type=float, metavar="GFLOPS",
                   help="for a shared (CI) host: the GEMM probe's GFLOP/s on a quiet host of "
                        "the profile's class; a slower probe here holds this run to the "
                        "profile's times x (reference / probe), printed (runtime/allowance.py)")
    p.add_argument("--report", metavar="FILE", help="write the JSON report here")
    p.add_argument("--trace", metavar="FILE", help="write a Chrome/Perfetto trace here")
    p.add_argument("--plots", metavar="PREFIX",
                   help="write PREFIX.hist.png and PREFIX.timeline.png (needs matplotlib)")
    return p




def _err(msg: str) -> int:
    print(f"dsdrive-edge profile: {msg}", file=sys.stderr)
    return 2


def output_paths(args) -> dict[str, list[Path]]:
    """option -> the files it writes: --report FILE, --trace FILE, --plots PREFIX (two)."""
    out = {}
    if args.report:
        out["--report"] = [Path(args.report)]
    if args.trace:
        out["--trace"] = [Path(args.trace)]
    if args.plots:
        out["--plots"] = [Path(args.plots + ".hist.png"), Path(args.plots + ".timeline.png")]
    return out


def check_output(option: str, path: Path, inputs) -> None:
    """Refuse, before anything is measured, a path that cannot take the file
    (edge.paths.output_problem: a directory, a special file, an input or inside one, a
    folder that cannot be written)."""
    from edge.paths import output_problem
    why = output_problem(option, path, inputs)
    if why:
        raise OutputError(why)


def make_parents(paths: dict[str, list[Path]]) -> None:
    for option, files in paths.items():
        for path in files:
            try:
                path.parent.mkdir(parents=True, exist_ok=True)
            except OSError as e:
                raise OutputError(f"{option} {path}: cannot create its folder "
                                  f"({e.strerror or e})") from None


def profile_main(args) -> int:
    from cli.args import open_source
    from runtime.prepare import SetupError, host_note, prepare
    from runtime.loop import LoopOptions, build_loop
    from runtime.profiler import Collector, count_stages

    if not 1 <= args.ticks <= MAX_TICKS or not 0 <= args.warmup_ticks <= MAX_TICKS:
        return _err(f"--ticks must be in 1..{MAX_TICKS} and --warmup-ticks in 0..{MAX_TICKS}, "
                    f"got {args.ticks} and {args.warmup_ticks}")
    outputs = output_paths(args)
    try:                                # every output, before the bundle or any tick
        every = [p.resolve() for files in outputs.values() for p in files]
        if len(set(every)) != len(every):
            raise OutputError("--report, --trace and --plots must name different files")
        from edge.paths import command_inputs
        inputs = command_inputs(args.bundle, args.profile, args.source)
        for option, files in outputs.items():
            for path in files:
                check_output(option, path, inputs)
        if "--plots" in outputs and importlib.util.find_spec("matplotlib") is None:
            raise OutputError("--plots needs matplotlib (pip install matplotlib)")
        make_parents(outputs)
    except OutputError as e:
        return _err(str(e))
    try:
        p = prepare(args.profile, args.bundle, args.source, open_source)
    except SetupError as e:
        return _err(str(e))
    allowance, base = None, p.profile
    if args.allowance_reference is not None:
        from runtime.allowance import AllowanceError, measure, scaled
        try:
            allowance = measure(args.allowance_reference)
        except AllowanceError as e:
            return _err(str(e))
        p.profile = scaled(p.profile, allowance.factor)
    try:
        costs = count_stages(p.bundle)
    except (ImportError, ValueError, OSError) as e:
        return _err(f"cannot count the bundle's graphs: {e}")
    log = lambda msg: print(msg, file=sys.stderr, flush=True)   # progress off stdout
    for line in (p.profile_why, *(f"note: {n}" for n in p.stages.notes), host_note(p.profile),
                 allowance and allowance.line()):
        if line:
            log(line)
    collector = Collector(warmup_ticks=args.warmup_ticks)
    loop = build_loop(p.bundle, p.profile, p.stages, p.source, p.tokenizer,
                      LoopOptions(reasoning=not args.no_reasoning, frame_feed=True,
                                  observers=(collector,)))
    try:
        return _profile_loop(args, p, loop, collector, costs, log, (allowance, base))
    finally:
        loop.close()


def _profile_loop(args, p, loop, collector, costs, log, held=(None, None)) -> int:
    """held: (the allowance measured before the ticks or None, the profile as written)."""
    from runtime.memory import MemoryBudgetError
    from runtime.profiler import build_report, markdown, write_plots
    from runtime.trace import TraceObserver, TraceWriter

    trace = observer = None
    try:
        if args.trace:
            trace = TraceWriter(args.trace)
            observer = TraceObserver(trace)
            loop.add_observer(observer)
    except OSError as e:
        return _err(f"--trace {args.trace}: {e.strerror or e}")
    log(f"warming up {p.bundle_dir} ...")
    try:
        start = loop.start(check_memory=False)
    except MemoryBudgetError as e:      # measured below as a failed target instead
        return _err(str(e))
    total = args.warmup_ticks + args.ticks
    log(f"profiling {total} ticks at {p.profile.loop.tick_hz:g} Hz "
        f"({args.warmup_ticks} warm-up ticks left out) ...")
    failed = []                         # output failures: reported after the table, rc 2
    try:
        loop.run(ticks=total)
    except KeyboardInterrupt:
        log("interrupted: reporting the ticks measured so far")
    finally:
        if trace is not None:
            try:
                trace.close()
            except OSError as e:
                observer.error = observer.error or e
    if observer is not None and observer.error is not None:
        failed.append(f"--trace {args.trace}: write failed ({observer.error.strerror or observer.error})")
    allowance, profile = _after_probe(held, p.profile, failed)
    report = build_report(profile, p.bundle, collector, costs, start, p.stages.backends,
                          p.stages.openvino_precision)
    report["allowance"] = None if allowance is None else allowance.to_dict()
    print(markdown(report))
    if allowance is not None:
        print(f"\n{allowance.line()}")
    if args.report:
        try:
            Path(args.report).write_text(json.dumps(report, indent=2, default=float))
        except OSError as e:
            failed.append(f"--report {args.report}: write failed ({e.strerror or e})")
    if args.plots:
        try:
            for path in write_plots(report, collector, args.plots):
                log(f"wrote {path}")
        except OSError as e:
            failed.append(f"--plots {args.plots}: write failed ({e.strerror or e})")
    if failed:
        return _err("; ".join(failed))
    return 0 if report["passed"] else 1


def _after_probe(held, profile, failed: list):
    """With an allowance: probe again after the ticks and hold the figures to the slower
    of the two probes (the profile as written x that factor). Returns (allowance, profile)."""
    allowance, written = held
    if allowance is None:
        return None, profile
    from runtime.allowance import AllowanceError, scaled
    try:
        allowance = allowance.then()
    except AllowanceError as e:        # the host got too loaded to time during the run
        failed.append(str(e))
    return allowance, scaled(written, allowance.factor)
