"""Graph rewrites after export: unmasked attention -> com.microsoft.MultiHeadAttention.

torch.onnx (dynamo, opset 18) decomposes `F.scaled_dot_product_attention` into

    q [B,Lq,D] -> Reshape [B,Lq,H,hd] -> Transpose(0,2,1,3) -> Mul(s) --.
                                                                     MatMul -> Softmax -> MatMul -> Transpose(0,2,1,3) -> Reshape [B,Lq,D]
    k [B,Lk,D] -> Reshape -> Transpose -> Reshape -> Transpose -> Reshape -> Mul(s) --'      |
    v [B,Lk,D] -> Reshape -> Transpose -----------------------------------------------------'

(s = hd^-1/4 on each side). On the vision encoder's decoder that materialises the
[B, H, 2506, 2506] scores (200 MB fp32 per layer) and their softmax. onnxruntime's fused
CPU kernel computes the same attention in tiles, so the scores never reach memory.
Measured with `python bench/compare.py --preset smol` before and after (2 threads, quiet
host): int8 encoder 345 -> 265 ms per frame, the int8 loop's peak resident set 1280 ->
887 MB; the fp32 encoder stays 1.6e-6 from PyTorch (the manifest's fp32 parity).

Only this exact pattern is rewritten: a mask (an Add or Where before the Softmax, as in
the Q-Former and the cached decoder stages), another scale or another layout leaves the
attention as it is. The pipeline's fp32 parity check against PyTorch holds the result.
"""
from __future__ import annotations

import collections
import math

import onnx
from onnx import helper, numpy_helper

MS_DOMAIN = "com.microsoft"
K_CHAIN = ("Mul", "Reshape", "Transpose", "Reshape", "Transpose", "Reshape")


class _Graph:
    def __init__(self, g: onnx.GraphProto):
        self.producer = {o: n for n in g.node for o in n.output}
        self.consumers = collections.defaultdict(list)
        for n in g.node:
            for i in n.input:
                self.consumers[i].append(n)
        self.init = {t.name: t for t in g.initializer}
        for n in g.node:                               # Constant nodes count as initializers
            if n.op_type == "Constant" and n.attribute and n.attribute[0].name == "value":
                self.init.setdefault(n.output[0], n.attribute[0].t)

    def const(self, name: str):
        t = self.init.get(name)
        return None if t is None or t.data_location == onnx.TensorProto.EXTERNAL \
            else numpy_helper.to_array(t)

    def node(self, tensor: str, op: str):
        n = self.producer.get(tensor)
        return n if n is not None and n.op_type == op else None

    def only_consumer(self, tensor: str, op: str):
        c = self.consumers.get(tensor, [])
        return c[0] if len(c) == 1 and c[0].op_type == op else None


def set_nodes(graph: onnx.GraphProto, nodes, drop=None) -> None:
    """Make `nodes` the graph's node list, then remove the initializers that no node or
    graph output reads (only those named in `drop`, when given)."""
    del graph.node[:]
    graph.node.extend(nodes)
    used = {i for n in graph.node for i in n.input} | {o.name for o in graph.output}
    keep = [t for t in graph.initializer
            if t.name in used or drop is not None and t.name not in drop]
    del graph.initializer[:]
    graph.initializer.extend(keep)


def _perm(node) -> list[int] | None:
    return next((list(a.ints) for a in node.attribute if a.name == "perm"), None)


def _scale(g: _Graph, mul) -> float | None:
    """The scalar constant of Mul(x, c), or None."""
    c = g.const(mul.input[1])
    return float(c.reshape(-1)[0]) if c is not None and c.size == 1 else None


def _match(g: _Graph, softmax):
    """(q, k, v, heads, output tensor, its shape [B, Lq, D]) for one unmasked SDPA ending
    at `softmax`, or None."""
    axis = next((a.i for a in softmax.attribute if a.name == "axis"), -1)
    qk = g.node(softmax.input[0], "MatMul")
    av = g.only_consumer(softmax.output[0], "MatMul")
    if axis not in (-1, 3) or qk is None or av is None or av.input[0] != softmax.output[0]:
        return None
    q_mul = g.node(qk.input[0], "Mul")
    q_tr = q_mul and g.node(q_mul.input[0], "Transpose")
    q_rs = q_tr and g.node(q_tr.input[0], "Reshape")
    if q_rs is None or _perm(q_tr) != [0, 2, 1, 3]:
        return None
    shape = g.const(q_rs.input[1])                      # [B, Lq, H, hd]
    if shape is None or shape.size != 4 or shape[2] <= 0 or shape[3] <= 0:
        return None
    heads, hd = int(shape[2]), int(shape[3])
    k, k_mul = qk.input[1], g.node(qk.input[1], "Mul")
    for op in K_CHAIN:
        n = g.node(k, op)
        if n is None:
            return None
        k = n.input[0]
    s_q, s_k = _scale(g, q_mul), k_mul and _scale(g, k_mul)
    if s_q is None or s_k is None or not math.isclose(s_q * s_k, hd ** -0.5, rel_tol=1e-5):
        return None
    v_tr = g.node(av.input[1], "Transpose")
    v_rs = v_tr and g.node(v_tr.input[0], "Reshape")
    o_tr = g.only_consumer(av.output[0], "Transpose")
    o_rs = o_tr and g.only_consumer(o_tr.output[0], "Reshape")
    if v_rs is None or _perm(v_tr) != [0, 2, 1, 3] or o_rs is None or _perm(o_tr) != [0, 2, 1, 3]:
        return None
    return q_rs.input[0], k, v_rs.input[0], heads, o_rs.output[0], [int(shape[0]), int(shape[1]), heads * hd]


def fuse_attention(model: onnx.ModelProto) -> int:
    """Rewrite every matching attention in place; returns how many were fused."""
    g = _Graph(model.graph)
    outs = []
    for sm in [n for n in model.graph.node if n.op_type == "Softmax"]:
        m = _match(g, sm)
        if m is None:
            continue
        q, k, v, heads, out, shape = m
        outs.append((out, shape))
        # The fused node takes the place of the final Reshape: q, k and v come before it in
        # the graph's (topological) order, so the order stays valid.
        g.producer[out].CopyFrom(helper.make_node(
            "MultiHeadAttention", [q, k, v], [out], domain=MS_DOMAIN, num_heads=heads,
            name=f"{sm.name.rsplit('/', 1)[0]}/MultiHeadAttention"))
    if not outs:
        return 0
    live, kept = {o.name for o in model.graph.output}, []
    for n in reversed(model.graph.node):                   # drop what only the old paths used
        if live & set(n.output):
            kept.append(n)
            live |= set(n.input)
    set_nodes(model.graph, reversed(kept))
    produced = {o for n in kept for o in n.output}
    fused_out = {o for o, _ in outs}
    info = [v for v in model.graph.value_info if v.name in produced and v.name not in fused_out]
    # onnx's shape inference does not know the com.microsoft op: state its output so that
    # inference (and onnxruntime.quantization, which relies on it) carries on past it
    info += [helper.make_tensor_value_info(o, onnx.TensorProto.FLOAT, shape) for o, shape in outs]
    del model.graph.value_info[:]
    model.graph.value_info.extend(info)
    if not any(o.domain == MS_DOMAIN for o in model.opset_import):
        model.opset_import.append(helper.make_opsetid(MS_DOMAIN, 1))
    return len(outs)
