"""`train` end to end: sources -> cached frozen features (Q-Former outputs) -> llm_proj
and the planning heads fitted on whole episodes (training/bridge.py) -> the reasoning
head on the new backbone rows (training/fit.py) -> held-out metrics -> a safetensors
checkpoint in LMDrive's key names + a JSON report.

Library code: raises TrainError / TrainingDataError (one line); cli/train_cmd.py prints.
"""
from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from edge.config import DEFAULT_PRESET, get_preset
from edge.files import write_atomic
from training.bridge import BridgeFitOptions, fill_context, fit_bridge
from training.end_head import EndFitOptions, end_metrics, end_rows, fit_end_head
from training.features import cache_dir, load_samples, parse_sources
from training.fit import Dataset, FitOptions, fit

CHECKPOINT_FORMAT = "dsdrive-edge-heads"
TRAINED_PARTS = ("llm_proj", "waypoints_predictor", "end_predictor", "reasoning_head")
FROZEN_PARTS = ("query_tokens", "ln_vision", "Qformer")


class TrainError(ValueError):
    """train cannot run as asked (one-line message)."""


DEFAULT_SOURCES = ("synthetic:0-3",)      # training drives when none are given
DEFAULT_HOLDOUT = ("synthetic:1000",)     # held-out drives, never trained on
# The fit's schedule per preset when not given (`train --steps / --minutes`): optimizer
# steps and the fitting time budget in minutes (None: no budget).
FIT_SCHEDULE: dict[str, tuple[int, float | None]] = {
    "tiny": (120, None), "smol": (300, 10.0), "smol-lmdrive": (300, 10.0), "llama-1b": (120, 10.0)}


def default_fit(preset: str, **changes) -> FitOptions:
    """FitOptions with the preset's schedule (FIT_SCHEDULE), `changes` on top."""
    if preset not in FIT_SCHEDULE:
        raise TrainError(f"unknown preset {preset!r}; known: {', '.join(FIT_SCHEDULE)}")
    steps, minutes = FIT_SCHEDULE[preset]
    return replace(FitOptions(steps=steps, time_budget_s=None if minutes is None
                              else minutes * 60), **changes)


@dataclass
class TrainOptions:
    """What `train` fits. The defaults are the CLI's (cli/train_cmd.py reads them here)."""
    preset: str = DEFAULT_PRESET
    sources: list[str] = field(default_factory=lambda: list(DEFAULT_SOURCES))
    holdout: list[str] = field(default_factory=lambda: list(DEFAULT_HOLDOUT))
    out: Path = Path("heads.safetensors")
    frames: int = 400                 # per synthetic seed (10 Hz)
    answers: int = 20                 # held-out key frames decoded greedily
    fit: FitOptions | None = None     # the reasoning head; None: default_fit(preset)
    bridge: BridgeFitOptions = field(default_factory=BridgeFitOptions)   # llm_proj + planning
    end: EndFitOptions | None = field(default_factory=EndFitOptions)   # the end head refit
    threads: int = 1                  # torch threads


@dataclass
class TrainResult:
    checkpoint: Path
    report_path: Path
    report: dict
    losses: list[dict]


def report_path_for(out: Path) -> Path:
    return out.with_suffix(".json")


def is_ours(path: Path) -> bool:
    """A safetensors file this command wrote (its metadata says so)."""
    try:
        from safetensors import safe_open
        with safe_open(str(path), "pt") as f:
            return (f.metadata() or {}).get("format") == CHECKPOINT_FORMAT
    except Exception:
        return False


def check_output(out: Path) -> None:
    """Before any long work: the path is a .safetensors we may write (never overwrite a
    file we did not write), and its folder can be created."""
    if out.suffix != ".safetensors":
        raise TrainError(f"--out {out}: the checkpoint must end in .safetensors")
    if out.is_dir():
        raise TrainError(f"--out {out} is a directory")
    if out.exists() and not is_ours(out):
        raise TrainError(f"--out {out} exists and was not written by dsdrive-edge train; "
                         "refusing to overwrite it")
    rep = report_path_for(out)
    if rep.exists():
        try:
            ours = json.loads(rep.read_text()).get("format") == CHECKPOINT_FORMAT + "-report"
        except (OSError, ValueError, AttributeError):
            ours = False
        if not ours:
            raise TrainError(f"{rep} exists and was not written by dsdrive-edge train; "
                             "refusing to overwrite it")
    parent = out.parent if str(out.parent) else Path(".")
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise TrainError(f"--out {out}: cannot create its folder ({e.strerror})") from None
    if not os.access(parent, os.W_OK):
        raise TrainError(f"--out {out}: folder {parent} is not writable")


def save_checkpoint(model, out: Path, meta: dict) -> None:
    """The trained heads (LMDrive / DSDrive key names) as safetensors, written atomically."""
    from safetensors.torch import save_file
    state = {}
    for part in TRAINED_PARTS:
        for k, v in getattr(model, part).state_dict().items():
            state[f"{part}.{k}"] = v.detach().contiguous().clone()
    from edge.files import AtomicFile
    with AtomicFile(out) as tmp:          # created exclusively: never through a placed link
        save_file(state, str(tmp.path), metadata={"format": CHECKPOINT_FORMAT,
                                                  **{k: str(v) for k, v in meta.items()}})


def _check(opts: TrainOptions):
    """What train refuses before any work: (cfg, training drives, held-out drives)."""
    try:
        cfg = get_preset(opts.preset)
    except ValueError as e:
        raise TrainError(str(e)) from None
    check_output(Path(opts.out))
    train_drives = parse_sources(opts.sources, opts.frames)
    held_drives = parse_sources(opts.holdout, opts.frames)
    overlap = {d.tag for d in train_drives} & {d.tag for d in held_drives}
    if overlap:
        raise TrainError(f"held-out drive {sorted(overlap)[0]} is also a training drive")
    if opts.frames < 8:
        raise TrainError(f"--frames must be >= 8, got {opts.frames}")
    return cfg, train_drives, held_drives


def _samples(model, tokenizer, cfg, drives, log, status):
    """(training, held-out) DriveSamples lists from the frozen parts' cached features."""
    from edge.paths import home
    cache = cache_dir(home(), cfg, frozen_tag(model))
    use_onnx = cfg.name != "tiny"
    return tuple(load_samples(model, tokenizer, d, cache, use_onnx, log, status)
                 for d in drives)


def frozen_tag(model) -> str:
    """16 hex digits of the frozen parts' weights (vision encoder, ln_vision, Q-Former,
    query tokens): the feature cache is keyed by what computed it, not by a path."""
    import hashlib
    h = hashlib.sha256()
    for k, v in sorted(model.state_dict().items()):
        if k.split(".")[0] in ("visual_encoder", "ln_vision", "Qformer", "query_tokens"):
            h.update(k.encode())
            h.update(v.detach().float().numpy().tobytes())
    return h.hexdigest()[:16]


def _datasets(model, tokenizer, cfg, samples) -> tuple[Dataset, Dataset]:
    """(training, held-out) Datasets with the backbone rows of the current llm_proj."""
    max_answer, eos = cfg.reasoning.max_new_tokens, tokenizer.eos_id
    for s in samples:
        fill_context(model, s)
    return tuple(Dataset(s, tokenizer, max_answer, eos) for s in samples)


def _heldout_metrics(model, held: Dataset, tokenizer, answers: int) -> dict:
    """The report's `heldout`: planning metrics, teacher-forced accuracy on up to 64
    frames, decoded answers on `answers` key frames (seeded choice)."""
    from training.evaluate import answer_metrics, planning_metrics, teacher_forced_accuracy
    rng = np.random.default_rng(0)
    plan = planning_metrics(model, held)
    tf_idx = np.sort(rng.choice(len(held), min(len(held), 64), replace=False))
    tf_acc = teacher_forced_accuracy(model, held, tokenizer.bos_id, tf_idx)
    key = np.sort(rng.choice(len(held), min(len(held), answers), replace=False))
    decoded = answer_metrics(model, held, tokenizer, key) if answers > 0 else None
    return {"planning": plan, "teacher_forced_token_accuracy": tf_acc,
            "teacher_forced_frames": int(len(tf_idx)), "answers": decoded}


def _fit_all(model, tokenizer, cfg, opts: TrainOptions, fit_opts: FitOptions, samples,
             log, status):
    """llm_proj + planning heads on whole episodes, then the reasoning head on the new
    backbone rows -> (planning losses, reasoning losses, train / held Datasets, seconds)."""
    t0 = time.perf_counter()
    plan_losses = fit_bridge(model, samples[0], opts.bridge, progress=lambda s, n, l: status(
        f"planning step {s}/{n}  loss {l['total']:.3f} (wp {l['waypoints']:.3f} m, "
        f"end {l['end']:.3f})"))
    t_bridge = time.perf_counter() - t0
    log(f"fit llm_proj + planning heads: {len(plan_losses)} episode steps in {t_bridge:.0f} s, "
        f"waypoint L1 {plan_losses[0]['waypoints']:.3f} -> "
        f"{_last10(plan_losses)['waypoints']:.3f} m")
    data, held = _datasets(model, tokenizer, cfg, samples)
    t0 = time.perf_counter()
    losses = fit(model, data, tokenizer.bos_id, tokenizer.eos_id, fit_opts,
                 progress=lambda s, n, l: status(
                     f"reasoning step {s}/{n}  answer loss {l['answer']:.3f}"), planning=False)
    t_fit = time.perf_counter() - t0
    log(f"fit reasoning head: {len(losses)} steps in {t_fit:.0f} s, answer loss "
        f"{losses[0]['answer']:.3f} -> {_last10(losses)['answer']:.3f}")
    return plan_losses, losses, data, held, (t_bridge, t_fit)


def refit_end(model, cfg, opts: EndFitOptions | None, train_s, held_s, log, status) -> dict:
    """The end head fitted afresh on episode and one-frame rows (training.end_head), when
    opts is given; -> the held-out end-flag metrics at the loop's threshold (before and
    after when refitted)."""
    th = cfg.history.end_threshold
    held_rows = end_rows(model, held_s, lambda i, n: status(f"end rows: held-out episode {i}/{n}"))
    before = end_metrics(model, held_rows, th)
    if opts is None:
        return {"refit": False, "heldout": before}
    rows = end_rows(model, train_s, lambda i, n: status(f"end rows: episode {i}/{n}"))
    losses = fit_end_head(model, rows, opts, lambda s, n, l: status(
        f"end head step {s}/{n}  loss {l:.3f}"))
    after = end_metrics(model, held_rows, th)
    log(f"fit end head on {len(rows.end)} rows ({int(rows.single.sum())} one-frame): "
        f"held-out one-frame false fires {_pct(before['one_frame_false_fire'])} -> "
        f"{_pct(after['one_frame_false_fire'])}")
    return {"refit": True, "loss_first": losses[0], "loss_last": losses[-1],
            "heldout_before": before, "heldout": after}


def _pct(x) -> str:
    return "-" if x is None else f"{100 * x:.1f}%"


def _last10(losses: list[dict]) -> dict:
    return {k: float(np.mean([l[k] for l in losses[-10:]])) for k in losses[0]}


def _combined(plan: dict, reason: dict, fit_opts: FitOptions) -> dict:
    """The paper's loss from the two fits: planning (L1 + CE end) + lambda2 CE(answer)."""
    return {"total": plan["total"] + fit_opts.lambda_answer * reason["answer"],
            "waypoints": plan["waypoints"], "answer": reason["answer"], "end": plan["end"]}


def train(opts: TrainOptions, log: Callable[[str], None] = lambda m: None,
          status: Callable[[str], None] = lambda m: None, recipe: str | None = None
          ) -> TrainResult:
    """Fit the planning and reasoning heads of `opts.preset`; see the module docstring.
    recipe: a key stored in the checkpoint's metadata (training.default reuses on it)."""
    from edge.model.build import build_model, default_weights
    from quantize.pipeline import load_tokenizer
    t_all = time.perf_counter()
    cfg, train_drives, held_drives = _check(opts)
    fit_opts = opts.fit or default_fit(cfg.name)
    torch.set_num_threads(max(1, opts.threads))
    # the preset's default weights, the heads left seeded: a retrain starts afresh
    model, prov = build_model(cfg, replace(default_weights(cfg), lmdrive=None))
    tokenizer = load_tokenizer(None, cfg)
    t0 = time.perf_counter()
    train_s, held_s = _samples(model, tokenizer, cfg, (train_drives, held_drives), log, status)
    t_features = time.perf_counter() - t0
    log(f"samples: {sum(len(d.frame) for d in train_s)} training, "
        f"{sum(len(d.frame) for d in held_s)} held-out; features {t_features:.0f} s")

    plan_losses, losses, data, held, (t_bridge, t_fit) = _fit_all(
        model, tokenizer, cfg, opts, fit_opts, (train_s, held_s), log, status)
    t0 = time.perf_counter()
    end_report = refit_end(model, cfg, opts.end, train_s, held_s, log, status)
    t_end = time.perf_counter() - t0

    t0 = time.perf_counter()
    heldout = _heldout_metrics(model, held, tokenizer, opts.answers)
    heldout["end_flag"] = end_report
    t_eval = time.perf_counter() - t0
    meta = {"preset": cfg.name, "trained": ",".join(TRAINED_PARTS),
            "seeded": ",".join(FROZEN_PARTS) + ",visual_encoder",
            "data": " ".join(opts.sources) + f" ({opts.frames} frames each)",
            "backbone": prov["backbone"], "steps": len(losses)}
    if recipe is not None:
        meta["recipe"] = recipe
    save_checkpoint(model, Path(opts.out), meta)
    report = {
        "format": CHECKPOINT_FORMAT + "-report", "checkpoint": str(opts.out),
        "preset": cfg.name, "sources": opts.sources, "holdout": opts.holdout,
        "frames_per_drive": opts.frames, "samples": {"train": len(data), "holdout": len(held)},
        "fit": asdict(fit_opts), "bridge_fit": asdict(opts.bridge), "steps": len(losses),
        "planning_steps": len(plan_losses),
        "end_fit": asdict(opts.end) if opts.end else None,
        "loss": {"first": _combined(plan_losses[0], losses[0], fit_opts),
                 "last10_mean": _combined(_last10(plan_losses), _last10(losses), fit_opts)},
        "heldout": heldout, "weights": meta,
        "seconds": {"features": t_features, "fit_planning": t_bridge, "fit": t_fit,
                    "fit_end": t_end, "eval": t_eval,
                    "total": time.perf_counter() - t_all},
    }
    rep = report_path_for(Path(opts.out))
    write_atomic(rep, json.dumps(report, indent=2) + "\n")
    return TrainResult(Path(opts.out), rep, report, losses)


def result_lines(result) -> list[str]:
    """What `train` prints at the end: the held-out figures, the files and the time."""
    r = result.report
    plan, held = r["heldout"]["planning"], r["heldout"]
    ans = held["answers"] or {}
    return [f"held-out ({r['samples']['holdout']} frames): waypoint ADE {plan['ade_m']:.2f} m "
            f"(constant velocity {plan['cv_ade_m']:.2f} m, ratio {plan['ade_over_cv']:.2f}), "
            f"final-point p99 {plan['fde_p99_m']:.2f} m",
            f"answers: teacher-forced token accuracy {held['teacher_forced_token_accuracy']:.1%}"
            + (f", parse {ans['parse_rate']:.0%} of {ans['answers']}" if ans else ""),
            f"checkpoint: {result.checkpoint}  report: {result.report_path}  "
            f"({r['seconds']['total']:.0f} s)"]
