"""`dsdrive-edge train`: fit the waypoint, end and reasoning heads (a thin CLI layer).

Exit codes: 0 trained, checkpoint and report written; 2 a usage error (bad preset,
source, output path); 1 training could not finish (a source unreadable mid-way).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

DESCRIPTION = ("Fit the waypoint, end and reasoning heads with DSDrive's loss "
               "(L1 waypoints + CE answer + CE end, teacher-forced) on drives with ground "
               "truth, the vision encoder, Q-Former, projection and backbone frozen (their "
               "outputs are computed once and cached under $DSDRIVE_EDGE_HOME/training). "
               "Writes a safetensors checkpoint in LMDrive's key names, which "
               "`quantize --weights lmdrive=FILE` reads, and FILE.json with held-out metrics.")


def add_train_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser("train", help="fit the planning and reasoning heads",
                              description=DESCRIPTION)
    p.add_argument("--preset", default="smol", help="tiny | smol | llama-1b (default: smol)")
    p.add_argument("--source", action="append", default=[], metavar="SPEC",
                   help="training drives (repeatable): synthetic:SEEDS (e.g. 0-3 or 0,2,5) or "
                        "replay:DIR with poses in its measurements (default: synthetic:0-3)")
    p.add_argument("--holdout", action="append", default=[], metavar="SPEC",
                   help="held-out drives for the report, never trained on (default: "
                        "synthetic:1000)")
    p.add_argument("--out", required=True, metavar="FILE.safetensors",
                   help="checkpoint to write (the report goes beside it as FILE.json)")
    p.add_argument("--frames", type=int, default=400,
                   help="frames per synthetic drive, 10 Hz (default: 400)")
    p.add_argument("--steps", type=int, default=None, help="optimizer steps (default: 300 for "
                                                           "smol, 120 otherwise)")
    p.add_argument("--batch", type=int, default=16, help="samples per step (default: 16)")
    p.add_argument("--lr", type=float, default=1e-3, help="peak learning rate (default: 1e-3)")
    p.add_argument("--minutes", type=float, default=None,
                   help="fitting time budget: the schedule shrinks to the steps that fit and "
                        "fitting stops when spent (default: 10 for smol and larger, none "
                        "for tiny)")
    p.add_argument("--answers", type=int, default=20,
                   help="held-out key frames whose answers are decoded (default: 20)")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default: 1)")
    return p


class ProgressBar:
    """Plain-text progress on a stream: redrawn in place on a TTY, else one line every
    `every_s` seconds (logs stay readable)."""

    def __init__(self, out, every_s: float = 10.0):
        self.out, self.every_s = out, every_s
        self.tty = hasattr(out, "isatty") and out.isatty()
        self._last = 0.0
        self._open = False

    def status(self, msg: str) -> None:
        now = time.monotonic()
        if self.tty:
            self.out.write(f"\r\x1b[K{msg}")
            self._open = True
        elif now - self._last >= self.every_s or msg.startswith("step 1/"):
            self.out.write(msg + "\n")
            self._last = now
        else:
            return
        self.out.flush()

    def log(self, msg: str) -> None:
        if self._open:
            self.out.write("\r\x1b[K")
            self._open = False
        self.out.write(msg + "\n")
        self.out.flush()


def _fail(msg: str, code: int) -> int:
    print(f"dsdrive-edge train: {msg}", file=sys.stderr)
    return code


def train_main(args) -> int:
    from edge.config import PRESETS
    from training.features import TrainingDataError, parse_sources
    from training.fit import FitOptions
    from training.train import TrainError, TrainOptions, check_output, train
    if args.preset not in PRESETS:
        return _fail(f"unknown preset {args.preset!r}; known: {', '.join(PRESETS)}", 2)
    for name, v, lo in (("--frames", args.frames, 8), ("--batch", args.batch, 1),
                        ("--threads", args.threads, 1), ("--answers", args.answers, 0)):
        if v < lo:
            return _fail(f"{name} must be >= {lo}, got {v}", 2)
    if args.steps is not None and args.steps < 1:
        return _fail(f"--steps must be >= 1, got {args.steps}", 2)
    if not args.lr > 0:
        return _fail(f"--lr must be > 0, got {args.lr}", 2)
    if args.minutes is not None and not args.minutes > 0:
        return _fail(f"--minutes must be > 0, got {args.minutes}", 2)
    sources = args.source or ["synthetic:0-3"]
    holdout = args.holdout or ["synthetic:1000"]
    try:
        parse_sources(sources + holdout, args.frames)
        check_output(Path(args.out))
    except (TrainingDataError, TrainError) as e:
        return _fail(str(e), 2)
    steps = args.steps or (300 if args.preset == "smol" else 120)
    minutes = args.minutes if args.minutes is not None else (None if args.preset == "tiny"
                                                             else 10.0)
    opts = TrainOptions(preset=args.preset, sources=sources, holdout=holdout,
                        out=Path(args.out), frames=args.frames, answers=args.answers,
                        threads=args.threads,
                        fit=FitOptions(steps=steps, batch=args.batch, lr=args.lr,
                                       time_budget_s=None if minutes is None
                                       else minutes * 60))
    bar = ProgressBar(sys.stderr)
    try:
        result = train(opts, log=bar.log, status=bar.status)
    except TrainError as e:
        return _fail(str(e), 2)
    except TrainingDataError as e:
        return _fail(str(e), 1)
    r = result.report
    plan, held = r["heldout"]["planning"], r["heldout"]
    ans = held["answers"] or {}
    print(f"held-out ({r['samples']['holdout']} frames): waypoint ADE {plan['ade_m']:.2f} m "
          f"(constant velocity {plan['cv_ade_m']:.2f} m, ratio {plan['ade_over_cv']:.2f}), "
          f"final-point p99 {plan['fde_p99_m']:.2f} m")
    print(f"answers: teacher-forced token accuracy {held['teacher_forced_token_accuracy']:.1%}"
          + (f", parse {ans['parse_rate']:.0%} of {ans['answers']}" if ans else ""))
    print(f"checkpoint: {result.checkpoint}  report: {result.report_path}  "
          f"({r['seconds']['total']:.0f} s)")
    return 0
