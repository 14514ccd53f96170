"""`dsdrive-edge run`: the real-time loop on a bundle, with a live status line. No torch.

Exit codes: 0 ok (also after SIGINT / Ctrl-C, SIGTERM or SIGHUP: the tick in progress completes,
then the summary), 2 a usage, profile, bundle, source or memory-budget error (one line, no
traceback), 1 a failure while running. runtime.run_bundle does the work.
SIGPIPE stays ignored (Python's default), so a closed pipe is an EPIPE error, not a death.
"""
from __future__ import annotations

import argparse
import contextlib
import sys

from cli.args import count
from runtime.loop import MAX_TICKS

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


def run_main(args) -> int:
    """Load, verify, warm up, then tick until --ticks/--seconds, the source's end, SIGINT
    (Ctrl-C) or SIGTERM."""
    from cli.args import open_source
    from runtime.console import Out, SignalStop
    from runtime.prepare import SetupError
    from runtime.run_bundle import RunRequest, run_bundle
    req = RunRequest(profile=args.profile, bundle=args.bundle, source=args.source,
                     reasoning=not args.no_reasoning, ticks=args.ticks, seconds=args.seconds,
                     log=args.log, quiet=args.quiet)
    signals = SignalStop().install()
    try:
        failure = run_bundle(req, open_source, Out(sys.stdout), signals)
    except SetupError as e:
        _stderr(f"dsdrive-edge run: {e}")
        return 2
    finally:
        signals.restore()
    if failure:
        _stderr(f"dsdrive-edge run: {failure}")
        return 1
    return 0


def _stderr(text: str) -> None:
    with contextlib.suppress(OSError):
        print(text, file=sys.stderr, flush=True)
