"""Hardening matrix, row 6: bad device profiles (docs/hardening.md).

The real CLI in-process on the small valid bundle. Expected: one line on stderr naming the
file (and the key), exit code 2, no traceback, no tick. One deliberate difference: a
memory budget too small for the bundle is a refusal for `run` (exit 2) but a measured,
failed target for `profile` (exit 1), since verifying targets is what `profile` is for.
"""
from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from cli.main import main

SHIPPED = Path(__file__).resolve().parents[1] / "profiles" / "cpu-2core.toml"


def _edit(text: str, key: str, value: str | None) -> str:
    """Set `key = value` (None: delete the line) in the one line that assigns key."""
    new, n = re.subn(rf"(?m)^{key}\s*=.*\n", "" if value is None else f"{key} = {value}\n", text)
    assert n == 1, key
    return new


def _fast(text: str) -> str:
    for k, v in (("tick_hz", "20.0"), ("planning_deadline_ms_p99", "50.0"),
                 ("memory_budget_mb", "4000")):
        text = _edit(text, k, v)
    return text


# row id -> (profile text from the shipped one, words in the error)
ROWS = {
    "malformed TOML (unclosed table)":
        (lambda t: t.replace("[loop]", "[loop"), ["malformed TOML", "line"]),
    "malformed TOML (bare word value)":
        (lambda t: _edit(t, "tick_hz", "fast"), ["malformed TOML"]),
    "not UTF-8":
        (lambda t: t.replace("# The slowest", "# \xff slowest"), ["not UTF-8 text"]),
    "a missing field":
        (lambda t: _edit(t, "tick_hz", None), ["missing loop.tick_hz"]),
    "a missing table":
        (lambda t: t[:t.index("[projection]")], ["missing table [projection]"]),
    "a wrong type":
        (lambda t: _edit(t, "tick_hz", '"fast"'), ["loop.tick_hz must be a number, got a string"]),
    "an out-of-range value":
        (lambda t: _edit(t, "tick_hz", "0"), ["loop.tick_hz must be in [0.01, 1000], got 0"]),
    "an unknown key":
        (lambda t: t.replace("[loop]\n", "[loop]\ntick_rate = 10\n"), ["unknown key loop.tick_rate"]),
    "a deadline longer than the tick period":
        (lambda t: _edit(t, "planning_deadline_ms_p99", "250"),
         ["planning_deadline_ms_p99 250 exceeds the tick period 200 ms"]),
    "a newer schema version":
        (lambda t: t.replace("version = 1", "version = 2"), ["version must be 1, got 2"]),
}


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "device.toml"
    path.write_bytes(text.encode("latin-1") if "\xff" in text else text.encode())
    return path


@pytest.mark.parametrize("command", ["run", "profile"])
@pytest.mark.parametrize("row", list(ROWS))
def test_bad_profile_is_one_line_and_exit_2(row, command, bundle, tmp_path, capsys):
    edit, words = ROWS[row]
    path = _write(tmp_path, edit(SHIPPED.read_text()))
    rc = main([command, "--profile", str(path), "--bundle", str(bundle), "--ticks", "2"])
    out, err = capsys.readouterr()
    assert rc == 2, (out, err)
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert str(path) in err, err
    for w in words:
        assert w in err, err
    assert "ticks" not in out


@pytest.mark.parametrize("budget, words", [
    ("0.01", "the bundle needs ~"),                              # below the stated need
    ("20", "resident memory after warm-up is"),                  # below what warm-up holds
])
def test_run_refuses_a_budget_too_small_for_the_bundle_exit_2(budget, words, bundle, tmp_path,
                                                               capsys):
    path = _write(tmp_path, _edit(_fast(SHIPPED.read_text()), "memory_budget_mb", budget))
    rc = main(["run", "--profile", str(path), "--bundle", str(bundle), "--ticks", "2"])
    out, err = capsys.readouterr()
    assert rc == 2, (out, err)
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert words in err and f"budget of {float(budget):g} MB" in err, err
    assert "ticks 2" not in out


def test_profile_reports_a_budget_too_small_as_a_failed_target_exit_1(bundle, tmp_path, capsys):
    path = _write(tmp_path, _edit(_fast(SHIPPED.read_text()), "memory_budget_mb", "20"))
    report = tmp_path / "report.json"
    rc = main(["profile", "--profile", str(path), "--bundle", str(bundle), "--ticks", "5",
               "--warmup-ticks", "1", "--report", str(report)])
    out, err = capsys.readouterr()
    assert rc == 1 and "Traceback" not in err
    mem = next(t for t in json.loads(report.read_text())["targets"]
               if t["name"] == "peak resident memory")
    assert not mem["passed"] and mem["limit"] == 20
    assert "FAIL" in out
