"""Resize + centre-crop of uint8 RGB images, matching the libraries LMDrive used.

LMDrive's agent (opendilab/LMDrive, leaderboard/team_code/lmdriver_agent.py) prepares
its cameras with two different libraries; this module reproduces both:

- front / left / right / rear: `Resize2FixedSize` = `PIL.Image.resize(size)` with no
  `resample` argument, which Pillow (>= 7) runs as BICUBIC (a = -0.5) with antialiasing
  (kernel support scaled by the downscale factor); then torchvision `CenterCrop`.
- focus: `cv2.resize(front, (800, 600))`, OpenCV INTER_LINEAR: 2 taps, half-pixel
  centres, no antialiasing; then `CenterCrop(128)` and no further resize.

Both are separable. Only the rows and columns that survive the centre crop are computed,
from the band of input pixels they read; per-geometry tables are cached.

- PIL ("pil-bicubic", "pil-bilinear"): precompute_coeffs' weights rounded to PIL's 22-bit
  fixed point, horizontal pass first, round + clip to uint8 between the passes and at
  the end, like libImaging/Resample.c. In the numpy reference the products run as float32
  block-banded GEMMs, which match Pillow to +-1 on a few pixels in 10^4 (float32 vs PIL's
  integer accumulator).
- OpenCV ("cv2-linear"): the 11-bit coefficients and the integer vertical pass of
  VResizeLinearVec_32s8u ((S >> 4) * beta >> 16, summed, (+2) >> 2): bit-exact.

Two implementations of that arithmetic:

- the compiled path (edge/kernels.py, numba), which the runtime uses: `resize_plan` (taps,
  source band, row ranges for threads; cached per geometry) and `resize_crop_normalise`,
  which writes the normalised NCHW planes directly. It runs Pillow's integer accumulator
  itself, so it is bit-exact against Pillow as well as OpenCV;
- the numpy reference above (`resize_crop_reference`), the implementation it replaced,
  which tests/test_sensors.py holds it to (within one uint8 level).

`resize_crop` / `resize_crop_reference` return float32 [crop, crop, 3] (HWC) holding whole
numbers 0..255: the uint8 image the library would have produced, before ToTensor's /255.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Callable

import numpy as np

from edge import kernels

_PIL_PRECISION_BITS = 22          # libImaging/Resample.c: 32 - 8 - 2
_CV_COEF_BITS = 11                # OpenCV INTER_RESIZE_COEF_BITS
_BLOCK = 8                        # outputs per GEMM block (8: least CPU for 3.5x bicubic)


def _triangle(x: np.ndarray) -> np.ndarray:
    x = np.abs(x)
    return np.where(x < 1.0, 1.0 - x, 0.0)


def _cubic(x: np.ndarray, a: float = -0.5) -> np.ndarray:
    x = np.abs(x)
    near = ((a + 2.0) * x - (a + 3.0)) * x * x + 1.0
    far = (((x - 5.0) * x + 8.0) * x - 4.0) * a
    return np.where(x < 1.0, near, np.where(x < 2.0, far, 0.0))


# PIL filter name -> (support in input pixels at scale 1, kernel)
_PIL_FILTERS: dict[str, tuple[float, Callable[[np.ndarray], np.ndarray]]] = {
    "bilinear": (1.0, _triangle),
    "bicubic": (2.0, _cubic),
}


@lru_cache(maxsize=None)
def pil_weights(in_size: int, out_size: int, filter_name: str) -> np.ndarray:
    """PIL's resampling matrix [out_size, in_size] float64, as precompute_coeffs builds it,
    with coefficients rounded to PIL's 22-bit fixed point."""
    support0, kernel = _PIL_FILTERS[filter_name]
    scale = in_size / out_size
    filterscale = max(scale, 1.0)
    support = support0 * filterscale
    w = np.zeros((out_size, in_size), dtype=np.float64)
    for xx in range(out_size):
        center = (xx + 0.5) * scale
        xmin = max(int(center - support + 0.5), 0)      # C cast truncates toward 0
        xmax = min(int(center + support + 0.5), in_size)
        taps = kernel((np.arange(xmin, xmax) - center + 0.5) / filterscale)
        total = taps.sum()
        if total != 0.0:
            taps = taps / total
        w[xx, xmin:xmax] = taps
    one = float(1 << _PIL_PRECISION_BITS)
    fixed = np.where(w < 0, np.trunc(w * one - 0.5), np.trunc(w * one + 0.5))
    return fixed / one


def center_crop_offset(size: int, crop: int) -> int:
    """torchvision CenterCrop's offset: int(round((size - crop) / 2)), round half to even."""
    if crop > size:
        raise ValueError(f"crop {crop} larger than the resized size {size}")
    return int(round((size - crop) / 2.0))


@dataclass(frozen=True)
class _Banded:
    """Rows [start, start+n) of a banded [out, in] matrix, as GEMM blocks.

    apply(x [hi - lo, M]) -> [n, M], where x holds input rows lo..hi-1.
    """
    lo: int
    hi: int
    n: int
    blocks: tuple[tuple[int, int, int, int, np.ndarray], ...]   # o0, o1, i0, i1 (rel. lo), w

    @staticmethod
    def build(w: np.ndarray, start: int, n: int) -> "_Banded":
        w = w[start:start + n]
        nz = w != 0.0
        first = nz.argmax(axis=1)
        last = w.shape[1] - nz[:, ::-1].argmax(axis=1)          # exclusive
        lo, hi = int(first.min()), int(last.max())
        blocks = []
        for o0 in range(0, n, _BLOCK):
            o1 = min(o0 + _BLOCK, n)
            i0, i1 = int(first[o0:o1].min()), int(last[o0:o1].max())
            blocks.append((o0, o1, i0 - lo, i1 - lo,
                           np.ascontiguousarray(w[o0:o1, i0:i1], dtype=np.float32)))
        return _Banded(lo, hi, n, tuple(blocks))

    def apply(self, x: np.ndarray) -> np.ndarray:
        out = np.empty((self.n, x.shape[1]), dtype=np.float32)
        for o0, o1, i0, i1, w in self.blocks:
            np.matmul(w, x[i0:i1], out=out[o0:o1])
        return out


@dataclass(frozen=True)
class _PilPlan:
    horizontal: _Banded      # over input columns -> crop columns
    vertical: _Banded        # over input rows -> crop rows


@lru_cache(maxsize=None)
def _pil_plan(in_hw: tuple[int, int], out_wh: tuple[int, int], crop: int,
              filter_name: str) -> _PilPlan:
    (in_h, in_w), (out_w, out_h) = in_hw, out_wh
    return _PilPlan(
        _Banded.build(pil_weights(in_w, out_w, filter_name), center_crop_offset(out_w, crop), crop),
        _Banded.build(pil_weights(in_h, out_h, filter_name), center_crop_offset(out_h, crop), crop),
    )


def _round_u8(x: np.ndarray) -> np.ndarray:
    # round half up, as fixed-point (acc + half) >> bits does, then clip to 0..255
    np.floor(x + 0.5, out=x)
    return np.clip(x, 0.0, 255.0, out=x)


def _swap_pixel_axes(x: np.ndarray) -> np.ndarray:
    """[A, B, 3] -> contiguous [B, A, 3]. Moves whole pixels (one 3-item void each),
    which numpy copies faster than a 3-D transpose."""
    pixels = np.ascontiguousarray(x).view(np.dtype((np.void, 3 * x.itemsize)))[..., 0]
    t = np.ascontiguousarray(pixels.T)                                 # [B, A] pixels
    return t.view(x.dtype).reshape(t.shape[0], t.shape[1], 3)


def _pil_resize_crop(img: np.ndarray, out_wh, crop: int, filter_name: str) -> np.ndarray:
    p = _pil_plan(img.shape[:2], out_wh, crop, filter_name)
    h, v = p.horizontal, p.vertical
    band = img[v.lo:v.hi, h.lo:h.hi]                                   # [bh, bw, 3] u8
    bh, bw = band.shape[:2]
    x = _swap_pixel_axes(band).astype(np.float32)                      # [bw, bh, 3]
    tmp = _round_u8(h.apply(x.reshape(bw, bh * 3)))                    # [crop, bh*3]
    tmp = _swap_pixel_axes(tmp.reshape(crop, bh, 3))                   # [bh, crop, 3]
    out = _round_u8(v.apply(tmp.reshape(bh, crop * 3)))                # [crop, crop*3]
    return out.reshape(crop, crop, 3)


@dataclass(frozen=True)
class _Cv2Taps:
    i0: np.ndarray           # [crop] int64 first input index (absolute)
    i1: np.ndarray           # [crop] second input index
    w0: np.ndarray           # [crop] int64 weights, sum 2**11
    w1: np.ndarray


def _cv2_taps(in_size: int, out_size: int, start: int, n: int) -> _Cv2Taps:
    # OpenCV resize(): fx = (float)((dx + 0.5) * scale - 0.5), sx = floor(fx), borders clamp
    dx = np.arange(start, start + n)
    fx = ((dx + 0.5) * (in_size / out_size) - 0.5).astype(np.float32)
    sx = np.floor(fx).astype(np.int64)
    fx = fx - sx
    fx, sx = np.where(sx < 0, 0.0, fx), np.maximum(sx, 0)
    edge = sx >= in_size - 1
    fx, sx = np.where(edge, 0.0, fx), np.where(edge, in_size - 1, sx)
    one = 1 << _CV_COEF_BITS
    return _Cv2Taps(sx, np.minimum(sx + 1, in_size - 1),
                    np.rint((1.0 - fx) * one).astype(np.int64), np.rint(fx * one).astype(np.int64))


@lru_cache(maxsize=None)
def _cv2_plan(in_hw: tuple[int, int], out_wh: tuple[int, int], crop: int):
    (in_h, in_w), (out_w, out_h) = in_hw, out_wh
    return (_cv2_taps(in_w, out_w, center_crop_offset(out_w, crop), crop),
            _cv2_taps(in_h, out_h, center_crop_offset(out_h, crop), crop))


def _cv2_resize_crop(img: np.ndarray, out_wh, crop: int) -> np.ndarray:
    tx, ty = _cv2_plan(img.shape[:2], out_wh, crop)
    rows, cols = np.concatenate([ty.i0, ty.i1]), np.concatenate([tx.i0, tx.i1])
    band = img[np.ix_(rows, cols)].astype(np.int32)                    # [2*crop, 2*crop, 3]
    # horizontal: S = p0 * a0 + p1 * a1 (scale 2**11), then >> 4 as the SIMD path packs it
    s = (band[:, :crop] * tx.w0[:, None] + band[:, crop:] * tx.w1[:, None]) >> 4
    r = ((s[:crop] * ty.w0[:, None, None]) >> 16) + ((s[crop:] * ty.w1[:, None, None]) >> 16)
    return np.clip((r + 2) >> 2, 0, 255).astype(np.float32)            # [crop, crop, 3]


# method name -> reference implementation (img, (W, H), crop) -> [crop, crop, 3] f32
_REFERENCE: dict[str, Callable[[np.ndarray, tuple[int, int], int], np.ndarray]] = {
    "pil-bicubic": lambda img, wh, c: _pil_resize_crop(img, wh, c, "bicubic"),
    "pil-bilinear": lambda img, wh, c: _pil_resize_crop(img, wh, c, "bilinear"),
    "cv2-linear": _cv2_resize_crop,
}
METHODS = tuple(_REFERENCE)


def _check_method(method: str) -> None:
    if method not in _REFERENCE:
        raise ValueError(f"unknown resize method {method!r}; known: {', '.join(METHODS)}")


def resize_crop_reference(img: np.ndarray, out_wh: tuple[int, int], crop: int,
                          method: str) -> np.ndarray:
    """The numpy reference: resize an RGB image [H, W, 3] uint8 to out_wh = (W, H), then
    centre-crop crop x crop. Returns float32 [crop, crop, 3] with whole numbers 0..255
    (what the library's uint8 output holds). method: one of METHODS.

    Slow (5-15 ms for the front view); the runtime uses `resize_crop_normalise`, which
    tests/test_sensors.py holds to this function.
    """
    _check_method(method)
    return _REFERENCE[method](img, (int(out_wh[0]), int(out_wh[1])), int(crop))


# ------------------------------------------------------------------ compiled fast path

def _pil_taps(w: np.ndarray, start: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Rows [start, start+n) of a PIL weight matrix [out, in] as (first input index [n]
    int64, taps [n, K] int32 in 22-bit fixed point). Windows near the far edge start
    earlier (leading zero taps) so every window of K lies inside the input."""
    w = w[start:start + n]
    nz = w != 0.0
    first = nz.argmax(axis=1)
    last = w.shape[1] - nz[:, ::-1].argmax(axis=1)                 # exclusive
    k = int((last - first).max())
    begin = np.minimum(first, w.shape[1] - k)
    taps = np.zeros((n, k), np.int32)
    for i in range(n):
        o = first[i] - begin[i]
        fixed = np.rint(w[i, first[i]:last[i]] * (1 << _PIL_PRECISION_BITS))
        taps[i, o:o + last[i] - first[i]] = fixed.astype(np.int32)  # exact: pil_weights is k / 2**22
    return begin.astype(np.int64), taps


@dataclass(frozen=True)
class ResizePlan:
    """One view's resize + centre crop, precomputed: taps, the source band, the kernel,
    for each of len(parts) ranges of output rows (so that threads can share a view).

    run(img, scale, bias, out, part) writes out[c, y, x] = v * scale[c] + bias[c] (f32
    [3, crop, crop]) for the rows of that part (all rows for part=None), v the library's
    uint8 output pixel.
    """
    method: str
    in_hw: tuple[int, int]
    crop: int
    parts: tuple[tuple[int, int, tuple], ...]   # (first row, end row, the kernel's geometry)

    def run(self, img: np.ndarray, scale: np.ndarray, bias: np.ndarray, out: np.ndarray,
            part: int | None = None) -> None:
        if img.shape != (*self.in_hw, 3) or img.dtype != np.uint8:
            raise ValueError(f"image {img.shape} {img.dtype}, plan for {(*self.in_hw, 3)} uint8")
        if out.shape != (3, self.crop, self.crop) or out.dtype != np.float32:
            raise ValueError(f"out {out.shape} {out.dtype}, expected {(3, self.crop, self.crop)} float32")
        kernel = _KERNELS[self.method]
        for y0, y1, args in self.parts if part is None else self.parts[part:part + 1]:
            kernel(img, *args, scale, bias, out[:, y0:y1])


# method -> compiled kernel (img, *geometry, scale, bias, out)
_KERNELS = {"pil-bicubic": kernels.pil_resample, "pil-bilinear": kernels.pil_resample,
            "cv2-linear": kernels.cv2_linear}


def _row_ranges(n: int, shares: tuple[float, ...]) -> list[tuple[int, int]]:
    """n rows cut into consecutive ranges in proportion to shares."""
    total, edges, acc = float(sum(shares)), [0], 0.0
    for share in shares:
        acc += share
        edges.append(int(round(n * acc / total)))
    return list(zip(edges[:-1], edges[1:]))


@lru_cache(maxsize=None)
def resize_plan(in_hw: tuple[int, int], out_wh: tuple[int, int], crop: int, method: str,
                shares: tuple[float, ...] = (1.0,)) -> ResizePlan:
    """The ResizePlan of an [H, W, 3] image resized to out_wh = (W, H), centre crop `crop`,
    its output rows cut into len(shares) consecutive ranges in proportion to shares (each
    part reads only the source rows it needs)."""
    _check_method(method)
    (in_h, in_w), (out_w, out_h) = (int(in_hw[0]), int(in_hw[1])), (int(out_wh[0]), int(out_wh[1]))
    ranges = _row_ranges(int(crop), tuple(float(x) for x in shares))
    if method == "cv2-linear":
        tx, ty = _cv2_plan((in_h, in_w), (out_w, out_h), crop)
        x = tuple(np.ascontiguousarray(a, np.int64) for a in (tx.i0, tx.i1, tx.w0, tx.w1))
        y = tuple(np.ascontiguousarray(a, np.int64) for a in (ty.i0, ty.i1, ty.w0, ty.w1))
        geometry = [x + tuple(a[y0:y1] for a in y) for y0, y1 in ranges]
    else:
        name = method.removeprefix("pil-")
        hx, hw = _pil_taps(pil_weights(in_w, out_w, name), center_crop_offset(out_w, crop), crop)
        vy, vw = _pil_taps(pil_weights(in_h, out_h, name), center_crop_offset(out_h, crop), crop)
        c0 = int(hx.min())
        bw = int(hx.max()) + hw.shape[1] - c0
        geometry = []
        for y0, y1 in ranges:                   # the band of source rows this part reads
            r0 = int(vy[y0:y1].min())
            bh = int(vy[y0:y1].max()) + vw.shape[1] - r0
            geometry.append((r0, c0, bh, bw, hx, hw, vy[y0:y1].copy(), vw[y0:y1].copy()))
    return ResizePlan(method, (in_h, in_w), int(crop),
                      tuple((y0, y1, g) for (y0, y1), g in zip(ranges, geometry)))


def resize_crop_normalise(img: np.ndarray, out_wh: tuple[int, int], crop: int, method: str,
                          scale: np.ndarray, bias: np.ndarray, out: np.ndarray) -> np.ndarray:
    """resize_crop, then out[c] = v * scale[c] + bias[c] into out (f32 [3, crop, crop]),
    in one compiled pass. Returns out."""
    resize_plan(img.shape[:2], (int(out_wh[0]), int(out_wh[1])), int(crop), method).run(
        img, scale, bias, out)
    return out


_ONE = np.ones(3, np.float32)
_ZERO = np.zeros(3, np.float32)


def resize_crop(img: np.ndarray, out_wh: tuple[int, int], crop: int, method: str) -> np.ndarray:
    """Resize an RGB image [H, W, 3] uint8 to out_wh = (W, H), then centre-crop crop x crop.

    Returns float32 [crop, crop, 3] with whole numbers 0..255 (what the library's uint8
    output holds). method: one of METHODS. The compiled path (bit-exact against Pillow /
    OpenCV); `resize_crop_reference` is the numpy reference.
    """
    chw = np.empty((3, int(crop), int(crop)), np.float32)
    resize_crop_normalise(img, out_wh, crop, method, _ONE, _ZERO, chw)
    return np.ascontiguousarray(chw.transpose(1, 2, 0))
