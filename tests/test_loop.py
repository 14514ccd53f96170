"""The loop with numpy fake stages: the KV strategy against full recomputation, the
reasoning decoder against recomputation, fault handling, memory refusal, and `run`.

`frames` and `cheap_preprocess` are shared helpers (test_scheduler uses them): frames
share their camera arrays and carry a small LiDAR sweep, and cheap_preprocess builds
encoder inputs of the real shapes in microseconds while consuming the generator as the
real preprocess does (one permutation per frame).
"""
from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from cli.main import main
from edge.config import TINY, HistoryConfig, with_overrides
from edge.control import SAFE_STOP
from edge.history import History
from edge.sensors import CAMERA_SHAPES, Frame
from runtime.kvcache import KVCache
from runtime.driver import Planner, Reasoner
from runtime.loop import Loop, LoopOptions
from runtime.testing import FakeClock
from runtime.testing import Fault, FakeStages, FaultyStages

CFG = with_overrides(TINY, backbone=dataclasses.replace(TINY.backbone, vocab_size=300))
_CAMS = {name: np.full(shape, 40 + 30 * i, np.uint8) for i, (name, shape) in enumerate(CAMERA_SHAPES.items())}


def frame(i: int, instruction: str = "Turn left at the next intersection.", notice=None,
          **over) -> Frame:
    rng = np.random.default_rng(1000 + i)
    f = Frame(**_CAMS, lidar=(rng.standard_normal((48, 4)) * 10).astype(np.float32),
              speed=5.0 + np.sin(i / 5.0), instruction=instruction, notice=notice,
              timestamp=0.1 * i)
    return dataclasses.replace(f, **over) if over else f


def frames(n: int, start: int = 0, **kw):
    return (frame(i, **kw) for i in range(start, start + n))


VIEWS = (("front", "front", 224), ("left", "left", 128), ("right", "right", 128),
         ("rear", "rear", 128), ("focus", "front", 128))


def cheap_preprocess(fr: Frame, rng) -> dict:
    """A fast stand-in for edge.sensors.Preprocessor with the same contract: outputs in
    buffers allocated once (valid until the next call), so a soak measures the loop's
    memory, not fresh per-tick arrays (~1.5 MB a tick) churning the allocator."""
    buf = cheap_preprocess.buffers
    if not buf:
        buf.update({v: np.zeros((1, 3, s, s), np.float32) for v, _, s in VIEWS},
                   lidar=np.zeros((1, 40000, 4), np.float32),
                   lidar_cells=np.full((1, 40000), -1, np.int64), speed=np.zeros((1, 1), np.float32))
    pts = fr.lidar[rng.permutation(len(fr.lidar))][:, :4]
    buf["lidar"].fill(0.0)
    buf["lidar"][0, :len(pts)] = pts
    for v, cam, _ in VIEWS:
        buf[v].fill(getattr(fr, cam)[0, 0, 0] / 255.0)
    buf["lidar_cells"].fill(-1)
    buf["lidar_cells"][0, :len(pts)] = np.arange(len(pts)) % 100        # cheap: any valid cell
    buf["speed"][0, 0] = fr.speed
    return dict(buf)


cheap_preprocess.buffers = {}


def profile(**loop):
    from runtime.profiles import load_profile
    p = load_profile("cpu-2core")
    base = dict(tick_hz=10.0, planning_deadline_ms_p99=50.0, reasoning_every_ticks=10)
    return dataclasses.replace(p, loop=dataclasses.replace(p.loop, **{**base, **loop}))


def fixed_rss() -> float:
    """A resident set (MB) well under every budget: the pytest process itself can pass the
    cpu-2core budget after the torch tests, and that must not switch reasoning off here."""
    return 100.0


def make_loop(source, **kw):
    """The real Loop, started, over FakeStages with tick costs on a FakeClock."""
    from tests.hardening_helpers import hloop        # (that module imports this one)
    return hloop(source, **kw)


# --- exactness of the KV strategy (fake stages, full recomputation as the oracle) ---------

class EndAt:
    """Wraps plan(): P(end) = 0.9 on the given call numbers (both paths call it once a tick)."""

    def __init__(self, stages, calls):
        self.s, self.calls, self.n = stages, set(calls), 0

    def __getattr__(self, name):
        return getattr(self.s, name)

    def plan(self, hidden):
        wp, p = self.s.plan(hidden)
        self.n += 1
        return wp, (0.9 if self.n in self.calls else p)


def recompute(stages, frames_, hcfg: HistoryConfig, seed: int = 0):
    """The reference agent's loop (edge.model.dsdrive.ReferenceAgent.step) with numpy
    stages: the whole sequence through the backbone from an empty cache, every step."""
    tok, emb, cfg = stages.tokenizer, stages.embeddings, stages.cfg
    hist, rng, tokens, out = History(hcfg), np.random.default_rng(seed), {}, []
    instr: list[int] = []
    for fr in frames_:
        notice = tok.encode(fr.notice) if fr.notice else None
        index, _ = hist.start_frame(fr.instruction, notice)
        if index == 0:
            tokens.clear()
            instr = tok.encode(fr.instruction)[:hcfg.max_instruction_tokens]
        ids = np.zeros((1, 64), np.int64)
        mask = np.zeros((1, 64), np.int64)
        ids[0, :len(instr)], mask[0, :len(instr)] = instr, 1
        inputs = cheap_preprocess(fr, rng)
        inputs.update(instruction_ids=ids, instruction_mask=mask)
        tokens[index] = np.array(stages.encode(inputs))
        parts, rows, length = [emb[instr]], {}, len(instr)
        for f in hist.kept():
            parts.append(tokens[f])
            rows[f] = slice(length, length + 4)
            length += 4
            if hist.notice_of(f):
                parts.append(emb[hist.notice_of(f)])
                length += len(hist.notice_of(f))
        seq = np.concatenate(parts).astype(np.float32)
        hidden, _, _ = stages.backbone(seq, 0, KVCache(stages.bb_shape))
        wp, p_end = stages.plan(hidden[rows[index].stop - 1])
        context = np.concatenate([hidden[rows[f]] for f in hist.kept()[-cfg.reasoning.context_frames:]])
        out.append((np.array(wp), p_end, context))
        hist.finish_frame(p_end)
    return out


def drive(n=72):
    """Instruction change at 30, notices on a strided (8) and a transient (13) frame and a
    long one, P(end) reset after 45, a 20-frame history limit."""
    out = []
    for i in range(n):
        instruction = "Turn left at the next intersection." if i < 30 else "Go straight."
        notice = {8: "Watch the pedestrian.", 13: "Red light ahead.",
                  36: "x" * 80}.get(i)
        out.append(frame(i, instruction=instruction, notice=notice))
    return out


def test_kv_strategy_matches_full_recomputation():
    hcfg = dataclasses.replace(CFG.history, max_frames=20)
    fs = drive()
    ref = recompute(EndAt(FakeStages(CFG), {46}), fs, hcfg)
    planner = Planner(EndAt(FakeStages(CFG), {46}), CFG, FakeStages(CFG).tokenizer,
                      FakeStages(CFG).embeddings, history=hcfg, preprocess=cheap_preprocess)
    ctx = np.zeros((17, CFG.backbone.dim), np.float32)
    resets = []
    for i, (fr, (wp, p_end, context)) in enumerate(zip(fs, ref)):
        res = planner.plan_tick(fr)
        resets.append(res.reset)
        np.testing.assert_allclose(res.waypoints, wp, atol=1e-5, err_msg=f"tick {i}")
        assert res.p_end == pytest.approx(p_end, abs=1e-6)
        c = planner.context_rows(ctx)
        np.testing.assert_allclose(ctx[:c], context, atol=1e-5, err_msg=f"context, tick {i}")
    assert {"instruction changed", "history over max frames", "P(end) over threshold"} <= set(resets)
    assert planner.cache.length <= planner.cache.slots


def test_transient_frame_is_dropped_and_strided_frames_stay():
    st = FakeStages(CFG)
    planner = Planner(st, CFG, st.tokenizer, st.embeddings, preprocess=cheap_preprocess)
    n_instr = len(st.tokenizer.encode(frame(0).instruction))
    lengths = []
    for fr in frames(9):
        res = planner.plan_tick(fr)
        lengths.append((planner.cache.length, res.attended))
    # frames 0, 4, 8 are kept (4 tokens each); 1-3, 5-7 are computed after the prefix
    assert [l for l, _ in lengths] == [n_instr + 4 * (1 + i // 4) for i in range(9)]
    assert lengths[5][1] == n_instr + 12 and lengths[4][1] == n_instr + 8


def test_same_instruction_after_a_reset_reuses_its_cached_prefix():
    st = EndAt(FakeStages(CFG), {4})             # the 4th plan call: frame 3
    planner = Planner(st, CFG, st.tokenizer, st.embeddings, preprocess=cheap_preprocess)
    for fr in frames(3):
        planner.plan_tick(fr)
    calls = st.s.calls["backbone"]
    planner.plan_tick(frame(3))                      # P(end) 0.9: the next frame starts fresh
    res = planner.plan_tick(frame(4))
    assert res.reset == "P(end) over threshold" and res.frame_index == 0
    assert st.s.calls["backbone"] == calls + 2       # two frames, no instruction prefill


def reference_answer(st: FakeStages, context: np.ndarray) -> list[int]:
    """Greedy + repeat penalty by recomputing [context; BOS; answer] from scratch each token."""
    r, tok = st.cfg.reasoning, st.tokenizer
    out: list[int] = []
    while len(out) < r.max_new_tokens:
        seq = np.concatenate([context, st.embeddings[[tok.bos_id] + out]]).astype(np.float32)
        hidden, _, _ = st._attend(st.rs, seq, 0, KVCache(st.rs_shape))
        logits = hidden[-1] @ st.embeddings.T * 4.0
        for t in set(out):
            logits[t] = logits[t] / r.repeat_penalty if logits[t] > 0 else logits[t] * r.repeat_penalty
        t = int(np.argmax(logits))
        if t == tok.eos_id:
            break
        out.append(t)
    return out


def test_reasoner_matches_recomputed_greedy_decoding():
    st = FakeStages(CFG)
    planner = Planner(st, CFG, st.tokenizer, st.embeddings, preprocess=cheap_preprocess)
    for fr in frames(6):
        planner.plan_tick(fr)
    r = Reasoner(st, CFG, st.tokenizer, st.embeddings)
    r.start(planner, tick=5, why="test")
    steps = 1
    while not r.step():
        steps += 1
    ctx = np.zeros((17, CFG.backbone.dim), np.float32)
    c = planner.context_rows(ctx)
    want = reference_answer(st, ctx[:c])
    assert r.answer_ids() == want and len(want) > 3
    assert steps == len(want) + (len(want) < CFG.reasoning.max_new_tokens)


# --- the loop: every tick publishes a control; faults -------------------------------------

def test_every_tick_plans_controls_and_reasons():
    published = []
    loop = make_loop(frames(40), actuator=published.append)
    recs = [loop.tick() for _ in range(40)]
    assert len(published) == 40 and all(r.action == "plan" and not r.missed for r in recs)
    answers = [e for r in recs for e in r.events if e.kind == "answer"]
    assert answers and answers[0].detail == "first tick"
    assert all(r.planning_ms > 0 and "encode" in r.stage_ms for r in recs)
    assert loop.tick() is None                        # the source has ended
    s = loop.summary.to_dict()
    assert s["ticks"] == 40 and s["deadline_misses"] == 0 and s["answers"] == len(answers)
    json.dumps([r.to_dict() for r in recs])            # --log lines serialise


# The --log line of a record with every field set, as the hand-written to_dict wrote it
# before it was generated from the fields (`run --log` readers rely on it byte for byte),
# plus `speed`, added at the end (issue 13: the demo shows the ego speed by the controls).
LOG_LINE = (
    '{"tick": 7, "t_sched": 12.5, "t_start": 12.5031, "late_ms": 3.1, "planning_ms": 41.25, '
    '"latency_ms": 44.35, "deadline_ms": 50.0, "deadline_kept": false, "action": "hold", '
    '"fault": "bad frame: speed is not finite", "warning": "instruction truncated", '
    '"controls": {"steer": -0.125, "throttle": 0.5, "brake": 0.0}, "waypoints": [[0.1, 1.2346], '
    '[0.2, 2.5], [0.3, 3.75], [0.4, 5.0], [0.5, 6.3333]], "p_end": 0.625, "frame_index": 3, '
    '"reset": "instruction changed", "attended": 76, "stage_ms": {"preprocess": 3.25, '
    '"encode": 20.0}, "reason_steps": 2, "reason_ms": 8.5, "reason_tokens": 5, '
    '"reason_note": "decode fits: 4.8 ms of 50.0 ms", "events": [{"kind": "start", "tick": 7, '
    '"detail": "first tick", "text": null, "tokens": 0, "waypoints": null, "ticks": 0, '
    '"compute_ms": 0.0}, {"kind": "answer", "tick": 7, "detail": "first tick", "text": '
    '"Slow down.", "tokens": 4, "waypoints": [[0.0, 1.0], [0.0, 1.0], [0.0, 1.0], [0.0, 1.0], '
    '[0.0, 1.0]], "ticks": 3, "compute_ms": 12.25}], "rss_mb": 123.46, "over_budget": true, '
    '"skipped_slots": 2, "speed": 7.25}')


def test_a_log_line_is_byte_identical_to_the_hand_written_one():
    from edge.contract import ReasonEventKind, Span, TickAction
    from edge.control import Controls
    from runtime.records import ReasonEvent, TickRecord
    wp = np.array([[0.1, 1.23456789], [0.2, 2.5], [0.3, 3.75], [0.4, 5.0], [0.5, 6.33333]],
                  np.float32)
    rec = TickRecord(
        tick=7, t_sched=12.5, t_start=12.5031, late_ms=3.1, planning_ms=41.25, latency_ms=44.35,
        deadline_ms=50.0, missed=True, action=TickAction.HOLD,
        fault="bad frame: speed is not finite", warning="instruction truncated",
        controls=Controls(steer=-0.125, throttle=0.5, brake=0.0), waypoints=wp,
        p_end=np.float32(0.625), frame_index=3, reset="instruction changed", attended=76,
        stage_ms={"preprocess": 3.25, "encode": 20.0}, spans=[(Span.ENCODE, 12.51, 12.53)],
        reason_steps=2, reason_ms=8.5, reason_tokens=5,
        reason_note="decode fits: 4.8 ms of 50.0 ms",
        events=[ReasonEvent(ReasonEventKind.START, 7, "first tick"),
                ReasonEvent(ReasonEventKind.ANSWER, 7, "first tick", text="Slow down.", tokens=4,
                            waypoints=[[0.0, 1.0]] * 5, ticks=3, compute_ms=12.25)],
        rss_mb=123.456789, over_budget=True, skipped_slots=2, speed=7.25)
    assert json.dumps(rec.to_dict(), default=float) == LOG_LINE     # as runtime.console.JsonLog
    fresh = TickRecord(tick=0, t_sched=0.0, t_start=0.0)
    row = fresh.to_dict()
    assert row["controls"] is None and row["waypoints"] is None and row["events"] == []
    assert row["deadline_kept"] is True and "spans" not in row and "missed" not in row


def test_bad_frame_streak_brings_safe_stop_until_good_frames_return():
    seq = list(frames(3)) + [frame(3, speed=float("nan"))] * 5 + list(frames(3, start=4))
    loop = make_loop(iter(seq))
    actions = [loop.tick().action for _ in range(len(seq))]
    assert actions == ["plan"] * 3 + ["hold", "hold", "safe_stop", "safe_stop", "safe_stop"] + ["plan"] * 3
    assert loop.summary.safe_stops == 3


def test_a_source_that_raises_is_a_bad_frame():
    def source():
        yield from frames(2)
        raise OSError("camera link down")

    loop = make_loop(source())
    recs = [loop.tick() for _ in range(3)]
    assert recs[2].action == "hold" and "source: OSError: camera link down" in recs[2].fault


@pytest.mark.parametrize("method", ["encode", "backbone", "plan"])
def test_a_stage_that_raises_once_stops_that_tick_and_recovers(method):
    clock = FakeClock(10.0)
    st = FaultyStages(FakeStages(CFG, cost_s={"encode": 0.02}, advance=clock.advance),
                      sleep=clock.sleep)
    loop = make_loop(frames(10), stages=st, clock=clock)
    recs = [loop.tick() for _ in range(4)]
    st.arm(Fault(method, "raise"))
    bad = loop.tick()
    assert bad.action == "safe_stop" and bad.controls == SAFE_STOP
    assert f"InjectedFault: injected fault in {method}" in bad.fault
    nxt = loop.tick()
    assert nxt.action == "plan" and nxt.frame_index == 0      # a fresh history
    assert nxt.reset == "restart after a stage fault"
    assert loop.summary.stage_faults == 1 and all(r.action == "plan" for r in recs)


def test_a_stage_that_always_raises_keeps_the_car_stopped_then_recovers():
    clock = FakeClock(10.0)
    st = FaultyStages(FakeStages(CFG), sleep=clock.sleep)
    loop = make_loop(frames(12), stages=st, clock=clock)
    loop.tick()
    st.arm(Fault("backbone", "raise", times=None))
    stopped = [loop.tick() for _ in range(5)]
    assert all(r.action == "safe_stop" and r.controls == SAFE_STOP for r in stopped)
    st.clear()
    assert loop.tick().action == "plan"


def test_non_finite_plan_is_a_safe_stop():
    st = FaultyStages(FakeStages(CFG))
    loop = make_loop(frames(4), stages=st)
    loop.tick()
    st.arm(Fault("plan", "nan"))
    rec = loop.tick()
    assert rec.action == "safe_stop" and "non-finite" in rec.fault


def test_a_reasoning_fault_aborts_the_answer_not_the_plan():
    clock = FakeClock(10.0)
    st = FaultyStages(FakeStages(CFG, cost_s={"encode": 0.02, "reason_step": 0.004},
                                 advance=clock.advance), sleep=clock.sleep)
    loop = make_loop(frames(3), stages=st, clock=clock)
    st.arm(Fault("reason_step", "raise", after=3))
    rec = loop.tick()
    assert rec.action == "plan"
    assert [e.kind for e in rec.events] == ["start", "fault"]
    assert loop.summary.reason_faults == 1 and loop.tick().action == "plan"


def test_a_slow_stage_is_a_miss_and_the_loop_catches_up():
    clock = FakeClock(10.0)
    st = FaultyStages(FakeStages(CFG, cost_s={"encode": 0.02}, advance=clock.advance),
                      sleep=clock.sleep)
    loop = make_loop(frames(8), stages=st, clock=clock)
    loop.tick()
    st.arm(Fault("backbone", "sleep", seconds=0.3))          # three tick periods, once
    slow = loop.tick()
    assert slow.missed and slow.action == "plan" and slow.reason_steps == 0
    later = [loop.tick() for _ in range(3)]
    assert later[0].t_start - later[0].t_sched < 0.1
    assert not later[-1].missed and later[-1].late_ms == 0.0


def test_over_budget_start_is_refused_with_need_and_budget():
    from runtime.memory import MemoryBudgetError
    st = FakeStages(CFG)
    loop = Loop(st, frames(2), profile(memory_budget_mb=1.0), cfg=CFG, tokenizer=st.tokenizer,
                embeddings=st.embeddings, weight_bytes=3 << 20,
                options=LoopOptions(preprocess=cheap_preprocess))
    with pytest.raises(MemoryBudgetError) as e:
        loop.start()
    msg = str(e.value)
    assert "\n" not in msg and "over the profile's budget of 1 MB" in msg
    assert "need ~3 MB: weights 3" in msg


def test_instruction_change_restarts_reasoning():
    seq = list(frames(4)) + list(frames(4, start=4, instruction="Go straight."))
    clock = FakeClock(10.0)
    st = FakeStages(CFG, cost_s={"encode": 0.09, "reason_step": 0.004}, advance=clock.advance)
    loop = make_loop(iter(seq), stages=st, clock=clock,
                     prof=profile(planning_deadline_ms_p99=100.0))
    recs = [loop.tick() for _ in range(8)]
    starts = [(r.tick, e.detail) for r in recs for e in r.events if e.kind == "start"]
    assert starts[0] == (0, "first tick") and (4, "instruction changed") in starts


# --- the CLI ------------------------------------------------------------------------------

def fast_profile(tmp_path, **loop) -> str:
    from importlib import resources
    text = resources.files("profiles").joinpath("cpu-2core.toml").read_text()
    values = {"tick_hz": "10.0", "planning_deadline_ms_p99": "100.0", **loop}
    lines = [next((f"{k} = {v}" for k, v in values.items() if ln.startswith(f"{k} ")), ln)
             for ln in text.splitlines()]
    path = tmp_path / "fast.toml"
    path.write_text("\n".join(lines) + "\n")
    return str(path)


def test_run_cli_logs_every_tick(bundle, tmp_path, capsys):
    log = tmp_path / "ticks.jsonl"
    rc = main(["run", "--profile", fast_profile(tmp_path), "--bundle", str(bundle),
               "--ticks", "4", "--log", str(log)])
    out = capsys.readouterr().out
    assert rc == 0, out
    rows = [json.loads(line) for line in log.read_text().splitlines()]
    assert [r["tick"] for r in rows] == [0, 1, 2, 3]
    assert all(set(r["controls"]) == {"steer", "throttle", "brake"} for r in rows)
    assert "golden check ok" in out and "ticks 4 (" in out
    assert "planning ms (slot to control): p50" in out and "peak" in out


def test_run_cli_missing_default_bundle_says_how_to_build_it(capsys):
    assert main(["run", "--profile", "cpu-2core", "--ticks", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "dsdrive-edge quantize" in err


def test_run_cli_refuses_a_budget_too_small(bundle, tmp_path, capsys):
    rc = main(["run", "--profile", fast_profile(tmp_path, memory_budget_mb="20"),
               "--bundle", str(bundle), "--ticks", "1", "--quiet"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and err.count("\n") == 0 and "budget of 20 MB" in err


def test_run_cli_bad_profile_and_bad_bundle(tmp_path, capsys):
    assert main(["run", "--profile", "no-such-device", "--ticks", "1"]) == 2
    (tmp_path / "b").mkdir()
    assert main(["run", "--profile", "cpu-2core", "--bundle", str(tmp_path / "b")]) == 2
    err = capsys.readouterr().err
    assert "manifest.json: missing" in err and "Traceback" not in err


def test_run_cli_on_another_host_says_its_times_are_this_hosts(bundle, capsys):
    assert main(["run", "--profile", "orin", "--bundle", str(bundle), "--ticks", "2"]) == 0
    out = capsys.readouterr().out
    assert "providers not available here" in out and "CPUExecutionProvider" in out
    assert "Every time below is this host's" in out and "(times measured on this host" in out


def test_status_line_in_place_on_a_tty_periodic_otherwise():
    import io

    from runtime.console import StatusLine
    recs = []
    loop = make_loop(frames(12))
    loop.add_observer(recs.append)
    loop.run(ticks=12)
    plain = io.StringIO()
    status = StatusLine(plain, tick_hz=5.0, max_tokens=16)
    for r in recs:
        status(r)
    lines = plain.getvalue().splitlines()
    assert [ln.split()[1] for ln in lines if ln.startswith("tick ")] == ["0", "5", "10"]
    assert any(ln.startswith("answer (tick 0") for ln in lines)

    class Tty(io.StringIO):
        def isatty(self):
            return True

    tty = Tty()
    status = StatusLine(tty, tick_hz=5.0, max_tokens=16)
    for r in recs:
        status(r)
    status.end()
    assert tty.getvalue().count("\r") >= 12 and "steer" in tty.getvalue()


def test_history_keeps_its_seconds_at_another_tick_rate():
    """MODEL_SPEC 5 at 10 Hz: a strided frame every 0.4 s, 40 s of history; at 5 Hz that is
    every 2nd frame and 200 frames, and the cache holds the same number of frames."""
    from edge.config import SMOL
    from runtime.loop import history_at
    h = SMOL.history
    assert history_at(h, 10.0) == h
    five = history_at(h, 5.0)
    assert (five.stride, five.max_frames) == (2, 200)
    assert five.max_frames_in_sequence == h.max_frames_in_sequence
    slow = history_at(h, 0.5)
    assert slow.stride == 1 and slow.max_frames_in_sequence <= h.max_frames_in_sequence


def test_the_loops_parts_return_frozen_results():
    """Issue "a house a newcomer can live in": each part of the loop gives back a frozen
    result (intake -> FrameResult, planner -> PlanResult, actuation -> Published,
    reasoning slot -> SlotResult) and takes no TickRecord; the loop composes the frozen
    TickRecord, and the summary folds the records."""
    import dataclasses
    import inspect
    import typing
    from runtime.actuation import Actuation
    from runtime.driver import Planner, PlanResult
    from runtime.intake import FrameIntake
    from runtime.reasoning_slot import ReasoningSlot
    from runtime.records import FrameResult, Published, ReasonEvent, SlotResult, TickRecord
    for cls in (FrameResult, PlanResult, Published, SlotResult, TickRecord, ReasonEvent):
        assert dataclasses.is_dataclass(cls) and cls.__dataclass_params__.frozen, cls
    rec = TickRecord(tick=0, t_sched=0.0, t_start=0.0)
    with pytest.raises(dataclasses.FrozenInstanceError):
        rec.fault = "x"
    for method, result in ((FrameIntake.take, FrameResult), (Planner.plan_tick, PlanResult),
                           (Actuation.publish, Published), (ReasoningSlot.run, SlotResult)):
        hints = typing.get_type_hints(method)
        assert hints["return"] is result, method
        assert "rec" not in inspect.signature(method).parameters, method
