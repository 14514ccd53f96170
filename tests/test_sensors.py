"""Frame validation and preprocessing (edge/sensors.py, edge/imageops.py, edge/kernels.py)."""
from __future__ import annotations

import subprocess
import sys
import time

import numpy as np
import pytest

from edge.config import FRONT_SIZE, MAX_POINTS, SIDE_SIZE, VisionConfig
from edge.imageops import center_crop_offset, resize_crop, resize_crop_reference
from edge.sensors import (IMAGENET_MEAN, IMAGENET_STD, MAX_RAW_POINTS, Frame, FrameError,
                          Preprocessor, alloc_inputs, preprocess, preprocess_lidar,
                          preprocess_lidar_reference, preprocess_reference, validate)
from world.source import SyntheticSource

VISION = VisionConfig()


def make_frame(**over) -> Frame:
    rng = np.random.default_rng(0)
    fields = dict(
        front=rng.integers(0, 256, (900, 1200, 3), dtype=np.uint8),
        left=rng.integers(0, 256, (300, 400, 3), dtype=np.uint8),
        right=rng.integers(0, 256, (300, 400, 3), dtype=np.uint8),
        rear=rng.integers(0, 256, (300, 400, 3), dtype=np.uint8),
        lidar=rng.uniform(-30, 30, (1000, 4)).astype(np.float32),
        speed=5.0, instruction="Go straight and follow the lane.", notice=None, timestamp=1.0,
    )
    fields.update(over)
    return Frame(**fields)


def smooth_image(h: int, w: int, seed: int = 0) -> np.ndarray:
    """Blocky gradients plus 5% noise pixels: edges, overshoot and flat areas."""
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 256, (h // 10 + 1, w // 10 + 1, 3)).astype(np.float32)
    img = np.repeat(np.repeat(small, 10, 0), 10, 1)[:h, :w]
    noise = rng.integers(0, 256, (h, w, 3))
    return np.where(rng.random((h, w, 1)) < 0.05, noise, img).astype(np.uint8)


# ------------------------------------------------------------------------- preprocess

def test_preprocess_keys_shapes_dtypes():
    out = preprocess(make_frame(), np.random.default_rng(0), VISION)
    expected = {
        "front": ((1, 3, FRONT_SIZE, FRONT_SIZE), np.float32),
        "left": ((1, 3, SIDE_SIZE, SIDE_SIZE), np.float32),
        "right": ((1, 3, SIDE_SIZE, SIDE_SIZE), np.float32),
        "rear": ((1, 3, SIDE_SIZE, SIDE_SIZE), np.float32),
        "focus": ((1, 3, SIDE_SIZE, SIDE_SIZE), np.float32),
        "lidar": ((1, MAX_POINTS, 4), np.float32),
        "lidar_cells": ((1, MAX_POINTS), np.int64),
        "speed": ((1, 1), np.float32),
    }
    assert set(out) == set(expected)
    for k, (shape, dtype) in expected.items():
        assert out[k].shape == shape and out[k].dtype == dtype, k
        assert out[k].flags.c_contiguous, k
    assert out["speed"][0, 0] == 5.0


def test_constant_image_normalisation():
    rgb = (200, 100, 30)
    front = np.empty((900, 1200, 3), np.uint8)
    side = np.empty((300, 400, 3), np.uint8)
    front[:], side[:] = rgb, rgb
    out = preprocess(make_frame(front=front, left=side, right=side, rear=side), np.random.default_rng(0), VISION)
    want = [(v / 255 - m) / s for v, m, s in zip(rgb, IMAGENET_MEAN, IMAGENET_STD)]
    for view in ("front", "left", "right", "rear", "focus"):
        for c in range(3):
            np.testing.assert_allclose(out[view][0, c], want[c], atol=1e-5, err_msg=view)
    assert abs(out["front"][0, 0, 0, 0] - 1.3070) < 1e-3       # (200/255 - .485) / .229


def _marker_lands(img_shape, out_wh, crop, method, target):
    """Put a bright block where crop pixel `target` (row, col) samples the source."""
    h, w = img_shape
    (ow, oh), (r, c) = out_wh, target
    sy, sx = h / oh, w / ow
    src_r = int((r + center_crop_offset(oh, crop) + 0.5) * sy)
    src_c = int((c + center_crop_offset(ow, crop) + 0.5) * sx)
    img = np.zeros((h, w, 3), np.uint8)
    half_r, half_c = max(int(sy), 1), max(int(sx), 1)
    img[src_r - half_r:src_r + half_r + 1, src_c - half_c:src_c + half_c + 1] = 255
    out = resize_crop(img, out_wh, crop, method)[..., 0]
    return np.unravel_index(np.argmax(out), out.shape)


@pytest.mark.parametrize("img_shape,out_wh,crop,method,target", [
    ((900, 1200), (341, 256), 224, "pil-bicubic", (10, 200)),   # front: offsets (16, 58)
    ((300, 400), (195, 146), 128, "pil-bicubic", (120, 5)),     # side: offsets (9, 34)
    ((900, 1200), (800, 600), 128, "cv2-linear", (3, 90)),      # focus: offsets (236, 336)
])
def test_centre_crop_geometry(img_shape, out_wh, crop, method, target):
    assert _marker_lands(img_shape, out_wh, crop, method, target) == target


def test_crop_offsets_match_torchvision_rounding():
    # torchvision CenterCrop: int(round((size - crop) / 2)); Python rounds half to even
    assert center_crop_offset(341, 224) == 58
    assert center_crop_offset(256, 224) == 16
    assert center_crop_offset(195, 128) == 34
    assert center_crop_offset(146, 128) == 9
    assert (center_crop_offset(800, 128), center_crop_offset(600, 128)) == (336, 236)


@pytest.mark.parametrize("shape,out_wh,crop", [
    ((900, 1200), (341, 256), 224), ((300, 400), (195, 146), 128)])
@pytest.mark.parametrize("method,filter_name", [("pil-bicubic", "BICUBIC"),
                                                ("pil-bilinear", "BILINEAR")])
def test_resize_matches_pillow(shape, out_wh, crop, method, filter_name):
    Image = pytest.importorskip("PIL.Image")
    img = smooth_image(*shape)
    ref = np.asarray(Image.fromarray(img).resize(out_wh, getattr(Image.Resampling, filter_name)))
    top, left = center_crop_offset(out_wh[1], crop), center_crop_offset(out_wh[0], crop)
    ref = ref[top:top + crop, left:left + crop].astype(np.float32)
    # the compiled path runs Pillow's integer arithmetic: bit-exact
    np.testing.assert_array_equal(resize_crop(img, out_wh, crop, method), ref)
    # the numpy reference runs it in float32: off by one on rare pixels only
    diff = np.abs(resize_crop_reference(img, out_wh, crop, method) - ref) / 255.0
    assert diff.max() <= 1 / 255 + 1e-7
    assert (diff > 0).mean() < 0.01


def test_front_view_equals_lmdrive_transform_with_pillow():
    """The agent's front transform: PIL resize (default BICUBIC), CenterCrop, /255, norm."""
    Image = pytest.importorskip("PIL.Image")
    img = smooth_image(900, 1200, seed=1)
    ref = np.asarray(Image.fromarray(img).resize((341, 256)), np.float32)[16:240, 58:282]
    ref = ((ref / 255.0 - np.array(IMAGENET_MEAN)) / np.array(IMAGENET_STD)).transpose(2, 0, 1)
    got = preprocess(make_frame(front=img), np.random.default_rng(0), VISION)["front"][0]
    assert np.abs(got - ref).max() <= 1 / (255 * min(IMAGENET_STD)) + 1e-5


def test_focus_matches_opencv():
    cv2 = pytest.importorskip("cv2")
    img = smooth_image(900, 1200, seed=2)
    ref = cv2.resize(img, (800, 600))[236:364, 336:464].astype(np.float32)
    np.testing.assert_array_equal(resize_crop(img, (800, 600), 128, "cv2-linear"), ref)


def test_focus_compiled_equals_reference():
    # both run OpenCV's integer arithmetic (the reference is bit-exact against cv2)
    img = smooth_image(900, 1200, seed=3)
    np.testing.assert_array_equal(resize_crop(img, (800, 600), 128, "cv2-linear"),
                                  resize_crop_reference(img, (800, 600), 128, "cv2-linear"))


def test_unknown_resize_method():
    for fn in (resize_crop, resize_crop_reference):
        with pytest.raises(ValueError, match="unknown resize method 'nearest'"):
            fn(np.zeros((10, 10, 3), np.uint8), (5, 5), 4, "nearest")


# ------------------------------------------------- compiled path vs the numpy reference

# One uint8 level in normalised units per channel: 1 / (255 * std) = 0.0171 .. 0.0175.
_LEVEL = np.array([1 / (255 * s) for s in IMAGENET_STD], np.float32)[:, None, None]


def _reference_frames() -> list[Frame]:
    src = SyntheticSource(3)
    return [make_frame(),                                           # uniform noise
            make_frame(front=smooth_image(900, 1200, 1), left=smooth_image(300, 400, 2),
                       right=smooth_image(300, 400, 3), rear=smooth_image(300, 400, 4),
                       lidar=np.random.default_rng(5).uniform(-50, 50, (60_000, 4)).astype(np.float32)),
            *(src.next_frame() for _ in range(3))]                  # the synthetic drive


def test_preprocess_matches_numpy_reference():
    """The tolerance of the compiled path against the implementation it replaced
    (preprocess_reference): camera views within one uint8 level (the reference's float32
    GEMMs round a few pixels in 10^4 differently from Pillow; the compiled path is
    Pillow's integer arithmetic), on at most 0.1% of the values, mean |diff| <= 2e-5;
    everything else identical."""
    for i, frame in enumerate(_reference_frames()):
        got = preprocess(frame, np.random.default_rng(i), VISION)
        ref = preprocess_reference(frame, np.random.default_rng(i), VISION)
        assert set(got) == set(ref)
        for k in ("front", "left", "right", "rear", "focus"):
            assert got[k].shape == ref[k].shape and got[k].dtype == ref[k].dtype, k
            diff = np.abs(got[k] - ref[k])[0]                         # [3, S, S]
            assert (diff <= _LEVEL + 1e-6).all(), (i, k, float(diff.max()))
            assert (diff > 0).mean() <= 1e-3, (i, k)
            assert diff.mean() <= 2e-5, (i, k)
        for k in ("lidar", "lidar_cells", "speed"):
            np.testing.assert_array_equal(got[k], ref[k], err_msg=k)
            assert got[k].dtype == ref[k].dtype, k


@pytest.mark.parametrize("dtype", [np.float32, np.float64, np.float16])
def test_lidar_matches_numpy_reference(dtype):
    rng = np.random.default_rng(4)
    pts = rng.uniform(-3, 3, (5000, 5)).astype(dtype)               # many in the ego box
    pts[::97, 0], pts[::89, 2], pts[::83, 3] = np.nan, np.inf, -np.inf
    pts[::79, 1] = 0.0
    got, n = preprocess_lidar(pts, np.random.default_rng(1))
    ref, n_ref = preprocess_lidar_reference(pts, np.random.default_rng(1))
    assert n == n_ref
    np.testing.assert_array_equal(got, ref)
    np.testing.assert_array_equal(np.signbit(got), np.signbit(ref))     # +0.0 stays +0.0


def test_preprocessor_buffers_and_two_threads_match_preprocess():
    frames = _reference_frames()[:3]
    one, two = Preprocessor(VISION, threads=1), Preprocessor(VISION, threads=2)
    try:
        for i, frame in enumerate(frames):
            want = preprocess(frame, np.random.default_rng(i), VISION)
            for p in (one, two):
                got = p(frame, np.random.default_rng(i))
                assert got is p.out                                   # its own buffers
                for k in want:
                    np.testing.assert_array_equal(got[k], want[k], err_msg=k)
    finally:
        two.close()
    bufs = alloc_inputs()
    assert preprocess(frames[0], np.random.default_rng(0), VISION, bufs) is bufs
    with pytest.raises(ValueError, match="threads must be 1 or 2"):
        Preprocessor(VISION, threads=3)


# ------------------------------------------------------------------------------ lidar

def _points(rows):
    return np.array(rows, np.float32)


def test_lidar_ego_box_dropped_boundary_kept():
    pts = _points([[0.5, 0.5, 0, 1], [-1.1, 1.1, 0, 1],    # inside: dropped
                   [1.2, 0.0, 0, 1], [0.0, -1.2, 0, 1],    # on the boundary: kept (strict <)
                   [5.0, 0.0, 0, 1]])
    lidar, n = preprocess_lidar(pts, np.random.default_rng(0))
    assert n == 3
    kept = {tuple(r) for r in lidar[:n].tolist()}
    # rotated: (x, y) -> (y, -x)
    assert kept == {tuple(_points(r).tolist()) for r in
                    ([0.0, -1.2, 0, 1], [-1.2, 0.0, 0, 1], [0.0, -5.0, 0, 1])}


def test_lidar_rotation_and_extra_columns_dropped():
    pts = _points([[3.0, 4.0, -2.0, 0.5, 99.0, 98.0]])
    lidar, n = preprocess_lidar(pts, np.random.default_rng(0))
    assert n == 1
    assert lidar[0].tolist() == [4.0, -3.0, -2.0, 0.5]


def test_lidar_nan_inf_become_zero_and_count():
    pts = _points([[np.nan, 5.0, 1.0, 0.2], [10.0, np.inf, -np.inf, np.nan]])
    lidar, n = preprocess_lidar(pts, np.random.default_rng(0))
    assert n == 2                                # NaN fails the ego test, so it is kept
    assert np.isfinite(lidar).all()
    rows = {tuple(r) for r in lidar[:2].tolist()}
    assert rows == {tuple(_points(r).tolist()) for r in ([5.0, 0.0, 1.0, 0.2], [0, -10, 0, 0])}


def test_lidar_pad_and_cut():
    rng = np.random.default_rng(0)
    few = rng.uniform(2, 30, (10, 4)).astype(np.float32)
    lidar, n = preprocess_lidar(few, rng)
    assert n == 10 and lidar.shape == (MAX_POINTS, 4)
    assert not np.any(lidar[10:]) and not np.signbit(lidar[10:]).any()   # +0.0 padding
    many = rng.uniform(2, 30, (MAX_POINTS + 5000, 4)).astype(np.float32)
    lidar, n = preprocess_lidar(many, rng)
    assert n == MAX_POINTS
    src = {tuple(r) for r in np.stack([many[:, 1], -many[:, 0], many[:, 2], many[:, 3]], 1).tolist()}
    assert all(tuple(r) in src for r in lidar[:100].tolist())
    assert len({tuple(r) for r in lidar.tolist()}) == MAX_POINTS        # no duplicates


def test_lidar_empty_sweep():
    lidar, n = preprocess_lidar(np.zeros((0, 4), np.float32), np.random.default_rng(0))
    assert n == 0 and not lidar.any()
    out = preprocess(make_frame(lidar=np.zeros((0, 5), np.float32)), np.random.default_rng(0), VISION)
    assert (out["lidar_cells"] == -1).all()


def test_lidar_shuffle_follows_rng():
    pts = np.random.default_rng(1).uniform(2, 30, (500, 4)).astype(np.float32)
    a, _ = preprocess_lidar(pts, np.random.default_rng(7))
    b, _ = preprocess_lidar(pts, np.random.default_rng(7))
    c, _ = preprocess_lidar(pts, np.random.default_rng(8))
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert sorted(map(tuple, a[:500].tolist())) == sorted(map(tuple, c[:500].tolist()))


# ---------------------------------------------------------------------------- validate

@pytest.mark.parametrize("over,prev,message", [
    (dict(front=None), None, r"front camera missing \(None\)"),
    (dict(rear=None), None, r"rear camera missing"),
    (dict(left=np.zeros((300, 400, 4), np.uint8)), None,
     r"left camera has shape \(300, 400, 4\), expected \(300, 400, 3\)"),
    (dict(front=np.zeros((600, 800, 3), np.uint8)), None,
     r"front camera has shape \(600, 800, 3\), expected \(900, 1200, 3\)"),
    (dict(right=np.zeros((300, 400, 3), np.float32)), None,
     r"right camera has dtype float32, expected uint8"),
    (dict(front=[[0]]), None, r"front camera must be a numpy array, got list"),
    (dict(speed=float("nan")), None, r"speed is not finite \(nan\)"),
    (dict(speed=float("inf")), None, r"speed is not finite \(inf\)"),
    (dict(speed=-2.0), None, r"speed -2.0 m/s outside \[-1, 100\] m/s"),
    (dict(speed=120.0), None, r"speed 120.0 m/s outside \[-1, 100\] m/s"),
    (dict(speed="fast"), None, r"speed must be a number, got str"),
    (dict(lidar=np.zeros((10, 3), np.float32)), None, r"lidar has shape \(10, 3\), expected \[N, >=4\]"),
    (dict(lidar=np.zeros(40, np.float32)), None, r"lidar has shape \(40,\)"),
    (dict(lidar=np.zeros((10, 4), np.int32)), None, r"lidar has dtype int32, expected float32"),
    (dict(lidar=np.zeros((MAX_RAW_POINTS + 1, 4), np.float32)), None,
     r"lidar has 250001 points, more than 250000"),
    (dict(timestamp=float("nan")), None, r"timestamp is not finite"),
    (dict(timestamp=1.0), 1.0, r"timestamp 1.0 s repeated"),
    (dict(timestamp=0.5), 1.0, r"timestamp 0.5 s out of order \(previous 1.0 s\)"),
    (dict(instruction=None), None, r"instruction must be a str, got NoneType"),
    (dict(instruction=b"Turn left."), None, r"instruction must be a str, got bytes"),
    (dict(instruction="  "), None, r"instruction is empty"),
    (dict(instruction="Turn \ud800 left"), None, r"instruction is not valid text \(unpaired surrogate\)"),
    (dict(instruction="Turn\x00left"), None, r"instruction is not valid text \(control character"),
    (dict(notice=3), None, r"notice must be a str, got int"),
])
def test_validate_errors(over, prev, message):
    with pytest.raises(FrameError, match=message) as info:
        validate(make_frame(**over), prev)
    assert "\n" not in str(info.value)


def test_validate_accepts_good_frames():
    validate(make_frame())
    validate(make_frame(timestamp=1.1), prev_timestamp=1.0)
    validate(make_frame(speed=-1.0, notice="Watch out for the pedestrian ahead."))
    validate(make_frame(speed=100, lidar=np.full((5, 4), np.nan, np.float32)))
    validate(make_frame(lidar=np.zeros((0, 4), np.float32)))
    assert issubclass(FrameError, ValueError)


def test_preprocess_rejects_bad_frame():
    with pytest.raises(FrameError, match="left camera missing"):
        preprocess(make_frame(left=None), np.random.default_rng(0), VISION)


def test_modules_do_not_import_torch():
    code = ("import sys; import edge.sensors, edge.imageops, edge.control, world.source, "
            "edge.answer; sys.exit(1 if 'torch' in sys.modules else 0)")
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0


def test_preprocess_timing():
    frame = make_frame(lidar=np.random.default_rng(0).uniform(-50, 50, (50_000, 4)).astype(np.float32))
    rng = np.random.default_rng(0)
    preprocess(frame, rng, VISION)                                  # warm the weight caches
    times = []
    for _ in range(10):
        t0 = time.perf_counter()
        preprocess(frame, rng, VISION)
        times.append(time.perf_counter() - t0)
    print(f"\npreprocess: min {min(times) * 1e3:.1f} ms, median {np.median(times) * 1e3:.1f} ms")
    assert min(times) < 0.5                                 # generous: shared CI cores
