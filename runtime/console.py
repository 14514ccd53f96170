"""The loop's console, log and signals, for `run` and `serve` (no torch): a stdout a closed
pipe cannot crash (`Out`), the live status line (`StatusLine`), the per-tick JSON lines
(`JsonLog`) and the clean stop on SIGINT / SIGTERM / SIGHUP (`SignalStop`). None of them
may stop the controls: a failed write is counted, never raised into the loop."""
from __future__ import annotations

import contextlib
import json
import os
import signal
import sys

from edge.contract import ReasonEventKind


class Out:
    """stdout that a closed pipe or a full disk cannot turn into a crash. The first failed
    write is kept (`lost`) and raised once (the loop counts it when the status line is the
    writer); stdout is then pointed at /dev/null, so later writes and the interpreter's
    final flush are quiet. `say` (the header lines, the summary) goes to stderr instead."""

    def __init__(self, stream):
        self.stream = stream
        self.lost: str | None = None

    def isatty(self) -> bool:
        with contextlib.suppress(AttributeError, ValueError, OSError):
            return self.stream.isatty()
        return False

    def write(self, text: str) -> None:
        if self.lost is not None:
            return
        try:
            self.stream.write(text)
            self.stream.flush()
        except OSError as e:
            self._lose(e)
            raise

    def flush(self) -> None:            # every write is flushed already
        pass

    def say(self, text: str) -> None:
        """A line that must be seen: on stdout, or on stderr once stdout is lost."""
        with contextlib.suppress(OSError):
            self.write(text + "\n")
        if self.lost is not None:
            with contextlib.suppress(OSError):
                print(text, file=sys.stderr, flush=True)

    def _lose(self, e: OSError) -> None:
        self.lost = f"{type(e).__name__}: {e}"
        # the buffered rest would fail again at exit
        with contextlib.suppress(AttributeError, ValueError, OSError):
            fd = self.stream.fileno()
            null = os.open(os.devnull, os.O_WRONLY)
            os.dup2(null, fd)
            os.close(null)


class StatusLine:
    """The live view: one line rewritten in place on a TTY, a plain line a second otherwise;
    reasoning answers and new faults printed as they happen."""

    observer_name = "status line"

    def __init__(self, out, tick_hz: float, max_tokens: int, quiet: bool = False):
        self.out, self.quiet, self.max_tokens = out, quiet, max_tokens
        self.tty = hasattr(out, "isatty") and out.isatty()
        self.every = max(1, round(tick_hz))
        self._dirty = False
        self._last_fault: str | None = None

    def __call__(self, rec) -> None:
        if self.quiet:
            return
        if rec.fault and rec.fault != self._last_fault:
            self._print(f"tick {rec.tick}: {rec.action.replace('_', ' ')}: {rec.fault}")
        self._last_fault = rec.fault
        if rec.warning:
            self._print(f"tick {rec.tick}: note: {rec.warning}")
        for e in rec.events:
            if e.kind == ReasonEventKind.ANSWER:
                wp = "" if e.waypoints is None else f"\n  waypoints from the answer: {e.waypoints}"
                text = e.text.strip() or "(no printable text)"
                self._print(f"answer (tick {e.tick}, {e.tokens} tokens over {e.ticks} ticks, "
                            f"{e.detail}):\n  {text}{wp}")
            elif e.kind in (ReasonEventKind.ABORT, ReasonEventKind.FAULT):
                self._print(f"tick {e.tick}: reasoning {e.kind}: {e.detail}")
        line = self.format(rec)
        if self.tty:
            self.out.write("\r" + line + "\x1b[K")
            self.out.flush()
            self._dirty = True
        elif rec.tick % self.every == 0:
            self.out.write(line + "\n")
            self.out.flush()

    def format(self, rec) -> str:
        c = rec.controls
        if any(e.kind == ReasonEventKind.ANSWER for e in rec.events):
            reasoning = "answer done"
        elif rec.reason_tokens or rec.reason_steps:
            reasoning = f"reasoning {rec.reason_tokens}/{self.max_tokens}"
        else:
            reasoning = "reasoning idle"
        speed = "  -.- m/s" if rec.speed is None else f"{rec.speed:5.1f} m/s"
        return (f"tick {rec.tick:6d}  plan {rec.latency_ms:6.1f} ms"
                f"{' MISS' if rec.missed else '     '}  {reasoning:<18}  speed {speed}  "
                f"steer {c.steer:+.2f}  throttle {c.throttle:.2f}  brake {c.brake:.0f}  "
                f"{rec.action}")

    def _print(self, text: str) -> None:
        self.end()
        self.out.write(text + "\n")
        self.out.flush()

    def end(self) -> None:
        if self._dirty:
            self.out.write("\r\x1b[K")
            self._dirty = False


class JsonLog:
    """`--log FILE`: one JSON line per tick, written whole with no buffer in between, so a
    signal or a kill leaves every tick logged so far, each line complete. A write that
    fails (a full disk) raises, for the loop to count; whatever part of the line reached
    the file is cut off again (where the file can be truncated), so it stays whole lines."""

    observer_name = "--log"

    def __init__(self, path: str):
        self.f = open(path, "wb", buffering=0)
        self._good = 0                  # bytes of complete lines in the file

    def __call__(self, rec) -> None:
        line = (json.dumps(rec.to_dict(), default=float) + "\n").encode("utf-8")
        try:
            _write_all(self.f, line)
        except OSError:
            self._cut_back()
            raise
        self._good += len(line)

    def _cut_back(self) -> None:
        with contextlib.suppress(OSError):      # a pipe, a device: nothing to cut
            self.f.truncate(self._good)
            self.f.seek(self._good)

    def close(self) -> None:
        with contextlib.suppress(OSError):
            self.f.close()


def _write_all(f, data: bytes) -> None:
    """Write all of data to an unbuffered file (a short write is continued)."""
    view, done = memoryview(data), 0
    while done < len(data):
        n = f.write(view[done:])
        if not n:
            raise OSError(f"write to {f.name} made no progress")
        done += n


class SignalStop:
    """SIGINT, SIGTERM and SIGHUP end the loop cleanly: the tick in progress completes (its control
    published, its log line written), then the summary, exit 0. A second signal stops at
    once (KeyboardInterrupt). Installed only from the main thread."""

    # SIGHUP (the terminal closed) as SIGTERM: the summary and a whole log, exit 0
    SIGNALS = tuple(s for s in (signal.SIGINT, signal.SIGTERM, getattr(signal, "SIGHUP", None))
                    if s is not None)

    def __init__(self):
        self.why: str | None = None
        self.loop = None
        self._old: dict = {}

    def install(self) -> "SignalStop":
        try:
            self._old = {s: signal.signal(s, self._handle) for s in self.SIGNALS}
        except ValueError:              # not the main thread: leave the defaults
            self._old = {}
        return self

    def attach(self, loop) -> None:
        self.loop = loop
        if self.why:
            loop.request_stop(self.why)

    def _handle(self, signum, frame) -> None:
        if self.why is not None:
            raise KeyboardInterrupt
        self.why = signal.Signals(signum).name
        if self.loop is not None:
            self.loop.request_stop(self.why)

    def restore(self) -> None:
        for s, old in self._old.items():
            signal.signal(s, old)
        self._old = {}
