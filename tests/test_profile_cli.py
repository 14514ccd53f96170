"""`dsdrive-edge profile`: exit codes, the report's schema, the trace, clear errors."""
from __future__ import annotations

import json
import re
from pathlib import Path

from cli.main import main

SHIPPED = Path(__file__).resolve().parents[1] / "profiles" / "cpu-2core.toml"


def write_profile(tmp_path: Path, **loop) -> Path:
    """cpu-2core with [loop] values replaced: a deadline a loaded 2-core host keeps."""
    text = SHIPPED.read_text()
    values = {"tick_hz": 4.0, "planning_deadline_ms_p99": 250.0, "memory_budget_mb": 4000,
              "reasoning_every_ticks": 5, "reasoning_answer_s": 30.0} | loop
    for key, value in values.items():
        text, n = re.subn(rf"(?m)^{key}\s*=\s*[^#\n]*", f"{key} = {value}", text)
        assert n == 1, key
    path = tmp_path / "test-profile.toml"
    path.write_text(text)
    return path


def _profile(bundle, profile, tmp_path, *extra) -> tuple[int, dict]:
    report = tmp_path / "report.json"
    rc = main(["profile", "--profile", str(profile), "--bundle", str(bundle), "--ticks", "25",
               "--warmup-ticks", "2", "--report", str(report), *extra])
    return rc, (json.loads(report.read_text()) if report.exists() else {})


def test_targets_hold_exit_0_and_report_schema(bundle, tmp_path, capsys):
    rc, rep = _profile(bundle, write_profile(tmp_path), tmp_path,
                       "--trace", str(tmp_path / "trace.json"))
    out = capsys.readouterr().out
    assert rc == 0, out
    assert rep["schema"] == "dsdrive-edge-profile-report" and rep["version"] == 1
    assert rep["ticks"]["measured"] == 25 and rep["ticks"]["warmup_excluded"] == 2
    for stage in ("encoder", "backbone", "plan_heads", "reason"):
        s = rep["stages"][stage]
        assert s["calls"] > 0 and s["flops"] > 0
        assert set(s["ms"]) >= {"p50", "p90", "p99", "p99.9", "max"}
        assert s["ms"]["p50"] <= s["ms"]["p99"] <= s["ms"]["max"]
    assert rep["reasoning"]["answers"] >= 1 and rep["reasoning"]["tokens_per_s"] > 0
    assert {t["name"] for t in rep["targets"]} == {"planning p99", "peak resident memory",
                                                  "reasoning answer latency"}
    assert all(t["passed"] for t in rep["targets"]) and rep["passed"]
    assert "## Targets" in out and "PASS" in out
    trace = json.loads((tmp_path / "trace.json").read_text())
    names = {e.get("name") for e in trace["traceEvents"]}
    assert {"encode", "backbone", "plan"} <= names
    assert any(n and n.startswith("reason:") for n in names)
    for e in trace["traceEvents"]:
        if e["ph"] == "X":
            assert {"ts", "dur", "pid", "tid", "name"} <= set(e)


def test_impossible_deadline_exit_1(bundle, tmp_path, capsys):
    rc, rep = _profile(bundle, write_profile(tmp_path, planning_deadline_ms_p99=0.001),
                       tmp_path)
    assert rc == 1
    plan = next(t for t in rep["targets"] if t["name"] == "planning p99")
    assert not plan["passed"] and plan["margin"] < 0
    assert "FAIL" in capsys.readouterr().out


def test_too_small_memory_budget_exit_1(bundle, tmp_path):
    rc, rep = _profile(bundle, write_profile(tmp_path, memory_budget_mb=1), tmp_path)
    assert rc == 1
    mem = next(t for t in rep["targets"] if t["name"] == "peak resident memory")
    assert not mem["passed"]


def test_malformed_profile_one_line_exit_2(bundle, tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[loop\ntick_hz = 2\n")
    rc = main(["profile", "--profile", str(bad), "--bundle", str(bundle)])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "bad.toml" in err


def test_usage_errors_exit_2(bundle, tmp_path, capsys):
    assert main(["profile", "--bundle", str(bundle)]) == 2          # --profile missing
    assert main(["profile", "--profile", "no-such-device", "--bundle", str(bundle)]) == 2
    assert main(["profile", "--profile", "cpu-2core", "--bundle", str(tmp_path / "nope")]) == 2
    assert main(["profile", "--profile", "cpu-2core", "--bundle", str(bundle),
                 "--ticks", "0"]) == 2
    assert "Traceback" not in capsys.readouterr().err


def test_missing_default_bundle_names_the_command(capsys):
    assert main(["profile", "--profile", "cpu-2core"]) == 2
    assert "dsdrive-edge quantize" in capsys.readouterr().err
