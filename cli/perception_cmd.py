"""`dsdrive-edge train --stage perception`: the arguments checked, then
training.perception_train.train_perception, then its held-out figures printed."""
from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

from cli.args import MAX_FRAMES, MAX_STEPS

MAX_SEEDS = 10_000


def _fail(msg: str, code: int = 2) -> int:
    print(f"dsdrive-edge train: {msg}", file=sys.stderr)
    return code


def _seeds(items: list[str], what: str) -> tuple[int, ...]:
    from training.features import parse_seeds
    seeds: list[int] = []
    for item in items:
        kind, sep, arg = item.partition(":")
        if kind != "synthetic" or not sep or not arg:
            raise ValueError(f"{what} {item!r}: the perception stage trains on "
                             f"synthetic:SEEDS (the world's truth), e.g. synthetic:10-39")
        seeds += parse_seeds(arg)
    if len(seeds) > MAX_SEEDS:
        raise ValueError(f"{what}: at most {MAX_SEEDS} seeds, got {len(seeds)}")
    return tuple(seeds)


def perception_main(args) -> int:
    from edge.config import PRESETS
    from training.perception_train import PerceptionTrainOptions, train_perception
    from training.train import TrainError
    if args.preset not in PRESETS:
        return _fail(f"unknown preset {args.preset!r}; known: {', '.join(PRESETS)}")
    d = PerceptionTrainOptions()
    try:
        seeds = _seeds(args.source, "--source") if args.source else d.seeds
        holdout = _seeds(args.holdout, "--holdout") if args.holdout else d.holdout
    except ValueError as e:
        return _fail(str(e))
    if set(seeds) & set(holdout):
        return _fail("--holdout seeds must not be training seeds")
    frames = args.frames if args.frames is not None else d.frames
    for name, v, lo, hi in (("--frames", frames, 8, MAX_FRAMES),
                            ("--stride", args.stride, 1, 1000), ("--batch", args.batch or 1, 1, 256),
                            ("--threads", args.threads or d.threads, 1, 256),
                            ("--steps", args.steps or 1, 1, MAX_STEPS)):
        if not lo <= v <= hi:
            return _fail(f"{name} must be in [{lo}, {hi}], got {v}")
    lr = d.fit.lr if args.lr is None else args.lr
    if not 0 < lr <= 1:
        return _fail(f"--lr must be in (0, 1], got {lr}")
    fit = replace(d.fit, batch=args.batch or d.fit.batch, lr=lr, steps=args.steps or d.fit.steps)
    opts = replace(d, preset=args.preset, seeds=seeds, holdout=holdout, frames=frames,
                   stride=args.stride, out=Path(args.out), fit=fit,
                   threads=args.threads or d.threads)
    from safetensors import SafetensorError
    from runtime.progress import Progress
    bar = Progress(sys.stderr, every_s=10.0, prog="dsdrive-edge train")
    try:
        report = train_perception(opts, log=bar.log, status=bar.status)
    except TrainError as e:
        return _fail(str(e))
    except (OSError, SafetensorError) as e:     # a full disk, ulimit -f, an unwritable folder
        why = str(e).splitlines()[0] if str(e) else type(e).__name__
        return _fail(f"cannot write {opts.out} or its checkpoint: {why}", 1)
    held = report.get("heldout") or {}
    print(f"held-out ({held.get('samples', 0)} samples): waypoint ADE {held.get('ade_probe_m')} m "
          f"from the Q-Former's tokens (constant velocity {held.get('ade_cv_m')} m); light "
          f"{held.get('light_acc')}, lane {held.get('lane_acc')}, bend {held.get('bend_acc')}, "
          f"lead gap error {held.get('lead_gap_mae_m')} m")
    print(f"checkpoint: {opts.out}  report: {opts.out.with_suffix('.json')}")
    return 0

