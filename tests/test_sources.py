"""Synthetic and replay sources (world/source.py, world/replay.py)."""
from __future__ import annotations

import json
import os
import sys
import time
from itertools import islice

import numpy as np
import pytest

from edge.sensors import Frame, preprocess_lidar, validate
from world.replay import write_replay
from world.source import (DEFAULT_NOTICES, ReplaySource, SourceError, SyntheticSource,
                          open_source)

FIELDS = ("front", "left", "right", "rear", "lidar")


@pytest.fixture(scope="module")
def synth() -> SyntheticSource:
    return SyntheticSource(seed=3)


def assert_frames_equal(a: Frame, b: Frame) -> None:
    for name in FIELDS:
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and x.shape == y.shape, name
        np.testing.assert_array_equal(x, y, err_msg=name)
    assert (a.speed, a.instruction, a.notice, a.timestamp) == \
           (b.speed, b.instruction, b.notice, b.timestamp)


# --------------------------------------------------------------------------- synthetic

def test_synthetic_deterministic_per_seed(synth):
    other = SyntheticSource(seed=3)
    for i in (0, 1, 77):
        assert_frames_equal(synth.frame_at(i), other.frame_at(i))
    a, b = SyntheticSource(seed=4).frame_at(5), synth.frame_at(5)
    assert not np.array_equal(a.lidar, b.lidar) and not np.array_equal(a.front, b.front)


def test_synthetic_iteration_matches_frame_at():
    src = SyntheticSource(seed=1)
    frames = list(islice(src, 3))
    assert src.next_frame().timestamp == pytest.approx(0.3)
    for i, f in enumerate(frames):
        assert_frames_equal(f, src.frame_at(i))


def test_synthetic_frames_valid_and_plausible(synth):
    prev = None
    speeds = []
    for i in range(0, 40):
        f = synth.frame_at(i)
        validate(f, prev)
        prev = f.timestamp
        assert f.timestamp == pytest.approx(i / 10.0)
        assert 15_000 <= len(f.lidar) <= 33_000 and f.lidar.dtype == np.float32
        speeds.append(f.speed)
    assert 0.0 < min(speeds) and max(speeds) < 15.0
    assert max(abs(np.diff(speeds))) < 0.5                  # smooth at 10 Hz
    f0, f1 = synth.frame_at(0), synth.frame_at(10)
    assert not np.array_equal(f0.front, f1.front)           # the scene moves
    assert not np.array_equal(f0.left, f1.left)
    sky, road = f0.front[0, 600].astype(int), f0.front[-1, 600].astype(int)
    assert sky[2] > sky[0] + 40                             # blue sky on top
    assert road.max() - road.min() < 15                     # grey road below


def test_synthetic_lidar_has_ego_roof_and_ground(synth):
    pts = synth.frame_at(0).lidar
    ego = (np.abs(pts[:, 0]) < 1.2) & (np.abs(pts[:, 1]) < 1.2)
    assert 0 < ego.sum() < 200
    assert np.median(pts[:, 2]) == pytest.approx(-2.5, abs=0.1)
    assert preprocess_lidar(pts, np.random.default_rng(0))[1] == len(pts) - ego.sum()


def test_synthetic_instructions_and_notices():
    src = SyntheticSource(instructions=("A.", "B."), instruction_every=2)
    assert [src.frame_at(i).instruction for i in range(5)] == ["A.", "A.", "B.", "B.", "A."]
    # notices come from events in the world, on the frame they happen
    got = {i: src.scene_at(i)[3] for i in range(0, 1500) if src.scene_at(i)[3]}
    assert got and set(got.values()) <= set(DEFAULT_NOTICES)
    for i, text in got.items():
        truth = src.scene_at(i + 5)[1]
        if "light" in text:
            assert truth.light_state in ("yellow", "red")


def test_synthetic_arguments_checked():
    with pytest.raises(ValueError, match="tick_hz"):
        SyntheticSource(tick_hz=0)
    with pytest.raises(ValueError, match="instructions"):
        SyntheticSource(instructions=())


def test_synthetic_frame_timing(synth):
    synth.frame_at(0)
    times = []
    for i in range(20):
        t0 = time.perf_counter()
        synth.frame_at(i)
        times.append(time.perf_counter() - t0)
    print(f"\nsynthetic frame: min {min(times) * 1e3:.2f} ms, median {np.median(times) * 1e3:.2f} ms")
    assert min(times) < 0.5                                 # generous: shared CI cores


# ------------------------------------------------------------------------------ replay

def test_replay_round_trip(tmp_path, synth):
    frames = [synth.frame_at(i) for i in (0, 1, 153)]       # 153 carries a notice
    assert write_replay(frames, tmp_path) == 3
    replay = ReplaySource(tmp_path)
    assert len(replay) == 3
    got = list(replay)
    assert len(got) == 3
    for a, b in zip(frames, got):
        assert_frames_equal(a, b)
    assert got[2].notice is not None
    with pytest.raises(StopIteration):
        replay.next_frame()


def test_replay_numeric_order_and_default_timestamp(tmp_path, synth):
    write_replay([synth.frame_at(i) for i in range(3)], tmp_path)
    for d in ("rgb_front", "rgb_left", "rgb_right", "rgb_rear", "lidar", "measurements"):
        ext = ".json" if d == "measurements" else ".npy"
        os.rename(tmp_path / d / f"0000{ext}", tmp_path / d / f"0010{ext}")
    meas = tmp_path / "measurements" / "0010.json"
    m = json.loads(meas.read_text())
    del m["timestamp"]
    m["notice"] = ""
    meas.write_text(json.dumps(m))
    replay = ReplaySource(tmp_path, tick_hz=20.0)
    assert replay.frame_numbers == [1, 2, 10]
    frames = list(replay)
    assert [f.timestamp for f in frames] == [0.1, 0.2, 0.5]       # 10 / 20 Hz
    assert frames[2].notice is None
    np.testing.assert_array_equal(frames[2].front, synth.frame_at(0).front)


def test_replay_png_and_jpg(tmp_path, synth):
    Image = pytest.importorskip("PIL.Image")
    f = synth.frame_at(2)
    write_replay([f], tmp_path)
    os.remove(tmp_path / "rgb_front" / "0000.npy")
    Image.fromarray(f.front).save(tmp_path / "rgb_front" / "0000.png")
    os.remove(tmp_path / "rgb_left" / "0000.npy")
    Image.fromarray(f.left).save(tmp_path / "rgb_left" / "0000.jpg", quality=95)
    got = ReplaySource(tmp_path).next_frame()
    np.testing.assert_array_equal(got.front, f.front)            # png is lossless
    assert got.left.shape == f.left.shape and got.left.dtype == np.uint8
    assert np.abs(got.left.astype(int) - f.left).mean() < 3
    validate(got)


def test_replay_without_pillow_says_how_to_install(tmp_path, synth, monkeypatch):
    Image = pytest.importorskip("PIL.Image")
    f = synth.frame_at(0)
    write_replay([f], tmp_path)
    os.remove(tmp_path / "rgb_rear" / "0000.npy")
    Image.fromarray(f.rear).save(tmp_path / "rgb_rear" / "0000.png")
    monkeypatch.setitem(sys.modules, "PIL", None)                # import PIL -> ImportError
    with pytest.raises(SourceError, match=r"needs Pillow: pip install pillow"):
        ReplaySource(tmp_path).next_frame()


def test_replay_missing_folder_and_file(tmp_path, synth):
    with pytest.raises(SourceError, match="replay directory .* not found"):
        ReplaySource(tmp_path / "nope")
    write_replay([synth.frame_at(0), synth.frame_at(1)], tmp_path)
    os.remove(tmp_path / "rgb_right" / "0001.npy")
    with pytest.raises(SourceError, match=r"missing file rgb_right/0001\.\(npy\|png\|jpg\)"):
        ReplaySource(tmp_path)
    (tmp_path / "rgb_right").rename(tmp_path / "other")
    with pytest.raises(SourceError, match=r"missing folder rgb_right/"):
        ReplaySource(tmp_path)


def test_replay_bad_measurements(tmp_path, synth):
    write_replay([synth.frame_at(0)], tmp_path)
    (tmp_path / "measurements" / "0000.json").write_text('{"speed": 1.0}')
    with pytest.raises(SourceError, match=r"0000.json: missing key 'instruction'"):
        ReplaySource(tmp_path).next_frame()
    (tmp_path / "measurements" / "0000.json").write_text("{not json")
    with pytest.raises(SourceError, match="cannot read JSON"):
        ReplaySource(tmp_path).next_frame()


def test_write_replay_refuses_existing_replay(tmp_path, synth):
    write_replay([synth.frame_at(0)], tmp_path)
    with pytest.raises(SourceError, match="already holds a replay"):
        write_replay([synth.frame_at(1)], tmp_path)


# ----------------------------------------------------------------------------- factory

def test_open_source_forms(tmp_path, synth):
    s = open_source("synthetic")
    assert isinstance(s, SyntheticSource) and s.seed == 0
    s = open_source("synthetic:7", tick_hz=20.0)
    assert s.seed == 7 and s.tick_hz == 20.0
    write_replay([synth.frame_at(0)], tmp_path)
    r = open_source(f"replay:{tmp_path}")
    assert isinstance(r, ReplaySource) and len(r) == 1


@pytest.mark.parametrize("spec", ["", "camera", "synthetic:", "synthetic:abc", "replay:", "replay"])
def test_open_source_rejects(spec):
    with pytest.raises(ValueError, match=r"use 'synthetic', 'synthetic:SEED' or 'replay:DIR'"):
        open_source(spec)
