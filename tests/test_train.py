"""`dsdrive-edge train` on the tiny preset: the loss falls, the checkpoint loads, errors."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from cli.main import main
from world.source import SyntheticSource


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """One tiny training run through the real CLI (features cached in a module home)."""
    import os
    home = tmp_path_factory.mktemp("home")
    out = tmp_path_factory.mktemp("out") / "heads.safetensors"
    old = os.environ.get("DSDRIVE_EDGE_HOME")
    os.environ["DSDRIVE_EDGE_HOME"] = str(home)
    try:
        rc = main(["train", "--preset", "tiny", "--source", "synthetic:0", "--holdout",
                   "synthetic:1000", "--frames", "40", "--steps", "40", "--batch", "8", "--lr", "3e-3",
                   "--answers", "2", "--out", str(out)])
    finally:
        if old is None:
            os.environ.pop("DSDRIVE_EDGE_HOME", None)
        else:
            os.environ["DSDRIVE_EDGE_HOME"] = old
    assert rc == 0
    return out, home


def test_train_tiny_loss_falls_and_reports(trained, capsys):
    out, home = trained
    report = json.loads(out.with_suffix(".json").read_text())
    first, last = report["loss"]["first"], report["loss"]["last10_mean"]
    assert last["total"] < 0.6 * first["total"]
    assert last["waypoints"] < first["waypoints"]
    plan = report["heldout"]["planning"]
    assert plan["frames"] > 0 and plan["cv_ade_m"] > 0 and "fde_p99_m" in plan
    assert 0.0 <= report["heldout"]["teacher_forced_token_accuracy"] <= 1.0
    assert len(report["heldout"]["answers"]["examples"]) == 2
    assert list((home / "training").iterdir())           # features cached for the next run


def test_train_checkpoint_loads_through_quantize_weights(trained):
    from edge.config import TINY
    from edge.model.build import WeightSources, build_model
    from edge.weights.safe import read_safetensors
    out, _ = trained
    state = read_safetensors(out)
    assert {k.split(".")[0] for k in state} == {"llm_proj", "waypoints_predictor",
                                                "end_predictor", "reasoning_head"}
    model, prov = build_model(TINY, WeightSources.parse([f"lmdrive={out}"]))
    torch.testing.assert_close(model.waypoints_predictor[2].weight,
                               state["waypoints_predictor.2.weight"])
    assert prov["reasoning"].startswith("safetensors:heads.safetensors, trained on synthetic:0")
    assert "Qformer" in prov["qformer_and_heads"] and "untrained" in prov["qformer_and_heads"]
    seeded, _ = build_model(TINY)
    assert not torch.equal(seeded.end_predictor[0].weight, model.end_predictor[0].weight)


def test_train_rerun_overwrites_only_its_own_files(trained, tmp_path, capsys):
    out, _ = trained
    foreign = tmp_path / "mine.safetensors"
    foreign.write_bytes(b"not ours")
    assert main(["train", "--preset", "tiny", "--out", str(foreign)]) == 2
    assert "refusing to overwrite" in capsys.readouterr().err
    assert foreign.read_bytes() == b"not ours"


@pytest.mark.parametrize("argv, message", [
    (["--preset", "huge"], "unknown preset"),
    (["--source", "synthetic:x"], "bad seeds"),
    (["--source", "replay:/nonexistent/dir"], "not found"),
    (["--source", "carla:1"], "bad source"),
    (["--frames", "2"], "--frames must be in 8.."),
    (["--source", "synthetic:1000"], "also a training drive"),
    (["--lr", "inf"], "--lr must be in (0, 1]"),
    (["--minutes", "nan"], "--minutes must be in"),
    (["--planning-epochs", "0"], "--planning-epochs must be in"),
])
def test_train_usage_errors_are_one_line(tmp_path, capsys, argv, message):
    rc = main(["train", "--preset", "tiny", "--out", str(tmp_path / "h.safetensors"), *argv])
    err = capsys.readouterr().err
    assert rc == 2 and message in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "h.safetensors").exists()


def test_train_out_must_be_safetensors(tmp_path, capsys):
    assert main(["train", "--preset", "tiny", "--out", str(tmp_path / "h.pth")]) == 2
    assert ".safetensors" in capsys.readouterr().err


def test_replay_drive_gives_the_synthetic_targets(tmp_path):
    from world.replay import write_replay
    from training.features import DriveSpec, read_drive
    src = SyntheticSource(seed=2)
    write_replay((src.frame_at(i) for i in range(60)), tmp_path)
    _, want = read_drive(DriveSpec("synthetic", "2", 60))
    frames, got = read_drive(DriveSpec("replay", str(tmp_path)))
    assert len(frames) == 60
    np.testing.assert_allclose(got[:35], want[:35], atol=1e-4)   # 35+: clamped to the end
    np.testing.assert_allclose(got[-1], 0.0, atol=1e-6)           # the route end stays put


def test_replay_without_poses_is_refused(tmp_path):
    from world.replay import write_replay
    from training.features import DriveSpec, TrainingDataError, read_drive
    f = SyntheticSource(seed=2).frame_at(0)
    f.truth = None
    write_replay([f], tmp_path)
    with pytest.raises(TrainingDataError, match="without a pose"):
        read_drive(DriveSpec("replay", str(tmp_path)))


def test_fold_input_norm_is_exact():
    from edge.model.dsdrive import mlp_head
    from training.fit import fold_input_norm, input_norm
    torch.manual_seed(0)
    head = mlp_head(16, 10)
    x = (torch.randn(32, 16) * torch.linspace(0.1, 30, 16) + 5).numpy()
    mean, std = input_norm(x)
    xt = torch.from_numpy(x)
    want = head((xt - mean) / std)
    fold_input_norm(head, mean, std)
    torch.testing.assert_close(head(xt), want, rtol=1e-4, atol=1e-4)


def _fake_drive(cfg, n=12, seed=0):
    """A drive of n random samples in one episode (Q-Former outputs and targets)."""
    from training.features import DriveSamples
    rng = np.random.default_rng(seed)
    return DriveSamples(
        bridge=rng.standard_normal((n, 4, cfg.qformer.hidden)).astype(np.float32),
        episode=np.zeros(n, np.int64), instructions=[[1, 2, 3]], notices=[[] for _ in range(n)],
        waypoints=rng.standard_normal((n, 5, 2)).astype(np.float32) * 3,
        end=rng.random(n) > 0.7, speed=np.ones(n, np.float32), frame=np.arange(n),
        answers=[""] * n)


def test_planning_fit_takes_its_fixed_steps_and_is_deterministic():
    """BridgeFitOptions.steps fixes the step count (epochs then do not matter), and the same
    options and seed give the same heads: the default recipe's figures do not move with
    the host's speed."""
    from dataclasses import replace
    from edge.config import TINY
    from edge.model.build import build_model
    from training.bridge import BridgeFitOptions, fit_bridge

    def fitted(opts):
        model, _ = build_model(TINY)
        steps = fit_bridge(model, [_fake_drive(TINY)], opts)
        return len(steps), model.waypoints_predictor[0].weight.detach().clone()

    opts = BridgeFitOptions(epochs=100.0, steps=7)
    n, w = fitted(opts)
    assert n == 7
    torch.testing.assert_close(fitted(opts)[1], w, rtol=0, atol=0)
    assert fitted(replace(opts, steps=None, epochs=2.0))[0] == 2 * 1     # one episode
    assert not torch.allclose(fitted(replace(opts, steps=8))[1], w)


def test_the_onnx_frame_encoder_matches_pytorch(tmp_path, tiny_model, tokenizer):
    """The feature cache's ONNX encoder (the default recipe's path, `encoder_onnx`) is
    exported from a real preprocessed frame and checked against PyTorch."""
    from training.features import _encoder
    frame = SyntheticSource(seed=0).frame_at(0)
    enc = _encoder(tiny_model, tokenizer, frame, tmp_path, True, lambda m: None)
    assert (tmp_path / "encoder" / "encoder.onnx").is_file() and enc is not None
