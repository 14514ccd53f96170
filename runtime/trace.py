"""Chrome trace event format writer (opens in Perfetto and chrome://tracing).

Output: one JSON object `{"traceEvents": [...], "displayTimeUnit": "ms"}`. Events are
streamed to the file as they come (a 64 KiB write buffer is all that is held in memory),
so a long run costs disk, not RAM; `max_events` caps the disk too: past it, events are
counted and dropped, and `close()` records how many were lost in the top-level
`otherData` object. The file is valid JSON only after `close()` (use the writer as a
context manager).

Times: callers pass seconds on the loop's clock (`time.perf_counter()` by default);
events carry microseconds since `origin_s` (the writer's creation time unless given), as
floats with nanosecond resolution. Threads: `tid` is a name or an int; names get a stable
id and a `thread_name` metadata event, with 'planning' (1) above 'reasoning' (2).

`TraceObserver` writes a loop's TickRecords into one: each tick and its spans (named by
edge.contract.Span; reasoning steps on the reasoning thread), reasoning events as
instants, the resident set as a counter.
"""
from __future__ import annotations

import contextlib
import json
import math
import os
import time
from typing import Any, Mapping

from edge.contract import ReasonPhase, Span

KNOWN_THREADS = {"planning": 1, "reasoning": 2}
DEFAULT_MAX_EVENTS = 1_000_000     # ~120 MB of JSON at ~120 bytes an event


def _finite(x: Any) -> Any:
    """Args with NaN/inf replaced by None (strict JSON has no NaN)."""
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, Mapping):
        return {str(k): _finite(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite(v) for v in x]
    return x


class TraceWriter:
    """Stream trace events to `path`; see the module docstring for units and limits."""

    def __init__(self, path: str | os.PathLike, origin_s: float | None = None,
                 pid: int | None = None, process_name: str = "dsdrive-edge",
                 max_events: int = DEFAULT_MAX_EVENTS):
        self.path = os.fspath(path)
        self.origin_s = time.perf_counter() if origin_s is None else origin_s
        self.pid = os.getpid() if pid is None else pid
        self.max_events = max_events
        self.written = self.dropped = 0
        self._tids: dict[str, int] = {}
        self._first = True
        self._f = open(self.path, "w", encoding="utf-8", buffering=1 << 16)
        self._f.write('{"traceEvents":[\n')
        self._write({"name": "process_name", "ph": "M", "pid": self.pid, "tid": 0,
                     "args": {"name": process_name}}, metadata=True)
        for name in KNOWN_THREADS:
            self.tid(name)

    # -- threads ---------------------------------------------------------------------
    def tid(self, thread: str | int) -> int:
        """The integer tid of a thread name (registering it), or an int as is."""
        if isinstance(thread, int):
            return thread
        tid = self._tids.get(thread)
        if tid is None:
            tid = KNOWN_THREADS.get(thread, max([*KNOWN_THREADS.values(), *self._tids.values()]) + 1)
            self._tids[thread] = tid
            self._write({"name": "thread_name", "ph": "M", "pid": self.pid, "tid": tid,
                         "args": {"name": thread}}, metadata=True)
            self._write({"name": "thread_sort_index", "ph": "M", "pid": self.pid, "tid": tid,
                         "args": {"sort_index": tid}}, metadata=True)
        return tid

    # -- events ----------------------------------------------------------------------
    def _us(self, t_s: float) -> float:
        return round((t_s - self.origin_s) * 1e6, 3)

    def complete(self, name: str, cat: str, start_s: float, dur_s: float,
                 tid: str | int = "planning", args: Mapping[str, Any] | None = None) -> None:
        """A span ('X'): `name` ran from start_s for dur_s seconds on thread `tid`."""
        ev = {"name": name, "cat": cat, "ph": "X", "ts": self._us(start_s),
              "dur": round(max(dur_s, 0.0) * 1e6, 3), "pid": self.pid, "tid": self.tid(tid)}
        if args:
            ev["args"] = args
        self._write(ev)

    def instant(self, name: str, cat: str, t_s: float, tid: str | int = "planning",
                args: Mapping[str, Any] | None = None, scope: str = "t") -> None:
        """A point event ('i'); scope 't' thread, 'p' process, 'g' global."""
        ev = {"name": name, "cat": cat, "ph": "i", "s": scope, "ts": self._us(t_s),
              "pid": self.pid, "tid": self.tid(tid)}
        if args:
            ev["args"] = args
        self._write(ev)

    def counter(self, name: str, t_s: float, values: Mapping[str, float]) -> None:
        """A counter sample ('C'), e.g. counter('rss', t, {'MB': 512.0}); one track per key."""
        self._write({"name": name, "ph": "C", "ts": self._us(t_s), "pid": self.pid,
                     "tid": 0, "args": dict(values)})

    # -- file ------------------------------------------------------------------------
    def _write(self, ev: dict, metadata: bool = False) -> None:
        if self._f is None:
            raise ValueError(f"trace {self.path} is closed")
        if not metadata and self.written >= self.max_events:
            self.dropped += 1
            return
        try:
            line = json.dumps(ev, separators=(",", ":"), allow_nan=False, default=str)
        except ValueError:               # NaN or inf somewhere in args
            line = json.dumps(_finite(ev), separators=(",", ":"), default=str)
        self._f.write(line if self._first else ",\n" + line)
        self._first = False
        if not metadata:
            self.written += 1

    def close(self) -> None:
        """Finish the JSON (recording any dropped events); safe to call twice."""
        if self._f is None:
            return
        other = json.dumps({"written_events": self.written, "dropped_events": self.dropped,
                            "max_events": self.max_events}, separators=(",", ":"))
        f, self._f = self._f, None
        try:                            # a full disk raises here (OSError), once
            f.write(f'\n],"displayTimeUnit":"ms","otherData":{other}}}\n')
            f.flush()
        finally:
            with contextlib.suppress(OSError):  # the same failure the flush above raised
                f.close()

    def __enter__(self) -> "TraceWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


REASON_SPANS = frozenset(Span.reason(p) for p in (ReasonPhase.PREFILL, ReasonPhase.DECODE))


class TraceObserver:
    """Loop observer: each tick's spans onto the planning and reasoning threads of a trace.

    A write that fails (a full disk) is kept in `error` and ends the trace, not the run:
    the measurement goes on and `profile` reports the failure at the end (exit 2)."""

    def __init__(self, writer: TraceWriter):
        self.w = writer
        self.error: OSError | None = None

    def __call__(self, rec) -> None:
        if self.error is not None:
            return
        try:
            self._write(rec)
        except OSError as e:
            self.error = e

    def _write(self, rec) -> None:
        self.w.complete(f"tick {rec.tick}", "tick", rec.t_start, rec.latency_ms / 1e3
                        - rec.late_ms / 1e3, "planning",
                        {"action": rec.action, "missed": rec.missed, "fault": rec.fault})
        for name, t0, t1 in rec.spans:
            thread = "reasoning" if name in REASON_SPANS else "planning"
            self.w.complete(name, "stage", t0, t1 - t0, thread)
        for e in rec.events:
            self.w.instant(f"reasoning {e.kind}", "reasoning", rec.t_start, "reasoning",
                           {"tokens": e.tokens, "detail": e.detail})
        self.w.counter("resident memory", rec.t_start, {"MB": rec.rss_mb})
