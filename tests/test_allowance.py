"""The loaded-host allowance: measured from a probe, printed, applied to this run's times
only, refused past MAX_FACTOR; the profile itself is never changed."""
import math

import pytest

from runtime.allowance import MAX_FACTOR, AllowanceError, measure, probe_gflops, scaled
from runtime.profiles import load_profile
from tests.test_profile_cli import _profile, write_profile


def test_factor_is_reference_over_probe_and_never_below_one():
    assert measure(80.0, probe=lambda: 40.0).factor == 2.0
    assert measure(80.0, probe=lambda: 160.0).factor == 1.0      # a fast host gets no credit
    a = measure(80.0, probe=lambda: 64.0)
    assert a.factor == 1.25 and "x1.25" in a.line() and "64.0 GFLOP/s" in a.line()


def test_a_host_past_the_limit_or_a_bad_reference_is_refused():
    with pytest.raises(AllowanceError, match="too loaded"):
        measure(80.0, probe=lambda: 80.0 / (MAX_FACTOR + 0.1))
    for bad in (math.nan, math.inf, 0.0, -5.0, 1e7):
        with pytest.raises(AllowanceError, match="reference"):
            measure(bad, probe=lambda: 50.0)


def test_scaled_stretches_only_the_times():
    p = load_profile("cpu-2core")
    s = scaled(p, 1.5)
    assert s.loop.tick_period_ms == pytest.approx(p.loop.tick_period_ms * 1.5)
    assert s.loop.planning_deadline_ms_p99 == p.loop.planning_deadline_ms_p99 * 1.5
    assert s.loop.reasoning_answer_s == p.loop.reasoning_answer_s * 1.5
    assert (s.loop.memory_budget_mb, s.runtime, s.device) == (p.loop.memory_budget_mb, p.runtime, p.device)
    assert load_profile("cpu-2core") == p                      # the shipped profile as written


def test_the_probe_measures_something():
    assert 0.1 < probe_gflops(seconds=0.05, n=128) < 1e5


def test_profile_prints_and_records_the_allowance(bundle, tmp_path, capsys, monkeypatch):
    """A probe at half the reference: the run is held to twice the profile's deadline,
    the line says so, the report records it; the exit code follows the scaled targets."""
    monkeypatch.setattr("runtime.allowance.probe_gflops", lambda: 40.0)
    prof = write_profile(tmp_path)
    rc, rep = _profile(bundle, prof, tmp_path, "--allowance-reference", "80")
    out = capsys.readouterr()
    assert rc == (0 if rep["passed"] else 1), out.out     # a loaded test host may miss
    assert "loaded-host allowance x2.00" in out.out and "loaded-host allowance x2.00" in out.err
    assert rep["allowance"] == {"factor": 2.0, "probe_gflops": 40.0, "reference_gflops": 80.0,
                                "probes_gflops": [40.0, 40.0]}
    deadline = next(t for t in rep["targets"] if t["name"] == "planning p99")["limit"]
    assert deadline == 2 * 250.0


def test_profile_refuses_a_host_too_loaded_to_time(bundle, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr("runtime.allowance.probe_gflops", lambda: 10.0)
    rc, rep = _profile(bundle, write_profile(tmp_path), tmp_path, "--allowance-reference", "80")
    err = capsys.readouterr().err
    assert rc == 2 and rep == {} and "too loaded" in err and len(err.strip().splitlines()) == 1


def test_a_host_that_slows_during_the_run_is_held_to_the_slower_probe(bundle, tmp_path, capsys,
                                                                        monkeypatch):
    """The probe before the ticks says x1.25, the one after x2: the targets are the
    profile's x2 and both probes are in the report and the printed line."""
    speeds = iter([64.0, 40.0])
    monkeypatch.setattr("runtime.allowance.probe_gflops", lambda: next(speeds))
    rc, rep = _profile(bundle, write_profile(tmp_path), tmp_path, "--allowance-reference", "80")
    out = capsys.readouterr().out
    assert rc == (0 if rep["passed"] else 1), out
    assert rep["allowance"]["factor"] == 2.0 and rep["allowance"]["probes_gflops"] == [64.0, 40.0]
    assert "64.0 then 40.0 GFLOP/s" in out
    deadline = next(t for t in rep["targets"] if t["name"] == "planning p99")["limit"]
    assert deadline == 2 * 250.0


def test_then_keeps_the_slower_probe():
    a = measure(80.0, probe=lambda: 40.0).then(probe=lambda: 64.0)
    assert (a.factor, a.probe_gflops, a.probes_gflops) == (2.0, 40.0, (40.0, 64.0))
