"""Hardening round 2, issue 12 items 7 and 10: every number a user gives is finite and in
range (CLI flags and profile fields), and `profile` checks every output path before it
measures (docs/hardening.md, "Round 2"). The real CLI in-process on the small bundle."""
from __future__ import annotations

import re
from pathlib import Path

import pytest

from cli.main import main
from tests.test_loop import fast_profile

SHIPPED = Path(__file__).resolve().parents[1] / "profiles" / "cpu-2core.toml"


def _one_line_2(rc, out, err, *words):
    assert rc == 2, (out, err)
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    for w in words:
        assert w in err, err
    assert "warm-up" not in out and "warming up" not in err


@pytest.mark.parametrize("command, flags, words", [
    ("run", ["--seconds", "nan"], "--seconds must be a finite number"),
    ("run", ["--seconds", "inf"], "--seconds must be a finite number"),
    ("run", ["--seconds", "-1"], "--seconds must be a finite number"),
    ("run", ["--seconds", "1e300"], "--seconds must be a finite number"),
    ("run", ["--ticks", "-1"], "--ticks must be in 1.."),
    ("run", ["--ticks", "0"], "--ticks must be in 1.."),
    ("run", ["--ticks", str(10**12)], "--ticks must be in 1.."),
    ("profile", ["--ticks", "0"], "--ticks must be in 1.."),
    ("profile", ["--ticks", str(10**9)], "--ticks must be in 1.."),
    ("profile", ["--warmup-ticks", "-1"], "--warmup-ticks must be in 0.."),
])
def test_a_bad_stop_or_tick_number_is_refused(command, flags, words, bundle, capsys):
    rc = main([command, "--profile", "cpu-2core", "--bundle", str(bundle), *flags])
    _one_line_2(rc, *capsys.readouterr(), words)


def _edit(text: str, key: str, value: str) -> str:
    new, n = re.subn(rf"(?m)^{key}\s*=[^\n]*", f"{key} = {value}", text)
    assert n == 1, key
    return new


@pytest.mark.parametrize("key, value, words", [
    ("tick_hz", "1e-300", "loop.tick_hz must be in [0.01, 1000], got"),
    ("tick_hz", "1e300", "loop.tick_hz must be in [0.01, 1000], got"),
    ("tick_hz", "nan", "loop.tick_hz must be finite"),
    ("memory_gb", "1e308", "device.memory_gb must be at most"),
    ("bandwidth_gbs", "inf", "device.bandwidth_gbs must be finite"),
    ("reasoning_answer_s", "1e20", "loop.reasoning_answer_s must be at most 3600"),
    ("reasoning_every_ticks", "9223372036854775807", "loop.reasoning_every_ticks must be at most"),
    ("inter_op_threads", "100000", "runtime.inter_op_threads must be at most 4096"),
    ("node_overhead_us", "1e300", "projection.node_overhead_us must be at most"),
    ("fp32_tflops", "-0.0", "device.fp32_tflops must be > 0"),
    ("name", '""', "device.name must be 1 to 200 characters"),
])
@pytest.mark.parametrize("command", ["run", "profile"])
def test_profile_numbers_are_finite_and_in_range(key, value, words, command, bundle, tmp_path,
                                                 capsys):
    path = tmp_path / "device.toml"
    path.write_text(_edit(SHIPPED.read_text(), key, value))
    rc = main([command, "--profile", str(path), "--bundle", str(bundle), "--ticks", "2"])
    _one_line_2(rc, *capsys.readouterr(), words, str(path))


def test_provider_option_nan_is_refused(tmp_path):
    from runtime.profiles import ProfileError, load_profile
    path = tmp_path / "device.toml"
    path.write_text(SHIPPED.read_text().replace(
        'inter_op_threads = 1', 'inter_op_threads = 1\nprovider_options = { CPUExecutionProvider = { x = nan } }'))
    with pytest.raises(ProfileError, match="provider_options.CPUExecutionProvider.x must be finite"):
        load_profile(str(path))


# --- profile output paths (item 10) -------------------------------------------------------

def _outputs(tmp_path, bundle):
    d = tmp_path / "adir"
    d.mkdir()
    f = tmp_path / "file.txt"
    f.write_text("x")
    return {
        "--report a directory": (["--report", str(d)], "--report", "is a directory"),
        "--trace /dev/full": (["--trace", "/dev/full"], "--trace /dev/full", "not a regular file"),
        "--report /dev/full": (["--report", "/dev/full"], "--report /dev/full", "not a regular file"),
        "--plots under a file": (["--plots", str(f / "p")], "--plots", "is not a directory"),
        "--trace inside the bundle": (["--trace", str(bundle / "t.json")], "--trace", "inside the bundle"),
        "--report over a bundle file": (["--report", str(bundle / "golden.npz")], "--report",
                                        "inside the bundle"),
        "--trace unwritable": (["--trace", "/proc/dsdrive.json"], "--trace", "cannot write in"),
        "--report and --trace the same": (["--report", str(tmp_path / "x.json"), "--trace",
                                           str(tmp_path / "x.json")], "must name different files", ""),
    }


CASES = ["--report a directory", "--trace /dev/full", "--report /dev/full", "--plots under a file",
         "--trace inside the bundle", "--report over a bundle file", "--trace unwritable",
         "--report and --trace the same"]


@pytest.mark.parametrize("case", CASES)
def test_profile_refuses_a_bad_output_before_measuring(case, bundle, tmp_path, capsys, monkeypatch):
    flags, *words = _outputs(tmp_path, bundle)[case]
    monkeypatch.setattr("runtime.prepare.prepare", lambda *a: pytest.fail("measured first"))
    rc = main(["profile", "--profile", "cpu-2core", "--bundle", str(bundle), "--ticks", "2",
               *flags])
    _one_line_2(rc, *capsys.readouterr(), *[w for w in words if w])
    assert (bundle / "golden.npz").stat().st_size > 100


def _fast_profile(tmp_path: Path) -> str:
    return fast_profile(tmp_path, tick_hz="20.0", planning_deadline_ms_p99="50.0")


def test_profile_creates_missing_folders_for_every_output_alike(bundle, tmp_path, capsys):
    base = tmp_path / "new" / "deeper"
    rc = main(["profile", "--profile", str(_fast_profile(tmp_path)), "--bundle", str(bundle),
               "--ticks", "3", "--warmup-ticks", "0", "--report", str(base / "r" / "report.json"),
               "--trace", str(base / "t" / "trace.json"), "--plots", str(base / "p" / "plot")])
    out, err = capsys.readouterr()
    assert rc in (0, 1) and "Traceback" not in err, err
    assert (base / "r" / "report.json").is_file() and (base / "t" / "trace.json").is_file()
    assert (base / "p" / "plot.hist.png").is_file() and (base / "p" / "plot.timeline.png").is_file()


def test_a_full_disk_while_writing_is_one_line_exit_2(bundle, tmp_path, capsys, monkeypatch):
    """The report's and the trace's writes fail (ENOSPC) after the run: the table is still
    printed, and the failure is one line, exit 2, no traceback."""
    real_write = Path.write_text

    def full(self, *a, **k):
        if self.name == "report.json":
            raise OSError(28, "No space left on device")
        return real_write(self, *a, **k)
    monkeypatch.setattr(Path, "write_text", full)
    import runtime.trace as trace
    real_close = trace.TraceWriter.close

    def close_full(self):
        real_close(self)
        raise OSError(28, "No space left on device")
    monkeypatch.setattr(trace.TraceWriter, "close", close_full)
    rc = main(["profile", "--profile", str(_fast_profile(tmp_path)), "--bundle", str(bundle),
               "--ticks", "2", "--warmup-ticks", "0", "--report", str(tmp_path / "report.json"),
               "--trace", str(tmp_path / "trace.json")])
    out, err = capsys.readouterr()
    assert rc == 2 and "Traceback" not in err, err
    last = err.strip().splitlines()[-1]
    assert last.startswith("dsdrive-edge profile: --trace") and "No space left on device" in last
    assert "--report" in last
    assert "planning" in out.lower()                     # the table was printed first


@pytest.mark.parametrize("spec", ["synthetic:-1", "synthetic:99999999999999999999999999",
                                  "synthetic:\u0661\u0662"])
def test_a_synthetic_seed_out_of_range_is_one_line(spec, bundle, capsys):
    rc = main(["run", "--profile", "cpu-2core", "--bundle", str(bundle), "--ticks", "1",
               "--source", spec])
    _one_line_2(rc, *capsys.readouterr(), "SEED must be an integer in 0..2^63-1")
