"""What the loop's parts give back, and what the loop yields. No torch.

Each part returns a frozen result: the intake a FrameResult, the planner a
runtime.driver.PlanResult, the actuation a Published control, the reasoning slot a
SlotResult. The loop composes one frozen TickRecord per tick from them (with its
ReasonEvents), and runtime.summary.Summary is a fold over the records. StartReport: the
warm-up's.

`TickRecord.to_dict()` is the `--log` line: every field under its own name, in field
order, except the few in `_LOG_FIELDS` (renamed, converted or left out). Enum fields
(TickAction, ReasonEventKind) are StrEnums, so the JSON carries their string values.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields
from typing import Callable

import numpy as np

from edge.contract import ReasonEventKind, TickAction
from runtime.memory import MemoryNeed

# TickRecord.fault_kind: why a tick did not plan. The first three are bad frames.
FRAME, LATE, SOURCE, STAGE = "frame", "late", "source", "stage"
BAD_FRAME_KINDS = (FRAME, LATE, SOURCE)


def rounded_waypoints(wp) -> list:
    """[5, 2] m -> nested lists at 0.1 mm (float64 first, so no float32 digits leak)."""
    return np.round(np.asarray(wp, np.float64), 4).tolist()


def joined(*notes: str | None) -> str | None:
    """One warning line from several ('; ' between them), None when there is none."""
    return "; ".join(n for n in notes if n) or None


@dataclass(frozen=True)
class FrameResult:
    """The intake's answer for one tick: a validated frame, or why there is none."""
    frame: object = None              # edge.sensors.Frame, None: none to plan
    fault: str | None = None          # bad, late or unreadable (one line)
    kind: str | None = None           # FRAME, LATE or SOURCE with a fault
    warning: str | None = None        # planned, but on an adopted timeline
    end: bool = False                 # the source has no more frames


@dataclass(frozen=True)
class Published:
    """The actuation's control for one tick."""
    controls: object                  # edge.control.Controls
    action: TickAction


@dataclass(frozen=True)
class ReasonEvent:
    kind: ReasonEventKind
    tick: int
    detail: str = ""                  # why it started / aborted / failed
    text: str | None = None           # answer text
    tokens: int = 0
    waypoints: list | None = None     # parsed from the answer, [5][2] m
    ticks: int = 0                    # ticks the answer spanned (start and end included)
    compute_ms: float = 0.0           # reasoning step time spent on it


@dataclass(frozen=True)
class SlotResult:
    """The reasoning slot's work in one tick."""
    events: tuple = ()                # ReasonEvent
    steps: int = 0
    ms: float = 0.0                   # reasoning step time this tick
    tokens: int = 0                   # progress of the answer in flight (0: none)
    note: str = ""                    # the scheduler's last reason this tick
    spans: tuple = ()                 # (Span name, start s, end s)


@dataclass(frozen=True)
class TickRecord:
    tick: int
    t_sched: float                    # s, when the tick was due
    t_start: float                    # s, when it started
    late_ms: float = 0.0
    planning_ms: float = 0.0          # frame + plan + control, from the tick's start
    latency_ms: float = 0.0           # from the slot to the published control
    deadline_ms: float = 0.0
    missed: bool = False
    action: TickAction = TickAction.PLAN
    fault: str | None = None          # why this tick did not plan (one line)
    warning: str | None = None        # planned, but the log should say something (one line)
    controls: object = None           # edge.control.Controls
    waypoints: np.ndarray | None = None   # [5, 2] m
    p_end: float | None = None
    frame_index: int | None = None
    reset: str | None = None
    attended: int = 0
    stage_ms: dict = field(default_factory=dict)      # span name -> ms this tick
    spans: tuple = ()                 # (Span name, start s, end s)
    reason_steps: int = 0
    reason_ms: float = 0.0
    reason_tokens: int = 0            # progress of the answer in flight (0: none)
    reason_note: str = ""             # the scheduler's last reason this tick
    events: tuple = ()                # ReasonEvent
    rss_mb: float = 0.0
    over_budget: bool = False
    skipped_slots: int = 0            # tick slots that passed unused after this tick
    speed: float | None = None        # m/s, the planned frame's ego speed (None: no plan)
    fault_kind: str | None = None     # FRAME, LATE, SOURCE or STAGE with a fault

    def to_dict(self) -> dict:
        """The --log line's fields (byte-identical JSON to the hand-written dict it replaced)."""
        out = {}
        for f in fields(self):
            name, convert = _LOG_FIELDS.get(f.name, (f.name, None))
            if name is not None:
                value = getattr(self, f.name)
                out[name] = value if convert is None else convert(value)
        return out


def _controls(c) -> dict | None:
    return None if c is None else {"steer": c.steer, "throttle": c.throttle, "brake": c.brake}


# field -> (key in the log line, or None: left out; conversion, or None: as is)
_LOG_FIELDS: dict[str, tuple[str | None, Callable | None]] = {
    "missed": ("deadline_kept", lambda missed: not missed),
    "controls": ("controls", _controls),
    "waypoints": ("waypoints", lambda wp: None if wp is None else rounded_waypoints(wp)),
    "spans": (None, None),                  # the trace's, not the log's
    "fault_kind": (None, None),             # the summary's; the fault says it in words
    "events": ("events", lambda events: [asdict(e) for e in events]),
    "rss_mb": ("rss_mb", lambda mb: round(mb, 2)),
}


@dataclass
class StartReport:
    need: MemoryNeed
    rss_after_mb: float
    budget_mb: float
    warmup_s: float
    first_frame: bool = True          # the first frame came within first_frame_wait_s
