"""`dsdrive-edge run`: the real-time loop on a bundle, with a live status line. No torch.

Exit codes: 0 ok (also after SIGINT / Ctrl-C, SIGTERM or SIGHUP: the tick in progress completes,
then the summary), 2 a usage, profile, bundle, source or memory-budget error (one line, no
traceback), 1 a failure while running.

Outputs never stop the controls: a --log write that fails (a full disk) or a stdout that
closes (`| head`) or fills is a counted warning in the summary, and the loop goes on.
SIGPIPE stays ignored (Python's default), so a closed pipe is an EPIPE error, not a death.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from cli.args import MAX_RUN_TICKS as MAX_TICKS, count
from runtime.console import JsonLog, Out, SignalStop, StatusLine

DESCRIPTION = ("Run the planning + reasoning loop: plan every tick at the profile's rate, "
               "reason in the time left, publish steer/throttle/brake.")


def add_run_parser(subparsers) -> argparse.ArgumentParser:
    from cli.args import add_device
    p = subparsers.add_parser("run", help="run the real-time loop on a bundle",
                              description=DESCRIPTION)
    add_device(p)
    stop = p.add_mutually_exclusive_group()
    stop.add_argument("--ticks", type=count(1, MAX_TICKS), metavar="N",
                      help=f"stop after N ticks, 1..{MAX_TICKS}")
    stop.add_argument("--seconds", type=float, metavar="S", help="stop after S seconds")
    p.add_argument("--log", metavar="FILE", help="write one JSON line per tick to FILE")
    p.add_argument("--quiet", action="store_true", help="print the summary only")
    return p


def check_log_path(log: str, bundle_dir: Path, inputs=()) -> str | None:
    """Why --log must not be written there, or None (edge.paths.output_problem: not the
    bundle nor any input, nor a special file). Truncating a bundle file under the running
    loop is what gave SIGBUS."""
    from edge.paths import output_problem
    return output_problem("--log", log, [bundle_dir, *inputs])


MAX_SECONDS = 1e8               # ~3 years


def check_stop(ticks: int | None, seconds: float | None) -> str | None:
    """The problem with --ticks / --seconds, or None. NaN compares false with everything,
    so each bound is written as `lo <= x <= hi` (a NaN fails it): `--seconds nan` ran
    for ever."""
    if ticks is not None and not 1 <= ticks <= MAX_TICKS:
        return f"--ticks must be in 1..{MAX_TICKS}, got {ticks}"
    if seconds is not None and not 0 < seconds <= MAX_SECONDS:
        return f"--seconds must be a finite number in (0, {MAX_SECONDS:g}], got {seconds}"
    return None


def _err(msg: str) -> int:
    print(f"dsdrive-edge run: {msg}", file=sys.stderr)
    return 2


def run_main(args) -> int:
    """Load, verify, warm up, then tick until --ticks/--seconds, the source's end, SIGINT
    (Ctrl-C) or SIGTERM."""
    signals = SignalStop().install()
    try:
        return _run_main(args, signals)
    finally:
        signals.restore()


def _run_main(args, signals: SignalStop) -> int:
    from cli.args import open_source
    from runtime.prepare import SetupError, host_note, prepare
    from edge.paths import default_bundle_dir

    out = Out(sys.stdout)
    say = (lambda *a: None) if args.quiet else out.say
    problem = check_stop(args.ticks, args.seconds)
    if problem:
        return _err(problem)
    if args.log:
        from edge.paths import command_inputs
        why = check_log_path(args.log, Path(args.bundle) if args.bundle else default_bundle_dir(),
                             command_inputs(args.bundle, args.profile, args.source))
        if why:
            return _err(why)
    try:
        p = prepare(args.profile, args.bundle, args.source, open_source)
    except SetupError as e:
        return _err(str(e))
    from runtime.loop import LoopOptions, build_loop
    profile, bundle, bundle_dir, stages = p.profile, p.bundle, p.bundle_dir, p.stages
    errors, tokenizer, source = p.golden_errors, p.tokenizer, p.source
    if p.profile_why:
        say(p.profile_why)
    about = [bundle.config.name, ", ".join(sorted({s.precision for s in bundle.stages.values()}))]
    if bundle.target:
        about.append(f"target {bundle.target}")
    on_ov = [f"{n} ({stages.openvino_precision.get(n, 'f32')})"
             for n, b in stages.backends.items() if b == "openvino"]
    if on_ov:
        about.append(f"on OpenVINO: {', '.join(on_ov)}")
    say(f"bundle {bundle_dir} ({'; '.join(about)}); golden check ok "
        f"(max err {max(errors.values()):.2g})")
    for note in stages.notes:
        say(f"note: {note}")
    note = host_note(profile)
    if note:
        say(note)

    status = StatusLine(out, profile.loop.tick_hz, bundle.config.reasoning.max_new_tokens,
                        quiet=args.quiet)
    try:
        loop = build_loop(bundle, profile, stages, source, tokenizer,
                          LoopOptions(reasoning=not args.no_reasoning, frame_feed=True,
                                      observers=(status,)))
    except (MemoryError, RuntimeError) as e:    # "can't start new thread" under ulimit -v
        if not isinstance(e, MemoryError) and "thread" not in str(e):
            raise
        from runtime.prepare import memory_line
        return _err(f"{e}; {memory_line(bundle_dir)}")
    signals.attach(loop)
    try:
        return _run_loop(args, loop, profile, bundle, status, out, note)
    finally:
        loop.close()


def _run_loop(args, loop, profile, bundle, status, out: Out, note) -> int:
    from runtime.memory import MemoryBudgetError

    say = (lambda *a: None) if args.quiet else out.say
    log = None
    need = loop.memory_need()
    budget = profile.loop.memory_budget_mb
    say(f"memory: {need.describe()}; budget {budget:.0f} MB")
    if need.total_mb > budget:
        return _err(f"the bundle needs ~{need.total_mb:.0f} MB before arenas, over the "
                    f"{profile.name} profile's budget of {budget:g} MB")
    try:
        report = loop.start()
    except MemoryBudgetError as e:
        return _err(str(e))
    say(f"warm-up {report.warmup_s:.1f} s; resident {report.rss_after_mb:.0f} MB of "
        f"{budget:.0f} MB; tick {profile.loop.tick_hz:g} Hz, planning deadline "
        f"{profile.loop.planning_deadline_ms_p99:g} ms")
    if not report.first_frame:
        say(f"note: no frame from the source within {loop.options.first_frame_wait_s:g} s; ticking with "
            f"SAFE_STOP until frames arrive")
    try:
        if args.log:
            log = JsonLog(args.log)
            loop.add_observer(log)
    except OSError as e:
        return _err(f"--log {args.log}: {e}")
    rc = 0
    try:
        loop.run(ticks=args.ticks, seconds=args.seconds)
    except KeyboardInterrupt:           # a second signal, or one outside the handler
        _end(status)
        out.say("interrupted")
    except Exception as e:              # the loop itself handles stage and frame faults
        _end(status)
        _stderr(f"dsdrive-edge run: failed at tick {loop.summary.ticks}: {type(e).__name__}: {e}")
        rc = 1
    finally:
        _end(status)
        if log is not None:
            log.close()
    for line in loop.summary.lines():
        out.say(line)
    if out.lost:
        out.say(f"warning: stdout failed ({out.lost}); status lines after that were dropped")
    if note:
        out.say(f"(times measured on this host, not on a {profile.device.name})")
    return rc


def _end(status: StatusLine) -> None:
    try:
        status.end()
    except OSError:
        pass


def _stderr(text: str) -> None:
    try:
        print(text, file=sys.stderr, flush=True)
    except OSError:
        pass
