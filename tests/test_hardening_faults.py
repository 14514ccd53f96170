"""Hardening matrix, rows 4 and 5: faults injected into a running loop, and a short soak
(docs/hardening.md; the 20,000-tick soak is bench/soak.py).

Faults go through runtime.testing.FaultyStages around FakeStages on a FakeClock, so every
timing is exact. Expected: SAFE_STOP within the tick a planning stage fails, a plan again
the tick after the fault clears, deadline misses counted, every tick a control, and a
resident set that does not grow.
"""
from __future__ import annotations

import dataclasses
import gc
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from numpy._core.multiarray import _set_madvise_hugepage

from edge.control import SAFE_STOP
from runtime.driver import RESET_AFTER_FAULT
from runtime.testing import FakeClock
from runtime.memory import rss_mb
from runtime.testing import Fault, FaultyStages
from tests.hardening_helpers import assert_every_tick_controls, drive, fake_stages, hloop
from tests.test_loop import cheap_preprocess, fixed_rss, frames, profile


def faulty(**kw):
    clock = FakeClock(10.0)
    st = FaultyStages(fake_stages(clock), sleep=clock.sleep)
    return st, hloop(frames(kw.pop("n", 30)), stages=st, clock=clock, **kw), clock


class ArmAt:
    """Observer: arm (or clear) faults at the end of given ticks."""

    def __init__(self, stages, plan: dict):
        self.stages, self.plan = stages, plan

    def __call__(self, rec):
        action = self.plan.get(rec.tick)
        if action == "clear":
            self.stages.clear()
        elif action is not None:
            self.stages.arm(action)


@pytest.mark.parametrize("method", ["encode", "backbone", "plan"])
def test_a_stage_that_raises_once_is_a_safe_stop_that_tick_then_plans(method, tmp_path):
    st, loop, _ = faulty()
    loop.add_observer(ArmAt(st, {4: Fault(method, "raise")}))
    recs, rows = drive(loop, 10, tmp_path / "log.jsonl")
    assert_every_tick_controls(recs, rows)
    assert [r.action for r in recs] == ["plan"] * 5 + ["safe_stop"] + ["plan"] * 4
    assert recs[5].controls == SAFE_STOP and not recs[5].missed
    assert rows[5]["fault"] == f"stage: InjectedFault: injected fault in {method}"
    assert recs[6].reset == RESET_AFTER_FAULT and recs[6].frame_index == 0   # fresh history
    assert loop.summary.stage_faults == 1 and loop.summary.safe_stops == 1


def test_a_stage_that_raises_every_time_stops_every_tick_until_it_clears(tmp_path):
    st, loop, _ = faulty()
    loop.add_observer(ArmAt(st, {2: Fault("backbone", "raise", times=None), 9: "clear"}))
    recs, rows = drive(loop, 14, tmp_path / "log.jsonl")
    assert_every_tick_controls(recs, rows)
    assert [r.action for r in recs] == ["plan"] * 3 + ["safe_stop"] * 7 + ["plan"] * 4
    assert all(r.controls == SAFE_STOP and "injected fault in backbone" in r.fault
               for r in recs[3:10])
    assert loop.summary.stage_faults == 7 and loop.summary.misses == 0
    assert recs[10].reset == RESET_AFTER_FAULT


def test_non_finite_stage_output_is_a_safe_stop_then_plans(tmp_path):
    st, loop, _ = faulty()
    loop.add_observer(ArmAt(st, {3: Fault("plan", "nan")}))
    recs, rows = drive(loop, 7, tmp_path / "log.jsonl")
    assert [r.action for r in recs] == ["plan"] * 4 + ["safe_stop"] + ["plan"] * 2
    assert "non-finite waypoints" in rows[4]["fault"]


def test_a_reasoning_stage_that_raises_every_time_never_touches_planning(tmp_path):
    st, loop, _ = faulty(prof=profile(reasoning_every_ticks=3))
    st.arm(Fault("reason_step", "raise", times=None))
    recs, rows = drive(loop, 12, tmp_path / "log.jsonl")
    assert_every_tick_controls(recs, rows)
    assert all(r.action == "plan" and r.fault is None and not r.missed for r in recs)
    faults = [e for r in recs for e in r.events if e.kind == "fault"]
    assert len(faults) == loop.summary.reason_faults >= 4 and loop.summary.answers == 0
    assert any(e["kind"] == "fault" for row in rows for e in row["events"])


def test_a_stage_taking_three_periods_once_is_a_counted_miss_and_the_loop_catches_up(tmp_path):
    """The slow tick publishes its (late) plan and is a miss; the slots it overran are not
    replayed; the next tick starts at once on the latest slot (a fresh control soon
    beats an on-time one later), so it may be a second, counted miss; then on time."""
    st, loop, clock = faulty()
    loop.add_observer(ArmAt(st, {3: Fault("backbone", "sleep", seconds=3 * loop.period_s)}))
    recs, rows = drive(loop, 10, tmp_path / "log.jsonl")
    assert_every_tick_controls(recs, rows)
    slow = recs[4]
    assert slow.missed and slow.action == "plan" and not rows[4]["deadline_kept"]
    assert slow.latency_ms > 300 and slow.reason_steps == 0
    assert slow.reason_note == "deadline missed: no reasoning"
    assert slow.skipped_slots == 2                     # the slots it overran are not replayed
    assert 0 < recs[5].late_ms < loop.period_s * 1e3   # at once, on the latest slot
    assert all(not r.missed and r.late_ms < 1e-6 for r in recs[6:])   # then on time
    assert loop.summary.misses == sum(r.latency_ms > r.deadline_ms for r in recs) == 2


def test_a_stage_slower_than_the_period_every_tick_misses_every_tick_and_goes_on(tmp_path):
    clock = FakeClock(10.0)
    st = fake_stages(clock, cost_s={"encode": 0.15})
    loop = hloop(frames(8), stages=st, clock=clock)
    recs, rows = drive(loop, 8, tmp_path / "log.jsonl")
    assert_every_tick_controls(recs, rows)
    assert all(r.action == "plan" and r.missed and r.reason_steps == 0 for r in recs)
    assert loop.summary.misses == 8


# --- memory pressure --------------------------------------------------------------------

class Pressure:
    """An rss function: a fixed resident set plus `extra_mb` while pressure is on (the
    loop's reaction is the subject; real allocation is the fresh-interpreter test's)."""

    def __init__(self):
        self.extra_mb = 0.0

    def __call__(self) -> float:
        return fixed_rss() + self.extra_mb


def test_memory_pressure_over_the_budget_sheds_reasoning_and_keeps_planning(tmp_path):
    pressure = Pressure()
    clock = FakeClock(10.0)
    st = fake_stages(clock)
    loop = hloop(frames(30), stages=st, clock=clock, rss=pressure, start=False,
                 prof=profile(reasoning_every_ticks=2))
    loop.start(check_memory=False)
    loop.budget_mb = loop.memory.baseline_mb + 100.0
    on = lambda r: setattr(pressure, "extra_mb", 150.0 if 4 <= r.tick < 12 else 0.0)
    loop.add_observer(on)
    recs, rows = drive(loop, 24, tmp_path / "log.jsonl")
    assert_every_tick_controls(recs, rows)
    over = [r.tick for r in recs if r.over_budget]
    assert over == list(range(5, 13))                  # sampled the tick after it began
    assert all(r.action == "plan" and r.reason_steps == 0 for r in recs if r.over_budget)
    assert all(r.reason_note == "over the memory budget: no reasoning" for r in recs[5:13])
    assert any(r.reason_steps for r in recs[13:])      # reasoning comes back when it clears
    assert loop.summary.over_budget == 8 and loop.summary.misses == 0


def real_allocation_scenario(log_path: str) -> dict:
    """An observer (standing in for anything else in the process) holds 256 MB for three
    ticks while the loop samples the real resident set against a budget 128 MB above it."""
    clock = FakeClock(10.0)
    loop = hloop(frames(40), stages=fake_stages(clock), clock=clock, start=False, rss=rss_mb)
    loop.start(check_memory=False)
    for _ in range(10):                                # settle allocator caches
        loop.tick()
    gc.collect()
    base = rss_mb()
    loop.budget_mb = base + 128.0
    held = {}

    def hog(rec):
        if rec.tick == 14:
            held["a"] = np.ones(256 << 20, np.uint8)   # touched: 256 MB resident
        elif rec.tick == 17:
            held.clear()
    loop.add_observer(hog)
    recs, rows = drive(loop, 25, Path(log_path))
    assert_every_tick_controls(recs, rows)
    return {"over": [r.tick for r in recs if r.over_budget],
            "actions": sorted({r.action for r in recs}),
            "end_minus_base_mb": recs[-1].rss_mb - base}


def test_a_real_allocation_over_the_budget_is_seen_and_the_loop_itself_does_not_grow(tmp_path):
    """The resident set crosses the budget exactly while the 256 MB are held. Run in a
    fresh interpreter: in the suite's process, other tests' threads and garbage move the
    resident set by more than any margin (it flaked both ways in full runs)."""
    code = ("import json, sys; from tests.test_hardening_faults import real_allocation_scenario;"
            " print(json.dumps(real_allocation_scenario(sys.argv[1])))")
    out = subprocess.run([sys.executable, "-c", code, str(tmp_path / "log.jsonl")],
                         capture_output=True, text=True, timeout=300,
                         cwd=Path(__file__).resolve().parents[1])
    assert out.returncode == 0, out.stderr[-2000:]
    r = json.loads(out.stdout.strip().splitlines()[-1])
    assert r["over"] == [15, 16, 17]
    assert r["actions"] == ["plan"]
    assert r["end_minus_base_mb"] < 2.0                # back down; the loop kept nothing


# --- row 5 in the suite: a short soak through onnxruntime --------------------------------

SOAK_TICKS, SOAK_WARMUP = 1500, 300


def test_short_soak_through_onnxruntime_holds_memory_and_raises_nothing(bundle):
    """1,500 ticks of the tiny bundle through BundleStages with reasoning every 5 ticks, on
    a FakeClock (no sleeping; each answer completes in its tick). After 300 warm-up
    ticks the resident set must not grow by more than 1 MB; no tick may raise."""
    # numpy advises the kernel to back arrays of 4 MB and more (the summary's rings among
    # them) with 2 MB huge pages, so touching a little more of one can add 2 MB to the
    # resident set at once: a step at a random tick, no leak. Measured (6000 ticks, before
    # and after the Loop was split): +2.1 MB between ticks 300 and 1500 in some runs,
    # +0.1 MB with the advice off. Off here, so the test sees what the loop retains.
    hugepages = _set_madvise_hugepage(False)
    try:
        _soak(bundle)
    finally:
        _set_madvise_hugepage(hugepages)


def _soak(soak_bundle):
    from runtime.bundle import load_bundle
    from runtime.loop import LoopOptions, build_loop
    from runtime.stages import BundleStages
    from tests.test_bundle_loader import byte_tokenizer
    bundle = load_bundle(soak_bundle)
    prof = profile(reasoning_every_ticks=5)
    prof = dataclasses.replace(prof, runtime=dataclasses.replace(prof.runtime, intra_op_threads=1))
    clock = FakeClock(10.0)
    loop = build_loop(bundle, prof, BundleStages(bundle, prof), frames(SOAK_TICKS), byte_tokenizer(),
                      LoopOptions(clock=clock, sleep=clock.sleep, preprocess=cheap_preprocess))
    loop.start(check_memory=False)
    raised, rss = 0, []
    for _ in range(SOAK_TICKS):
        try:
            rec = loop.tick()
        except Exception:                               # must never happen
            raised += 1
            continue
        rss.append(rec.rss_mb)
    s = loop.summary
    assert raised == 0 and s.ticks == SOAK_TICKS and s.planned == SOAK_TICKS
    assert s.stage_faults == s.reason_faults == s.bad_frames == 0
    assert s.answers >= SOAK_TICKS // 5 - 1 and s.tokens > 0
    growth = max(rss[SOAK_WARMUP:]) - rss[SOAK_WARMUP]
    assert growth <= 1.0, f"resident set grew {growth:.2f} MB after warm-up"


def test_the_heap_freed_by_loading_goes_back_to_the_os():
    """runtime.memory.release_free_heap (Loop.start calls it after the warm-up): on glibc,
    small chunks freed in bulk stop being resident; elsewhere it says it did nothing."""
    import platform
    from runtime.memory import release_free_heap, rss_mb
    if platform.libc_ver()[0] != "glibc":
        assert release_free_heap() is False                  # no glibc: a no-op, no error
        return
    release_free_heap()
    base = rss_mb()
    junk = [bytes(4000) for _ in range(60_000)]              # ~230 MB of malloc chunks
    keep = junk[::64]                                        # pinned: the heap cannot shrink
    del junk
    held = rss_mb() - base                                   # glibc keeps the freed ones
    assert release_free_heap() is True
    assert rss_mb() - base < 0.25 * held, (held, rss_mb() - base)   # most handed back
    del keep
