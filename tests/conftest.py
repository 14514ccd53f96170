"""Shared fixtures: the tiny reference model, the SmolLM2 tokenizer, synthetic frames."""
from __future__ import annotations

import pytest


@pytest.fixture(autouse=True)
def _hermetic_home(tmp_path, monkeypatch):
    """Commands under test never touch the user's ~/.cache/dsdrive-edge."""
    monkeypatch.setenv("DSDRIVE_EDGE_HOME", str(tmp_path / "home"))


@pytest.fixture(scope="session")
def tokenizer():
    from edge.tokenizer import Tokenizer
    from edge.weights.gguf_llama import find_smollm2_gguf
    return Tokenizer.from_gguf(find_smollm2_gguf())


@pytest.fixture(scope="session")
def tiny_model():
    from edge.config import TINY
    from edge.model.build import build_model
    model, _ = build_model(TINY)
    return model


@pytest.fixture(scope="module")
def st():
    """The tiny preset's four stages, exported once per process (tests/tiny_stages.py)."""
    from tests.tiny_stages import tiny_stages
    return tiny_stages()


@pytest.fixture
def frames():
    """A deterministic stream of synthetic frames (call next() on it)."""
    from world.source import SyntheticSource
    return iter(SyntheticSource(seed=0))


@pytest.fixture(scope="session")
def tiny_fp32_bundle(tmp_path_factory):
    """The tiny preset exported at fp32 by the real quantize pipeline (seeded weights)."""
    from edge.contract import STAGES
    from quantize.pipeline import QuantizeOptions, build_bundle
    from quantize.precision import MIXES
    out = tmp_path_factory.mktemp("bundles") / "tiny-fp32"
    # Every stage on onnxruntime, fixed (not timed), so that the tests built on it see
    # the same bundle on every host; tests/test_backends.py builds the OpenVINO one.
    build_bundle(QuantizeOptions(preset="tiny", precision=MIXES["fp32"], out=out, eval_episodes=2,
                                 eval_frames=3, calib_frames=2, reason_tokens=8,
                                 target="x86-cpu", backends=dict.fromkeys(STAGES, "onnxruntime")))
    return out


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    """tests/test_bundle_loader.make_bundle's small valid bundle, one per test module."""
    from tests.test_bundle_loader import make_bundle
    with pytest.MonkeyPatch.context() as mp:       # versions() would import torch (3 s)
        mp.setattr("quantize.bundle_writer.versions", lambda: {"torch": "n/a"})
        return make_bundle(tmp_path_factory.mktemp("b") / "bundle")


@pytest.fixture
def bundle_dir(bundle, tmp_path):
    """A copy of `bundle` for a test to change."""
    import shutil
    dst = tmp_path / "bundle"
    shutil.copytree(bundle, dst, symlinks=True)
    return dst
