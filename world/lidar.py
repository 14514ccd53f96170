"""The LiDAR sweep of a world snapshot: 32 channels from -30 to +10 deg, 1024 azimuth
steps, 60 m range, from 2.5 m above the ground at the ego's centre. Returns hit the
ground (by material: lane paint is retro-reflective), the barriers, the cars (body and
cabin) and the traffic lights, with 2 cm range noise and 4% dropouts, plus a few returns
off the ego's own roof (which preprocessing drops).

Output in the raw LiDAR frame the sensors module takes (+x left, +y forward, z up from
the sensor, so the ground is at -2.5), intensity in [0, 1]: float32 [N, 4].
"""
from __future__ import annotations

import math

import numpy as np

from world import raster
from world.road import BARRIER_D, BARRIER_H, LANE_WIDTH, LIGHT_HEIGHT, ROAD_HALF_WIDTH

SENSOR_Z = 2.5
CHANNELS, AZIMUTHS = 32, 1024
ELEVATION_DEG = (-30.0, 10.0)
MAX_RANGE = 60.0
RANGE_NOISE_M, DROPOUT = 0.02, 0.04
ROOF_POINTS = 60
# intensity by ground material (world.raster order) and for boxes by kind
GROUND_INTENSITY = np.array([0.30, 0.25, 0.12, 0.90, 0.45], np.float32)
CAR_INTENSITY, GLASS_INTENSITY, POLE_INTENSITY = 0.60, 0.10, 0.50


def _rays() -> np.ndarray:
    el = np.radians(np.linspace(*ELEVATION_DEG, CHANNELS))
    az = np.arange(AZIMUTHS) * (2 * math.pi / AZIMUTHS)
    el, az = np.meshgrid(el, az, indexing="ij")
    return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)],
                    -1).reshape(-1, 3)


RAYS = _rays()                          # f64 [R, 3] rig frame (x forward, y left, z up)


def lidar_boxes(scene) -> tuple[np.ndarray, np.ndarray]:
    """(boxes f64 [B, 8] in the rig frame for raster.cast_rays, intensity [B])."""
    rows, inten = [], []
    for k in range(len(scene.car_x)):
        x, y, yaw = scene.car_x[k], scene.car_y[k], scene.car_yaw[k]
        ln, wd, ht = scene.car_size[k]
        body = 0.55 * ht
        rows.append([x, y, 0.2 + (body - 0.2) / 2, ln / 2, wd / 2, (body - 0.2) / 2, yaw, 0])
        inten.append(CAR_INTENSITY)
        c, s = math.cos(yaw), math.sin(yaw)
        rows.append([x - 0.05 * ln * c, y - 0.05 * ln * s, (body + ht) / 2, 0.28 * ln,
                     0.45 * wd, (ht - body) / 2, yaw, 0])
        inten.append(GLASS_INTENSITY)
    for k in range(len(scene.light_x)):
        x, y, yaw = scene.light_x[k], scene.light_y[k], scene.light_yaw[k]
        rows.append([x, y, LIGHT_HEIGHT / 2, 0.08, 0.08, LIGHT_HEIGHT / 2, yaw, 0])
        rows.append([x - 0.25 * math.cos(yaw), y - 0.25 * math.sin(yaw), LIGHT_HEIGHT,
                     0.2, 0.22, 0.6, yaw, 0])
        inten += [POLE_INTENSITY, POLE_INTENSITY]
    boxes = np.array(rows, np.float64).reshape(-1, 8)
    boxes[:, 2] -= SENSOR_Z                       # heights relative to the sensor
    return boxes, np.array(inten, np.float32)


def sweep(scene, rng: np.random.Generator) -> np.ndarray:
    """One sweep of the scene -> float32 [N, 4] (raw frame: x left, y forward, z, i)."""
    boxes, box_i = lidar_boxes(scene)
    t = np.empty(len(RAYS))
    hit = np.empty(len(RAYS), np.int64)
    raster.cast_rays(RAYS, np.zeros(3), boxes, MAX_RANGE, t, hit)
    mat = np.empty(len(RAYS), np.int64)
    raster.ground_hits(RAYS, SENSOR_Z, scene.ego_u, scene.ego_w, scene.ego_psi, scene.cu,
                       scene.cw, scene.cpsi, scene.s0, scene.ds, ROAD_HALF_WIDTH, LANE_WIDTH,
                       BARRIER_D, BARRIER_H, scene.stop_lines, MAX_RANGE, t, mat)
    keep = (t < MAX_RANGE) & (rng.random(len(RAYS)) >= DROPOUT)
    t = t + rng.normal(0.0, RANGE_NOISE_M, len(t))
    p = RAYS[keep] * t[keep, None]
    inten = np.where(mat[keep] >= 0, GROUND_INTENSITY[np.maximum(mat[keep], 0)],
                     box_i[np.maximum(hit[keep], 0)] if len(box_i) else 0.0)
    inten = np.clip(inten + rng.normal(0.0, 0.03, len(inten)), 0.0, 1.0)
    roof = np.stack([rng.uniform(-0.9, 0.9, ROOF_POINTS), rng.uniform(-0.9, 0.9, ROOF_POINTS),
                     np.full(ROOF_POINTS, -0.9), np.full(ROOF_POINTS, 0.5)], 1)
    pts = np.concatenate([np.stack([p[:, 1], p[:, 0], p[:, 2], inten], 1), roof])
    return pts.astype(np.float32)
