"""Compiled kernels for the world's sensors (numba): the ground under each camera pixel
or LiDAR ray in road coordinates, its material, convex polygon fill, ray-box casts.

The road near the ego is handed over as its centreline sampled every `ds` m from arc
length `s0` (world u, w and heading psi); a point's (s, d) is its nearest centreline
sample refined on that sample's tangent, searched by walking from the previous point's
sample (neighbouring pixels and rays are close, so a walk is a few steps).
"""
from __future__ import annotations

import math

import numba as nb
import numpy as np

# Materials (index into the palettes of world.render and world.lidar)
GRASS, SHOULDER, ASPHALT, MARKING, BARRIER = 0, 1, 2, 3, 4
DASH_PERIOD, DASH_ON = 12.0, 6.0       # m: lane dashes, on for the first DASH_ON
LINE_HALF = 0.075                      # m: half a painted line's width


@nb.njit(cache=True, nogil=True, inline="always")
def _nearest(pu, pw, cu, cw, k):
    """Walk from sample k to the centreline sample nearest (pu, pw)."""
    n = cu.shape[0]
    best = (pu - cu[k]) ** 2 + (pw - cw[k]) ** 2
    while True:
        moved = False
        for j in (k - 1, k + 1):
            if 0 <= j < n:
                dd = (pu - cu[j]) ** 2 + (pw - cw[j]) ** 2
                if dd < best:
                    best, k, moved = dd, j, True
                    break
        if not moved:
            return k


@nb.njit(cache=True, nogil=True, inline="always")
def _road_sd(pu, pw, cu, cw, cpsi, s0, ds, k):
    """(s, d, k) of world point (pu, pw); k the nearest sample (warm start in)."""
    k = _nearest(pu, pw, cu, cw, k)
    c, sn = math.cos(cpsi[k]), math.sin(cpsi[k])
    du, dw = pu - cu[k], pw - cw[k]
    return s0 + k * ds + du * c + dw * sn, -du * sn + dw * c, k


@nb.njit(cache=True, nogil=True, inline="always")
def material(s, d, half_width, lane_width, barrier_d, stops):
    """The ground's material at road point (s, d); stops: stop-line arc lengths."""
    ad = abs(d)
    if ad > barrier_d:
        return GRASS
    if ad > half_width:
        return SHOULDER
    if abs(ad - (half_width - 0.2)) < LINE_HALF:
        return MARKING                                    # solid edge lines
    if abs(ad - lane_width / 2) < LINE_HALF and (s % DASH_PERIOD) < DASH_ON:
        return MARKING                                    # dashed lane lines
    for j in range(stops.shape[0]):
        if stops[j] - 0.5 <= s <= stops[j]:
            return MARKING
    return ASPHALT


@nb.njit(cache=True, nogil=True, inline="always")
def _hash01(a, b):
    """A value in [0, 1) from two integers (world texture: anchored to the ground)."""
    h = (a * 73856093) ^ (b * 19349663)
    h = (h ^ (h >> 13)) * 1274126177
    return ((h ^ (h >> 16)) & 0xFFFF) / 65536.0


@nb.njit(cache=True, nogil=True)
def ground_image(gx, gy, valid, ego_u, ego_w, ego_psi, cu, cw, cpsi, s0, ds,
                 half_width, lane_width, barrier_d, barrier_h, cam_h, stops, palette,
                 tint, out):
    """Shade every ground pixel of one camera into out (u8 [H, W, 3]).

    gx, gy: each pixel's ground point in the rig frame (f32 [H, W], m); valid: the pixel's
    ray meets the ground within range. palette f32 [5, 3] per material; tint f32 [3]
    (the episode's light). A pixel whose ray crosses a barrier below barrier_h shows the
    barrier. Texture: +-10% brightness hashed from the 0.25 m world cell (and 2 m cells
    for grass), so it moves with the world, not with the seed."""
    h, w = gx.shape
    c, sn = math.cos(ego_psi), math.sin(ego_psi)
    _, d_cam, k = _road_sd(ego_u, ego_w, cu, cw, cpsi, s0, ds, 0)
    for r in range(h):
        for col in range(w):
            if not valid[r, col]:
                continue
            x, y = gx[r, col], gy[r, col]
            pu = ego_u + x * c - y * sn
            pw = ego_w + x * sn + y * c
            s, d, k = _road_sd(pu, pw, cu, cw, cpsi, s0, ds, k)
            m = material(s, d, half_width, lane_width, barrier_d, stops)
            if m == GRASS:
                # the ray crossed the barrier first (the camera is inside it): its
                # height there, at the fraction of the way out to the ground point
                span = abs(d) - abs(d_cam)
                if span > 1e-3 and abs(d_cam) < barrier_d:
                    lam = (barrier_d - abs(d_cam)) / span
                    if cam_h * (1.0 - lam) < barrier_h:
                        m = BARRIER
            iu, iw = int(math.floor(pu * 4.0)), int(math.floor(pw * 4.0))
            jitter = 0.9 + 0.2 * _hash01(iu, iw)
            if m == GRASS:
                jitter *= 0.85 + 0.3 * _hash01(iu >> 3, iw >> 3)
            for ch in range(3):
                v = palette[m, ch] * tint[ch] * jitter
                out[r, col, ch] = 255 if v > 255 else (0 if v < 0 else np.uint8(v))


@nb.njit(cache=True, nogil=True)
def fill_convex(img, px, py, n, colour):
    """Fill the convex polygon of n vertices (px, py in pixels, either winding) with
    colour (u8 [3]): scanlines through pixel centres."""
    h, w = img.shape[0], img.shape[1]
    ymin, ymax = 1e30, -1e30
    for i in range(n):
        ymin = min(ymin, py[i])
        ymax = max(ymax, py[i])
    r0 = max(int(math.ceil(ymin - 0.5)), 0)
    r1 = min(int(math.floor(ymax - 0.5)), h - 1)
    for r in range(r0, r1 + 1):
        yc = r + 0.5
        xl, xr = 1e30, -1e30
        for i in range(n):
            j = (i + 1) % n
            y0, y1 = py[i], py[j]
            if (y0 <= yc < y1) or (y1 <= yc < y0):
                x = px[i] + (yc - y0) * (px[j] - px[i]) / (y1 - y0)
                xl = min(xl, x)
                xr = max(xr, x)
        c0 = max(int(math.ceil(xl - 0.5)), 0)
        c1 = min(int(math.floor(xr - 0.5)), w - 1)
        for col in range(c0, c1 + 1):
            img[r, col, 0] = colour[0]
            img[r, col, 1] = colour[1]
            img[r, col, 2] = colour[2]


@nb.njit(cache=True, nogil=True)
def cast_rays(dirs, origin, boxes, max_range, out_t, out_box):
    """Nearest hit of each ray with the boxes (slab test in each box's frame).

    dirs f32 [R, 3] unit rays from origin [3] (rig frame); boxes f32 [B, 8]: centre x, y,
    z, half lengths hx, hy, hz, yaw, unused. out_t [R]: distance to the hit (max_range:
    none); out_box [R]: the box index (-1: none)."""
    for i in range(dirs.shape[0]):
        best, hit = max_range, -1
        for b in range(boxes.shape[0]):
            c, sn = math.cos(boxes[b, 6]), math.sin(boxes[b, 6])
            ox, oy, oz = origin[0] - boxes[b, 0], origin[1] - boxes[b, 1], origin[2] - boxes[b, 2]
            lo = c * ox + sn * oy
            la = -sn * ox + c * oy
            dx = c * dirs[i, 0] + sn * dirs[i, 1]
            dy = -sn * dirs[i, 0] + c * dirs[i, 1]
            t0, t1 = 0.0, best
            ok = True
            for o, dv, hh in ((lo, dx, boxes[b, 3]), (la, dy, boxes[b, 4]),
                              (oz, dirs[i, 2], boxes[b, 5])):
                if abs(dv) < 1e-9:
                    if abs(o) > hh:
                        ok = False
                        break
                else:
                    a, bb = (-hh - o) / dv, (hh - o) / dv
                    if a > bb:
                        a, bb = bb, a
                    t0, t1 = max(t0, a), min(t1, bb)
                    if t0 > t1:
                        ok = False
                        break
            if ok and t0 > 1e-3 and t0 < best:
                best, hit = t0, b
        out_t[i], out_box[i] = best, hit


@nb.njit(cache=True, nogil=True)
def ground_hits(dirs, origin_h, ego_u, ego_w, ego_psi, cu, cw, cpsi, s0, ds, half_width,
                lane_width, barrier_d, barrier_h, stops, max_range, out_t, out_mat):
    """Each ray's hit with the ground plane or a barrier, where nearer than out_t
    already holds (a box): updates out_t and writes the material (-1: a box or none)."""
    c, sn = math.cos(ego_psi), math.sin(ego_psi)
    k = 0
    _, d_sensor, k = _road_sd(ego_u, ego_w, cu, cw, cpsi, s0, ds, k)
    for i in range(dirs.shape[0]):
        out_mat[i] = -1
        dz = dirs[i, 2]
        if dz >= -1e-6:
            continue
        t = origin_h / -dz
        if t >= out_t[i] or t >= max_range:
            continue
        x, y = t * dirs[i, 0], t * dirs[i, 1]
        pu = ego_u + x * c - y * sn
        pw = ego_w + x * sn + y * c
        s, d, k = _road_sd(pu, pw, cu, cw, cpsi, s0, ds, k)
        m = material(s, d, half_width, lane_width, barrier_d, stops)
        if m == GRASS and abs(d_sensor) < barrier_d:
            span = abs(d) - abs(d_sensor)
            if span > 1e-3:
                lam = (barrier_d - abs(d_sensor)) / span
                if origin_h * (1.0 - lam) < barrier_h:
                    out_t[i], out_mat[i] = t * lam, BARRIER
                    continue
        out_t[i], out_mat[i] = t, m
