"""The contract between quantize and runtime (no torch): what a bundle holds and how.

- The stage I/O table of docs/design.md as data: names, dtypes, shapes. Shapes hold ints
  and symbol strings ("T"). The exporter declares it, the writer copies it into the
  manifest, the loader and the stage driver read cache shapes and lengths from it.
- `io_mismatch`: the one comparison of an I/O table against the table here (graph,
  manifest or session side).
- The bundle format: name, version, file names, hashing.
- The names both sides match on: precisions, tick actions, reasoning phases and events,
  span (stage) names.
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path

from edge.config import (FRONT_SIZE, MAX_POINTS, N_WAYPOINTS, POINT_FEATURES, SIDE_SIZE,
                         TOKENS_PER_FRAME, ModelConfig)

# --- bundle format -----------------------------------------------------------------------

FORMAT = "dsdrive-edge-bundle"
VERSION = 1
MANIFEST = "manifest.json"
EMBEDDINGS = "embed_tokens.npy"
EMBEDDING_SCALES = "embed_scales.npy"     # a Q8_0 table's fp16 scales (edge.token_table)
TOKENIZER = "tokenizer.json"
TOKENIZER_CONFIG = "tokenizer_config.json"   # beside tokenizer.json (edge.tokenizer.CONFIG_NAME)
GOLDEN = "golden.npz"


def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    """Hex sha256 of a file: the writer records it, the loader checks it."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


# --- shared names ---------------------------------------------------------------------------

class Precision(StrEnum):
    """What quantize writes per stage (the manifest's `precision`)."""
    FP32 = "fp32"
    INT8 = "int8"
    INT4 = "int4"


class TickAction(StrEnum):
    """What a tick published: a new plan, the last control held, or SAFE_STOP."""
    PLAN = "plan"
    HOLD = "hold"
    SAFE_STOP = "safe_stop"


class ReasonPhase(StrEnum):
    IDLE = "idle"
    PREFILL = "prefill"       # context rows + BOS, one step
    DECODE = "decode"         # one token a step


class ReasonEventKind(StrEnum):
    START = "start"
    ANSWER = "answer"
    ABORT = "abort"
    FAULT = "fault"


class Span(StrEnum):
    """Timed spans of a tick (TickRecord.spans, stage_ms, traces, the profiler's rows).
    Reasoning steps are `reason:prefill` / `reason:decode` (Span.reason(phase))."""
    PREPROCESS = "preprocess"
    ENCODE = "encode"
    BACKBONE = "backbone"
    PREFILL = "prefill"       # instruction tokens into the backbone cache
    NOTICE = "notice"         # notice tokens after a strided frame
    PLAN = "plan"

    @staticmethod
    def reason(phase: str) -> str:
        return f"reason:{phase}"


# --- stage I/O table ------------------------------------------------------------------------

STAGES = ("encoder", "backbone", "plan_heads", "reason")
MAX_BACKBONE_T = 64                       # tokens per backbone call (instruction prefill)
# Reasoning prefill: context rows (4 per frame) + BOS; decode steps use T = 1.


def max_reason_t(cfg: ModelConfig) -> int:
    return cfg.reasoning.context_frames * TOKENS_PER_FRAME + 1


@dataclass(frozen=True)
class TensorSpec:
    name: str
    dtype: str                            # numpy name: "float32" | "int64"
    shape: tuple[int | str, ...]

    def to_dict(self) -> dict:
        return {"name": self.name, "dtype": self.dtype, "shape": list(self.shape)}


@dataclass(frozen=True)
class StageSpec:
    name: str
    inputs: tuple[TensorSpec, ...]
    outputs: tuple[TensorSpec, ...]
    dynamic: dict[str, tuple[int, int]]   # symbol -> (min, max), e.g. {"T": (1, 64)}

    @property
    def file(self) -> str:
        return f"{self.name}.onnx"

    def io_dict(self) -> dict:
        return {"inputs": [t.to_dict() for t in self.inputs],
                "outputs": [t.to_dict() for t in self.outputs]}


def _f32(name, *shape):
    return TensorSpec(name, "float32", tuple(shape))


def _i64(name, *shape):
    return TensorSpec(name, "int64", tuple(shape))


def stage_specs(cfg: ModelConfig) -> dict[str, StageSpec]:
    """design.md's stage table for one preset, in STAGES order."""
    bb, r = cfg.backbone, cfg.reasoning
    d, n_instr = bb.dim, cfg.history.max_instruction_tokens
    cache = (bb.n_layers, 1, bb.n_kv_heads, cfg.max_seq_len, bb.head_dim)
    r_hd = bb.dim // r.n_heads
    r_cache = (r.n_layers, 1, r.n_kv_heads, r.max_seq_len, r_hd)
    side = (1, 3, SIDE_SIZE, SIDE_SIZE)
    encoder = StageSpec(
        "encoder",
        inputs=(_f32("front", 1, 3, FRONT_SIZE, FRONT_SIZE), _f32("left", *side),
                _f32("right", *side), _f32("rear", *side), _f32("focus", *side),
                _f32("lidar", 1, MAX_POINTS, POINT_FEATURES), _i64("lidar_cells", 1, MAX_POINTS),
                _f32("speed", 1, 1), _i64("instruction_ids", 1, n_instr),
                _i64("instruction_mask", 1, n_instr)),
        outputs=(_f32("frame_tokens", 1, TOKENS_PER_FRAME, d),),
        dynamic={})
    backbone = StageSpec(
        "backbone",
        inputs=(_f32("embeds", 1, "T", d), _i64("past_len", 1),
                _f32("past_key", *cache), _f32("past_value", *cache)),
        outputs=(_f32("hidden", 1, "T", d), _f32("new_key", *cache[:3], "T", cache[4]),
                 _f32("new_value", *cache[:3], "T", cache[4])),
        dynamic={"T": (1, MAX_BACKBONE_T)})
    plan_heads = StageSpec(
        "plan_heads",
        inputs=(_f32("hidden", 1, d),),
        outputs=(_f32("waypoints", 1, N_WAYPOINTS, 2), _f32("end_logits", 1, 2)),
        dynamic={})
    reason = StageSpec(
        "reason",
        inputs=(_f32("embeds", 1, "T", d), _i64("past_len", 1),
                _f32("past_key", *r_cache), _f32("past_value", *r_cache)),
        outputs=(_f32("logits", 1, bb.vocab_size),
                 _f32("new_key", *r_cache[:3], "T", r_cache[4]),
                 _f32("new_value", *r_cache[:3], "T", r_cache[4])),
        dynamic={"T": (1, max_reason_t(cfg))})
    return {s.name: s for s in (encoder, backbone, plan_heads, reason)}


def io_mismatch(side: str, have: tuple[TensorSpec, ...], want: tuple[TensorSpec, ...],
                have_is: str, want_is: str) -> str | None:
    """Why the `side` ("input" / "output") table `have` is not `want`, or None. The one
    comparison: the writer (graph against this table), the loader (manifest against this
    table) and the stage backend (session against the manifest) all use it. Same names in
    order, same dtypes, every int dim equal, a symbolic dim of `want` symbolic in `have`
    (a str: onnxruntime's None for an unnamed symbolic dim is passed as "?")."""
    hn, wn = [t.name for t in have], [t.name for t in want]
    if hn != wn:
        return f"{side}s {hn} {have_is} disagree with {wn} {want_is}"
    for h, w in zip(have, want):
        same = h.dtype == w.dtype and len(h.shape) == len(w.shape) and all(
            (isinstance(a, str) if isinstance(b, str) else a == b)
            for a, b in zip(h.shape, w.shape))
        if not same:
            return (f"{side} {h.name} is {h.dtype} {list(h.shape)} {have_is}, "
                    f"{w.dtype} {list(w.shape)} {want_is}")
    return None
