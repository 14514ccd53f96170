"""Ground truth of the synthetic drive (edge/drive.py) and its replay round trip."""
from __future__ import annotations

import math

import numpy as np
import pytest

from edge.drive import (LANE_WIDTH, constant_velocity_waypoints, ego_waypoints, lane_offset,
                        waypoints_from_poses)
from edge.sources import ReplaySource, SyntheticSource, write_replay


@pytest.fixture(scope="module")
def drive():
    src = SyntheticSource(seed=3)
    frames = [src.frame_at(i) for i in range(0, 700)]
    return src, frames


@pytest.mark.parametrize("theta", [0.0, 0.7, -2.0])
def test_ego_waypoints_forward_is_minus_y_right_is_plus_x(theta):
    fwd = np.array([math.cos(theta), math.sin(theta)])
    right = np.array([math.cos(theta + math.pi / 2), math.sin(theta + math.pi / 2)])  # CARLA
    pts = np.array([3.0 * fwd, 2.0 * right]) + [10.0, -4.0]
    wp = ego_waypoints(10.0, -4.0, theta, pts)
    np.testing.assert_allclose(wp, [[0, -3], [2, 0]], atol=1e-5)


def test_waypoints_from_poses_clamp_to_route_end():
    poses = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]])
    wp = waypoints_from_poses(poses, 0, tick_hz=2.0)        # step 1 frame; clamps at 2
    np.testing.assert_allclose(wp, [[0, -1], [0, -2], [0, -2], [0, -2], [0, -2]], atol=1e-6)
    np.testing.assert_allclose(constant_velocity_waypoints(4.0)[:, 1], [-2, -4, -6, -8, -10])


def test_synthetic_truth_waypoints_are_future_poses(drive):
    src, frames = drive
    poses = np.array([[f.truth.x, f.truth.y, f.truth.theta] for f in frames])
    for k in (0, 37, 300):
        np.testing.assert_allclose(src.waypoints_at(k), waypoints_from_poses(poses, k),
                                   atol=1e-4)
        # speed integrates to the distance driven: |wp1| ~ 0.5 s of travel
        assert np.linalg.norm(src.waypoints_at(k)[0]) == pytest.approx(
            np.mean([f.speed for f in frames[k:k + 6]]) * 0.5, rel=0.15, abs=0.1)


def test_synthetic_drive_has_its_events(drive):
    src, frames = drive
    eps = src.drive.episodes
    kinds = {e["kind"] for e in eps}
    assert "follow" in kinds and kinds & {"change_left", "change_right"}
    curv = [abs(f.truth.road_curvature) for f in frames]
    assert max(curv) > 1 / 100                              # the road bends
    for e in eps:
        if e["done_at"] is None or e["done_at"] >= len(frames) - 12:
            continue
        done = frames[e["done_at"]]
        assert done.truth.end and not frames[e["done_at"] - 1].truth.end
        assert done.instruction == frames[e["start"]].instruction
        if e["kind"] == "follow":                             # stopped behind the lead
            assert done.speed < 0.3 and done.truth.lead_distance < 8.0
            assert done.truth.lead_speed == 0.0
        else:                                                 # centred in the target lane
            assert done.truth.lane == e["target_lane"]
    ends = [f.truth.end for f in frames]
    assert 0 < sum(ends) < len(ends) / 5


def test_synthetic_images_show_the_scene(drive):
    src, frames = drive
    def road_centre(img, row):                            # mean column of road-grey pixels
        px = img[row].astype(int)
        grey = (np.abs(px[:, 0] - px[:, 1]) < 6) & (px[:, 0] < 160) & (px[:, 0] > 50)
        return np.flatnonzero(grey).mean()
    bends = [(f.truth.road_curvature, road_centre(f.front, 470)) for f in frames[::20]]
    left = [c for k, c in bends if k > 1 / 150]
    right = [c for k, c in bends if k < -1 / 150]
    straight = [c for k, c in bends if abs(k) < 1e-3]
    if left and straight:
        assert np.mean(left) < np.mean(straight) - 20       # a left bend moves the far road left
    if right and straight:
        assert np.mean(right) > np.mean(straight) + 20
    assert left or right
    # the lead vehicle: closer -> bigger in the image and its LiDAR box nearer
    near = min((f for f in frames if f.truth.lead_distance), key=lambda f: f.truth.lead_distance)
    far = max((f for f in frames if f.truth.lead_distance), key=lambda f: f.truth.lead_distance)
    colour = src._car_colours[0]
    size = lambda f: int((f.front == colour).all(-1).sum())
    assert size(near) > 4 * size(far) > 0


def test_lane_offsets():
    assert [lane_offset(k) for k in (0, 1, 2)] == [LANE_WIDTH, 0.0, -LANE_WIDTH]


def test_replay_carries_the_truth(tmp_path, drive):
    _, frames = drive
    write_replay(frames[:12], tmp_path)
    got = list(ReplaySource(tmp_path))
    assert [g.truth for g in got] == [f.truth for f in frames[:12]]
    legacy = SyntheticSource(seed=3, instructions=("A.",)).frame_at(150)
    assert legacy.instruction == "A." and not legacy.truth.end
