"""The default bundle's trained heads (training.default) and `quantize --reuse`.

A tiny recipe stands in for smol's (same code path, seconds instead of minutes): the first
quantize trains the heads into the home and builds with them, a second quantize reuses
both the heads and (with --reuse) the bundle, and a changed recipe or option rebuilds.
"""
from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import pytest

from cli.main import main
from training import default
from training.fit import FitOptions
from training.train import TrainOptions

TINY_RECIPE = TrainOptions(preset="tiny", sources=["synthetic:0"], holdout=["synthetic:1000"],
                           frames=24, answers=1, threads=1,
                           fit=FitOptions(steps=6, batch=4))


@pytest.fixture
def tiny_recipe(tmp_path, monkeypatch):
    monkeypatch.setenv("DSDRIVE_EDGE_HOME", str(tmp_path / "home"))
    monkeypatch.setitem(default.RECIPES, "tiny", TINY_RECIPE)
    trained = []
    real = default.train
    monkeypatch.setattr(default, "train", lambda *a, **k: trained.append(1) or real(*a, **k))
    return trained


def _quantize(out: Path, *extra: str) -> int:
    return main(["quantize", "--preset", "tiny", "--precision", "fp32", "--eval-frames", "2",
                 "--eval-instructions", "1", "--calib-frames", "2", "--out", str(out), *extra])


def test_recipe_key_follows_the_options_not_the_output():
    k = default.recipe_key(TINY_RECIPE)
    assert k == default.recipe_key(replace(TINY_RECIPE, out=Path("/elsewhere.safetensors")))
    assert k != default.recipe_key(replace(TINY_RECIPE, frames=25))
    assert k != default.recipe_key(replace(TINY_RECIPE, fit=replace(TINY_RECIPE.fit, steps=7)))


def test_presets_without_a_recipe_keep_seeded_heads(tmp_path, monkeypatch):
    monkeypatch.setenv("DSDRIVE_EDGE_HOME", str(tmp_path))
    assert "tiny" not in default.RECIPES and "smol" in default.RECIPES
    assert default.default_heads("tiny") is None


def test_quantize_trains_once_then_reuses_heads_and_bundle(tiny_recipe, tmp_path, capsys):
    out = tmp_path / "bundle"
    assert _quantize(out, "--reuse") == 0
    assert tiny_recipe == [1]                       # trained once, for this home
    heads = default.default_heads_path("tiny")
    assert default.stored_recipe(heads) == default.recipe_key(TINY_RECIPE)
    manifest = json.loads((out / "manifest.json").read_text())
    assert "trained on synthetic:0" in manifest["weights"]["reasoning"]
    assert "waypoints_predictor" in manifest["weights"]["qformer_and_heads"]
    key = manifest["build"]["key"]
    assert key and manifest["build"]["inputs"]["weights"]["lmdrive"].startswith(str(heads))
    capsys.readouterr()

    stamp = (out / "manifest.json").stat().st_mtime_ns
    assert _quantize(out, "--reuse") == 0
    assert "is up to date" in capsys.readouterr().out
    assert tiny_recipe == [1] and (out / "manifest.json").stat().st_mtime_ns == stamp

    assert _quantize(out, "--reuse", "--eval-frames", "3") == 0     # another option: rebuilt
    assert tiny_recipe == [1]
    assert json.loads((out / "manifest.json").read_text())["build"]["key"] != key


def test_a_changed_recipe_retrains(tiny_recipe, tmp_path, monkeypatch):
    assert default.default_heads("tiny")[1] is not None
    assert default.default_heads("tiny")[1] is None                 # reused
    monkeypatch.setitem(default.RECIPES, "tiny",
                        replace(TINY_RECIPE, fit=replace(TINY_RECIPE.fit, steps=5)))
    assert default.default_heads("tiny")[1] is not None
    assert tiny_recipe == [1, 1]


def test_seeded_heads_skip_training_and_reuse_rebuilds_a_bad_bundle(tiny_recipe, tmp_path,
                                                                    capsys):
    out = tmp_path / "bundle"
    assert _quantize(out, "--heads", "seeded") == 0
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["weights"]["qformer_and_heads"].startswith("untrained")
    assert tiny_recipe == []
    onnx = next(out.glob("*.onnx"))
    onnx.write_bytes(onnx.read_bytes()[:-1] + b"\0")                # hash no longer matches
    capsys.readouterr()
    assert _quantize(out, "--heads", "seeded", "--reuse") == 0
    assert "up to date" not in capsys.readouterr().out
    from runtime.bundle import load_bundle
    load_bundle(out)                                                  # whole again
