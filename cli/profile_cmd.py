"""`dsdrive-edge profile`: drive the run loop on a bundle and verify it against a profile.

Exit codes: 0 every target holds, 1 a target is missed, 2 a usage, profile or bundle
error, or an output path refused up front or whose write failed at the end (one line).
runtime.profile_bundle does the work. No torch.
"""
from __future__ import annotations

import sys

from cli.args import count
from runtime.stats import MAX_PROFILED_TICKS as MAX_TICKS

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


def profile_main(args) -> int:
    from cli.args import open_source
    from runtime.prepare import SetupError
    from runtime.profile_bundle import ProfileRequest, profile_bundle
    req = ProfileRequest(profile=args.profile, bundle=args.bundle, source=args.source,
                         reasoning=not args.no_reasoning, ticks=args.ticks,
                         warmup_ticks=args.warmup_ticks,
                         allowance_reference=args.allowance_reference,
                         report=args.report, trace=args.trace, plots=args.plots)
    log = lambda msg: print(msg, file=sys.stderr, flush=True)   # progress off stdout
    try:
        result = profile_bundle(req, open_source, log)
    except SetupError as e:
        print(f"dsdrive-edge profile: {e}", file=sys.stderr)
        return 2
    print(result.table)
    if result.failed:
        print(f"dsdrive-edge profile: {'; '.join(result.failed)}", file=sys.stderr)
        return 2
    return 0 if result.passed else 1
