"""A route of the world driven by a policy's controls, and LangAuto's metrics of it.

The ego moves by its controls (world.scenario's kinematic bicycle); everything else (the
episodes, their instructions, other cars, lights) runs as in the expert's drive. Each
tick: frame() renders what the sensors see, then apply(controls) advances one tick and
scores it. Metrics as LangAuto defines them (LMDrive, Shao et al. 2024, after the CARLA
leaderboard): Route Completion, the share of the route's length driven; Infraction Score,
the product of a penalty per infraction: collision with a vehicle 0.60, red light 0.70,
and for lane deviation 0.80 (leaving the road, or 2 s in a lane the instruction does
not ask for; our choice, LangAuto counts route deviations); Driving Score = RC x IS.
"""
from __future__ import annotations

import copy
import math
from dataclasses import asdict, dataclass, field

import numpy as np

from edge.sensors import Frame
from world.lidar import sweep
from world.road import ROAD_HALF_WIDTH, lane_of, lane_offset
from world.scenario import EGO_LENGTH, EGO_WIDTH, World
from world.scene import snapshot, truth_of
from world.truth import DriveTruth, ego_waypoints

PENALTY = {"collision": 0.60, "red_light": 0.70, "lane_deviation": 0.80}
WRONG_LANE_S = 2.0           # s in a lane not asked for before it counts
BLOCKED_S = 60.0             # s without progress (not waiting for a reason) ends a route


@dataclass
class RouteScore:
    route_m: float
    driven_m: float = 0.0
    ticks: int = 0
    collisions: int = 0
    red_lights: int = 0
    lane_deviations: int = 0
    off_road_ticks: int = 0
    ended: str = ""
    events: list = field(default_factory=list)

    @property
    def route_completion(self) -> float:
        return min(1.0, max(0.0, self.driven_m / self.route_m))

    @property
    def infraction_score(self) -> float:
        return (PENALTY["collision"] ** self.collisions * PENALTY["red_light"] ** self.red_lights
                * PENALTY["lane_deviation"] ** self.lane_deviations)

    @property
    def driving_score(self) -> float:
        return self.route_completion * self.infraction_score

    def to_dict(self) -> dict:
        d = asdict(self)
        d.update(route_completion=self.route_completion, infraction_score=self.infraction_score,
                 driving_score=self.driving_score)
        return d


def _boxes_overlap(a, b) -> bool:
    """Two oriented rectangles (cx, cy, yaw, length, width) overlap (separating axes)."""
    corners = []
    for cx, cy, yaw, ln, wd in (a, b):
        c, s = math.cos(yaw), math.sin(yaw)
        corners.append(np.array([[cx + c * x - s * y, cy + s * x + c * y]
                                 for x in (-ln / 2, ln / 2) for y in (-wd / 2, wd / 2)]))
    for (cx, cy, yaw, _, _) in (a, b):
        for axis in ((math.cos(yaw), math.sin(yaw)), (-math.sin(yaw), math.cos(yaw))):
            pa, pb = corners[0] @ axis, corners[1] @ axis
            if pa.max() < pb.min() or pb.max() < pa.min():
                return False
    return True


class ClosedLoopRoute:
    """Seed's route of `route_m` metres, driven by controls for at most max_ticks."""

    def __init__(self, seed: int, route_m: float = 500.0, max_ticks: int = 1200,
                 tick_hz: float = 10.0):
        self.world = World(seed, tick_hz)
        self.seed, self.max_ticks = seed, max_ticks
        self.score = RouteScore(route_m)
        self._start_s = self.world.ego.s
        self._hit: set[int] = set()
        self._wrong_lane_s = 0.0
        self._off_road = False
        self._idle_s = 0.0

    @property
    def done(self) -> bool:
        return bool(self.score.ended)

    def truth(self) -> DriveTruth:
        return truth_of(self.world, snapshot(self.world))

    def frame(self, renderer) -> Frame:
        """What the sensors record now (renderer: world.render.Renderer)."""
        w = self.world
        scene = snapshot(w)
        truth = truth_of(w, scene)
        images = renderer.render(scene)
        return Frame(front=images["front"], left=images["left"], right=images["right"],
                     rear=images["rear"], lidar=sweep(scene, np.random.default_rng((self.seed, w.frame, 5))),
                     speed=float(w.ego.v), instruction=w.ep.instruction, notice=None,
                     timestamp=w.frame * w.dt, truth=truth)

    def apply(self, steer: float, throttle: float, brake: float) -> None:
        """One tick under these controls, scored."""
        w, sc = self.world, self.score
        before = [(lt, lt.state(w.t)) for lt in w.lights]
        front_before = w.ego.s + EGO_LENGTH / 2
        w.step((steer, throttle, brake))
        sc.ticks += 1
        sc.driven_m = w.ego.s - self._start_s
        front = w.ego.s + EGO_LENGTH / 2
        for lt, state in before:                     # the front bumper crossed a red line
            if state == "red" and front_before < lt.s <= front:
                sc.red_lights += 1
                sc.events.append(("red_light", w.frame))
        self._collisions()
        self._lanes()
        moving = w.ego.v > 0.5
        self._idle_s = 0.0 if moving or w.end else self._idle_s + w.dt
        if sc.driven_m >= sc.route_m:
            sc.ended = "route complete"
        elif sc.ticks >= self.max_ticks:
            sc.ended = "time out"
        elif self._idle_s > BLOCKED_S:
            sc.ended = "blocked"

    def _collisions(self) -> None:
        w, c = self.world, self.world.cars
        e = w.ego
        u, v, psi = w.road.to_world(c.s, c.d)
        for k in range(len(c)):
            if abs(c.s[k] - e.s) > 10 or c.ident[k] in self._hit:
                continue
            if _boxes_overlap((e.u, e.w, e.psi, EGO_LENGTH, EGO_WIDTH),
                              (u[k], v[k], psi[k], c.length[k], c.width[k])):
                self._hit.add(int(c.ident[k]))
                self.score.collisions += 1
                self.score.events.append(("collision", w.frame))

    def _lanes(self) -> None:
        w, e, sc = self.world, self.world.ego, self.score
        off = abs(e.d) > ROAD_HALF_WIDTH - EGO_WIDTH / 2 + 0.3
        if off:
            sc.off_road_ticks += 1
        if off and not self._off_road:
            sc.lane_deviations += 1
            sc.events.append(("off_road", w.frame))
        self._off_road = off
        ep = w.ep
        allowed = {ep.start_lane} | ({ep.target_lane} if ep.target_lane is not None else set())
        wrong = abs(e.d - lane_offset(lane_of(e.d))) < 1.0 and lane_of(e.d) not in allowed
        self._wrong_lane_s = self._wrong_lane_s + w.dt if wrong else 0.0
        if wrong and abs(self._wrong_lane_s - WRONG_LANE_S) < w.dt / 2:
            sc.lane_deviations += 1
            sc.events.append(("wrong_lane", w.frame))


# ------------------------------------------------------------------------------ policies

def oracle_waypoints(world: World) -> np.ndarray:
    """The truth-fed planner: the expert's next 2.5 s from the ego's present state (a copy
    of the world advanced by the expert), as waypoints [5, 2] in the model's frame."""
    ghost = copy.deepcopy(world, memo={id(world.road): world.road})
    poses = []
    for _ in range(25):
        ghost.step()
        poses.append((ghost.ego.u, -ghost.ego.w))
    e = world.ego
    return ego_waypoints(e.u, -e.w, -e.psi, np.array(poses)[4::5])


def lane_keeping_waypoints(world: World) -> np.ndarray:
    """The baseline: along the centre of the ego's lane at its present speed (no leads,
    no lights) -> [5, 2] in the model's frame."""
    e = world.ego
    d = lane_offset(lane_of(e.d))
    s = e.s + max(e.v, 1.0) * 0.5 * np.arange(1, 6)
    u, v, _ = world.road.to_world(s, np.full(5, d))
    return ego_waypoints(e.u, -e.w, -e.psi, np.stack([u, -v], 1))
