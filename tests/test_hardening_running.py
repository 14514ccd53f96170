"""Hardening round 2: the running loop, signals and outputs (docs/hardening.md, section R).

Issue 12, items 2-6: a replay file decoded only as the format its name says and refused by
its header's size; FIFOs and devices refused without blocking; bundle files read into
memory we own (truncating them under a running `run` is no SIGBUS); an observer that
fails (a full disk under --log, a closed or full stdout) is a counted warning and the
controls go on; SIGINT and SIGTERM end the loop after the tick in progress with a
complete log and the summary; a source that hangs on its first frame does not hang
start(). The signal-and-fault rows drive a real `dsdrive-edge run` in a subprocess.
"""
from __future__ import annotations

import hashlib
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from edge.control import SAFE_STOP
from world.replay import ReplaySource, SourceError, write_replay
from runtime.console import JsonLog
from runtime.testing import FakeStages
from tests.hardening_helpers import assert_every_tick_controls, drive, hloop
from tests.test_hardening_sensors import FlakySensor
from tests.test_loop import CFG, fast_profile, frames, profile

ROOT = Path(__file__).resolve().parents[1]


def _replay(tmp_path: Path, n: int = 5) -> Path:
    root = tmp_path / "drive"
    write_replay(frames(n), root)
    return root


def _as_file(root: Path, rel: str, data: bytes | None = None) -> Path:
    """Replace the replay file rel (NNNN.npy) by `data` under the name rel (its extension
    kept as given); returns the path."""
    stem = root / rel
    for old in stem.parent.glob(stem.stem + ".*"):
        old.unlink()
    if data is not None:
        stem.write_bytes(data)
    return stem


# --- R.1 replay images: the decoder is ours, the size is checked from the header -------

POSTSCRIPT = b"%!PS-Adobe-3.0 EPSF-3.0\n%%BoundingBox: 0 0 400 300\n0 0 moveto showpage\n"


def _bomb_png(path: Path) -> Path:
    """12000 x 12000 px, 1 bit, ~17 KB: 432 MB once decoded to RGB."""
    from PIL import Image
    Image.new("1", (12000, 12000)).save(path)
    return path


def test_a_postscript_png_is_not_decoded_and_no_plugin_but_png_opens_it(tmp_path, monkeypatch):
    """Pillow left to guess from the content opens PostScript with its EPS plugin, which
    runs Ghostscript. Only the PNG decoder may see a .png: the frame is a source fault."""
    eps = pytest.importorskip("PIL.EpsImagePlugin")
    opened = []
    real = eps.EpsImageFile._open
    monkeypatch.setattr(eps.EpsImageFile, "_open", lambda self: (opened.append(1), real(self)))
    root = _replay(tmp_path, 1)
    _as_file(root, "rgb_left/0000.png", POSTSCRIPT)
    with pytest.raises(SourceError, match=r"rgb_left/0000.png: not a readable PNG image"):
        ReplaySource(root).next_frame()
    assert opened == []


def test_a_jpeg_named_png_is_refused(tmp_path):
    from PIL import Image
    root = _replay(tmp_path, 1)
    left = np.load(root / "rgb_left/0000.npy")
    path = _as_file(root, "rgb_left/0000.png")
    Image.fromarray(left).save(path, format="JPEG")
    with pytest.raises(SourceError, match=r"not a readable PNG image"):
        ReplaySource(root).next_frame()


def test_an_oversize_png_is_refused_from_its_header_before_decoding(tmp_path):
    pytest.importorskip("PIL")
    root = _replay(tmp_path, 1)
    _bomb_png(_as_file(root, "rgb_front/0000.png"))
    with pytest.raises(SourceError, match=r"image is 12000 x 12000 px, expected 1200 x 900"):
        ReplaySource(root).next_frame()


def test_an_oversize_png_costs_no_big_allocation(tmp_path):
    """Measured in a fresh interpreter: its peak resident set stays far below the 432 MB
    the decoded image would take (before the fix: ~600 MB)."""
    pytest.importorskip("PIL")
    root = _replay(tmp_path, 1)
    _bomb_png(_as_file(root, "rgb_front/0000.png"))
    # VmHWM: this interpreter's own peak (ru_maxrss would keep pytest's across exec)
    code = ("import sys; from world.replay import ReplaySource\n"
            "try: ReplaySource(sys.argv[1]).next_frame()\nexcept Exception as e: print(type(e).__name__)\n"
            "print(next(int(ln.split()[1]) // 1024 for ln in open('/proc/self/status')"
            " if ln.startswith('VmHWM:')))")
    out = subprocess.run([sys.executable, "-c", code, str(root)], capture_output=True, text=True,
                         timeout=120, cwd=ROOT)
    kind, peak_mb = out.stdout.split()
    assert kind == "SourceError" and int(peak_mb) < 250, out.stdout + out.stderr


def test_an_npy_header_claiming_1e11_floats_is_refused_without_allocating(tmp_path):
    root = _replay(tmp_path, 1)
    path = root / "lidar/0000.npy"
    hdr = {"descr": "<f4", "fortran_order": False, "shape": (25_000_000_000, 4)}
    with open(path, "wb") as f:
        np.lib.format.write_array_header_1_0(f, hdr)
        f.write(b"\0" * 768)                         # 192 floats, not 10^11
    with pytest.raises(SourceError, match=r"lidar/0000.npy: not a readable .npy \(the header says "
                                          r"\[25000000000, 4\]"):
        ReplaySource(root).next_frame()


def test_bad_replay_images_are_bad_frames_and_the_replay_goes_on(tmp_path):
    """Through the loop: the PostScript and the oversize PNG are held ticks, in order."""
    pytest.importorskip("PIL")
    root = _replay(tmp_path, 5)
    _as_file(root, "rgb_left/0001.png", POSTSCRIPT)
    _bomb_png(_as_file(root, "rgb_rear/0002.png"))
    loop = hloop(ReplaySource(root))
    recs, rows = drive(loop, 8, tmp_path / "log.jsonl")
    assert_every_tick_controls(recs, rows)
    assert [r.action for r in recs] == ["plan", "hold", "hold", "plan", "plan"]
    assert "not a readable PNG image" in recs[1].fault
    assert "12000 x 12000 px" in recs[2].fault


# --- R.2 FIFOs and devices in a replay, a source that hangs on its first frame ---------

def _in_thread(fn, timeout: float = 10.0):
    """fn() on a daemon thread: (returned, raised); fails the test if it is still running."""
    box = {}

    def run():
        try:
            box["ok"] = fn()
        except BaseException as e:                  # noqa: BLE001 (handed to the test)
            box["err"] = e
    t = threading.Thread(target=run, daemon=True)
    t.start()
    t.join(timeout)
    assert not t.is_alive(), f"still blocked after {timeout} s"
    return box.get("ok"), box.get("err")


@pytest.mark.parametrize("what", ["measurements-fifo", "lidar-fifo", "camera-dev-zero"])
def test_a_fifo_or_device_in_a_replay_is_refused_at_once(what, tmp_path):
    root = _replay(tmp_path, 1)
    rel = {"measurements-fifo": "measurements/0000.json", "lidar-fifo": "lidar/0000.npy",
           "camera-dev-zero": "rgb_front/0000.npy"}[what]
    (root / rel).unlink()
    if what.endswith("fifo"):
        os.mkfifo(root / rel)
    else:
        os.symlink("/dev/zero", root / rel)
    _, err = _in_thread(lambda: ReplaySource(root).next_frame())
    assert isinstance(err, SourceError) and "not a regular file" in str(err), err


def test_a_source_that_hangs_on_its_first_frame_does_not_hang_start(tmp_path):
    """Before: start() waited for the first frame for ever (no tick, no control). Now it
    waits first_frame_wait_s, the ticks SAFE_STOP as late frames while the source is
    stalled, and plan once frames come."""
    release = threading.Event()
    prof = profile(tick_hz=10.0, planning_deadline_ms_p99=90.0)
    src = FlakySensor(frames(12), at=0, release=release)
    loop = hloop(src, stages=FakeStages(CFG), clock=time.perf_counter, prof=prof,
                 frame_feed=True, start=False, first_frame_wait_s=0.3)
    try:
        report, err = _in_thread(lambda: loop.start(check_memory=False))
        assert err is None and report.first_frame is False
        loop.add_observer(lambda rec: rec.tick == 4 and release.set())
        recs, rows = drive(loop, 14, tmp_path / "log.jsonl")
    finally:
        release.set()
        loop.close()
    assert_every_tick_controls(recs, rows)
    assert [r.action for r in recs[:5]] == ["safe_stop"] * 5
    assert all(r.controls == SAFE_STOP and r.fault.startswith("late frame") for r in recs[:5])
    planned = [r for r in recs if r.action == "plan"]
    assert len(planned) >= 8 and [r.frame_index for r in planned] == list(range(len(planned)))


# --- R.3 outputs: an observer that fails is a counted warning --------------------------

def test_an_observer_that_raises_every_tick_is_counted_and_the_loop_goes_on(tmp_path):
    def full_disk(rec):
        raise OSError(28, "No space left on device")
    loop = hloop(frames(8), observers=[full_disk])
    summary = loop.run(ticks=8)
    assert summary.ticks == 8 and summary.planned == 8
    assert summary.observer_faults == 8
    assert summary.observer_errors == {"full_disk": "OSError: [Errno 28] No space left on device"}
    assert any("8 observer calls failed, controls went on" in ln for ln in summary.lines())


def test_the_first_observer_failure_is_the_next_ticks_warning(tmp_path):
    calls = []

    def flaky(rec):
        calls.append(rec.tick)
        if rec.tick == 2:
            raise BrokenPipeError(32, "Broken pipe")
    loop = hloop(frames(6), observers=[flaky])
    recs, rows = drive(loop, 6, tmp_path / "log.jsonl")
    assert calls == list(range(6))
    assert_every_tick_controls(recs, rows)
    assert rows[3]["warning"] == "observer flaky failed at tick 2: BrokenPipeError: [Errno 32] " \
                                 "Broken pipe"
    assert loop.summary.observer_faults == 1 and loop.summary.warnings == 1


def test_the_log_is_written_line_by_line_with_no_buffer(tmp_path):
    """Each tick's line is in the file when the observer returns (before: buffered, so a
    SIGTERM lost the end of the log)."""
    loop = hloop(frames(3))
    log = JsonLog(str(tmp_path / "log.jsonl"))
    loop.add_observer(log)
    for i in range(3):
        loop.tick()
        lines = (tmp_path / "log.jsonl").read_text().splitlines()
        assert [json.loads(ln)["tick"] for ln in lines] == list(range(i + 1))
    log.close()


def test_a_log_write_cut_short_by_a_full_disk_leaves_whole_lines(tmp_path):
    class HalfThenFull:
        """Writes half of the first chunk, then the disk is full."""

        def __init__(self, f):
            self.f, self.n, self.name = f, 0, f.name

        def write(self, b):
            self.n += 1
            if self.n == 2:
                return self.f.write(b[:len(b) // 2])
            if self.n == 3:
                raise OSError(28, "No space left on device")
            return self.f.write(b)

        def __getattr__(self, k):
            return getattr(self.f, k)
    path = tmp_path / "log.jsonl"
    log = JsonLog(str(path))
    log.f = HalfThenFull(log.f)
    loop = hloop(frames(4), observers=[log])
    loop.run(ticks=4)
    log.close()
    rows = [json.loads(ln) for ln in path.read_text().splitlines()]
    assert [r["tick"] for r in rows] == [0, 2, 3]          # tick 1's line failed, cut off whole
    assert loop.summary.observer_faults == 1


def test_log_inside_the_bundle_is_refused_and_the_bundle_untouched(bundle, tmp_path, capsys):
    from cli.main import main
    prof = fast_profile(tmp_path)
    link = tmp_path / "hard-link"
    os.link(bundle / "embed_tokens.npy", link)
    before = hashlib.sha256((bundle / "embed_tokens.npy").read_bytes()).hexdigest()
    for target, words in ((bundle / "embed_tokens.npy", "inside the bundle directory"),
                          (bundle / "new.jsonl", "inside the bundle directory"),
                          (link, "is the bundle file")):
        rc = main(["run", "--profile", prof, "--bundle", str(bundle), "--ticks", "2",
                   "--log", str(target)])
        out, err = capsys.readouterr()
        assert rc == 2 and len(err.strip().splitlines()) == 1 and words in err, (out, err)
        assert "Traceback" not in err and not out
    assert not (bundle / "new.jsonl").exists()
    assert hashlib.sha256((bundle / "embed_tokens.npy").read_bytes()).hexdigest() == before


# --- R.4 the signal-and-fault rows: a real `dsdrive-edge run` in a subprocess ----------

STATUS = re.compile(r"^tick +(\d+) +plan ", re.M)
SUMMARY = re.compile(r"^ticks (\d+) \([\d.]+ s\): planned (\d+), held (\d+), safe stop (\d+);", re.M)


def _start(bundle: Path, tmp_path: Path, *args, stdout=subprocess.PIPE,
           preexec_fn=None) -> subprocess.Popen:
    prof = fast_profile(tmp_path, tick_hz="5.0", planning_deadline_ms_p99="200.0",
                        reasoning_every_ticks="3")
    env = {**os.environ, "PYTHONPATH": str(ROOT), "DSDRIVE_EDGE_HOME": str(tmp_path / "home")}
    cmd = [sys.executable, "-m", "cli.main", "run", "--profile", prof, "--bundle", str(bundle),
           *args]
    return subprocess.Popen(cmd, stdout=stdout, stderr=subprocess.PIPE, env=env, cwd=ROOT,
                            text=True, preexec_fn=preexec_fn)


def _wait_lines(path: Path, n: int, proc: subprocess.Popen, timeout: float = 120.0) -> None:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if path.exists() and path.read_text().count("\n") >= n:
            return
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.1)
    raise AssertionError(f"no {n} log lines within {timeout} s")


def _log_rows(path: Path) -> list[dict]:
    text = path.read_text()
    assert text.endswith("\n"), "the last line is incomplete"
    return [json.loads(ln) for ln in text.splitlines()]     # every line valid JSON


def _check_run(out: str, rows: list[dict] | None) -> int:
    """The summary is there and adds up; every tick it counts published a control; the
    log (when writable) has one line per tick, in order; status lines name only those."""
    m = SUMMARY.search(out)
    assert m, out
    ticks, planned, held, stopped = map(int, m.groups())
    assert ticks >= 1 and planned + held + stopped == ticks
    assert all(int(t) < ticks for t in STATUS.findall(out))
    if rows is not None:
        assert [r["tick"] for r in rows] == list(range(ticks))
        assert all(set(r["controls"]) == {"steer", "throttle", "brake"} for r in rows)
    return ticks


@pytest.mark.parametrize("fault", ["SIGINT", "SIGTERM", "full-disk"])
def test_signal_or_full_disk_during_run_leaves_log_summary_and_controls(fault, bundle, tmp_path):
    """Before: SIGTERM was rc -15 with no summary and a log 2 ticks behind stdout;
    --log /dev/full ended the loop at tick 10 (`failed at tick 10: OSError`). The full disk
    is a file-size limit of 0 bytes (ulimit -f 0: every write to a file fails with EFBIG;
    Python ignores SIGXFSZ), since a device as --log is refused (hardening round 3, row 13)."""
    import resource
    log = tmp_path / "ticks.jsonl"
    if fault == "full-disk":
        def no_space():
            resource.setrlimit(resource.RLIMIT_FSIZE, (0, resource.RLIM_INFINITY))
        proc = _start(bundle, tmp_path, "--ticks", "12", "--log", str(log), preexec_fn=no_space)
        out, err = proc.communicate(timeout=300)
        assert proc.returncode == 0, (out, err)
        assert _check_run(out, None) == 12
        assert "12 observer calls failed, controls went on (--log: OSError: [Errno 27]" in out
        assert "note: observer --log failed at tick 0" in out
        return
    proc = _start(bundle, tmp_path, "--seconds", "120", "--log", str(log))
    try:
        _wait_lines(log, 4, proc)
        proc.send_signal(getattr(signal, fault))
        out, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 0, (proc.returncode, out, err)
    assert "Traceback" not in err, err
    ticks = _check_run(out, _log_rows(log))
    assert f"stopped by {fault} after {ticks} ticks" in out


def test_a_stdout_closed_by_head_does_not_stop_the_controls(bundle, tmp_path):
    """`run | head -3`: the pipe closes; the loop runs all its ticks, logs every one, and
    the summary (on stderr, stdout being gone) says what happened. Before: BrokenPipeError
    ended the loop."""
    log = tmp_path / "ticks.jsonl"
    proc = _start(bundle, tmp_path, "--ticks", "12", "--log", str(log))
    head = [proc.stdout.readline() for _ in range(3)]
    proc.stdout.close()
    err = proc.stderr.read()
    proc.wait(timeout=300)
    assert proc.returncode == 0 and all(head), (head, err)
    assert "Traceback" not in err and "Exception ignored" not in err, err
    assert _check_run(err, _log_rows(log)) == 12
    assert "stdout failed (BrokenPipeError" in err


def test_a_full_stdout_does_not_stop_the_controls(bundle, tmp_path):
    """`run > /dev/full`. Before: a traceback before tick 0."""
    if not os.path.exists("/dev/full"):
        pytest.skip("no /dev/full here")
    log = tmp_path / "ticks.jsonl"
    with open("/dev/full", "w") as full:
        proc = _start(bundle, tmp_path, "--ticks", "6", "--log", str(log), stdout=full)
        _, err = proc.communicate(timeout=300)
    assert proc.returncode == 0 and "Traceback" not in err, err
    assert _check_run(err, _log_rows(log)) == 6
    assert "stdout failed (OSError: [Errno 28]" in err


def test_bundle_files_truncated_under_a_running_loop_are_no_sigbus(bundle, tmp_path):
    """The token table and the external data were memory-mapped: truncating them under a
    running `run` killed it with SIGBUS (rc -7), no control published. Now the weights are
    in memory we own: the loop plans on (the encoder reads its weights every tick)."""
    import shutil
    copy = tmp_path / "bundle"
    shutil.copytree(bundle, copy)
    log = tmp_path / "ticks.jsonl"
    proc = _start(copy, tmp_path, "--seconds", "120", "--log", str(log))
    try:
        _wait_lines(log, 2, proc)
        for name in ("embed_tokens.npy", "encoder.onnx.data", "reason.onnx.data",
                     "plan_heads.onnx.data"):
            os.truncate(copy / name, 0)
        n = log.read_text().count("\n")
        _wait_lines(log, n + 6, proc)
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 0, (proc.returncode, out[-2000:], err[-2000:])
    rows = _log_rows(log)
    _check_run(out, rows)
    assert all(r["action"] == "plan" for r in rows[n:]), [r["action"] for r in rows]
