"""The five camera views of LMDrive's rig, rendered from a world snapshot (numpy + the
kernels of world.raster): sky, ground (road, lane and stop lines, shoulder, barrier,
grass), and boxes (cars with a cabin and brake lights, traffic lights with their lamps).

Rig (MODEL_SPEC 2; rig frame x forward, y left, z up from the ground under the ego's
centre): front camera 1200 x 900 at (1.3, 0, 2.3) m; left, right, rear 400 x 300 at yaw
+60, -60 and 180 deg; all 100 deg horizontal field of view, no pitch. The front view is
drawn at half resolution and doubled (the encoder sees it resized to 341 x 256).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from world import raster
from world.road import BARRIER_D, BARRIER_H, LANE_WIDTH, ROAD_HALF_WIDTH

FOV_DEG = 100.0
MAX_GROUND_M = 150.0
# material palettes (RGB, before the episode's tint): grass, shoulder, asphalt, marking,
# barrier (world.raster's material order)
PALETTE = np.array([[70, 110, 50], [125, 120, 110], [80, 80, 84], [225, 225, 215],
                    [150, 150, 155]], np.float32)
LAMP_ON = {"red": (255, 40, 30), "yellow": (255, 200, 20), "green": (40, 255, 90)}
LAMP_OFF = (45, 45, 45)
SUN = np.array([0.35, 0.55, 0.76])          # rig-independent light direction (world frame)


@dataclass(frozen=True)
class Camera:
    name: str
    x: float
    y: float
    z: float
    yaw: float           # rad, counter-clockwise (left) from forward
    width: int
    height: int
    scale: int           # drawn at width/scale x height/scale, then repeated

    @property
    def focal(self) -> float:   # px at the drawn resolution
        return (self.width / self.scale / 2) / math.tan(math.radians(FOV_DEG / 2))


CAMERAS = (Camera("front", 1.3, 0.0, 2.3, 0.0, 1200, 900, 2),
           Camera("left", 1.3, 0.0, 2.3, math.radians(60), 400, 300, 1),
           Camera("right", 1.3, 0.0, 2.3, math.radians(-60), 400, 300, 1),
           Camera("rear", -1.3, 0.0, 2.3, math.pi, 400, 300, 1))


@dataclass(frozen=True)
class Box:
    """A box in the rig frame: centre (m), half lengths, yaw (rad), colour RGB; lit:
    emissive (no shading)."""
    cx: float
    cy: float
    cz: float
    hx: float
    hy: float
    hz: float
    yaw: float
    colour: tuple[int, int, int]
    lit: bool = False


class CameraRays:
    """Per camera: the rig-frame ground point of each drawn pixel, and the sky."""

    def __init__(self, cam: Camera):
        self.cam = cam
        w, h = cam.width // cam.scale, cam.height // cam.scale
        f = cam.focal
        xi = (np.arange(w) + 0.5 - w / 2) / f                 # right
        yi = (np.arange(h) + 0.5 - h / 2) / f                 # down
        c, s = math.cos(cam.yaw), math.sin(cam.yaw)
        fwd, left = np.array([c, s, 0.0]), np.array([-s, c, 0.0])
        d = (fwd[None, None] - xi[None, :, None] * left[None, None]
             - yi[:, None, None] * np.array([0.0, 0.0, 1.0])[None, None])     # [h, w, 3]
        t = np.where(d[..., 2] < -1e-6, cam.z / np.maximum(-d[..., 2], 1e-6), np.inf)
        self.valid = t * np.linalg.norm(d[..., :2], axis=-1) < MAX_GROUND_M
        self.gx = np.where(self.valid, cam.x + t * d[..., 0], 0).astype(np.float32)
        self.gy = np.where(self.valid, cam.y + t * d[..., 1], 0).astype(np.float32)
        up = np.clip(-yi / 1.5, 0, 1)[:, None, None]          # sky: white haze -> blue
        self.sky = ((1 - up) * np.array([215, 225, 235]) + up * np.array([110, 150, 215])
                    ) * np.ones((h, w, 1))

    def project(self, p: np.ndarray):
        """Rig points [K, 3] -> (pixel x, pixel y, depth m) at the drawn resolution."""
        cam = self.cam
        c, s = math.cos(cam.yaw), math.sin(cam.yaw)
        dx, dy, dz = p[:, 0] - cam.x, p[:, 1] - cam.y, p[:, 2] - cam.z
        depth = c * dx + s * dy
        right = s * dx - c * dy
        f = cam.focal
        w, h = cam.width / cam.scale, cam.height / cam.scale
        return w / 2 + f * right / np.maximum(depth, 1e-6), h / 2 - f * dz / np.maximum(depth, 1e-6), depth


_CORNERS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
# faces as corner indices (counter-clockwise seen from outside) and their outward normal
_FACES = (((0, 1, 3, 2), (-1, 0, 0)), ((4, 6, 7, 5), (1, 0, 0)), ((0, 4, 5, 1), (0, -1, 0)),
          ((2, 3, 7, 6), (0, 1, 0)), ((0, 2, 6, 4), (0, 0, -1)), ((1, 5, 7, 3), (0, 0, 1)))
NEAR = 0.2


def _clip_near(pts: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """Sutherland-Hodgman against depth >= NEAR: rig points [n, 3] of a polygon."""
    out = []
    n = len(pts)
    for i in range(n):
        a, b = pts[i], pts[(i + 1) % n]
        da, db = depth[i] - NEAR, depth[(i + 1) % n] - NEAR
        if da >= 0:
            out.append(a)
        if (da >= 0) != (db >= 0):
            out.append(a + (b - a) * (da / (da - db)))
    return np.array(out)


def draw_boxes(img: np.ndarray, rays: CameraRays, boxes: list[Box], world_yaw: float) -> None:
    """Paint the boxes' camera-facing faces, far boxes first (painter's algorithm)."""
    cam = rays.cam
    order = sorted(boxes, key=lambda b: -((b.cx - cam.x) ** 2 + (b.cy - cam.y) ** 2))
    sun = np.array([SUN[0] * math.cos(-world_yaw) - SUN[1] * math.sin(-world_yaw),
                    SUN[0] * math.sin(-world_yaw) + SUN[1] * math.cos(-world_yaw), SUN[2]])
    eye = np.array([cam.x, cam.y, cam.z])
    for b in order:
        c, s = math.cos(b.yaw), math.sin(b.yaw)
        rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
        corners = (_CORNERS * [b.hx, b.hy, b.hz]) @ rot.T + [b.cx, b.cy, b.cz]
        for idx, normal in _FACES:
            n = rot @ np.array(normal, float)
            quad = corners[list(idx)]
            if n @ (quad.mean(0) - eye) >= 0:
                continue                                  # faces away
            px, py, depth = rays.project(quad)
            if (depth < NEAR).all():
                continue
            if (depth < NEAR).any():
                quad = _clip_near(quad, depth)
                if len(quad) < 3:
                    continue
                px, py, depth = rays.project(quad)
            shade = 1.0 if b.lit else 0.55 + 0.45 * max(0.0, float(n @ sun))
            colour = np.clip(np.array(b.colour) * shade, 0, 255).astype(np.uint8)
            raster.fill_convex(img, px.astype(np.float64), py.astype(np.float64), len(px), colour)


class Renderer:
    """render(scene) -> {camera name: u8 [H, W, 3]} for a world.scenario snapshot."""

    def __init__(self):
        self.rays = {cam.name: CameraRays(cam) for cam in CAMERAS}

    def render(self, scene) -> dict[str, np.ndarray]:
        out = {}
        boxes = scene_boxes(scene)
        for name, rays in self.rays.items():
            cam = rays.cam
            img = (rays.sky * scene.tint).clip(0, 255).astype(np.uint8)
            raster.ground_image(rays.gx, rays.gy, rays.valid, scene.ego_u, scene.ego_w,
                                scene.ego_psi, scene.cu, scene.cw, scene.cpsi, scene.s0,
                                scene.ds, ROAD_HALF_WIDTH, LANE_WIDTH, BARRIER_D, BARRIER_H,
                                cam.z, scene.stop_lines, PALETTE, scene.tint, img)
            draw_boxes(img, rays, boxes, scene.ego_psi)
            if cam.scale > 1:
                img = np.repeat(np.repeat(img, cam.scale, 0), cam.scale, 1)
            out[name] = img
        return out


def scene_boxes(scene) -> list[Box]:
    """The scene's cars and traffic lights as rig-frame boxes."""
    boxes = []
    for k in range(len(scene.car_x)):
        x, y, yaw = scene.car_x[k], scene.car_y[k], scene.car_yaw[k]
        ln, wd, ht = scene.car_size[k]
        col = tuple(int(v) for v in scene.car_colour[k])
        c, s = math.cos(yaw), math.sin(yaw)
        at = lambda fwd, lat: (x + c * fwd - s * lat, y + s * fwd + c * lat)
        body_h = 0.55 * ht
        boxes.append(Box(x, y, 0.2 + (body_h - 0.2) / 2, ln / 2, wd / 2, (body_h - 0.2) / 2,
                         yaw, col))
        cx, cy = at(-0.05 * ln, 0.0)
        boxes.append(Box(cx, cy, (body_h + ht) / 2, 0.28 * ln, 0.45 * wd, (ht - body_h) / 2,
                         yaw, (35, 40, 50)))                          # cabin, dark glass
        lamp = (255, 30, 30) if scene.car_braking[k] else (120, 20, 20)
        for side in (-1, 1):
            lx, ly = at(-ln / 2 - 0.02, side * 0.35 * wd)
            boxes.append(Box(lx, ly, 0.8, 0.04, 0.18, 0.08, yaw, lamp, lit=True))
    for k in range(len(scene.light_x)):
        x, y, yaw, state = scene.light_x[k], scene.light_y[k], scene.light_yaw[k], scene.light_state[k]
        from world.road import LIGHT_HEIGHT
        boxes.append(Box(x, y, LIGHT_HEIGHT / 2, 0.08, 0.08, LIGHT_HEIGHT / 2, yaw, (70, 70, 70)))
        c, s = math.cos(yaw), math.sin(yaw)
        boxes.append(Box(x - 0.25 * c, y - 0.25 * s, LIGHT_HEIGHT, 0.2, 0.22, 0.6, yaw, (25, 25, 25)))
        for j, lamp in enumerate(("red", "yellow", "green")):
            colour = LAMP_ON[lamp] if state == lamp else LAMP_OFF
            boxes.append(Box(x - 0.47 * c, y - 0.47 * s, LIGHT_HEIGHT + 0.38 - 0.38 * j,
                             0.03, 0.15, 0.15, yaw, colour, lit=True))
    return boxes
