"""Per-stage precision: fp32, int8, int4, each a named recipe of onnxruntime.quantization.

A recipe turns a stage's fp32 graph into its quantized graph and returns the settings
that decide speed and accuracy (method, bits, block size, symmetry, accuracy level,
calibration, K permutation, the weights left at fp32 or at 8 bits), which the manifest
records as they are.

Recipes (RECIPES, keyed by (stage, precision); measurements in quantize.measure) are
ordered passes, each a frozen dataclass with one `apply`; fp32 is the recipe with none:
- encoder int8: static QDQ int8 with calibration (SyntheticSource frames) for the
  convolutions, whose activations matter (ResNet and PointPillars feature maps), then
  dynamic int8 for the weight matmuls (vision transformer, Q-Former) and the Q-Former's
  word-embedding Gather. Its attention matmuls (activation x activation) stay fp32:
  static QDQ on them was slower on this CPU; the vision transformer's run fused
  (com.microsoft.MultiHeadAttention, quantize.fuse, applied at export).
- encoder int4: the same convolutions (no int4 conv kernel), 4-bit MatMulNBits for the
  weight matmuls, GatherBlockQuantized for the table. Not in the int4 mix (see MIXES).
- backbone / reason / plan_heads int8: 8-bit weight-only MatMulNBits (a few tokens per call:
  the kernels stream weights).
- backbone int4: first the checkpoint's own Q4_1 blocks, stored as they are (quantize.native;
  SmolLM2: all 210 matmul weights, exact), then for what has none 4-bit weight-only
  MatMulNBits with K permuted (`--int4-method gptq`: calibrated GPTQ, quantize.gptq), the
  down projections 8-bit.
- reason int4: 4-bit weight-only MatMulNBits with K permuted; the tied vocabulary
  projection stays 8-bit.
A pass leaves weights alone by name with `exclude` (regex over checkpoint names such as
`llm.layers.3.mlp.down_proj.weight_t`, see quantize.export.name_after_modules); a later
pass may take them; `fp32_weights` in the settings lists what no pass took.
"""
from __future__ import annotations

import re
import tempfile
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Protocol

import numpy as np
import onnx

from edge.contract import STAGES, Precision
from quantize.export import quiet_logs, save_model
from quantize.fuse import set_nodes
from quantize.gptq import Gptq

PRECISIONS = tuple(Precision)
FP32, INT8, INT4 = Precision.FP32, Precision.INT8, Precision.INT4
# Stated tolerances of a stage graph against the fp32 PyTorch reference (tests, tiny preset):
# fp32 max |diff| <= 1e-4 x max(1, |out|); quantized max |diff| <= tol x max |out|.
TOLERANCE = {FP32: 1e-4, INT8: 0.02, INT4: 0.15}
WEIGHT_OPS = ("MatMul", "Gemm", "Conv", "ConvTranspose", "Gather")
NATIVE_OFFSETS = r".*_q4_offsets"       # quantize.native.OFFSETS_SUFFIX's matrices

# Named mixes for --precision; per-stage overrides go on top ("int8,backbone=int4").
MIXES: dict[str, dict[str, Precision]] = {
    "fp32": {"encoder": FP32, "backbone": FP32, "plan_heads": FP32, "reason": FP32},
    "int8": {"encoder": INT8, "backbone": INT8, "plan_heads": FP32, "reason": INT8},
    # The encoder stays int8 in the int4 mix: its time is activations (convolutions,
    # attention over 2506 BEV queries); 4-bit weights made it slower on smol (MatMulNBits
    # at 2506 rows: 966 vs 680 ms, one thread) and worse (frame-token cosine 0.992 vs
    # 0.9998) to save 72 MB. `encoder=int4` still selects it.
    "int4": {"encoder": INT8, "backbone": INT4, "plan_heads": FP32, "reason": INT4},
}
# Default: int8. `dsdrive-edge quantize` on a fresh home, x86-cpu target, the 2-core AVX2
# host (2026-12-21), both backbones on OpenVINO by measurement: int8 waypoint p99 0.075 m,
# perplexity +0.95%, backbone 116 MB, step 18.9 ms; int4 (the checkpoint's Q4_1 blocks,
# fp32 compute) 0.0002 m, +0.00%, 129 MB, 20.1 ms, and +30 MB resident. int8 stays: it
# meets the 0.1 m goal and is the faster. On onnxruntime (the orin target) int4's blocks
# take 193 MB against int8's 266 MB at the same speed, but the int8 activations of
# accuracy level 4 leave it at 0.139 m (int8: 0.121 m). docs/results.md has the table.
DEFAULT_MIX = "int8"
MIXES["default"] = dict(MIXES[DEFAULT_MIX])
DEFAULT_SPEC = "default"          # the --precision spec that names it


class PrecisionError(ValueError):
    """A precision spec that names an unknown mix, stage or precision (one line)."""


def as_precision(value: str, stage: str | None = None) -> Precision:
    """'int8' -> Precision.INT8 (PrecisionError naming the stage when unknown)."""
    try:
        return Precision(value)
    except ValueError:
        where = f" for {stage}" if stage else ""
        raise PrecisionError(f"unknown precision {value!r}{where}; known: "
                             f"{', '.join(PRECISIONS)}") from None


def resolve_precision(mapping: dict[str, str], base: dict[str, str] | None = None
                      ) -> dict[str, Precision]:
    """{stage: precision} for every stage: `mapping` over `base` (default: the default mix)."""
    unknown = sorted(set(mapping) - set(STAGES))
    if unknown:
        raise PrecisionError(f"unknown stage {unknown[0]!r} in the precision; stages: "
                             f"{', '.join(STAGES)}")
    merged = {**(MIXES["default"] if base is None else base), **mapping}
    return {s: as_precision(merged[s], s) for s in STAGES}


def parse_precision(spec: str | None) -> dict[str, Precision]:
    """'int8' | 'default,backbone=int4' | 'encoder=int8,reason=int4' -> {stage: precision}.

    Stages not named take the first item's mix, or the default mix.
    """
    items = [s.strip() for s in (spec or DEFAULT_SPEC).split(",") if s.strip()]
    base = MIXES["default"]
    if items and "=" not in items[0]:
        if items[0] not in MIXES:
            raise PrecisionError(f"unknown precision mix {items[0]!r}; known: {', '.join(MIXES)}")
        base = MIXES[items.pop(0)]
    named = {}
    for item in items:
        stage, sep, prec = item.partition("=")
        if not sep or stage not in STAGES:
            raise PrecisionError(f"bad precision item {item!r}: use STAGE=PRECISION with STAGE "
                                 f"one of {', '.join(STAGES)}")
        named[stage] = as_precision(prec, stage)
    return resolve_precision(named, base)


@dataclass(frozen=True)
class WeightOnly:
    """Block-wise weight-only quantization (com.microsoft MatMulNBits / GatherBlockQuantized).

    block_size: weights per scale along K (the MatMul's input axis); power of 2, >= 16.
    accuracy_level: 0 = unset, 1 fp32, 2 fp16, 3 bf16, 4 int8 compute (activations are
    quantized per block on the fly; fastest on CPU).
    """
    bits: int = 4
    block_size: int = 32
    symmetric: bool = True
    accuracy_level: int = 4
    gather: bool = False             # also the token table Gather (4 bits only)
    exclude: tuple[str, ...] = ()    # weight names (regex fullmatch) this pass leaves alone
    # "rtn": onnxruntime's round-to-nearest (scale and integer zero point from the block's
    # extremes); "hqq": onnxruntime's HQQ (float zero points: smol int4 perplexity +6.6%
    # unaligned, but ~10x slower MatMulNBits on CPU, so for measurements only). A per-block
    # clipping search (MSE-optimal scales) measured no better than RTN on perplexity.
    algorithm: str = "rtn"
    # Permute each quantized MatMul's K axis (and its input, one Gather per input tensor;
    # exact in fp32) so blocks of K do not coincide with the checkpoint's own 4-bit blocks
    # (SmolLM2's GGUF is Q4_1, blocks of 32 along K): RTN's integer zero points cannot sit
    # on Q4_1's offsets, and on aligned blocks that error is one bias per block.
    permute_k: bool = False
    seed: int = 0

    def settings(self) -> dict:
        out = {"method": f"weight-only block-wise (MatMulNBits, {self.algorithm.upper()})",
               "bits": self.bits, "block_size": self.block_size,
               "symmetric": self.symmetric if self.algorithm != "hqq" else False,
               "accuracy_level": self.accuracy_level, "block_axis": "K (input features)",
               "ops": ["MatMul"] + (["Gather"] if self.gather else [])}
        if self.exclude:
            out["exclude"] = list(self.exclude)
        if self.permute_k:
            out["k_permuted"] = {"seed": self.seed, "gather": "one per MatMul input tensor"}
        return out

    def apply(self, model: onnx.ModelProto, ctx: QuantContext,
              workdir: Path) -> tuple[onnx.ModelProto, dict]:
        return apply_weight_only(model, self), self.settings()


# 7-bit weights in the u8 x s8 int8 passes. x86 CPUs without VNNI (AVX2, AVX-512F alone)
# multiply u8 x s8 with VPMADDUBSW, whose int16 pair sums saturate at full-range weights:
# on a 2-core AMD EPYC (AVX2) the tiny encoder's static int8 graph was 0.41 of its output
# scale off PyTorch, and the smol default bundle's waypoints 0.36 m (p99) off fp32, against
# 0.07 m on an AVX-512 VNNI host. A bundle is built once and runs on either kind of CPU,
# so every bundle pays the one bit (onnxruntime's quantization guide: reduce_range).
REDUCE_RANGE = True


@dataclass(frozen=True)
class StaticInt8:
    """Static QDQ int8 with calibrated activation ranges (per-channel weights)."""
    op_types: tuple[str, ...] = ("Conv", "ConvTranspose")
    calibrate_method: str = "MinMax"      # onnxruntime CalibrationMethod name
    activation_type: str = "QUInt8"
    weight_type: str = "QInt8"
    per_channel: bool = True
    reduce_range: bool = REDUCE_RANGE
    exclude: tuple[str, ...] = ()

    def settings(self, n_frames: int) -> dict:
        return {"method": "static int8 QDQ", "ops": list(self.op_types),
                "calibration": {"method": self.calibrate_method, "frames": n_frames,
                                "source": "SyntheticSource"},
                "activations": self.activation_type, "weights": self.weight_type,
                "per_channel": self.per_channel, "reduce_range": self.reduce_range}

    def apply(self, model: onnx.ModelProto, ctx: QuantContext,
              workdir: Path) -> tuple[onnx.ModelProto, dict]:
        model, n_frames = apply_static_int8(model, self, ctx, workdir)
        return model, self.settings(n_frames)


@dataclass(frozen=True)
class DynamicInt8:
    """Dynamic int8: weights per-channel int8 offline, activations quantized per call."""
    op_types: tuple[str, ...] = ("MatMul", "Gather")
    per_channel: bool = True
    reduce_range: bool = REDUCE_RANGE
    exclude: tuple[str, ...] = ()

    def settings(self) -> dict:
        return {"method": "dynamic int8 (MatMulInteger)", "ops": list(self.op_types),
                "weights": "QInt8", "per_channel": self.per_channel,
                "reduce_range": self.reduce_range,
                "matmul_const_b_only": True}

    def apply(self, model: onnx.ModelProto, ctx: QuantContext,
              workdir: Path) -> tuple[onnx.ModelProto, dict]:
        return apply_dynamic_int8(model, self, workdir), self.settings()


@dataclass(frozen=True)
class CheckpointBlocks:
    """The source checkpoint's own 4-bit blocks, stored as they are (quantize.native):
    every MatMul weight that the checkpoint holds as Q4_1 and that the graph holds
    unchanged (bit for bit) becomes MatMulNBits (integer zero points) plus its blocks'
    residual offsets.
    Exact in fp32; accuracy_level 4 quantizes the activations per block as the other
    MatMulNBits passes do. Weights without blocks are left to the later passes."""
    accuracy_level: int = 4
    exclude: tuple[str, ...] = ()    # weight names (regex fullmatch) this pass leaves alone

    def apply(self, model: onnx.ModelProto, ctx: QuantContext,
              workdir: Path) -> tuple[onnx.ModelProto, dict]:
        from quantize.native import apply_native_q4
        source, blocks = ctx.checkpoint_blocks() if ctx.checkpoint_blocks else (None, {})
        pats = [re.compile(p) for p in self.exclude]
        blocks = {k: v for k, v in blocks.items() if not any(p.fullmatch(k) for p in pats)}
        model, done, differ = apply_native_q4(model, blocks, self.accuracy_level)
        out = {"method": "the checkpoint's own Q4_1 blocks, exact (MatMulNBits, integer zero "
                         "points + per-block residual offsets)",
               "source": source or "none (the backbone checkpoint has no Q4_1 blocks)",
               "bits": 4, "block_size": 32, "symmetric": False,    # float offsets m
               "accuracy_level": self.accuracy_level, "checkpoint_weights": len(done),
               "offsets": "each block's residual offset, fp32 [K/32, N] per weight",
               "bit_exact": True, "ops": ["MatMul"]}
        if differ:
            out["not_on_the_checkpoint_grid"] = differ
        return model, out


@dataclass
class QuantContext:
    """What recipes may need besides the graph: calibration feeds for the stage, and the
    backbone checkpoint's 4-bit blocks (source name, {graph weight name: blocks}), read
    on first use."""
    calibration: Callable[[], Iterable[dict[str, np.ndarray]]] | None = None
    checkpoint_blocks: Callable[[], tuple[str | None, dict]] | None = None
    workdir: Path | None = None
    log: Callable[[str], None] = field(default=lambda msg: None)


# ----------------------------------------------------------------------------- helpers

def _nodes_with_weights(model: onnx.ModelProto, op_types: Iterable[str],
                        patterns: Iterable[str]) -> list[str]:
    """Names of nodes of op_types whose constant weight input matches a regex in patterns,
    or is a checkpoint blocks' residual matrix (exact at fp32: no pass takes it)."""
    pats = [re.compile(p) for p in (*patterns, NATIVE_OFFSETS)]
    inits = {t.name for t in model.graph.initializer}
    return [n.name for n in model.graph.node if n.op_type in op_types
            and any(i in inits and any(p.fullmatch(i) for p in pats) for i in n.input)]


def float_weights(model: onnx.ModelProto) -> list[str]:
    """Float initializers still feeding a weight op (MatMul/Gemm/Conv/Gather) directly:
    the weights this stage keeps at fp32. Biases, norms and the checkpoint blocks'
    residual matrices (CheckpointBlocks records those) are not listed."""
    floats = {t.name: t for t in model.graph.initializer
              if t.data_type in (onnx.TensorProto.FLOAT, onnx.TensorProto.FLOAT16)
              and not re.fullmatch(NATIVE_OFFSETS, t.name)}
    kept = set()
    for n in model.graph.node:
        if n.op_type not in WEIGHT_OPS:
            continue
        slot = 0 if n.op_type == "Gather" else 1
        if len(n.input) > slot and n.input[slot] in floats and len(floats[n.input[slot]].dims) >= 2:
            kept.add(n.input[slot])
    return sorted(kept)


def _ensure_names(model: onnx.ModelProto) -> None:
    """Quantizers select and skip nodes by name: give every node a unique one."""
    seen = set()
    for i, n in enumerate(model.graph.node):
        if not n.name or n.name in seen:
            n.name = f"{n.op_type}_{i}"
        seen.add(n.name)


def _load(path: Path) -> onnx.ModelProto:
    """Load a graph for a pass: unique node names, and no stale intermediate shapes (the
    quantizers rewrite nodes, e.g. Gemm -> MatMul, and rerun shape inference)."""
    m = onnx.load(str(path))
    _ensure_names(m)
    del m.graph.value_info[:]
    return m


# ----------------------------------------------------------------------------- passes

def replace_gemm_with_matmul(model: onnx.ModelProto) -> onnx.ModelProto:
    """Gemm(x, W, b) with constant W -> MatMul(x, W^T) + b (MatMulNBits takes MatMul only;
    the exporter writes 2-D nn.Linear as Gemm)."""
    from onnxruntime.quantization.onnx_model import ONNXModel
    m = ONNXModel(model)
    m.replace_gemm_with_matmul()
    return m.model


def permute_matmul_k(model: onnx.ModelProto, skip: set[str], seed: int = 0) -> onnx.ModelProto:
    """MatMul(A, B[K,N]) -> MatMul(Gather(A, p, axis=-1), B[p]) with one random permutation
    p per input tensor A (shared by the MatMuls reading it), for every MatMul with a
    constant 2-D B not in `skip`. The same function; only K's order changes. In place."""
    from onnx import numpy_helper
    rng = np.random.default_rng(seed)
    inits = {t.name: t for t in model.graph.initializer}
    gathered: dict[str, tuple[np.ndarray, str]] = {}
    nodes, dropped = [], set()
    for n in model.graph.node:
        b = inits.get(n.input[1]) if n.op_type == "MatMul" and len(n.input) == 2 else None
        if b is None or len(b.dims) != 2 or n.name in skip:
            nodes.append(n)
            continue
        a = n.input[0]
        if a not in gathered:
            perm = rng.permutation(b.dims[0]).astype(np.int64)
            out = f"{a}_kperm"
            model.graph.initializer.append(numpy_helper.from_array(perm, f"{a}_kperm_index"))
            nodes.append(onnx.helper.make_node("Gather", [a, f"{a}_kperm_index"], [out], axis=-1,
                                               name=f"{n.name}_kperm_gather"))
            gathered[a] = perm, out
        perm, out = gathered[a]
        w = numpy_helper.to_array(b)[perm]
        model.graph.initializer.append(numpy_helper.from_array(w, f"{b.name}_kperm"))
        dropped.add(b.name)
        n.input[0], n.input[1] = out, f"{b.name}_kperm"
        nodes.append(n)
    set_nodes(model.graph, nodes, dropped)
    return model


def apply_weight_only(model: onnx.ModelProto, cfg: WeightOnly) -> onnx.ModelProto:
    from onnxruntime.quantization import matmul_nbits_quantizer as mnq
    from onnxruntime.quantization.quant_utils import QuantFormat
    model = replace_gemm_with_matmul(model)
    ops = ("MatMul", "Gather") if cfg.gather else ("MatMul",)
    exclude = _nodes_with_weights(model, ops, cfg.exclude)
    if cfg.permute_k:
        model = permute_matmul_k(model, set(exclude), cfg.seed)
    if cfg.algorithm == "hqq":
        algo = mnq.HQQWeightOnlyQuantConfig(block_size=cfg.block_size, bits=cfg.bits,
                                            op_types_to_quantize=ops)
    else:
        algo = mnq.DefaultWeightOnlyQuantConfig(
            block_size=cfg.block_size, is_symmetric=cfg.symmetric,
            accuracy_level=cfg.accuracy_level or None, quant_format=QuantFormat.QOperator,
            op_types_to_quantize=ops, quant_axes=(("MatMul", 0), ("Gather", 1)), bits=cfg.bits)
    q = mnq.MatMulNBitsQuantizer(model, bits=cfg.bits, block_size=cfg.block_size,
                                 is_symmetric=cfg.symmetric,
                                 accuracy_level=cfg.accuracy_level or None,
                                 nodes_to_exclude=exclude, op_types_to_quantize=ops,
                                 algo_config=algo)
    q.process()
    return q.model.model


def apply_dynamic_int8(model: onnx.ModelProto, cfg: DynamicInt8, workdir: Path) -> onnx.ModelProto:
    from onnxruntime.quantization import QuantType, quantize_dynamic
    src, dst = workdir / "dyn_in.onnx", workdir / "dyn_out.onnx"
    save_model(model, src)
    quantize_dynamic(str(src), str(dst), op_types_to_quantize=list(cfg.op_types),
                     per_channel=cfg.per_channel, reduce_range=cfg.reduce_range,
                     weight_type=QuantType.QInt8, use_external_data_format=True,
                     nodes_to_exclude=_nodes_with_weights(model, cfg.op_types, cfg.exclude),
                     # every float in our graphs is fp32; onnx's shape inference stops at
                     # com.microsoft ops (quantize.fuse's MultiHeadAttention), so say so
                     extra_options={"MatMulConstBOnly": True,
                                    "DefaultTensorType": onnx.TensorProto.FLOAT})
    return _load(dst)


class _Reader:
    """onnxruntime CalibrationDataReader over a feed iterable (only the graph's inputs)."""

    def __init__(self, feeds: Iterable[dict[str, np.ndarray]], names: list[str]):
        self._it = iter(feeds)
        self._names = names
        self.count = 0

    def get_next(self):
        try:
            f = next(self._it)
        except StopIteration:
            return None
        self.count += 1
        return {n: np.ascontiguousarray(f[n]) for n in self._names}

    def rewind(self):   # onnxruntime >= 1.18 may call it; one pass is all MinMax needs
        pass


def apply_static_int8(model: onnx.ModelProto, cfg: StaticInt8, ctx: QuantContext,
                      workdir: Path) -> tuple[onnx.ModelProto, int]:
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static
    if ctx.calibration is None:
        raise ValueError("static int8 needs calibration feeds")
    src, dst = workdir / "static_in.onnx", workdir / "static_out.onnx"
    save_model(model, src)
    reader = _Reader(ctx.calibration(), [i.name for i in model.graph.input])
    quantize_static(
        str(src), str(dst), reader, quant_format=QuantFormat.QDQ,
        op_types_to_quantize=list(cfg.op_types), per_channel=cfg.per_channel,
        reduce_range=cfg.reduce_range, activation_type=getattr(QuantType, cfg.activation_type),
        weight_type=getattr(QuantType, cfg.weight_type),
        nodes_to_exclude=_nodes_with_weights(model, cfg.op_types, cfg.exclude),
        use_external_data_format=True,
        calibrate_method=getattr(CalibrationMethod, cfg.calibrate_method),
        extra_options={"MatMulConstBOnly": False, "DefaultTensorType": onnx.TensorProto.FLOAT})
    return _load(dst), reader.count


# ----------------------------------------------------------------------------- recipes

class Pass(Protocol):
    """One quantization pass (WeightOnly, StaticInt8, DynamicInt8): a frozen dataclass of
    settings whose `apply` rewrites the graph (scratch files in `workdir`) and returns it
    with the settings the manifest records."""

    def apply(self, model: onnx.ModelProto, ctx: QuantContext,
              workdir: Path) -> tuple[onnx.ModelProto, dict]: ...


@dataclass(frozen=True)
class Recipe:
    """An ordered list of passes; `apply` runs them and returns (graph, settings).
    No passes: the graph stays fp32 (settings still list its fp32 weights)."""
    passes: tuple[Pass, ...] = ()

    def apply(self, model: onnx.ModelProto, ctx: QuantContext) -> tuple[onnx.ModelProto, dict]:
        steps = []
        if self.passes:
            with tempfile.TemporaryDirectory(dir=ctx.workdir) as tmp:
                for i, p in enumerate(self.passes):
                    work = Path(tmp) / f"pass{i}"
                    work.mkdir()
                    model, settings = p.apply(model, ctx, work)
                    steps.append(settings)
                    ctx.log(f"{type(p).__name__} done")
        return model, {"passes": steps, "fp32_weights": float_weights(model)}

    def with_options(self, **changes) -> "Recipe":
        """The same passes with `changes` set on those that have such a field, e.g.
        `with_options(permute_k=False)`: the int4 recipes with blocks on the checkpoint's."""
        def change(p):
            own = {f.name for f in fields(p)}
            return replace(p, **{k: v for k, v in changes.items() if k in own})
        return Recipe(tuple(change(p) for p in self.passes))


# Names of the backbone's down projections (quantize.export names weights after modules).
DOWN_PROJ = r".*\.mlp\.down_proj\.weight_t"
INT8_WO = WeightOnly(bits=8, block_size=32, symmetric=False)
INT4_WO = WeightOnly(bits=4, block_size=32, symmetric=False, permute_k=True)

RECIPES: dict[tuple[str, Precision], Recipe] = {
    ("encoder", INT8): Recipe((StaticInt8(), DynamicInt8())),
    ("encoder", INT4): Recipe((StaticInt8(), WeightOnly(bits=4, block_size=32, gather=True))),
    # int8: 8-bit weight-only, asymmetric blocks of 32 (smol perplexity -0.1%; symmetric
    # +1.0%; dynamic int8 MatMulInteger +16%: per-tensor activation scales meet SmolLM2's
    # outlier channels).
    ("backbone", INT8): Recipe((INT8_WO,)),
    # int4 (see the module docstring): the down projections, a quarter of the weights and
    # the most sensitive, stay 8-bit.
    ("backbone", INT4): Recipe((CheckpointBlocks(), replace(INT4_WO, exclude=(DOWN_PROJ,)),
                                INT8_WO)),
    ("plan_heads", INT8): Recipe((INT8_WO,)),
    # int4 heads (no mix uses them: planning stays fp32): blocks of 16, the heads' matrices
    # are small (tiny's random heads: waypoint error 0.16 at blocks of 32, over INT4's 0.15)
    ("plan_heads", INT4): Recipe((WeightOnly(bits=4, block_size=16, symmetric=False),)),
    ("reason", INT8): Recipe((INT8_WO,)),
    # The tied vocabulary projection decides every token: 8-bit in the int4 recipe too.
    ("reason", INT4): Recipe((replace(INT4_WO, exclude=("vocab_t",)), INT8_WO)),
}
# fp32: no pass (the fp32 graph as exported, folded and fused).
KEEP_FP32 = Recipe(())
RECIPE_TABLE: dict[tuple[str, Precision], Recipe] = {
    **{(s, FP32): KEEP_FP32 for s in STAGES}, **RECIPES}


# How int4 treats the weights that are not on the checkpoint's 4-bit grid (the llama-1b
# preset, a checkpoint without GGUF blocks): "rtn", the table's (round to nearest, K
# permuted), or "gptq" (quantize.gptq: calibrated on drives and text, minutes longer).
INT4_METHODS = ("rtn", "gptq")
GPTQ_BACKBONE = Recipe((CheckpointBlocks(), Gptq(exclude=(DOWN_PROJ,)), INT8_WO))


def recipe_for(stage: str, precision: str, int4_method: str = "rtn") -> Recipe:
    """The table's recipe for (stage, precision), the backbone's int4 by `int4_method`;
    PrecisionError when there is none."""
    key = (stage, as_precision(precision))
    if int4_method not in INT4_METHODS:
        raise PrecisionError(f"unknown int4 method {int4_method!r}; known: "
                             f"{', '.join(INT4_METHODS)}")
    if key not in RECIPE_TABLE:
        raise PrecisionError(f"no {precision} recipe for stage {stage}")
    return GPTQ_BACKBONE if int4_method == "gptq" and key == ("backbone", INT4) \
        else RECIPE_TABLE[key]


def quantize_stage(stage: str, precision: str, src: Path, dst: Path,
                   ctx: QuantContext | None = None,
                   recipe: Recipe | None = None, int4_method: str = "rtn") -> dict:
    """fp32 graph at src -> graph at dst in `precision`; returns the recorded settings.

    The recipe is the table's (fp32: no pass, the graph is copied; int4: by int4_method);
    `recipe` overrides it (measurements, tests).
    """
    precision = as_precision(precision)
    recipe = recipe or recipe_for(stage, precision, int4_method)
    model = _load(src)
    with quiet_logs():
        model, settings = recipe.apply(model, ctx or QuantContext())
    save_model(model, dst)
    return settings
