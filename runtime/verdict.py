"""Targets, verdicts and the roofline projection (no torch).

A `Target` is one figure held against one limit: planning p99 against the deadline,
peak resident memory against the budget, answer latency against the reasoning target.

- **At the limit passes.** `bound='max'` passes when measured <= limit, `bound='min'`
  when measured >= limit; no tolerance is added (a projected 50.0000001 ms fails a 50 ms
  deadline).
- **Margin** is the headroom in the target's unit, positive when it holds: limit -
  measured for 'max', measured - limit for 'min'. `margin_pct` is margin / |limit| * 100
  (None when the limit is 0, e.g. "0 deadline misses").
- **Verified versus projected.** `kind='verified'` means the figure was measured on the
  profile's device; `kind='projected'` means it was computed (e.g. `project_time_ms`)
  because this host is not the device. A projected figure is checked against its limit
  like any other, so a projected failure fails the run, but its verdict is labelled
  projected and never counts as verified: `overall()` says "pass (verified)" only when
  every target passed on measured figures.
- **Not measured** (`measured=None`, e.g. no reasoning answer completed) fails: a target
  cannot hold on a figure nobody has.

`project(cost, device, projection, precision)` is a roofline (its docstring gives the
formula): a model, not a measurement. It knows nothing of caches, fusion failures,
host-device copies or scheduling, and the efficiency factors are stated assumptions in
the profile.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterable

from runtime.flops import GraphCost
from runtime.profiles import Device, Projection

KINDS = ("verified", "projected")
BOUNDS = ("max", "min")


@dataclass(frozen=True)
class Target:
    name: str
    measured: float | None
    limit: float
    unit: str
    kind: str = "verified"     # 'verified' (measured on the device) or 'projected'
    bound: str = "max"         # 'max': measured <= limit holds; 'min': measured >= limit holds

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"target {self.name!r}: kind must be one of {KINDS}, got {self.kind!r}")
        if self.bound not in BOUNDS:
            raise ValueError(f"target {self.name!r}: bound must be one of {BOUNDS}, got {self.bound!r}")
        if not math.isfinite(self.limit):
            raise ValueError(f"target {self.name!r}: limit must be finite, got {self.limit}")
        if self.measured is not None and math.isnan(self.measured):
            raise ValueError(f"target {self.name!r}: measured is NaN (use None for not measured)")


@dataclass(frozen=True)
class Verdict:
    target: Target
    passed: bool
    margin: float | None       # headroom in target.unit; >= 0 exactly when passed
    margin_pct: float | None   # margin / |limit| * 100

    @property
    def status(self) -> str:
        return "pass" if self.passed else "fail"

    @property
    def verified(self) -> bool:
        """Passed on a figure measured on the device."""
        return self.passed and self.target.kind == "verified"

    @property
    def label(self) -> str:
        if self.target.measured is None:
            return "FAIL (not measured)"
        return f"{self.status.upper()} ({self.target.kind})"

    def to_dict(self) -> dict:
        t = self.target
        return {"name": t.name, "measured": t.measured, "limit": t.limit, "unit": t.unit,
                "kind": t.kind, "bound": t.bound, "status": self.status, "passed": self.passed,
                "margin": self.margin, "margin_pct": self.margin_pct, "label": self.label}


def judge(t: Target) -> Verdict:
    if t.measured is None:
        return Verdict(t, False, None, None)
    margin = t.limit - t.measured if t.bound == "max" else t.measured - t.limit
    pct = margin / abs(t.limit) * 100.0 if t.limit != 0 else None
    return Verdict(t, margin >= 0, margin, pct)


def check(targets: Iterable[Target]) -> list[Verdict]:
    """One verdict per target, in order."""
    return [judge(t) for t in targets]


def all_hold(verdicts: Iterable[Verdict]) -> bool:
    """Every target holds, projected ones included (the profiler's exit 0)."""
    return all(v.passed for v in verdicts)


def overall(verdicts: Iterable[Verdict]) -> str:
    """'pass (verified)', 'pass (k of n projected)' or 'fail (k of n targets)'."""
    vs = list(verdicts)
    failed = [v for v in vs if not v.passed]
    if failed:
        return f"fail ({len(failed)} of {len(vs)} targets)"
    projected = sum(v.target.kind == "projected" for v in vs)
    return f"pass ({projected} of {len(vs)} projected)" if projected else "pass (verified)"


# ---- roofline projection ---------------------------------------------------------------

@dataclass(frozen=True)
class ProjectedTime:
    ms: float             # max(compute_ms, memory_ms) + overhead_ms
    compute_ms: float
    memory_ms: float
    overhead_ms: float

    @property
    def bound(self) -> str:
        """What limits the stage: 'compute' or 'memory'."""
        return "compute" if self.compute_ms >= self.memory_ms else "memory"


def _peak(device: Device, projection: Projection, precision: str) -> float:
    """Reachable ops/s at `precision`: device peak times the stated efficiency."""
    if precision not in projection.compute_efficiency:
        raise ValueError(f"no efficiency for precision {precision!r}; "
                         f"known: {', '.join(projection.compute_efficiency)}")
    engine = projection.int4_compute if precision == "int4" else precision
    return device.peak_ops_per_s(engine) * projection.compute_efficiency[precision]


def project(cost: GraphCost, device: Device, projection: Projection,
            precision: str | None = None) -> ProjectedTime:
    """Roofline time of one run of a graph on `device`.

    compute = sum over precisions p of flops_p / (peak_p * compute_efficiency[p]);
    memory = bytes_moved / (bandwidth * bandwidth_efficiency);
    time = max(compute, memory) + node_count * node_overhead_us.
    `precision` None uses the cost's own split (flops_by_precision); a precision name
    counts every flop at that precision. int4 work runs at the peak named by
    projection.int4_compute, with the int4 efficiency.
    """
    split = dict(cost.flops_by_precision) if precision is None else {precision: cost.flops}
    if precision is None and sum(split.values()) != cost.flops:
        split["fp32"] = split.get("fp32", 0) + cost.flops - sum(split.values())
    compute_s = sum(f / _peak(device, projection, p) for p, f in split.items() if f)
    memory_s = cost.bytes_moved / (device.bandwidth_gbs * 1e9 * projection.bandwidth_efficiency)
    overhead_s = cost.node_count * projection.node_overhead_us * 1e-6
    return ProjectedTime(ms=(max(compute_s, memory_s) + overhead_s) * 1e3,
                         compute_ms=compute_s * 1e3, memory_ms=memory_s * 1e3,
                         overhead_ms=overhead_s * 1e3)


def project_time_ms(cost: GraphCost, device: Device, projection: Projection,
                    precision: str | None = None) -> float:
    """project(...).ms: the roofline time in ms (see `project`)."""
    return project(cost, device, projection, precision).ms


def achieved(cost: GraphCost, time_ms: float, device: Device, projection: Projection) -> dict:
    """What a measured run reached against the device's peaks (not the efficiencies).

    flops_per_s and bytes_per_s are the counted work over the time; compute_use is the
    fraction of the time the counted flops would need at the raw peaks (precision by
    precision), bandwidth_use the same for bytes_moved: 1.0 means at the roofline.
    """
    if time_ms <= 0:
        raise ValueError(f"time_ms must be > 0, got {time_ms}")
    t = time_ms * 1e-3
    at_peak = sum(f / device.peak_ops_per_s(projection.int4_compute if p == "int4" else p)
                  for p, f in cost.flops_by_precision.items())
    return {"flops_per_s": cost.flops / t, "bytes_per_s": cost.bytes_moved / t,
            "compute_use": at_peak / t,
            "bandwidth_use": cost.bytes_moved / (device.bandwidth_gbs * 1e9) / t}
