"""The perception stage's data: synthetic frames rendered once, preprocessed as the runtime
does, and stored with their targets in memory-mapped arrays (no torch here).

One cache directory per (seeds, frames, stride, vision grid, code version): `meta.json`
and one .npy per field. Views are stored as the u8 pixels the preprocessing normalised
(exact: v = u8 * scale + bias is the kernel's own float32 arithmetic), the LiDAR as the
preprocessed points (shuffled, rotated; float16, the first 32768) with their count.
~0.5 MB a sample. Targets come from the truth only (world.truth): boxes on the BEV grid,
the light, lane, bend, lead car, speed and waypoints.
"""
from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from edge.config import FRONT_SIZE, N_WAYPOINTS, SIDE_SIZE, ModelConfig
from edge.files import write_atomic
from edge.model.dsdrive import pad_instruction
from edge.sensors import (_PIXEL_BIAS, _PIXEL_SCALE, VIEWS, preprocess_image,
                          preprocess_lidar)
from world.road import curvature_sign
from world.truth import LIGHT_STATES, DriveTruth

LIDAR_KEEP = 32768           # preprocessed points kept a sample (the world's sweeps: ~22k)
DET_CHANNELS = 8             # obj, dx, dy (in the cell, 0..1), sin yaw, cos yaw, length/5,
                             # width/2, speed/10
FACTS = ("lane_offset", "curvature", "lead", "lead_gap", "lead_speed", "light_distance",
         "speed")            # float facts (nan: not applicable)
CLASSES = ("lane", "bend", "light")       # int facts: 0-2, straight/left/right, LIGHT_STATES
BENDS = ("straight", "left", "right")
CACHE_VERSION = 1


@dataclass(frozen=True)
class CacheSpec:
    seeds: tuple[int, ...]
    frames: int                  # frames simulated a seed
    stride: int                  # every stride-th frame is a sample
    preset: str
    version: int = CACHE_VERSION

    @property
    def samples_per_seed(self) -> int:
        return len(range(0, self.frames, self.stride))


def bev_cell(x_fwd: float, y_left: float, vision) -> tuple[int, int, float, float] | None:
    """The BEV token (row, col) of a rig-frame point, and its offset in the cell (0..1,
    along the row and the column), or None off the grid. The LiDAR is rotated to x'
    forward, y' right; pillar ix = floor((x' - x0) ppm), canvas row G-1-ix, column iy;
    the backbone and reduce_size make a token of 4x4 pillars; then the centre crop."""
    (x0, x1), (y0, y1) = vision.x_range, vision.y_range
    ppm, g = vision.pixels_per_metre, vision.grid_size
    xr, yr = x_fwd, -y_left
    if not (x0 <= xr < x1 and y0 <= yr < y1):
        return None
    fx, fy = (xr - x0) * ppm, (yr - y0) * ppm
    row_px, col_px = (g - 1 - fx), fy                      # canvas coordinates (pillars)
    crop = (g // 4 - vision.bev_size) // 2
    r, c = int(row_px // 4) - crop, int(col_px // 4) - crop
    if not (0 <= r < vision.bev_size and 0 <= c < vision.bev_size):
        return None
    return r, c, (row_px / 4) % 1.0, (col_px / 4) % 1.0


def det_targets(truth: DriveTruth, vision) -> np.ndarray:
    """[bev*bev, DET_CHANNELS]: a car's centre marks its cell (the nearer car wins)."""
    n = vision.bev_size
    out = np.zeros((n * n, DET_CHANNELS), np.float32)
    dist = np.full(n * n, np.inf)
    for x, y, _, ln, wd, _, yaw, speed in truth.boxes:
        cell = bev_cell(x, y, vision)
        if cell is None:
            continue
        r, c, fr, fc = cell
        k = r * n + c
        if np.hypot(x, y) < dist[k]:
            dist[k] = np.hypot(x, y)
            out[k] = (1.0, fr, fc, np.sin(yaw), np.cos(yaw), ln / 5, wd / 2, speed / 10)
    return out


def facts_of(truth: DriveTruth) -> tuple[np.ndarray, np.ndarray]:
    """(float facts [len(FACTS)], class facts [len(CLASSES)]) of one frame."""
    lead = truth.lead_distance is not None
    f = np.array([truth.lane_offset, truth.road_curvature * 60.0, float(lead),
                  truth.lead_distance / 50 if lead else np.nan,
                  truth.lead_speed / 10 if lead else np.nan,
                  truth.light_distance / 60 if truth.light_distance is not None else np.nan,
                  truth.speed / 10], np.float32)
    c = np.array([truth.lane, BENDS.index(curvature_sign(truth.road_curvature)),
                  LIGHT_STATES.index(truth.light_state)], np.int64)
    return f, c


FIELDS = {   # name -> (per-sample shape, dtype)
    "front": ((3, FRONT_SIZE, FRONT_SIZE), np.uint8),
    "sides": ((4, 3, SIDE_SIZE, SIDE_SIZE), np.uint8),        # left, right, rear, focus
    "lidar": ((LIDAR_KEEP, 4), np.float16),
    "npoints": ((), np.int32),
    "speed": ((), np.float32),
    "det": (None, np.float32),                                # (bev*bev, DET_CHANNELS)
    "waypoints": ((N_WAYPOINTS, 2), np.float32),
    "facts": ((len(FACTS),), np.float32),
    "classes": ((len(CLASSES),), np.int64),
    "ids": (None, np.int64),                                  # (instruction tokens,)
    "mask": (None, np.int64),
    "origin": ((2,), np.int64),                               # seed, frame
}
SIDE_VIEWS = ("left", "right", "rear", "focus")


def to_u8(view: np.ndarray) -> np.ndarray:
    """A normalised view [3, S, S] back to the u8 pixels it was made from."""
    return np.rint((view - _PIXEL_BIAS[:, None, None]) / _PIXEL_SCALE[:, None, None]).astype(np.uint8)


def from_u8(pixels: np.ndarray) -> np.ndarray:
    """u8 [..., 3, S, S] -> the normalised float32 view (the kernels' arithmetic)."""
    shape = (1,) * (pixels.ndim - 3) + (3, 1, 1)
    return pixels.astype(np.float32) * _PIXEL_SCALE.reshape(shape) + _PIXEL_BIAS.reshape(shape)


def _shapes(cfg: ModelConfig) -> dict:
    n = cfg.vision.bev_size
    t = cfg.history.max_instruction_tokens
    return {k: ((n * n, DET_CHANNELS) if k == "det" else (t,) if k in ("ids", "mask") else s, d)
            for k, (s, d) in FIELDS.items()}


class _Rows:
    """One cached field read by rows with pread: the file is not mapped, so the pages read
    stay the kernel's cache and never count in this process's resident set (a memory map
    of the 3.5 GB training cache grew the training's RSS by 2.9 GB)."""

    def __init__(self, path: Path):
        with open(path, "rb") as f:
            major, _ = np.lib.format.read_magic(f)
            read = (np.lib.format.read_array_header_1_0 if major == 1
                    else np.lib.format.read_array_header_2_0)
            shape, _, dtype = read(f)
            self.offset = f.tell()
        self.shape, self.dtype = shape, dtype
        self.row_bytes = int(np.prod(shape[1:], dtype=np.int64)) * dtype.itemsize
        self.fd = os.open(path, os.O_RDONLY)

    def __len__(self) -> int:
        return self.shape[0]

    def __getitem__(self, rows) -> np.ndarray:
        if isinstance(rows, slice):
            rows = np.arange(len(self))[rows]
        rows = np.atleast_1d(np.asarray(rows, np.int64))
        out = np.empty((len(rows), *self.shape[1:]), self.dtype)
        flat = out.reshape(len(rows), -1).view(np.uint8)
        for k, r in enumerate(rows):
            data = os.pread(self.fd, self.row_bytes, self.offset + int(r) * self.row_bytes)
            flat[k] = np.frombuffer(data, np.uint8)
        return out


class PerceptionCache:
    """The arrays of one cache directory, read by rows (_Rows)."""

    def __init__(self, root: Path):
        self.root = Path(root)
        self.meta = json.loads((self.root / "meta.json").read_text())
        self.arrays = {k: _Rows(self.root / f"{k}.npy") for k in FIELDS}
        self.n = len(self.arrays["speed"])

    def __len__(self) -> int:
        return self.n


def _fill_seed(args) -> None:
    """Worker: render one seed's samples into rows [row0, row0 + samples) of the arrays."""
    root, spec_d, cfg_d, seed, row0 = args
    from world.source import SyntheticSource
    cfg, spec = ModelConfig.from_dict(cfg_d), CacheSpec(**{**spec_d, "seeds": tuple(spec_d["seeds"])})
    arrays = {k: np.load(Path(root) / f"{k}.npy", mmap_mode="r+") for k in FIELDS}
    from edge.tokenizer import Tokenizer
    from edge.weights.gguf_llama import find_smollm2_gguf
    tok = Tokenizer.from_gguf(find_smollm2_gguf())
    src = SyntheticSource(seed)
    rng = np.random.default_rng((seed, 11))
    n_instr = cfg.history.max_instruction_tokens
    for j, i in enumerate(range(0, spec.frames, spec.stride)):
        frame = src.frame_at(i)
        row = row0 + j
        arrays["front"][row] = to_u8(preprocess_image(frame.front, "front")[0])
        arrays["sides"][row] = np.stack([to_u8(preprocess_image(getattr(frame, VIEWS[v][0]), v)[0])
                                         for v in SIDE_VIEWS])
        lidar, n = preprocess_lidar(frame.lidar, rng)          # shuffled, rotated, padded
        keep = min(n, LIDAR_KEEP)
        arrays["lidar"][row] = lidar[:LIDAR_KEEP].astype(np.float16)
        arrays["npoints"][row] = keep
        arrays["speed"][row] = frame.speed
        arrays["det"][row] = det_targets(frame.truth, cfg.vision)
        arrays["waypoints"][row] = src.waypoints_at(i)
        f, c = facts_of(frame.truth)
        arrays["facts"][row], arrays["classes"][row] = f, c
        ids, mask = pad_instruction(tok.encode(frame.instruction)[:n_instr], n_instr)
        arrays["ids"][row], arrays["mask"][row] = ids[0], mask[0]
        arrays["origin"][row] = (seed, i)
    for a in arrays.values():
        a.flush()


def build_cache(root: Path, spec: CacheSpec, cfg: ModelConfig, workers: int = 2,
                progress=lambda done, total: None) -> PerceptionCache:
    """Render spec's samples into root (a new directory, or one this wrote for the same
    spec: kept as it is). Workers render seeds in parallel processes."""
    root = Path(root)
    meta = {"spec": asdict(spec), "preset": cfg.name, "vision": asdict(cfg.vision),
            "samples": len(spec.seeds) * spec.samples_per_seed}
    meta = json.loads(json.dumps(meta))           # as the file reads back (lists)
    done = root / "meta.json"
    if done.is_file() and json.loads(done.read_text()) == meta:
        return PerceptionCache(root)
    started = root / "building.json"          # ours, interrupted: rebuilt in place
    ours = started.is_file() and json.loads(started.read_text()) == meta
    if root.exists() and any(root.iterdir()) and not ours:
        raise FileExistsError(f"{root} exists and is not a cache of this spec")
    root.mkdir(parents=True, exist_ok=True)
    started.write_text(json.dumps(meta))
    n = meta["samples"]
    for k, (shape, dtype) in _shapes(cfg).items():
        np.lib.format.open_memmap(root / f"{k}.npy", "w+", dtype, (n, *shape)).flush()
    jobs = [(str(root), asdict(spec), cfg.to_dict(), s, k * spec.samples_per_seed)
            for k, s in enumerate(spec.seeds)]
    if workers > 1:
        import multiprocessing as mp
        with mp.get_context("spawn").Pool(workers) as pool:
            for k, _ in enumerate(pool.imap_unordered(_fill_seed, jobs)):
                progress(k + 1, len(jobs))
    else:
        for k, job in enumerate(jobs):
            _fill_seed(job)
            progress(k + 1, len(jobs))
    write_atomic(done, json.dumps(meta))
    started.unlink()
    return PerceptionCache(root)
