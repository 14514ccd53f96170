"""The real-time loop: one implementation serves `run`, the profiler and the tests. No torch.

`Loop.tick()`: wait for the tick's slot, take a frame, validate, plan (runtime.driver's
Planner), control, publish; then reasoning steps (runtime.driver's Reasoner) in the slack
as `runtime.scheduler.decide` allows. Every tick publishes a control and yields a
TickRecord to the observers.

Faults never end the loop: a bad frame holds the last control (SAFE_STOP when there is
none, or after `max_bad_frames` in a row); a planning stage that raises gives SAFE_STOP
for that tick and a fresh history next tick; a reasoning stage that raises aborts the
answer; a tick whose planning ends past its deadline is a miss and runs no reasoning.
With `frame_feed` the source is read on its own thread and a frame that has not arrived
when planning must start is a late frame (a bad frame: held or SAFE_STOP, on time).
`max_bad_frames` frames in a row whose timestamps go back, but forward among themselves,
are a sensor clock that restarted: the loop adopts the new timeline with a fresh history.
An observer that raises (a full disk under --log, a closed stdout) is a counted warning
(`Summary.observer_faults`): the control is published first, and the loop goes on. Through
the feed, start() waits for the first frame only `first_frame_wait_s`; `request_stop` (a
signal handler) ends run() after the tick in progress.
docs/hardening.md lists every fault and what the loop does with it.
"""
from __future__ import annotations

import os
import time
from dataclasses import asdict, dataclass, field
from typing import Callable, Iterable

import numpy as np

from edge.answer import parse_waypoints
from edge.config import HistoryConfig, ModelConfig
from edge.control import SAFE_STOP, Controller
from edge.history import RESET_INSTRUCTION
from edge.sensors import Frame, FrameError, Preprocessor, TimestampOrderError, validate
from runtime.feed import FrameFeed, FrameLate
from runtime.memory import MemoryNeed, RssTracker, check_budget, estimate_need, rss_mb
from runtime.scheduler import CostModel, decide
from runtime.stats import RollingStats
from runtime.driver import Planner, PlanResult, Reasoner

MAX_BAD_FRAMES = 3          # bad frames in a row before SAFE_STOP
RESET_TIMELINE = "sensor timestamps restarted"
PLAN_COST_MARGIN = (1.2, 0.002)   # a late-frame wait keeps max(recent plan s) * 1.2 + 2 ms
FRAME_WAIT_MIN = 0.1              # of the period: a tick that cannot meet its deadline anyway
                                  # (it started late) still waits this long for its frame
FIRST_FRAME_WAIT_S = 2.0          # s: start() waits this long (after warm-up) for the first
                                  # frame through the feed; then ticks start without it


def _rounded(wp: np.ndarray) -> list:
    """[5, 2] m -> nested lists at 0.1 mm (float64 first, so no float32 digits leak)."""
    return np.round(np.asarray(wp, np.float64), 4).tolist()


# --- records ---------------------------------------------------------------------------

@dataclass
class ReasonEvent:
    kind: str                         # 'start' | 'answer' | 'abort' | 'fault'
    tick: int
    detail: str = ""                  # why it started / aborted / failed
    text: str | None = None           # answer text
    tokens: int = 0
    waypoints: list | None = None     # parsed from the answer, [5][2] m
    ticks: int = 0                    # ticks the answer spanned (start and end included)
    compute_ms: float = 0.0           # reasoning step time spent on it


@dataclass
class TickRecord:
    tick: int
    t_sched: float                    # s, when the tick was due
    t_start: float                    # s, when it started
    late_ms: float = 0.0
    planning_ms: float = 0.0          # frame + plan + control, from the tick's start
    latency_ms: float = 0.0           # from the slot to the published control
    deadline_ms: float = 0.0
    missed: bool = False
    action: str = "plan"              # 'plan' | 'hold' | 'safe_stop'
    fault: str | None = None          # why this tick did not plan (one line)
    warning: str | None = None        # planned, but the log should say something (one line)
    controls: object = None           # edge.control.Controls
    waypoints: np.ndarray | None = None
    p_end: float | None = None
    frame_index: int | None = None
    reset: str | None = None
    attended: int = 0
    stage_ms: dict = field(default_factory=dict)
    spans: list = field(default_factory=list)         # (name, start s, end s)
    reason_steps: int = 0
    reason_ms: float = 0.0
    reason_tokens: int = 0            # progress of the answer in flight (0: none)
    reason_note: str = ""             # the scheduler's last reason this tick
    events: list = field(default_factory=list)        # ReasonEvent
    rss_mb: float = 0.0
    over_budget: bool = False
    skipped_slots: int = 0            # tick slots that passed unused after this tick

    def to_dict(self) -> dict:
        c = self.controls
        return {
            "tick": self.tick, "t_sched": self.t_sched, "t_start": self.t_start,
            "late_ms": self.late_ms, "planning_ms": self.planning_ms,
            "latency_ms": self.latency_ms, "deadline_ms": self.deadline_ms,
            "deadline_kept": not self.missed, "action": self.action, "fault": self.fault,
            "warning": self.warning,
            "controls": None if c is None else {"steer": c.steer, "throttle": c.throttle,
                                                "brake": c.brake},
            "waypoints": None if self.waypoints is None else _rounded(self.waypoints),
            "p_end": self.p_end, "frame_index": self.frame_index, "reset": self.reset,
            "attended": self.attended, "stage_ms": self.stage_ms,
            "reason_steps": self.reason_steps, "reason_ms": self.reason_ms,
            "reason_tokens": self.reason_tokens, "reason_note": self.reason_note,
            "events": [asdict(e) for e in self.events], "rss_mb": round(self.rss_mb, 2),
            "over_budget": self.over_budget, "skipped_slots": self.skipped_slots,
        }


@dataclass
class StartReport:
    need: MemoryNeed
    rss_before_mb: float
    rss_after_mb: float
    budget_mb: float
    warmup_s: float
    predicted_ms: dict                # reasoning step kind -> predicted cost, ms
    first_frame: bool = True          # the first frame came within first_frame_wait_s


# Planning latencies a Summary holds for its percentiles: 2^20 ticks (~29 h at 10 Hz, 8 MB
# of float64 touched as it fills); the count, mean and max cover every tick however long.
PLANNING_WINDOW = 1 << 20


class Summary:
    """Running totals of a loop; `to_dict` and `lines` for reports.

    Fixed memory: latencies go to preallocated rings (runtime.stats.RollingStats), so a
    car that runs for days does not grow; p50/p99 are over the last `PLANNING_WINDOW`
    ticks (all of them in any shorter run), max over every tick.
    """

    def __init__(self, planning_window: int = PLANNING_WINDOW):
        self.ticks = self.planned = self.misses = self.held = self.safe_stops = 0
        self.bad_frames = self.stage_faults = self.reason_faults = self.over_budget = 0
        self.late_frames = self.warnings = 0
        self.observer_faults = 0                # observer calls that raised (log, status line)
        self.observer_errors: dict[str, str] = {}   # observer -> its first error (one line)
        self.stopped_by: str | None = None      # why run() stopped early (SIGTERM, SIGINT)
        self.answers = self.aborted = self.tokens = self.skipped_slots = 0
        self.reason_s = 0.0
        self.planning_ms = RollingStats(planning_window)       # ms, slot to control
        self.answer_ticks = RollingStats(1)    # ticks an answer spanned: its totals only
        self.peak_rss_mb = self.rss_growth_mb = self.baseline_rss_mb = 0.0
        self.wall_s = 0.0

    def add(self, rec: TickRecord) -> None:
        self.ticks += 1
        self.planned += rec.action == "plan"
        self.held += rec.action == "hold"
        self.safe_stops += rec.action == "safe_stop"
        self.misses += rec.missed
        self.over_budget += rec.over_budget
        self.skipped_slots += rec.skipped_slots
        self.warnings += rec.warning is not None
        self.planning_ms.add(rec.latency_ms)
        self.reason_s += rec.reason_ms / 1e3
        for e in rec.events:
            if e.kind == "answer":
                self.answers += 1
                self.tokens += e.tokens
                self.answer_ticks.add(e.ticks)
            elif e.kind in ("abort", "fault"):
                self.aborted += 1

    @property
    def tokens_per_s(self) -> float | None:
        return self.tokens / self.reason_s if self.reason_s > 0 and self.tokens else None

    def planning_stats(self) -> dict:
        r = self.planning_ms
        if not r.seen:
            return {"p50": None, "p99": None, "max": None}
        return {"p50": r.percentile(50), "p99": r.percentile(99), "max": r.total_max}

    def _answer_ticks(self) -> dict | None:
        a = self.answer_ticks
        return {"mean": a.total_mean, "max": a.total_max} if a.seen else None

    def to_dict(self) -> dict:
        return {"ticks": self.ticks, "planned": self.planned, "deadline_misses": self.misses,
                "held": self.held, "safe_stop_ticks": self.safe_stops,
                "bad_frames": self.bad_frames, "late_frames": self.late_frames,
                "warnings": self.warnings, "stage_faults": self.stage_faults,
                "reason_faults": self.reason_faults, "over_budget_ticks": self.over_budget,
                "observer_faults": self.observer_faults,
                "observer_errors": dict(self.observer_errors), "stopped_by": self.stopped_by,
                "skipped_slots": self.skipped_slots, "planning_ms": self.planning_stats(),
                "answers": self.answers, "answers_aborted": self.aborted,
                "tokens": self.tokens, "tokens_per_s": self.tokens_per_s,
                "ticks_per_answer": self._answer_ticks(),
                "peak_rss_mb": self.peak_rss_mb, "rss_growth_mb": self.rss_growth_mb,
                "wall_s": self.wall_s}

    def lines(self) -> list[str]:
        p = self.planning_stats()
        f = lambda x: "-" if x is None else f"{x:.1f}"
        tps = self.tokens_per_s
        at = self._answer_ticks()
        return self._stop_lines() + [
            f"ticks {self.ticks} ({self.wall_s:.1f} s): planned {self.planned}, held {self.held}, "
            f"safe stop {self.safe_stops}; deadline misses {self.misses}",
            f"planning ms (slot to control): p50 {f(p['p50'])}  p99 {f(p['p99'])}  max {f(p['max'])}",
            f"faults: bad frames {self.bad_frames} (late {self.late_frames}), stage "
            f"{self.stage_faults}, reasoning {self.reason_faults}; warnings {self.warnings}",
            f"reasoning: {self.answers} answers, {self.tokens} tokens, "
            f"{'-' if tps is None else f'{tps:.1f}'} tokens/s"
            + (f", {at['mean']:.1f} ticks per answer (max {at['max']:.0f})" if at else ""),
            f"resident memory: peak {self.peak_rss_mb:.0f} MB, growth {self.rss_growth_mb:+.1f} MB "
            f"after warm-up",
        ] + self._observer_lines()

    def _stop_lines(self) -> list[str]:
        return [f"stopped by {self.stopped_by} after {self.ticks} ticks"] if self.stopped_by else []

    def _observer_lines(self) -> list[str]:
        """Warnings: observers (the log, the status line) that failed; the controls went on."""
        if not self.observer_faults:
            return []
        first = "; ".join(f"{k}: {v}" for k, v in self.observer_errors.items())
        return [f"warning: {self.observer_faults} observer calls failed, controls went on "
                f"({first})"]


# --- the loop --------------------------------------------------------------------------

def observer_name(fn: Callable) -> str:
    """How the summary names an observer: its `observer_name`, else its function or class."""
    return (getattr(fn, "observer_name", None) or getattr(fn, "__name__", None)
            or type(fn).__name__)


class Loop:
    """Tick at the profile's rate: plan first, always; reason in the slack.

    stages: OrtStages or anything with its interface (FakeStages, FaultyStages). source:
    an iterable of Frames. profile: a runtime.profiles.Profile (its `loop` settings).
    clock/sleep: seconds; a FakeClock makes the loop deterministic. observers: callables
    taking each TickRecord (the CLI's status line and --log, the profiler, a trace).
    actuator: called with each tick's Controls. frame_feed: read the source on a thread
    (runtime.feed) so a stalled source gives late frames instead of a stalled tick; it
    waits in real time, so leave it off with a FakeClock. close() ends the reader.
    """

    def __init__(self, stages, source: Iterable[Frame], profile, *, cfg: ModelConfig,
                 tokenizer, embeddings: np.ndarray,
                 clock: Callable[[], float] = time.perf_counter,
                 sleep: Callable[[float], None] = time.sleep,
                 controller=None, safe_stop=None, observers: Iterable[Callable] = (),
                 actuator: Callable | None = None, reasoning: bool = True,
                 max_bad_frames: int = MAX_BAD_FRAMES, seed: int = 0,
                 history: HistoryConfig | None = None, rss: Callable[[], float] = rss_mb,
                 memory_budget_mb: float | None = None, costs: CostModel | None = None,
                 preprocess: Callable | None = None, frame_feed: bool = False,
                 first_frame_wait_s: float = FIRST_FRAME_WAIT_S):
        controller = controller or Controller()
        safe_stop = safe_stop or SAFE_STOP
        self.stages, self.profile, self.cfg = stages, profile, cfg
        self.clock, self.sleep = clock, sleep
        self.controller, self.safe_stop, self.actuator = controller, safe_stop, actuator
        self.observers = list(observers)
        self.reasoning, self.max_bad_frames = reasoning, max_bad_frames
        if preprocess is None:    # two threads halve it (5.5 -> 3.1 ms a frame, 2-core host)
            threads = 2 if profile.runtime.intra_op_threads >= 2 and (os.cpu_count() or 1) >= 2 else 1
            preprocess = Preprocessor(threads=threads)
        self.planner = Planner(stages, cfg, tokenizer, embeddings, history=history, seed=seed,
                               clock=clock, preprocess=preprocess)
        self.reasoner = Reasoner(stages, cfg, tokenizer, embeddings)
        self.tok = tokenizer
        ls = profile.loop
        self.period_s = 1.0 / ls.tick_hz
        self.deadline_ms = ls.planning_deadline_ms_p99
        self.every = int(ls.reasoning_every_ticks)
        self.budget_mb = ls.memory_budget_mb if memory_budget_mb is None else memory_budget_mb
        self.costs = costs or CostModel(rel_margin=getattr(ls, "safety_margin", 0.2))
        self.memory = RssTracker(rss)
        self.summary = Summary()
        self._feed = FrameFeed(source) if frame_feed else None
        self._frames = None if frame_feed else iter(source)
        self._plan_s = np.zeros(32)         # recent frame-to-control times (s), a ring
        self._plan_n = 0
        self._order_streak = 0              # frames in a row refused for going back in time
        self._refused_ts: float | None = None
        self._primed: tuple | None = None     # (first frame, its exception), fetched at start
        self._started = False
        self._n = 0
        self._slot = 0.0
        self._t0 = 0.0
        self._prev_ts: float | None = None
        self._bad_streak = 0
        self._last_controls = None          # last planned control (held on a bad frame)
        self._stopped = True                # controller state is stale (start, safe stop)
        self._pending: str | None = "first tick"     # why the next answer should start
        self.first_frame_wait_s = first_frame_wait_s
        self._stop_why: str | None = None     # set by request_stop (a signal handler)
        self._observer_note: str | None = None   # an observer's first failure, for the next tick

    def add_observer(self, fn: Callable[[TickRecord], None]) -> None:
        self.observers.append(fn)

    def request_stop(self, why: str) -> None:
        """End run() before its next tick (the tick in progress completes: its control is
        published and every observer sees it). Safe to call from a signal handler."""
        self._stop_why = why

    @property
    def stop_requested(self) -> str | None:
        return self._stop_why

    def memory_need(self, weight_bytes: int = 0) -> MemoryNeed:
        """Weights (stage files) + both KV caches + the loop's buffers + the token table
        (whole: runtime.bundle reads it into memory, no longer maps it)."""
        return estimate_need(weight_bytes, self.planner.cache.nbytes + self.reasoner.cache.nbytes,
                             self.planner.buffer_bytes + self.reasoner.buffer_bytes,
                             self.planner.embeddings.nbytes)

    # --- start --------------------------------------------------------------------------

    def start(self, weight_bytes: int = 0, check_memory: bool = True) -> StartReport:
        """Warm up at the largest shapes (twice: the second pass seeds the step-cost model),
        then hold the resident set to the budget (MemoryBudgetError) and start the clock."""
        need = self.memory_need(weight_bytes)
        before = self.memory.sample()
        t0 = self.clock()
        if self._feed is not None:
            self._feed.prefetch()                  # the first read overlaps the warm-up
        for _ in range(2):
            t_plan = self.clock()
            self.planner.warm_up()
            self._plan_s[0] = self.clock() - t_plan      # seeds the late-frame wait
            self.reasoner.warm_up(lambda k, s: None, self.clock)
        self.reasoner.warm_up(self.costs.observe, self.clock)
        first_frame = self._prime()
        warm_s = self.clock() - t0
        after = self.memory.start()
        if check_memory:
            check_budget(after, self.budget_mb, need)
        self.controller.reset()
        self._started = True
        self._t0 = self._slot = self.clock()
        self.summary.baseline_rss_mb = after
        return StartReport(need, before, after, self.budget_mb, warm_s,
                           {k: self.costs.predict(k) * 1e3 for k in ("prefill", "decode")},
                           first_frame)

    def _prime(self) -> bool:
        """Fetch the first frame now (a source's start-up cost is not a tick's) and warm
        preprocessing on it with a throwaway generator (the planner's stays untouched).
        Through the feed it waits at most first_frame_wait_s: a source that hangs on its
        first frame must not hold back the ticks (they SAFE_STOP as late frames until it
        delivers). False when no frame came in that time."""
        try:
            if self._feed is not None:
                self._primed = (self._feed.get(self.first_frame_wait_s), None)
            else:
                self._primed = (self._next_frame(None), None)
        except FrameLate:                          # still in flight: a later tick takes it
            self._primed = None
            return False
        except Exception as e:                     # StopIteration included: seen at tick 0
            self._primed = (None, e)
            return True
        try:
            validate(self._primed[0])
            self.planner.preprocess(self._primed[0], np.random.default_rng(0))
        except Exception:
            pass                                   # a bad first frame is tick 0's fault
        return True

    # --- one tick -----------------------------------------------------------------------

    def tick(self) -> TickRecord | None:
        """One tick; None when the source has no more frames."""
        if not self._started:
            raise RuntimeError("Loop.start() must run before the first tick")
        slot = self._slot
        now = self.clock()
        if now < slot:
            self.sleep(slot - now)
        t_start = self.clock()
        rec = TickRecord(tick=self._n, t_sched=slot, t_start=t_start,
                         late_ms=max(0.0, (t_start - slot) * 1e3), deadline_ms=self.deadline_ms)
        frame = self._take_frame(rec)
        if frame is None and rec.fault is None:
            return None
        t_frame = self.clock()
        plan = self._plan(frame, rec) if frame is not None else None
        self._control(frame, plan, rec)
        t_end = self.clock()
        if self._feed is not None:
            self._feed.prefetch()                  # the next frame is read in the slack
        if plan is not None:
            self._plan_s[self._plan_n % len(self._plan_s)] = t_end - t_frame
            self._plan_n += 1
        rec.planning_ms = (t_end - t_start) * 1e3
        rec.latency_ms = (t_end - slot) * 1e3
        rec.missed = rec.latency_ms > self.deadline_ms
        next_slot = slot + self.period_s
        rec.rss_mb = self.memory.tick()
        rec.over_budget = bool(self.budget_mb and rec.rss_mb > self.budget_mb)
        if self.reasoning:
            self._reason(rec, plan, next_slot)
        self._finish(rec, next_slot)
        return rec

    def _next_frame(self, wait_until: float | None) -> Frame:
        """The source's next frame; with the feed, FrameLate past wait_until (s, clock)."""
        if self._feed is None:
            return next(self._frames)
        return self._feed.get(None if wait_until is None else wait_until - self.clock())

    def _plan_budget_s(self) -> float:
        """Frame-to-control time to allow for: the recent worst, with a margin (s)."""
        scale, extra = PLAN_COST_MARGIN
        return float(self._plan_s.max()) * scale + extra

    def _take_frame(self, rec: TickRecord) -> Frame | None:
        # The frame must be in hand when planning, at its recent worst, still meets the
        # deadline; a tick already too late for that waits a little (a plan, even late,
        # beats holding one more tick).
        plan_s = self._plan_budget_s()
        wait_until = max(rec.t_sched + self.deadline_ms / 1e3 - plan_s,
                         rec.t_start + FRAME_WAIT_MIN * self.period_s)
        frame = None
        try:
            if self._primed is not None:
                frame, exc = self._primed
                self._primed = None
                if exc is not None:
                    raise exc
            else:
                frame = self._next_frame(wait_until)
            validate(frame, self._prev_ts)
        except StopIteration:
            return None
        except FrameLate as e:
            rec.fault = f"late frame: {e} of the tick (planning needs ~{plan_s * 1e3:.0f} ms " \
                        f"of the {self.deadline_ms:g} ms deadline)"
            self.summary.late_frames += 1
            return None
        except TimestampOrderError as e:
            return self._new_timeline(frame, rec, e)
        except FrameError as e:
            rec.fault = f"bad frame: {e}"
            return None
        except Exception as e:                     # a source that fails to read a frame
            rec.fault = f"source: {type(e).__name__}: {e}"
            return None
        self._order_streak, self._refused_ts = 0, None
        return frame

    def _new_timeline(self, frame: Frame, rec: TickRecord, err: FrameError) -> Frame | None:
        """A frame earlier than the last accepted one is refused, unless it is the
        max_bad_frames-th in a row of frames that go forward among themselves: then the
        sensor's clock restarted (a reboot, a replay rewound), and refusing on would stop
        the car for good. The new timeline starts with a fresh history."""
        try:
            validate(frame)                        # everything but the order
        except FrameError as e:
            rec.fault = f"bad frame: {e}"
            return None
        ts = float(frame.timestamp)
        forward = self._refused_ts is not None and ts > self._refused_ts
        self._order_streak = self._order_streak + 1 if forward else 1
        self._refused_ts = ts
        if self._order_streak < self.max_bad_frames:
            rec.fault = f"bad frame: {err}"
            return None
        rec.warning = (f"timestamps went back {self._prev_ts - ts:.3f} s for {self._order_streak} "
                       f"frames in a row: adopted {ts:.3f} s as the sensor's new timeline")
        self._prev_ts = None
        self._order_streak, self._refused_ts = 0, None
        self.planner.invalidate(RESET_TIMELINE)
        return frame

    def _plan(self, frame: Frame, rec: TickRecord) -> PlanResult | None:
        try:
            plan = self.planner.plan_tick(frame)
        except Exception as e:
            self.planner.invalidate()
            rec.fault = f"stage: {type(e).__name__}: {e}"
            self.summary.stage_faults += 1
            return None
        self._prev_ts = float(frame.timestamp)
        if plan.note:
            rec.warning = f"{rec.warning}; {plan.note}" if rec.warning else plan.note
        rec.waypoints, rec.p_end, rec.frame_index = plan.waypoints, plan.p_end, plan.frame_index
        rec.reset, rec.attended, rec.spans = plan.reset, plan.attended, plan.spans
        for name, a, b in plan.spans:
            rec.stage_ms[name] = rec.stage_ms.get(name, 0.0) + (b - a) * 1e3
        return plan

    def _control(self, frame: Frame | None, plan: PlanResult | None, rec: TickRecord) -> None:
        if plan is not None:
            if self._stopped:                      # stale PID windows after a stop
                self.controller.reset()
                self._stopped = False
            controls = self.controller.step(plan.waypoints, float(frame.speed))
            self._last_controls = controls
            self._bad_streak = 0
            rec.action = "plan"
        elif frame is not None:                    # a good frame, a planning stage failed
            controls, rec.action = self.safe_stop, "safe_stop"
        else:                                      # a bad frame
            self._bad_streak += 1
            self.summary.bad_frames += 1
            if self._bad_streak >= self.max_bad_frames or self._last_controls is None:
                controls, rec.action = self.safe_stop, "safe_stop"
            else:
                controls, rec.action = self._last_controls, "hold"
        if rec.action == "safe_stop":              # nothing to hold until a new plan
            self._stopped = True
            self._last_controls = None
        rec.controls = controls
        if self.actuator is not None:
            self.actuator(controls)

    # --- reasoning in the slack ---------------------------------------------------------

    def _reason(self, rec: TickRecord, plan: PlanResult | None, next_slot: float) -> None:
        r = self.reasoner
        if plan is not None:
            if plan.reset == RESET_INSTRUCTION:
                if r.active:
                    r.abort()
                    rec.events.append(ReasonEvent("abort", rec.tick, "instruction changed"))
                self._pending = "instruction changed"
            elif self.every > 0 and rec.tick % self.every == 0 and self._pending is None:
                self._pending = f"every {self.every} ticks"
        if rec.missed or rec.over_budget:
            rec.reason_note = "deadline missed: no reasoning" if rec.missed else \
                "over the memory budget: no reasoning"
            rec.reason_tokens = r.n_tokens if r.active else 0
            return
        if not r.active and self._pending and plan is not None:
            r.start(self.planner, rec.tick, rec.t_start, self._pending)
            rec.events.append(ReasonEvent("start", rec.tick, self._pending))
            self._pending = None
        while r.active:
            d = decide(self.clock(), next_slot, self.costs, r.state)
            rec.reason_note = d.reason
            if not d.run:
                break
            t0 = self.clock()
            try:
                done = r.step()
            except Exception as e:
                r.abort()
                self.summary.reason_faults += 1
                rec.events.append(ReasonEvent("fault", rec.tick, f"{type(e).__name__}: {e}"))
                break
            t1 = self.clock()
            self.costs.observe(d.step, t1 - t0)
            r.compute_s += t1 - t0
            rec.reason_steps += 1
            rec.reason_ms += (t1 - t0) * 1e3
            rec.spans.append((f"reason:{d.step}", t0, t1))
            if done:
                rec.events.append(self._answer_event(rec.tick))
        rec.reason_tokens = r.n_tokens if r.active else 0

    def _answer_event(self, tick: int) -> ReasonEvent:
        r = self.reasoner
        ids = r.answer_ids()
        text = self.tok.decode(ids)
        wp = parse_waypoints(text)
        return ReasonEvent("answer", tick, r.why, text=text, tokens=len(ids),
                           waypoints=None if wp is None else _rounded(wp),
                           ticks=tick - r.started_tick + 1, compute_ms=r.compute_s * 1e3)

    def _finish(self, rec: TickRecord, next_slot: float) -> None:
        now = self.clock()
        if now > next_slot + self.period_s:        # whole slots passed: start at the latest
            rec.skipped_slots = int((now - next_slot) // self.period_s)
            next_slot += rec.skipped_slots * self.period_s
        self._slot = next_slot
        self._n += 1
        if self._observer_note:                    # seen by this tick's observers (the log)
            rec.warning = f"{rec.warning}; {self._observer_note}" if rec.warning \
                else self._observer_note
            self._observer_note = None
        self.summary.add(rec)
        self.summary.peak_rss_mb = self.memory.peak_mb
        self.summary.rss_growth_mb = self.memory.growth_mb
        self.summary.wall_s = now - self._t0
        for fn in self.observers:
            self._notify(fn, rec)

    def _notify(self, fn: Callable, rec: TickRecord) -> None:
        """Call one observer. Its failure (a full disk under --log, a closed stdout) is
        counted and its first error kept for the summary and the next tick's warning; it
        never ends the tick or the loop: the control is already published."""
        try:
            fn(rec)
        except Exception as e:
            name = observer_name(fn)
            self.summary.observer_faults += 1
            if name not in self.summary.observer_errors:
                msg = f"{type(e).__name__}: {e}".splitlines()[0]
                self.summary.observer_errors[name] = msg
                self._observer_note = f"observer {name} failed at tick {rec.tick}: {msg}"

    def close(self) -> None:
        """Let the frame reader go (with frame_feed); the loop takes no more frames."""
        if self._feed is not None:
            self._feed.close()
        getattr(self.planner.preprocess, "close", lambda: None)()

    # --- many ticks ---------------------------------------------------------------------

    def run(self, ticks: int | None = None, seconds: float | None = None) -> Summary:
        """Tick until `ticks` ticks, `seconds` s, or the end of the source; start() first
        if it has not run. Returns the summary (also `self.summary`, e.g. after Ctrl-C)."""
        if not self._started:
            self.start()
        n = 0
        while ticks is None or n < ticks:
            if self._stop_why is not None:
                self.summary.stopped_by = self._stop_why
                break
            if seconds is not None and self.clock() - self._t0 >= seconds:
                break
            if self.tick() is None:
                break
            n += 1
        return self.summary
