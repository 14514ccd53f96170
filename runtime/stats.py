"""Latency statistics for the loop and the profiler (numpy; no torch).

`TickStats` is the one aggregate of a loop's TickRecords, in fixed memory: the run's
summary (runtime.summary.Summary) is one, the profiler's report and plots read another.

Percentiles use numpy's default ("linear") interpolation: for n sorted samples the
p-th percentile sits at rank p/100 * (n - 1), interpolated between neighbours. So one
sample is every percentile, p0 is the minimum and p100 the maximum.

Empty samples: `percentiles` raises ValueError (there is nothing to interpolate);
`summarize` returns count 0 with every other figure None, so a report can carry a stage
that never ran (JSON null) without inventing a number. NaN samples are rejected.
"""
from __future__ import annotations

from typing import Iterable, Sequence

import numpy as np

from edge.contract import ReasonEventKind, ReasonPhase, Span, TickAction

DEFAULT_PS = (50, 90, 99, 99.9)


def percentile_key(p: float) -> str:
    """50 -> 'p50', 99.9 -> 'p99.9' (the report's field names)."""
    return f"p{p:g}"


def _sample(values: Iterable[float]) -> np.ndarray:
    seq = values if isinstance(values, (np.ndarray, list, tuple)) else list(values)
    a = np.asarray(seq, dtype=np.float64).ravel()
    if np.isnan(a).any():
        raise ValueError("sample contains NaN")
    return a


def percentiles(values: Iterable[float], ps: Sequence[float] = DEFAULT_PS) -> dict[float, float]:
    """{p: value} for each p in ps (0..100), as numpy.percentile (linear) computes them."""
    a = _sample(values)
    if a.size == 0:
        raise ValueError("percentiles of an empty sample")
    q = np.asarray(ps, dtype=np.float64)
    if ((q < 0) | (q > 100)).any():
        raise ValueError(f"percentiles must be in [0, 100], got {list(ps)}")
    return {p: float(v) for p, v in zip(ps, np.percentile(a, q))}


def summarize(values_ms: Iterable[float], ps: Sequence[float] = DEFAULT_PS) -> dict:
    """count, mean, min, p50, p90, p99, p99.9, max of a sample (ms in, ms out).

    An empty sample gives count 0 and None for everything else.
    """
    a = _sample(values_ms)
    keys = ["mean", "min", *(percentile_key(p) for p in ps), "max"]
    if a.size == 0:
        return {"count": 0, **{k: None for k in keys}}
    return {"count": int(a.size), "mean": float(a.mean()), "min": float(a.min()),
            **{percentile_key(p): v for p, v in percentiles(a, ps).items()},
            "max": float(a.max())}


class RollingStats:
    """The last `capacity` samples in a ring preallocated at construction (it never grows).

    `add` is O(1) and allocation-free, so it can run inside a tick. Window statistics
    (`percentile`, `summary`, `values`) cover the samples held; `seen`, `total_mean` and
    `total_max` cover every sample ever added, so a run longer than the ring still reports
    its true mean and worst case.
    """
    __slots__ = ("_buf", "_next", "_held", "seen", "_sum", "_max", "_min")

    def __init__(self, capacity: int):
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        self._buf = np.zeros(capacity, dtype=np.float64)   # (capacity,) samples
        self.clear()

    def clear(self) -> None:
        self._next = self._held = self.seen = 0     # _next: the slot the next sample goes to
        self._sum, self._max, self._min = 0.0, -np.inf, np.inf

    def __len__(self) -> int:
        return self._held

    def add(self, x: float) -> None:
        if x != x:
            raise ValueError("sample is NaN")
        self._buf[self._next] = x
        self._next = (self._next + 1) % self._buf.shape[0]
        self._held = min(self._held + 1, self._buf.shape[0])
        self.seen += 1
        self._sum += x
        if x > self._max:
            self._max = x
        if x < self._min:
            self._min = x

    def _window(self) -> np.ndarray:
        """The held samples in slot order (a view; order is irrelevant to statistics)."""
        return self._buf[:self._held]

    def values(self) -> np.ndarray:
        """Copy of the held samples, oldest first."""
        if self._held < self._buf.shape[0]:
            return self._buf[:self._held].copy()
        return np.concatenate((self._buf[self._next:], self._buf[:self._next]))

    def last(self) -> float:
        if not self._held:
            raise ValueError("no samples")
        return float(self._buf[self._next - 1])

    def percentile(self, p: float) -> float:
        """p-th percentile (linear) of the held samples; ValueError when empty."""
        return percentiles(self._window(), (p,))[p]

    def window_max(self) -> float:
        if not self._held:
            raise ValueError("no samples")
        return float(self._window().max())

    @property
    def total_mean(self) -> float | None:
        return self._sum / self.seen if self.seen else None

    @property
    def total_max(self) -> float | None:
        return float(self._max) if self.seen else None

    @property
    def total_min(self) -> float | None:
        return float(self._min) if self.seen else None

    def summary(self, ps: Sequence[float] = DEFAULT_PS) -> dict:
        """summarize() of the held samples, plus 'seen' (all samples ever added)."""
        out = summarize(self._window(), ps)
        out["seen"] = self.seen
        return out


# Samples a TickStats holds for its percentiles (the counts, means and maxima cover every
# sample however long the run). float64 rings, touched only as they fill.
PLANNING_WINDOW = 1 << 20     # tick latencies: ~29 h at 10 Hz, 8 MB when full
MAX_PROFILED_TICKS = 1_000_000  # profile --ticks / --warmup-ticks: under PLANNING_WINDOW,
                                # so every tick's latency stays in the percentiles
SPAN_WINDOW = 1 << 16         # calls per span name: 512 KB each when full
ANSWER_WINDOW = 1 << 12       # answers (ticks each spanned)
SPAN_NAMES = (*Span, Span.reason(ReasonPhase.PREFILL), Span.reason(ReasonPhase.DECODE))


class TickStats:
    """Fixed-memory aggregate of a loop's TickRecords; an observer (call it with each).

    Ticks before `warmup_ticks` are counted in `ticks_seen` and left out of everything
    else. Counts and totals cover every tick after that; latencies (ms, slot to control),
    span times (ms per call, when `span_window` > 0) and answer spans (ticks) go to
    preallocated rings (RollingStats), so a run of days does not grow.
    """

    def __init__(self, warmup_ticks: int = 0, planning_window: int = PLANNING_WINDOW,
                 span_window: int = 0, answer_window: int = ANSWER_WINDOW):
        self.warmup_ticks = warmup_ticks
        self.ticks_seen = self.ticks = 0
        self.planned = self.held = self.safe_stops = 0
        self.misses = self.over_budget = self.skipped_slots = self.warnings = self.faults = 0
        self.answers = self.aborted = self.reason_faults = self.tokens = 0
        self.reason_s = 0.0                     # every reasoning step, aborted answers' too
        self.answer_compute_ms = 0.0            # the steps of completed answers
        self.planning_ms = RollingStats(planning_window)
        self.answer_ticks = RollingStats(answer_window)
        self.span_ms = {name: RollingStats(span_window) for name in SPAN_NAMES} \
            if span_window > 0 else {}
        self.rss_first_mb = self.rss_last_mb = self.rss_peak_mb = None   # measured ticks

    def __call__(self, rec) -> None:
        self.add(rec)

    def add(self, rec) -> None:
        self.ticks_seen += 1
        if rec.tick < self.warmup_ticks:
            return
        self.ticks += 1
        self.planned += rec.action == TickAction.PLAN
        self.held += rec.action == TickAction.HOLD
        self.safe_stops += rec.action == TickAction.SAFE_STOP
        self.misses += rec.missed
        self.over_budget += rec.over_budget
        self.skipped_slots += rec.skipped_slots
        self.warnings += rec.warning is not None
        self.faults += rec.fault is not None
        self.planning_ms.add(rec.latency_ms)
        self.reason_s += rec.reason_ms / 1e3
        self._add_rss(rec.rss_mb)
        if self.span_ms:
            for name, t0, t1 in rec.spans:
                ring = self.span_ms.get(name)
                if ring is not None:
                    ring.add((t1 - t0) * 1e3)
        for e in rec.events:
            self._add_event(e)

    def _add_event(self, e) -> None:
        if e.kind == ReasonEventKind.ANSWER:
            self.answers += 1
            self.tokens += e.tokens
            self.answer_ticks.add(e.ticks)
            self.answer_compute_ms += e.compute_ms
        elif e.kind in (ReasonEventKind.ABORT, ReasonEventKind.FAULT):
            self.aborted += 1
            self.reason_faults += e.kind == ReasonEventKind.FAULT

    def _add_rss(self, mb: float) -> None:
        if self.rss_first_mb is None:
            self.rss_first_mb = self.rss_peak_mb = mb
        self.rss_last_mb = mb
        self.rss_peak_mb = max(self.rss_peak_mb, mb)

    def spans(self) -> dict[str, RollingStats]:
        """Span name -> its ring, for the names that ran at least once."""
        return {name: r for name, r in self.span_ms.items() if r.seen}
