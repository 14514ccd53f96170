"""A loaded host's allowance on a profile's times: measured, printed, never the profile.

CI times the default bundle against a profile on a shared machine, and that machine's
speed moves with its neighbours' work (the 2-core AVX2 host of 2026-12-16: the same
bundle's encoder took 1.24 s a frame in the afternoon, 2.06 s in the evening, and a numpy
GEMM halved alike). A profile states what the device must do, so it is never loosened;
instead `measure(reference)` times a GEMM probe on this host now, and the gate holds the
run to the profile's times x factor, with factor = reference / probe (the probe figure of
a quiet host of the class over this host's), at least 1 (a fast host gets no credit) and
at most MAX_FACTOR (past that the host is too loaded to time: AllowanceError). The speed
can change within minutes, so the gate probes before and after the ticks
(`Allowance.then`) and holds the figures to the slower of the two.
`scaled(profile, factor)` is the profile for this run: tick period, planning deadline and
answer latency times factor; budgets, threads and everything else as written.
"""
from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass

import numpy as np

PROBE_N = 1024            # fp32 [N, N] @ [N, N]: 2.1 GFLOP a call, ~50 ms on 2 AVX2 cores
PROBE_S = 1.0             # s of calls after one warm-up call; the median call counts
MAX_FACTOR = 3.0


class AllowanceError(ValueError):
    """The host is too loaded (or the reference is unusable) to time a profile on."""


@dataclass(frozen=True)
class Allowance:
    factor: float             # >= 1: the profile's times are held x this for this run
    probe_gflops: float       # this host, now
    reference_gflops: float   # a quiet host of the class
    probes_gflops: tuple = ()  # every probe of this run, in order (probe_gflops: the slowest)

    def line(self) -> str:
        runs = " then ".join(f"{g:.1f}" for g in self.probes_gflops) or f"{self.probe_gflops:.1f}"
        return (f"loaded-host allowance x{self.factor:.2f}: a {PROBE_N}^3 fp32 GEMM probe ran at "
                f"{runs} GFLOP/s here, {self.reference_gflops:.1f} on a quiet host of this "
                f"class; this run's tick period, planning deadline and answer latency are the "
                f"profile's x{self.factor:.2f} (the profile is unchanged)")

    def then(self, probe=None) -> "Allowance":
        """Probe again (after the ticks): the allowance of the slower of all probes."""
        later = measure(self.reference_gflops, probe)
        probes = (self.probes_gflops or (self.probe_gflops,)) + (later.probe_gflops,)
        slow = later if later.factor > self.factor else self
        return Allowance(slow.factor, slow.probe_gflops, self.reference_gflops, probes)

    def to_dict(self) -> dict:
        return {**dataclasses.asdict(self), "probes_gflops": list(self.probes_gflops)}


def probe_gflops(seconds: float = PROBE_S, n: int = PROBE_N) -> float:
    """Median fp32 GEMM throughput of this process's BLAS threads (GFLOP/s)."""
    rng = np.random.default_rng(0)
    a = rng.standard_normal((n, n), dtype=np.float32)
    b = rng.standard_normal((n, n), dtype=np.float32)
    a @ b                                           # thread pool and caches warm
    times, t0 = [], time.perf_counter()
    while time.perf_counter() - t0 < seconds or len(times) < 3:
        t = time.perf_counter()
        a @ b
        times.append(time.perf_counter() - t)
    return 2.0 * n ** 3 / float(np.median(times)) / 1e9


def measure(reference_gflops: float, probe=None) -> Allowance:
    """The allowance for this host now (AllowanceError past MAX_FACTOR)."""
    if not (math.isfinite(reference_gflops) and 0 < reference_gflops <= 1e6):
        raise AllowanceError(f"the reference must be a GFLOP/s figure in (0, 1e6], got "
                             f"{reference_gflops!r}")
    got = (probe or probe_gflops)()
    factor = max(1.0, reference_gflops / got)
    if factor > MAX_FACTOR:
        raise AllowanceError(f"this host is too loaded to time a profile on: the GEMM probe runs "
                             f"at {got:.1f} GFLOP/s, {factor:.1f}x slower than the "
                             f"{reference_gflops:g} of a quiet host (at most x{MAX_FACTOR:g})")
    return Allowance(round(factor, 3), got, reference_gflops, (got,))


def scaled(profile, factor: float):
    """The profile with its times x factor (tick period, deadline, answer latency)."""
    lp = profile.loop
    return dataclasses.replace(profile, loop=dataclasses.replace(
        lp, tick_hz=lp.tick_hz / factor,
        planning_deadline_ms_p99=lp.planning_deadline_ms_p99 * factor,
        reasoning_answer_s=lp.reasoning_answer_s * factor))
