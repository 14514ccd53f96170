"""Reasoning scheduling with a fake clock: a step that is predicted not to fit never starts,
and planning starts on time even when an answer is mid-way."""
import dataclasses
import math

import pytest

from edge.config import TINY, with_overrides
from runtime.loop import Loop, LoopOptions
from runtime.testing import FakeClock
from runtime.scheduler import (FRAME_WAIT_MIN, PLAN, CostModel, ReasonState, decide,
                               frame_wait_until, plan_costs)
from runtime.testing import FakeStages

DECODING = ReasonState("decode", tokens=10, max_tokens=128)


def model(step_s: float, **kw) -> CostModel:
    c = CostModel(**kw)
    for _ in range(5):
        c.observe("prefill", 2 * step_s)
        c.observe("decode", step_s)
    return c


def test_a_step_runs_only_when_its_predicted_end_is_before_the_next_tick():
    c = model(0.010, rel_margin=0.2, margin_s=0.002)          # decode predicted 14 ms
    assert c.predict("decode") == pytest.approx(0.014)
    assert decide(1.000, 1.0141, c, DECODING).run
    assert decide(1.000, 1.014, c, DECODING).run              # ends exactly on time
    d = decide(1.000, 1.0139, c, DECODING)
    assert not d.run and d.step == "decode" and "needs 14.0 ms" in d.reason
    assert not decide(1.100, 1.050, c, DECODING).run          # already late


def test_prefill_and_decode_are_predicted_separately():
    c = model(0.010, rel_margin=0.0, margin_s=0.0)
    assert decide(0.0, 0.015, c, DECODING).run
    assert not decide(0.0, 0.015, c, ReasonState("prefill", 0, 128)).run      # 20 ms


def test_one_slow_step_keeps_predictions_high_until_it_leaves_the_window():
    c = CostModel(window=20, rel_margin=0.0, margin_s=0.0)
    for i in range(20):
        c.observe("decode", 0.050 if i == 7 else 0.010)
    assert c.predict("decode") == pytest.approx(0.050)
    for _ in range(20):
        c.observe("decode", 0.010)
    assert c.predict("decode") == pytest.approx(0.010)
    q = CostModel(window=20, quantile=0.5, rel_margin=0.0, margin_s=0.0)
    for i in range(20):
        q.observe("decode", 0.050 if i == 7 else 0.010)
    assert q.predict("decode") == pytest.approx(0.010)


def test_nothing_runs_unmeasured_idle_or_complete():
    assert decide(0.0, 1.0, CostModel(), DECODING).reason == "decode cost not measured yet"
    assert CostModel().predict("decode") == math.inf
    c = model(0.001)
    assert not decide(0.0, 1.0, c, ReasonState()).run
    assert not decide(0.0, 1.0, c, ReasonState("decode", 128, 128)).run


def test_the_warm_up_plan_cost_predicts_until_the_first_tick_replaces_it():
    c = plan_costs()
    assert c.predict(PLAN) == math.inf
    c.seed(PLAN, 0.300)                                   # warm-up at the largest shapes
    c.seed(PLAN, 0.200)                                   # its second pass
    assert c.predict(PLAN) == pytest.approx(0.200 * 1.2 + 0.002)
    c.observe(PLAN, 0.030)                                # the first tick's plan
    assert c.predict(PLAN) == pytest.approx(0.030 * 1.2 + 0.002)
    for _ in range(40):                                   # a window of 32 recent plans
        c.observe(PLAN, 0.010 if _ else 0.050)
    assert c.predict(PLAN) == pytest.approx(0.010 * 1.2 + 0.002)


def test_a_frame_is_waited_for_until_planning_must_start_or_a_tenth_of_the_period():
    # slot 10.0 s, deadline 50 ms, plans 20 ms: wait until 10.030 s
    assert frame_wait_until(10.0, 10.0, 0.050, 0.1, 0.020) == pytest.approx(10.030)
    # started 40 ms late: planning cannot meet the deadline; still wait a tenth of 100 ms
    assert frame_wait_until(10.0, 10.040, 0.050, 0.1, 0.020) == \
        pytest.approx(10.040 + FRAME_WAIT_MIN * 0.1)


# --- the scheduler inside the loop, fake clock -------------------------------------------

CFG = with_overrides(TINY, backbone=dataclasses.replace(TINY.backbone, vocab_size=300),
                     reasoning=dataclasses.replace(TINY.reasoning, max_new_tokens=64))


def make_loop(cost_s, tick_hz=10.0, deadline_ms=50.0, every=5):
    from runtime.profiles import load_profile
    from tests.test_loop import cheap_preprocess, fixed_rss, frames
    prof = load_profile("cpu-2core")
    prof = dataclasses.replace(prof, loop=dataclasses.replace(
        prof.loop, tick_hz=tick_hz, planning_deadline_ms_p99=deadline_ms,
        reasoning_every_ticks=every, safety_margin=0.2))
    clock = FakeClock(100.0)
    st = FakeStages(CFG, cost_s=cost_s, advance=clock.advance, end_bias=-20.0)
    loop = Loop(st, frames(200), prof, cfg=CFG, tokenizer=st.tokenizer, embeddings=st.embeddings,
                options=LoopOptions(clock=clock, sleep=clock.sleep, preprocess=cheap_preprocess,
                                    rss=fixed_rss))
    loop.start(check_memory=False)
    return loop, clock


def test_planning_starts_on_time_while_an_answer_spans_ticks():
    # planning 30 ms of a 100 ms tick; a decode step 9 ms: an answer of 64 tokens needs
    # ~576 ms of steps, so it spans several ticks, preempted at every tick boundary.
    loop, clock = make_loop({"encode": 0.020, "backbone": 0.009, "plan": 0.001,
                             "reason_step": 0.009})
    records = [loop.tick() for _ in range(30)]
    assert all(r.t_start == pytest.approx(r.t_sched) for r in records)   # never late
    assert all(not r.missed for r in records)
    answers = [e for r in records for e in r.events if e.kind == "answer"]
    assert answers and all(e.ticks > 1 for e in answers)
    assert any(r.reason_steps > 0 and r.reason_tokens < 64 and not any(
        e.kind == "answer" for e in r.events) for r in records)            # mid-answer ticks
    for r in records:                                                       # steps fit the slack
        steps = [s for s in r.spans if s[0].startswith("reason")]
        assert all(b <= r.t_sched + 0.1 + 1e-9 for _, _, b in steps)


def test_a_step_that_cannot_fit_never_starts():
    # the decode step (80 ms) never fits in the 70 ms left after planning: no answer
    # progresses past its prefill, and no tick starts late.
    loop, clock = make_loop({"encode": 0.020, "backbone": 0.005, "plan": 0.001,
                             "reason_step": lambda t: 0.080 if t == 1 else 0.010})
    records = [loop.tick() for _ in range(10)]
    assert all(r.t_start == pytest.approx(r.t_sched) for r in records)
    assert all(r.reason_tokens <= 1 for r in records)
    assert any("decode needs" in r.reason_note for r in records)


def test_an_overrun_tick_skips_reasoning_and_counts_a_miss():
    from runtime.testing import Fault, FaultyStages
    loop, clock = make_loop({"encode": 0.020, "backbone": 0.005, "plan": 0.001,
                             "reason_step": 0.005})
    loop.tick()
    slow = FaultyStages(loop.stages, (Fault("encode", "sleep", seconds=0.300),), sleep=clock.sleep)
    loop.planner.stages = slow
    rec = loop.tick()
    assert rec.missed and rec.reason_steps == 0 and "deadline missed" in rec.reason_note
    assert rec.controls is not None and rec.action == "plan"
    assert rec.skipped_slots == 2            # 325 ms: the slots at +100 and +200 ms passed
    nxt = loop.tick()                        # starts at once, within one period of its slot
    assert 0 <= nxt.t_start - nxt.t_sched < 0.1
    assert loop.summary.misses >= 1
