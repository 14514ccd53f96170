"""Training samples: the frozen parts' outputs, computed once per drive and cached.

A sample is one frame the heads are trained on: the Q-Former's output for it [4, 768]
(the frozen vision encoder, ln_vision and Q-Former; `llm_proj` is trained, so the cache
stops before it), its place in its history (episode, instruction, notices), and the
frame's targets. Samples are taken on the history stride (history index 0, 4, 8, ...):
those frames are the stable prefix of the backbone's sequence, so one causal backbone
pass over an episode [instruction][frame 0][frame 4]... gives every sample's hidden
rows exactly as the runtime computes them on that tick (training/bridge.py). One drive
costs one encoder pass per 4 frames. History rules as the agent's (edge/history.py): a
new history when the instruction changes, when the frame before was an `end` frame (a
trained end head resets there) and past `max_frames`; notices follow the frame where
they arrived.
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

from edge.config import ModelConfig
from world.truth import waypoints_from_poses
from edge.history import History
from edge.model.dsdrive import SENSOR_INPUTS, DSDrive, pad_instruction
from edge.sensors import Frame, preprocess
from world.teacher import teacher_text

FEATURES_VERSION = 2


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
        """The cache entry's name: of what the frames are, not where they are. Synthetic:
        seed, frames and the world's code (world/*.py); replay: every file's name, size and
        mtime plus the measurements' bytes (a directory replaced at the same path is new)."""
        if self.kind == "synthetic":
            return f"synthetic-{self.arg}-n{self.frames}-w{world_digest()}"
        h = hashlib.sha256()
        root = Path(self.arg)
        for p in sorted(root.rglob("*")):
            if p.is_file():
                st = p.stat()
                h.update(f"{p.relative_to(root)}:{st.st_size}:{st.st_mtime_ns}".encode())
                if p.suffix == ".json":
                    h.update(p.read_bytes()[:1 << 20])
        return f"replay-{root.name}-{h.hexdigest()[:12]}"


MAX_SEEDS = 10_000           # seeds one source may name (each is a drive to render)


def world_digest() -> str:
    """8 hex digits of the world's code: frames it renders differ when it changes."""
    import world
    h = hashlib.sha256()
    for p in sorted(Path(world.__file__).parent.glob("*.py")):
        h.update(p.read_bytes())
    return h.hexdigest()[:8]


def parse_seeds(text: str) -> list[int]:
    """'0-39' | '3' | '0,2,5-7' -> seeds (ValueError on anything else, or on more than
    MAX_SEEDS, checked before any list is made)."""
    seeds: list[int] = []
    for part in text.split(","):
        lo, sep, hi = part.strip().partition("-")
        if not lo.isdigit() or (sep and not hi.isdigit()) or len(lo) > 19 or len(hi) > 19:
            raise ValueError(f"bad seeds {text!r}: use N, N-M or a comma list of them")
        count = int(hi) - int(lo) + 1 if sep else 1
        if count < 1 or len(seeds) + count > MAX_SEEDS:
            raise ValueError(f"bad seeds {text!r}: a range of 1 to {MAX_SEEDS} seeds in all")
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


class _LazyFrame:
    """A synthetic frame whose instruction, notice, speed and truth are known at once and
    whose sensors are rendered on first use (only the strided frames ever are), and not
    kept past that frame: a drive's frames are not all in memory at once."""

    def __init__(self, src, i: int):
        self._src, self._i, self._frame = src, i, None
        _, self.truth, self.instruction, self.notice = src.scene_at(i)
        self.speed = float(self.truth.speed)
        self.timestamp = i / src.tick_hz

    def render(self) -> Frame:
        if self._frame is None:
            self._frame = self._src.frame_at(self._i)
        return self._frame


class _LazyDrive:
    """A synthetic drive's frames as a sequence, made one at a time in order (the source
    keeps its recent frames only)."""

    def __init__(self, src, n: int):
        self.src, self.n = src, n

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i: int) -> _LazyFrame:    # IndexError past the end ends iteration
        if not 0 <= i < self.n:
            raise IndexError(i)
        return _LazyFrame(self.src, i)


def read_drive(spec: DriveSpec, tick_hz: float = 10.0) -> tuple[list[Frame], np.ndarray]:
    """The drive's frames (synthetic ones lazily rendered) and their ground-truth waypoints
    [N, 5, 2] (from the poses)."""
    from world.source import ReplaySource, SourceError, SyntheticSource
    if spec.kind == "synthetic":
        src = SyntheticSource(seed=int(spec.arg), tick_hz=tick_hz)
        wps = np.stack([src.waypoints_at(i) for i in range(spec.frames)])
        return _LazyDrive(src, spec.frames), wps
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
    """The samples of one drive, stacked. `context` / `context_len` are the backbone's
    hidden rows of the newest kept frames (C rows, zero-padded), filled by
    training.bridge.fill_context for the current llm_proj; not cached."""
    bridge: np.ndarray         # [N, 4, H] float32 Q-Former output (before llm_proj)
    episode: np.ndarray        # [N] int: history number within the drive
    instructions: list[list[int]]   # per episode: instruction token ids
    notices: list[list[int]]   # [N] notice ids spliced after the sample's frame ([] none)
    waypoints: np.ndarray      # [N, 5, 2] ground truth, m
    end: np.ndarray            # [N] bool
    speed: np.ndarray          # [N] m/s
    frame: np.ndarray          # [N] frame number in the drive
    answers: list[str]         # [N] teacher texts
    context: np.ndarray | None = None       # [N, C, D]
    context_len: np.ndarray | None = None   # [N] int: real rows (4, 8, ... C)

    def save(self, path: Path) -> None:
        from edge.files import AtomicFile
        lists = {"instructions": self.instructions, "notices": self.notices,
                 "answers": self.answers}
        with AtomicFile(path) as tmp, open(tmp.path, "wb") as f:
            np.savez(f, bridge=self.bridge, episode=self.episode, waypoints=self.waypoints,
                     end=self.end, speed=self.speed, frame=self.frame,
                     lists=np.array(json.dumps(lists)))

    @staticmethod
    def load(path: Path) -> "DriveSamples":
        z = np.load(path, allow_pickle=False)
        lists = json.loads(str(z["lists"]))
        return DriveSamples(z["bridge"], z["episode"], lists["instructions"], lists["notices"],
                            z["waypoints"], z["end"], z["speed"], z["frame"], lists["answers"])


class FrameEncoder:
    """Frame + instruction -> the Q-Former's output [4, H], in PyTorch or (much faster on
    CPU for the full-size vision encoder) its exported fp32 ONNX graph."""

    def __init__(self, model: DSDrive, onnx_path: Path | None = None, threads: int = 2):
        from quantize.stages import EncoderStage
        self.module, self.session = EncoderStage(model, project=False).eval(), None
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
        t = [torch.from_numpy(sensors[k]) for k in SENSOR_INPUTS]
        return self.module(*t, torch.from_numpy(ids), torch.from_numpy(mask))[0]


def export_encoder(model: DSDrive, path: Path, example: dict[str, np.ndarray]) -> Path:
    """The encoder stage without llm_proj (EncoderStage(project=False)) at fp32 ONNX
    (quantize's exporter, with its attention fusion; the stage's inputs, one output
    `bridge` [1, 4, H]) as `path` (a folder: encoder.onnx + its external data), written
    whole or not at all."""
    from dataclasses import replace
    from edge.contract import TensorSpec, stage_specs
    from quantize.export import export_stage
    from quantize.stages import EncoderStage
    spec = stage_specs(model.cfg)["encoder"]
    out = TensorSpec("bridge", "float32", (1, 4, model.cfg.qformer.hidden))
    tmp = path.with_name(path.name + ".part")
    shutil.rmtree(tmp, ignore_errors=True)
    export_stage(EncoderStage(model, project=False).eval(), replace(spec, outputs=(out,)),
                 example, tmp / "encoder.onnx")
    os.replace(tmp, path)
    return path


@torch.no_grad()
def drive_samples(model: DSDrive, tokenizer, encode: FrameEncoder, frames: list[Frame],
                  waypoints: np.ndarray, seed: int = 0,
                  progress: Callable[[int, int], None] = lambda i, n: None) -> DriveSamples:
    """Run the frozen parts over one drive: one sample per strided frame."""
    h = model.cfg.history
    hist = History(h)
    rng = np.random.default_rng(seed)
    out = {k: [] for k in ("bridge", "episode", "waypoints", "end", "speed", "frame")}
    instructions, notices, answers = [], [], []
    for i, frame in enumerate(frames):
        progress(i, len(frames))
        notice = tokenizer.encode(frame.notice) if frame.notice else None
        index, _ = hist.start_frame(frame.instruction, notice)
        if index == 0:
            instr = tokenizer.encode(frame.instruction)[:h.max_instruction_tokens]
            ids, mask = pad_instruction(instr, h.max_instruction_tokens)
            instructions.append(list(instr))
        hist.finish_frame(1.0 if frame.truth is not None and frame.truth.end else 0.0)
        if index % h.stride:
            continue                    # off the stride: never in the sequence past its tick
        real = frame if isinstance(frame, Frame) else frame.render()
        out["bridge"].append(encode(preprocess(real, rng, model.cfg.vision), ids, mask).numpy())
        out["episode"].append(len(instructions) - 1)
        notices.append(list(hist.notice_of(index) or []))
        out["waypoints"].append(waypoints[i])
        out["end"].append(bool(frame.truth.end))
        out["speed"].append(float(frame.speed))
        out["frame"].append(i)
        answers.append(teacher_text(frame.truth, frame.speed, waypoints[i], variant=i // 4))
    progress(len(frames), len(frames))
    return DriveSamples(np.stack(out["bridge"]).astype(np.float32), np.array(out["episode"]),
                        instructions, notices,
                        np.stack(out["waypoints"]).astype(np.float32), np.array(out["end"]),
                        np.array(out["speed"], np.float32), np.array(out["frame"]), answers)


def cache_dir(home: Path, cfg: ModelConfig, weights_tag: str) -> Path:
    return home / "training" / f"features-v{FEATURES_VERSION}-{cfg.name}-{weights_tag}"


def load_samples(model: DSDrive, tokenizer, drives: list[DriveSpec], cache: Path,
                 encoder_onnx: bool, log: Callable[[str], None] = lambda m: None,
                 status: Callable[[str], None] = lambda m: None) -> list[DriveSamples]:
    """Samples of every drive, from the cache when there, else computed and cached."""
    cache.mkdir(parents=True, exist_ok=True)
    encode, result = None, []
    for n, spec in enumerate(drives):
        path = cache / f"{spec.tag}.npz"
        if path.is_file():
            try:
                result.append(DriveSamples.load(path))
                continue
            except Exception as e:        # truncated, corrupt, an older layout
                log(f"features: cache entry {path.name} is unreadable "
                    f"({type(e).__name__}: {str(e).splitlines()[0][:120] if str(e) else ''}); "
                    f"recomputing it")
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
        real = frame if isinstance(frame, Frame) else frame.render()
        example = {**preprocess(real, np.random.default_rng(0), model.cfg.vision),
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
