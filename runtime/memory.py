"""Resident memory: what the runtime needs, what it holds after warm-up, and its growth.

The need is stated before start: stage weights (their files' sizes; onnxruntime holds
roughly that much once loaded), the two KV caches, the loop's preallocated buffers, and
the token table (read into memory the runtime owns, so all of it is resident). Arenas
(activations) are not estimated: the warm-up at the largest shapes fills them, and the
resident set measured after it is what is held against the profile's budget.
"""
from __future__ import annotations

from dataclasses import dataclass

MB = 1024 * 1024


class MemoryBudgetError(RuntimeError):
    """The runtime would not fit the profile's memory budget (one line, MB figures)."""


def rss_mb() -> float:
    """This process's resident set (MB)."""
    import psutil
    return psutil.Process().memory_info().rss / MB


def release_free_heap() -> bool:
    """Hand the heap's free pages back to the OS (glibc's malloc_trim; False where there
    is none). Loading and warming up free far more than the loop keeps (model bytes read
    and parsed, protobuf copies, compiler scratch), and glibc keeps freed small chunks
    resident: trimmed once after the warm-up, the default bundle's resident set fell from
    1010 to 922 MB and its peak over 150 ticks from 1029 to 945 MB (the AVX-512 EPYC,
    2026-12-24). Thread-safe; a few ms, once."""
    import ctypes
    import ctypes.util
    try:
        ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):        # not glibc (musl, macOS): nothing to trim
        return False
    return True


@dataclass(frozen=True)
class MemoryNeed:
    weights_mb: float
    kv_mb: float
    buffers_mb: float
    embeddings_mb: float

    @property
    def total_mb(self) -> float:
        return self.weights_mb + self.kv_mb + self.buffers_mb + self.embeddings_mb

    def describe(self) -> str:
        return (f"need ~{self.total_mb:.0f} MB: weights {self.weights_mb:.0f} + KV caches "
                f"{self.kv_mb:.1f} + buffers {self.buffers_mb:.1f} + token table "
                f"{self.embeddings_mb:.1f} MB, plus onnxruntime arenas (measured at warm-up)")


def check_budget(measured_mb: float, budget_mb: float, need: MemoryNeed | None,
                 when: str = "after warm-up") -> None:
    """Raise MemoryBudgetError when measured_mb exceeds budget_mb (a profile's: > 0)."""
    if measured_mb > budget_mb:
        detail = f"; {need.describe()}" if need else ""
        raise MemoryBudgetError(f"resident memory {when} is {measured_mb:.0f} MB, over the "
                                f"profile's budget of {budget_mb:.0f} MB{detail}")


class RssTracker:
    """Per-tick resident set: peak, and growth since the baseline taken after warm-up.

    Keeps three numbers, not the samples, so a long run does not itself grow.
    """

    def __init__(self, sample=rss_mb):
        self.sample = sample
        self.baseline_mb = self.peak_mb = self.last_mb = 0.0

    def start(self) -> float:
        self.baseline_mb = self.peak_mb = self.last_mb = self.sample()
        return self.baseline_mb

    def tick(self) -> float:
        self.last_mb = self.sample()
        self.peak_mb = max(self.peak_mb, self.last_mb)
        return self.last_mb

    @property
    def growth_mb(self) -> float:
        return self.last_mb - self.baseline_mb
