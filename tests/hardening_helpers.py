"""Shared by tests/test_hardening_*.py (the matrix of docs/hardening.md).

`hloop` builds the real Loop over FakeStages on a FakeClock (or whatever stages and
clock a row needs) with its ticks written through the CLI's own `--log` writer, and
`drive` runs it over a frame sequence and returns the records and the parsed log lines.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

from runtime.loop import Loop, LoopOptions
from runtime.testing import FakeClock
from runtime.console import JsonLog
from runtime.testing import FakeStages, FaultyStages
from tests.test_loop import CFG, cheap_preprocess, fixed_rss, profile

COSTS = {"encode": 0.02, "backbone": 0.005, "plan": 0.001, "reason_step": 0.004}   # s


class OpenFile:
    """Unpickling creates `marker` through builtins.open (what a hostile pickle would do)."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def fake_stages(clock: FakeClock, **kw) -> FakeStages:
    return FakeStages(CFG, cost_s=kw.pop("cost_s", COSTS), advance=clock.advance, **kw)


def hloop(source, stages=None, clock=None, prof=None, preprocess=cheap_preprocess,
          start: bool = True, **kw) -> Loop:
    """The real Loop; FakeStages with tick costs on a FakeClock unless told otherwise."""
    clock = clock or FakeClock(10.0)
    st = stages or fake_stages(clock)
    fake = st.inner if isinstance(st, FaultyStages) else st
    options = LoopOptions(clock=clock, sleep=clock.sleep if isinstance(clock, FakeClock) else time.sleep,
                          preprocess=preprocess, rss=kw.pop("rss", fixed_rss),
                          observers=tuple(kw.pop("observers", ())), **kw)
    loop = Loop(st, source, prof or profile(), cfg=CFG, tokenizer=fake.tokenizer,
                embeddings=fake.embeddings, options=options)
    if start:
        loop.start(check_memory=False)
    return loop


class Logged:
    """The loop's ticks as `run --log FILE` writes them (runtime.console.JsonLog)."""

    def __init__(self, loop: Loop, path: Path):
        self.path = path
        self.log = JsonLog(str(path))
        loop.add_observer(self.log)

    def rows(self) -> list[dict]:
        self.log.f.flush()
        return [json.loads(line) for line in self.path.read_text().splitlines()]


def drive(loop: Loop, n: int, log_path: Path):
    """n ticks (fewer if the source ends) -> (records, --log rows)."""
    logged = Logged(loop, log_path)
    recs = []
    for _ in range(n):
        rec = loop.tick()
        if rec is None:
            break
        recs.append(rec)
    rows = logged.rows()
    logged.log.close()
    return recs, rows


def assert_every_tick_controls(recs, rows) -> None:
    """Every tick published a control, and the log has one line with it per tick."""
    assert len(rows) == len(recs)
    for rec, row in zip(recs, rows):
        assert rec.controls is not None and rec.action in ("plan", "hold", "safe_stop")
        assert set(row["controls"]) == {"steer", "throttle", "brake"}
        assert row["action"] == rec.action and row["fault"] == rec.fault
