"""The road: a 3-lane centreline that bends both ways, and the traffic lights on it.

Math frame (u, v) in m, heading psi counter-clockwise, + curvature bends left; a road
point is (s along the centre lane, d m to its left). CARLA's frame (the truth's pose, as
LMDrive's measurements) is x = u, y = -v, theta = -psi.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

LANE_WIDTH = 3.5             # m; 3 lanes: 0 left (+3.5 m), 1 centre (0), 2 right (-3.5 m)
N_LANES = 3
ROAD_HALF_WIDTH = 5.25       # m, centre to the edge line
BARRIER_D = ROAD_HALF_WIDTH + 1.5   # m: a 0.8 m barrier beyond the shoulder, both sides
BARRIER_H = 0.8
DS = 0.5                     # m: centreline sampling
_CHUNK = 2000                # samples (1 km) added at a time
# Curvatures a segment holds (1/m): straight, gentle and sharp bends either way.
CURVATURES = (0.0, 0.0, 1 / 200, -1 / 200, 1 / 90, -1 / 90, 1 / 60, -1 / 60)
RAMP_M = 25.0                # m of linear curvature change between segments (a clothoid)
YELLOW_S = 3.0               # s of yellow between green and red
LIGHT_SIDE_D = -(ROAD_HALF_WIDTH + 0.8)    # m: the pole stands right of the road
LIGHT_HEIGHT = 4.5           # m: the lamp housing's centre above the ground


def lane_offset(lane: int) -> float:
    """Lane index -> d, m left of the centre lane."""
    return (1 - lane) * LANE_WIDTH


def lane_of(d: float) -> int:
    """d -> the nearest lane index."""
    return int(np.clip(round(1 - d / LANE_WIDTH), 0, N_LANES - 1))


class Road:
    """Curvature in segments of 50-150 m from CURVATURES (`straight_only`: none), joined
    by RAMP_M ramps; extended on demand, deterministic for its rng."""

    def __init__(self, rng: np.random.Generator, straight_only: bool = False):
        self._rng = rng
        self._straight = straight_only
        self.kappa = np.zeros(0)
        self.psi = np.zeros(0)
        self.uv = np.zeros((0, 2))
        self._extend()

    def _extend(self) -> None:
        ks = []
        k = self.kappa[-1] if len(self.kappa) else 0.0
        while len(ks) < _CHUNK:
            target = 0.0 if self._straight else float(self._rng.choice(CURVATURES))
            ks.extend(np.linspace(k, target, int(RAMP_M / DS), endpoint=False))
            ks.extend(np.full(int(self._rng.uniform(50, 150) / DS), target))
            k = target
        ks = np.asarray(ks)
        psi0 = self.psi[-1] if len(self.psi) else 0.0
        uv0 = self.uv[-1] if len(self.uv) else np.zeros(2)
        psi = psi0 + np.cumsum(ks) * DS
        step = np.stack([np.cos(psi), np.sin(psi)], 1) * DS
        self.kappa = np.concatenate([self.kappa, ks])
        self.psi = np.concatenate([self.psi, psi])
        self.uv = np.concatenate([self.uv, uv0 + np.cumsum(step, 0)])

    def ensure(self, s: float) -> None:
        while s / DS + 2 >= len(self.kappa):
            self._extend()

    def sample(self, s):
        """Arc length(s) m -> (u, v, psi, kappa), linearly interpolated (s >= 0)."""
        s = np.maximum(np.asarray(s, np.float64), 0.0)
        self.ensure(float(np.max(s)) if s.size else 0.0)
        i = np.minimum((s / DS).astype(np.int64), len(self.kappa) - 2)
        f = s / DS - i
        lerp = lambda a: a[i] * (1 - f) + a[i + 1] * f
        return lerp(self.uv[:, 0]), lerp(self.uv[:, 1]), lerp(self.psi), lerp(self.kappa)

    def to_world(self, s, d):
        """Road coordinates (s, d) -> math-frame (u, v, psi of the road there)."""
        u, v, psi, _ = self.sample(s)
        return u - np.sin(psi) * d, v + np.cos(psi) * d, psi

    def to_road(self, u, v, s_guess):
        """World points (u, v) near arc length s_guess -> (s, d): two Newton steps on the
        local tangent (exact to mm for the curvatures above within ~60 m of s_guess)."""
        u, v = np.asarray(u, np.float64), np.asarray(v, np.float64)
        s = np.broadcast_to(np.asarray(s_guess, np.float64), u.shape).copy()
        for _ in range(3):
            cu, cv, psi, _ = self.sample(s)
            c, sn = np.cos(psi), np.sin(psi)
            s = np.maximum(s + (u - cu) * c + (v - cv) * sn, 0.0)
        cu, cv, psi, _ = self.sample(s)
        d = -(u - cu) * np.sin(psi) + (v - cv) * np.cos(psi)
        return s, d


@dataclass
class Light:
    """A traffic light for the ego's direction: its stop line across the road at `s`. It
    shows green until the ego comes within `trigger_gap` m of the line (None: never),
    then YELLOW_S of yellow, `red_s` of red, then green again for good."""
    s: float
    red_s: float
    trigger_gap: float | None = None
    t0: float | None = None          # when the yellow began (set by trigger)

    def trigger(self, t: float, ego_s: float) -> None:
        if self.t0 is None and self.trigger_gap is not None and self.s - ego_s < self.trigger_gap:
            self.t0 = t

    def state(self, t: float) -> str:
        """'green' | 'yellow' | 'red' at time t (s)."""
        if self.t0 is None or t < self.t0:
            return "green"
        phase = t - self.t0
        if phase < YELLOW_S:
            return "yellow"
        return "red" if phase < YELLOW_S + self.red_s else "green"


def curvature_sign(kappa: float) -> str:
    """'straight' | 'left' | 'right' of a curvature (1/m), as the teacher says it."""
    if abs(kappa) < 1 / 400:
        return "straight"
    return "left" if kappa > 0 else "right"
