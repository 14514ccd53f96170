"""Where frames come from: a synthetic drive, or a replay directory. No torch.

A source is an iterator of `edge.sensors.Frame` with `next_frame()`; iterating it
continues from where it is. `open_source('synthetic' | 'synthetic:SEED' | 'replay:DIR')`
builds one from a CLI string.
"""
from __future__ import annotations

import json
import math
import os
import warnings
from dataclasses import replace
from pathlib import Path
from typing import Iterable, Iterator, Protocol

import numpy as np

from edge.drive import LANE_WIDTH, ROAD_HALF_WIDTH, Drive, DriveTruth
from edge.files import open_regular, read_bytes, read_npy
from edge.sensors import CAMERA_SHAPES, FRONT_SHAPE, SIDE_SHAPE, Frame

DEFAULT_INSTRUCTIONS: tuple[str, ...] = (
    "Go straight and follow the lane.",
    "Turn left at the next intersection.",
    "Keep driving along the current road.",
    "Turn right at the next intersection.",
    "Change to the left lane.",
    "Drive safely.",
)
DEFAULT_NOTICES: tuple[str, ...] = (
    "Watch out for the pedestrian ahead.",
    "The traffic light ahead is red, please stop.",
    "A vehicle is merging into your lane, slow down.",
)
NOTICE_EVERY = 150           # frames: a notice on frame 75, 225, 375, ... of a drive


class SourceError(ValueError):
    """A source that cannot be opened or read; the message is one line."""


class Source(Protocol):
    def next_frame(self) -> Frame: ...
    def __iter__(self) -> Iterator[Frame]: ...
    def __next__(self) -> Frame: ...


# ----------------------------------------------------------------------------- synthetic

_HORIZON = 430               # px: horizon row of the front camera (900 rows)
_FOCAL = 600 / math.tan(math.radians(50))   # px: FoV 100 deg over 1200 px
_CAM_HEIGHT = 2.3            # m
_DASH_PHASES = 8             # precomputed lane-dash offsets of the front image
_DASH_PERIOD = 6.0           # m: dash + gap
_GROUND_POINTS = 22_000
_ROOF_POINTS = 60            # returns from the ego car's roof (inside the ego box)
_BOX_POINTS = 600            # per vehicle
_LIDAR_Z = -2.5              # m: ground below the LiDAR (mounted at 2.5 m)


def _vertical_gradient(h: int, w: int, top, bottom) -> np.ndarray:
    f = np.linspace(0.0, 1.0, h, dtype=np.float32)[:, None, None]
    col = (1 - f) * np.asarray(top, np.float32) + f * np.asarray(bottom, np.float32)
    return np.broadcast_to(col, (h, w, 3))


def _front_bases(rng: np.random.Generator) -> np.ndarray:
    """[_DASH_PHASES, 900, 1200, 3] u8: sky, grass, road with lane dashes per phase."""
    h, w, _ = FRONT_SHAPE
    tint = rng.uniform(-15, 15, 3)
    img = np.empty((h, w, 3), np.float32)
    img[:_HORIZON] = _vertical_gradient(_HORIZON, w, (70 + tint[0], 120 + tint[1], 205),
                                        (190, 210, 235 + tint[2] / 3))
    img[_HORIZON:] = _vertical_gradient(h - _HORIZON, w, (95, 125, 80), (60, 110, 50))
    rows = np.arange(_HORIZON + 1, h)
    dist = _FOCAL * _CAM_HEIGHT / (rows - _HORIZON)             # m ahead of each row
    cols = np.arange(w)[None, :]
    lateral = (cols - w / 2) * dist[:, None] / _FOCAL           # m right of the centre
    road = np.abs(lateral) < 5.25                                # 3 lanes of 3.5 m
    shade = np.clip(70 + 40 * (rows - _HORIZON) / (h - _HORIZON), 0, 255)[:, None]
    img[_HORIZON + 1:][road] = np.repeat(shade, w, 1)[road][:, None]
    img[_HORIZON + 1:][np.abs(np.abs(lateral) - 5.1) < 0.12] = 235     # edge lines
    base = np.clip(img, 0, 255).astype(np.uint8)
    lane_line = np.abs(np.abs(lateral) - 1.75) < 0.08
    bases = np.empty((_DASH_PHASES, h, w, 3), np.uint8)
    for p in range(_DASH_PHASES):
        phase = p * _DASH_PERIOD / _DASH_PHASES
        dashed = ((dist[:, None] + phase) % _DASH_PERIOD) < _DASH_PERIOD / 2
        bases[p] = base
        bases[p, _HORIZON + 1:][lane_line & dashed] = 230
    return bases


def _side_base(rng: np.random.Generator) -> np.ndarray:
    """[300, 1600, 3] u8 panorama strip (sky, buildings, pavement); views slide along it."""
    h, w = SIDE_SHAPE[0], 1600
    img = np.empty((h, w, 3), np.float32)
    img[:140] = _vertical_gradient(140, w, (80, 130, 210), (185, 205, 232))
    img[140:] = _vertical_gradient(h - 140, w, (120, 120, 115), (85, 85, 80))
    x = 0
    while x < w:
        bw = int(rng.integers(60, 180))
        top = int(rng.integers(30, 120))
        colour = rng.integers(90, 220, 3)
        img[top:170, x:min(x + bw - 8, w)] = colour
        img[top + 10:160:22, x + 6:min(x + bw - 14, w):2] *= 0.6     # windows
        x += bw
    return np.clip(img, 0, 255).astype(np.uint8)


def _box_template(rng: np.random.Generator) -> np.ndarray:
    """[_BOX_POINTS, 3] points on the surface of a 1.9 x 4.5 x 1.5 m vehicle, origin at
    the centre of its footprint (raw LiDAR frame: +y forward, +x left)."""
    half = np.array([0.95, 2.25, 0.75])
    p = rng.uniform(-1, 1, (_BOX_POINTS, 3))
    face = rng.integers(0, 3, _BOX_POINTS)
    p[np.arange(_BOX_POINTS), face] = np.where(rng.random(_BOX_POINTS) < 0.5, -1.0, 1.0)
    p = p * half
    p[:, 2] += half[2]                               # sits on the ground
    return p


class SyntheticSource:
    """A deterministic, plausible drive with ground truth: frame i depends only on (seed, i).

    The scene comes from `edge.drive.Drive`: a road that curves, the ego following it at a
    speed set by a car-following model behind a lead vehicle that slows and stops, lane
    changes the instruction asks for. Cameras: sky / grass / a 3-lane road that bends with
    the road ahead, lane dashes that move with the distance driven, the lead vehicle drawn
    at its distance and side, side and rear views sliding along a street of buildings.
    LiDAR (raw frame, before preprocess's -90 deg rotation: +y forward, +x left, z up,
    ground at -2.5 m): ~22k ground points, ~60 roof returns inside the ego box, curb and
    lane-line returns along the road, 4 vehicles (lead, oncoming, two parked) of 600
    points each. timestamp = i / tick_hz; a notice arrives on frames 75, 225, 375, ...
    Each frame carries `truth` (edge.drive.DriveTruth: pose, end, lane, lead vehicle).

    With `instructions` (and `instruction_every`, default 300) given, the instruction text
    instead cycles through them every `instruction_every` frames and `truth.end` is False:
    the drive's manoeuvres then do not follow the text (for tests of history resets).
    """

    def __init__(self, seed: int = 0, tick_hz: float = 10.0,
                 instructions: tuple[str, ...] | None = None,
                 instruction_every: int | None = None):
        if not tick_hz > 0:
            raise ValueError(f"tick_hz must be > 0, got {tick_hz}")
        if instruction_every is not None and instruction_every < 1:
            raise ValueError(f"instruction_every must be >= 1, got {instruction_every}")
        if instruction_every is not None and instructions is None:
            instructions = DEFAULT_INSTRUCTIONS
        if instructions is not None and not instructions:
            raise ValueError("instructions must not be empty")
        self.seed = int(seed)
        self.tick_hz = float(tick_hz)
        self.instructions = None if instructions is None else tuple(instructions)
        self.instruction_every = int(instruction_every or 300)
        self.index = 0                                   # next frame next_frame() returns
        rng = np.random.default_rng(self.seed)
        self._front = _front_bases(rng)
        self._side = _side_base(rng)
        self._car_colours = rng.integers(30, 230, (4, 3)).astype(np.uint8)
        r = 3.0 + 47.0 * rng.random(_GROUND_POINTS) ** 2
        theta = rng.uniform(0, 2 * np.pi, _GROUND_POINTS)
        self._ground = np.stack([r * np.cos(theta), r * np.sin(theta),
                                 np.full(_GROUND_POINTS, _LIDAR_Z),
                                 rng.uniform(0.05, 0.35, _GROUND_POINTS)], 1).astype(np.float32)
        self._roof = np.concatenate([rng.uniform(-0.9, 0.9, (_ROOF_POINTS, 2)),
                                     np.full((_ROOF_POINTS, 1), -0.9),
                                     np.full((_ROOF_POINTS, 1), 0.5)], 1).astype(np.float32)
        self._box = _box_template(rng).astype(np.float32)
        self.drive = Drive(np.random.default_rng((self.seed, 7919)), self.tick_hz)

    # -- the scene at frame i
    def _vehicles(self, i: int, t: float) -> list[tuple[float, float]]:
        """(x left, y ahead) in m, sensor frame, of: lead, oncoming, two parked."""
        lead_s, lead_d = self.drive.frame(i)["lead"]
        ego_s = _ego_s(self.drive, i)
        road_s = np.array([lead_s, ego_s + 60.0 - (10.0 * t) % 110.0,
                           *(ego_s + 45.0 - (ego_s + k * 40.0) % 80.0 for k in (0, 1))])
        road_d = np.array([lead_d, 3 * LANE_WIDTH, -ROAD_HALF_WIDTH - 1.8,
                           -ROAD_HALF_WIDTH - 1.8])
        pts = self.drive.ego_frame_points(i, road_s, road_d)
        return [(float(x), float(y)) for x, y in pts]

    def _road_points(self, i: int) -> np.ndarray:
        """[K, 4] curb (both edges, 0.15 m high) and dashed lane-line returns, sensor frame."""
        ego_s = _ego_s(self.drive, i)
        s = ego_s + np.arange(-10.0, 45.0, 0.5)
        edge = np.concatenate([self.drive.ego_frame_points(i, s, np.full_like(s, d))
                               for d in (ROAD_HALF_WIDTH, -ROAD_HALF_WIDTH)])
        dashed = s[(s % _DASH_PERIOD) < _DASH_PERIOD / 2]
        lines = np.concatenate([self.drive.ego_frame_points(i, dashed, np.full_like(dashed, d))
                                for d in (LANE_WIDTH / 2, -LANE_WIDTH / 2)])
        z = np.concatenate([np.full(len(edge), _LIDAR_Z + 0.15), np.full(len(lines), _LIDAR_Z)])
        inten = np.concatenate([np.full(len(edge), 0.5), np.full(len(lines), 0.95)])
        xy = np.concatenate([edge, lines])
        return np.concatenate([xy, z[:, None], inten[:, None]], 1).astype(np.float32)

    def _lidar(self, rng: np.random.Generator, cars: list[tuple[float, float]],
               road: np.ndarray) -> np.ndarray:
        ground = self._ground.copy()
        ground[:, 2] += rng.normal(0.0, 0.03, len(ground)).astype(np.float32)
        parts = [ground, self._roof, road]
        for cx, cy in cars:
            pts = np.empty((_BOX_POINTS, 4), np.float32)
            pts[:, :3] = self._box
            pts[:, 0] += cx
            pts[:, 1] += cy
            pts[:, 2] += _LIDAR_Z
            pts[:, 3] = 0.6
            parts.append(pts)
        return np.concatenate(parts)

    def _front_image(self, i: int, travelled: float, lead: tuple[float, float],
                     colour) -> np.ndarray:
        phase = int((travelled % _DASH_PERIOD) / _DASH_PERIOD * _DASH_PHASES) % _DASH_PHASES
        base = self._front[_DASH_PHASES - 1 - phase]
        h, w, _ = base.shape
        # bend the road: each ground row (distance z ahead) shifts by the centre lane's
        # lateral position at z in the ego frame (curvature, heading, lane offset)
        ego_s = _ego_s(self.drive, i)
        centre = self.drive.ego_frame_points(i, ego_s + np.arange(0.0, 70.0, 1.0),
                                             np.zeros(70))            # [70, (left, ahead)]
        rows = np.arange(_HORIZON + 1, h)
        z = _FOCAL * _CAM_HEIGHT / (rows - _HORIZON)
        order = np.argsort(centre[:, 1])
        left = np.interp(np.minimum(z, 60.0), centre[order, 1], centre[order, 0])
        shift = np.round(left * _FOCAL / z).astype(np.int64)           # px, + = road to the left
        cols = np.clip(np.arange(w)[None, :] + shift[:, None], 0, w - 1)
        img = base.copy()
        img[_HORIZON + 1:] = base[rows[:, None], cols]
        x, y = lead
        if y > 3.0:                                       # draw the lead car's rear
            cw = int(_FOCAL * 1.9 / y)
            ch = int(_FOCAL * 1.5 / y)
            bottom = min(_HORIZON + int(_FOCAL * _CAM_HEIGHT / y), img.shape[0])
            cx = img.shape[1] // 2 - int(_FOCAL * x / y)
            top, lft = max(bottom - ch, 0), max(cx - cw // 2, 0)
            img[top:bottom, lft:max(cx + cw // 2, 0)] = colour
            img[top + ch // 4:top + ch // 2,
                lft + cw // 8:max(cx + cw // 2 - cw // 8, 0)] = (40, 50, 60)
        return img

    def _side_image(self, offset: float) -> np.ndarray:
        w = SIDE_SHAPE[1]
        start = int(offset) % (self._side.shape[1] - w)
        return self._side[:, start:start + w].copy()

    def frame_at(self, i: int) -> Frame:
        """Frame i of this drive (pure: same seed and i give equal arrays)."""
        t = i / self.tick_hz
        state = self.drive.frame(i)
        travelled = _ego_s(self.drive, i)
        rng = np.random.default_rng((self.seed, i))
        cars = self._vehicles(i, t)
        px_per_m = 25.0                                   # side scenery slides with distance
        notice = None
        if i % NOTICE_EVERY == NOTICE_EVERY // 2:
            notice = DEFAULT_NOTICES[(i // NOTICE_EVERY) % len(DEFAULT_NOTICES)]
        truth = state["truth"]
        if self.instructions is None:
            instruction = state["instruction"]
        else:
            instruction = self.instructions[(i // self.instruction_every) % len(self.instructions)]
            truth = replace(truth, end=False)
        return Frame(
            front=self._front_image(i, travelled, cars[0], self._car_colours[0]),
            left=self._side_image(travelled * px_per_m),
            right=self._side_image(-travelled * px_per_m + 400),
            rear=self._side_image(travelled * px_per_m * 0.5 + 800),
            lidar=self._lidar(rng, cars, self._road_points(i)),
            speed=float(state["speed"]),
            instruction=instruction,
            notice=notice,
            timestamp=t,
            truth=truth,
        )

    def waypoints_at(self, i: int) -> np.ndarray:
        """Ground-truth waypoints [5, 2] of frame i (m; +x right, forward -y)."""
        return self.drive.waypoints(i)

    def next_frame(self) -> Frame:
        frame = self.frame_at(self.index)
        self.index += 1
        return frame

    def __iter__(self) -> "SyntheticSource":
        return self

    def __next__(self) -> Frame:
        return self.next_frame()


def _ego_s(drive: Drive, i: int) -> float:
    """Ego arc length along the road at frame i, m."""
    return float(drive.frame(i)["s"])


# -------------------------------------------------------------------------------- replay

CAMERA_DIRS = {"front": "rgb_front", "left": "rgb_left", "right": "rgb_right", "rear": "rgb_rear"}
LIDAR_DIR = "lidar"
MEASUREMENTS_DIR = "measurements"
IMAGE_EXTS = (".npy", ".png", ".jpg", ".jpeg")
PILLOW_HINT = "pip install pillow  (or: pip install 'dsdrive-edge[replay]')"
# The decoder is chosen by the file's extension, which the layout names, never by its
# content: Pillow left to guess would run any of its plugins (PostScript starts Ghostscript).
PILLOW_FORMATS = {".png": "PNG", ".jpg": "JPEG", ".jpeg": "JPEG"}
MAX_MEASUREMENTS_BYTES = 1 << 20     # a measurements JSON is ~200 bytes
MAX_NPY_BYTES = 64 << 20             # an array file: a front camera is 3.2 MB, 250k LiDAR
                                     # points of 8 float64 columns 16 MB
MAX_IMAGE_PIXELS = MAX_NPY_BYTES // 3   # px: any .png/.jpg, whatever shape is asked for


def _index_folder(folder: Path, exts: tuple[str, ...]) -> dict[int, Path]:
    """{frame number: file} for the numeric-stem files with one of exts."""
    found: dict[int, Path] = {}
    for entry in os.scandir(folder):
        stem, ext = os.path.splitext(entry.name)
        if ext.lower() not in exts or not stem.isdigit():
            continue
        n = int(stem)
        if n in found:
            raise SourceError(f"{folder}: two files for frame {n}: {found[n].name}, {entry.name}")
        found[n] = Path(entry.path)
    return found


def _read(reader, path: Path, max_bytes: int, what: str):
    """reader(path, max_bytes) with its refusals as one-line SourceErrors naming the file."""
    try:
        return reader(path, max_bytes)
    except (ValueError, OSError, EOFError) as e:
        raise SourceError(f"{path}: not a readable {what} ({e})") from None


def _load_npy(path: Path) -> np.ndarray:
    return _read(read_npy, path, MAX_NPY_BYTES, ".npy")


def _load_image(path: Path, shape: tuple[int, int, int] | None = None) -> np.ndarray:
    """A camera image: .npy, or .png / .jpg decoded only as that format. With shape
    (H, W, 3), a .png / .jpg whose header gives another size is refused before decoding
    (a 445 KB PNG can claim 12000 x 12000 px: 432 MB decoded)."""
    ext = path.suffix.lower()
    if ext == ".npy":
        return _load_npy(path)
    try:
        from PIL import Image
    except ImportError:
        raise SourceError(f"reading {path.suffix} images needs Pillow: {PILLOW_HINT}") from None
    # Our own size check below runs first, so Pillow's bomb warning is noise (its error,
    # at twice its limit, still stands and is caught).
    warnings.filterwarnings("ignore", category=Image.DecompressionBombWarning)
    fmt = PILLOW_FORMATS.get(ext)
    if fmt is None:
        raise SourceError(f"{path}: not a camera image extension ({', '.join(IMAGE_EXTS)})")
    max_bytes = MAX_NPY_BYTES if shape is None else math.prod(shape) + (1 << 20)
    with _read(open_regular, path, max_bytes, f"{fmt} image") as f:
        try:
            with Image.open(f, formats=[fmt]) as im:
                _check_image_size(path, im, fmt, shape)
                return np.array(im.convert("RGB"))
        except SourceError:
            raise
        except Image.UnidentifiedImageError:
            raise SourceError(f"{path}: not a readable {fmt} image (its content is not {fmt})") \
                from None
        except Exception as e:          # a truncated stream, a bomb past Pillow's own limit
            raise SourceError(f"{path}: not a readable {fmt} image "
                              f"({type(e).__name__}: {e})".splitlines()[0]) from None


def _check_image_size(path: Path, im, fmt: str, shape) -> None:
    """From the header only (nothing decoded yet): the format we asked for, and the size."""
    if im.format != fmt:
        raise SourceError(f"{path}: decoded as {im.format}, expected {fmt}")
    w, h = im.size
    if shape is not None and (h, w) != tuple(shape[:2]):
        raise SourceError(f"{path}: image is {w} x {h} px, expected {shape[1]} x {shape[0]} "
                          f"(W x H)")
    if w * h > MAX_IMAGE_PIXELS:
        raise SourceError(f"{path}: image is {w} x {h} px, over the {MAX_IMAGE_PIXELS} px limit")


class ReplaySource:
    """Frames recorded in a directory, in numeric frame order. Layout:

        root/rgb_front/NNNN.(npy|png|jpg)    [900, 1200, 3] uint8 RGB
        root/rgb_left/NNNN.(npy|png|jpg)     [300, 400, 3] uint8 RGB
        root/rgb_right/NNNN.(npy|png|jpg)
        root/rgb_rear/NNNN.(npy|png|jpg)
        root/lidar/NNNN.npy                  [N, >=4] float x, y, z, intensity, ...
        root/measurements/NNNN.json          {"speed": m/s, "instruction": str,
                                              "notice": str | null, "timestamp": s (optional),
                                              ground truth (optional, edge.drive.DriveTruth):
                                              "x", "y" m, "theta" rad, "end", "lane", ...}

    NNNN is the frame number (any number of digits); the frames are those with a
    measurements file, and each must have all the other files. A missing timestamp is
    NNNN / tick_hz; an empty notice is None. .png/.jpg need Pillow (PILLOW_HINT).
    A frame whose measurements have x, y and theta carries `truth` (else None): training
    computes its waypoint targets from the poses of the frames after it.
    Files are read lazily, one frame per next_frame(); all paths are checked up front.
    """

    def __init__(self, root: str | os.PathLike, tick_hz: float = 10.0):
        self.root = Path(root)
        self.tick_hz = float(tick_hz)
        if not self.root.is_dir():
            raise SourceError(f"replay directory {self.root} not found")
        folders = {**CAMERA_DIRS, "lidar": LIDAR_DIR, "measurements": MEASUREMENTS_DIR}
        for name in folders.values():
            if not (self.root / name).is_dir():
                raise SourceError(f"replay {self.root}: missing folder {name}/ "
                                  f"(expected {', '.join(d + '/' for d in folders.values())})")
        meas = _index_folder(self.root / MEASUREMENTS_DIR, (".json",))
        if not meas:
            raise SourceError(f"replay {self.root}: no frames in {MEASUREMENTS_DIR}/ (NNNN.json)")
        self.frame_numbers = sorted(meas)
        self._files: dict[str, dict[int, Path]] = {"measurements": meas}
        for cam, d in CAMERA_DIRS.items():
            self._files[cam] = _index_folder(self.root / d, IMAGE_EXTS)
        self._files["lidar"] = _index_folder(self.root / LIDAR_DIR, (".npy",))
        for key, d in {**CAMERA_DIRS, "lidar": LIDAR_DIR}.items():
            missing = [n for n in self.frame_numbers if n not in self._files[key]]
            if missing:
                exts = "npy" if key == "lidar" else "npy|png|jpg"
                raise SourceError(f"replay {self.root}: missing file {d}/{missing[0]:04d}.({exts})"
                                  + (f" and {len(missing) - 1} more" if len(missing) > 1 else ""))
        self.position = 0                                # index into frame_numbers

    def __len__(self) -> int:
        return len(self.frame_numbers)

    def _measurements(self, n: int) -> dict:
        path = self._files["measurements"][n]
        try:
            m = json.loads(read_bytes(path, MAX_MEASUREMENTS_BYTES).decode("utf-8"))
        except (OSError, ValueError) as e:
            raise SourceError(f"{path}: cannot read JSON ({e})") from None
        if not isinstance(m, dict):
            raise SourceError(f"{path}: expected a JSON object")
        for key in ("speed", "instruction"):
            if key not in m:
                raise SourceError(f"{path}: missing key {key!r}")
        return m

    def frame_at(self, k: int) -> Frame:
        """The k-th frame in numeric order (0-based)."""
        n = self.frame_numbers[k]
        m = self._measurements(n)
        images = {cam: _load_image(self._files[cam][n], CAMERA_SHAPES[cam]) for cam in CAMERA_DIRS}
        lidar = _load_npy(self._files["lidar"][n])
        if np.issubdtype(lidar.dtype, np.floating):
            lidar = lidar.astype(np.float32, copy=False)
        ts = m.get("timestamp")
        return Frame(**images, lidar=lidar, speed=m["speed"], instruction=m["instruction"],
                     notice=m.get("notice") or None,
                     timestamp=float(ts) if ts is not None else n / self.tick_hz,
                     truth=DriveTruth.from_measurements(m))

    def next_frame(self) -> Frame:
        """The next frame; StopIteration after the last."""
        if self.position >= len(self.frame_numbers):
            raise StopIteration
        self.position += 1          # first: an unreadable frame is skipped, not retried forever
        return self.frame_at(self.position - 1)

    def __iter__(self) -> "ReplaySource":
        return self

    def __next__(self) -> Frame:
        return self.next_frame()


def write_replay(frames: Iterable[Frame], root: str | os.PathLike) -> int:
    """Write frames as a ReplaySource directory (images as .npy); returns the count.

    Refuses a root whose measurements/ already holds frames (no mixing of two drives).
    """
    root = Path(root)
    meas_dir = root / MEASUREMENTS_DIR
    if meas_dir.is_dir() and any(p.suffix == ".json" for p in meas_dir.iterdir()):
        raise SourceError(f"{root} already holds a replay ({MEASUREMENTS_DIR}/ is not empty)")
    for d in (*CAMERA_DIRS.values(), LIDAR_DIR, MEASUREMENTS_DIR):
        (root / d).mkdir(parents=True, exist_ok=True)
    count = 0
    for i, f in enumerate(frames):
        name = f"{i:04d}"
        for cam, d in CAMERA_DIRS.items():
            np.save(root / d / f"{name}.npy", getattr(f, cam))
        np.save(root / LIDAR_DIR / f"{name}.npy", f.lidar)
        meas = {"speed": float(f.speed), "instruction": f.instruction, "notice": f.notice,
                "timestamp": float(f.timestamp)}
        if f.truth is not None:                  # pose (x, y, theta), end, scene facts
            meas.update(f.truth.to_measurements())
        (meas_dir / f"{name}.json").write_text(json.dumps(meas), encoding="utf-8")
        count += 1
    return count


# ------------------------------------------------------------------------------ factory

SOURCE_FORMS = "'synthetic', 'synthetic:SEED' or 'replay:DIR'"


def open_source(spec: str, tick_hz: float = 10.0) -> SyntheticSource | ReplaySource:
    """'synthetic' | 'synthetic:SEED' | 'replay:DIR' -> a source (ValueError otherwise)."""
    kind, sep, arg = spec.partition(":")
    if kind == "synthetic" and not sep:
        return SyntheticSource(tick_hz=tick_hz)
    if kind == "synthetic" and arg.strip().lstrip("-").isdigit():
        seed = arg.strip()
        if not seed.isascii() or not seed.isdigit() or int(seed[:20]) >= 2**63:
            raise ValueError(f"source {spec!r}: SEED must be an integer in 0..2^63-1")
        return SyntheticSource(seed=int(seed), tick_hz=tick_hz)
    if kind == "replay" and arg:
        return ReplaySource(arg, tick_hz=tick_hz)
    raise ValueError(f"unknown source {spec!r}; use {SOURCE_FORMS}")
