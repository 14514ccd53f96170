"""Hardening round 3 (issue "Hardening round 3"): training, the log, signals and bounds.
Each test is named after its row; every refusal is rc 2 (or the stated rc) with one line
on stderr, nothing outside the command's own outputs changed, no temporary left."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
CLI = [sys.executable, "-m", "cli.main"]


def _one_line(err: str) -> str:
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


def _cli(args, env=None, timeout=600, **kw):
    return subprocess.run(CLI + args, capture_output=True, text=True, timeout=timeout,
                          cwd=ROOT, env={**os.environ, **(env or {})}, **kw)


@pytest.fixture(scope="module")
def replay(tmp_path_factory):
    from world.replay import write_replay
    from world.source import SyntheticSource
    root = tmp_path_factory.mktemp("replay")
    src = SyntheticSource(seed=3)
    write_replay([src.frame_at(i) for i in range(12)], root / "r")
    return root / "r"


def _copy_replay(replay: Path, dst: Path) -> Path:
    import shutil
    shutil.copytree(replay, dst)
    return dst


def test_row01_temporaries_never_follow_a_placed_symlink(tmp_path):
    from edge.files import AtomicFile, write_atomic
    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    out = tmp_path / "c" / "h.json"
    out.parent.mkdir()
    for name in ("h.json.part", ".h.json.part"):
        (out.parent / name).symlink_to(victim)
    write_atomic(out, "{}")
    with AtomicFile(tmp_path / "c" / "h.safetensors") as tmp:
        tmp.write_bytes(b"x")
    assert victim.read_text() == "precious" and out.read_text() == "{}"
    assert not [p for p in out.parent.iterdir() if p.name.endswith(".part") and not p.is_symlink()]


def test_row02_log_that_is_an_input_is_refused(tmp_path, replay):
    prof = tmp_path / "p.toml"
    prof.write_bytes((ROOT / "profiles" / "cpu-2core.toml").read_bytes())
    before = prof.read_bytes()
    r = _cli(["run", "--profile", str(prof), "--ticks", "1", "--log", str(prof)], timeout=60)
    assert r.returncode == 2 and "input" in _one_line(r.stderr) and prof.read_bytes() == before
    meas = next((replay / "measurements").iterdir())
    keep = meas.read_bytes()
    r = _cli(["run", "--profile", "cpu-2core", "--source", f"replay:{replay}", "--ticks", "1",
              "--log", str(meas)], timeout=60)
    assert r.returncode == 2 and "input" in _one_line(r.stderr) and meas.read_bytes() == keep
    hard = tmp_path / "hard.json"
    os.link(meas, hard)
    r = _cli(["run", "--profile", "cpu-2core", "--source", f"replay:{replay}", "--ticks", "1",
              "--log", str(hard)], timeout=60)
    assert r.returncode == 2 and "link" in _one_line(r.stderr) and meas.read_bytes() == keep


def test_row03_a_replaced_replay_gets_a_new_cache_key(tmp_path, replay):
    from training.features import DriveSpec
    d = _copy_replay(replay, tmp_path / "r")
    first = DriveSpec("replay", str(d)).tag
    m = d / "measurements" / "0000.json"
    data = json.loads(m.read_text())
    data["speed"] = float(data["speed"]) + 1.0
    m.write_text(json.dumps(data))
    assert DriveSpec("replay", str(d)).tag != first


def test_row04_a_corrupt_cache_entry_is_recomputed(tmp_path, tiny_model, tokenizer):
    from training.features import DriveSpec, load_samples
    spec = DriveSpec("synthetic", "3", 12)
    logs = []
    first = load_samples(tiny_model, tokenizer, [spec], tmp_path, False, logs.append)
    entry = tmp_path / f"{spec.tag}.npz"
    entry.write_bytes(entry.read_bytes()[:100])               # truncated
    again = load_samples(tiny_model, tokenizer, [spec], tmp_path, False, logs.append)
    assert any("unreadable" in m and "recomputing" in m for m in logs)
    np.testing.assert_array_equal(first[0].bridge, again[0].bridge)
    load_samples(tiny_model, tokenizer, [spec], tmp_path, False, logs.append)   # reads fine now


@pytest.mark.parametrize("field, value, words", [
    ("x", float("nan"), "NaN is not a number JSON allows"),     # the strict JSON reader
    ("x", "3", "'x' must be a finite number"),
    ("speed", "fast", "'speed' must be a finite number"),
    ("speed", True, "'speed' must be a finite number"),
    ("instruction", 3, "'instruction' must be a string"),
])
def test_row05_row09_replay_fields_are_checked(tmp_path, replay, field, value, words):
    from world.replay import ReplaySource, SourceError
    d = _copy_replay(replay, tmp_path / "r")
    m = d / "measurements" / "0000.json"
    data = json.loads(m.read_text())
    data[field] = value
    m.write_text(json.dumps(data))
    with pytest.raises(SourceError) as e:
        ReplaySource(d).frame_at(0)
    assert words in str(e.value) and "0000.json" in str(e.value) and "\n" not in str(e.value)


def test_row09_a_camera_image_of_the_wrong_shape_is_one_line(tmp_path, replay):
    from world.replay import ReplaySource, SourceError
    d = _copy_replay(replay, tmp_path / "r")
    np.save(d / "rgb_left" / "0000.npy", np.zeros((10, 10, 3), np.uint8))
    with pytest.raises(SourceError) as e:
        ReplaySource(d).frame_at(0)
    assert "rgb_left" in str(e.value) and "[10, 10, 3]" in str(e.value)


def test_row05_train_refuses_a_nan_pose_in_one_line(tmp_path, replay):
    d = _copy_replay(replay, tmp_path / "r")
    m = d / "measurements" / "0003.json"
    m.write_text(m.read_text().replace('"x": ', '"x": NaN, "_x": ', 1))
    held = _copy_replay(replay, tmp_path / "held")
    r = _cli(["train", "--preset", "tiny", "--source", f"replay:{d}", "--holdout",
              f"replay:{held}", "--out", str(tmp_path / "h.safetensors")])
    assert r.returncode in (1, 2) and "0003.json" in _one_line(r.stderr)
    assert not (tmp_path / "h.safetensors").exists()


@pytest.mark.parametrize("cmd", ["run", "profile"])
def test_row06_a_fifo_profile_is_refused_at_once(tmp_path, cmd):
    fifo = tmp_path / "p.toml"
    os.mkfifo(fifo)
    t0 = time.monotonic()
    r = _cli([cmd, "--profile", str(fifo), "--ticks", "1"], timeout=60)
    assert r.returncode == 2 and "not a regular file" in _one_line(r.stderr)
    assert time.monotonic() - t0 < 30


@pytest.mark.parametrize("dev", ["/dev/null"])
def test_row13_a_device_or_fifo_as_an_output_is_refused(tmp_path, dev):
    fifo = tmp_path / "log"
    os.mkfifo(fifo)
    for out in (dev, str(fifo)):
        r = _cli(["run", "--profile", "cpu-2core", "--ticks", "1", "--log", out], timeout=60)
        assert r.returncode == 2 and "not a regular file" in _one_line(r.stderr)
        r = _cli(["profile", "--profile", "cpu-2core", "--ticks", "1", "--report", out], timeout=60)
        assert r.returncode == 2 and "not a regular file" in _one_line(r.stderr)


def test_row07_sighup_ends_run_like_sigterm(tmp_path, tiny_fp32_bundle):
    log = tmp_path / "log.jsonl"
    p = subprocess.Popen(CLI + ["run", "--profile", "orin", "--bundle", str(tiny_fp32_bundle),
                                "--seconds", "60", "--log", str(log)], cwd=ROOT,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and (not log.exists() or log.stat().st_size == 0):
        time.sleep(0.5)
    time.sleep(1.0)
    p.send_signal(signal.SIGHUP)
    out, err = p.communicate(timeout=60)
    assert p.returncode == 0, err
    assert "SIGHUP" in out + err
    lines = log.read_text().splitlines()
    assert lines and all(json.loads(ln) for ln in lines)           # whole lines only


@pytest.mark.parametrize("limit_mb", [700, 800, 950, 1100, 1600])
def test_row12_run_under_an_address_space_limit_is_one_line(tiny_fp32_bundle, limit_mb):
    """Under `ulimit -v`: the run works (rc 0) or says in one line what the bundle needs
    against the limit (rc 2); never a traceback, never an abort. Under the need the libraries
    fail as they load, some uncatchably (CI saw onnxruntime's own log line at 700 MB; here
    800 MB aborted in the Rust tokenizer, 950 in LLVM, 1100 in glibc, 1000 hung in OpenBLAS):
    the tiny bundle needs ~1.27 GB, so each limit here under it is refused before they load."""
    import resource

    def limit():
        resource.setrlimit(resource.RLIMIT_AS, (limit_mb * 2**20, limit_mb * 2**20))
    p = subprocess.run(CLI + ["run", "--profile", "orin", "--bundle", str(tiny_fp32_bundle),
                              "--ticks", "2"], cwd=ROOT, preexec_fn=limit, capture_output=True,
                       text=True, timeout=300)
    assert p.returncode in (0, 2), p.stderr[-2000:]
    assert "Traceback" not in p.stderr, p.stderr[-2000:]
    from runtime.prepare import bundle_files_mb, need_mb
    if limit_mb < need_mb(bundle_files_mb(tiny_fp32_bundle)):
        assert p.returncode == 2, p.stderr
    if p.returncode == 2:
        assert len(p.stderr.strip().splitlines()) == 1, p.stderr
        assert "ulimit -v" in p.stderr and f"{limit_mb} MB" in p.stderr, p.stderr


def test_row12_missing_bundle_under_a_limit_is_its_own_line(tmp_path):
    """A bundle that is not there, under `ulimit -v`, says so: no memory line (the CI
    host's first try at this summed the files of a directory that did not exist)."""
    import resource

    def limit():
        resource.setrlimit(resource.RLIMIT_AS, (900 * 2**20, 900 * 2**20))
    p = subprocess.run(CLI + ["run", "--profile", "orin", "--bundle", str(tmp_path / "none"),
                              "--ticks", "2"], cwd=ROOT, preexec_fn=limit, capture_output=True,
                       text=True, timeout=300)
    assert p.returncode == 2, p.stderr[-2000:]
    assert p.stderr.strip().splitlines() == [
        f"dsdrive-edge run: {tmp_path / 'none'}: no bundle directory there"], p.stderr


def test_row08_sigterm_during_quantize_leaves_no_temporary(tmp_path):
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    p = subprocess.Popen(CLI + ["quantize", "--preset", "tiny", "--out", str(tmp_path / "b")],
                         cwd=ROOT, env={**os.environ, "TMPDIR": str(tmp)},
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 180
    while time.monotonic() < deadline and not any(tmp.iterdir()):
        time.sleep(0.2)
    assert any(tmp.iterdir()), "quantize wrote no temporary to stop in"
    p.send_signal(signal.SIGTERM)
    out, err = p.communicate(timeout=120)
    assert p.returncode == 130 and "Traceback" not in err, err
    assert not list(tmp.iterdir())
    assert not (tmp_path / "b" / "manifest.json").exists()


def test_row10_train_that_cannot_write_says_so_in_one_line(tmp_path):
    import resource
    out = tmp_path / "h.safetensors"

    def small_files():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (64 * 1024, 64 * 1024))
    r = subprocess.run(CLI + ["train", "--preset", "tiny", "--source", "synthetic:3",
                              "--holdout", "synthetic:4", "--frames", "16", "--steps", "1",
                              "--out", str(out)], cwd=ROOT, capture_output=True, text=True,
                       timeout=600, preexec_fn=small_files,
                       env={**os.environ, "DSDRIVE_EDGE_HOME": str(tmp_path / "home")})
    assert r.returncode in (1, 2), r.stderr
    # the progress lines, then one line saying why (no traceback)
    assert "Traceback" not in r.stderr, r.stderr
    assert r.stderr.strip().splitlines()[-1].startswith("dsdrive-edge train: cannot write"), r.stderr
    assert not out.exists() and not [p for p in tmp_path.iterdir() if p.name.endswith(".part")]


@pytest.mark.parametrize("argv, words", [
    (["train", "--threads", "100000", "--out", "x.safetensors"], "--threads must be in 1..256"),
    (["train", "--frames", "1000000000", "--out", "x.safetensors"], "--frames must be in"),
    (["train", "--batch", "0", "--out", "x.safetensors"], "--batch must be in"),
    (["train", "--source", "synthetic:0-999999999", "--out", "x.safetensors"], "seeds"),
    (["run", "--profile", "cpu-2core", "--ticks", "0"], "--ticks must be in"),
    (["profile", "--profile", "cpu-2core", "--ticks", "2000000"], "--ticks must be in"),
])
def test_row11_count_options_have_upper_bounds(argv, words):
    r = _cli(argv, timeout=120)
    assert r.returncode == 2 and words in _one_line(r.stderr)


def test_row13_duplicate_keys_and_deep_nesting_are_refused():
    from edge.files import StrictJsonError, loads_strict
    with pytest.raises(StrictJsonError, match="duplicate key 'a'"):
        loads_strict('{"a": 1, "a": 2}')
    with pytest.raises(StrictJsonError, match="nested deeper"):
        loads_strict("[" * 100 + "]" * 100)
    from runtime.profiles import ProfileError, load_profile
    deep = Path(os.environ.get("TMPDIR", "/tmp")) / f"deep-{os.getpid()}.toml"
    deep.write_text("a = " + "[" * 200 + "]" * 200 + "\n")
    try:
        with pytest.raises(ProfileError, match="nested deeper"):
            load_profile(str(deep))
    finally:
        deep.unlink()


def test_row13_nesting_is_counted_outside_strings_and_comments():
    """One scanner for JSON and TOML (edge.files.max_nesting): brackets in strings (an
    escaped quote does not end one), in TOML comments and in triple-quoted strings do not
    count."""
    from edge.files import max_nesting
    assert max_nesting('{"a": [1, {"b": "[[[["}]}') == 3
    assert max_nesting('{"a": "\\"[[[[\\" ["}') == 1
    toml = ('a = "x # [[" # [[[[\n'
            "b = [[1], 'lit\\' ]\n"
            'c = """ [[ \\" [[ """\n'
            "[t]\n")
    assert max_nesting(toml, "\"'", "#") == 2
    assert max_nesting("# [[[[[[\n[t]", "\"'", "#") == 1
