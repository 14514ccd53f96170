"""Checkpoint-native 4-bit: a GGUF's own Q4_1 blocks stored as they are (issue "int4").

SmolLM2's GGUF is Q4_1: each block of 32 weights along K (a row of ggml's [N, K]) is
w = d·q + m, q in 0..15, d and m fp16. Our fp32 reference is that grid, dequantized. A
re-quantization with integer zero points cannot sit on the float offsets m; storing the
blocks does, exactly:

    y = x·W = x·(d·q) + Σ_b m_b·(Σ_{k in b} x_k)

with m = r - z·d split into an integer zero point z (0..15) and a small residual r
(integer_zero_points), y = x·(d·(q - z)) + Σ_b r_b·(Σ_{k in b} x_k):
- x·(d·(q - z)): com.microsoft MatMulNBits, 4 bits, blocks of 32, zero points z;
- the residuals: the block sums of x, [.., K/32], times r as an fp32 [K/32, N] matrix
  (1/32 of the weights' count). Both exact in fp32; with accuracy level 4 the kernel
  quantizes x to int8 per block on the fly, which is the only error left.
OpenVINO's form (apply_native_q4_decompress): q as uint8 with a float zero point -m/d
per block (compressed weights, computed in fp32): within an ulp or so of each weight.

Each replaced weight is checked first: the graph's fp32 initializer [K, N] must equal the
dequantized blocks bit for bit (a fine-tuned or other checkpoint is left to later passes).
"""
from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path

import gguf
import numpy as np
import onnx
from onnx import helper, numpy_helper

from edge.weights.gguf_llama import BLOCK_NAMES, unpermute_qk
from quantize.fuse import set_nodes

# The residual matrices' names end so; later passes leave them alone (quantize.precision):
# re-quantizing them would undo the exactness.
OFFSETS_SUFFIX = "_q4_offsets"
QK = 32                         # Q4_1 block: 32 weights, 20 bytes (d, m fp16; 16 bytes of q)
Q4_1_BYTES = 20


@dataclass(frozen=True)
class Q41:
    """One weight's Q4_1 blocks in ggml's row order: q [N, K] uint8 (0..15), d and m
    [N, K/32] float32 (exact fp16 values)."""
    q: np.ndarray
    d: np.ndarray
    m: np.ndarray

    def dequantize(self) -> np.ndarray:
        """[N, K] float32: d·q + m, computed as gguf.quants does (fp32 multiply, then add)."""
        n, k = self.q.shape
        qb = self.q.reshape(n, k // QK, QK).astype(np.float32)
        return (self.d[..., None] * qb + self.m[..., None]).reshape(n, k)

    def rows(self, order: np.ndarray) -> "Q41":
        return Q41(self.q[order], self.d[order], self.m[order])


def parse_q4_1(raw: np.ndarray, n: int, k: int) -> Q41:
    """ggml Q4_1 bytes [N, K/32 * 20] -> Q41. Per block: d fp16, m fp16, then 16 bytes
    whose low nibbles are weights 0..15 and high nibbles weights 16..31."""
    if k % QK or raw.shape != (n, k // QK * Q4_1_BYTES) or raw.dtype != np.uint8:
        raise ValueError(f"Q4_1 data of shape {raw.shape} does not hold [{n}, {k}]")
    b = raw.reshape(n, k // QK, Q4_1_BYTES)
    d = b[..., 0:2].copy().view(np.float16)[..., 0].astype(np.float32)
    m = b[..., 2:4].copy().view(np.float16)[..., 0].astype(np.float32)
    qs = b[..., 4:]
    q = np.concatenate([qs & 0x0F, qs >> 4], axis=-1).reshape(n, k)
    return Q41(q, d, m)


def qk_row_order(rows: int, n_heads: int) -> np.ndarray:
    """The row order edge.weights.gguf_llama.unpermute_qk applies (llama.cpp -> HF)."""
    return unpermute_qk(np.arange(rows).reshape(rows, 1), n_heads)[:, 0]


def read_checkpoint_blocks(path: Path, n_heads: int, n_kv_heads: int,
                           prefix: str = "llm.") -> dict[str, Q41]:
    """{graph weight name (`llm.layers.{i}.<hf>.weight_t`): Q41 in HF row order} for every
    Q4_1 weight of a llama GGUF; other block types are not read (left to later passes)."""
    reader = gguf.GGUFReader(path)
    out = {}
    for t in reader.tensors:
        parts = t.name.split(".", 2)
        if t.tensor_type != gguf.GGMLQuantizationType.Q4_1 or parts[0] != "blk":
            continue
        hf = BLOCK_NAMES.get(parts[2])
        if hf is None:
            continue
        k, n = (int(v) for v in t.shape)          # ggml ne0 = K (inner), ne1 = N
        blocks = parse_q4_1(np.asarray(t.data), n, k)
        if hf.endswith("q_proj.weight"):
            blocks = blocks.rows(qk_row_order(n, n_heads))
        elif hf.endswith("k_proj.weight"):
            blocks = blocks.rows(qk_row_order(n, n_kv_heads))
        out[f"{prefix}layers.{parts[1]}.{hf}_t"] = blocks
    return out


def pack_nbits(q: np.ndarray) -> np.ndarray:
    """q [N, K] (0..15) -> MatMulNBits' B [N, K/32, 16] uint8: weight 2i in the low nibble
    of byte i, weight 2i+1 in the high nibble."""
    n, k = q.shape
    pairs = q.reshape(n, k // QK, QK // 2, 2).astype(np.uint8)
    return (pairs[..., 0] | (pairs[..., 1] << 4)).astype(np.uint8)


def integer_zero_points(b: Q41) -> tuple[np.ndarray | None, np.ndarray]:
    """Split each block's offset m into an integer zero point z (0..15, nearest to -m/d)
    and a residual r = m + z·d, so that w = d·(q - z) + r. With z the kernel's 4-bit
    weights d·(q - z) carry almost all of w (as round-to-nearest ones would) and the
    residual term is small; with z = 0 the two terms would be large and cancel, which
    multiplies the error of int8 activations (accuracy level 4: 1.3% against 0.1%).
    Returns (z [N, K/32] uint8, r [N, K/32] float32), or (None, r) where some r is not
    exact in fp32 (then d·(q - z) + r would not be w bit for bit)."""
    ratio = np.divide(-b.m, b.d, out=np.zeros_like(b.m), where=b.d != 0)
    z = np.clip(np.rint(ratio), 0, 15).astype(np.uint8)
    r = b.m + z.astype(np.float32) * b.d               # z·d is exact (4-bit × fp16)
    if not np.array_equal(r - z.astype(np.float32) * b.d, b.m):
        return None, r
    n, k = b.q.shape
    qb = b.q.reshape(n, k // QK, QK).astype(np.float32)
    again = (b.d[..., None] * (qb - z[..., None]) + r[..., None]).reshape(n, k)
    return (z, r) if np.array_equal(again, b.dequantize()) else (None, r)


def pack_zero_points(z: np.ndarray) -> np.ndarray:
    """z [N, K/32] (0..15) -> MatMulNBits' 4-bit zero points [N * ceil(K/32 / 2)] uint8,
    two per byte, the even block in the low nibble, each row padded to whole bytes."""
    n, nb = z.shape
    padded = np.zeros((n, nb + nb % 2), np.uint8)
    padded[:, :nb] = z
    return (padded[:, 0::2] | (padded[:, 1::2] << 4)).reshape(-1).astype(np.uint8)


def _block_sums(x: str, k: int) -> tuple[str, list]:
    """Sum of x [.., K] over each block of 32 along K -> `{x}_q4sum` [.., K/32]."""
    return f"{x}_q4sum", [
        helper.make_node("Reshape", [x, f"native_q4_blocks_{k}"], [f"{x}_q4blocks"],
                         name=f"{x}_q4reshape"),
        helper.make_node("ReduceSum", [f"{x}_q4blocks", "native_q4_last_axis"], [f"{x}_q4sum"],
                         keepdims=0, name=f"{x}_q4blocksum")]


def apply_native_q4(model: onnx.ModelProto, blocks: dict[str, Q41],
                    accuracy_level: int) -> tuple[onnx.ModelProto, list[str], list[str]]:
    """Replace each MatMul(x, W[K, N]) whose W has checkpoint blocks equal to it bit for bit
    by MatMulNBits(x, d·(q - z)) + (block sums of x)·r; the block sums of one x are computed once
    for all its MatMuls (q, k, v; gate, up). In place; returns (model, replaced weight
    names, names whose values differ)."""
    g = model.graph
    inits = {t.name: t for t in g.initializer}
    nodes, done, differ, drop, sums, shapes = [], [], [], set(), {}, set()
    for node in g.node:
        w = node.input[1] if node.op_type == "MatMul" and len(node.input) == 2 else None
        b = blocks.get(w) if w in inits else None
        if b is None:
            nodes.append(node)
            continue
        zp, offsets = integer_zero_points(b) if _equal(inits[w], b) else (None, None)
        if zp is None:                              # not the checkpoint's, or r not exact
            differ.append(w)
            nodes.append(node)
            continue
        n, k = b.q.shape
        x = node.input[0]
        if x not in sums:
            sums[x], extra = _block_sums(x, k)
            nodes += extra
            shapes.add(k)
        g.initializer.extend([
            numpy_helper.from_array(pack_nbits(b.q), f"{w}_q4"),
            numpy_helper.from_array(b.d.reshape(-1), f"{w}_d"),
            numpy_helper.from_array(pack_zero_points(zp), f"{w}_z0"),
            numpy_helper.from_array(np.ascontiguousarray(offsets.T),     # r [K/32, N]
                                    f"{w}{OFFSETS_SUFFIX}")])
        nodes += [
            helper.make_node("MatMulNBits", [x, f"{w}_q4", f"{w}_d", f"{w}_z0"], [f"{w}_dq"],
                             domain="com.microsoft", K=k, N=n, bits=4, block_size=QK,
                             accuracy_level=accuracy_level, name=f"{w}_nbits"),
            helper.make_node("MatMul", [sums[x], f"{w}{OFFSETS_SUFFIX}"], [f"{w}_offsets"],
                             name=f"{w}_offsets"),
            helper.make_node("Add", [f"{w}_dq", f"{w}_offsets"], [node.output[0]],
                             name=f"{w}_sum")]
        drop.add(w)
        done.append(w)
    if done and not any(o.domain == "com.microsoft" for o in model.opset_import):
        model.opset_import.append(helper.make_opsetid("com.microsoft", 1))
    if shapes:                  # the block sums' shared constants, one per K size
        g.initializer.append(numpy_helper.from_array(np.array([-1], np.int64),
                                                     "native_q4_last_axis"))
        g.initializer.extend(numpy_helper.from_array(np.array([0, 0, k // QK, QK], np.int64),
                                                     f"native_q4_blocks_{k}") for k in shapes)
    set_nodes(g, nodes, drop)
    return model, done, differ


def apply_native_q4_decompress(model: onnx.ModelProto, blocks: dict[str, Q41]
                               ) -> tuple[onnx.ModelProto, list[str], list[str], float]:
    """OpenVINO's form, standard operators only: each matching W [K, N] is rebuilt as
    (Cast(q uint8 [K/32, 32, N]) - c) · d -> Reshape [K, N], c = -m/d per block
    ([K/32, 1, N] fp32), the asymmetric pattern OpenVINO's CPU plugin runs as compressed
    weights (fp32 compute). Not bit for bit: c rounds to fp32, so a weight may be off by
    an ulp or so. (Keeping the residual as apply_native_q4 does is exact, but its
    block-sum matmuls cost OpenVINO ~4 ms a step here.) In place; returns (model,
    replaced, differ, the largest |rebuilt - w| over max |w| of any replaced weight)."""
    g = model.graph
    inits = {t.name: t for t in g.initializer}
    nodes, done, differ, worst = [], [], [], 0.0
    for node in g.node:
        w = node.input[1] if node.op_type == "MatMul" and len(node.input) == 2 else None
        b = blocks.get(w) if w in inits else None
        if b is not None and not _equal(inits[w], b):
            differ.append(w)
        elif b is not None:
            n, k = b.q.shape
            d, m = b.d.T.reshape(k // QK, 1, n), b.m.T.reshape(k // QK, 1, n)
            q = b.q.T.reshape(k // QK, QK, n).copy()
            flat = d == 0                     # a constant block: w = m·(1 - 0)
            q[np.broadcast_to(flat, q.shape)] = 1
            c = np.where(flat, 0.0, -m / np.where(flat, 1.0, d)).astype(np.float32)
            d = np.where(flat, m, d).astype(np.float32)
            rebuilt = ((q.astype(np.float32) - c) * d).reshape(k, n)
            want = b.dequantize().T
            worst = max(worst, float(np.abs(rebuilt - want).max() / max(np.abs(want).max(), 1e-30)))
            g.initializer.remove(inits[w])
            g.initializer.extend([numpy_helper.from_array(q, f"{w}_u8"),
                                  numpy_helper.from_array(c, f"{w}_c"),
                                  numpy_helper.from_array(d, f"{w}_d"),
                                  numpy_helper.from_array(np.array([k, n], np.int64), f"{w}_shape")])
            nodes += [
                helper.make_node("Cast", [f"{w}_u8"], [f"{w}_f"], to=onnx.TensorProto.FLOAT,
                                 name=f"{w}_cast"),
                helper.make_node("Sub", [f"{w}_f", f"{w}_c"], [f"{w}_z"], name=f"{w}_sub"),
                helper.make_node("Mul", [f"{w}_z", f"{w}_d"], [f"{w}_s"], name=f"{w}_mul"),
                helper.make_node("Reshape", [f"{w}_s", f"{w}_shape"], [w], name=f"{w}_reshape")]
            done.append(w)
        nodes.append(node)
    set_nodes(g, nodes, drop=())
    return model, done, differ, worst


def _equal(init, b: Q41) -> bool:
    """The graph's fp32 initializer [K, N] is the blocks' dequantized weight, bit for bit."""
    wt = numpy_helper.to_array(init)
    return wt.shape == b.q.shape[::-1] and np.array_equal(wt, b.dequantize().T)


@functools.lru_cache(maxsize=1)
def checkpoint_blocks(path: Path | None, n_heads: int, n_kv_heads: int
                      ) -> tuple[str | None, dict[str, Q41]]:
    """(source name, blocks) of a backbone GGUF, read once per process; (None, {}) without
    one. The blocks are read-only: every stage that asks shares them."""
    if path is None:
        return None, {}
    return f"gguf:{Path(path).name}", read_checkpoint_blocks(Path(path), n_heads, n_kv_heads)
