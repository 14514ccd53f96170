"""`dsdrive-edge quantize`: export the model in stages, quantize, report, write a bundle.

Exit codes: 0 written and verified; 2 a usage error (bad preset / precision / weights / --out
/ --workdir / a number out of range), refused before any work;
1 quantize could not make the bundle (export, accuracy over --max-waypoint-error, write).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from cli.args import UsageError

DESCRIPTION = ("Export the DSDrive model in four stages (encoder, backbone, plan_heads, "
               "reason), quantize each to its precision, measure accuracy against the fp32 "
               "PyTorch reference and write a verified bundle. With no arguments: the "
               "default bundle (smol, default precision mix) where `run` looks for it.")
PRECISION_HELP = ("a mix (fp32 | int8 | int4 | default) and/or STAGE=PRECISION items, "
                  "comma-separated, e.g. 'int8', 'default,backbone=int4', "
                  "'encoder=int8,reason=fp32' (default: default)")
MAX_FRAMES_ARG = 10_000        # --eval-frames / --eval-instructions / --calib-frames


def add_quantize_parser(subparsers) -> argparse.ArgumentParser:
    from cli.args import add_preset
    from edge.targets import TARGETS, host_target
    from quantize.pipeline import QuantizeOptions as Q
    from quantize.precision import DEFAULT_SPEC
    p = subparsers.add_parser("quantize", help="export + quantize the model into a bundle",
                              description=DESCRIPTION)
    add_preset(p, Q.preset)
    p.add_argument("--weights", action="append", default=[], metavar="PART=SOURCE",
                   help="weight source per part (repeatable): backbone=smollm2|FILE.gguf|HF_DIR, "
                        "vision=FILE, lmdrive=FILE, reasoning=FILE (default: the preset's)")
    p.add_argument("--precision", default=DEFAULT_SPEC, metavar="SPEC", help=PRECISION_HELP)
    p.add_argument("--target", default=host_target(), choices=list(TARGETS),
                   help="the device class the bundle is for: x86-cpu (OpenVINO for the stages "
                        "where it measures faster on this host, onnxruntime for the rest) or "
                        "orin (onnxruntime, TensorRT / CUDA) (default: this host's, "
                        f"{host_target()})")
    p.add_argument("--backend", metavar="STAGE=BACKEND", default=None,
                   help="fix stages' backends instead of timing them, comma-separated, e.g. "
                        "'encoder=onnxruntime,backbone=openvino'")
    p.add_argument("--out", metavar="DIR", help=f"bundle directory (default: the default bundle "
                                                f"for {Q.preset}, bundles/<preset>-<mix> "
                                                f"otherwise)")
    p.add_argument("--workdir", metavar="DIR",
                   help="keep every stage's outputs here (fp32/, fused/ and quantized/ graphs, "
                        "report.json) so a failing stage can be opened (default: a temporary "
                        "directory, removed)")
    p.add_argument("--max-waypoint-error", type=float, metavar="METRES",
                   help="fail (and write nothing) when the waypoint error p99 exceeds this")
    p.add_argument("--eval-frames", type=int, default=Q.eval_frames, metavar="N",
                   help=f"evaluation frames per instruction (default: {Q.eval_frames})")
    p.add_argument("--eval-instructions", type=int, default=Q.eval_episodes, metavar="N",
                   help=f"evaluation instructions (default: {Q.eval_episodes})")
    p.add_argument("--calib-frames", type=int, default=Q.calib_frames, metavar="N",
                   help=f"static int8 calibration frames (default: {Q.calib_frames})")
    p.add_argument("--heads", choices=("trained", "seeded"), default="trained",
                   help="with no --weights: 'trained' gives the preset's default trained "
                        "heads (trained once per $DSDRIVE_EDGE_HOME with `dsdrive-edge train`'s "
                        "recipe for it, then reused; presets without a recipe stay seeded), "
                        "'seeded' leaves the heads at their seeded init (default: trained)")
    p.add_argument("--reuse", action="store_true",
                   help="when --out already holds a bundle of ours built from the same "
                        "options, weights and code (its manifest's build key), keep it and "
                        "stop (a `make demo` re-run)")
    p.add_argument("--quiet", action="store_true", help="print the summary only")
    return p


def _out_dir(args, preset: str) -> Path:
    from edge.config import DEFAULT_PRESET
    from edge.paths import default_bundle_dir, home
    from quantize.precision import DEFAULT_SPEC
    if args.out:
        return Path(args.out)
    if preset == DEFAULT_PRESET and args.precision == DEFAULT_SPEC:
        return default_bundle_dir()
    tag = args.precision.replace(",", "_").replace("=", "-")
    return home() / "bundles" / f"{preset}-{tag}"


def _options(args):
    """QuantizeOptions from the arguments; UsageError when they are refused (before any
    work: the preset, precision, weights, counts, --out and --workdir)."""
    from edge.config import PRESETS
    from edge.model.build import WeightSources
    from quantize.bundle_writer import BundleWriteError, check_out_dir
    from quantize.pipeline import QuantizeOptions
    from quantize.precision import parse_precision
    from quantize.target import parse_backends
    from quantize.workdir import check_workdir
    if args.preset not in PRESETS:
        raise UsageError(f"unknown preset {args.preset!r}; known: {', '.join(PRESETS)}")
    try:
        precision = parse_precision(args.precision)
        weights = WeightSources.parse(args.weights) if args.weights else None
        backends = parse_backends(args.backend, args.target)
    except ValueError as e:            # PrecisionError, a bad --weights or --backend item
        raise UsageError(str(e)) from None
    for n, v in (("--eval-frames", args.eval_frames), ("--eval-instructions", args.eval_instructions),
                 ("--calib-frames", args.calib_frames)):
        if not 1 <= v <= MAX_FRAMES_ARG:
            bound = ">= 1" if v < 1 else f"at most {MAX_FRAMES_ARG}"
            raise UsageError(f"{n} must be {bound}, got {v}")
    if args.max_waypoint_error is not None and not 0 <= args.max_waypoint_error <= 1000:
        raise UsageError(f"--max-waypoint-error must be a finite number of metres in "
                         f"[0, 1000], got {args.max_waypoint_error}")
    out = _out_dir(args, args.preset)
    workdir = Path(args.workdir) if args.workdir else None
    try:
        check_out_dir(out)              # before a minute of export, not after
        if workdir is not None:
            check_workdir(workdir, out)
    except BundleWriteError as e:
        raise UsageError(str(e)) from None
    return QuantizeOptions(preset=args.preset, weights=weights, precision=precision, out=out,
                           workdir=workdir, eval_episodes=args.eval_instructions,
                           eval_frames=args.eval_frames, calib_frames=args.calib_frames,
                           max_waypoint_error=args.max_waypoint_error, target=args.target,
                           backends=backends)


def _with_heads(opts, path: Path):
    """opts with the preset's default weights plus the trained heads at path."""
    from dataclasses import replace
    from edge.config import get_preset
    from edge.model.build import default_weights
    w = replace(default_weights(get_preset(opts.preset)), lmdrive=str(path))
    return replace(opts, weights=w)


def _trained_heads(args, opts):
    """(opts, needs_training): with the default trained heads when they apply (no
    --weights, --heads trained: the heads the repository ships for the preset, else its
    recipe's, trained once per home), with seeded heads for --heads seeded, else opts
    unchanged."""
    from dataclasses import replace
    from edge.config import get_preset
    from edge.model.build import default_weights, shipped_weights
    from training.default import RECIPES, default_heads_path, recipe_key, stored_recipe
    if not args.weights and args.heads == "seeded":
        w = replace(default_weights(get_preset(opts.preset)), lmdrive=None)
        return replace(opts, weights=w), False
    if args.weights or args.heads != "trained" or "lmdrive" in shipped_weights(opts.preset) \
            or opts.preset not in RECIPES:
        return opts, False
    path = default_heads_path(opts.preset)
    ready = stored_recipe(path) == recipe_key(RECIPES[opts.preset])
    return _with_heads(opts, path), not ready


def _up_to_date(opts) -> bool:
    """The bundle at opts.out is ours, loads and verifies, and was built from the same
    key (quantize.build_key)."""
    from quantize.build_key import build_key
    from runtime.bundle import BundleError, load_bundle
    try:
        bundle = load_bundle(Path(opts.out))
    except (BundleError, OSError):
        return False
    return (bundle.manifest.get("build") or {}).get("key") == build_key(opts)["key"]


def _train_heads(opts, quiet: bool) -> None:
    """Train the preset's default heads (TrainError / TrainingDataError on failure)."""
    from runtime.progress import Progress
    from training.default import default_heads
    bar = Progress(sys.stdout, quiet, every_s=10.0, prog="dsdrive-edge quantize")
    _, result = default_heads(opts.preset, bar.log, bar.status)
    if result is not None and not quiet:
        plan = result.report["heldout"]["planning"]
        bar.log(f"heads: held-out waypoint ADE {plan['ade_m']:.2f} m (constant velocity "
                f"{plan['cv_ade_m']:.2f} m); report {result.report_path}")


def quantize_main(args) -> int:
    err = sys.stderr
    try:
        opts = _options(args)
        opts, needs_training = _trained_heads(args, opts)
    except UsageError as e:
        print(f"dsdrive-edge quantize: {e}", file=err)
        return 2
    from edge.weights.checkpoint import CheckpointError
    from quantize.pipeline import BackendChoiceError, QuantizeError, build_bundle
    from training.features import TrainingDataError
    from training.train import TrainError
    if args.reuse and not needs_training and _up_to_date(opts):
        print(f"bundle: {opts.out} is up to date (same options, weights and code); kept")
        return 0
    t0 = time.perf_counter()
    try:
        if needs_training:
            _train_heads(opts, args.quiet)
        from runtime.progress import Progress
        result = build_bundle(opts, Progress(sys.stdout, args.quiet,
                                             prog="dsdrive-edge quantize"))
    except (QuantizeError, CheckpointError, TrainError, TrainingDataError) as e:
        print(f"\ndsdrive-edge quantize: {e}", file=err)
        return 2 if isinstance(e, BackendChoiceError) else 1
    from quantize.report import format_reports
    print()
    from quantize.summary import summary_table
    print(summary_table(result))
    print()
    print(format_reports({f"--precision {args.precision}": result.report}))
    print()
    print(f"bundle: {result.out}  ({time.perf_counter() - t0:.0f} s; "
          f"`dsdrive-edge inspect {result.out}` shows the manifest)")
    return 0
