"""The synthetic world (world/): episodes and their truth, the expert's safety, the
sensors agreeing with the truth, variety across seeds, the closed loop's dynamics."""
from __future__ import annotations

import math

import numpy as np
import pytest

from world.road import LANE_WIDTH, ROAD_HALF_WIDTH, lane_offset
from world.scenario import EGO_LENGTH, END_TAIL, World
from world.scene import snapshot, truth_of
from world.source import SyntheticSource
from world.truth import constant_velocity_waypoints, ego_waypoints, waypoints_from_poses

FRAMES = 1500


def run_world(seed: int, frames: int = FRAMES):
    """(world, truths per frame) of the expert driving `frames` ticks."""
    w = World(seed)
    truths = []
    for _ in range(frames):
        truths.append(truth_of(w, snapshot(w)))
        w.step()
    return w, truths


@pytest.fixture(scope="module")
def drives():
    return [run_world(seed) for seed in (1, 2, 3)]


@pytest.mark.parametrize("theta", [0.0, 0.7, -2.0])
def test_ego_waypoints_forward_is_minus_y_right_is_plus_x(theta):
    fwd = np.array([math.cos(theta), math.sin(theta)])
    right = np.array([math.cos(theta + math.pi / 2), math.sin(theta + math.pi / 2)])  # CARLA
    pts = np.array([3.0 * fwd, 2.0 * right]) + [10.0, -4.0]
    np.testing.assert_allclose(ego_waypoints(10.0, -4.0, theta, pts), [[0, -3], [2, 0]], atol=1e-5)


def test_waypoints_from_poses_clamp_to_route_end():
    poses = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]])
    wp = waypoints_from_poses(poses, 0, tick_hz=2.0)        # step 1 frame; clamps at 2
    np.testing.assert_allclose(wp, [[0, -1], [0, -2], [0, -2], [0, -2], [0, -2]], atol=1e-6)
    np.testing.assert_allclose(constant_velocity_waypoints(4.0)[:, 1], [-2, -4, -6, -8, -10])


def test_every_episode_completes_as_its_instruction_says(drives):
    kinds = set()
    for w, truths in drives:
        for ep in w.episodes[:-1]:
            kinds.add(ep.kind)
            assert not ep.timed_out, ep.kind
            t = truths[ep.done_frame]
            assert t.end and not truths[ep.done_frame - 1].end
            assert all(x.end for x in truths[ep.done_frame:ep.done_frame + END_TAIL])
            if ep.kind == "follow_stop":                # stopped behind the stopped lead
                assert t.speed < 0.3 and t.lead_speed < 0.2 and 0 < t.lead_distance < 12
            elif ep.kind == "follow_light":             # stopped before its red light
                assert t.speed < 0.3 and t.light_state in ("red", "yellow")
                assert t.light_distance < 40
            else:                                       # centred in the target lane
                assert t.lane == ep.target_lane and abs(t.lane_offset) < 0.5
    assert kinds == {"follow_stop", "follow_light", "change_left", "change_right"}


def test_the_expert_never_collides_runs_a_red_light_or_leaves_the_road(drives):
    for w, truths in drives:
        for t in truths:
            boxes = t.box_array()
            for b in boxes:                             # no box overlaps the ego's
                overlap_x = abs(b[0]) < (b[3] + EGO_LENGTH) / 2 - 0.2
                overlap_y = abs(b[1]) < (b[4] + 1.9) / 2 - 0.2
                assert not (overlap_x and overlap_y), (t.x, t.y, b)
            assert abs(lane_offset(t.lane) + t.lane_offset) < ROAD_HALF_WIDTH - 1.0
        # at every frame with a red light just ahead the ego is slow enough to stop there
        for a, b in zip(truths, truths[1:]):
            if a.light_state == "red" and a.light_distance is not None and a.light_distance < 1.0:
                assert b.light_distance is not None, "crossed on red"


def test_the_world_varies_across_seeds(drives):
    curv = np.concatenate([[t.road_curvature for t in truths] for _, truths in drives])
    assert curv.max() > 1 / 100 and curv.min() < -1 / 100         # bends both ways
    free = [t for _, truths in drives for t in truths if t.lead_distance is None and t.speed > 5]
    assert len(free) > 200                                           # free road, moving
    stop_go = [t for _, truths in drives for t in truths
               if t.lead_distance is not None and t.lead_speed < 0.2]
    assert stop_go                                                   # a stopped lead car
    lights = {t.light_state for _, truths in drives for t in truths}
    assert lights == {"none", "green", "yellow", "red"}
    densities = {World(s).density for s in range(20)}
    assert 0 in densities and max(densities) >= 5


def test_lead_truth_agrees_with_its_box(drives):
    for _, truths in drives:
        for t in truths[::10]:
            if t.lead_distance is None:
                continue
            boxes = t.box_array()                 # the rig frame: straight-line distances
            ahead = boxes[boxes[:, 0] > 0]
            dist = np.hypot(ahead[:, 0], ahead[:, 1]) - ahead[:, 3] / 2 - EGO_LENGTH / 2
            # gaps run along the road (arc length), boxes are straight-line: 8% on a bend
            assert np.min(np.abs(dist - t.lead_distance)) < 1.0 + 0.08 * t.lead_distance


@pytest.fixture(scope="module")
def source():
    return SyntheticSource(seed=2)


def _find(source, cond, frames=range(0, 1200, 3)):
    for i in frames:
        if cond(source.scene_at(i)[1]):
            return i
    pytest.fail("no such frame")


def test_the_front_view_shows_the_light_state(source):
    """Lamp colours appear in the front image as the truth's light state says."""
    def lamp_pixels(img, rgb):
        return int((np.abs(img.astype(int) - rgb).sum(-1) < 30).sum())
    red = _find(source, lambda t: t.light_state == "red" and t.light_distance < 30)
    green = _find(source, lambda t: t.light_state == "green" and t.light_distance < 30)
    r, g = source.frame_at(red).front, source.frame_at(green).front
    assert lamp_pixels(r, (255, 40, 30)) > 4 and lamp_pixels(r, (40, 255, 90)) == 0
    assert lamp_pixels(g, (40, 255, 90)) > 4 and lamp_pixels(g, (255, 40, 30)) == 0


def test_the_lidar_sees_the_lead_car(source):
    i = _find(source, lambda t: t.lead_distance is not None and t.lead_distance < 20)
    f = source.frame_at(i)
    b = f.truth.box_array()
    lead = b[np.argmin(np.where(b[:, 0] > 0, np.abs(b[:, 1] + f.truth.lane_offset), 1e9))]
    fwd, left = f.lidar[:, 1], f.lidar[:, 0]                   # raw frame: x left, y forward
    inside = ((np.abs(fwd - lead[0]) < lead[3] / 2 + 0.1) & (np.abs(left - lead[1]) < lead[4] / 2 + 0.1)
              & (f.lidar[:, 2] > -2.3))
    assert inside.sum() > 20


def test_the_ground_moves_with_the_world_not_the_seed():
    a = SyntheticSource(seed=5)
    f0, f1 = a.frame_at(0), a.frame_at(5)
    assert not np.array_equal(f0.front[-100:], f1.front[-100:])        # the texture moves
    assert not np.array_equal(f0.front[-100:], SyntheticSource(seed=6).frame_at(0).front[-100:])


def test_closed_loop_controls_move_the_ego_as_a_car():
    w = World(9, density=0)
    w.ego.v = 5.0
    s0, v0 = w.ego.s, w.ego.v
    for _ in range(20):
        w.step((0.0, 0.75, 0.0))
    assert w.ego.v > v0 + 2 and w.ego.s > s0 + 10
    d0 = w.ego.d
    for _ in range(10):
        w.step((0.5, 0.3, 0.0))                              # steer right: d decreases
    assert w.ego.d < d0 - 0.5
    for _ in range(40):
        w.step((0.0, 0.0, 1.0))
    assert w.ego.v == 0.0
