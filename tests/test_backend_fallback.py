"""An optional backend that fails costs a warning, not the build (issue "a fresh machine
runs the demo"): where OpenVINO cannot convert, load, run, measure or match PyTorch on a
stage, quantize keeps onnxruntime for it, prints one line naming the stage, the backend and
the reason, records the fallback in the manifest and the accuracy report, and exits 0.
Only a stage that --backend fixes on OpenVINO fails, with rc 2 and one line."""
from __future__ import annotations

import json

import numpy as np
import pytest

from cli.main import main

pytest.importorskip("openvino")

BROKEN = "simulated: this OpenVINO cannot compile the graph"


@pytest.fixture
def broken_openvino(monkeypatch):
    """OpenVINO installed but failing every compile, as the bf16 scatter did."""
    from runtime import ov_backend

    def fail(self, *a, **k):
        raise ov_backend.OpenVinoError(BROKEN)
    monkeypatch.setattr(ov_backend.OvRunner, "__init__", fail)


def test_quantize_keeps_onnxruntime_where_openvino_fails(tmp_path, capsys, broken_openvino):
    out = tmp_path / "tiny"
    rc = main(["quantize", "--preset", "tiny", "--target", "x86-cpu", "--out", str(out),
               "--eval-instructions", "1", "--eval-frames", "2", "--calib-frames", "2"])
    text = capsys.readouterr()
    assert rc == 0, text.err
    assert "Traceback" not in text.out + text.err
    m = json.loads((out / "manifest.json").read_text())
    fell = m["target"]["fallbacks"]
    assert set(fell) == {"encoder", "backbone", "reason"}             # each OpenVINO graph
    assert all(BROKEN in why for why in fell.values())
    assert all(st["backend"] == "onnxruntime" for st in m["stages"].values())
    assert m["accuracy"]["backend_fallbacks"] == fell
    for name in fell:                       # one line each, naming stage, backend, reason
        lines = [l for l in text.err.splitlines() if f"{name}: OpenVINO failed" in l]
        assert lines and BROKEN in lines[0], name


def test_a_fixed_openvino_stage_that_fails_is_an_error(tmp_path, capsys, broken_openvino):
    out = tmp_path / "tiny"
    rc = main(["quantize", "--preset", "tiny", "--target", "x86-cpu", "--out", str(out),
               "--backend", "encoder=openvino", "--eval-instructions", "1", "--eval-frames",
               "2", "--calib-frames", "2"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1
    assert "--backend encoder=openvino" in err[0] and BROKEN in err[0]
    assert not (out / "manifest.json").exists()


def test_an_openvino_graph_that_computes_garbage_is_not_shipped():
    from quantize.target import accurate_enough
    torch_out = {"frame_tokens": np.ones((1, 4, 8), np.float32)}
    assert accurate_enough({"onnxruntime": 0.01, "openvino": 0.015}, torch_out) is None
    why = accurate_enough({"onnxruntime": 0.01, "openvino": 3.0}, torch_out)
    assert why and "off PyTorch's by 3" in why
    assert accurate_enough({"onnxruntime": 0.01, "openvino": float("nan")}, torch_out)


def test_an_encoder_too_far_off_at_bf16_is_rebuilt_at_f32(tmp_path, monkeypatch):
    """On a BF16 CPU the encoder's OpenVINO candidate computes at bf16; where that is off
    PyTorch by more than the rule allows (0.59 against onnxruntime's 0.23 on the AVX-512
    BF16 EPYC), quantize builds it again at f32 instead of dropping OpenVINO, and the
    target record says why bf16 was refused. Here the CPU's BF16 and the first accuracy
    are simulated, so the test runs on every host."""
    from quantize import target
    from runtime import ov_backend
    monkeypatch.setattr(ov_backend, "bf16_supported", lambda: True)
    real, calls = target._accuracy, []

    def first_bf16_off(spec, cands, *a):
        err = real(spec, cands, *a)
        calls.append(cands[1].settings["inference_precision"])
        return dict(err, openvino=99.0) if len(calls) == 1 else err
    monkeypatch.setattr(target, "_accuracy", first_bf16_off)
    out = tmp_path / "tiny"
    rc = main(["quantize", "--preset", "tiny", "--target", "x86-cpu", "--out", str(out),
               "--backend", "encoder=openvino", "--eval-instructions", "1",
               "--eval-frames", "2", "--calib-frames", "2"])
    assert rc == 0
    m = json.loads((out / "manifest.json").read_text())
    assert calls[:2] == ["bf16", "f32"]
    assert "off PyTorch's by 99" in m["target"]["bf16_refused"]["encoder"]
    enc = m["stages"]["encoder"]
    assert enc["backend"] == "openvino" and enc["quantization"]["inference_precision"] == "f32"
    assert "encoder" not in m["target"]["fallbacks"]
