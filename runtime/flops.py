"""Work per ONNX graph, counted from the graph alone (no torch; `onnx` is imported lazily).

`count_graph(model_or_path, input_shapes)` sets the given concrete shapes on the graph
inputs, infers every other shape, and counts:

- **flops**: 2 per multiply-accumulate for MatMul, Gemm, Conv, ConvTranspose and their
  quantized forms (MatMulInteger, QLinearMatMul, ConvInteger, QLinearConv, QGemm,
  DynamicQuantizeMatMul, MatMulIntegerToFloat, FusedMatMul, FusedConv, MatMulNBits) and
  for attention (QK^T and AV of Attention, MultiHeadAttention, GroupQueryAttention) plus
  1 per score for its softmax; a bias add is 1 per output element. Elementwise,
  activation, normalisation, softmax and (de)quantize ops count 1 per output element
  whatever their true cost (a LayerNorm is nearer 8): a stated convention, small next to
  the matrix work. Reductions count 1 per input element, pooling 1 per output element per
  kernel tap, data movement (Reshape, Transpose, Gather, Concat, Cast, Slice, ...) 0.
  GroupQueryAttention over a shared fixed-size KV buffer is counted over the whole
  buffer (an upper bound: the graph alone does not say how much of it is filled).
- **flops_by_precision**: the same flops split by the arithmetic they run in: 'int8'
  (the integer ops, and float MatMul/Conv/Gemm whose two operands both come from
  DequantizeLinear of 8-bit data, i.e. QDQ that onnxruntime fuses), 'int4' (MatMulNBits
  with bits <= 4, QDQ of 4-bit data), else 'fp16' (float16/bfloat16 outputs) or 'fp32'.
- **weight_bytes**: the storage of every initializer (and Constant node value) a node
  references, each counted once, from dims and dtype (4-bit types packed two a byte).
  External data is never read: sizes come from the tensor metadata. For MatMulNBits this
  is the packed weights + scales + zero points (+ bias), as stored.
- **weight_bytes_read**: weight_bytes, except that a table only ever read by Gather (an
  embedding) counts the rows gathered, not the whole table.
- **activation_bytes**: the graph inputs plus every node output, each once (the write;
  the read is assumed to come from cache or to be fused), from the inferred shapes.
  Views (Reshape, Squeeze, Unsqueeze, Flatten, Identity) and Shape/Size/Constant add none.
- **node_count**: nodes that do work (views and shape-only nodes excluded), for a
  per-node overhead in the projection.
- **uncounted**: "name (op): reason" for every node whose work or output could not be
  counted (a shape unknown after inference, a subgraph, an op with no rule). A non-empty
  list means the totals are lower bounds.

Shapes: onnx.shape_inference first; when the graph holds ops that onnx cannot infer (the
com.microsoft domain) and shapes are missing, onnxruntime's symbolic shape inference is
tried (it knows those ops). Inference runs on a skeleton of the model whose large
initializers carry dims but no data, so memory stays near the graph's own size.
"""
from __future__ import annotations

import contextlib
import functools
import math
import os
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Sequence

_STRIP_BYTES = 64 * 1024     # initializers above this lose their data in the skeleton


def _onnx():
    try:
        import onnx
    except ImportError:
        raise ImportError("counting graph work needs the 'onnx' package "
                          "(pip install onnx; it is part of the export extra)") from None
    return onnx


@dataclass(frozen=True)
class OpCost:
    count: int = 0
    flops: int = 0
    weight_bytes: int = 0
    activation_bytes: int = 0


@dataclass(frozen=True)
class GraphCost:
    flops: int
    weight_bytes: int
    activation_bytes: int
    per_op: dict[str, OpCost]                 # by op type
    flops_by_precision: dict[str, int] = field(default_factory=dict)
    weight_bytes_read: int = 0
    node_count: int = 0
    uncounted: tuple[str, ...] = ()

    @property
    def bytes_moved(self) -> int:
        """DRAM traffic the roofline uses: weights read + activations written."""
        return self.weight_bytes_read + self.activation_bytes

    def to_dict(self) -> dict:
        return {"flops": self.flops, "weight_bytes": self.weight_bytes,
                "weight_bytes_read": self.weight_bytes_read,
                "activation_bytes": self.activation_bytes, "bytes_moved": self.bytes_moved,
                "node_count": self.node_count,
                "flops_by_precision": dict(self.flops_by_precision),
                "per_op": {k: vars(v).copy() for k, v in sorted(self.per_op.items())},
                "uncounted": list(self.uncounted)}


# ---- tensor sizes ----------------------------------------------------------------------

def _bits_table() -> dict[int, int]:
    TP = _onnx().TensorProto
    names = {"FLOAT": 32, "UINT8": 8, "INT8": 8, "UINT16": 16, "INT16": 16, "INT32": 32,
             "INT64": 64, "BOOL": 8, "FLOAT16": 16, "DOUBLE": 64, "UINT32": 32, "UINT64": 64,
             "COMPLEX64": 64, "COMPLEX128": 128, "BFLOAT16": 16, "FLOAT8E4M3FN": 8,
             "FLOAT8E4M3FNUZ": 8, "FLOAT8E5M2": 8, "FLOAT8E5M2FNUZ": 8, "FLOAT8E8M0": 8,
             "UINT4": 4, "INT4": 4, "FLOAT4E2M1": 4, "UINT2": 2, "INT2": 2}
    return {getattr(TP, n): b for n, b in names.items() if hasattr(TP, n)}


def _nbytes(dims: Sequence[int], elem_type: int, bits: Mapping[int, int]) -> int | None:
    b = bits.get(elem_type)
    return None if b is None else (math.prod(dims) * b + 7) // 8


def tensor_nbytes(t) -> int:
    """Storage of a TensorProto from dims and dtype (never reads external data)."""
    n = _nbytes(t.dims, t.data_type, _bits_table())
    return n if n is not None else sum(len(s) for s in t.string_data)


# ---- loading and shapes ----------------------------------------------------------------

def _load(model_or_path):
    """(ModelProto, directory its external data is relative to, or None)."""
    onnx = _onnx()
    if isinstance(model_or_path, (str, os.PathLike)):
        path = os.fspath(model_or_path)
        return onnx.load(path, load_external_data=False), os.path.dirname(os.path.abspath(path))
    if isinstance(model_or_path, onnx.ModelProto):
        return model_or_path, None
    raise TypeError(f"count_graph takes an onnx.ModelProto or a path, got {type(model_or_path).__name__}")


def _small_external(t, base_dir: str | None):
    """A copy of small external integer tensor `t` with its data read (shape inference may
    need a Reshape target or Slice bounds), or None (not such a tensor, or no data file)."""
    onnx = _onnx()
    if base_dir is None or t.data_type not in (onnx.TensorProto.INT64, onnx.TensorProto.INT32):
        return None
    from onnx.external_data_helper import load_external_data_for_tensor
    c = onnx.TensorProto()
    c.CopyFrom(t)
    try:
        load_external_data_for_tensor(c, base_dir)
    except (OSError, ValueError, onnx.checker.ValidationError):
        return None
    c.data_location = onnx.TensorProto.DEFAULT
    del c.external_data[:]
    return c


def _skeleton(model, input_shapes: Mapping[str, Sequence[int]] | None, base_dir: str | None = None):
    """A copy of `model` with big initializers emptied and the graph inputs made concrete.

    Inline initializers up to 64 KiB keep their data, small external integer ones are read
    when their file is there; all others keep dims and dtype only.
    """
    onnx = _onnx()
    g = model.graph
    sk = onnx.ModelProto()
    sk.ir_version = model.ir_version
    sk.opset_import.extend(model.opset_import)
    sg = sk.graph
    sg.name = g.name
    sg.node.extend(g.node)
    sg.input.extend(g.input)
    sg.output.extend(g.output)
    sg.value_info.extend(g.value_info)
    for t in g.initializer:
        if tensor_nbytes(t) <= _STRIP_BYTES:
            if t.data_location != onnx.TensorProto.EXTERNAL:
                sg.initializer.add().CopyFrom(t)
                continue
            loaded = _small_external(t, base_dir)
            if loaded is not None:
                sg.initializer.append(loaded)
                continue
        s = sg.initializer.add()
        s.name, s.data_type = t.name, t.data_type
        s.dims.extend(t.dims)
        s.data_location = onnx.TensorProto.EXTERNAL
        entry = s.external_data.add()
        entry.key, entry.value = "location", "__stripped_by_dsdrive_edge__"

    init_names = {t.name for t in g.initializer}
    graph_inputs = {i.name: i for i in sg.input if i.name not in init_names}
    given = dict(input_shapes or {})
    unknown = [n for n in given if n not in graph_inputs]
    if unknown:
        raise ValueError(f"input_shapes names {unknown[0]!r}, not a graph input; "
                         f"inputs: {', '.join(graph_inputs)}")
    for name, vi in graph_inputs.items():
        shape = vi.type.tensor_type.shape
        if name in given:
            dims = tuple(given[name])
            if any(not isinstance(d, int) or isinstance(d, bool) or d < 0 for d in dims):
                raise ValueError(f"input_shapes[{name!r}] must be non-negative ints, got {dims}")
            if len(shape.dim) and len(shape.dim) != len(dims):
                raise ValueError(f"input {name!r} has rank {len(shape.dim)}, "
                                 f"input_shapes gives {dims}")
            del shape.dim[:]
            for d in dims:
                shape.dim.add().dim_value = d
        elif not all(d.HasField("dim_value") for d in shape.dim):
            sym = [d.dim_value if d.HasField("dim_value") else (d.dim_param or "?") for d in shape.dim]
            raise ValueError(f"input {name!r} has symbolic dims {sym}; give its shape in input_shapes")
    return sk


def _shape_map(model) -> dict[str, tuple[tuple[int, ...] | None, int]]:
    """name -> (dims or None when not fully known, elem_type) for every typed value."""
    out = {}
    g = model.graph
    for vi in (*g.input, *g.value_info, *g.output):
        tt = vi.type.tensor_type
        if not tt.elem_type:
            continue
        dims = None
        if tt.HasField("shape") and all(d.HasField("dim_value") for d in tt.shape.dim):
            dims = tuple(d.dim_value for d in tt.shape.dim)
        out[vi.name] = (dims, tt.elem_type)
    for t in g.initializer:
        out[t.name] = (tuple(t.dims), t.data_type)
    return out


def _missing(model, shapes) -> bool:
    return any(o and (o not in shapes or shapes[o][0] is None)
               for n in model.graph.node for o in n.output)


@functools.cache
def _ort_symbolic_shape_inference():
    """onnxruntime's SymbolicShapeInference class, or None.

    Loaded from its file, not as `onnxruntime.tools.symbolic_shape_infer`: the package
    `onnxruntime.tools` imports torch when torch is installed, and the runtime path must
    not import torch. Loaded once (a None is kept too).
    """
    try:
        import importlib.util
        spec = importlib.util.find_spec("onnxruntime")
        path = os.path.join(os.path.dirname(spec.origin), "tools", "symbolic_shape_infer.py")
        mspec = importlib.util.spec_from_file_location("_dsdrive_ort_symbolic_shape_infer", path)
        mod = importlib.util.module_from_spec(mspec)
        mspec.loader.exec_module(mod)
        return mod.SymbolicShapeInference
    except Exception:                                        # noqa: BLE001 - absent or broken
        return None


def _mha_outputs(sk, shapes) -> bool:
    """State the output of each com.microsoft MultiHeadAttention whose q and v shapes are
    known and whose output is not: [B, Lq, Dv] in q's type. onnx's inference cannot see
    past the contrib op (quantize.fuse puts one after every vision attention); with its
    output stated, it carries on downstream. Returns whether anything was added."""
    onnx = _onnx()
    added = False
    for n in sk.graph.node:
        if n.op_type != "MultiHeadAttention" or len(n.input) < 3 or not n.output:
            continue
        out = n.output[0]
        q, v = shapes.get(n.input[0]), shapes.get(n.input[2])
        if (out in shapes and shapes[out][0] is not None) or not q or not v \
                or q[0] is None or v[0] is None or len(q[0]) != 3 or len(v[0]) != 3:
            continue
        sk.graph.value_info.append(onnx.helper.make_tensor_value_info(
            out, q[1], [q[0][0], q[0][1], v[0][2]]))
        added = True
    return added


def _infer(sk) -> tuple[dict, list[str]]:
    """Shapes of every value, and notes on what inference could not do."""
    onnx = _onnx()
    notes = []
    while True:
        try:
            inferred = onnx.shape_inference.infer_shapes(sk, strict_mode=False, data_prop=True)
        except Exception as e:                               # noqa: BLE001 - reported, not fatal
            notes.append(f"onnx shape inference failed: {str(e).splitlines()[0]}")
            inferred = sk
        shapes = _shape_map(inferred)
        if notes or not _mha_outputs(sk, shapes):
            break
    has_contrib = any(n.domain not in ("", "ai.onnx") for n in sk.graph.node)
    if has_contrib and _missing(sk, shapes):
        SymbolicShapeInference = _ort_symbolic_shape_inference()
        if SymbolicShapeInference is None:
            notes.append("onnxruntime's symbolic shape inference (with sympy) is not installed")
            return shapes, notes
        try:
            # Driven step by step: its infer_shapes() writes a temp file to the cwd when
            # it cannot finish, and partial shapes are still worth having.
            ssi = SymbolicShapeInference(2**31 - 1, True, False, 0)
            ssi._preprocess(sk)
            while ssi.run_:
                ssi._infer_impl()
            ssi._update_output_from_vi()
            sym = _shape_map(ssi.out_mp_)
            shapes.update({k: v for k, v in sym.items()
                           if v[0] is not None or k not in shapes})
        except Exception as e:                               # noqa: BLE001
            notes.append(f"symbolic shape inference failed: {str(e).splitlines()[0] if str(e) else type(e).__name__}")
    return shapes, notes


# ---- per-op rules ----------------------------------------------------------------------

class _Unknown(Exception):
    """This node's work cannot be counted (the message says why)."""


class _Ctx:
    def __init__(self, shapes, producers, bits):
        self.shapes, self.producers, self.bits = shapes, producers, bits
        TP = _onnx().TensorProto
        self.fp16_types = {TP.FLOAT16, TP.BFLOAT16}
        self.int8_types = {TP.INT8, TP.UINT8}
        self.int4_types = {getattr(TP, n) for n in ("INT4", "UINT4") if hasattr(TP, n)}

    def shape(self, name: str) -> tuple[int, ...]:
        s = self.shapes.get(name, (None, 0))[0] if name else None
        if s is None:
            raise _Unknown(f"shape of {name!r} unknown")
        return s

    def numel(self, name: str) -> int:
        return math.prod(self.shape(name))

    def dtype(self, name: str) -> int:
        return self.shapes.get(name, (None, 0))[1]

    def float_precision(self, name: str) -> str:
        return "fp16" if self.dtype(name) in self.fp16_types else "fp32"

    def dq_bits(self, name: str) -> str | None:
        """'int8' / 'int4' when `name` is DequantizeLinear of 8-/4-bit data, else None."""
        p = self.producers.get(name)
        if p is None or p.op_type != "DequantizeLinear":
            return None
        t = self.dtype(p.input[0])
        return "int8" if t in self.int8_types else "int4" if t in self.int4_types else None


def _attr(node, name: str, default=None):
    for a in node.attribute:
        if a.name == name:
            return _onnx().helper.get_attribute_value(a)
    return default


def _has(node, i: int) -> bool:
    return len(node.input) > i and bool(node.input[i])


def _qdq_precision(node, c: _Ctx, a: int, b: int) -> str:
    """int8/int4 when both operands come from DequantizeLinear (fused QDQ), else by dtype."""
    pa, pb = c.dq_bits(node.input[a]), c.dq_bits(node.input[b])
    if pa and pb:
        return "int4" if "int4" in (pa, pb) else "int8"
    return c.float_precision(node.output[0])


def _matmul(a: int, b: int, fixed: str | None = None, trans: bool = False):
    """2 * numel(Y) * K, K the contracted dim of input `a`."""
    def rule(node, c: _Ctx):
        sa = c.shape(node.input[a])
        k = sa[-2] if trans and _attr(node, "transA", 0) and len(sa) >= 2 else sa[-1]
        return 2 * c.numel(node.output[0]) * k, fixed or _qdq_precision(node, c, a, b)
    return rule


def _gemm(a: int, bias: int, fixed: str | None = None):
    def rule(node, c: _Ctx):
        sa = c.shape(node.input[a])
        k = sa[0] if _attr(node, "transA", 0) else sa[1]
        y = c.numel(node.output[0])
        return 2 * y * k + (y if _has(node, bias) else 0), fixed or _qdq_precision(node, c, a, 1)
    return rule


def _conv(x: int, w: int, bias: int | None, fixed: str | None = None):
    """2 * numel(Y) * (C_in / group) * prod(kernel) (+ numel(Y) for a bias)."""
    def rule(node, c: _Ctx):
        sw = c.shape(node.input[w])
        y = c.numel(node.output[0])
        f = 2 * y * math.prod(sw[1:]) + (y if bias is not None and _has(node, bias) else 0)
        return f, fixed or _qdq_precision(node, c, x, w)
    return rule


def _conv_transpose(node, c: _Ctx):
    """Each input pixel scatters into (C_out / group) * prod(kernel) outputs."""
    sw = c.shape(node.input[1])
    f = 2 * c.numel(node.input[0]) * math.prod(sw[1:])
    return f + (c.numel(node.output[0]) if _has(node, 2) else 0), _qdq_precision(node, c, 0, 1)


def _matmul_nbits(node, c: _Ctx):
    k, n, bits = _attr(node, "K"), _attr(node, "N"), _attr(node, "bits", 4)
    rows = c.numel(node.input[0]) // k            # A: [..., K]
    f = 2 * rows * k * n + (rows * n if _has(node, 5) else 0)
    return f, "int4" if bits <= 4 else "int8"


def _kv_len(c: _Ctx, node, present_out: int, key_in: int, past_in: int | None, seq_axis_4d: int = 2):
    """Key/value sequence length: present_key's if known, else key's (+ past_key's)."""
    if len(node.output) > present_out and node.output[present_out]:
        with contextlib.suppress(_Unknown):
            return c.shape(node.output[present_out])[seq_axis_4d]
    sk = c.shape(node.input[key_in])
    kv = sk[1] if len(sk) in (3, 5) else sk[2]          # [B,S,D] or packed [B,S,N,3,H]; else [B,N,S,H]
    if past_in is not None and _has(node, past_in):
        kv += c.shape(node.input[past_in])[2]
    return kv


def _attn_flops(nq: int, ny: int, kv: int, rows: int) -> int:
    """QK^T (2 * nq * kv) + AV (2 * ny * kv) + softmax (1 per score, rows * kv)."""
    return 2 * nq * kv + 2 * ny * kv + rows * kv


def _attention(node, c: _Ctx):
    y = node.output[0]
    ny = c.numel(y)
    if node.domain in ("", "ai.onnx"):            # opset 23 Attention: Q [B,H,Sq,hd] or [B,Sq,H*hd]
        sq = c.shape(node.input[0])
        nq = math.prod(sq)
        heads = sq[1] if len(sq) == 4 else _attr(node, "q_num_heads", 1)
        rows = nq // sq[-1] if len(sq) == 4 else nq // (sq[-1] // heads)
        kv = _kv_len(c, node, 1, 1, 4)
        return _attn_flops(nq, ny, kv, rows), c.float_precision(y)
    # com.microsoft Attention: x [B,S,Hin] @ weights [Hin, Q+K+V] then attention
    sx, sw = c.shape(node.input[0]), c.shape(node.input[1])
    heads = _attr(node, "num_heads", 1)
    tokens = math.prod(sx[:-1])
    proj = 2 * tokens * sx[-1] * sw[1] + (tokens * sw[1] if _has(node, 2) else 0)
    hidden = _attr(node, "qkv_hidden_sizes", None)
    nq = tokens * (hidden[0] if hidden else sw[1] // 3)
    if len(node.output) > 1 and node.output[1]:
        kv = _kv_len(c, node, 1, 0, None, seq_axis_4d=3)     # present [2,B,N,P+S,hd]
    else:
        kv = sx[1] + (c.shape(node.input[4])[3] if _has(node, 4) else 0)
    return proj + _attn_flops(nq, ny, kv, tokens * heads), c.float_precision(y)


def _multi_head_attention(node, c: _Ctx):
    y = node.output[0]
    ny = c.numel(y)
    sq = c.shape(node.input[0])
    nq = math.prod(sq) if len(sq) == 3 else math.prod(sq) // 3     # 5-D packed QKV
    heads = _attr(node, "num_heads", 1)
    kv = _kv_len(c, node, 1, 1 if _has(node, 1) else 0, 6)
    return _attn_flops(nq, ny, kv, sq[0] * sq[1] * heads), c.float_precision(y)


def _group_query_attention(node, c: _Ctx):
    y = node.output[0]
    sy = c.shape(y)                               # [B, S, H * hd]
    ny = math.prod(sy)
    heads = _attr(node, "num_heads", 1)
    kv = _kv_len(c, node, 1, 1 if _has(node, 1) else 0, 3)
    return _attn_flops(ny, ny, kv, sy[0] * sy[1] * heads), c.float_precision(y)


def _per_output(node, c: _Ctx):
    return c.numel(node.output[0]), c.float_precision(node.output[0])


def _per_input(node, c: _Ctx):
    return c.numel(node.input[0]), c.float_precision(node.input[0])


def _pool(node, c: _Ctx):
    return c.numel(node.output[0]) * math.prod(_attr(node, "kernel_shape", [1])), \
        c.float_precision(node.output[0])


def _zero(node, c: _Ctx):
    return 0, "fp32"


_ELEMENTWISE = """Add Sub Mul Div Pow Sqrt Reciprocal Exp Log Tanh Sigmoid Relu LeakyRelu Elu Selu
Celu Gelu FastGelu BiasGelu QuickGelu Erf HardSigmoid HardSwish Softplus Softsign Mish Neg Abs
Clip Max Min Sum Mean Where Equal Less LessOrEqual Greater GreaterOrEqual And Or Xor Not Sin
Cos Tan Floor Ceil Round Sign PRelu ThresholdedRelu Mod BitShift IsNaN IsInf Softmax
LogSoftmax Hardmax LayerNormalization SimplifiedLayerNormalization SkipLayerNormalization
SkipSimplifiedLayerNormalization RMSNormalization BatchNormalization InstanceNormalization
GroupNormalization GroupNorm LpNormalization MeanVarianceNormalization QuantizeLinear
DequantizeLinear DynamicQuantizeLinear QLinearAdd QLinearMul QLinearSigmoid
QLinearLeakyRelu BiasAdd BiasSplitGelu RotaryEmbedding Resize Upsample CumSum""".split()
_REDUCTIONS = """ReduceMean ReduceSum ReduceMax ReduceMin ReduceProd ReduceL1 ReduceL2
ReduceSumSquare ReduceLogSum ReduceLogSumExp ArgMax ArgMin GlobalAveragePool GlobalMaxPool
GlobalLpPool TopK""".split()
_ZERO = """Transpose Concat Split Slice Gather GatherElements GatherND Scatter ScatterND
ScatterElements Cast CastLike Pad Expand Tile Range NonZero DepthToSpace SpaceToDepth OneHot
Trilu EyeLike ConstantOfShape Compress ReverseSequence Unique SplitToSequence
SequenceConstruct SequenceAt ConcatFromSequence""".split()
_VIEWS = {"Reshape", "Squeeze", "Unsqueeze", "Flatten", "Identity", "Dropout"}
_SHAPE_ONLY = {"Shape", "Size", "Constant"}

Rule = Callable[[Any, _Ctx], "tuple[int, str]"]
_RULES: dict[str, Rule] = {
    "MatMul": _matmul(0, 1),
    "FusedMatMul": _matmul(0, 1, trans=True),
    "MatMulInteger": _matmul(0, 1, "int8"),
    "QLinearMatMul": _matmul(0, 3, "int8"),
    "DynamicQuantizeMatMul": _matmul(0, 1, "int8"),
    "MatMulIntegerToFloat": _matmul(0, 1, "int8"),
    "MatMulNBits": _matmul_nbits,
    "Gemm": _gemm(0, 2),
    "QGemm": _gemm(0, 6, "int8"),
    "Conv": _conv(0, 1, 2),
    "FusedConv": _conv(0, 1, 2),
    "NhwcConv": _conv(0, 1, 2),
    "ConvInteger": _conv(0, 1, None, "int8"),
    "QLinearConv": _conv(0, 3, 8, "int8"),
    "ConvTranspose": _conv_transpose,
    "Attention": _attention,
    "MultiHeadAttention": _multi_head_attention,
    "GroupQueryAttention": _group_query_attention,
    "MaxPool": _pool, "AveragePool": _pool, "LpPool": _pool,
    **{op: _per_output for op in _ELEMENTWISE},
    **{op: _per_input for op in _REDUCTIONS},
    **{op: _zero for op in (*_ZERO, *_VIEWS, *_SHAPE_ONLY)},
}


# ---- the count -------------------------------------------------------------------------

def count_graph(model_or_path, input_shapes: Mapping[str, Sequence[int]] | None = None) -> GraphCost:
    """Count the work of one ONNX graph at the given concrete input shapes.

    `model_or_path`: an onnx.ModelProto (not modified) or a path to a .onnx file (its
    external weights are never loaded; external int32/int64 tensors up to 64 KiB, which
    may hold shapes, are read when their file is present). `input_shapes`: {input name:
    shape} for every graph input with symbolic dims (static inputs may be left out). Raises
    ValueError for an unknown input name or a missing/misranked shape; see the module
    docstring for the counting conventions.
    """
    model, base_dir = _load(model_or_path)
    shapes, notes = _infer(_skeleton(model, input_shapes, base_dir))
    g = model.graph
    weights = _weights(g, shapes)
    t = _Tally(_Ctx(shapes, {o: n for n in g.node for o in n.output if o}, _bits_table()),
               weights, list(notes))
    for name in (i.name for i in g.input if i.name not in weights):
        dims, et = shapes.get(name, (None, 0))
        t.activation += (_nbytes(dims, et, t.ctx.bits) or 0) if dims is not None else 0
    for i, node in enumerate(g.node):
        t.node(i, node)
    return t.cost()


def _weights(g, shapes: dict) -> dict[str, int]:
    """Initializer and Constant-node value -> bytes stored (Constant shapes into `shapes`)."""
    weights = {t.name: tensor_nbytes(t) for t in g.initializer}
    for n in g.node:
        if n.op_type == "Constant":
            v = _attr(n, "value")
            if v is not None:
                weights[n.output[0]] = tensor_nbytes(v)
                shapes[n.output[0]] = (tuple(v.dims), v.data_type)
    return weights


class _Tally:
    """The running count over a graph's nodes, in order; `cost()` totals it."""

    def __init__(self, ctx: _Ctx, weights: dict[str, int], uncounted: list[str]):
        self.ctx, self.weights, self.uncounted = ctx, weights, uncounted
        self.per_op: dict[str, dict[str, int]] = {}
        self.by_prec: dict[str, int] = {}
        self.referenced: dict[str, None] = {}      # initializer names in first-use order
        self.full_read: set[str] = set()
        self.gathered: dict[str, int] = {}         # table -> bytes of the rows gathered
        self.activation = 0
        self.node_count = 0
        a = _onnx().AttributeProto
        self._graph_attrs = (a.GRAPH, a.GRAPHS)

    def node(self, i: int, node) -> None:
        label = f"{node.name or f'#{i}'} ({node.op_type})"
        op = self.per_op.setdefault(node.op_type, dict.fromkeys(vars(OpCost()), 0))
        op["count"] += 1
        view = node.op_type in _VIEWS or node.op_type in _SHAPE_ONLY
        self.node_count += not view
        if any(a.type in self._graph_attrs for a in node.attribute):
            self.uncounted.append(f"{label}: holds a subgraph (not counted)")
            return
        self._weights_read(node, op)
        self._flops(node, label, op)
        if not view:
            self._outputs(node, label, op)

    def _weights_read(self, node, op: dict) -> None:
        """Weights this node references (the first reference gets the bytes in per_op);
        a Gather from a table reads only the rows it gathers."""
        for j, name in enumerate(node.input):
            if name not in self.weights or node.op_type == "Constant":
                continue
            if name not in self.referenced:
                self.referenced[name] = None
                op["weight_bytes"] += self.weights[name]
            if node.op_type == "Gather" and j == 0:
                try:
                    out_dims = self.ctx.shape(node.output[0])
                    self.gathered[name] = self.gathered.get(name, 0) + (
                        _nbytes(out_dims, self.ctx.dtype(name), self.ctx.bits) or self.weights[name])
                except _Unknown:
                    self.full_read.add(name)
            else:
                self.full_read.add(name)

    def _flops(self, node, label: str, op: dict) -> None:
        rule = _RULES.get(node.op_type)
        if rule is None:
            self.uncounted.append(f"{label}: no rule for {node.domain + '.' if node.domain else ''}"
                                  f"{node.op_type} (0 flops assumed)")
            return
        try:
            f, prec = rule(node, self.ctx)
        except (_Unknown, IndexError, TypeError, ZeroDivisionError) as e:
            self.uncounted.append(f"{label}: {e if isinstance(e, _Unknown) else 'cannot count: ' + repr(e)}")
            return
        op["flops"] += f
        if f:
            self.by_prec[prec] = self.by_prec.get(prec, 0) + f

    def _outputs(self, node, label: str, op: dict) -> None:
        """Each output written once, from its inferred shape."""
        for out in node.output:
            if not out:
                continue
            dims, et = self.ctx.shapes.get(out, (None, 0))
            nb = _nbytes(dims, et, self.ctx.bits) if dims is not None else None
            if nb is None:
                self.uncounted.append(f"{label}: output {out!r} shape unknown")
                continue
            op["activation_bytes"] += nb
            self.activation += nb

    def cost(self) -> GraphCost:
        w = self.weights
        read = sum(w[n] for n in self.full_read) + sum(
            min(b, w[n]) for n, b in self.gathered.items() if n not in self.full_read)
        return GraphCost(
            flops=sum(o["flops"] for o in self.per_op.values()),
            weight_bytes=sum(w[n] for n in self.referenced),
            activation_bytes=self.activation,
            per_op={k: OpCost(**v) for k, v in self.per_op.items()},
            flops_by_precision=self.by_prec,
            weight_bytes_read=read,
            node_count=self.node_count,
            uncounted=tuple(dict.fromkeys(self.uncounted)),
        )
