"""One frame of sensor data, its validation, and its preprocessing into encoder inputs.

No torch: the on-device runtime uses this module as it is. Geometry and order follow
MODEL_SPEC section 2 and LMDrive's agent (opendilab/LMDrive,
leaderboard/team_code/lmdriver_agent.py: `create_carla_rgb_transform`,
`lidar_to_raw_features`, `rotate_lidar`); see edge/imageops.py for the resize filters.
"""
from __future__ import annotations

import math
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from edge import kernels
from edge.config import FRONT_SIZE, MAX_POINTS, POINT_FEATURES, SIDE_SIZE, VisionConfig
from edge.imageops import resize_crop_normalise, resize_crop_reference, resize_plan


# Camera geometry: name -> raw (H, W, 3). Raw RGB, H x W x 3, uint8.
FRONT_SHAPE = (900, 1200, 3)
SIDE_SHAPE = (300, 400, 3)
CAMERA_SHAPES: dict[str, tuple[int, int, int]] = {
    "front": FRONT_SHAPE, "left": SIDE_SHAPE, "right": SIDE_SHAPE, "rear": SIDE_SHAPE,
}

# Encoder views: name -> (source camera, resize (W, H), crop, resize method).
# front / sides: PIL Image.resize default (BICUBIC); focus: cv2.resize (INTER_LINEAR).
VIEWS: dict[str, tuple[str, tuple[int, int], int, str]] = {
    "front": ("front", (341, 256), FRONT_SIZE, "pil-bicubic"),
    "left": ("left", (195, 146), SIDE_SIZE, "pil-bicubic"),
    "right": ("right", (195, 146), SIDE_SIZE, "pil-bicubic"),
    "rear": ("rear", (195, 146), SIDE_SIZE, "pil-bicubic"),
    "focus": ("front", (800, 600), SIDE_SIZE, "cv2-linear"),
}

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
# x / 255 then (x - mean) / std, fused: x * _PIXEL_SCALE + _PIXEL_BIAS per channel
_PIXEL_SCALE = np.array([1.0 / (255.0 * s) for s in IMAGENET_STD], np.float32)
_PIXEL_BIAS = np.array([-m / s for m, s in zip(IMAGENET_MEAN, IMAGENET_STD)], np.float32)

# Raw LiDAR points accepted per frame. LMDrive's input is two CARLA half-sweeps (about
# 2 x 20-30k points with default settings), far below this; the cap bounds the cost of
# one preprocess step (the shuffle is O(N)) against a corrupt or mis-configured sensor.
MAX_RAW_POINTS = 250_000
EGO_HALF_SIZE = 1.2          # m: points with |x| < 1.2 and |y| < 1.2 hit the ego car
SPEED_RANGE = (-1.0, 100.0)  # m/s accepted by validate()
MAX_TEXT_CHARS = 2048        # instruction / notice; the tokenizer keeps <= 64 tokens


class FrameError(ValueError):
    """A frame the runtime must not use; the message is a one-line reason."""


class TimestampOrderError(FrameError):
    """The frame is not later than the previous accepted one (repeated or out of order).
    Its own kind so the loop can tell a sensor whose clock restarted from a bad frame."""


@dataclass
class Frame:
    front: np.ndarray            # [900, 1200, 3] uint8 RGB
    left: np.ndarray             # [300, 400, 3] uint8 RGB, yaw -60 deg
    right: np.ndarray            # [300, 400, 3] uint8 RGB, yaw +60 deg
    rear: np.ndarray             # [300, 400, 3] uint8 RGB, yaw 180 deg
    lidar: np.ndarray            # [N, >=4] float32 x, y, z, intensity, ... (both half-sweeps)
    speed: float                 # m/s
    instruction: str
    notice: str | None = None    # None when no notice arrived with this frame
    timestamp: float = 0.0       # s
    truth: object | None = None          # a source's ground truth (the synthetic world's
                                          # world.truth.DriveTruth); never a model input


def _check_text(name: str, text: object) -> None:
    if not isinstance(text, str):
        raise FrameError(f"{name} must be a str, got {type(text).__name__}")
    if not text.strip():
        raise FrameError(f"{name} is empty")
    if len(text) > MAX_TEXT_CHARS:
        raise FrameError(f"{name} has {len(text)} characters, more than {MAX_TEXT_CHARS}")
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:
        raise FrameError(f"{name} is not valid text (unpaired surrogate)") from None
    bad = next((c for c in text if not c.isprintable() and c not in " \t\n\r"), None)
    if bad is not None:
        raise FrameError(f"{name} is not valid text (control character {bad!r})")


def _check_camera(name: str, img: object) -> None:
    expected = CAMERA_SHAPES[name]
    if img is None:
        raise FrameError(f"{name} camera missing (None)")
    if not isinstance(img, np.ndarray):
        raise FrameError(f"{name} camera must be a numpy array, got {type(img).__name__}")
    if img.shape != expected:
        raise FrameError(f"{name} camera has shape {img.shape}, expected {expected} (H, W, RGB)")
    if img.dtype != np.uint8:
        raise FrameError(f"{name} camera has dtype {img.dtype}, expected uint8")


def validate(frame: Frame, prev_timestamp: float | None = None) -> None:
    """Raise FrameError (one-line reason) if the frame must not reach the model.

    prev_timestamp: the previous accepted frame's timestamp; this one must be later.
    Checks no pixel or point values: NaN/inf inside the LiDAR is legal (preprocess
    zeroes it) and an empty sweep (0 points) is legal.
    """
    if not isinstance(frame, Frame):
        raise FrameError(f"expected a Frame, got {type(frame).__name__}")
    for name in CAMERA_SHAPES:
        _check_camera(name, getattr(frame, name))

    lidar = frame.lidar
    if not isinstance(lidar, np.ndarray):
        raise FrameError(f"lidar must be a numpy array, got {type(lidar).__name__}")
    if lidar.ndim != 2 or lidar.shape[1] < POINT_FEATURES:
        raise FrameError(f"lidar has shape {lidar.shape}, expected [N, >={POINT_FEATURES}]"
                         " (x, y, z, intensity, ...)")
    if not np.issubdtype(lidar.dtype, np.floating):
        raise FrameError(f"lidar has dtype {lidar.dtype}, expected float32")
    if lidar.shape[0] > MAX_RAW_POINTS:
        raise FrameError(f"lidar has {lidar.shape[0]} points, more than {MAX_RAW_POINTS}")

    try:
        speed = float(frame.speed)
    except (TypeError, ValueError):
        raise FrameError(f"speed must be a number, got {type(frame.speed).__name__}") from None
    if isinstance(frame.speed, bool):
        raise FrameError("speed must be a number, got bool")
    if not math.isfinite(speed):
        raise FrameError(f"speed is not finite ({speed})")
    lo, hi = SPEED_RANGE
    if not lo <= speed <= hi:
        raise FrameError(f"speed {speed} m/s outside [{lo:g}, {hi:g}] m/s")

    try:
        ts = float(frame.timestamp)
    except (TypeError, ValueError):
        raise FrameError(f"timestamp must be a number, got {type(frame.timestamp).__name__}") from None
    if not math.isfinite(ts):
        raise FrameError(f"timestamp is not finite ({ts})")
    if prev_timestamp is not None:
        if ts == prev_timestamp:
            raise TimestampOrderError(f"timestamp {ts} s repeated (previous frame had the same)")
        if ts < prev_timestamp:
            raise TimestampOrderError(f"timestamp {ts} s out of order (previous {prev_timestamp} s)")

    _check_text("instruction", frame.instruction)
    if frame.notice is not None:
        _check_text("notice", frame.notice)


def preprocess_image(img: np.ndarray, view: str, out: np.ndarray | None = None) -> np.ndarray:
    """One camera image [H, W, 3] uint8 -> normalised encoder view f32 [1, 3, S, S]
    (resize, crop, /255 and ImageNet mean/std in one compiled pass), into out if given."""
    _, size, crop, method = VIEWS[view]
    if out is None:
        out = np.empty((1, 3, crop, crop), np.float32)
    resize_crop_normalise(img, size, crop, method, _PIXEL_SCALE, _PIXEL_BIAS, out[0])
    return out


_KERNEL_FLOATS = (np.dtype(np.float32), np.dtype(np.float64))


def preprocess_lidar(points: np.ndarray, rng: np.random.Generator,
                     out: np.ndarray | None = None) -> tuple[np.ndarray, int]:
    """Raw points [N, >=4] -> (lidar f32 [MAX_POINTS, 4], num_points), as LMDrive's
    lidar_to_raw_features: drop the ego box, shuffle, cut / zero-pad, NaN/inf -> 0,
    rotate by -90 deg (x' = y, y' = -x). Writes into out (f32 [MAX_POINTS, 4]) if given.

    Order details kept from LMDrive: the ego-box test runs on the raw values, so a point
    with a NaN/inf coordinate is kept (NaN compares false) and becomes 0 afterwards, and
    it counts in num_points. Only the real rows are rotated; padding rows stay +0.0
    (LMDrive rotates all rows, which gives the same zeros). The shuffle is
    rng.permutation(K) of the K kept points, as before: the same rng gives the same rows.
    """
    if out is None:
        out = np.empty((MAX_POINTS, POINT_FEATURES), np.float32)
    if points.dtype not in _KERNEL_FLOATS:                     # float16, longdouble
        points = points.astype(np.float64)
    keep = kernels.lidar_keep(points, EGO_HALF_SIZE)             # [K] int64
    order = rng.permutation(len(keep))[:MAX_POINTS]             # shuffle, then cut
    kernels.lidar_fill(points, keep, order, out)
    return out, len(order)


def lidar_cells(lidar: np.ndarray, num_points: int, vision: VisionConfig,
                out: np.ndarray | None = None) -> np.ndarray:
    """Preprocessed points f32 [M, 4] (the first num_points real) -> each point's pillar
    cell in the vision encoder's G x G canvas, int64 [M], -1 for padding and for points
    outside the grid (kernels.lidar_cells). Written into out if given."""
    if out is None:
        out = np.empty(lidar.shape[0], np.int64)
    (x0, x1), (y0, y1) = vision.x_range, vision.y_range
    kernels.lidar_cells(lidar, num_points, np.float32(x0), np.float32(x1), np.float32(y0),
                        np.float32(y1), np.float32(vision.pixels_per_metre),
                        vision.grid_size, out)
    return out


def alloc_inputs() -> dict[str, np.ndarray]:
    """Output buffers for preprocess(..., out=): the encoder stage inputs, batch 1."""
    out = {view: np.empty((1, 3, crop, crop), np.float32)
           for view, (_, _, crop, _) in VIEWS.items()}
    out["lidar"] = np.empty((1, MAX_POINTS, POINT_FEATURES), np.float32)
    out["lidar_cells"] = np.empty((1, MAX_POINTS), np.int64)
    out["speed"] = np.empty((1, 1), np.float32)
    return out


def _fill_lidar(frame: Frame, rng: np.random.Generator, vision: VisionConfig,
                out: dict[str, np.ndarray]) -> int:
    """out's lidar and lidar_cells from the frame's points; returns num_points."""
    _, n = preprocess_lidar(frame.lidar, rng, out["lidar"][0])
    lidar_cells(out["lidar"][0], n, vision, out["lidar_cells"][0])
    return n


def preprocess(frame: Frame, rng: np.random.Generator, vision: VisionConfig,
               out: dict[str, np.ndarray] | None = None) -> dict[str, np.ndarray]:
    """Frame -> encoder stage inputs (all but the instruction ones), batch 1:

    front f32 [1,3,224,224]; left, right, rear, focus f32 [1,3,128,128];
    lidar f32 [1,40000,4]; lidar_cells int64 [1,40000] (the pillar cell of each point in
    `vision`'s grid, -1 for none); speed f32 [1,1].
    rng drives the LiDAR shuffle (the only randomness). Raises FrameError on a bad frame
    (validate() without the timestamp order check). One thread; see Preprocessor for two.

    out: buffers from alloc_inputs() to fill and return (the next call overwrites them);
    None allocates new arrays (about 1.3 MB, which callers may keep).
    """
    validate(frame)
    if out is None:
        out = alloc_inputs()
    for view, (cam, _, _, _) in VIEWS.items():
        preprocess_image(getattr(frame, cam), view, out[view])
    _fill_lidar(frame, rng, vision, out)
    out["speed"][0, 0] = frame.speed
    return out


class Preprocessor:
    """preprocess() into buffers allocated once, on one or two threads.

    Call it as preprocess: `p(frame, rng)` returns its own buffers, which the next call
    overwrites (copy what you keep). With threads=2 a worker thread computes the upper
    part of every camera view's rows while the calling thread computes the rest and the
    LiDAR (the kernels release the GIL); the outputs are the same as with one thread.
    close() stops the worker.
    """

    # threads=2: the worker's share of each view's rows. The caller also runs the LiDAR
    # (~0.75 ms against ~5 ms of views, process CPU on this host), so it takes fewer rows.
    WORKER_SHARE = 0.57

    def __init__(self, vision: VisionConfig, threads: int = 1):
        if threads not in (1, 2):
            raise ValueError(f"threads must be 1 or 2, got {threads}")
        self.threads, self.vision = threads, vision
        self.out = alloc_inputs()
        # (camera, plan, output planes [3, S, S]) for each view
        shares = (self.WORKER_SHARE, 1.0 - self.WORKER_SHARE) if threads == 2 else (1.0,)
        self._views = [(cam, resize_plan(CAMERA_SHAPES[cam][:2], size, crop, method, shares),
                        self.out[view][0]) for view, (cam, size, crop, method) in VIEWS.items()]
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="preprocess") if threads == 2 else None

    def _images(self, frame: Frame, part: int) -> None:
        for cam, plan, planes in self._views:
            plan.run(getattr(frame, cam), _PIXEL_SCALE, _PIXEL_BIAS, planes, part)

    def __call__(self, frame: Frame, rng: np.random.Generator) -> dict[str, np.ndarray]:
        validate(frame)
        out = self.out
        if self._pool is None:
            self._images(frame, 0)
        else:
            upper = self._pool.submit(self._images, frame, 0)
            self._images(frame, 1)
        _fill_lidar(frame, rng, self.vision, out)
        out["speed"][0, 0] = frame.speed
        if self._pool is not None:
            upper.result()
        return out

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown()


# ------------------------------------------------------------------ numpy reference
# The implementation before the compiled kernels (edge/kernels.py), kept as the reference
# that tests/test_sensors.py holds preprocess() to and bench/preprocess_speed.py times.

def preprocess_image_reference(img: np.ndarray, view: str) -> np.ndarray:
    """preprocess_image through numpy: resize_crop_reference, then scale and bias."""
    _, size, crop, method = VIEWS[view]
    hwc = resize_crop_reference(img, size, crop, method)        # [S, S, 3], 0..255
    hwc *= _PIXEL_SCALE
    hwc += _PIXEL_BIAS
    return np.ascontiguousarray(hwc.transpose(2, 0, 1))[None]  # [1, 3, S, S]


def preprocess_lidar_reference(points: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, int]:
    """preprocess_lidar through numpy (boolean mask, fancy-index gather, in-place rotate)."""
    xyzi = points[:, :POINT_FEATURES]
    x, y = xyzi[:, 0], xyzi[:, 1]
    h = EGO_HALF_SIZE
    ego = (x > -h) & (x < h) & (y > -h) & (y < h)
    kept = xyzi[~ego]                                   # [K, 4]
    order = rng.permutation(len(kept))[:MAX_POINTS]     # shuffle, then cut
    num_points = len(order)
    out = np.zeros((MAX_POINTS, POINT_FEATURES), np.float32)
    out[:num_points] = kept[order]
    real = out[:num_points]
    real[~np.isfinite(real)] = 0.0
    # rotate_lidar(-90): [x, y] @ [[cos, sin], [-sin, cos]] = [y, -x]; 0 - x keeps +0.0
    x_old = real[:, 0].copy()
    real[:, 0] = real[:, 1]
    np.subtract(0.0, x_old, out=real[:, 1])
    return out, num_points


def lidar_cells_reference(lidar: np.ndarray, num_points: int, vision: VisionConfig) -> np.ndarray:
    """lidar_cells through numpy (float32 arithmetic, as the kernel and the model)."""
    (x0, x1), (y0, y1) = (np.float32(v) for v in vision.x_range), (np.float32(v) for v in vision.y_range)
    ppm, g = np.float32(vision.pixels_per_metre), vision.grid_size
    x, y = lidar[:, 0], lidar[:, 1]
    valid = (np.arange(len(lidar)) < num_points) & (x >= x0) & (x < x1) & (y >= y0) & (y < y1)
    ix = np.floor(np.clip((x - x0) * ppm, np.float32(0), np.float32(g - 1))).astype(np.int64)
    iy = np.floor(np.clip((y - y0) * ppm, np.float32(0), np.float32(g - 1))).astype(np.int64)
    return np.where(valid, (g - 1 - ix) * g + iy, -1)


def preprocess_reference(frame: Frame, rng: np.random.Generator,
                         vision: VisionConfig) -> dict[str, np.ndarray]:
    """preprocess() through the numpy reference (same keys, shapes, dtypes)."""
    validate(frame)
    out = {view: preprocess_image_reference(getattr(frame, cam), view)
           for view, (cam, _, _, _) in VIEWS.items()}
    lidar, n = preprocess_lidar_reference(frame.lidar, rng)
    out["lidar"] = lidar[None]
    out["lidar_cells"] = lidar_cells_reference(lidar, n, vision)[None]
    out["speed"] = np.array([[frame.speed]], np.float32)
    return out
