"""Other cars: boxes on the road in road coordinates, driven by IDM (the intelligent
driver model: Treiber, Hennecke, Helbing 2000) behind their leader or a red light.

Arrays, one entry a car (at most MAX_CARS), so a tick is a few vectorised numpy calls.
"""
from __future__ import annotations

import numpy as np

from world.road import LANE_WIDTH, Light, N_LANES, lane_offset

MAX_CARS = 16
# IDM: comfortable acceleration, comfortable deceleration (m/s^2), standstill gap (m),
# time headway (s), acceleration exponent; the hardest braking it may use (m/s^2).
IDM_A, IDM_B, IDM_S0, IDM_T, IDM_DELTA = 1.5, 2.5, 3.0, 1.2, 4.0
MAX_DECEL = 7.0
LANE_SPAN = 0.75 * LANE_WIDTH      # a car within this of a lane centre occupies the lane
LIGHT_SETBACK = 1.0                # m: the stop point before a stop line
LIGHT_LOOKAHEAD = 60.0             # m


def idm_accel(v, v0, gap, dv):
    """IDM acceleration (m/s^2) for speed v, desired v0, bumper gap (m, inf: none) and
    approach rate dv = v - v_leader (all arrays)."""
    v0 = np.maximum(v0, 0.1)
    s_star = IDM_S0 + np.maximum(v * IDM_T + v * dv / (2 * np.sqrt(IDM_A * IDM_B)), 0.0)
    free = 1 - (v / v0) ** IDM_DELTA
    inter = np.where(np.isfinite(gap), (s_star / np.maximum(gap, 0.1)) ** 2, 0.0)
    return np.clip(IDM_A * (free - inter), -MAX_DECEL, IDM_A)


def in_lane(d, lane: int):
    return np.abs(np.asarray(d) - lane_offset(lane)) < LANE_SPAN


def lanes_of(d: float) -> list[int]:
    """The lanes a body at lateral offset d occupies (two while changing lanes)."""
    return [k for k in range(N_LANES) if abs(d - lane_offset(k)) < LANE_SPAN]


def leader_gap(s, d, length, s_others, d_others, len_others, v_others, lanes=None):
    """Bumper gap (m) to and speed of the nearest body ahead in the lanes `lanes`
    (default: those d occupies), from the others' arrays; (inf, 0) when none."""
    lanes = lanes_of(d) if lanes is None else lanes
    best, speed = np.inf, 0.0
    for k in lanes:
        occ = in_lane(d_others, k)
        gap = s_others - s - (length + len_others) / 2
        ahead = occ & (s_others > s) & (gap > -length)
        if ahead.any():
            j = int(np.argmin(np.where(ahead, gap, np.inf)))
            if gap[j] < best:
                best, speed = float(gap[j]), float(v_others[j])
    return best, speed


def light_gap(s: float, v: float, length: float, lights: list[Light], t: float):
    """Bumper gap (m) to a stop point that a red light, or a yellow one there is room to
    stop for, asks to stop at; inf when none."""
    for lt in lights:
        ahead = lt.s - (s + length / 2)
        if not 0.0 < ahead + 0.5 <= LIGHT_LOOKAHEAD:
            continue
        state = lt.state(t)
        if state == "red" or (state == "yellow" and v * v / (2 * IDM_B) < ahead):
            return ahead - LIGHT_SETBACK
    return np.inf


class Cars:
    """The other cars. s, d in road coordinates (m), v m/s, v0 desired m/s, sizes m,
    colour RGB u8; `stop_at` / `go_at` (s, nan: none) script a stop-and-go; `braking`
    is what the brake lights show."""

    def __init__(self):
        z = lambda: np.zeros(0)
        self.s, self.d, self.v, self.v0 = z(), z(), z(), z()
        self.length, self.width, self.height = z(), z(), z()
        self.decel, self.stop_at, self.go_at = z(), z(), z()
        self.colour = np.zeros((0, 3), np.uint8)
        self.braking = np.zeros(0, bool)
        self.ident = np.zeros(0, np.int64)
        self._next_id = 0

    def __len__(self) -> int:
        return len(self.s)

    def add(self, rng: np.random.Generator, s: float, lane: int, v: float, v0: float) -> int:
        """A new car centred in `lane` at s; returns its id."""
        if len(self) >= MAX_CARS:
            self.remove(np.array([int(np.argmin(self.s))]))          # the rearmost goes
        length = float(rng.uniform(4.0, 5.0))
        width = float(rng.uniform(1.7, 2.0))
        height = float(rng.uniform(1.4, 1.7))
        colour = rng.integers(25, 235, 3).astype(np.uint8)
        cat = lambda a, x: np.concatenate([a, [x]])
        self.s, self.d, self.v, self.v0 = (cat(self.s, s), cat(self.d, lane_offset(lane)),
                                           cat(self.v, v), cat(self.v0, v0))
        self.length, self.width = cat(self.length, length), cat(self.width, width)
        self.height = cat(self.height, height)
        self.decel, self.stop_at, self.go_at = (cat(self.decel, 2.0), cat(self.stop_at, np.nan),
                                                cat(self.go_at, np.nan))
        self.colour = np.concatenate([self.colour, colour[None]])
        self.braking = cat(self.braking, False).astype(bool)
        self.ident = cat(self.ident, self._next_id).astype(np.int64)
        self._next_id += 1
        return self._next_id - 1

    def index(self, ident: int) -> int | None:
        hit = np.nonzero(self.ident == ident)[0]
        return int(hit[0]) if hit.size else None

    def remove(self, rows: np.ndarray) -> None:
        keep = np.ones(len(self), bool)
        keep[rows] = False
        for name in ("s", "d", "v", "v0", "length", "width", "height", "decel", "stop_at",
                     "go_at", "colour", "braking", "ident"):
            setattr(self, name, getattr(self, name)[keep])

    def step(self, dt: float, t: float, lights: list[Light], ego_s: float, ego_d: float,
             ego_len: float, ego_v: float) -> None:
        """One IDM tick for every car: behind its leader (another car or the ego), red
        lights, and its scripted stop (decelerate at `decel` from stop_at until go_at)."""
        n = len(self)
        if not n:
            return
        acc = np.empty(n)
        s_all = np.concatenate([self.s, [ego_s]])
        d_all = np.concatenate([self.d, [ego_d]])
        len_all = np.concatenate([self.length, [ego_len]])
        v_all = np.concatenate([self.v, [ego_v]])
        for i in range(n):
            others = np.arange(n + 1) != i
            gap, lead_v = leader_gap(self.s[i], self.d[i], self.length[i], s_all[others],
                                     d_all[others], len_all[others], v_all[others])
            stop = light_gap(self.s[i], self.v[i], self.length[i], lights, t)
            if stop < gap:
                gap, lead_v = stop, 0.0
            acc[i] = idm_accel(self.v[i], self.v0[i], gap, self.v[i] - lead_v)
            if self.stop_at[i] <= t and not t >= self.go_at[i]:      # go_at nan: stay
                acc[i] = min(acc[i], -self.decel[i])
        self.braking = acc < -0.5
        v_new = np.maximum(self.v + acc * dt, 0.0)
        self.s = self.s + (self.v + v_new) / 2 * dt
        self.v = v_new
