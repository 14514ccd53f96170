"""The stage driver: the only code that sequences stages, fills the caches, chunks
prefill, picks the context rows and applies the repeat penalty. No torch.

The runtime's loop and the quantization report (quantize.report) both drive stages
through it, so the report measures the path that ships. The stage backend is a
runtime.backend.StageBackend.

- `Planner.plan_tick(frame)` (the loop) and `Planner.plan_inputs(sensors, instruction)`
  (already preprocessed inputs: the accuracy report): the KV strategy (docs/design.md,
  sequence semantics). The instruction and the strided frames 0, 4, 8, ... (with their
  notices) stay in the backbone's KV cache; the newest frame, when off the stride, is
  computed against them as transient (its K/V written after the stable prefix, the
  prefix not advanced, so the next frame overwrites them). Resets (edge.history) shrink
  the cache to the instruction (same text: its K/V are reused) or clear it and prefill
  the new instruction. Exact against full recomputation because attention is causal and
  the prefix is stable.
- `Reasoner`: one answer as a sequence of steps (a prefill of the context rows + BOS, then
  one token per decode step), greedy with the repeat penalty, resumable between ticks.
  The report also runs it for exactly n tokens (stop_at_eos=False) and teacher-forced
  (`step(force=token)`).

Cache shapes and the most tokens a decoder call takes come from the stage I/O table
(edge.contract.stage_specs) alone; the sequence rules from edge.history.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from edge.config import TOKENS_PER_FRAME, HistoryConfig, ModelConfig
from edge.contract import ReasonPhase, Span, stage_specs
from edge.history import History, apply_repeat_penalty, is_stable, pad_instruction
from edge.sensors import Frame, Preprocessor
from runtime.backend import StageBackend
from runtime.kvcache import KVCache
from runtime.scheduler import ReasonState
from runtime.stages import StageError

RESET_AFTER_FAULT = "restart after a stage fault"


def cache_shape(cfg: ModelConfig, stage: str) -> tuple[int, ...]:
    """(L, 1, KVH, S, hd): a decoder stage's past_key in the stage I/O table."""
    return next(t.shape for t in stage_specs(cfg)[stage].inputs if t.name == "past_key")


def max_call_tokens(cfg: ModelConfig, stage: str) -> int:
    """The most tokens one call of a decoder stage takes (the table's bound on its T)."""
    return stage_specs(cfg)[stage].dynamic["T"][1]


def _timed(clock, spans: list, name: str, fn, *args):
    t0 = clock()
    out = fn(*args)
    spans.append((name, t0, clock()))
    return out


# --- planning --------------------------------------------------------------------------

@dataclass(frozen=True)
class PlanResult:
    waypoints: np.ndarray           # [5, 2] m, the newest frame's
    p_end: float
    frame_index: int                # in the current history
    reset: str | None               # reset applied before this step (edge.history reason)
    attended: int                   # tokens the newest frame's last token saw (itself included)
    spans: list                     # (Span, start s, end s)
    note: str | None = None         # something the log should say (instruction truncated)
    # Views of the Planner's buffers, valid until its next step (copy what you keep):
    hidden: np.ndarray | None = None        # [D] the final-norm row the heads read
    frame_tokens: np.ndarray | None = None  # [4, D] the encoder's output for this frame


class Planner:
    """Frames in, plans out, with the backbone KV cache and the history rules."""

    def __init__(self, stages: StageBackend, cfg: ModelConfig, tokenizer, embeddings: np.ndarray, *,
                 history: HistoryConfig | None = None, seed: int = 0,
                 clock: Callable[[], float] = time.perf_counter,
                 preprocess: Callable | None = None):
        self.stages, self.cfg, self.tok, self.embeddings, self.clock = (
            stages, cfg, tokenizer, embeddings, clock)
        # edge.sensors.Preprocessor (one thread unless told), or what a test passes
        self.preprocess = preprocess or Preprocessor(cfg.vision, threads=1)
        self.hcfg = history or cfg.history
        self.cache = KVCache(cache_shape(cfg, "backbone"))         # (L, 1, KVH, S, hd)
        # a prefill chunk, tokens: the stages' own bound where they have one (an OpenVINO
        # backbone compiled for the 4-token step alone), else the table's
        limit = getattr(stages, "max_call_tokens", None)
        self.max_t = limit("backbone") if limit else max_call_tokens(cfg, "backbone")
        self.encoder_inputs = stage_specs(cfg)["encoder"].inputs
        self.history = History(self.hcfg)
        d, h = cfg.backbone.dim, self.hcfg
        self.n_stable_slots = (h.max_frames - 1) // h.stride + 1
        # Final-norm hidden states of the frames in the sequence, by slot: strided frame i
        # at i // stride, the transient newest frame at the last slot. (F+1, 4, D)
        self.frame_hidden = np.zeros((self.n_stable_slots + 1, TOKENS_PER_FRAME, d), np.float32)
        self.instruction_ids = np.zeros((1, h.max_instruction_tokens), np.int64)
        self.instruction_mask = np.zeros((1, h.max_instruction_tokens), np.int64)
        # the encoder's feeds: the sensors of the frame (updated per step) + the instruction
        self._feeds = {"instruction_ids": self.instruction_ids,
                       "instruction_mask": self.instruction_mask}
        self._rows = np.zeros((self.max_t, d), np.float32)   # embeddings of one chunk (T, D)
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
        self._prefix = self._broken = None

    def plan_tick(self, frame: Frame) -> PlanResult:
        """Plan for one (valid) frame: the waypoints and P(end) of the newest frame."""
        spans: list = []
        sensors = _timed(self.clock, spans, Span.PREPROCESS, self.preprocess, frame, self.rng)
        notice = self.tok.encode(frame.notice) if frame.notice else None
        return self.plan_inputs(sensors, frame.instruction, notice, spans)

    def plan_inputs(self, sensors: dict[str, np.ndarray], instruction: str,
                    notice_ids: list[int] | None = None, spans: list | None = None) -> PlanResult:
        """Plan for one frame given its preprocessed sensors (the encoder's inputs but the
        instruction's, as edge.sensors.preprocess returns them; read, not kept)."""
        spans = [] if spans is None else spans
        forced, self._note = None, None
        if self._broken:
            forced = self._broken
            self.restart(zero=True)
        index, reset = self.history.start_frame(instruction, notice_ids)
        reset = reset or forced
        self._broken = RESET_AFTER_FAULT        # until this step completes
        if index == 0:
            self._begin_sequence(instruction, spans)
        self._feeds.update(sensors)
        tokens = _timed(self.clock, spans, Span.ENCODE, self.stages.encode, self._feeds)  # (4, D)
        stable = is_stable(index, self.hcfg.stride)
        past = self.cache.length
        hidden, new_k, new_v = _timed(self.clock, spans, Span.BACKBONE, self.stages.backbone,
                                      tokens, past, self.cache)                  # (4, D)
        self.cache.commit(past, new_k, new_v, keep=stable)
        slot = self._slot(index)
        self.frame_hidden[slot] = hidden
        # A notice after a transient frame cannot reach this step's outputs (causal) and
        # leaves the sequence with its frame, so only a strided frame's notice is computed.
        if stable and self.history.notice_of(index):
            self.append_tokens(self.history.notice_of(index), Span.NOTICE, spans)
        waypoints, p_end = _timed(self.clock, spans, Span.PLAN, self.stages.plan,
                                  self.frame_hidden[slot, -1])
        waypoints = np.array(waypoints, dtype=np.float32)
        if not (np.isfinite(waypoints).all() and math.isfinite(p_end)):
            raise StageError("plan_heads: non-finite waypoints or P(end)")
        self.history.finish_frame(p_end)
        self._broken = None
        return PlanResult(waypoints, p_end, index, reset, past + TOKENS_PER_FRAME, spans,
                          self._note, self.frame_hidden[slot, -1], tokens)

    def _slot(self, index: int) -> int:
        """frame_hidden's slot of a frame in the sequence (an off-stride one is the newest)."""
        return index // self.hcfg.stride if is_stable(index, self.hcfg.stride) \
            else self.n_stable_slots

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
        pad_instruction(ids, self.hcfg.max_instruction_tokens,
                        out=(self.instruction_ids, self.instruction_mask))
        if ids:
            self.append_tokens(ids, Span.PREFILL, spans)
        self._prefix = (instruction, len(ids))

    def append_tokens(self, ids: list[int], name: str = Span.PREFILL, spans: list | None = None,
                      hidden: np.ndarray | None = None) -> None:
        """Embed token ids and keep them in the cache after its stable prefix, up to max_t
        tokens a backbone call (timed as `name` into spans). hidden [len(ids), D]: filled
        with their final-norm hidden states when given (the report's perplexity text)."""
        spans = [] if spans is None else spans
        for s in range(0, len(ids), self.max_t):
            chunk = ids[s:s + self.max_t]
            rows = self._rows[:len(chunk)]
            for i, t in enumerate(chunk):
                rows[i] = self.embeddings[t]             # fp16 tables are widened here
            past = self.cache.length
            out, new_k, new_v = _timed(self.clock, spans, name, self.stages.backbone,
                                       rows, past, self.cache)
            self.cache.commit(past, new_k, new_v, keep=True)
            if hidden is not None:
                hidden[s:s + len(chunk)] = out

    def context_rows(self, out: np.ndarray) -> int:
        """Write the reasoning context (4 hidden rows of each of the newest context_frames
        frames of the sequence, oldest first: edge.history.context_frames) into out[:C];
        return C. Valid right after a successful plan_tick."""
        frames = self.history.context(self.cfg.reasoning.context_frames)
        for j, f in enumerate(frames):
            out[j * TOKENS_PER_FRAME:(j + 1) * TOKENS_PER_FRAME] = self.frame_hidden[self._slot(f)]
        return len(frames) * TOKENS_PER_FRAME

    def warm_up(self) -> None:
        """Run every planning stage once at its largest shapes, then forget it all."""
        ins = {t.name: np.zeros(t.shape, t.dtype) for t in self.encoder_inputs}
        self.stages.encode(ins)
        s, d, t_max = self.cache.slots, self.cfg.backbone.dim, self.max_t
        for t, past in ((t_max, 0), (t_max, s - t_max), (TOKENS_PER_FRAME, s - TOKENS_PER_FRAME)):
            self.stages.backbone(np.zeros((t, d), np.float32), past, self.cache)
        self.stages.plan(np.zeros(d, np.float32))
        self.restart(zero=True)


# --- reasoning -------------------------------------------------------------------------

class Reasoner:
    """One answer at a time, one step per call; preallocated, resumable across ticks.

    stop_at_eos=False: EOS is a token like any other, so an answer runs to its token
    limit (the report counts agreement over exactly n tokens)."""

    def __init__(self, stages: StageBackend, cfg: ModelConfig, tokenizer, embeddings: np.ndarray, *,
                 stop_at_eos: bool = True):
        self.stages, self.cfg, self.tok, self.embeddings = stages, cfg, tokenizer, embeddings
        r, d, v = cfg.reasoning, cfg.backbone.dim, cfg.backbone.vocab_size
        self.max_new, self.penalty = r.max_new_tokens, r.repeat_penalty
        self.stop_at_eos = stop_at_eos
        self.cache = KVCache(cache_shape(cfg, "reason"))                  # (Lr, 1, KVHr, Sr, hdr)
        self._context = np.zeros((max_call_tokens(cfg, "reason"), d), np.float32)  # rows + BOS
        self._row = np.zeros((1, d), np.float32)                             # last token's embedding
        self._logits = np.zeros(v, np.float32)
        self._ids = np.zeros(max(self.max_new, 1), np.int64)
        self._unique = np.zeros(max(self.max_new, 1), np.int64)
        self._seen = np.zeros(v, bool)
        self._n_context = self.n_tokens = self._n_unique = 0
        self.limit = self.max_new            # tokens this answer may have (<= max_new)
        self.pick = -1                       # the last step's greedy choice (after the penalty)
        self.phase = ReasonPhase.IDLE
        self.started_tick, self.compute_s, self.why = -1, 0.0, ""

    @property
    def buffer_bytes(self) -> int:
        return sum(a.nbytes for a in (self._context, self._row, self._logits, self._ids,
                                      self._unique, self._seen))

    @property
    def state(self) -> ReasonState:
        return ReasonState(self.phase, self.n_tokens, self.limit)

    @property
    def active(self) -> bool:
        return self.phase != ReasonPhase.IDLE

    def start(self, planner: Planner, tick: int, why: str) -> None:
        """Snapshot the context of the tick just planned; the answer starts with a prefill."""
        self._begin(planner.context_rows(self._context), self.max_new)
        self.started_tick, self.why = tick, why

    def start_rows(self, rows: np.ndarray, max_tokens: int | None = None) -> None:
        """Start an answer from given context rows [C, D] (what Planner.context_rows wrote
        at some step), for at most max_tokens tokens (default and cap: max_new_tokens)."""
        c = rows.shape[0]
        self._context[:c] = rows
        self._begin(c, self.max_new if max_tokens is None else min(max_tokens, self.max_new))
        self.started_tick, self.why = -1, ""

    def _begin(self, c: int, limit: int) -> None:
        self._context[c] = self.embeddings[self.tok.bos_id]
        self._n_context = c + 1
        self.cache.reset(0)
        self._seen[self._unique[:self._n_unique]] = False
        self.n_tokens = self._n_unique = 0
        self.limit, self.pick, self.compute_s = limit, -1, 0.0
        self.phase = ReasonPhase.PREFILL if limit > 0 else ReasonPhase.IDLE

    def abort(self) -> None:
        self.phase = ReasonPhase.IDLE

    def step(self, force: int | None = None) -> bool:
        """Run one step (prefill or decode); True when the answer is complete. The greedy
        choice (argmax after the repeat penalty) is `pick`; it continues the answer unless
        `force` gives the token to continue with (teacher forcing)."""
        if self.phase == ReasonPhase.PREFILL:
            embeds, past = self._context[:self._n_context], 0
        elif self.phase == ReasonPhase.DECODE:
            embeds, past = self._row, self.cache.length
        else:
            raise RuntimeError("no answer in progress")
        logits, new_k, new_v = self.stages.reason_step(embeds, past, self.cache)
        self.cache.commit(past, new_k, new_v, keep=True)
        np.copyto(self._logits, logits)
        apply_repeat_penalty(self._logits, self._unique[:self._n_unique], self.penalty)
        self.pick = int(np.argmax(self._logits))
        token = self.pick if force is None else int(force)
        if self.stop_at_eos and token == self.tok.eos_id:
            self.phase = ReasonPhase.IDLE
            return True
        self._ids[self.n_tokens] = token
        self.n_tokens += 1
        if not self._seen[token]:
            self._seen[token] = True
            self._unique[self._n_unique] = token
            self._n_unique += 1
        if self.n_tokens >= self.limit:
            self.phase = ReasonPhase.IDLE
            return True
        self._row[0] = self.embeddings[token]
        self.phase = ReasonPhase.DECODE
        return False

    def answer_ids(self) -> list[int]:
        return [int(i) for i in self._ids[:self.n_tokens]]

    def warm_up(self, measure: Callable[[str, float], None], clock, decode_steps: int = 4) -> None:
        """Prefill at the largest T and a few decodes at the last slots; report their times."""
        d = self.cfg.backbone.dim
        t0 = clock()
        self.stages.reason_step(np.zeros((self._context.shape[0], d), np.float32), 0, self.cache)
        measure(ReasonPhase.PREFILL, clock() - t0)
        for i in range(decode_steps):
            t0 = clock()
            self.stages.reason_step(self._row, self.cache.slots - 1 - i, self.cache)
            measure(ReasonPhase.DECODE, clock() - t0)
        self.cache.reset(0, zero=True)
        self.phase = ReasonPhase.IDLE
