"""`run` as one library call: the real-time loop on a bundle with its console. No torch.

`run_bundle(request, open_source, out, signals)` loads and verifies, warms up, then ticks
until the request's --ticks / --seconds, the source's end or a signal (`signals`, a
runtime.console.SignalStop: the tick in progress completes), then writes the summary.
Anything refused before the first tick raises SetupError, one line; a failure of the loop
itself is returned as one line (the loop handles stage and frame faults).

Outputs never stop the controls: a --log write that fails (a full disk) or a stdout that
closes (`| head`) or fills is a counted warning in the summary, and the loop goes on.
"""
from __future__ import annotations

import contextlib
from dataclasses import dataclass

from runtime.console import JsonLog, Out, SignalStop, StatusLine
from runtime.prepare import DeviceRequest, SetupError


@dataclass(frozen=True)
class RunRequest(DeviceRequest):
    ticks: int | None = None
    seconds: float | None = None
    log: str | None = None            # one JSON line per tick
    quiet: bool = False               # the summary only


def run_bundle(req: RunRequest, open_source, out: Out, signals: SignalStop) -> str | None:
    """None when the loop ran to its end, else why it failed (one line)."""
    from edge.paths import command_inputs, output_problem
    from runtime.loop import LoopOptions, build_loop, stop_problem
    from runtime.prepare import describe, host_note, memory_line, prepare
    say = (lambda *a: None) if req.quiet else out.say
    problem = stop_problem(req.ticks, req.seconds)
    if not problem and req.log:         # not the bundle nor any input: truncating a
        problem = output_problem(       # bundle file under the running loop gave SIGBUS
            "--log", req.log, command_inputs(req.bundle, req.profile, req.source))
    if problem:
        raise SetupError(problem)
    p = prepare(req.profile, req.bundle, req.source, open_source)
    note = host_note(p.profile)
    for line in (p.profile_why, describe(p), *(f"note: {n}" for n in p.stages.notes), note):
        if line:
            say(line)
    status = StatusLine(out, p.profile.loop.tick_hz, p.bundle.config.reasoning.max_new_tokens,
                        quiet=req.quiet)
    try:
        loop = build_loop(p.bundle, p.profile, p.stages, p.source, p.tokenizer,
                          LoopOptions(reasoning=req.reasoning, frame_feed=True,
                                      observers=(status,)))
    except (MemoryError, RuntimeError) as e:    # "can't start new thread" under ulimit -v
        if not isinstance(e, MemoryError) and "thread" not in str(e):
            raise
        raise SetupError(f"{e}; {memory_line(p.bundle_dir)}") from None
    signals.attach(loop)
    try:
        return _ticks(req, loop, p.profile, status, out, note)
    finally:
        loop.close()


def _ticks(req: RunRequest, loop, profile, status: StatusLine, out: Out, note) -> str | None:
    from runtime.memory import MemoryBudgetError
    say = (lambda *a: None) if req.quiet else out.say
    need, budget = loop.memory_need(), profile.loop.memory_budget_mb
    say(f"memory: {need.describe()}; budget {budget:.0f} MB")
    if need.total_mb > budget:
        raise SetupError(f"the bundle needs ~{need.total_mb:.0f} MB before arenas, over the "
                         f"{profile.name} profile's budget of {budget:g} MB")
    try:
        report = loop.start()
    except MemoryBudgetError as e:
        raise SetupError(str(e)) from None
    say(f"warm-up {report.warmup_s:.1f} s; resident {report.rss_after_mb:.0f} MB of "
        f"{budget:.0f} MB; tick {profile.loop.tick_hz:g} Hz, planning deadline "
        f"{profile.loop.planning_deadline_ms_p99:g} ms")
    if not report.first_frame:
        say(f"note: no frame from the source within {loop.options.first_frame_wait_s:g} s; "
            f"ticking with SAFE_STOP until frames arrive")
    log = None
    try:
        if req.log:
            log = JsonLog(req.log)
            loop.add_observer(log)
    except OSError as e:
        raise SetupError(f"--log {req.log}: {e}") from None
    failure = None
    try:
        loop.run(ticks=req.ticks, seconds=req.seconds)
    except KeyboardInterrupt:           # a second signal, or one outside the handler
        _end(status)
        out.say("interrupted")
    except Exception as e:              # the loop itself handles stage and frame faults
        failure = f"failed at tick {loop.summary.ticks}: {type(e).__name__}: {e}"
    finally:
        _end(status)
        if log is not None:
            log.close()
    for line in loop.summary.lines():
        out.say(line)
    if out.lost:
        out.say(f"warning: stdout failed ({out.lost}); status lines after that were dropped")
    if note:
        out.say(f"(times measured on this host, not on a {profile.device.name})")
    return failure


def _end(status: StatusLine) -> None:
    with contextlib.suppress(OSError):
        status.end()
