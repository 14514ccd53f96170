"""Frames recorded in a directory (a replay), read back as a source, and written from
one. No torch.

A source is an iterator of `edge.sensors.Frame` with `next_frame()`; iterating it
continues from where it is.
"""
from __future__ import annotations

import json
import math
import os
import warnings
from pathlib import Path
from typing import Iterable, Iterator, Protocol

import numpy as np

from edge.files import loads_strict, open_regular, read_bytes, read_npy
from edge.sensors import CAMERA_SHAPES, Frame
from world.truth import DriveTruth


class SourceError(ValueError):
    """A source that cannot be opened or read; the message is one line."""


class Source(Protocol):
    def next_frame(self) -> Frame: ...
    def __iter__(self) -> Iterator[Frame]: ...
    def __next__(self) -> Frame: ...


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
                                              ground truth (optional, world.truth.DriveTruth):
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
            m = loads_strict(read_bytes(path, MAX_MEASUREMENTS_BYTES).decode("utf-8"), 8)
        except (OSError, ValueError) as e:
            raise SourceError(f"{path}: cannot read JSON ({e})") from None
        if not isinstance(m, dict):
            raise SourceError(f"{path}: expected a JSON object")
        for key in ("speed", "instruction"):
            if key not in m:
                raise SourceError(f"{path}: missing key {key!r}")
        speed, ts = m["speed"], m.get("timestamp")
        for key, v in (("speed", speed), ("timestamp", ts)):
            if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float))
                                  or not math.isfinite(v)):
                raise SourceError(f"{path}: field {key!r} must be a finite number (m/s, s), "
                                  f"got {v!r:.40}")
        for key in ("instruction", "notice"):
            if m.get(key) is not None and not isinstance(m[key], str):
                raise SourceError(f"{path}: field {key!r} must be a string, got "
                                  f"{type(m[key]).__name__}")
        return m

    def frame_at(self, k: int) -> Frame:
        """The k-th frame in numeric order (0-based)."""
        n = self.frame_numbers[k]
        m = self._measurements(n)
        images = {cam: _load_image(self._files[cam][n], CAMERA_SHAPES[cam]) for cam in CAMERA_DIRS}
        for cam, img in images.items():
            if img.shape != CAMERA_SHAPES[cam] or img.dtype != np.uint8:
                raise SourceError(f"{self._files[cam][n]}: {cam} camera is {img.dtype} "
                                  f"{list(img.shape)}, expected uint8 {list(CAMERA_SHAPES[cam])}")
        lidar = _load_npy(self._files["lidar"][n])
        if lidar.ndim != 2 or lidar.shape[1] < 4 or not np.issubdtype(lidar.dtype, np.number):
            raise SourceError(f"{self._files['lidar'][n]}: lidar is {lidar.dtype} "
                              f"{list(lidar.shape)}, expected float [N, >=4]")
        if np.issubdtype(lidar.dtype, np.floating):
            lidar = lidar.astype(np.float32, copy=False)
        ts = m.get("timestamp")
        try:
            truth = DriveTruth.from_measurements(m)
        except ValueError as e:
            raise SourceError(f"{self._files['measurements'][n]}: {e}") from None
        return Frame(**images, lidar=lidar, speed=float(m["speed"]), instruction=m["instruction"],
                     notice=m.get("notice") or None,
                     timestamp=float(ts) if ts is not None else n / self.tick_hz,
                     truth=truth)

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
