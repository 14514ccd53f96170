"""Frames read on their own thread, so a slow or stalled source cannot hold up a tick. No torch.

The loop asks for the next frame as soon as it has published a tick's control (the read
then overlaps the slack, never the planning) and takes it at the next tick, waiting only
as long as the tick can afford: past that the tick has a late frame (held plan or safe
stop, counted) and the frame, when it comes, is the next tick's. At most one read is in
flight, so an on-demand source (synthetic, replay) is consumed in order, none skipped.
"""
from __future__ import annotations

import queue
import threading

_END = object()


class FrameLate(Exception):
    """No frame arrived within the time the tick could wait."""


class FrameFeed:
    """One reader thread over an iterator of Frames: `prefetch()` starts a read, `get(s)`
    takes its frame (FrameLate after s seconds; StopIteration at the end; the source's
    own exception as it raised it). `close()` lets the thread go (it is a daemon: a
    source blocked forever does not keep the process alive)."""

    def __init__(self, source, name: str = "dsdrive-frame-feed"):
        self._it = iter(source)
        self._box: queue.Queue = queue.Queue(maxsize=1)       # (frame | _END | None, exc)
        self._want = threading.Event()
        self._stop = threading.Event()
        self._in_flight = self._ended = False
        self._thread = threading.Thread(target=self._read, name=name, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        while True:
            self._want.wait()
            self._want.clear()
            if self._stop.is_set():
                return
            try:
                item = (next(self._it), None)
            except StopIteration:
                item = (_END, None)
            except Exception as e:              # delivered to the loop, which records it
                item = (None, e)
            self._box.put(item)                 # never blocks: one read in flight at most
            if item[0] is _END:
                return

    def prefetch(self) -> None:
        """Start reading the next frame unless a read is already in flight."""
        if not self._in_flight and not self._ended and not self._stop.is_set():
            self._in_flight = True
            self._want.set()

    def get(self, timeout: float | None):
        """The next frame, waiting at most `timeout` s (None: as long as it takes)."""
        if self._ended:
            raise StopIteration
        self.prefetch()
        try:
            frame, exc = self._box.get(block=timeout is None or timeout > 0, timeout=timeout)
        except queue.Empty:
            raise FrameLate(f"no frame within {max(timeout or 0.0, 0.0) * 1e3:.0f} ms") from None
        self._in_flight = False
        if frame is _END:
            self._ended = True
            raise StopIteration
        if exc is not None:
            raise exc
        return frame

    def close(self) -> None:
        self._stop.set()
        self._want.set()
