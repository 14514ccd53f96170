"""The world in time: the road, its lights, the other cars, and the ego car driven by the
expert (scripted) or by controls (closed loop), one instruction episode after another.

Episodes (one instruction each; MODEL_SPEC 9's clip), drawn per seed:
- follow_stop:  follow the lane behind a lead car that brakes, stops (3-8 s) and goes
                again; complete when the ego stands behind it.
- follow_light: follow the lane to a traffic light that turns red as the ego arrives;
                complete when the ego stands at it (or behind a car queued at it).
- change_left / change_right: pass a slow lead car by changing lane; complete when the
                ego is centred in the target lane.
`end` holds on the END_TAIL frames after completion; then the next episode starts. An
episode that does not complete in EPISODE_MAX_S ends there (the closed loop's way out).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from world.road import LANE_WIDTH, N_LANES, ROAD_HALF_WIDTH, Light, Road, lane_of, lane_offset
from world.traffic import IDM_B, Cars, idm_accel, leader_gap, light_gap

END_TAIL = 10                # frames with end = True after an episode completes
EPISODE_MAX_S = 60.0
LANE_CHANGE_S = 4.0          # s for one lane change (cosine lateral profile)
LANE_RETURN_S = 1.0          # s: the expert's time constant back to the lane's centre
EGO_LENGTH, EGO_WIDTH, EGO_HEIGHT = 4.8, 1.9, 1.5     # m (LMDrive's Lincoln MKZ class)
WHEELBASE = 2.9              # m
MAX_STEER_RAD = 0.7          # wheel angle at steer = 1
MAX_ACCEL, MAX_BRAKE = 4.0, 7.0    # m/s^2 at throttle 1 / brake 1
DRAG = 0.02                  # 1/m: a = ... - DRAG * v^2 (rolling and air)
A_LAT = 2.0                  # m/s^2: the expert's speed cap on a bend, v = sqrt(A_LAT / kappa)
NEIGHBOUR_RANGE = (-40.0, 110.0)   # m around the ego where other cars are kept

INSTRUCTIONS: dict[str, tuple[str, ...]] = {
    "follow": ("Follow the lane.", "Keep driving along the current road.",
               "Go straight and follow the lane.", "Stay in your lane and follow the road."),
    "change_left": ("Change to the left lane.", "Move over to the left lane.",
                    "Switch to the lane on your left."),
    "change_right": ("Change to the right lane.", "Move over to the right lane.",
                     "Switch to the lane on your right."),
}
KIND_TEXT = {"follow_stop": "follow", "follow_light": "follow", "change_left": "change_left",
             "change_right": "change_right"}


@dataclass
class Ego:
    s: float
    d: float
    v: float
    psi: float = 0.0            # world heading (math frame)
    u: float = 0.0
    w: float = 0.0              # world v coordinate (named w: v is the speed)
    accel: float = 0.0
    braking: bool = False


@dataclass
class Episode:
    kind: str
    instruction: str
    start_t: float
    start_frame: int
    v0: float
    start_lane: int = 1
    lead: int | None = None     # the scripted lead car's id
    light: Light | None = None
    target_lane: int | None = None
    d_from: float = 0.0
    change_at: float = 0.0
    done_frame: int | None = None
    timed_out: bool = False
    notices: list[tuple[int, str]] = field(default_factory=list)


class World:
    """One seed's world at tick_hz. step() advances one tick: by the expert when
    controls is None, else by (steer, throttle, brake) through a kinematic bicycle."""

    def __init__(self, seed: int, tick_hz: float = 10.0, density: float | None = None):
        self.seed = int(seed)
        self.dt = 1.0 / tick_hz
        self.rng = np.random.default_rng((self.seed, 1))
        self.road = Road(np.random.default_rng((self.seed, 2)))
        self.lights: list[Light] = []
        self.cars = Cars()
        # neighbours kept in the other lanes: 0 (free road) to 6, per seed
        self.density = int(self.rng.integers(0, 7)) if density is None else int(density)
        lane = int(self.rng.integers(0, N_LANES))
        self.ego = Ego(s=0.0, d=lane_offset(lane), v=float(self.rng.uniform(5.0, 10.0)))
        self._sync_world_pose()
        self.t = 0.0
        self.frame = 0
        self.episodes: list[Episode] = []
        self.ep = self._new_episode()
        for _ in range(self.density):
            self._spawn_neighbour(initial=True)

    # ------------------------------------------------------------------ episodes
    def _new_episode(self) -> Episode:
        rng, ego = self.rng, self.ego
        lane = lane_of(ego.d)
        kinds = ["follow_stop", "follow_light"]
        changes = [k for k, ok in (("change_left", lane > 0), ("change_right", lane < N_LANES - 1))
                   if ok]
        r = rng.random()
        kind = (changes[int(rng.integers(len(changes)))] if changes and r < 0.35
                else kinds[int(r < 0.675)])
        texts = INSTRUCTIONS[KIND_TEXT[kind]]
        ep = Episode(kind, texts[int(rng.integers(len(texts)))], self.t, self.frame,
                     v0=float(rng.uniform(7.0, 13.0)), start_lane=lane)
        if kind == "follow_stop":
            self._clear_lane(lane, ego.s + 5, ego.s + 90)
            gap = float(rng.uniform(15.0, 35.0))
            v = float(np.clip(ego.v + rng.uniform(-1.0, 2.0), 4.0, 11.0))
            ep.lead = self.cars.add(rng, ego.s + gap + 4.8, lane, v, v)
            i = self.cars.index(ep.lead)
            self.cars.decel[i] = float(rng.uniform(1.5, 3.0))
            self.cars.stop_at[i] = self.t + float(rng.uniform(3.0, 9.0))
            # go_at stays nan (stopped) until the ego stands behind it: _check_episode
            if rng.random() < 0.4:                 # a green light on the way
                self.lights.append(Light(ego.s + float(rng.uniform(40.0, 80.0)), red_s=0.0))
        elif kind == "follow_light":
            self._clear_lane(lane, ego.s + 5, ego.s + 200)
            # yellow when the ego is within a comfortable stopping distance (plus 5-25 m),
            # red long enough to stop and wait 4-10 s
            trigger = ego_stop_distance(ep.v0) + float(rng.uniform(5.0, 25.0))
            ep.light = Light(ego.s + float(rng.uniform(max(trigger + 10.0, 60.0), 180.0)),
                             red_s=ep.v0 / 1.5 + float(rng.uniform(4.0, 10.0)),
                             trigger_gap=trigger)
            self.lights.append(ep.light)
        else:
            target = lane + (-1 if kind == "change_left" else 1)
            self._clear_lane(lane, ego.s + 5, ego.s + 90)
            self._clear_lane(target, ego.s - 25, ego.s + 45)
            gap = float(rng.uniform(14.0, 35.0))
            v = float(rng.uniform(2.0, 4.0))
            ep.lead = self.cars.add(rng, ego.s + gap + 4.8, lane, v, v)
            ep.target_lane, ep.d_from = target, ego.d
            ep.change_at = float(rng.uniform(0.8, 2.0))
        self.episodes.append(ep)
        return ep

    def _clear_lane(self, lane: int, s0: float, s1: float) -> None:
        occ = np.abs(self.cars.d - lane_offset(lane)) < LANE_WIDTH * 0.75
        hit = np.nonzero(occ & (self.cars.s > s0) & (self.cars.s < s1))[0]
        if hit.size:
            self.cars.remove(hit)

    def _spawn_neighbour(self, initial: bool = False) -> None:
        rng, ego = self.rng, self.ego
        own = lane_of(ego.d)
        lanes = [k for k in range(N_LANES) if k != own] or [own]
        lane = lanes[int(rng.integers(len(lanes)))]
        if self.ep.target_lane is not None and lane == self.ep.target_lane:
            return                                   # keep the lane change's gap open
        lo, hi = NEIGHBOUR_RANGE
        s = ego.s + (float(rng.uniform(lo + 10, hi - 10)) if initial
                     else (hi - 5.0 if rng.random() < 0.7 else lo + 5.0))
        occ = np.abs(self.cars.d - lane_offset(lane)) < LANE_WIDTH * 0.75
        if (occ & (np.abs(self.cars.s - s) < 15.0)).any():
            return
        v0 = float(rng.uniform(7.0, 13.0))
        self.cars.add(rng, s, lane, v0 * float(rng.uniform(0.8, 1.0)), v0)

    # ------------------------------------------------------------------ one tick
    def step(self, controls: tuple[float, float, float] | None = None) -> None:
        """Advance dt: cars (IDM), then the ego (the expert, or steer/throttle/brake),
        then the episode's completion and the next episode."""
        ego = self.ego
        for lt in self.lights:
            lt.trigger(self.t, ego.s)
        self.cars.step(self.dt, self.t, self.lights, ego.s, ego.d, EGO_LENGTH, ego.v)
        if controls is None:
            self._expert_step()
        else:
            self._controlled_step(*controls)
        self.t += self.dt
        self.frame += 1
        self._check_episode()
        self._manage_traffic()

    def _expert_accel(self) -> float:
        ego, ep = self.ego, self.ep
        _, _, _, kappa = self.road.sample(ego.s + np.arange(0.0, 40.0, 2.0))
        v0 = min(ep.v0, math.sqrt(A_LAT / max(float(np.abs(kappa).max()), 1e-6)))
        lanes = sorted({lane_of(ego.d)} | ({ep.target_lane} if ep.target_lane is not None
                                             and self.t - ep.start_t >= ep.change_at else set()))
        c = self.cars
        gap, lead_v = leader_gap(ego.s, ego.d, EGO_LENGTH, c.s, c.d, c.length, c.v, lanes)
        stop = light_gap(ego.s, ego.v, EGO_LENGTH, self.lights, self.t)
        if stop < gap:
            gap, lead_v = stop, 0.0
        return float(idm_accel(np.float64(ego.v), v0, np.float64(gap), ego.v - lead_v))

    def _expert_step(self) -> None:
        ego, ep, dt = self.ego, self.ep, self.dt
        acc = self._expert_accel()
        v_new = max(ego.v + acc * dt, 0.0)
        ds = (ego.v + v_new) / 2 * dt
        d_old = ego.d
        if ep.target_lane is not None:
            tau = (self.t + dt - ep.start_t - ep.change_at) / LANE_CHANGE_S
            target = lane_offset(ep.target_lane)
            tau = min(max(tau, 0.0), 1.0)
            ego.d = ep.d_from + (target - ep.d_from) * (1 - math.cos(math.pi * tau)) / 2
        else:                        # back to the lane's centre (a closed loop's drift), ~1 s
            ego.d += (lane_offset(lane_of(ego.d)) - ego.d) * min(1.0, dt / LANE_RETURN_S)
        ego.s += ds
        ego.v, ego.accel, ego.braking = v_new, acc, acc < -0.5
        rel = math.atan2(ego.d - d_old, max(ds, 1e-3)) if ds > 1e-3 else 0.0
        self._sync_world_pose(rel)

    def _sync_world_pose(self, rel_heading: float = 0.0) -> None:
        ego = self.ego
        u, w, psi = self.road.to_world(ego.s, ego.d)
        ego.u, ego.w, ego.psi = float(u), float(w), float(psi) + rel_heading

    def _controlled_step(self, steer: float, throttle: float, brake: float) -> None:
        """Kinematic bicycle (rear axle reference) driven by controls in [-1, 1], [0, 1],
        [0, 1]: a = MAX_ACCEL throttle - MAX_BRAKE brake - DRAG v^2."""
        ego, dt = self.ego, self.dt
        steer = float(np.clip(steer, -1, 1)) if math.isfinite(steer) else 0.0
        throttle = float(np.clip(throttle, 0, 1)) if math.isfinite(throttle) else 0.0
        brake = float(np.clip(brake, 0, 1)) if math.isfinite(brake) else 1.0
        acc = MAX_ACCEL * throttle - MAX_BRAKE * brake - DRAG * ego.v * ego.v
        v_new = max(ego.v + acc * dt, 0.0)
        v_mid = (ego.v + v_new) / 2
        # CARLA's steer > 0 turns right: the heading (counter-clockwise) decreases
        ego.psi -= v_mid / WHEELBASE * math.tan(steer * MAX_STEER_RAD) * dt
        ego.u += v_mid * math.cos(ego.psi) * dt
        ego.w += v_mid * math.sin(ego.psi) * dt
        s, d = self.road.to_road(ego.u, ego.w, ego.s + v_mid * dt)
        ego.s, ego.d = float(s), float(d)
        ego.v, ego.accel, ego.braking = v_new, acc, brake > 0.05

    def _check_episode(self) -> None:
        ep, ego = self.ep, self.ego
        if ep.done_frame is None:
            done = False
            if ep.kind == "follow_stop":
                i = self.cars.index(ep.lead) if ep.lead is not None else None
                if i is not None and self.cars.v[i] < 0.2 and ego.v < 0.3:
                    gap = self.cars.s[i] - ego.s - (self.cars.length[i] + EGO_LENGTH) / 2
                    done = 0.0 < gap < 12.0 and abs(self.cars.d[i] - ego.d) < LANE_WIDTH / 2
            elif ep.kind == "follow_light":
                lt = ep.light
                done = (ego.v < 0.3 and lt.state(self.t) in ("red", "yellow")
                        and 0.0 < lt.s - ego.s < 40.0)
            else:
                done = (self.t - ep.start_t > ep.change_at + LANE_CHANGE_S
                        and abs(ego.d - lane_offset(ep.target_lane)) < 0.5)
            if not done and self.t - ep.start_t > EPISODE_MAX_S:
                done, ep.timed_out = True, True
            if done:
                ep.done_frame = self.frame
                i = self.cars.index(ep.lead) if ep.lead is not None else None
                if ep.kind == "follow_stop" and i is not None:
                    self.cars.go_at[i] = self.t + float(self.rng.uniform(2.0, 6.0))
        elif self.frame - ep.done_frame >= END_TAIL:
            self.ep = self._new_episode()

    def _manage_traffic(self) -> None:
        c, ego = self.cars, self.ego
        lo, hi = NEIGHBOUR_RANGE
        scripted = {e.lead for e in (self.ep,) if e.lead is not None}
        out = np.nonzero(((c.s < ego.s + lo) | (c.s > ego.s + hi + 20))
                         & ~np.isin(c.ident, list(scripted)))[0]
        if out.size:
            c.remove(out)
        others = np.abs(c.d - ego.d) > LANE_WIDTH / 2
        if others.sum() < self.density and self.rng.random() < 0.1:
            self._spawn_neighbour()
        self.lights = [lt for lt in self.lights if lt.s > ego.s - 30.0]

    @property
    def end(self) -> bool:
        return self.ep.done_frame is not None


def ego_stop_distance(v: float) -> float:
    """m the expert needs to stop from v at IDM's comfortable deceleration."""
    return v * v / (2 * IDM_B) + 3.0


def off_road(d: float) -> bool:
    """The ego's centre beyond the road's edge lines (m)."""
    return abs(d) > ROAD_HALF_WIDTH - EGO_WIDTH / 2 + 0.3
