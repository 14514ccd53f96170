"""The run's summary: the loop's TickStats plus what only the loop knows (frame and stage
faults, failed observers, why it stopped, the resident set's peak and growth). No torch."""
from __future__ import annotations

from runtime.records import BAD_FRAME_KINDS, LATE, STAGE
from runtime.stats import PLANNING_WINDOW, TickStats


class Summary(TickStats):
    """Running totals of a loop over every tick; `to_dict` and `lines` for reports.

    Fixed memory (runtime.stats.TickStats): p50/p99 are over the last `planning_window`
    ticks (all of them in any shorter run), max over every tick.
    """

    def __init__(self, planning_window: int = PLANNING_WINDOW):
        super().__init__(planning_window=planning_window)
        self.bad_frames = self.late_frames = self.stage_faults = 0   # from the records
        # the run's own facts, set by the loop beside the fold:
        self.observer_faults = 0                # observer calls that raised (log, status line)
        self.observer_errors: dict[str, str] = {}   # observer -> its first error (one line)
        self.stopped_by: str | None = None      # why run() stopped early (SIGTERM, SIGINT)
        self.peak_rss_mb = self.rss_growth_mb = 0.0   # RssTracker's
        self.wall_s = 0.0

    def add(self, rec) -> None:
        """Fold one TickRecord in: TickStats' figures, and the faults by kind."""
        super().add(rec)
        self.bad_frames += rec.fault_kind in BAD_FRAME_KINDS
        self.late_frames += rec.fault_kind == LATE
        self.stage_faults += rec.fault_kind == STAGE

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
        stop = [f"stopped by {self.stopped_by} after {self.ticks} ticks"] if self.stopped_by else []
        return stop + [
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

    def _observer_lines(self) -> list[str]:
        """Warnings: observers (the log, the status line) that failed; the controls went on."""
        if not self.observer_faults:
            return []
        first = "; ".join(f"{k}: {v}" for k, v in self.observer_errors.items())
        return [f"warning: {self.observer_faults} observer calls failed, controls went on "
                f"({first})"]
