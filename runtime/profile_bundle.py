"""`profile` as one library call: the run loop on a bundle, measured and verified against
a profile. No torch; counting the graphs needs the `onnx` package.

`profile_bundle(request, open_source, log)` returns a ProfileResult: the JSON report, its
table, and the outputs whose write failed at the end. Anything refused before the first
tick (an output path, the profile, the bundle, the host too loaded to time) raises
SetupError, one line.
"""
from __future__ import annotations

import importlib.util
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from runtime.prepare import DeviceRequest, SetupError
from runtime.stats import MAX_PROFILED_TICKS


@dataclass(frozen=True)
class ProfileRequest(DeviceRequest):
    ticks: int = 60                   # measured after the warm-up ticks
    warmup_ticks: int = 3
    allowance_reference: float | None = None   # GFLOP/s of a quiet host of the class
    report: str | None = None         # JSON report file
    trace: str | None = None          # Chrome/Perfetto trace file
    plots: str | None = None          # PREFIX of PREFIX.hist.png, PREFIX.timeline.png

    def outputs(self) -> dict[str, list[Path]]:
        """option -> the files it writes."""
        out = {}
        if self.report:
            out["--report"] = [Path(self.report)]
        if self.trace:
            out["--trace"] = [Path(self.trace)]
        if self.plots:
            out["--plots"] = [Path(self.plots + ".hist.png"), Path(self.plots + ".timeline.png")]
        return out


@dataclass(frozen=True)
class ProfileResult:
    report: dict
    table: str                        # the markdown table, then the allowance line if any
    failed: tuple[str, ...] = field(default=())   # "--report FILE: write failed (...)"

    @property
    def passed(self) -> bool:
        return bool(self.report["passed"])


def profile_bundle(req: ProfileRequest, open_source, log: Callable[[str], None]) -> ProfileResult:
    """Check every output, prepare (runtime.prepare), probe the allowance, count the
    graphs, warm up, tick, report. log(line): progress, kept off the report's stream."""
    from edge.paths import command_inputs, outputs_problem
    from runtime.prepare import prepare
    from runtime.profiler import count_stages
    if not 1 <= req.ticks <= MAX_PROFILED_TICKS or not 0 <= req.warmup_ticks <= MAX_PROFILED_TICKS:
        raise SetupError(f"--ticks must be in 1..{MAX_PROFILED_TICKS} and --warmup-ticks in "
                         f"0..{MAX_PROFILED_TICKS}, got {req.ticks} and {req.warmup_ticks}")
    outputs = req.outputs()             # every output, before the bundle or any tick
    problem = outputs_problem(outputs, command_inputs(req.bundle, req.profile, req.source))
    if not problem and "--plots" in outputs and importlib.util.find_spec("matplotlib") is None:
        problem = "--plots needs matplotlib (pip install matplotlib)"
    if problem:
        raise SetupError(problem)
    p = prepare(req.profile, req.bundle, req.source, open_source)
    allowance, written = None, p.profile
    if req.allowance_reference is not None:
        from runtime.allowance import AllowanceError, measure, scaled
        try:
            allowance = measure(req.allowance_reference)
        except AllowanceError as e:
            raise SetupError(str(e)) from None
        p.profile = scaled(p.profile, allowance.factor)
    try:
        costs = count_stages(p.bundle)
    except (ImportError, ValueError, OSError) as e:
        raise SetupError(f"cannot count the bundle's graphs: {e}") from None
    from runtime.prepare import host_note
    for line in (p.profile_why, *(f"note: {n}" for n in p.stages.notes), host_note(p.profile),
                 allowance and allowance.line()):
        if line:
            log(line)
    return _measure(req, p, costs, log, (allowance, written))


def _measure(req: ProfileRequest, p, costs, log, held) -> ProfileResult:
    """held: (the allowance measured before the ticks or None, the profile as written)."""
    from runtime.loop import LoopOptions, build_loop
    from runtime.memory import MemoryBudgetError
    from runtime.profiler import Collector, build_report, markdown
    collector = Collector(warmup_ticks=req.warmup_ticks)
    loop = build_loop(p.bundle, p.profile, p.stages, p.source, p.tokenizer,
                      LoopOptions(reasoning=req.reasoning, frame_feed=True, observers=(collector,)))
    failed: list[str] = []              # output failures: reported after the table
    try:
        trace = _open_trace(req, loop)
        try:
            log(f"warming up {p.bundle_dir} ...")
            try:
                start = loop.start(check_memory=False)
            except MemoryBudgetError as e:  # a budget missed in the ticks is a failed target
                raise SetupError(str(e)) from None
            total = req.warmup_ticks + req.ticks
            log(f"profiling {total} ticks at {p.profile.loop.tick_hz:g} Hz "
                f"({req.warmup_ticks} warm-up ticks left out) ...")
            try:
                loop.run(ticks=total)
            except KeyboardInterrupt:
                log("interrupted: reporting the ticks measured so far")
        finally:                        # the trace is closed however the ticks ended
            _close_trace(req, trace, failed)
    finally:
        loop.close()
    allowance, profile = _after_probe(held, p.profile, failed)
    report = build_report(profile, p.bundle, collector, costs, start, p.stages.backends,
                          p.stages.openvino_precision)
    report["allowance"] = None if allowance is None else allowance.to_dict()
    table = markdown(report) + ("" if allowance is None else f"\n\n{allowance.line()}")
    _write_outputs(req, report, collector, log, failed)
    return ProfileResult(report, table, tuple(failed))


def _open_trace(req: ProfileRequest, loop):
    """(TraceWriter, its observer) added to the loop, or None without --trace."""
    if not req.trace:
        return None
    from runtime.trace import TraceObserver, TraceWriter
    try:
        writer = TraceWriter(req.trace)
    except OSError as e:
        raise SetupError(f"--trace {req.trace}: {e.strerror or e}") from None
    observer = TraceObserver(writer)
    loop.add_observer(observer)
    return writer, observer


def _close_trace(req: ProfileRequest, trace, failed: list) -> None:
    if trace is None:
        return
    writer, observer = trace
    try:
        writer.close()
    except OSError as e:
        observer.error = observer.error or e
    if observer.error is not None:
        failed.append(f"--trace {req.trace}: write failed "
                      f"({observer.error.strerror or observer.error})")


def _write_outputs(req: ProfileRequest, report: dict, collector, log, failed: list) -> None:
    from runtime.profiler import write_plots
    if req.report:
        try:
            Path(req.report).write_text(json.dumps(report, indent=2, default=float))
        except OSError as e:
            failed.append(f"--report {req.report}: write failed ({e.strerror or e})")
    if req.plots:
        try:
            for path in write_plots(report, collector, req.plots):
                log(f"wrote {path}")
        except OSError as e:
            failed.append(f"--plots {req.plots}: write failed ({e.strerror or e})")


def _after_probe(held, profile, failed: list):
    """With an allowance: probe again after the ticks and hold the figures to the slower
    of the two probes (the profile as written x that factor). Returns (allowance, profile)."""
    allowance, written = held
    if allowance is None:
        return None, profile
    from runtime.allowance import AllowanceError, scaled
    try:
        allowance = allowance.then()
    except AllowanceError as e:        # the host got too loaded to time during the run
        failed.append(str(e))
    return allowance, scaled(written, allowance.factor)
