"""Fold BatchNormalization into the convolution before it (export, before quantization).

At inference BN is a per-channel affine map, y = a * x + b with a = gamma / sqrt(var + eps)
and b = beta - a * mean. When its input is a Conv's output read by nothing else, the map
moves into that Conv: W'[o] = a[o] * W[o], bias'[o] = a[o] * bias[o] + b[o]. The graph
then has one node less per pair, and - what matters - the int8 passes see the folded
weights: a BN left behind a quantized Conv runs in fp32 between a DequantizeLinear and
the next QuantizeLinear (onnxruntime folds Conv+BN only in float graphs, OpenVINO only
before its own quantization).

The vision encoder has 110 Conv -> BN pairs (ResNet-50d) and 20 Conv -> Relu -> BN
(PointPillars' conv backbone, MODEL_SPEC section 3). The second kind is left alone: with a
ReLU between, the shift b cannot move into the Conv, and zero padding stops it moving
into the next one. The pipeline's fp32 parity check against PyTorch holds the rewrite.
"""
from __future__ import annotations

import collections

import numpy as np
import onnx
from onnx import numpy_helper

from quantize.fuse import _Graph, set_nodes


def _bn_params(g: _Graph, bn) -> tuple[np.ndarray, np.ndarray] | None:
    """(a [C], b [C]) of an inference-mode BN with constant parameters, else None."""
    if len(bn.input) != 5 or len(bn.output) != 1:
        return None                          # training mode (running stats as outputs)
    vals = [g.const(n) for n in bn.input[1:]]
    if any(v is None for v in vals):
        return None
    gamma, beta, mean, var = (v.astype(np.float64) for v in vals)
    eps = next((a.f for a in bn.attribute if a.name == "epsilon"), 1e-5)
    a = gamma / np.sqrt(var + eps)
    return a, beta - a * mean


def fold_batchnorm(model: onnx.ModelProto) -> int:
    """Fold each Conv -> BatchNormalization pair in model.graph in place; returns the count.

    A weight shared by several Convs (the ResNet runs the front view and the side views
    as two batches) is folded once, when every Conv reading it feeds a BN with the same
    parameters. Needs the weights in memory: a Conv whose weight is not a constant
    initializer is skipped.
    """
    graph = model.graph
    g = _Graph(graph)
    init = {t.name: t for t in graph.initializer}
    uses = collections.Counter(i for n in graph.node for i in n.input)
    outputs = {o.name for o in graph.output}
    pairs = collections.defaultdict(list)           # conv weight name -> [(conv, bn, a, b)]
    for bn in graph.node:
        conv = g.node(bn.input[0], "Conv") if bn.op_type == "BatchNormalization" else None
        params = _bn_params(g, bn) if conv is not None else None
        if params is None or uses[bn.input[0]] != 1 or bn.input[0] in outputs:
            continue
        pairs[conv.input[1]].append((conv, bn, *params))
    drop = set()
    for wname, group in pairs.items():
        if wname not in init or g.const(wname) is None or uses[wname] != len(group):
            continue
        convs = [c for c, *_ in group]
        biases = {c.input[2] if len(c.input) > 2 else "" for c in convs}
        a, b = group[0][2], group[0][3]
        if len(biases) != 1 or not all(np.array_equal(a, x) and np.array_equal(b, y)
                                       for *_, x, y in group):
            continue
        bias_name = biases.pop()
        if bias_name and (bias_name not in init or uses[bias_name] != len(group)):
            continue
        _fold_into(graph, init, wname, bias_name, convs, a, b)
        for conv, bn, *_ in group:
            conv.output[0] = bn.output[0]           # the Conv now writes what the BN wrote
            drop.add(id(bn))
    set_nodes(graph, [n for n in graph.node if id(n) not in drop])
    return len(drop)


def _fold_into(graph, init, wname: str, bias_name: str, convs, a, b) -> None:
    """W[o] *= a[o]; bias[o] = a[o] * bias[o] + b[o] (a new bias when the Convs had none)."""
    w = numpy_helper.to_array(init[wname])
    w2 = (w.astype(np.float64) * a.reshape(-1, *[1] * (w.ndim - 1))).astype(w.dtype)
    init[wname].CopyFrom(numpy_helper.from_array(w2, wname))
    bias = numpy_helper.to_array(init[bias_name]).astype(np.float64) if bias_name else 0.0
    b2 = (a * bias + b).astype(w.dtype)
    if bias_name:
        init[bias_name].CopyFrom(numpy_helper.from_array(b2, bias_name))
        return
    bias_name = wname + ".bn_bias"
    graph.initializer.append(numpy_helper.from_array(b2, bias_name))
    for conv in convs:
        while len(conv.input) < 3:
            conv.input.append("")
        conv.input[2] = bias_name
