"""Verdicts at and around each threshold; the roofline projection by hand."""
from __future__ import annotations

import pytest

from runtime.flops import GraphCost
from runtime.profiles import load_profile
from runtime.verdict import (Target, achieved, all_hold, check, overall, project,
                             project_time_ms)


@pytest.mark.parametrize("measured,passed,margin", [
    (49.9, True, 0.1), (50.0, True, 0.0), (50.0000001, False, -1e-7), (75.0, False, -25.0)])
def test_max_target_at_and_around_the_limit(measured, passed, margin):
    [v] = check([Target("planning p99", measured, 50.0, "ms")])
    assert v.passed is passed
    assert v.margin == pytest.approx(margin, abs=1e-12)
    assert v.margin_pct == pytest.approx(margin / 50.0 * 100, abs=1e-9)
    assert v.label == ("PASS (verified)" if passed else "FAIL (verified)")


@pytest.mark.parametrize("measured,passed", [(9.99, False), (10.0, True), (10.01, True)])
def test_min_target_at_and_around_the_limit(measured, passed):
    [v] = check([Target("reasoning tokens/s", measured, 10.0, "tok/s", bound="min")])
    assert v.passed is passed and (v.margin >= 0) is passed


def test_zero_limit_and_not_measured():
    ok, miss, none = check([Target("deadline misses", 0, 0, "ticks"),
                            Target("deadline misses", 1, 0, "ticks"),
                            Target("answer latency", None, 10.0, "s")])
    assert ok.passed and ok.margin == 0 and ok.margin_pct is None
    assert not miss.passed and miss.margin == -1
    assert not none.passed and none.label == "FAIL (not measured)" and none.margin is None


def test_projected_figures_are_judged_but_never_verified():
    vs = check([Target("peak RSS", 500, 600, "MB"),
                Target("planning p99", 40, 50, "ms", kind="projected")])
    assert all_hold(vs) and vs[1].passed and not vs[1].verified and vs[0].verified
    assert vs[1].label == "PASS (projected)"
    assert overall(vs) == "pass (1 of 2 projected)"
    assert overall(vs[:1]) == "pass (verified)"
    failing = check([Target("planning p99", 51, 50, "ms", kind="projected")])
    assert not all_hold(failing) and overall(failing) == "fail (1 of 1 targets)"
    assert failing[0].to_dict()["label"] == "FAIL (projected)"


def test_bad_targets():
    with pytest.raises(ValueError, match="kind"):
        Target("x", 1, 2, "ms", kind="guessed")
    with pytest.raises(ValueError, match="bound"):
        Target("x", 1, 2, "ms", bound="between")
    with pytest.raises(ValueError, match="NaN"):
        Target("x", float("nan"), 2, "ms")


def _cost(flops_by_precision, weight_read, activation, nodes=0):
    return GraphCost(flops=sum(flops_by_precision.values()), weight_bytes=weight_read,
                     activation_bytes=activation, per_op={},
                     flops_by_precision=flops_by_precision, weight_bytes_read=weight_read,
                     node_count=nodes)


def test_roofline_compute_bound_by_hand():
    p = load_profile("orin")
    # 74 GFLOP int8 at (137.5 - 52.5) TOPS x 0.3 = 25.5 TOPS -> 2.902 ms
    cost = _cost({"int8": 74e9}, weight_read=40e6, activation=60e6, nodes=1000)
    t = project(cost, p.device, p.projection)
    assert t.compute_ms == pytest.approx(74e9 / (85e12 * 0.3) * 1e3)
    # 100 MB at 204.8 GB/s x 0.7 -> 0.698 ms; 1000 nodes x 3 us = 3 ms overhead
    assert t.memory_ms == pytest.approx(100e6 / (204.8e9 * 0.7) * 1e3)
    assert t.overhead_ms == pytest.approx(3.0)
    assert t.bound == "compute" and t.ms == pytest.approx(t.compute_ms + 3.0)
    assert project_time_ms(cost, p.device, p.projection) == pytest.approx(t.ms)


def test_roofline_memory_bound_and_precision_override():
    p = load_profile("orin-nano-8gb")
    # a decode step: 0.3 GFLOP fp32 but 300 MB of weights at 68 GB/s x 0.7
    cost = _cost({"fp32": 0.3e9}, weight_read=300e6, activation=0)
    t = project(cost, p.device, p.projection)
    assert t.bound == "memory" and t.ms == pytest.approx(300e6 / (68e9 * 0.7) * 1e3)
    # int4 work runs at the fp16 peak (int4_compute) with the int4 efficiency
    big = _cost({"int4": 1e12}, weight_read=0, activation=0)
    assert project_time_ms(big, p.device, p.projection) == pytest.approx(1e12 / (10e12 * 0.3) * 1e3)
    # forcing a precision counts every flop at it
    assert project_time_ms(big, p.device, p.projection, "fp32") == pytest.approx(
        1e12 / (1.28e12 * 0.5) * 1e3)


def test_achieved_against_peaks():
    p = load_profile("cpu-2core-amx")
    cost = _cost({"fp32": 0.33e12}, weight_read=10e9, activation=0)
    a = achieved(cost, 2000.0, p.device, p.projection)      # 2 s
    assert a["flops_per_s"] == pytest.approx(0.165e12)
    assert a["compute_use"] == pytest.approx(0.5)            # half of the 0.33 TFLOPS peak
    assert a["bandwidth_use"] == pytest.approx(10e9 / 20e9 / 2)
