"""The LMDrive agent's sequence rules, shared by the reference and the runtime (no torch).

Frames since the last reset are numbered 0..n-1. The backbone sees frames 0, 4, 8, ...
(a stable prefix: once in, a strided frame never changes) plus the newest frame when it
is off the stride (transient: it leaves the sequence at the next tick).

One function per rule, each used by the eager reference (edge.model), the stage driver
(runtime.driver) and the accuracy report: which frames are in the sequence
(`kept_frames`, `is_stable`), where their rows are (`sequence_layout`), which frames are
the reasoning context (`context_frames`; their rows in a recomputed sequence:
`context_rows`), the instruction's padded ids (`pad_instruction`) and the decoder's
repeat penalty (`apply_repeat_penalty`).
"""
from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from edge.config import TOKENS_PER_FRAME, HistoryConfig

RESET_INSTRUCTION = "instruction changed"
RESET_MAX_FRAMES = "history over max frames"
RESET_END = "P(end) over threshold"


def kept_frames(n_frames: int, stride: int) -> list[int]:
    """Frame indices the backbone sees, oldest first: 0, stride, ... plus the newest."""
    if n_frames <= 0:
        return []
    kept = list(range(0, n_frames, stride))
    if kept[-1] != n_frames - 1:
        kept.append(n_frames - 1)
    return kept


def is_stable(index: int, stride: int) -> bool:
    """A strided frame stays in the sequence for the rest of the history."""
    return index % stride == 0


def context_frames(n_frames: int, stride: int, count: int) -> list[int]:
    """The frames whose 4 rows are the reasoning context: the newest `count` frames of
    the sequence (fewer if the history is shorter), oldest first."""
    kept = kept_frames(n_frames, stride)
    return kept[-count:] if count > 0 else []


def sequence_layout(n_instruction: int, kept: Sequence[int],
                    notices: Mapping[int, Sequence[int]] | None = None
                    ) -> tuple[dict[int, int], int]:
    """Where each kept frame's 4 tokens start in `[instruction] [frame] [its notice] ...`
    (positions contiguous from 0), and the sequence length. For full recomputation."""
    starts, length = {}, n_instruction
    for f in kept:
        starts[f] = length
        length += TOKENS_PER_FRAME + len((notices or {}).get(f, ()))
    return starts, length


def context_rows(starts: Mapping[int, int], frames: Sequence[int]) -> list[int]:
    """Sequence rows of `frames` (context_frames' pick), 4 each, oldest first, given each
    frame's first row (sequence_layout): the reasoning context in a full recomputation."""
    return [starts[f] + j for f in frames for j in range(TOKENS_PER_FRAME)]


def pad_instruction(ids: Sequence[int], length: int,
                    out: tuple[np.ndarray, np.ndarray] | None = None
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Token ids cut to `length` -> (ids [1, length] int64, mask [1, length] int64), the
    encoder's instruction inputs (padding is masked). `out`: arrays to fill in place."""
    ids = list(ids)[:length]
    padded, mask = out if out is not None else (np.zeros((1, length), np.int64),
                                                np.zeros((1, length), np.int64))
    padded.fill(0)
    mask.fill(0)
    padded[0, :len(ids)] = ids
    mask[0, :len(ids)] = 1
    return padded, mask


def penalised_values(v, p: float, where=np.where):
    """The CTRL-style rule on penalised logits: v / p where v > 0, else v * p. `where` is
    np.where here, torch.where for the reference and training (same arithmetic)."""
    return where(v > 0, v / p, v * p)


def apply_repeat_penalty(logits: np.ndarray, generated: Iterable[int] | np.ndarray,
                         p: float) -> np.ndarray:
    """The decoder's CTRL-style repeat penalty, in place on logits [V] (returned): over
    the set of ids generated so far in this answer (not the context, not BOS), logit / p
    if logit > 0 else logit * p. Repeated ids count once (one fancy-indexed write)."""
    idx = np.fromiter(generated, np.int64) if not isinstance(generated, np.ndarray) else generated
    if idx.size and p != 1.0:
        logits[idx] = penalised_values(logits[idx], p)
    return logits


@dataclass
class History:
    """Frame bookkeeping of one instruction episode; both sides apply the same rules.

    Call `start_frame` before a step and `finish_frame` after it. Notice token ids are
    attached to the frame where the notice arrived, cut to the history's notice budget.
    """
    cfg: HistoryConfig
    instruction: str | None = None
    n_frames: int = 0
    notices: dict[int, list[int]] = field(default_factory=dict)
    end_pending: bool = False
    resets: int = 0

    @property
    def notice_tokens_used(self) -> int:
        return sum(len(v) for v in self.notices.values())

    def reset(self) -> None:
        self.n_frames = 0
        self.notices.clear()
        self.end_pending = False
        self.resets += 1

    def start_frame(self, instruction: str, notice_ids: list[int] | None = None) -> tuple[int, str | None]:
        """Add the newest frame; return (its index, the reset reason or None).

        Resets before the step: a new instruction text, or a buffer that would exceed
        max_frames; or the P(end) reset requested by the previous step.
        """
        reason = None
        if self.end_pending:
            reason = RESET_END
        elif self.instruction is not None and instruction != self.instruction:
            reason = RESET_INSTRUCTION
        elif self.n_frames >= self.cfg.max_frames:
            reason = RESET_MAX_FRAMES
        if self.instruction is None or reason is not None:
            if self.instruction is not None:
                self.reset()
            else:
                reason = None  # the very first frame is a start, not a reset
        self.instruction = instruction
        index = self.n_frames
        self.n_frames += 1
        if notice_ids:
            room = self.cfg.max_notice_tokens - self.notice_tokens_used
            if room > 0:
                self.notices[index] = list(notice_ids[:room])
        return index, reason

    def finish_frame(self, p_end: float) -> bool:
        """After the step: P(end) > threshold clears the history before the next frame."""
        self.end_pending = p_end > self.cfg.end_threshold
        return self.end_pending

    def kept(self) -> list[int]:
        return kept_frames(self.n_frames, self.cfg.stride)

    def context(self, count: int) -> list[int]:
        return context_frames(self.n_frames, self.cfg.stride, count)

    def newest(self) -> int:
        return self.n_frames - 1

    def notice_of(self, index: int) -> list[int]:
        return self.notices.get(index, [])
