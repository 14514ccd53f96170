"""Frame intake: each tick's frame, validated once, on time or late, on the sensor's
timeline. No torch.

A frame that fails `edge.sensors.validate` is a bad frame (the tick's `fault`). Through
the feed (runtime.feed: the source on its own thread) a frame that has not arrived when
planning must start is a late frame, a bad frame too. MAX_BAD_FRAMES frames in a row
whose timestamps go back, but forward among themselves, are a sensor clock that
restarted: the intake adopts the new timeline and the planner starts a fresh history.
"""
from __future__ import annotations

import contextlib
from typing import Callable, Iterable

from edge.sensors import Frame, FrameError, TimestampOrderError, validate
from runtime.feed import FrameFeed, FrameLate
from runtime.records import FRAME, LATE, SOURCE, FrameResult

MAX_BAD_FRAMES = 3          # bad frames in a row before SAFE_STOP (and a timeline is adopted)
RESET_TIMELINE = "sensor timestamps restarted"
FIRST_FRAME_WAIT_S = 2.0    # s: start() waits this long (after warm-up) for the first
                            # frame through the feed; then ticks start without it


class FrameIntake:
    """The loop's frames. source: an iterable of Frames; feed: read it on a thread (waits
    in real time, so leave it off with a FakeClock); restart(reason): the planner's
    invalidate, for an adopted timeline."""

    def __init__(self, source: Iterable[Frame], clock: Callable[[], float], *,
                 deadline_ms: float, feed: bool, restart: Callable[[str], None],
                 first_frame_wait_s: float = FIRST_FRAME_WAIT_S):
        self.clock, self.restart = clock, restart
        self.deadline_ms, self.first_frame_wait_s = deadline_ms, first_frame_wait_s
        self._feed = FrameFeed(source) if feed else None
        self._frames = None if feed else iter(source)
        self._primed: tuple | None = None     # (first frame, its exception), fetched at start
        self._prev_ts: float | None = None    # s, the last planned frame's timestamp
        self._order_streak = 0                # frames in a row refused for going back in time
        self._refused_ts: float | None = None

    def prefetch(self) -> None:
        """Start reading the next frame (through the feed; a no-op without it)."""
        if self._feed is not None:
            self._feed.prefetch()

    def prime(self, warm: Callable[[Frame], object]) -> bool:
        """Fetch the first frame now (a source's start-up cost is not a tick's) and warm
        preprocessing on it (`warm(frame)`). Through the feed it waits at most
        first_frame_wait_s: a source that hangs on its first frame must not hold back
        the ticks (they SAFE_STOP as late frames until it delivers). False when no frame
        came in that time."""
        try:
            self._primed = (self._feed.get(self.first_frame_wait_s) if self._feed is not None
                            else next(self._frames), None)
        except FrameLate:                          # still in flight: a later tick takes it
            self._primed = None
            return False
        except Exception as e:                     # StopIteration included: seen at tick 0
            self._primed = (None, e)
            return True
        with contextlib.suppress(Exception):       # a bad first frame is tick 0's fault
            validate(self._primed[0])
            warm(self._primed[0])
        return True

    def take(self, wait_until: float, plan_s: float) -> FrameResult:
        """The tick's frame, validated, or the fault that left it without one (`end` at
        the source's end). wait_until: s on the clock (the feed waits no longer); plan_s:
        the planning time it allowed for (named in a late fault)."""
        frame = None
        try:
            frame = self._next(wait_until)
            validate(frame, self._prev_ts)
        except StopIteration:
            return FrameResult(end=True)
        except FrameLate as e:
            return FrameResult(fault=f"late frame: {e} of the tick (planning needs "
                                     f"~{plan_s * 1e3:.0f} ms of the {self.deadline_ms:g} ms "
                                     f"deadline)", kind=LATE)
        except TimestampOrderError as e:
            return self._new_timeline(frame, e)
        except FrameError as e:
            return FrameResult(fault=f"bad frame: {e}", kind=FRAME)
        except Exception as e:                     # a source that fails to read a frame
            return FrameResult(fault=f"source: {type(e).__name__}: {e}", kind=SOURCE)
        self._order_streak, self._refused_ts = 0, None
        return FrameResult(frame)

    def planned(self, frame: Frame) -> None:
        """The frame was planned: the next one must come after its timestamp."""
        self._prev_ts = float(frame.timestamp)

    def _next(self, wait_until: float) -> Frame:
        if self._primed is not None:
            frame, exc = self._primed
            self._primed = None
            if exc is not None:
                raise exc
            return frame
        if self._feed is None:
            return next(self._frames)
        return self._feed.get(wait_until - self.clock())

    def _new_timeline(self, frame: Frame, err: FrameError) -> FrameResult:
        """A frame earlier than the last accepted one is refused, unless it is the
        MAX_BAD_FRAMES-th in a row of frames that go forward among themselves: then the
        sensor's clock restarted (a reboot, a replay rewound), and refusing on would stop
        the car for good. The new timeline starts with a fresh history."""
        try:
            validate(frame)                        # everything but the order
        except FrameError as e:
            return FrameResult(fault=f"bad frame: {e}", kind=FRAME)
        ts = float(frame.timestamp)
        forward = self._refused_ts is not None and ts > self._refused_ts
        self._order_streak = self._order_streak + 1 if forward else 1
        self._refused_ts = ts
        if self._order_streak < MAX_BAD_FRAMES:
            return FrameResult(fault=f"bad frame: {err}", kind=FRAME)
        warning = (f"timestamps went back {self._prev_ts - ts:.3f} s for {self._order_streak} "
                   f"frames in a row: adopted {ts:.3f} s as the sensor's new timeline")
        self._prev_ts = None
        self._order_streak, self._refused_ts = 0, None
        self.restart(RESET_TIMELINE)
        return FrameResult(frame, warning=warning)

    def close(self) -> None:
        """Let the reader thread go; no more frames are taken."""
        if self._feed is not None:
            self._feed.close()

