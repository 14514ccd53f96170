"""The bundle `quantize` writes (tiny): accepted by runtime.bundle.load_bundle, self-checking
through its golden set, and refused when any byte, file or the version is wrong."""
from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from edge.contract import MANIFEST, STAGES, sha256_file
from quantize.bundle_writer import BundleWriteError
from quantize.pipeline import QuantizeOptions, build_bundle
from quantize.precision import parse_precision
from runtime.bundle import load_bundle
from tests.test_bundle_loader import _refused
from tests.tiny_stages import ort_run

MANIFEST_KEYS = {"format", "version", "created", "preset", "model", "stages", "embeddings",
                 "tokenizer", "golden", "files", "versions", "weights", "accuracy", "build",
                 "target"}


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    out = tmp_path_factory.mktemp("bundles") / "tiny-int8"
    # x86-cpu with every stage fixed on onnxruntime: the same graphs on every host (the
    # OpenVINO stages: tests/test_backends.py)
    opts = QuantizeOptions(preset="tiny", precision=parse_precision("int8"), out=out,
                           eval_episodes=2, eval_frames=2, calib_frames=2, reason_tokens=4,
                           target="x86-cpu", backends=dict.fromkeys(STAGES, "onnxruntime"))
    return build_bundle(opts)


def _copy(built, tmp_path):
    dst = tmp_path / "bundle"
    shutil.copytree(built.out, dst)
    return dst


def test_manifest_follows_the_design_schema(built):
    m = json.loads((built.out / MANIFEST).read_text())
    assert set(m) == MANIFEST_KEYS
    assert len(m["build"]["key"]) == 16 and set(m["build"]["inputs"]) == {
        "options", "weights", "versions", "code"}
    assert (m["format"], m["version"], m["preset"]) == ("dsdrive-edge-bundle", 1, "tiny")
    assert set(m["stages"]) == set(STAGES)
    for name, st in m["stages"].items():
        assert set(st) == {"file", "precision", "backend", "quantization", "inputs", "outputs"}
        assert st["backend"] == "onnxruntime"
        assert st["file"] == f"{name}.onnx"
    assert m["stages"]["plan_heads"]["precision"] == "fp32"
    assert m["stages"]["backbone"]["quantization"]["passes"][0]["block_size"] == 32
    assert set(m["versions"]) == {"torch", "onnx", "onnxruntime", "openvino", "dsdrive_edge"}
    assert m["target"]["name"] == "x86-cpu" and m["target"]["measured_ms"] == {}
    assert m["target"]["fixed"] == dict.fromkeys(STAGES, "onnxruntime")
    assert set(m["golden"]["tolerance"]) == set(STAGES)
    v, d = m["model"]["backbone"]["vocab_size"], m["model"]["backbone"]["dim"]
    assert m["embeddings"] == {"file": "embed_tokens.npy", "dtype": "int8", "shape": [v, d],
                               "format": "Q8_0", "block_size": 32,
                               "scales": {"file": "embed_scales.npy", "dtype": "float16",
                                          "shape": [v, d // 32]}}
    assert m["weights"]["backbone"] == "untrained (seed 0)"
    assert "waypoint_error_m" in m["accuracy"] and "perplexity" in m["accuracy"]


def test_every_file_is_hashed_including_external_data(built):
    m = json.loads((built.out / MANIFEST).read_text())
    on_disk = {p.relative_to(built.out).as_posix() for p in built.out.rglob("*") if p.is_file()}
    assert set(m["files"]) == on_disk - {MANIFEST}
    assert any(f.endswith(".onnx.data") for f in m["files"])
    for rel, meta in m["files"].items():
        assert meta["sha256"] == sha256_file(built.out / rel)
        assert meta["bytes"] == (built.out / rel).stat().st_size


def test_loader_accepts_and_golden_outputs_reproduce(built):
    bundle = load_bundle(built.out)
    golden = np.load(bundle.golden_path)
    for name in STAGES:
        entry = bundle.stages[name]
        feeds = {t.name: golden[f"{name}.in.{t.name}"] for t in entry.inputs}
        for out, t in zip(ort_run(entry.path, feeds), entry.outputs):
            err = float(np.abs(out - golden[f"{name}.out.{t.name}"]).max())
            assert err <= bundle.tolerance[name], (name, t.name, err)


def _files(built):
    return sorted(json.loads((built.out / MANIFEST).read_text())["files"])


@pytest.mark.parametrize("index", range(13))
def test_one_changed_byte_in_any_file_is_refused(built, tmp_path, index):
    files = _files(built)
    if index >= len(files):
        pytest.skip(f"bundle has {len(files)} files")
    rel = files[index]
    dst = _copy(built, tmp_path)
    p = dst / rel
    data = bytearray(p.read_bytes())
    data[len(data) // 2] ^= 0x01
    p.write_bytes(bytes(data))
    _refused(dst, "sha256 mismatch", rel)


def test_bundle_has_at_most_thirteen_files(built):
    assert len(_files(built)) <= 13            # the parametrization above covers them all


def test_missing_file_and_unknown_version_are_refused(built, tmp_path):
    dst = _copy(built, tmp_path)
    (dst / "backbone.onnx.data").unlink()
    _refused(dst, "missing")
    dst2 = tmp_path / "v2"
    shutil.copytree(built.out, dst2)
    m = json.loads((dst2 / MANIFEST).read_text())
    m["version"] = 2
    (dst2 / MANIFEST).write_text(json.dumps(m))
    _refused(dst2, "version 2")


def test_writer_refuses_a_graph_that_disagrees_with_the_table(built, tmp_path):
    import onnx
    from edge.config import TINY
    from quantize.bundle_writer import StageArtifact, write_bundle
    b = load_bundle(built.out)
    arts = {n: StageArtifact(b.stages[n].path, b.stages[n].precision) for n in STAGES}
    bad = onnx.load(str(b.stages["plan_heads"].path))
    bad.graph.output[0].name = "wp"
    arts["plan_heads"] = StageArtifact(bad, "fp32")
    with pytest.raises(BundleWriteError, match="plan_heads: outputs .* of the graph disagree"):
        write_bundle(tmp_path / "x", cfg=TINY, stages=arts, embed_tokens=np.zeros((1, 1)),
                     tokenizer=b.tokenizer_path, golden={}, golden_tolerance={},
                     weights={}, accuracy={})
    assert not (tmp_path / "x").exists()


def test_cli_max_waypoint_error_fails_and_writes_nothing(tmp_path, capsys):
    from cli.main import main
    out = tmp_path / "b"
    code = main(["quantize", "--preset", "tiny", "--precision", "fp32", "--out", str(out),
                 "--eval-instructions", "1", "--eval-frames", "1", "--calib-frames", "1",
                 "--max-waypoint-error", "0", "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1
    assert err[-1].startswith("dsdrive-edge quantize: waypoint error p99")
    assert "exceeds --max-waypoint-error 0 m" in err[-1]
    assert not out.exists()
