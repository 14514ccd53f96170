"""A snapshot of the world for the sensors and the truth: the ego's pose, the local
centreline, the cars and lights in the rig frame (x forward, y left, z up, m)."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from world.road import DS, LIGHT_SIDE_D, lane_of, lane_offset
from world.scenario import EGO_LENGTH, KIND_TEXT, World
from world.truth import BOX_RANGE, LEAD_RANGE, LIGHT_RANGE, DriveTruth

BEHIND_M, AHEAD_M = 60.0, 170.0      # centreline handed to the sensors, around the ego


@dataclass
class Scene:
    t: float
    frame: int
    ego_u: float
    ego_w: float
    ego_psi: float
    ego_s: float
    ego_d: float
    ego_v: float
    s0: float
    ds: float
    cu: np.ndarray               # f64 [M] centreline world u from s0 every ds
    cw: np.ndarray
    cpsi: np.ndarray
    stop_lines: np.ndarray       # f64 [L] arc lengths of the stop lines in range
    car_x: np.ndarray            # rig frame [K]
    car_y: np.ndarray
    car_yaw: np.ndarray
    car_size: np.ndarray         # [K, 3] length, width, height
    car_colour: np.ndarray       # u8 [K, 3]
    car_braking: np.ndarray      # bool [K]
    car_speed: np.ndarray
    light_x: np.ndarray          # rig frame [L'] pole positions
    light_y: np.ndarray
    light_yaw: np.ndarray
    light_state: list
    tint: np.ndarray             # f32 [3] the episode's light


def _to_rig(world: World, u, w):
    e = world.ego
    du, dw = np.asarray(u) - e.u, np.asarray(w) - e.w
    c, s = math.cos(e.psi), math.sin(e.psi)
    return c * du + s * dw, -s * du + c * dw


def episode_tint(seed: int, episode: int) -> np.ndarray:
    """The episode's light: brightness 0.75-1.15 and +-8% per channel."""
    rng = np.random.default_rng((seed, episode, 3))
    return (rng.uniform(0.75, 1.15) * rng.uniform(0.92, 1.08, 3)).astype(np.float32)


def snapshot(world: World) -> Scene:
    e, road, cars = world.ego, world.road, world.cars
    s0 = max(0.0, e.s - BEHIND_M)
    s = s0 + np.arange(int((BEHIND_M + AHEAD_M) / DS)) * DS
    cu, cw, cpsi, _ = road.sample(s)
    near = np.abs(cars.s - e.s) < AHEAD_M
    cu_c, cw_c, cpsi_c = road.to_world(cars.s[near], cars.d[near])
    cx, cy = _to_rig(world, cu_c, cw_c)
    lights = [lt for lt in world.lights if -BEHIND_M < lt.s - e.s < AHEAD_M]
    lu, lw, lpsi = road.to_world(np.array([lt.s + 1.0 for lt in lights]),
                                 np.full(len(lights), LIGHT_SIDE_D))
    lx, ly = _to_rig(world, lu, lw)
    return Scene(
        t=world.t, frame=world.frame, ego_u=e.u, ego_w=e.w, ego_psi=e.psi, ego_s=e.s,
        ego_d=e.d, ego_v=e.v, s0=float(s0), ds=DS, cu=cu, cw=cw, cpsi=cpsi,
        stop_lines=np.array([lt.s for lt in lights], np.float64),
        car_x=np.asarray(cx), car_y=np.asarray(cy), car_yaw=np.asarray(cpsi_c) - e.psi,
        car_size=np.stack([cars.length[near], cars.width[near], cars.height[near]], 1),
        car_colour=cars.colour[near], car_braking=cars.braking[near], car_speed=cars.v[near],
        light_x=np.asarray(lx), light_y=np.asarray(ly), light_yaw=np.asarray(lpsi) - e.psi,
        light_state=[lt.state(world.t) for lt in lights],
        tint=episode_tint(world.seed, len(world.episodes) - 1))


def truth_of(world: World, scene: Scene) -> DriveTruth:
    """The frame's truth (world.truth.DriveTruth) from the world and its snapshot."""
    e, ep, cars = world.ego, world.ep, world.cars
    lane = lane_of(e.d)
    gap, lead_v = None, None
    own = np.abs(cars.d - lane_offset(lane)) < 1.75
    ahead = own & (cars.s > e.s)
    if ahead.any():
        j = int(np.argmin(np.where(ahead, cars.s, np.inf)))
        g = float(cars.s[j] - e.s - (cars.length[j] + EGO_LENGTH) / 2)
        if g <= LEAD_RANGE:
            gap, lead_v = max(g, 0.0), float(cars.v[j])
    _, _, _, kappa = world.road.sample(e.s + 20.0)
    state, dist = "none", None
    for lt in sorted(world.lights, key=lambda lt: lt.s):
        ahead_m = lt.s - (e.s + EGO_LENGTH / 2)
        if -0.5 < ahead_m <= LIGHT_RANGE:
            state, dist = lt.state(world.t), max(ahead_m, 0.0)
            break
    boxes = tuple((float(scene.car_x[k]), float(scene.car_y[k]), float(scene.car_size[k, 2] / 2),
                   float(scene.car_size[k, 0]), float(scene.car_size[k, 1]),
                   float(scene.car_size[k, 2]), float(scene.car_yaw[k]),
                   float(scene.car_speed[k]))
                  for k in range(len(scene.car_x))
                  if abs(scene.car_x[k]) <= BOX_RANGE and abs(scene.car_y[k]) <= BOX_RANGE)
    return DriveTruth(x=e.u, y=-e.w, theta=-e.psi, end=world.end,
                      manoeuvre=KIND_TEXT[ep.kind], lane=lane, lead_distance=gap,
                      lead_speed=lead_v, road_curvature=float(kappa), speed=e.v,
                      lane_offset=float(e.d - lane_offset(lane)), light_state=state,
                      light_distance=dist, boxes=boxes, episode=len(world.episodes) - 1)
