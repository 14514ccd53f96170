"""GPTQ (quantize/gptq.py, issue "int4 that meets its goals", calibrated 4-bit): the
grid is RTN's, the error spreading lowers the output error on correlated inputs, and the
MatMulNBits it writes computes x @ dequantized(q, scale, zero point)."""
from types import SimpleNamespace

import numpy as np
import onnx
import onnxruntime as ort
import pytest
from onnx import TensorProto, helper, numpy_helper

from quantize.gptq import Gptq, apply_gptq, gptq_matrix

K, N = 128, 48


def _graph(weights: dict[str, np.ndarray]) -> onnx.ModelProto:
    """x [rows, K] -> MatMul by each weight, outputs y0, y1, ..."""
    nodes = [helper.make_node("MatMul", ["x", w], [f"y{i}"], name=f"mm{i}")
             for i, w in enumerate(weights)]
    outs = [helper.make_tensor_value_info(f"y{i}", TensorProto.FLOAT, [None, N])
            for i in range(len(weights))]
    g = helper.make_graph(nodes, "g", [helper.make_tensor_value_info("x", TensorProto.FLOAT,
                                                                     [None, K])],
                          outs, [numpy_helper.from_array(v, k) for k, v in weights.items()])
    return helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])


def _rtn(w: np.ndarray) -> np.ndarray:
    """Asymmetric round to nearest, blocks of 32 along K, 0 in the range: w's grid [K, N]."""
    b = w.T.reshape(N, K // 32, 32).astype(np.float64)
    lo, hi = np.minimum(b.min(-1), 0)[..., None], np.maximum(b.max(-1), 0)[..., None]
    s = (hi - lo) / 15
    z = np.clip(np.round(-lo / s), 0, 15)
    return (s * (np.clip(np.round(b / s) + z, 0, 15) - z)).reshape(N, K).T


def _dequant(q, scale, zp) -> np.ndarray:
    return (scale * (q.astype(np.float64) - zp)).reshape(N, K).T


@pytest.fixture(scope="module")
def data():
    rng = np.random.default_rng(0)
    mix = rng.normal(size=(K, K)) * 0.1                     # correlated input features
    inputs = lambda rows: (rng.normal(size=(rows, K)) @ mix).astype(np.float32)
    return rng.normal(size=(K, N)).astype(np.float32), inputs


def test_identity_hessian_is_round_to_nearest(data):
    w, _ = data
    q, scale, zp = gptq_matrix(w.astype(np.float64), np.eye(K), Gptq(percdamp=0.0))
    assert np.abs(_dequant(q, scale, zp) - _rtn(w)).max() < 1e-5
    assert q.dtype == zp.dtype == np.uint8 and q.max() <= 15


def test_graph_computes_its_grid_and_beats_rtn(data):
    w, inputs = data
    feeds = [{"x": inputs(64)} for _ in range(8)]
    cfg = Gptq(accuracy_level=0)                             # fp32 compute: exact check
    model = apply_gptq(_graph({"w": w}), cfg, feeds)
    assert [n.op_type for n in model.graph.node] == ["MatMulNBits"]
    x = inputs(256)
    y = ort.InferenceSession(model.SerializeToString(),
                             providers=["CPUExecutionProvider"]).run(None, {"x": x})[0]
    h = sum(2.0 * f["x"].astype(np.float64).T @ f["x"] for f in feeds) / (64 * 8)
    grid = _dequant(*gptq_matrix(w.astype(np.float64), h, cfg))
    assert np.abs(y - x @ grid.astype(np.float32)).max() < 1e-3
    err_gptq = np.abs(y - x @ w).mean()
    err_rtn = np.abs(x @ _rtn(w).astype(np.float32) - x @ w).mean()
    assert err_gptq < 0.85 * err_rtn, (err_gptq, err_rtn)


def test_excluded_and_shared_weights_stay_fp32(data):
    w, inputs = data
    model = _graph({"keep_me": w, "quant": w * 0.5})
    model.graph.node.append(helper.make_node("MatMul", ["x", "keep_me"], ["y2"], name="mm2"))
    model.graph.output.append(helper.make_tensor_value_info("y2", TensorProto.FLOAT, [None, N]))
    out = apply_gptq(model, Gptq(exclude=("quant",)), [{"x": inputs(16)}])
    assert [n.op_type for n in out.graph.node] == ["MatMul"] * 3    # shared; excluded
    out = apply_gptq(_graph({"a": w, "b": w * 2}), Gptq(exclude=("b",)), [{"x": inputs(16)}])
    assert [n.op_type for n in out.graph.node] == ["MatMulNBits", "MatMul"]


def test_settings_name_the_method_and_calibration():
    s = Gptq(exclude=("x.*",)).settings(samples=80)
    assert s["method"].endswith("GPTQ)") and s["calibration"]["samples"] == 80
    assert s["exclude"] == ["x.*"] and s["block_size"] == 32


def test_backbone_int4_gptq_on_tiny(st):
    """--int4-method gptq: the tiny backbone (seeded, no checkpoint blocks) through the int4
    recipe's GPTQ pass on backbone_calibration's feeds; the graph is within int4's stated
    tolerance of PyTorch, the down projections 8-bit, the settings name the calibration."""
    from quantize.gptq import backbone_calibration
    from quantize.precision import INT4, TOLERANCE, QuantContext, quantize_stage
    from quantize.stages import run_torch
    from tests.tiny_stages import ort_run
    feeds = backbone_calibration(SimpleNamespace(cfg=st.cfg, model=st.model), st.tokenizer,
                                 drives=1, frames=2, text_frames=4, generated=2)
    assert all(f["embeds"].shape[1] <= 64 and f["past_len"][0] == 0 for f in feeds)
    dst = st.work / "q-gptq" / "backbone.onnx"
    settings = quantize_stage("backbone", "int4", st.paths["backbone"], dst,
                              QuantContext(calibration=lambda: iter(feeds), workdir=st.work),
                              int4_method="gptq")
    native, gptq, down = settings["passes"]
    assert native["checkpoint_weights"] == 0 and down["bits"] == 8
    assert gptq["method"].endswith("GPTQ)") and gptq["calibration"]["samples"] == len(feeds)
    assert gptq["matmuls"] > 0
    ref = run_torch(st.modules["backbone"], st.specs["backbone"], st.feeds["backbone"])
    out = ort_run(dst, st.feeds["backbone"])[0]
    want = ref["hidden"]
    assert 0 < np.abs(out - want).max() / np.abs(want).max() <= TOLERANCE[INT4]


def test_gptq_needs_no_feeds_when_nothing_is_left(data):
    """After the checkpoint's blocks took every weight, GPTQ asks for no calibration."""
    w, _ = data
    q = apply_gptq(_graph({"w": w}), Gptq(), [{"x": np.ones((4, K), np.float32)}])
    called = []
    ctx = SimpleNamespace(calibration=lambda: called.append(1) or [])
    model, settings = Gptq().apply(q, ctx, None)
    assert settings["matmuls"] == 0 and not called


def test_int4_method_is_checked():
    from quantize.precision import GPTQ_BACKBONE, PrecisionError, recipe_for
    from training.quantize_job import QuantizeRequest, RequestError, resolve
    assert recipe_for("backbone", "int4", "gptq") is GPTQ_BACKBONE
    assert recipe_for("reason", "int4", "gptq") is recipe_for("reason", "int4")
    with pytest.raises(PrecisionError, match="unknown int4 method 'awq'"):
        recipe_for("backbone", "int4", "awq")
    with pytest.raises(RequestError, match="--int4-method must be one of rtn, gptq"):
        resolve(QuantizeRequest(int4_method="awq"))
    opts, _ = resolve(QuantizeRequest(int4_method="gptq", heads="seeded"))
    assert opts.int4_method == "gptq"
