"""Hardening matrix, row 1: bad sensor input (docs/hardening.md).

Each kind of bad frame goes through the real Loop in the middle of a drive. Expected: that
tick holds the last plan (SAFE_STOP when there is none valid), the one-line reason is in
the TickRecord and in the `--log` line, the loop goes on, and every tick publishes a
control. LiDAR NaN/inf, an empty sweep and more than 40000 points are legal input
(MODEL_SPEC section 2): those ticks plan, with the real preprocessing.
"""
from __future__ import annotations

import json
import re
import threading
import time

import numpy as np
import pytest

from edge.config import MAX_POINTS, VisionConfig
from edge.control import SAFE_STOP
from edge.sensors import EGO_HALF_SIZE, MAX_RAW_POINTS, MAX_TEXT_CHARS, preprocess, preprocess_lidar

VISION = VisionConfig()
from runtime.intake import RESET_TIMELINE
from runtime.testing import FakeStages
from tests.hardening_helpers import assert_every_tick_controls, drive, hloop
from tests.test_loop import CFG, frame, frames, profile

LONG_INSTRUCTION = ("Turn left at the next intersection, then keep to the right lane and stop "
                    "behind the red car at the light.")          # 105 tokens (FakeTokenizer: bytes)


def _bad(**over):
    return lambda i: frame(i, **over)


def _cam(name, kind):
    from edge.sensors import CAMERA_SHAPES
    h, w, c = CAMERA_SHAPES[name]
    value = {"shape": np.zeros((h, w + 1, c), np.uint8),
             "channels first": np.zeros((c, h, w), np.uint8),
             "dtype": np.zeros((h, w, c), np.float32),
             "NaN pixels": np.full((h, w, c), np.nan, np.float32),
             "missing": None}[kind]
    words = {"shape": f"{name} camera has shape", "channels first": f"{name} camera has shape",
             "dtype": f"{name} camera has dtype", "NaN pixels": f"{name} camera has dtype float32",
             "missing": f"{name} camera missing"}[kind]
    return _bad(**{name: value}), words


# row id -> (frame i -> the bad frame, words in the reason)
HELD = {
    "speed NaN": (_bad(speed=float("nan")), "speed is not finite (nan)"),
    "speed +inf": (_bad(speed=float("inf")), "speed is not finite (inf)"),
    "speed -inf": (_bad(speed=float("-inf")), "speed is not finite (-inf)"),
    "speed -5 m/s": (_bad(speed=-5.0), "speed -5.0 m/s outside [-1, 100] m/s"),
    "speed 1e9 m/s": (_bad(speed=1e9), "speed 1000000000.0 m/s outside"),
    "speed not a number": (_bad(speed="fast"), "speed must be a number"),
    **{f"{cam} camera {kind}": _cam(cam, kind) for cam in ("front", "left", "right", "rear")
       for kind in ("shape", "channels first", "dtype", "NaN pixels", "missing")},
    "lidar over MAX_RAW_POINTS": (
        _bad(lidar=np.zeros((MAX_RAW_POINTS + 1, 4), np.float32)),
        f"lidar has {MAX_RAW_POINTS + 1} points, more than {MAX_RAW_POINTS}"),
    "lidar 3 columns": (_bad(lidar=np.zeros((10, 3), np.float32)), "lidar has shape (10, 3)"),
    "lidar int dtype": (_bad(lidar=np.zeros((10, 4), np.int32)), "lidar has dtype int32"),
    "lidar missing": (_bad(lidar=None), "lidar must be a numpy array, got NoneType"),
    "timestamp repeated": (_bad(timestamp=0.4), "timestamp 0.4 s repeated"),
    "timestamp out of order": (_bad(timestamp=0.1), "timestamp 0.1 s out of order (previous 0.4 s)"),
    "timestamp NaN": (_bad(timestamp=float("nan")), "timestamp is not finite"),
    "instruction bytes, not UTF-8": (_bad(instruction=b"Turn left \xff\xfe"),
                                     "instruction must be a str, got bytes"),
    "instruction bytes only": (_bad(instruction=b"\xff\xfe"), "instruction must be a str"),
    "instruction with a lone surrogate": (_bad(instruction="Turn left \udcff here"),
                                          "instruction is not valid text (unpaired surrogate)"),
    "instruction with a control character": (_bad(instruction="Turn\x00left"),
                                             "instruction is not valid text (control character"),
    "instruction over MAX_TEXT_CHARS": (_bad(instruction="go " * 700),
                                        f"instruction has 2100 characters, more than {MAX_TEXT_CHARS}"),
    "instruction empty": (_bad(instruction="   "), "instruction is empty"),
    "instruction two spaces": (_bad(instruction="  "), "instruction is empty"),
    "notice with a lone surrogate": (_bad(notice="Stop \ud800"), "notice is not valid text"),
    "not a Frame": (lambda i: None, "expected a Frame, got NoneType"),
}


@pytest.mark.parametrize("row", list(HELD))
def test_bad_frame_holds_the_last_plan_and_logs_why(row, tmp_path):
    make_bad, words = HELD[row]
    seq = list(frames(5)) + [make_bad(5)] + list(frames(3, start=6))
    loop = hloop(iter(seq))
    recs, rows = drive(loop, len(seq), tmp_path / "log.jsonl")
    assert_every_tick_controls(recs, rows)
    bad = recs[5]
    assert bad.action == "hold" and bad.controls == recs[4].controls
    assert bad.fault.startswith("bad frame: ") and words in bad.fault, bad.fault
    assert "\n" not in bad.fault
    assert rows[5]["fault"] == bad.fault and rows[5]["controls"] == rows[4]["controls"]
    assert rows[5]["waypoints"] is None and bad.waypoints is None and not bad.missed
    assert [r.action for r in recs[6:]] == ["plan"] * 3
    assert recs[6].frame_index == 5                   # the bad frame never entered the history
    assert loop.summary.bad_frames == 1 and loop.summary.held == 1


FIRST_BAD = ["speed NaN", "front camera missing", "lidar over MAX_RAW_POINTS",
             "instruction bytes, not UTF-8", "not a Frame"]


@pytest.mark.parametrize("row", FIRST_BAD)
def test_bad_first_frame_is_a_safe_stop_then_plans(row, tmp_path):
    make_bad, words = HELD[row]
    loop = hloop(iter([make_bad(0)] + list(frames(2, start=1))))
    recs, rows = drive(loop, 3, tmp_path / "log.jsonl")
    assert_every_tick_controls(recs, rows)
    assert recs[0].action == "safe_stop" and recs[0].controls == SAFE_STOP
    assert words in rows[0]["fault"] and rows[0]["controls"]["brake"] == 1.0
    assert [r.action for r in recs[1:]] == ["plan", "plan"]


# --- legal LiDAR edge cases plan (real preprocessing) -------------------------------------

def _capturing():
    """The real edge.sensors.preprocess, keeping each frame's encoder inputs by timestamp."""
    seen = {}

    def pre(fr, rng):
        out = preprocess(fr, rng, VISION)
        seen[round(float(fr.timestamp), 3)] = out
        return out
    return pre, seen


def _plan_with(lidar, tmp_path):
    pre, seen = _capturing()
    seq = list(frames(2)) + [frame(2, lidar=lidar)] + list(frames(2, start=3))
    loop = hloop(iter(seq), preprocess=pre)
    recs, rows = drive(loop, len(seq), tmp_path / "log.jsonl")
    assert_every_tick_controls(recs, rows)
    assert [r.action for r in recs] == ["plan"] * 5 and recs[2].fault is None
    assert rows[2]["waypoints"] is not None
    return seen[0.2]


def test_lidar_nan_inf_points_are_zeroed_and_the_tick_plans(tmp_path):
    rng = np.random.default_rng(7)
    pts = (rng.standard_normal((200, 4)) * 10).astype(np.float32)
    pts[0] = [np.nan, 5, 1, 0.5]
    pts[1] = [np.inf, -7, 0, 0.25]
    pts[2] = [3, -np.inf, np.nan, np.inf]
    pts[3] = [20, 20, 1, np.nan]
    ins = _plan_with(pts, tmp_path)
    x, y = pts[:, 0], pts[:, 1]
    h = EGO_HALF_SIZE
    kept = ~((x > -h) & (x < h) & (y > -h) & (y < h))      # NaN compares False: kept
    n = preprocess_lidar(pts, np.random.default_rng(0))[1]
    assert n == int(kept.sum()) and n >= 196              # non-finite points kept, as zeros
    assert np.isfinite(ins["lidar"]).all()
    intensity = pts[kept, 3]
    np.testing.assert_allclose(ins["lidar"][0, :n, 3].sum(),
                               intensity[np.isfinite(intensity)].sum(), rtol=1e-5)


def test_empty_lidar_sweep_plans(tmp_path):
    ins = _plan_with(np.zeros((0, 4), np.float32), tmp_path)
    assert (ins["lidar_cells"] == -1).all() and not ins["lidar"].any()


def test_more_than_40000_points_are_cut_and_the_tick_plans(tmp_path):
    pts = (np.random.default_rng(3).uniform(5, 50, (45_000, 4))).astype(np.float32)
    ins = _plan_with(pts, tmp_path)
    assert ins["lidar"].shape == (1, MAX_POINTS, 4)
    assert (ins["lidar"][0] != 0).any(1).sum() == MAX_POINTS           # every row a real point


def test_max_raw_points_exactly_is_accepted(tmp_path):
    pts = np.full((MAX_RAW_POINTS, 4), 9.0, np.float32)
    ins = _plan_with(pts, tmp_path)
    assert (ins["lidar"][0] != 0).any(1).sum() == MAX_POINTS


def test_slightly_negative_speed_is_sensor_noise_and_plans(tmp_path):
    loop = hloop(iter(list(frames(2)) + [frame(2, speed=-0.5)] + list(frames(1, start=3))))
    recs, _ = drive(loop, 4, tmp_path / "log.jsonl")
    assert [r.action for r in recs] == ["plan"] * 4


# --- timestamps ---------------------------------------------------------------------------

def _actions(seq, tmp_path):
    loop = hloop(iter(seq))
    recs, rows = drive(loop, len(seq), tmp_path / "log.jsonl")
    assert_every_tick_controls(recs, rows)
    return loop, recs, rows


def test_a_timestamp_far_in_the_future_does_not_stop_the_car_for_good(tmp_path):
    """One frame stamped 1e9 s is otherwise valid and plans; the normal frames after it
    go back in time. Three in a row, forward among themselves: a new timeline."""
    seq = list(frames(3)) + [frame(3, timestamp=1e9)] + list(frames(6, start=4))
    loop, recs, rows = _actions(seq, tmp_path)
    assert [r.action for r in recs] == ["plan"] * 4 + ["hold", "hold"] + ["plan"] * 4
    assert "out of order" in recs[4].fault
    adopted = recs[6]
    assert adopted.reset == RESET_TIMELINE and adopted.frame_index == 0
    assert "adopted 0.600 s as the sensor's new timeline" in adopted.warning
    assert rows[6]["warning"] == adopted.warning and rows[6]["reset"] == RESET_TIMELINE
    assert [r.frame_index for r in recs[7:]] == [1, 2, 3]


def test_a_sensor_clock_restart_is_adopted_after_three_frames(tmp_path):
    seq = list(frames(5)) + [frame(i, timestamp=0.1 * (i - 5)) for i in range(5, 11)]
    _, recs, _ = _actions(seq, tmp_path)
    assert [r.action for r in recs] == ["plan"] * 5 + ["hold", "hold"] + ["plan"] * 4
    assert recs[7].reset == RESET_TIMELINE


def test_timestamps_going_back_at_random_are_never_adopted(tmp_path):
    seq = list(frames(5)) + [frame(5, timestamp=0.3), frame(6, timestamp=0.2),
                             frame(7, timestamp=0.1), frame(8, timestamp=0.05)] + \
        list(frames(2, start=9))
    loop, recs, _ = _actions(seq, tmp_path)
    assert [r.action for r in recs] == (["plan"] * 5 + ["hold", "hold", "safe_stop", "safe_stop"]
                                        + ["plan"] * 2)
    assert recs[9].frame_index == 5 and recs[9].reset is None     # same history goes on
    assert loop.summary.bad_frames == 4


# --- instructions -------------------------------------------------------------------------

def test_instruction_over_64_tokens_is_truncated_like_the_reference_and_logged(tmp_path):
    """Decision (docs/hardening.md): plan with the first 64 tokens, as the reference
    model does, and say so once in the log; holding would stop the car for as long as
    the instruction stands."""
    n_tokens = len(LONG_INSTRUCTION.encode())
    assert n_tokens > 64
    loop = hloop(iter(frames(8, instruction=LONG_INSTRUCTION)))
    recs, rows = drive(loop, 8, tmp_path / "log.jsonl")
    assert_every_tick_controls(recs, rows)
    assert all(r.action == "plan" and r.fault is None for r in recs)
    want = f"instruction truncated to its first 64 of {n_tokens} tokens"
    assert want in recs[0].warning and want in rows[0]["warning"]
    assert all(r.warning is None for r in recs[1:])          # once per instruction
    assert int(loop.planner.instruction_mask.sum()) == 64 and loop.summary.warnings == 1
    assert any(e.kind == "answer" for r in recs for e in r.events)   # reasoning goes on
    # exactly what the 64-token prefix plans (the reference's view of the instruction)
    ref = hloop(iter(frames(8, instruction=LONG_INSTRUCTION[:64])))
    ref_recs, _ = drive(ref, 8, tmp_path / "ref.jsonl")
    for a, b in zip(recs, ref_recs):
        np.testing.assert_array_equal(a.waypoints, b.waypoints)


# --- a sensor read that fails, a frame that arrives late ------------------------------------

class FlakySensor:
    """Frames in order; reading frame `at` raises `exc` once (a dropped camera packet) or
    blocks until `release` is set (a stalled camera link)."""

    def __init__(self, seq, at, exc: Exception | None = None,
                 release: threading.Event | None = None):
        self.seq, self.at, self.i = list(seq), at, 0
        self.exc, self.release = exc, release
        self.failed = False

    def __iter__(self):
        return self

    def __next__(self):
        if self.i >= len(self.seq):
            raise StopIteration
        if self.i == self.at and not self.failed:
            self.failed = True
            if self.exc is not None:
                raise self.exc
            self.release.wait(30)
        self.i += 1
        return self.seq[self.i - 1]


@pytest.mark.parametrize("feed", [False, True], ids=["in-loop read", "frame feed"])
def test_a_sensor_read_error_holds_and_the_loop_goes_on(feed, tmp_path):
    src = FlakySensor(frames(9), at=5, exc=OSError("camera link: CRC error"))
    kw = dict(stages=FakeStages(CFG), clock=time.perf_counter, frame_feed=True) if feed else {}
    loop = hloop(src, **kw)
    try:
        recs, rows = drive(loop, 20, tmp_path / "log.jsonl")
    finally:
        loop.close()
    assert_every_tick_controls(recs, rows)
    assert [r.action for r in recs] == ["plan"] * 5 + ["hold"] + ["plan"] * 4
    assert recs[5].fault == "source: OSError: camera link: CRC error"
    assert [r.frame_index for r in recs if r.action == "plan"] == list(range(9))   # none lost


# Real-time rows. What the loop decides is exact: it waits for a frame only until
# planning, at its recent worst, must start to meet the deadline, or a tenth of a period
# when it started too late for that (the wait is in the fault line). What the OS adds on top is not: on a loaded 2-core host a timed wait has
# woken 100-200 ms late. So the published control is held to the deadline plus three
# periods here; a tick that waited for the stalled frame (six periods) would fail it.
WAIT = re.compile(r"no frame within (\d+) ms of the tick")
PERIOD_MS = 100.0


def _on_time(rec) -> bool:
    from runtime.scheduler import FRAME_WAIT_MIN
    waited = int(WAIT.search(rec.fault).group(1))
    budget = max(rec.deadline_ms - rec.late_ms, FRAME_WAIT_MIN * PERIOD_MS)
    return waited <= budget + 1 and rec.latency_ms <= rec.deadline_ms + 3 * PERIOD_MS


def _stalled_run(release_after: int | None, n_frames: int, ticks: int, tmp_path):
    release = threading.Event()
    prof = profile(tick_hz=1e3 / PERIOD_MS, planning_deadline_ms_p99=90.0)
    src = FlakySensor(frames(n_frames), at=5, release=release)
    loop = hloop(src, stages=FakeStages(CFG), clock=time.perf_counter, prof=prof,
                 frame_feed=True)
    if release_after is not None:
        loop.add_observer(lambda rec: rec.tick == release_after and release.set())
    try:
        return loop, *drive(loop, ticks, tmp_path / "log.jsonl")
    finally:
        release.set()
        loop.close()


def test_a_late_frame_gives_a_held_plan_on_time_and_is_counted(tmp_path):
    """`run` reads frames on a thread (frame_feed). Frame 5's read stalls for six ticks:
    those ticks publish the held plan, then SAFE_STOP, on time instead of waiting; the
    frame, when it comes, is planned next, and no frame is lost."""
    loop, recs, rows = _stalled_run(10, 14, 30, tmp_path)
    assert_every_tick_controls(recs, rows)
    late = [i for i, r in enumerate(recs) if r.fault and r.fault.startswith("late frame")]
    assert late == [5, 6, 7, 8, 9, 10]
    assert [recs[i].action for i in late] == ["hold", "hold"] + ["safe_stop"] * 4
    assert all(_on_time(recs[i]) for i in late), [
        (round(recs[i].late_ms, 1), recs[i].fault[:40], round(recs[i].latency_ms, 1))
        for i in late if not _on_time(recs[i])]
    assert "late frame: no frame within" in rows[5]["fault"]
    planned = [r for r in recs if r.action == "plan"]
    assert [r.frame_index for r in planned] == list(range(14))
    assert loop.summary.late_frames == 6 == loop.summary.bad_frames


def test_a_sensor_that_hangs_for_good_gets_safe_stop_every_tick_on_time(tmp_path):
    loop, recs, rows = _stalled_run(None, 8, 10, tmp_path)
    assert_every_tick_controls(recs, rows)
    assert [r.action for r in recs] == ["plan"] * 5 + ["hold", "hold"] + ["safe_stop"] * 3
    assert all(r.controls == SAFE_STOP for r in recs[7:])
    assert all(_on_time(r) for r in recs[5:]), [round(r.latency_ms, 1) for r in recs]
    assert loop.summary.late_frames == 5


# --- end to end: `dsdrive-edge run` on a replay with bad frames ------------------------------

def test_run_cli_holds_on_bad_replay_frames_and_logs_why(bundle, tmp_path, capsys):
    from cli.main import main
    from world.replay import write_replay
    from tests.test_loop import fast_profile
    seq = list(frames(3)) + [frame(3, speed=float("nan"))] + list(frames(2, start=4)) + \
        [frame(6, instruction="Turn left \udcff")] + list(frames(2, start=7))
    bad_text = seq[6]
    seq[6] = frame(6)
    write_replay(seq, tmp_path / "drive")
    (tmp_path / "drive/measurements/0006.json").write_text(
        json.dumps({"speed": 5.0, "instruction": bad_text.instruction, "timestamp": 0.6}))
    log = tmp_path / "ticks.jsonl"
    rc = main(["run", "--profile", fast_profile(tmp_path), "--bundle", str(bundle),
               "--source", f"replay:{tmp_path / 'drive'}", "--log", str(log)])
    out = capsys.readouterr().out
    assert rc == 0, out
    rows = [json.loads(line) for line in log.read_text().splitlines()]
    assert [r["action"] for r in rows] == ["plan"] * 3 + ["hold"] + ["plan"] * 2 + ["hold"] + \
        ["plan"] * 2
    # a NaN in a replay's JSON is refused by the strict reader (edge.files), before the
    # frame's own check would call the speed not finite
    assert "NaN is not a number JSON allows" in rows[3]["fault"] and "surrogate" in rows[6]["fault"]
    assert "tick 3: hold: " in out and "NaN is not a number JSON allows" in out
    assert "bad frames 2" in out


def test_an_unreadable_replay_frame_is_skipped_and_the_replay_goes_on(tmp_path):
    from world.replay import ReplaySource, write_replay
    write_replay(frames(8), tmp_path / "drive")
    (tmp_path / "drive/lidar/0004.npy").write_bytes(b"\x93NUMPY garbage")
    loop = hloop(ReplaySource(tmp_path / "drive"))
    recs, rows = drive(loop, 12, tmp_path / "log.jsonl")
    assert_every_tick_controls(recs, rows)
    assert recs[4].action == "hold" and recs[4].fault.startswith("source: ")
    assert [r.action for r in recs[5:]] == ["plan"] * 3 and len(recs) == 8   # the drive ends
