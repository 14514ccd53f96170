"""`dsdrive-edge train`: fit the waypoint, end and reasoning heads (a thin CLI layer).

Exit codes: 0 trained, checkpoint and report written; 2 a usage error (bad preset,
source, output path); 1 training could not finish (a source unreadable mid-way).
"""
from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

DESCRIPTION = ("Fit the projection llm_proj, the waypoint, end and reasoning heads with "
               "DSDrive's loss (L1 waypoints + CE answer + CE end, teacher-forced) on drives "
               "with ground truth, the vision encoder, Q-Former and backbone frozen (the "
               "Q-Former's outputs are computed once and cached under $DSDRIVE_EDGE_HOME/"
               "training). Writes a safetensors checkpoint in LMDrive's key names, which "
               "`quantize --weights lmdrive=FILE` reads, and FILE.json with held-out metrics.")


def add_train_parser(subparsers) -> argparse.ArgumentParser:
    from cli.args import MAX_ANSWERS, MAX_BATCH, MAX_FRAMES, MAX_STEPS, MAX_THREADS, add_preset, count
    from training.bridge import BridgeFitOptions as B
    from training.fit import FitOptions as F
    from training.train import DEFAULT_HOLDOUT, DEFAULT_SOURCES, FIT_SCHEDULE
    from training.train import TrainOptions as T
    per_preset = lambda i, unit: ", ".join(
        f"{p} {'none' if v[i] is None else f'{v[i]:g}{unit}'}" for p, v in FIT_SCHEDULE.items())
    p = subparsers.add_parser("train", help="fit the planning and reasoning heads",
                              description=DESCRIPTION)
    add_preset(p, T.preset)
    p.add_argument("--stage", choices=("heads", "perception"), default="heads",
                   help="heads (default): llm_proj and the heads on the frozen parts; "
                        "perception: the vision encoder, ln_vision and the Q-Former on the "
                        "synthetic world's truth (LMDrive's stage 1; training/perception.py)")
    p.add_argument("--stride", type=count(1, 1000), default=4,
                   help="perception: frames between training samples, 1..1000 (default: 4)")
    p.add_argument("--source", action="append", default=[], metavar="SPEC",
                   help="training drives (repeatable): synthetic:SEEDS (e.g. 0-3 or 0,2,5) or "
                        f"replay:DIR with poses in its measurements (default: "
                        f"{' '.join(DEFAULT_SOURCES)})")
    p.add_argument("--holdout", action="append", default=[], metavar="SPEC",
                   help=f"held-out drives for the report, never trained on (default: "
                        f"{' '.join(DEFAULT_HOLDOUT)})")
    p.add_argument("--out", required=True, metavar="FILE.safetensors",
                   help="checkpoint to write (the report goes beside it as FILE.json)")
    p.add_argument("--frames", type=count(8, MAX_FRAMES), default=None,
                   help=f"frames per synthetic drive, 10 Hz, 8..{MAX_FRAMES} (default: "
                        f"{T.frames}; perception: 400)")
    p.add_argument("--steps", type=count(1, MAX_STEPS), default=None,
                   help=f"optimizer steps, 1..{MAX_STEPS} (default per preset: "
                        f"{per_preset(0, '')})")
    p.add_argument("--batch", type=count(1, MAX_BATCH), default=None,
                   help=f"samples per step, 1..{MAX_BATCH} (default: {F.batch}; perception: 12)")
    p.add_argument("--lr", type=float, default=None,
                   help=f"peak learning rate (default: {F.lr:g}; perception: 3e-4)")
    p.add_argument("--minutes", type=float, default=None,
                   help="time budget of each of the two fits (llm_proj + planning heads, then "
                        "the reasoning head): the schedule shrinks to the steps that fit and "
                        f"fitting stops when spent (default per preset: {per_preset(1, ' min')})")
    p.add_argument("--planning-epochs", type=float, default=B.epochs,
                   help=f"passes over the training episodes when fitting llm_proj and the "
                        f"planning heads (default: {B.epochs:g})")
    p.add_argument("--answers", type=count(0, MAX_ANSWERS), default=T.answers,
                   help=f"held-out key frames whose answers are decoded, 0..{MAX_ANSWERS} "
                        f"(default: {T.answers})")
    p.add_argument("--threads", type=count(1, MAX_THREADS), default=None,
                   help=f"torch threads, 1..{MAX_THREADS} (default: {T.threads}; perception: 2)")
    return p


def _fail(msg: str, code: int) -> int:
    print(f"dsdrive-edge train: {msg}", file=sys.stderr)
    return code


def _resolve_numbers(args, TrainOptions) -> str | None:
    """The heads stage's defaults for the options left None (the perception stage has its
    own); the first problem with a number, or None."""
    from training.fit import FitOptions
    args.frames = TrainOptions.frames if args.frames is None else args.frames
    args.batch = FitOptions.batch if args.batch is None else args.batch
    args.lr = FitOptions.lr if args.lr is None else args.lr
    args.threads = TrainOptions.threads if args.threads is None else args.threads
    for name, v, lo in (("--frames", args.frames, 8), ("--batch", args.batch, 1),
                        ("--threads", args.threads, 1), ("--answers", args.answers, 0)):
        if v < lo:
            return f"{name} must be >= {lo}, got {v}"
    if args.steps is not None and args.steps < 1:
        return f"--steps must be >= 1, got {args.steps}"
    if not 0 < args.lr <= 1:
        return f"--lr must be in (0, 1], got {args.lr}"
    if args.minutes is not None and not 0 < args.minutes <= 24 * 60:
        return f"--minutes must be in (0, 1440], got {args.minutes}"
    if not 0 < args.planning_epochs <= 1000:
        return f"--planning-epochs must be in (0, 1000], got {args.planning_epochs}"
    return None


def train_main(args) -> int:
    if args.stage == "perception":
        from cli.perception_cmd import perception_main
        return perception_main(args)
    from edge.config import PRESETS
    from training.bridge import BridgeFitOptions
    from training.features import TrainingDataError, parse_sources
    from training.train import (DEFAULT_HOLDOUT, DEFAULT_SOURCES, TrainError, TrainOptions,
                                check_output, default_fit, result_lines, train)
    if args.preset not in PRESETS:
        return _fail(f"unknown preset {args.preset!r}; known: {', '.join(PRESETS)}", 2)
    problem = _resolve_numbers(args, TrainOptions)
    if problem:
        return _fail(problem, 2)
    sources = args.source or list(DEFAULT_SOURCES)
    holdout = args.holdout or list(DEFAULT_HOLDOUT)
    try:
        parse_sources(sources + holdout, args.frames)
        check_output(Path(args.out))
    except (TrainingDataError, TrainError) as e:
        return _fail(str(e), 2)
    fit = default_fit(args.preset, batch=args.batch, lr=args.lr)
    if args.steps is not None:
        fit = replace(fit, steps=args.steps)
    bridge = BridgeFitOptions(epochs=args.planning_epochs, time_budget_s=fit.time_budget_s)
    if args.minutes is not None:
        fit = replace(fit, time_budget_s=args.minutes * 60)
        bridge = replace(bridge, time_budget_s=args.minutes * 60)
    opts = TrainOptions(preset=args.preset, sources=sources, holdout=holdout,
                        out=Path(args.out), frames=args.frames, answers=args.answers,
                        threads=args.threads, fit=fit, bridge=bridge)
    from safetensors import SafetensorError
    from runtime.progress import Progress
    bar = Progress(sys.stderr, every_s=10.0, prog="dsdrive-edge train")
    try:
        result = train(opts, log=bar.log, status=bar.status)
    except TrainError as e:
        return _fail(str(e), 2)
    except TrainingDataError as e:
        return _fail(str(e), 1)
    except (OSError, SafetensorError) as e:     # the checkpoint or report cannot be written
        why = getattr(e, "strerror", None) or str(e).splitlines()[0]    # (a full disk, ulimit -f)
        return _fail(f"cannot write {args.out} or its report: {why}; nothing was left "
                     f"half-written", 1)
    for line in result_lines(result):
        print(line)
    return 0
