"""Training samples: the frozen parts' outputs, computed once per drive and cached.

A sample is one frame the planning heads are trained on: the backbone's final-norm hidden
rows of the newest `context_frames` kept frames (the reasoning head's context, its last
row the hidden state the planning heads read), with the frame's targets. Samples are
taken on the history stride (history index 0, 4, 8, ...): those frames are the stable
prefix of the backbone's sequence, so every encoded frame is both a sample and context,
and one drive costs one encoder pass per 4 frames plus a 4-token cached backbone step.
History rules as the agent's (edge/history.py): a new history when the instruction
changes, when the frame before was an `end` frame (a trained end head resets there) and
past `max_frames`; notices follow the frame where they arrived.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from edge.config import TOKENS_PER_FRAME, ModelConfig
from edge.drive import waypoints_from_poses
from edge.history import History
from edge.model.dsdrive import SENSOR_INPUTS, DSDrive, pad_instruction
from edge.sensors import Frame, preprocess
from edge.teacher import teacher_text

FEATURES_VERSION = 1


class TrainingDataError(ValueError):
    """A training source that cannot be used (one-line message)."""


@dataclass
class DriveSpec:
    """One drive to read: a synthetic seed (`frames` long) or a replay directory."""
    kind: str                 # "synthetic" | "replay"
    arg: str                  # the seed or the directory
    frames: int = 0           # synthetic only

    @property
    def tag(self) -> str:
        if self.kind == "synthetic":
            return f"synthetic-{self.arg}-n{self.frames}"
        digest = hashlib.sha256(str(Path(self.arg).resolve()).encode()).hexdigest()[:12]
        return f"replay-{Path(self.arg).name}-{digest}"


def parse_seeds(text: str) -> list[int]:
    """'0-39' | '3' | '0,2,5-7' -> seeds (ValueError on anything else)."""
    seeds: list[int] = []
    for part in text.split(","):
        lo, sep, hi = part.strip().partition("-")
        if not lo.isdigit() or (sep and not hi.isdigit()):
            raise ValueError(f"bad seeds {text!r}: use N, N-M or a comma list of them")
        seeds.extend(range(int(lo), int(hi) + 1) if sep else [int(lo)])
    return seeds


def parse_sources(items: list[str], frames: int) -> list[DriveSpec]:
    """['synthetic:0-39', 'replay:DIR', ...] -> drives (TrainingDataError if bad)."""
    drives: list[DriveSpec] = []
    for item in items:
        kind, sep, arg = item.partition(":")
        if kind == "synthetic" and sep and arg:
            try:
                drives += [DriveSpec("synthetic", str(s), frames) for s in parse_seeds(arg)]
            except ValueError as e:
                raise TrainingDataError(str(e)) from None
        elif kind == "replay" and sep and arg:
            if not Path(arg).is_dir():
                raise TrainingDataError(f"replay directory {arg} not found")
            drives.append(DriveSpec("replay", arg))
        else:
            raise TrainingDataError(f"bad source {item!r}; use synthetic:SEEDS (e.g. 0-39) "
                                    "or replay:DIR")
    return drives


def read_drive(spec: DriveSpec, tick_hz: float = 10.0) -> tuple[list[Frame], np.ndarray]:
    """The drive's frames and their ground-truth waypoints [N, 5, 2] (from the poses)."""
    from edge.sources import ReplaySource, SourceError, SyntheticSource
    if spec.kind == "synthetic":
        src = SyntheticSource(seed=int(spec.arg), tick_hz=tick_hz)
        frames = [src.frame_at(i) for i in range(spec.frames)]
        wps = np.stack([src.waypoints_at(i) for i in range(spec.frames)])
        return frames, wps
    try:
        frames = list(ReplaySource(spec.arg, tick_hz=tick_hz))
    except SourceError as e:
        raise TrainingDataError(str(e)) from None
    if any(f.truth is None for f in frames):
        raise TrainingDataError(f"replay {spec.arg}: measurements without a pose (x, y, theta); "
                                "training needs the ground truth")
    poses = np.array([[f.truth.x, f.truth.y, f.truth.theta] for f in frames])
    wps = np.stack([waypoints_from_poses(poses, k, tick_hz) for k in range(len(frames))])
    return frames, wps


@dataclass
class DriveSamples:
    """The samples of one drive, stacked (C = context rows, padded with zeros)."""
    context: np.ndarray        # [N, C, D] float32 hidden rows, oldest first
    context_len: np.ndarray    # [N] int: real rows (4, 8, ... C)
    waypoints: np.ndarray      # [N, 5, 2] ground truth, m
    end: np.ndarray            # [N] bool
    speed: np.ndarray          # [N] m/s
    frame: np.ndarray          # [N] frame number in the drive
    answers: list[str]         # [N] teacher texts

    def save(self, path: Path) -> None:
        tmp = path.with_name(path.name + ".part.npz")
        np.savez(tmp, context=self.context, context_len=self.context_len,
                 waypoints=self.waypoints, end=self.end, speed=self.speed, frame=self.frame,
                 answers=np.array(json.dumps(self.answers)))
        os.replace(tmp, path)

    @staticmethod
    def load(path: Path) -> "DriveSamples":
        z = np.load(path, allow_pickle=False)
        return DriveSamples(z["context"], z["context_len"], z["waypoints"], z["end"],
                            z["speed"], z["frame"], json.loads(str(z["answers"])))


class FrameEncoder:
    """Frame + instruction -> frame tokens [4, D]: the frozen encoder stage, in PyTorch or
    (much faster on CPU for the full-size vision encoder) its exported fp32 ONNX graph."""

    def __init__(self, model: DSDrive, onnx_path: Path | None = None, threads: int = 2):
        self.model, self.session = model, None
        if onnx_path is not None:
            from runtime.stages import cpu_session
            self.session = cpu_session(onnx_path, threads)     # fixed shapes: one frame

    @torch.no_grad()
    def __call__(self, sensors: dict[str, np.ndarray], ids: np.ndarray,
                 mask: np.ndarray) -> torch.Tensor:
        if self.session is not None:
            out = self.session.run(None, {**sensors, "instruction_ids": ids,
                                          "instruction_mask": mask})[0]
            return torch.from_numpy(out[0])
        t = {k: torch.from_numpy(v) for k, v in sensors.items()}
        return self.model.encode_frame(t, torch.from_numpy(ids), torch.from_numpy(mask))[0]


def export_encoder(model: DSDrive, path: Path, example: dict[str, np.ndarray]) -> Path:
    """The encoder stage at fp32 ONNX (quantize's exporter, with its attention fusion) as
    `path` (a folder: encoder.onnx + its external data), written whole or not at all."""
    from quantize.export import export_stage
    from edge.contract import stage_specs
    from quantize.stages import EncoderStage
    tmp = path.with_name(path.name + ".part")
    shutil.rmtree(tmp, ignore_errors=True)
    export_stage(EncoderStage(model).eval(), stage_specs(model.cfg)["encoder"], example,
                 tmp / "encoder.onnx")
    os.replace(tmp, path)
    return path


@torch.no_grad()
def drive_samples(model: DSDrive, tokenizer, encode: FrameEncoder, frames: list[Frame],
                  waypoints: np.ndarray, seed: int = 0,
                  progress: Callable[[int, int], None] = lambda i, n: None) -> DriveSamples:
    """Run the frozen parts over one drive: one sample per strided frame."""
    cfg: ModelConfig = model.cfg
    h, bb, r = cfg.history, model.llm_model, cfg.reasoning
    hist = History(h)
    rng = np.random.default_rng(seed)
    k_cache, v_cache = bb.empty_cache(1, cfg.max_seq_len)
    past, rows, instr = 0, [], None
    out = {k: [] for k in ("context", "context_len", "waypoints", "end", "speed", "frame")}
    answers = []
    C = r.context_frames * TOKENS_PER_FRAME
    for i, frame in enumerate(frames):
        progress(i, len(frames))
        notice = tokenizer.encode(frame.notice) if frame.notice else None
        index, _ = hist.start_frame(frame.instruction, notice)
        if index == 0:
            instr = tokenizer.encode(frame.instruction)[:h.max_instruction_tokens]
            ids, mask = pad_instruction(instr, h.max_instruction_tokens)
            x = bb.embed_tokens(torch.tensor(instr))[None]
            _, k, v = bb.forward_cached(x, torch.tensor([0]), k_cache, v_cache)
            k_cache[:, :, :, :len(instr)], v_cache[:, :, :, :len(instr)] = k, v
            past, rows = len(instr), []
        hist.finish_frame(1.0 if frame.truth is not None and frame.truth.end else 0.0)
        if index % h.stride:
            continue                    # off the stride: never in the sequence past its tick
        sensors = preprocess(frame, rng)
        tokens = encode(sensors, ids, mask)                                  # [4, D]
        x = [tokens]
        if hist.notice_of(index):
            x.append(bb.embed_tokens(torch.tensor(hist.notice_of(index))))
        x = torch.cat(x)[None]
        if past + x.shape[1] > cfg.max_seq_len:
            continue                    # (cannot happen within max_frames; kept as a guard)
        hidden, k, v = bb.forward_cached(x, torch.tensor([past]), k_cache, v_cache)
        T = x.shape[1]
        k_cache[:, :, :, past:past + T], v_cache[:, :, :, past:past + T] = k, v
        past += T
        rows.append(hidden[0, :TOKENS_PER_FRAME])
        ctx = torch.cat(rows[-r.context_frames:]).numpy()                    # [c, D]
        padded = np.zeros((C, ctx.shape[1]), np.float32)
        padded[:len(ctx)] = ctx
        out["context"].append(padded)
        out["context_len"].append(len(ctx))
        out["waypoints"].append(waypoints[i])
        out["end"].append(bool(frame.truth.end))
        out["speed"].append(float(frame.speed))
        out["frame"].append(i)
        answers.append(teacher_text(frame.truth, frame.speed, waypoints[i], variant=i // 4))
    progress(len(frames), len(frames))
    return DriveSamples(np.stack(out["context"]), np.array(out["context_len"]),
                        np.stack(out["waypoints"]).astype(np.float32), np.array(out["end"]),
                        np.array(out["speed"], np.float32), np.array(out["frame"]), answers)


def cache_dir(home: Path, cfg: ModelConfig, weights_tag: str) -> Path:
    return home / "training" / f"features-v{FEATURES_VERSION}-{cfg.name}-{weights_tag}"


def load_samples(model: DSDrive, tokenizer, drives: list[DriveSpec], cache: Path,
                 encoder_onnx: bool, log: Callable[[str], None] = lambda m: None,
                 status: Callable[[str], None] = lambda m: None) -> list[DriveSamples]:
    """Samples of every drive, from the cache when there, else computed and cached."""
    cache.mkdir(parents=True, exist_ok=True)
    encode = None
    result = []
    for n, spec in enumerate(drives):
        path = cache / f"{spec.tag}.npz"
        if path.is_file():
            result.append(DriveSamples.load(path))
            continue
        frames, wps = read_drive(spec, tick_hz=10.0)
        if encode is None:
            encode = _encoder(model, tokenizer, frames[0], cache, encoder_onnx, log)
        t0 = time.perf_counter()
        label = f"drive {n + 1}/{len(drives)} ({spec.kind}:{spec.arg})"
        samples = drive_samples(model, tokenizer, encode, frames, wps,
                                progress=lambda i, k: status(f"{label} frame {i}/{k}"))
        samples.save(path)
        log(f"features: {label}, {len(samples.frame)} samples, "
            f"{time.perf_counter() - t0:.0f} s")
        result.append(samples)
    return result


def _encoder(model, tokenizer, frame, cache: Path, use_onnx: bool, log) -> FrameEncoder:
    if not use_onnx:
        return FrameEncoder(model)
    path = cache / "encoder"
    if not (path / "encoder.onnx").is_file():
        t0 = time.perf_counter()
        ids, mask = pad_instruction(tokenizer.encode(frame.instruction),
                                    model.cfg.history.max_instruction_tokens)
        example = {**preprocess(frame, np.random.default_rng(0)),
                   "instruction_ids": ids, "instruction_mask": mask}
        export_encoder(model, path, example)
        enc = FrameEncoder(model, path / "encoder.onnx")
        got = enc(*_split(example))
        want = FrameEncoder(model)(*_split(example))
        err = float((got - want).abs().max())
        if err > 1e-3 * max(1.0, float(want.abs().max())):
            shutil.rmtree(path)          # a folder (export_encoder): the next run re-exports
            raise TrainingDataError(f"exported encoder differs from PyTorch by {err:.2e}")
        log(f"features: encoder exported to ONNX ({time.perf_counter() - t0:.0f} s, "
            f"parity {err:.1e})")
        return enc
    return FrameEncoder(model, path / "encoder.onnx")


def _split(example: dict[str, np.ndarray]):
    sensors = {k: example[k] for k in SENSOR_INPUTS}
    return sensors, example["instruction_ids"], example["instruction_mask"]
