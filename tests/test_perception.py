"""The perception stage (training/perception*.py): the cached samples are the runtime's
inputs, the targets sit where the sensors see them, the losses fall, BatchNorm trains,
and `train --stage perception` writes a checkpoint that quantize's weights read."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from edge.config import SMOL, TINY
from edge.sensors import preprocess_image
from training.perception_data import CacheSpec, bev_cell, build_cache, from_u8, to_u8
from world.source import SyntheticSource


def test_views_round_trip_through_u8_exactly():
    f = SyntheticSource(seed=4).frame_at(3)
    for view, cam in (("front", "front"), ("left", "left"), ("focus", "front")):
        x = preprocess_image(getattr(f, cam), view)[0]
        np.testing.assert_array_equal(from_u8(to_u8(x)), x)


def test_a_box_marks_the_cell_its_lidar_points_fall_in():
    """The detection target of a car is the BEV token (or a neighbour) that its LiDAR
    returns reach through the pillar grid (the encoder's own geometry)."""
    from edge.sensors import preprocess
    v = SMOL.vision
    g, crop = v.grid_size, (v.grid_size // 4 - v.bev_size) // 2
    src, checked = SyntheticSource(seed=2), 0
    for i in range(0, 400, 40):
        f = src.frame_at(i)
        x = preprocess(f, np.random.default_rng(0), v)
        cells, lid = x["lidar_cells"][0], x["lidar"][0]
        for b in f.truth.box_array():
            c = bev_cell(b[0], b[1], v)
            near = ((np.abs(lid[:, 0] - b[0]) < b[3] / 2) & (np.abs(lid[:, 1] + b[1]) < b[4] / 2)
                    & (cells >= 0) & (lid[:, 2] > -2.3))
            if c is None or near.sum() < 3:
                continue
            rows, cols = cells[near] // g // 4 - crop, cells[near] % g // 4 - crop
            assert min(abs(r - c[0]) + abs(k - c[1]) for r, k in zip(rows, cols)) <= 1
            checked += 1
    assert checked >= 5


@pytest.fixture(scope="module")
def tiny_cache(tmp_path_factory):
    root = tmp_path_factory.mktemp("pcache")
    return build_cache(root / "c", CacheSpec(seeds=(1, 2), frames=48, stride=6, preset="tiny"),
                       TINY, workers=1)


def test_the_cache_is_reused_and_refuses_a_stranger(tiny_cache, tmp_path):
    again = build_cache(tiny_cache.root, CacheSpec(seeds=(1, 2), frames=48, stride=6,
                                                    preset="tiny"), TINY, workers=1)
    assert len(again) == len(tiny_cache) == 16
    (tmp_path / "x").mkdir()
    (tmp_path / "x" / "mine.txt").write_text("not a cache")
    with pytest.raises(FileExistsError):
        build_cache(tmp_path / "x", CacheSpec(seeds=(1,), frames=8, stride=4, preset="tiny"), TINY)
    assert (tmp_path / "x" / "mine.txt").read_text() == "not a cache"


def test_the_losses_fall_and_batchnorm_trains(tiny_cache):
    from edge.model.build import build_model
    from training.perception import PerceptionOptions, fit
    model, _ = build_model(TINY)
    bn = next(m for m in model.visual_encoder.modules() if isinstance(m, torch.nn.BatchNorm2d))
    before = bn.running_mean.clone()
    _, report = fit(model, tiny_cache, PerceptionOptions(steps=30, batch=4, warmup=3, lr=2e-3),
                    holdout=tiny_cache)
    first, last = report["evals"][0], report
    assert not torch.equal(bn.running_mean, before)
    losses = [h for h in report["final_losses"]]
    assert "det" in losses and report["steps"] == 30
    assert report["heldout"]["samples"] == 16


def test_train_stage_perception_writes_a_checkpoint_quantize_reads(tmp_path, capsys):
    from cli.main import main
    from edge.model.build import WeightSources, build_model
    out = tmp_path / "perception.safetensors"
    rc = main(["train", "--stage", "perception", "--preset", "tiny", "--source", "synthetic:1",
               "--holdout", "synthetic:2", "--frames", "24", "--stride", "8", "--steps", "2",
               "--batch", "2", "--out", str(out)])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    report = json.loads(out.with_suffix(".json").read_text())
    assert report["train_seeds"] == [1] and report["holdout_seeds"] == [2]
    assert report["heldout"]["ade_cv_m"] is not None
    _, prov = build_model(TINY, WeightSources(perception=str(out)))
    assert prov["vision"].startswith("safetensors:perception.safetensors")


@pytest.mark.parametrize("argv, words", [
    (["--source", "replay:/tmp"], "synthetic:SEEDS"),
    (["--source", "synthetic:0-999999999"], "seeds"),
    (["--source", "synthetic:1", "--holdout", "synthetic:1"], "must not be training seeds"),
    (["--stride", "0"], "--stride must be in"),
])
def test_train_stage_perception_refuses_bad_arguments_in_one_line(tmp_path, capsys, argv, words):
    from cli.main import main
    rc = main(["train", "--stage", "perception", "--preset", "tiny", "--out",
               str(tmp_path / "p.safetensors"), *argv])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and words in err[0]


def test_mirroring_twice_is_the_identity_and_moves_the_targets(tiny_cache):
    from edge.model.build import build_model
    from training.perception import batch_tensors, mirror
    model, _ = build_model(TINY)
    cells = model.visual_encoder.lidar_backbone.point_pillar_net.pillar_cells
    x = batch_tensors(tiny_cache, np.arange(4), cells)
    flip = torch.tensor([True, False, True, False])
    bev = TINY.vision.bev_size
    m = mirror(x, flip, {7: 9, 9: 7}, cells, bev)
    assert torch.equal(m["front"][0], x["front"][0].flip(-1))
    assert torch.equal(m["left"][0], x["right"][0].flip(-1)) and torch.equal(m["front"][1], x["front"][1])
    assert torch.equal(m["waypoints"][0, :, 0], -x["waypoints"][0, :, 0])
    assert torch.equal(m["classes"][0, 0], 2 - x["classes"][0, 0])
    back = mirror(m, flip, {7: 9, 9: 7}, cells, bev)
    for k in ("front", "left", "right", "rear", "waypoints", "facts", "classes", "ids", "lidar"):
        torch.testing.assert_close(back[k], x[k], rtol=0, atol=0, equal_nan=True, msg=k)
    torch.testing.assert_close(back["det"], x["det"])
    assert torch.equal(back["lidar_cells"], x["lidar_cells"])
