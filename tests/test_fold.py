"""quantize.fold: Conv -> BatchNormalization folded into the Conv, outputs unchanged."""
from __future__ import annotations

import numpy as np
import onnx
import onnxruntime as ort
import pytest
from onnx import TensorProto, helper, numpy_helper

from quantize.fold import fold_batchnorm

C_IN, C, HW = 3, 8, 10


def _bn(rng, name: str, x: str, y: str, inits: list, eps: float = 1e-3):
    """A BN with random statistics (a seeded model's are 1, 0, 0, 1: a fold of those
    would pass whatever the arithmetic)."""
    for part, v in (("scale", rng.uniform(0.5, 2, C)), ("bias", rng.normal(0, 1, C)),
                    ("mean", rng.normal(0, 1, C)), ("var", rng.uniform(0.2, 3, C))):
        inits.append(numpy_helper.from_array(v.astype(np.float32), f"{name}.{part}"))
    return helper.make_node("BatchNormalization", [x] + [f"{name}.{p}" for p in
                            ("scale", "bias", "mean", "var")], [y], epsilon=eps)


def _model(same_bn_on_shared_weight: bool = True) -> onnx.ModelProto:
    """a -> Conv(w1, b1) -> BN -> Relu -> Conv(w2) -> Relu -> BN -> out_a;
    b -> Conv(w1, b1) -> BN' -> out_b, w1 shared with a's first Conv (as the ResNet's
    front and side batches share theirs); BN' is a's BN unless told otherwise."""
    rng = np.random.default_rng(0)
    inits = [numpy_helper.from_array(rng.normal(0, 0.3, (C, C_IN, 3, 3)).astype(np.float32), "w1"),
             numpy_helper.from_array(rng.normal(0, 0.3, C).astype(np.float32), "b1"),
             numpy_helper.from_array(rng.normal(0, 0.3, (C, C, 3, 3)).astype(np.float32), "w2")]
    nodes = [helper.make_node("Conv", ["a", "w1", "b1"], ["c1"], pads=[1, 1, 1, 1]),
             _bn(rng, "bn1", "c1", "n1", inits),
             helper.make_node("Relu", ["n1"], ["r1"]),
             helper.make_node("Conv", ["r1", "w2"], ["c2"], pads=[1, 1, 1, 1]),
             helper.make_node("Relu", ["c2"], ["r2"]),
             _bn(rng, "bn2", "r2", "out_a", inits),
             helper.make_node("Conv", ["b", "w1", "b1"], ["c3"], pads=[1, 1, 1, 1])]
    if same_bn_on_shared_weight:
        nodes.append(helper.make_node("BatchNormalization",
                                      ["c3", "bn1.scale", "bn1.bias", "bn1.mean", "bn1.var"],
                                      ["out_b"], epsilon=1e-3))
    else:
        nodes.append(_bn(rng, "bn3", "c3", "out_b", inits))
    io = lambda n: helper.make_tensor_value_info(n, TensorProto.FLOAT, [2, C, HW, HW])
    graph = helper.make_graph(nodes, "g", [helper.make_tensor_value_info(n, TensorProto.FLOAT,
                                                                         [2, C_IN, HW, HW])
                                           for n in ("a", "b")],
                              [io("out_a"), io("out_b")], inits)
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])


def _run(model: onnx.ModelProto, feeds) -> list[np.ndarray]:
    return ort.InferenceSession(model.SerializeToString(),
                                providers=["CPUExecutionProvider"]).run(None, feeds)


def _feeds():
    rng = np.random.default_rng(1)
    return {n: rng.normal(0, 1, (2, C_IN, HW, HW)).astype(np.float32) for n in ("a", "b")}


def _ops(model) -> list[str]:
    return [n.op_type for n in model.graph.node]


@pytest.mark.parametrize("same_bn, folded, left, atol", [
    # a's first pair and b's fold, on the shared w1; the BN behind the ReLU stays: its
    # shift cannot move into either Conv
    (True, 2, 1, 2e-5),
    (False, 0, 3, 1e-6),        # a shared weight with different BNs is left alone
], ids=["conv-bn pairs fold", "shared weight with different bns"])
def test_conv_bn_pairs_fold_and_the_outputs_stay(same_bn, folded, left, atol):
    model, feeds = _model(same_bn_on_shared_weight=same_bn), _feeds()
    want = _run(model, feeds)
    assert fold_batchnorm(model) == folded
    onnx.checker.check_model(model)
    assert _ops(model).count("BatchNormalization") == left
    for got, ref in zip(_run(model, feeds), want):
        np.testing.assert_allclose(got, ref, rtol=0, atol=atol)
