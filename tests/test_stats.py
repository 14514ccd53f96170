"""Latency statistics agree with numpy, the ring never grows, and the one tick aggregator
(TickStats: the run summary, the profiler) holds fixed memory however long the run."""
from __future__ import annotations

import numpy as np
import pytest

from runtime.stats import RollingStats, percentiles, summarize


@pytest.mark.parametrize("n", [1, 2, 3, 10, 999, 5000])
def test_percentiles_match_numpy(n):
    rng = np.random.default_rng(n)
    x = rng.lognormal(3.0, 0.5, size=n)
    ps = (0, 1, 50, 90, 99, 99.9, 100)
    got = percentiles(x.tolist(), ps)
    assert list(got) == list(ps)
    np.testing.assert_allclose([got[p] for p in ps], np.percentile(x, ps), rtol=0, atol=1e-12)


def test_one_value_is_every_percentile():
    assert percentiles([7.5]) == {50: 7.5, 90: 7.5, 99: 7.5, 99.9: 7.5}


def test_linear_interpolation_by_hand():
    # ranks p/100 * (n - 1) over [10, 20, 30, 40]: p50 -> 1.5 -> 25, p90 -> 2.7 -> 37
    got = percentiles([40, 10, 30, 20], (50, 90))
    assert got[50] == pytest.approx(25.0) and got[90] == pytest.approx(37.0)


def test_bad_samples():
    with pytest.raises(ValueError, match="empty"):
        percentiles([])
    with pytest.raises(ValueError, match="NaN"):
        percentiles([1.0, float("nan")])
    with pytest.raises(ValueError, match=r"\[0, 100\]"):
        percentiles([1.0], (101,))


def test_summarize():
    x = np.arange(1, 1001, dtype=float)
    s = summarize(x)
    assert s["count"] == 1000 and s["max"] == 1000 and s["min"] == 1 and s["mean"] == 500.5
    for k, p in (("p50", 50), ("p90", 90), ("p99", 99), ("p99.9", 99.9)):
        assert s[k] == pytest.approx(np.percentile(x, p))
    empty = summarize([])
    assert empty["count"] == 0 and empty["p99"] is None and empty["max"] is None


def test_rolling_stats_preallocated_ring():
    r = RollingStats(4)
    buf = r._buf
    with pytest.raises(ValueError):
        r.last()
    for v in [1, 2, 3, 4, 5, 6]:
        r.add(v)
    assert r._buf is buf and r._buf.shape == (4,)        # never reallocated or grown
    assert len(r) == 4 and r.seen == 6 and r.last() == 6
    assert r.values().tolist() == [3, 4, 5, 6]             # oldest first
    assert r.window_max() == 6 and r.total_max == 6 and r.total_min == 1
    assert r.total_mean == pytest.approx(3.5)
    assert r.percentile(50) == pytest.approx(4.5)
    s = r.summary()
    assert s["count"] == 4 and s["seen"] == 6 and s["max"] == 6
    with pytest.raises(ValueError):
        r.add(float("nan"))
    r.clear()
    assert len(r) == 0 and r.seen == 0 and r.total_mean is None
    with pytest.raises(ValueError):
        RollingStats(0)


def test_rolling_stats_partial_fill():
    r = RollingStats(100)
    for v in (3.0, 1.0, 2.0):
        r.add(v)
    assert r.values().tolist() == [3.0, 1.0, 2.0]
    assert r.percentile(50) == 2.0


def test_loop_summary_holds_a_fixed_window_and_keeps_the_all_time_worst_case():
    from runtime.records import TickRecord
    from runtime.summary import Summary
    s = Summary(planning_window=100)
    ring = s.planning_ms._buf
    for i in range(1000):                       # one 900 ms outlier early, then 10..19 ms
        s.add(TickRecord(tick=i, t_sched=0.0, t_start=0.0,
                         latency_ms=900.0 if i == 3 else 10.0 + i % 10))
    p = s.planning_stats()
    assert s.planning_ms._buf is ring and ring.shape == (100,)   # never reallocated
    assert p["max"] == 900.0                                       # every tick
    assert p["p50"] == pytest.approx(np.percentile([10.0 + i % 10 for i in range(900, 1000)], 50))
    assert s.to_dict()["planning_ms"] == p and s.to_dict()["ticks_per_answer"] is None


def _rec(i: int, **kw):
    from runtime.records import ReasonEvent, TickRecord
    from edge.contract import ReasonEventKind, Span, TickAction
    spans = [(Span.ENCODE, 0.0, 0.020), (Span.reason("decode"), 0.030, 0.034)]
    events = [ReasonEvent(ReasonEventKind.ANSWER, i, tokens=8, ticks=1 + i % 3, compute_ms=4.0)]
    return TickRecord(tick=i, t_sched=0.0, t_start=0.0, latency_ms=20.0 + i % 7,
                      action=TickAction.HOLD if i % 10 == 9 else TickAction.PLAN,
                      spans=spans, events=events if i % 5 == 0 else [],
                      rss_mb=100.0 + (i == 12), **kw)


def test_tick_stats_leave_out_the_warm_up_and_keep_fixed_rings():
    from runtime.profiler import Collector
    from runtime.stats import TickStats
    s = TickStats(warmup_ticks=3, planning_window=16, span_window=8, answer_window=4)
    rings = [s.planning_ms._buf, s.answer_ticks._buf, *(r._buf for r in s.span_ms.values())]
    for i in range(200):
        s(_rec(i))
    assert s.ticks_seen == 200 and s.ticks == 197
    assert s.held == sum(1 for i in range(3, 200) if i % 10 == 9) and s.planned == 197 - s.held
    assert s.answers == len(range(5, 200, 5)) and s.tokens == 8 * s.answers
    assert s.answer_compute_ms == 4.0 * s.answers
    assert s.rss_first_mb == 100.0 and s.rss_peak_mb == 101.0 and s.rss_last_mb == 100.0
    spans = s.spans()
    assert set(spans) == {"encode", "reason:decode"} and spans["encode"].seen == 197
    assert spans["encode"].values() == pytest.approx([20.0] * 8)        # the last 8 calls
    assert s.planning_ms.total_max == 26.0 and len(s.planning_ms) == 16
    assert all(a is b for a, b in zip(rings, [s.planning_ms._buf, s.answer_ticks._buf,
                                              *(r._buf for r in s.span_ms.values())]))
    assert Collector(warmup_ticks=2).span_ms and not TickStats().span_ms   # the summary keeps none
