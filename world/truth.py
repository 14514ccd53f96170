"""What the world knows about one frame (the truth), and the waypoints it implies.

Only losses and metrics read it (training/, bench/); no model input does. Frames:
- the pose as LMDrive's measurements (CARLA: x, y in m, theta in rad; theta + 90 deg
  points to the ego's right);
- boxes in the rig frame: x forward, y left, z up from the ground under the ego's
  centre (m), yaw counter-clockwise from forward (rad);
- waypoints in the model's frame (+x right, forward -y; MODEL_SPEC 9).
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

from edge.config import N_WAYPOINTS

LEAD_RANGE = 50.0            # m: a lead vehicle further ahead is not reported
LIGHT_RANGE = 60.0           # m: a stop line further ahead is not reported
BOX_RANGE = 60.0             # m: boxes beyond this (either axis) are not listed (> LEAD_RANGE + a car)
WAYPOINT_STEP_S = 0.5        # s between ground-truth waypoints (frame + 5 i at 10 Hz)
LIGHT_STATES = ("none", "green", "yellow", "red")
BOX_FIELDS = ("x", "y", "z", "length", "width", "height", "yaw", "speed")


@dataclass(frozen=True)
class DriveTruth:
    """One frame's truth (measurements keys; new fields have defaults so that replays
    written before them still read)."""
    x: float
    y: float
    theta: float
    end: bool                      # the instruction's manoeuvre is complete
    manoeuvre: str                 # follow | change_left | change_right
    lane: int                      # 0 left, 1 centre, 2 right (nearest lane centre)
    lead_distance: float | None    # m, bumper to bumper, lead in the ego's lane; None if none
    lead_speed: float | None       # m/s
    road_curvature: float          # 1/m, 20 m ahead; > 0 bends left
    speed: float = 0.0             # m/s
    lane_offset: float = 0.0       # m left of the lane's centre
    light_state: str = "none"      # the ego's light within LIGHT_RANGE: LIGHT_STATES
    light_distance: float | None = None   # m from the front bumper to its stop line
    boxes: tuple = field(default=())      # ((x, y, z, length, width, height, yaw, speed), ...)
    episode: int = 0

    def to_measurements(self) -> dict:
        m = asdict(self)
        m["boxes"] = [list(b) for b in self.boxes]
        return m

    def box_array(self) -> np.ndarray:
        """boxes as float32 [K, 8] (BOX_FIELDS)."""
        return np.asarray(self.boxes, np.float32).reshape(-1, len(BOX_FIELDS))

    @staticmethod
    def from_measurements(m: dict) -> "DriveTruth | None":
        """The truth in a measurements dict, or None when it carries no pose. ValueError
        naming the field for a value that is not a finite number where one belongs."""
        if not all(k in m for k in ("x", "y", "theta")):
            return None
        for k in ("x", "y", "theta", "lead_distance", "lead_speed", "road_curvature", "speed",
                  "lane_offset", "light_distance"):
            v = m.get(k)
            if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float))
                                  or not math.isfinite(v)):
                raise ValueError(f"field {k!r} must be a finite number, got {v!r:.40}")
        if "lane" in m and (isinstance(m["lane"], bool) or m["lane"] not in (0, 1, 2)):
            raise ValueError(f"field 'lane' must be 0, 1 or 2, got {m['lane']!r:.40}")
        opt = lambda k: None if m.get(k) is None else float(m[k])
        boxes = tuple(tuple(float(v) for v in b) for b in (m.get("boxes") or ())
                      if isinstance(b, (list, tuple)) and len(b) == len(BOX_FIELDS))
        state = m.get("light_state", "none")
        return DriveTruth(x=float(m["x"]), y=float(m["y"]), theta=float(m["theta"]),
                          end=bool(m.get("end", False)), manoeuvre=str(m.get("manoeuvre", "")),
                          lane=int(m.get("lane", 1)), lead_distance=opt("lead_distance"),
                          lead_speed=opt("lead_speed"),
                          road_curvature=float(m.get("road_curvature", 0.0)),
                          speed=float(m.get("speed", 0.0)),
                          lane_offset=float(m.get("lane_offset", 0.0)),
                          light_state=state if state in LIGHT_STATES else "none",
                          light_distance=opt("light_distance"), boxes=boxes,
                          episode=int(m.get("episode", 0)))


def ego_waypoints(x: float, y: float, theta: float, future_xy: np.ndarray) -> np.ndarray:
    """World positions [K, 2] -> the frame's ego coordinates [K, 2] (+x right, forward -y),
    R(pi/2 + theta)^T (p - ego) as LMDrive's dataset computes its waypoint targets."""
    a = math.pi / 2 + theta
    c, s = math.cos(a), math.sin(a)
    d = np.asarray(future_xy, np.float64) - np.array([x, y])
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], 1).astype(np.float32)


def waypoints_from_poses(poses: np.ndarray, k: int, tick_hz: float = 10.0) -> np.ndarray:
    """Waypoints [5, 2] of frame k from a drive's poses [N, 3] (x, y, theta), the future
    clamped to the last frame (MODEL_SPEC 9: clamped to the route end)."""
    step = max(1, round(WAYPOINT_STEP_S * tick_hz))
    idx = np.minimum(k + step * np.arange(1, N_WAYPOINTS + 1), len(poses) - 1)
    x, y, th = poses[k]
    return ego_waypoints(x, y, th, poses[idx, :2])


def constant_velocity_waypoints(speed: float) -> np.ndarray:
    """The constant-velocity baseline: straight ahead at `speed` m/s, [5, 2]."""
    t = WAYPOINT_STEP_S * np.arange(1, N_WAYPOINTS + 1)
    return np.stack([np.zeros(N_WAYPOINTS), -speed * t], 1).astype(np.float32)
