"""Ground truth of the synthetic drive: road, ego and lead-vehicle kinematics, waypoints.

No torch. The drive is simulated once per seed, lazily and strictly in order, so frame i
depends only on (seed, i). World frame as CARLA's (and LMDrive's measurements): heading
`theta` points forward and theta + 90 deg points to the ego's RIGHT; MODEL_SPEC 9's
R(pi/2 + theta)^T then maps a world offset to the model's frame (+x right, forward -y).

The drive is a sequence of episodes, one instruction each (MODEL_SPEC 9: a clip):
- follow:       follow the lane behind a lead vehicle that slows and stops; complete
                when the ego has stopped behind it.
- change_left / change_right: pass a slow lead vehicle by changing lane; complete when
                the ego is centred in the target lane.
`end` is true on the frames after completion (END_TAIL of them); then the next episode
starts, with a new lead vehicle spawned ahead.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from edge.config import N_WAYPOINTS

LANE_WIDTH = 3.5             # m; 3 lanes: 0 left (+3.5 m), 1 centre (0), 2 right (-3.5 m)
N_LANES = 3
ROAD_HALF_WIDTH = 5.25       # m
CAR_LENGTH = 4.5             # m
WAYPOINT_STEP_S = 0.5        # s between ground-truth waypoints (frame + 5 i at 10 Hz)
END_TAIL = 10                # frames with end = True after a manoeuvre completes
LANE_CHANGE_S = 4.0          # s for one lane change
LEAD_RANGE = 50.0            # m: a lead vehicle further ahead is not reported
_DS = 0.5                    # m: road centreline sampling
_ROAD_CHUNK = 2000           # samples (1 km) added at a time

INSTRUCTIONS: dict[str, tuple[str, ...]] = {
    "follow": ("Follow the lane.", "Keep driving along the current road.",
               "Go straight and follow the lane.", "Stay in your lane and follow the road."),
    "change_left": ("Change to the left lane.", "Move over to the left lane.",
                    "Switch to the lane on your left."),
    "change_right": ("Change to the right lane.", "Move over to the right lane.",
                     "Switch to the lane on your right."),
}


@dataclass(frozen=True)
class DriveTruth:
    """What the simulator knows about one frame (measurements keys, LMDrive layout for the
    pose: x, y in m and theta in rad)."""
    x: float
    y: float
    theta: float
    end: bool                      # the instruction's manoeuvre is complete
    manoeuvre: str                 # follow | change_left | change_right
    lane: int                      # 0 left, 1 centre, 2 right (nearest lane centre)
    lead_distance: float | None    # m, bumper to bumper, lead in the ego's lane; None if none
    lead_speed: float | None       # m/s
    road_curvature: float          # 1/m, 20 m ahead; > 0 bends left

    def to_measurements(self) -> dict:
        return asdict(self)

    @staticmethod
    def from_measurements(m: dict) -> "DriveTruth | None":
        """The truth in a measurements dict, or None when it carries no pose."""
        if not all(k in m for k in ("x", "y", "theta")):
            return None
        opt = lambda k: None if m.get(k) is None else float(m[k])
        return DriveTruth(x=float(m["x"]), y=float(m["y"]), theta=float(m["theta"]),
                          end=bool(m.get("end", False)), manoeuvre=str(m.get("manoeuvre", "")),
                          lane=int(m.get("lane", 1)), lead_distance=opt("lead_distance"),
                          lead_speed=opt("lead_speed"),
                          road_curvature=float(m.get("road_curvature", 0.0)))


# ------------------------------------------------------------------------------ waypoints

def ego_waypoints(x: float, y: float, theta: float, future_xy: np.ndarray) -> np.ndarray:
    """World positions [K, 2] -> the frame's ego coordinates [K, 2] (+x right, forward -y),
    R(pi/2 + theta)^T (p - ego) as LMDrive's dataset computes its waypoint targets."""
    a = math.pi / 2 + theta
    rt = np.array([[math.cos(a), math.sin(a)], [-math.sin(a), math.cos(a)]])   # R(a)^T
    d = np.asarray(future_xy, np.float64) - np.array([x, y])
    return (d @ rt.T).astype(np.float32)


def waypoints_from_poses(poses: np.ndarray, k: int, tick_hz: float = 10.0) -> np.ndarray:
    """Ground-truth waypoints of frame k from the drive's poses [N, 3] (x, y, theta):
    the ego positions at frame k + round(0.5 s * tick_hz) * i, i = 1..5, clamped to the
    last frame (the route end), in frame k's ego coordinates -> [5, 2] float32."""
    step = max(1, round(WAYPOINT_STEP_S * tick_hz))
    idx = np.minimum(k + step * np.arange(1, N_WAYPOINTS + 1), len(poses) - 1)
    x, y, th = poses[k]
    return ego_waypoints(x, y, th, poses[idx, :2])


def constant_velocity_waypoints(speed: float) -> np.ndarray:
    """The baseline: keep the current speed and heading -> [5, 2] (straight ahead, -y)."""
    t = WAYPOINT_STEP_S * np.arange(1, N_WAYPOINTS + 1)
    return np.stack([np.zeros(N_WAYPOINTS), -speed * t], 1).astype(np.float32)


# --------------------------------------------------------------------------------- road

class Road:
    """A centreline that curves: curvature in segments of 50-150 m (straight, gentle or
    sharp bends either way), joined by 25 m linear ramps (clothoids). Math frame (u, v):
    psi is the heading counter-clockwise, + curvature bends left."""

    def __init__(self, rng: np.random.Generator):
        self._rng = rng
        self.kappa = np.zeros(0)
        self.psi = np.zeros(0)
        self.uv = np.zeros((0, 2))
        self._target = 0.0
        self._extend()

    def _extend(self) -> None:
        ks = []
        k = self.kappa[-1] if len(self.kappa) else 0.0
        while len(ks) < _ROAD_CHUNK:
            target = self._rng.choice([0.0, 0.0, 1 / 200, -1 / 200, 1 / 90, -1 / 90,
                                       1 / 60, -1 / 60])
            ramp = np.linspace(k, target, int(25 / _DS), endpoint=False)
            hold = np.full(int(self._rng.uniform(50, 150) / _DS), target)
            ks.extend(ramp)
            ks.extend(hold)
            k = target
        ks = np.asarray(ks)
        psi0 = self.psi[-1] if len(self.psi) else 0.0
        uv0 = self.uv[-1] if len(self.uv) else np.zeros(2)
        psi = psi0 + np.cumsum(ks) * _DS
        step = np.stack([np.cos(psi), np.sin(psi)], 1) * _DS
        self.kappa = np.concatenate([self.kappa, ks])
        self.psi = np.concatenate([self.psi, psi])
        self.uv = np.concatenate([self.uv, uv0 + np.cumsum(step, 0)])

    def ensure(self, s: float) -> None:
        while s / _DS + 2 >= len(self.kappa):
            self._extend()

    def sample(self, s: np.ndarray | float):
        """Arc length(s) m -> (u, v, psi, kappa) by linear interpolation."""
        s = np.asarray(s, np.float64)
        self.ensure(float(np.max(s)) if s.size else 0.0)
        g = np.arange(len(self.kappa)) * _DS
        return (np.interp(s, g, self.uv[:, 0]), np.interp(s, g, self.uv[:, 1]),
                np.interp(s, g, self.psi), np.interp(s, g, self.kappa))

    def to_world(self, s, d):
        """Road coordinates (s along, d left of the centre lane) -> math-frame (u, v, psi)."""
        u, v, psi, _ = self.sample(s)
        return u - np.sin(psi) * d, v + np.cos(psi) * d, psi


def lane_offset(lane: int) -> float:
    """Lane index -> lateral offset, m left of the centre lane."""
    return (1 - lane) * LANE_WIDTH


# ------------------------------------------------------------------------------- drive

@dataclass
class _State:
    s: float                 # ego arc length, m
    d: float                 # ego lateral offset, m (left +)
    v: float                 # ego speed, m/s
    lane: int
    lead_s: float
    lead_lane: int
    lead_v: float


class Drive:
    """The simulated drive of one seed at tick_hz. `frame(i)` -> per-frame dict; the
    simulation runs forward on demand (and never re-runs: results are deterministic)."""

    def __init__(self, rng: np.random.Generator, tick_hz: float = 10.0):
        self.rng = rng
        self.dt = 1.0 / tick_hz
        self.tick_hz = tick_hz
        self.road = Road(rng)
        self.frames: list[dict] = []
        self.episodes: list[dict] = []
        self._st = _State(s=0.0, d=0.0, v=6.0, lane=1, lead_s=30.0, lead_lane=1, lead_v=6.0)
        self._ep: dict | None = None

    # -- episodes
    def _new_episode(self) -> dict:
        st, rng = self._st, self.rng
        kinds = ["follow", "change_left", "change_right"]
        if st.lane == 0:
            kinds.remove("change_left")
        if st.lane == N_LANES - 1:
            kinds.remove("change_right")
        changes = kinds[1:]
        kind = changes[int(rng.integers(len(changes)))] if rng.random() < 0.5 else "follow"
        texts = INSTRUCTIONS[kind]
        ep = {"kind": kind, "instruction": texts[int(rng.integers(len(texts)))],
              "start": len(self.frames), "t": 0.0, "done_at": None,
              "v0": float(rng.uniform(8.0, 12.0))}
        st.lead_lane = st.lane
        st.lead_s = st.s + CAR_LENGTH + float(rng.uniform(14.0, 35.0))
        if kind == "follow":
            st.lead_v = float(np.clip(st.v + rng.uniform(-1.0, 2.0), 4.0, 10.0))
            ep["brake_at"] = float(rng.uniform(3.0, 9.0))       # s into the episode
            ep["lead_decel"] = float(rng.uniform(1.5, 3.0))     # m/s^2
        else:
            st.lead_v = float(rng.uniform(2.0, 4.0))
            ep["target_lane"] = st.lane + (-1 if kind == "change_left" else 1)
            ep["change_at"] = float(rng.uniform(0.8, 2.0))
            ep["d_from"] = st.d
        self.episodes.append(ep)
        return ep

    def _lead_gap(self) -> float | None:
        st = self._st
        own = abs(st.d - lane_offset(st.lead_lane)) < LANE_WIDTH * 0.75
        gap = st.lead_s - st.s - CAR_LENGTH
        return gap if own and -CAR_LENGTH < gap < 200 else None

    def _step(self) -> None:
        """Record the current state as the next frame, then advance it by dt."""
        st, dt = self._st, self.dt
        if self._ep is None or (self._ep["done_at"] is not None
                                and len(self.frames) - self._ep["done_at"] >= END_TAIL):
            self._ep = self._new_episode()
        ep = self._ep
        # lateral: smooth lane change (cosine profile)
        dd_ds = 0.0
        if ep["kind"] != "follow":
            tau = (ep["t"] - ep["change_at"]) / LANE_CHANGE_S
            target = lane_offset(ep["target_lane"])
            if tau <= 0:
                st.d = ep["d_from"]
            elif tau < 1:
                st.d = ep["d_from"] + (target - ep["d_from"]) * (1 - math.cos(math.pi * tau)) / 2
                dd_dt = ((target - ep["d_from"]) * math.pi * math.sin(math.pi * tau)
                         / (2 * LANE_CHANGE_S))
                dd_ds = dd_dt / max(st.v, 0.5)
            else:
                st.d = target
                st.lane = ep["target_lane"]
                if ep["done_at"] is None:
                    ep["done_at"] = len(self.frames)
        st.lane = int(np.clip(round(1 - st.d / LANE_WIDTH), 0, N_LANES - 1))
        gap = self._lead_gap()
        u, v, psi = self.road.to_world(st.s, st.d)
        yaw = float(psi) + math.atan(dd_ds)
        _, _, _, kappa_ahead = self.road.sample(st.s + np.arange(0, 40, 2.0))
        # follow done: the lead has stopped and the ego stands behind it
        if (ep["kind"] == "follow" and ep["done_at"] is None and st.lead_v == 0.0
                and st.v < 0.3):
            ep["done_at"] = len(self.frames)
        if ep["done_at"] is None and ep["t"] > 60.0:          # never stall a drive
            ep["done_at"] = len(self.frames)
        done = ep["done_at"] is not None
        self.frames.append({
            "s": st.s, "u": float(u), "v": float(v), "psi": yaw, "speed": st.v,
            "instruction": ep["instruction"], "episode": len(self.episodes) - 1,
            "truth": DriveTruth(
                x=float(u), y=-float(v), theta=-yaw, end=done, manoeuvre=ep["kind"],
                lane=st.lane, lead_distance=None if gap is None or gap > LEAD_RANGE else gap,
                lead_speed=None if gap is None or gap > LEAD_RANGE else st.lead_v,
                road_curvature=float(kappa_ahead[10])),
            "lead": (st.lead_s, lane_offset(st.lead_lane)),
        })
        # longitudinal: IDM behind the lead, desired speed capped on bends (a_lat 2 m/s^2)
        v0 = min(ep["v0"], math.sqrt(2.0 / max(float(np.abs(kappa_ahead).max()), 1e-6)))
        acc = 2.0 * (1 - (st.v / v0) ** 4)
        if gap is not None:
            s_star = 3.0 + st.v * 1.2 + st.v * (st.v - st.lead_v) / (2 * math.sqrt(2.0 * 2.5))
            acc -= 2.0 * (max(s_star, 0.0) / max(gap, 0.5)) ** 2
        acc = float(np.clip(acc, -4.5, 2.0))
        st.v = max(0.0, st.v + acc * dt)
        st.s += st.v * dt
        if ep["kind"] == "follow" and ep["t"] >= ep["brake_at"]:
            st.lead_v = max(0.0, st.lead_v - ep["lead_decel"] * dt)
        st.lead_s += st.lead_v * dt
        ep["t"] += dt

    def frame(self, i: int) -> dict:
        """Frame i's state; simulates through frame i + 30 (the waypoints' horizon)."""
        if i < 0:
            raise IndexError(f"frame {i} < 0")
        while len(self.frames) <= i + 30:
            self._step()
        return self.frames[i]

    def waypoints(self, i: int) -> np.ndarray:
        """Ground-truth waypoints [5, 2] of frame i (MODEL_SPEC 9)."""
        step = max(1, round(WAYPOINT_STEP_S * self.tick_hz))
        self.frame(i + step * N_WAYPOINTS)
        rows = [self.frames[i + step * k] for k in range(N_WAYPOINTS + 1)]
        t = rows[0]["truth"]
        return ego_waypoints(t.x, t.y, t.theta,
                             np.array([[r["truth"].x, r["truth"].y] for r in rows[1:]]))

    def ego_frame_points(self, i: int, s: np.ndarray, d: np.ndarray) -> np.ndarray:
        """Road points (s, d) -> frame i's sensor frame [K, 2] (left m, ahead m)."""
        f = self.frame(i)
        u, v, _ = self.road.to_world(s, d)
        du, dv = u - f["u"], v - f["v"]
        c, sn = math.cos(f["psi"]), math.sin(f["psi"])
        ahead = du * c + dv * sn
        left = -du * sn + dv * c
        return np.stack([left, ahead], 1)
