"""`quantize` as one library call: the bundle a request asks for, with the preset's default
trained heads when they apply (trained once per home, training/default.py) and a re-run
that keeps an up-to-date bundle (`--reuse`, the manifest's build key).

`resolve(request)` checks everything before any work and raises RequestError (one line);
`quantize_job(request, progress)` builds, or keeps, the bundle. It lives in training, not
quantize, because the default heads are trained here.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

from edge.config import DEFAULT_PRESET, PRESETS, get_preset
from edge.model.build import WeightSources, default_weights, shipped_weights
from quantize.pipeline import BuildResult, QuantizeOptions
from quantize.precision import DEFAULT_SPEC, INT4_METHODS, parse_precision

MAX_FRAMES_ARG = 10_000        # --eval-frames / --eval-instructions / --calib-frames


class RequestError(ValueError):
    """An argument refused before any work (one line)."""


@dataclass(frozen=True)
class QuantizeRequest:
    """The command's options as given (strings, as typed; resolve() parses them)."""
    preset: str = DEFAULT_PRESET
    weights: tuple[str, ...] = ()             # PART=SOURCE items
    precision: str = DEFAULT_SPEC
    target: str | None = None                 # None: this host's (edge.targets)
    backend: str | None = None                # STAGE=BACKEND items: fixed, not timed
    out: str | None = None                    # None: the default place for the preset / mix
    workdir: str | None = None
    max_waypoint_error: float | None = None   # m
    eval_frames: int = QuantizeOptions.eval_frames
    eval_instructions: int = QuantizeOptions.eval_episodes
    calib_frames: int = QuantizeOptions.calib_frames
    reason_tokens: int = QuantizeOptions.reason_tokens   # 1..128; at most the preset's budget is used
    int4_method: str = QuantizeOptions.int4_method   # quantize.precision.INT4_METHODS
    heads: str = "trained"                    # trained | seeded
    reuse: bool = False


@dataclass(frozen=True)
class JobResult:
    out: Path
    kept: bool                                # True: --reuse found it up to date
    build: BuildResult | None = None          # None when kept


def out_dir(req: QuantizeRequest) -> Path:
    """--out, else the default bundle (default preset and mix), else bundles/<preset>-<mix>."""
    from edge.paths import default_bundle_dir, home
    if req.out:
        return Path(req.out)
    if req.preset == DEFAULT_PRESET and req.precision == DEFAULT_SPEC:
        return default_bundle_dir()
    tag = req.precision.replace(",", "_").replace("=", "-")
    return home() / "bundles" / f"{req.preset}-{tag}"


def resolve(req: QuantizeRequest) -> tuple[QuantizeOptions, bool]:
    """(the pipeline's options, whether the default heads must be trained first).
    RequestError for the preset, precision, weights, backends, counts, --out, --workdir."""
    from edge.targets import host_target
    from quantize.bundle_writer import BundleWriteError, check_out_dir
    from quantize.target import parse_backends
    from quantize.workdir import check_workdir
    if req.preset not in PRESETS:
        raise RequestError(f"unknown preset {req.preset!r}; known: {', '.join(PRESETS)}")
    target = req.target or host_target()
    try:
        precision = parse_precision(req.precision)
        weights = WeightSources.parse(list(req.weights)) if req.weights else None
        backends = parse_backends(req.backend, target)
    except ValueError as e:            # PrecisionError, a bad --weights or --backend item
        raise RequestError(str(e)) from None
    if req.int4_method not in INT4_METHODS:
        raise RequestError(f"--int4-method must be one of {', '.join(INT4_METHODS)}, "
                           f"got {req.int4_method!r}")
    for n, v in (("--eval-frames", req.eval_frames), ("--eval-instructions", req.eval_instructions),
                 ("--calib-frames", req.calib_frames)):
        if not 1 <= v <= MAX_FRAMES_ARG:
            bound = ">= 1" if v < 1 else f"at most {MAX_FRAMES_ARG}"
            raise RequestError(f"{n} must be {bound}, got {v}")
    most = max(p.reasoning.max_new_tokens for p in PRESETS.values())
    if not 1 <= req.reason_tokens <= most:      # the pipeline clamps to the preset's budget
        raise RequestError(f"--reason-tokens must be in 1..{most} (the longest answer budget), "
                           f"got {req.reason_tokens}")
    if req.max_waypoint_error is not None and not 0 <= req.max_waypoint_error <= 1000:
        raise RequestError(f"--max-waypoint-error must be a finite number of metres in "
                           f"[0, 1000], got {req.max_waypoint_error}")
    out, workdir = out_dir(req), Path(req.workdir) if req.workdir else None
    try:
        check_out_dir(out)              # before a minute of export, not after
        if workdir is not None:
            check_workdir(workdir, out)
    except BundleWriteError as e:
        raise RequestError(str(e)) from None
    opts = QuantizeOptions(preset=req.preset, weights=weights, precision=precision, out=out,
                           workdir=workdir, eval_episodes=req.eval_instructions,
                           eval_frames=req.eval_frames, calib_frames=req.calib_frames,
                           reason_tokens=req.reason_tokens, int4_method=req.int4_method,
                           max_waypoint_error=req.max_waypoint_error, target=target,
                           backends=backends)
    return _with_default_heads(req, opts)


def _with_default_heads(req: QuantizeRequest, opts: QuantizeOptions) -> tuple[QuantizeOptions, bool]:
    """With no --weights: --heads seeded leaves the heads at their seeded init; --heads
    trained gives the heads the repository ships for the preset, else its recipe's
    (trained once per home; True when they must be trained now). Else opts unchanged."""
    from training.default import RECIPES, default_heads_path, recipe_key, stored_recipe
    if req.weights:
        return opts, False
    if req.heads == "seeded":
        w = replace(default_weights(get_preset(opts.preset)), lmdrive=None)
        return replace(opts, weights=w), False
    if "lmdrive" in shipped_weights(opts.preset) or opts.preset not in RECIPES:
        return opts, False
    path = default_heads_path(opts.preset)
    ready = stored_recipe(path) == recipe_key(RECIPES[opts.preset])
    w = replace(default_weights(get_preset(opts.preset)), lmdrive=str(path))
    return replace(opts, weights=w), not ready


def up_to_date(opts: QuantizeOptions) -> bool:
    """The bundle at opts.out is ours, loads and verifies, and was built from the same
    key (quantize.build_key)."""
    from quantize.build_key import build_key
    from runtime.bundle import BundleError, load_bundle
    try:
        bundle = load_bundle(Path(opts.out))
    except (BundleError, OSError):
        return False
    return (bundle.manifest.get("build") or {}).get("key") == build_key(opts)["key"]


def quantize_job(req: QuantizeRequest, progress) -> JobResult:
    """Resolve, keep an up-to-date bundle (--reuse), train the default heads when needed,
    build. progress: a runtime.progress.Progress. Raises RequestError, QuantizeError,
    CheckpointError, TrainError, TrainingDataError (one line each)."""
    from quantize.pipeline import build_bundle
    from training.default import default_heads
    opts, needs_training = resolve(req)
    if req.reuse and not needs_training and up_to_date(opts):
        return JobResult(out=Path(opts.out), kept=True)
    if needs_training:
        _, trained = default_heads(opts.preset, progress.log, progress.status)
        if trained is not None:
            plan = trained.report["heldout"]["planning"]
            progress.log(f"heads: held-out waypoint ADE {plan['ade_m']:.2f} m (constant "
                         f"velocity {plan['cv_ade_m']:.2f} m); report {trained.report_path}")
    return JobResult(out=Path(opts.out), kept=False, build=build_bundle(opts, progress))
