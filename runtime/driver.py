"""The stage driver: the only code that sequences stages, fills the caches, chunks
prefill, picks the context rows and applies the repeat penalty. No torch.

The runtime's loop and the quantization report (quantize.report) both drive stages
through it, so the report measures the path that ships. A stage backend is any object
with encode / backbone / plan / reason_step (runtime.stages.OrtStages; test doubles in
runtime.testing).

- `Planner.plan_tick(frame)`: the KV strategy (docs/design.md, sequence semantics). The
  instruction and the strided frames 0, 4, 8, ... (with their notices) stay in the
  backbone's KV cache; the newest frame, when off the stride, is computed against them
  as transient (its K/V written after the stable prefix, the prefix not advanced, so the
  next frame overwrites them). Resets (edge.history) shrink the cache to the instruction
  (same text: its K/V are reused) or clear it and prefill the new instruction. Exact
  against full recomputation because attention is causal and the prefix is stable.
- `Reasoner`: one answer as a sequence of steps (a prefill of the context rows + BOS, then
  one token per decode step), greedy with the repeat penalty, resumable between ticks.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from edge.config import TOKENS_PER_FRAME, HistoryConfig, ModelConfig
from edge.contract import MAX_BACKBONE_T, max_reason_t, stage_specs
from edge.history import History
from edge.sensors import Frame, Preprocessor
from runtime.kvcache import KVCache
from runtime.scheduler import ReasonState
from runtime.stages import StageError

RESET_AFTER_FAULT = "restart after a stage fault"


def _timed(clock, spans: list, name: str, fn, *args):
    t0 = clock()
    out = fn(*args)
    spans.append((name, t0, clock()))
    return out



# --- planning --------------------------------------------------------------------------

@dataclass
class PlanResult:
    waypoints: np.ndarray           # [5, 2] m, the newest frame's
    p_end: float
    frame_index: int                # in the current history
    reset: str | None               # reset applied before this step (edge.history reason)
    attended: int                   # tokens the newest frame's last token saw (itself included)
    spans: list                     # (stage, start s, end s)
    note: str | None = None         # something the log should say (instruction truncated)


class Planner:
    """Frames in, plans out, with the backbone KV cache and the history rules."""

    def __init__(self, stages, cfg: ModelConfig, tokenizer, embeddings: np.ndarray, *,
                 history: HistoryConfig | None = None, seed: int = 0,
                 clock: Callable[[], float] = time.perf_counter,
                 preprocess: Callable | None = None):
        self.stages, self.cfg, self.tok, self.embeddings, self.clock = (
            stages, cfg, tokenizer, embeddings, clock)
        # edge.sensors.Preprocessor (one thread unless told), or what a test passes
        self.preprocess = preprocess or Preprocessor(threads=1)
        self.hcfg = history or cfg.history
        specs = stage_specs(cfg)
        self.cache = KVCache(specs["backbone"].inputs[2].shape)       # (L, 1, KVH, S, hd)
        self.encoder_inputs = specs["encoder"].inputs
        self.history = History(self.hcfg)
        d, h = cfg.backbone.dim, self.hcfg
        self.n_stable_slots = (h.max_frames - 1) // h.stride + 1
        # Final-norm hidden states of the frames in the sequence, by slot: strided frame i
        # at i // stride, the transient newest frame at the last slot. (F+1, 4, D)
        self.frame_hidden = np.zeros((self.n_stable_slots + 1, TOKENS_PER_FRAME, d), np.float32)
        self.instruction_ids = np.zeros((1, h.max_instruction_tokens), np.int64)
        self.instruction_mask = np.zeros((1, h.max_instruction_tokens), np.int64)
        self._rows = np.zeros((max(h.max_instruction_tokens, h.max_notice_tokens), d), np.float32)
        self._prefix: tuple[str, int] | None = None    # instruction whose K/V fill [0, n)
        self._broken: str | None = None    # why the next frame must start afresh
        self._note: str | None = None
        self.rng = np.random.default_rng(seed)

    @property
    def buffer_bytes(self) -> int:
        return (self.frame_hidden.nbytes + self._rows.nbytes + self.instruction_ids.nbytes * 2)

    def invalidate(self, reason: str = RESET_AFTER_FAULT) -> None:
        """The sequence is no longer trusted (a stage failed, the sensor clock restarted):
        start afresh next frame, with `reason` as that step's reset."""
        self._broken = reason

    def restart(self, zero: bool = False) -> None:
        """Forget the history and the cached K/V (zero=True also clears the arrays). The
        current instruction stays known, so a change on the next frame is still seen."""
        self.history.reset()
        self.cache.reset(0, zero=zero)
        self._prefix = None
        self._broken = None

    def plan_tick(self, frame: Frame) -> PlanResult:
        """Plan for one (valid) frame: the waypoints and P(end) of the newest frame."""
        forced, self._note = None, None
        if self._broken:
            forced = self._broken
            self.restart(zero=True)
        spans: list = []
        notice = self.tok.encode(frame.notice) if frame.notice else None
        index, reset = self.history.start_frame(frame.instruction, notice)
        reset = reset or forced
        self._broken = RESET_AFTER_FAULT        # until this step completes
        if index == 0:
            self._begin_sequence(frame.instruction, spans)
        inputs = _timed(self.clock, spans, "preprocess", self.preprocess, frame, self.rng)
        inputs["instruction_ids"] = self.instruction_ids
        inputs["instruction_mask"] = self.instruction_mask
        tokens = _timed(self.clock, spans, "encode", self.stages.encode, inputs)     # (4, D)
        stable = index % self.hcfg.stride == 0
        past = self.cache.length
        hidden, new_k, new_v = _timed(self.clock, spans, "backbone", self.stages.backbone,
                                      tokens, past, self.cache)                  # (4, D)
        self.cache.commit(past, new_k, new_v, keep=stable)
        slot = index // self.hcfg.stride if stable else self.n_stable_slots
        self.frame_hidden[slot] = hidden
        # A notice after a transient frame cannot reach this step's outputs (causal) and
        # leaves the sequence with its frame, so only a strided frame's notice is computed.
        if stable and self.history.notice_of(index):
            self._append_tokens(self.history.notice_of(index), "notice", spans)
        waypoints, p_end = _timed(self.clock, spans, "plan", self.stages.plan,
                                  self.frame_hidden[slot, -1])
        waypoints = np.array(waypoints, dtype=np.float32)
        if not (np.isfinite(waypoints).all() and math.isfinite(p_end)):
            raise StageError("plan_heads: non-finite waypoints or P(end)")
        self.history.finish_frame(p_end)
        self._broken = None
        return PlanResult(waypoints, p_end, index, reset, past + TOKENS_PER_FRAME, spans,
                          self._note)

    def _begin_sequence(self, instruction: str, spans: list) -> None:
        """A fresh history: keep the instruction's K/V if it is the same text, else prefill."""
        if self._prefix is not None and self._prefix[0] == instruction:
            self.cache.reset(self._prefix[1])
            return
        full = self.tok.encode(instruction)
        ids = full[:self.hcfg.max_instruction_tokens]     # as the reference: the first 64
        if len(full) > len(ids):
            self._note = (f"instruction truncated to its first {len(ids)} of {len(full)} "
                          f"tokens (as the reference model does)")
        self._prefix = None
        self.cache.reset(0)
        self.instruction_ids.fill(0)
        self.instruction_mask.fill(0)
        self.instruction_ids[0, :len(ids)] = ids
        self.instruction_mask[0, :len(ids)] = 1
        if ids:
            self._append_tokens(ids, "prefill", spans)
        self._prefix = (instruction, len(ids))

    def _append_tokens(self, ids: list[int], name: str, spans: list) -> None:
        """Embed token ids and keep them in the cache, up to 64 tokens a backbone call."""
        rows = self._rows[:len(ids)]
        for i, t in enumerate(ids):
            rows[i] = self.embeddings[t]                 # fp16 tables are widened here
        for s in range(0, len(ids), MAX_BACKBONE_T):
            chunk = rows[s:s + MAX_BACKBONE_T]
            past = self.cache.length
            _, new_k, new_v = _timed(self.clock, spans, name, self.stages.backbone,
                                     chunk, past, self.cache)
            self.cache.commit(past, new_k, new_v, keep=True)

    def context_rows(self, out: np.ndarray) -> int:
        """Write the reasoning context (4 hidden rows of each of the newest context_frames
        frames of the sequence, oldest first) into out[:C]; return C. Valid right after
        a successful plan_tick."""
        n, stride = self.history.n_frames, self.hcfg.stride
        if n == 0:
            return 0
        slots = list(range((n - 1) // stride + 1))
        if (n - 1) % stride:
            slots.append(self.n_stable_slots)
        take = slots[-self.cfg.reasoning.context_frames:]
        for j, slot in enumerate(take):
            out[j * TOKENS_PER_FRAME:(j + 1) * TOKENS_PER_FRAME] = self.frame_hidden[slot]
        return len(take) * TOKENS_PER_FRAME

    def warm_up(self) -> None:
        """Run every planning stage once at its largest shapes, then forget it all."""
        ins = {t.name: np.zeros(t.shape, t.dtype) for t in self.encoder_inputs}
        self.stages.encode(ins)
        s, d = self.cache.slots, self.cfg.backbone.dim
        for t, past in ((MAX_BACKBONE_T, 0), (MAX_BACKBONE_T, s - MAX_BACKBONE_T),
                        (TOKENS_PER_FRAME, s - TOKENS_PER_FRAME)):
            self.stages.backbone(np.zeros((t, d), np.float32), past, self.cache)
        self.stages.plan(np.zeros(d, np.float32))
        self.restart(zero=True)


# --- reasoning -------------------------------------------------------------------------

class Reasoner:
    """One answer at a time, one step per call; preallocated, resumable across ticks."""

    def __init__(self, stages, cfg: ModelConfig, tokenizer, embeddings: np.ndarray):
        self.stages, self.cfg, self.tok, self.embeddings = stages, cfg, tokenizer, embeddings
        r, d, v = cfg.reasoning, cfg.backbone.dim, cfg.backbone.vocab_size
        self.max_new, self.penalty = r.max_new_tokens, r.repeat_penalty
        self.cache = KVCache(stage_specs(cfg)["reason"].inputs[2].shape)   # (Lr, 1, KVHr, Sr, hdr)
        self._context = np.zeros((max_reason_t(cfg), d), np.float32)        # rows + BOS
        self._row = np.zeros((1, d), np.float32)                             # last token's embedding
        self._logits = np.zeros(v, np.float32)
        self._ids = np.zeros(max(self.max_new, 1), np.int64)
        self._unique = np.zeros(max(self.max_new, 1), np.int64)
        self._seen = np.zeros(v, bool)
        self._n_context = self.n_tokens = self._n_unique = 0
        self.phase = "idle"                  # 'idle' | 'prefill' | 'decode'
        self.started_tick = -1
        self.started_s = 0.0
        self.compute_s = 0.0
        self.why = ""

    @property
    def buffer_bytes(self) -> int:
        return sum(a.nbytes for a in (self._context, self._row, self._logits, self._ids,
                                      self._unique, self._seen))

    @property
    def state(self) -> ReasonState:
        return ReasonState(self.phase, self.n_tokens, self.max_new)

    @property
    def active(self) -> bool:
        return self.phase != "idle"

    def start(self, planner: Planner, tick: int, now_s: float, why: str) -> None:
        """Snapshot the context of the tick just planned; the answer starts with a prefill."""
        c = planner.context_rows(self._context)
        self._context[c] = self.embeddings[self.tok.bos_id]
        self._n_context = c + 1
        self.cache.reset(0)
        self._seen[self._unique[:self._n_unique]] = False
        self.n_tokens = self._n_unique = 0
        self.phase = "prefill" if self.max_new > 0 else "idle"
        self.started_tick, self.started_s, self.compute_s, self.why = tick, now_s, 0.0, why

    def abort(self) -> None:
        self.phase = "idle"

    def step(self) -> bool:
        """Run one step (prefill or decode); True when the answer is complete."""
        if self.phase == "prefill":
            embeds, past = self._context[:self._n_context], 0
        elif self.phase == "decode":
            embeds, past = self._row, self.cache.length
        else:
            raise RuntimeError("no answer in progress")
        logits, new_k, new_v = self.stages.reason_step(embeds, past, self.cache)
        self.cache.commit(past, new_k, new_v, keep=True)
        np.copyto(self._logits, logits)
        if self._n_unique and self.penalty != 1.0:        # CTRL-style, generated ids only
            ids = self._unique[:self._n_unique]
            picked = self._logits[ids]
            self._logits[ids] = np.where(picked > 0, picked / self.penalty, picked * self.penalty)
        token = int(np.argmax(self._logits))
        if token == self.tok.eos_id:
            self.phase = "idle"
            return True
        self._ids[self.n_tokens] = token
        self.n_tokens += 1
        if not self._seen[token]:
            self._seen[token] = True
            self._unique[self._n_unique] = token
            self._n_unique += 1
        if self.n_tokens >= self.max_new:
            self.phase = "idle"
            return True
        self._row[0] = self.embeddings[token]
        self.phase = "decode"
        return False

    def answer_ids(self) -> list[int]:
        return [int(i) for i in self._ids[:self.n_tokens]]

    def warm_up(self, measure: Callable[[str, float], None], clock, decode_steps: int = 4) -> None:
        """Prefill at the largest T and a few decodes at the last slots; report their times."""
        d = self.cfg.backbone.dim
        t0 = clock()
        self.stages.reason_step(np.zeros((self._context.shape[0], d), np.float32), 0, self.cache)
        measure("prefill", clock() - t0)
        for i in range(decode_steps):
            t0 = clock()
            self.stages.reason_step(self._row, self.cache.slots - 1 - i, self.cache)
            measure("decode", clock() - t0)
        self.cache.reset(0, zero=True)
        self.phase = "idle"
