"""Compiled preprocessing kernels (numba): resize + crop + normalise, and the LiDAR pass.

No torch. Each kernel reproduces one library's integer arithmetic exactly, so its output
is the library's own (edge/imageops.py keeps the numpy reference and explains the
filters):

- `pil_resample`: Pillow's libImaging/Resample.c for 8-bit RGB: 22-bit fixed-point taps,
  horizontal pass first, `(acc + 2**21) >> 22` clipped to 0..255 between the passes and at
  the end. Bit-exact against Pillow.
- `cv2_linear`: OpenCV INTER_LINEAR (11-bit taps, the SIMD path's `>> 4`, `>> 16`,
  `(+2) >> 2`). Bit-exact against cv2.resize.
- `lidar_keep` / `lidar_fill`: the ego-box drop, then gather in shuffled order, NaN/inf
  -> 0, rotate by -90 deg, zero padding.

Both image kernels write normalised float32 planes `out[c, y, x] = v * scale[c] + bias[c]`
(two float32 roundings, as the numpy `hwc *= scale; hwc += bias` did) straight into the
encoder's NCHW input, so there is no separate normalisation or transpose pass.

Speed (why the loops look as they do): the horizontal pass runs over a transposed copy of
each strip of 32 source rows (kept in cache with its output) so that its inner loop is a
contiguous int32 multiply-add over (row, channel), which LLVM vectorises; all integer arithmetic is cast to int32 explicitly
(numba would otherwise widen to int64 and lose half the SIMD lanes). Scratch arrays are
allocated inside the kernels (np.empty, no zeroing; a few microseconds) so that one
compiled kernel can run from several threads at once.

Compiled on first use and cached on disk next to this file (`cache=True`): the first call
in a fresh install takes a few seconds, later processes load the cache in milliseconds.
"""
from __future__ import annotations

import numba as nb
import numpy as np

_PIL_BITS = 22


@nb.njit(inline="always")
def _taps(acc, j_len, src, i0, w):
    """acc[:j_len] += sum_k w[k] * src[i0 + k, :j_len] (int32), four taps per sweep so the
    accumulator is loaded and stored once per four multiply-adds."""
    k_len = w.shape[0]
    k4 = k_len - k_len % 4
    for k in range(0, k4, 4):
        w0, w1, w2, w3 = w[k], w[k + 1], w[k + 2], w[k + 3]
        a, b, c, d = src[i0 + k], src[i0 + k + 1], src[i0 + k + 2], src[i0 + k + 3]
        for j in range(j_len):
            acc[j] = np.int32(acc[j] + np.int32(w0 * np.int32(a[j])) + np.int32(w1 * np.int32(b[j]))
                              + np.int32(w2 * np.int32(c[j])) + np.int32(w3 * np.int32(d[j])))
    for k in range(k4, k_len):
        wk, a = w[k], src[i0 + k]
        for j in range(j_len):
            acc[j] = np.int32(acc[j] + np.int32(wk * np.int32(a[j])))


_STRIP = 32          # source rows per strip of the horizontal pass: its scratch stays in L2


@nb.njit(cache=True, nogil=True)
def pil_resample(img, r0, c0, bh, bw, hx, hw, vy, vw, scale, bias, out):
    """Pillow resample of the band img[r0:r0+bh, c0:c0+bw] (u8 [H, W, 3]) to out (f32 [3, n, n]).

    hx [n] int64: first source column of each output column (absolute), hw [n, Kh] int32
    its taps (22-bit fixed point, zero padded); vy, vw the same for rows. Every tap window
    lies inside the band.
    """
    n_x, n_y = hx.shape[0], vy.shape[0]
    half = np.int32(1 << (_PIL_BITS - 1))
    # horizontal pass, one strip of source rows at a time, into mid[y, xx * 3 + c]
    # (u8, Pillow's intermediate image). The strip is transposed first,
    # t[x, yl * 3 + c] = img[y, x, c], so each tap is a contiguous multiply-add.
    mid = np.empty((bh, n_x * 3), np.uint8)
    t = np.empty((bw, _STRIP * 3), np.uint8)
    acc = np.empty(_STRIP * 3, np.int32)
    hs = np.empty((n_x, _STRIP * 3), np.uint8)          # the strip's output, [xx, yl * 3 + c]
    for s0 in range(0, bh, _STRIP):
        rows = min(_STRIP, bh - s0)
        j_len = rows * 3
        for yl in range(rows):
            src = img[r0 + s0 + yl]
            for x in range(bw):
                t[x, yl * 3] = src[c0 + x, 0]
                t[x, yl * 3 + 1] = src[c0 + x, 1]
                t[x, yl * 3 + 2] = src[c0 + x, 2]
        for xx in range(n_x):
            acc[:j_len] = half
            _taps(acc, j_len, t, hx[xx] - c0, hw[xx])
            hs_row = hs[xx]
            for j in range(j_len):                          # vectorised shift + clip
                hs_row[j] = np.uint8(min(max(acc[j] >> _PIL_BITS, 0), 255))
        for yl in range(rows):                              # transpose back, a row at a time
            dst = mid[s0 + yl]
            for xx in range(n_x):
                dst[xx * 3] = hs[xx, yl * 3]
                dst[xx * 3 + 1] = hs[xx, yl * 3 + 1]
                dst[xx * 3 + 2] = hs[xx, yl * 3 + 2]
    # vertical pass, then normalise into the output planes
    j_len = n_x * 3
    acc = np.empty(j_len, np.int32)
    for yy in range(n_y):
        acc[:] = half
        _taps(acc, j_len, mid, vy[yy] - r0, vw[yy])
        for xx in range(n_x):
            for c in range(3):
                v = acc[xx * 3 + c] >> _PIL_BITS
                v = 0 if v < 0 else (255 if v > 255 else v)
                out[c, yy, xx] = np.float32(v) * scale[c] + bias[c]


@nb.njit(cache=True, nogil=True)
def cv2_linear(img, xi0, xi1, xw0, xw1, yi0, yi1, yw0, yw1, scale, bias, out):
    """OpenCV INTER_LINEAR of img (u8 [H, W, 3]) at the given taps into out (f32 [3, ny, nx]).

    x*/y*: per output column / row, the two source indices and their 11-bit weights.
    """
    for yy in range(yi0.shape[0]):
        ra, rb = yi0[yy], yi1[yy]
        b0, b1 = np.int32(yw0[yy]), np.int32(yw1[yy])
        for xx in range(xi0.shape[0]):
            ca, cb = xi0[xx], xi1[xx]
            a0, a1 = np.int32(xw0[xx]), np.int32(xw1[xx])
            for c in range(3):
                s0 = np.int32(np.int32(img[ra, ca, c]) * a0 + np.int32(img[ra, cb, c]) * a1) >> 4
                s1 = np.int32(np.int32(img[rb, ca, c]) * a0 + np.int32(img[rb, cb, c]) * a1) >> 4
                r = np.int32((np.int32(s0 * b0) >> 16) + (np.int32(s1 * b1) >> 16))
                v = np.int32(r + 2) >> 2
                v = 0 if v < 0 else (255 if v > 255 else v)
                out[c, yy, xx] = np.float32(v) * scale[c] + bias[c]


@nb.njit(cache=True, nogil=True)
def lidar_keep(points, half):
    """Indices of the points outside the ego box |x| < half and |y| < half, in order
    (int64 [K]). The test runs on the raw values: a NaN coordinate is kept."""
    n = points.shape[0]
    idx = np.empty(n, np.int64)
    k = 0
    for i in range(n):
        x, y = points[i, 0], points[i, 1]
        if not (x > -half and x < half and y > -half and y < half):
            idx[k] = i
            k += 1
    return idx[:k]


@nb.njit(cache=True, nogil=True)
def lidar_fill(points, keep, order, out):
    """out[i] = rotate(-90 deg)(finite(points[keep[order[i]], :4])) for i < len(order),
    +0.0 below. out f32 [M, 4]; (x, y) -> (y, 0 - x), so a zero x stays +0.0."""
    n = order.shape[0]
    zero = np.float32(0.0)
    for i in range(n):
        p = keep[order[i]]
        x = np.float32(points[p, 0])
        y = np.float32(points[p, 1])
        z = np.float32(points[p, 2])
        e = np.float32(points[p, 3])
        x = x if np.isfinite(x) else zero
        y = y if np.isfinite(y) else zero
        z = z if np.isfinite(z) else zero
        e = e if np.isfinite(e) else zero
        out[i, 0] = y
        out[i, 1] = zero - x
        out[i, 2] = z
        out[i, 3] = e
    for i in range(n, out.shape[0]):
        for c in range(4):
            out[i, c] = zero


@nb.njit(cache=True, nogil=True)
def lidar_cells(lidar, n, x_min, x_max, y_min, y_max, ppm, grid, out):
    """The pillar cell of each preprocessed point, row-major in the G x G canvas, as the
    reference's PointPillarNet.pillar_cells computes it in float32: valid when i < n and
    x_min <= x < x_max and y_min <= y < y_max, then ix = floor(clamp((x - x_min) * ppm,
    0, G - 1)), iy likewise, cell = (G - 1 - ix) * G + iy; -1 for the rest. lidar f32
    [M, 4] (rotated), out int64 [M]. All float arithmetic here is float32 like the
    reference's; the graphs get integer cells, so no backend's float precision (bf16,
    fp16) can move a point to a cell that does not exist."""
    top = np.float32(grid - 1)
    for i in range(out.shape[0]):
        x, y = lidar[i, 0], lidar[i, 1]
        if i < n and x >= x_min and x < x_max and y >= y_min and y < y_max:
            fx = min(max((x - x_min) * ppm, np.float32(0.0)), top)
            fy = min(max((y - y_min) * ppm, np.float32(0.0)), top)
            out[i] = (grid - 1 - np.int64(np.floor(fx))) * grid + np.int64(np.floor(fy))
        else:
            out[i] = -1
