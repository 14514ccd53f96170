"""Calibrated 4-bit weights for the backbone: GPTQ (Frantar et al., 2022), written here
over numpy, packed by onnxruntime's MatMulNBits helper.

For weights that were never on a 4-bit grid (the llama-1b preset, a checkpoint without
GGUF blocks), round to nearest leaves each block's error where it falls. GPTQ quantizes a
matrix column by column along K and spreads each column's error onto the columns not yet
quantized, weighted by the inverse Hessian H = 2 X^T X of that MatMul's input X, so the
output error on the calibration inputs is what it minimises. The result is the same
MatMulNBits (uint4, blocks of 32 along K, a uint4 zero point per block) as RTN: no cost at
run time. onnxruntime's own GPTQ (its copy of Intel Neural Compressor) re-derives each
block's grid from the fake-quantized weights and runs the model once per input tensor
(180 times for smol); here one run per feed gathers every Hessian, and the integers are
the ones GPTQ chose.

Calibration (`backbone_calibration`), none of it scored by the accuracy report: the
backbone's car inputs, [instruction ; frame tokens] sequences of SyntheticSource(seed 7)
through the reference encoder (the report drives seed 1); the teacher's think-and-answer
text of seed 7's frames; and English text the fp32 backbone samples itself from BOS
(data-free calibration as in LLM-QAT; the report's perplexity text is other prose).
Measured on smol without the checkpoint's blocks: perplexity +11.1% with the first two
alone, +4.0% with the sampled text (RTN +12.9%). Each feed is one call from position 0
(past_len 0), at most MAX_BACKBONE_T rows.
"""
from __future__ import annotations

import re
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnx

from edge.contract import MAX_BACKBONE_T
from edge.history import kept_frames
from quantize.fuse import set_nodes
from quantize.report import TorchSide, eval_data
from runtime.driver import cache_shape
from world.source import SyntheticSource
from world.teacher import teacher_text

CALIBRATION_SEED = 7              # not the report's evaluation seed (1)


@dataclass(frozen=True)
class Gptq:
    """GPTQ weight-only pass (needs the stage's calibration feeds in QuantContext).

    block_size: weights per scale along K; percdamp: the share of the mean Hessian diagonal
    added to it (numerical damping). Columns go in the order of K (no act-order), so each
    block of K is contiguous, as MatMulNBits stores it.
    """
    bits: int = 4
    block_size: int = 32
    symmetric: bool = False
    accuracy_level: int = 4
    exclude: tuple[str, ...] = ()    # weight names (regex fullmatch) this pass leaves alone
    percdamp: float = 0.01

    def settings(self, samples: int = 0) -> dict:
        return {"method": "weight-only block-wise (MatMulNBits, GPTQ)", "bits": self.bits,
                "block_size": self.block_size, "symmetric": self.symmetric,
                "accuracy_level": self.accuracy_level, "block_axis": "K (input features)",
                "ops": ["MatMul"], "percdamp": self.percdamp,
                "calibration": {"samples": samples, "seed": CALIBRATION_SEED,
                                "what": "drives, teacher text, sampled text (backbone_calibration)"},
                **({"exclude": list(self.exclude)} if self.exclude else {})}

    def apply(self, model: onnx.ModelProto, ctx, workdir: Path) -> tuple[onnx.ModelProto, dict]:
        targets = gptq_targets(model, self)
        if not targets:                  # an earlier pass took them all (the checkpoint's)
            return model, {**self.settings(), "matmuls": 0}
        if ctx.calibration is None:
            raise ValueError("GPTQ needs calibration feeds")
        feeds = list(ctx.calibration())
        return apply_gptq(model, self, feeds, targets), {**self.settings(len(feeds)),
                                                         "matmuls": len(targets)}


def gptq_targets(model: onnx.ModelProto, cfg: Gptq) -> list:
    """The MatMuls GPTQ quantizes: on a 2-D fp32 initializer read by that node alone, not in
    cfg.exclude; Gemm is left alone (the backbone has none)."""
    inits = {t.name: t for t in model.graph.initializer}
    uses = Counter(i for n in model.graph.node for i in n.input)
    return [n for n in model.graph.node if n.op_type == "MatMul" and n.input[1] in inits
            and len(inits[n.input[1]].dims) == 2 and uses[n.input[1]] == 1
            and inits[n.input[1]].data_type == onnx.TensorProto.FLOAT
            and not any(re.fullmatch(p, n.input[1]) for p in cfg.exclude)]


def apply_gptq(model: onnx.ModelProto, cfg: Gptq, feeds: list[dict],
               targets: list | None = None) -> onnx.ModelProto:
    """model with the targets (gptq_targets) as GPTQ MatMulNBits. One run per feed collects
    every target's input, Hessians for all at once (onnxruntime's gptq_quantize runs every
    feed once per input tensor: 180 for smol)."""
    # onnxruntime is imported here, not at the top: importing it writes a session file to
    # TMPDIR, which `quantize` must only do once its signal handlers are in place
    from onnxruntime.quantization.neural_compressor.weight_only import \
        make_matmul_weight_only_node
    targets = gptq_targets(model, cfg) if targets is None else targets
    inits = {t.name: t for t in model.graph.initializer}
    hessians = input_hessians(model, sorted({n.input[0] for n in targets}), feeds)
    chosen = {id(n) for n in targets}
    nodes = []
    for node in model.graph.node:
        if id(node) not in chosen:
            nodes.append(node)
            continue
        w = onnx.numpy_helper.to_array(inits[node.input[1]]).astype(np.float64)   # [K, N]
        q, scale, zp = gptq_matrix(w, hessians[node.input[0]], cfg)
        k, n = w.shape
        q_node, new_inits = make_matmul_weight_only_node(
            node, (k, n), cfg.bits, cfg.block_size, k // cfg.block_size, q, scale,
            None if cfg.symmetric else zp, accuracy_level=cfg.accuracy_level)
        nodes.append(q_node)
        model.graph.initializer.extend(new_inits)
    set_nodes(model.graph, nodes, drop={n.input[1] for n in targets})
    return model


def input_hessians(model: onnx.ModelProto, names: list[str],
                   feeds: list[dict]) -> dict[str, np.ndarray]:
    """{tensor name: H [K, K] float64 = 2 X^T X / rows} over every feed's rows of X."""
    import onnxruntime as ort                      # here, not at the top: see apply_gptq
    aug = onnx.ModelProto()
    aug.CopyFrom(model)
    aug.graph.output.extend(onnx.helper.make_empty_tensor_value_info(n) for n in names)
    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
    sess = ort.InferenceSession(aug.SerializeToString(), so, providers=["CPUExecutionProvider"])
    inputs = [i.name for i in sess.get_inputs()]
    sums: dict[str, np.ndarray] = {}
    rows = 0
    for f in feeds:
        outs = sess.run(names, {n: np.ascontiguousarray(f[n]) for n in inputs})
        for name, x in zip(names, outs):
            x = x.reshape(-1, x.shape[-1]).astype(np.float64)             # [rows, K]
            sums[name] = sums.get(name, 0.0) + x.T @ x
        rows += int(np.prod(outs[0].shape[:-1]))
    return {n: 2.0 * h / rows for n, h in sums.items()}


def gptq_matrix(w: np.ndarray, h: np.ndarray, cfg: Gptq, blocksize: int = 128
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """GPTQ of w [K, N] (y = x @ w) under the input Hessian h [K, K]: (q [N * K/g, g] uint8,
    scale [N * K/g, 1] float32, zero point [N * K/g, 1] uint8), g = cfg.block_size, rows
    ordered output-major as MatMulNBits packs them. Columns of K in order; each block's
    scale and zero point come from its weights as updated when the block starts."""
    k, n = w.shape
    g, maxq = cfg.block_size, 2 ** cfg.bits - 1
    if k % g or blocksize % g:
        raise ValueError(f"K {k} and blocksize {blocksize} must be multiples of {g}")
    wt = w.T.copy()                                                         # [N, K]
    h = h.copy()
    dead = np.diag(h) == 0
    h[dead, dead] = 1.0
    wt[:, dead] = 0.0
    h[np.diag_indices(k)] += cfg.percdamp * np.mean(np.diag(h))
    hinv = np.linalg.cholesky(np.linalg.inv(h)).T                          # upper factor
    q = np.zeros((n, k), np.uint8)
    scale = np.zeros((n, k // g))
    zp = np.zeros((n, k // g))
    for b0 in range(0, k, blocksize):
        b1 = min(b0 + blocksize, k)
        w1, err = wt[:, b0:b1].copy(), np.zeros((n, b1 - b0))
        for i in range(b1 - b0):
            col = b0 + i
            if col % g == 0:
                scale[:, col // g], zp[:, col // g] = _grid(w1[:, i:i + g], maxq, cfg.symmetric)
            s, z = scale[:, col // g], zp[:, col // g]
            qi = np.clip(np.round(w1[:, i] / s) + z, 0, maxq)
            q[:, col] = qi
            e = (w1[:, i] - s * (qi - z)) / hinv[col, col]
            w1[:, i:] -= np.outer(e, hinv[col, col:b1])
            err[:, i] = e
        wt[:, b1:] -= err @ hinv[b0:b1, b1:]
    return (q.reshape(-1, g), scale.reshape(-1, 1).astype(np.float32),
            zp.reshape(-1, 1).astype(np.uint8))


def _grid(block: np.ndarray, maxq: int, symmetric: bool) -> tuple[np.ndarray, np.ndarray]:
    """(scale, zero point) per row of block [N, g] over its range (0 included, as RTN's)."""
    lo, hi = np.minimum(block.min(1), 0.0), np.maximum(block.max(1), 0.0)
    if symmetric:
        hi = np.maximum(-lo, hi)
        lo = -hi
    s = (hi - lo) / maxq
    s[s == 0] = 1.0
    return s, np.clip(np.round(-lo / s), 0, maxq)


def backbone_calibration(ref, tokenizer, drives: int = 8, frames: int = 16,
                         text_frames: int = 48, generated: int = 24
                         ) -> list[dict[str, np.ndarray]]:
    """Backbone feeds (embeds [1, T, D], past_len [1] = 0, zero caches), T <= 64: one per
    drive (its [instruction ; kept frames] sequence, the reference encoder's tokens), one
    per 64-token window of the teacher text of `text_frames` frames, all of seed 7, and
    `generated` texts of 64 tokens that the fp32 backbone samples itself from BOS."""
    cfg = ref.cfg
    side = TorchSide(ref.model)
    seqs = []
    for ep in eval_data(cfg, tokenizer, drives, frames, seed=CALIBRATION_SEED).episodes:
        tokens = [side.encode(ep.encoder_feeds(i)) for i in range(len(ep.frames))]
        kept = kept_frames(len(tokens), cfg.history.stride)
        seq = np.concatenate([side.embed(ep.instruction_ids[0, :ep.n_instr])]
                             + [tokens[f] for f in kept], 0)
        seqs.append(seq[:MAX_BACKBONE_T])
    source = SyntheticSource(seed=CALIBRATION_SEED)
    frames_at = range(0, 5 * text_frames, 5)
    truths = [source.scene_at(i)[1] for i in frames_at]
    text = " ".join(teacher_text(t, t.speed, source.waypoints_at(i), variant=i)
                    for i, t in zip(frames_at, truths))
    ids = tokenizer.encode(text)
    seqs += [side.embed(ids[i:i + MAX_BACKBONE_T])
             for i in range(0, len(ids) - 1, MAX_BACKBONE_T)]
    rng = np.random.default_rng(CALIBRATION_SEED)
    if generated:
        seqs += list(side.embed(_sample(side, tokenizer.bos_id, generated, MAX_BACKBONE_T, rng)))
    zeros = np.zeros(cache_shape(cfg, "backbone"), np.float32)     # shared by every feed
    return [{"embeds": s[None].astype(np.float32), "past_len": np.zeros(1, np.int64),
             "past_key": zeros, "past_value": zeros} for s in seqs]


def _sample(side, bos_id: int, count: int, n: int, rng, top_k: int = 40) -> np.ndarray:
    """count texts of n tokens [count, n] from BOS, sampled from the reference's top_k
    next-token probabilities (logits: the tied table), all at once, recomputing the
    prefix each step (n is small)."""
    torch = side.torch
    ids = np.full((count, 1), bos_id, np.int64)
    while ids.shape[1] < n:
        with torch.no_grad():
            h = side.model.llm_model(torch.from_numpy(side.embed(ids)))[:, -1].numpy()
        logits = (h @ side.table.T).astype(np.float64)                      # [count, V]
        top = np.argpartition(logits, -top_k, axis=1)[:, -top_k:]
        p = np.exp(np.take_along_axis(logits, top, 1) - logits.max(1, keepdims=True))
        pick = [rng.choice(t, p=q / q.sum()) for t, q in zip(top, p)]
        ids = np.concatenate([ids, np.array(pick, np.int64)[:, None]], 1)
    return ids
