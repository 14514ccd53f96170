"""`dsdrive-edge run`: the real-time loop on a bundle, with a live status line. No torch.

Exit codes: 0 ok (also after SIGINT / Ctrl-C, SIGTERM or SIGHUP: the tick in progress completes,
then the summary), 2 a usage, profile, bundle, source or memory-budget error (one line, no
traceback), 1 a failure while running.

Outputs never stop the controls: a --log write that fails (a full disk) or a stdout that
closes (`| head`) or fills is a counted warning in the summary, and the loop goes on.
SIGPIPE stays ignored (Python's default), so a closed pipe is an EPIPE error, not a death.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import sys
from pathlib import Path

from cli.args import MAX_RUN_TICKS as MAX_TICKS, count
from edge.contract import ReasonEventKind

DESCRIPTION = ("Run the planning + reasoning loop: plan every tick at the profile's rate, "
               "reason in the time left, publish steer/throttle/brake.")


def add_run_parser(subparsers) -> argparse.ArgumentParser:
    from cli.args import add_device
    p = subparsers.add_parser("run", help="run the real-time loop on a bundle",
                              description=DESCRIPTION)
    add_device(p)
    stop = p.add_mutually_exclusive_group()
    stop.add_argument("--ticks", type=count(1, MAX_TICKS), metavar="N",
                      help=f"stop after N ticks, 1..{MAX_TICKS}")
    stop.add_argument("--seconds", type=float, metavar="S", help="stop after S seconds")
    p.add_argument("--log", metavar="FILE", help="write one JSON line per tick to FILE")
    p.add_argument("--quiet", action="store_true", help="print the summary only")
    return p


class Out:
    """stdout that a closed pipe or a full disk cannot turn into a crash. The first failed
    write is kept (`lost`) and raised once (the loop counts it when the status line is the
    writer); stdout is then pointed at /dev/null, so later writes and the interpreter's
    final flush are quiet. `say` (the header lines, the summary) goes to stderr instead."""

    def __init__(self, stream):
        self.stream = stream
        self.lost: str | None = None

    def isatty(self) -> bool:
        try:
            return self.stream.isatty()
        except (AttributeError, ValueError, OSError):
            return False

    def write(self, text: str) -> None:
        if self.lost is not None:
            return
        try:
            self.stream.write(text)
            self.stream.flush()
        except OSError as e:
            self._lose(e)
            raise

    def flush(self) -> None:            # every write is flushed already
        pass

    def say(self, text: str) -> None:
        """A line that must be seen: on stdout, or on stderr once stdout is lost."""
        try:
            self.write(text + "\n")
        except OSError:
            pass
        if self.lost is not None:
            try:
                print(text, file=sys.stderr, flush=True)
            except OSError:
                pass

    def _lose(self, e: OSError) -> None:
        self.lost = f"{type(e).__name__}: {e}"
        try:                            # the buffered rest would fail again at exit
            fd = self.stream.fileno()
            null = os.open(os.devnull, os.O_WRONLY)
            os.dup2(null, fd)
            os.close(null)
        except (AttributeError, ValueError, OSError):
            pass


class StatusLine:
    """The live view: one line rewritten in place on a TTY, a plain line a second otherwise;
    reasoning answers and new faults printed as they happen."""

    observer_name = "status line"

    def __init__(self, out, tick_hz: float, max_tokens: int, quiet: bool = False):
        self.out, self.quiet, self.max_tokens = out, quiet, max_tokens
        self.tty = hasattr(out, "isatty") and out.isatty()
        self.every = max(1, round(tick_hz))
        self._dirty = False
        self._last_fault: str | None = None

    def __call__(self, rec) -> None:
        if self.quiet:
            return
        if rec.fault and rec.fault != self._last_fault:
            self._print(f"tick {rec.tick}: {rec.action.replace('_', ' ')}: {rec.fault}")
        self._last_fault = rec.fault
        if rec.warning:
            self._print(f"tick {rec.tick}: note: {rec.warning}")
        for e in rec.events:
            if e.kind == ReasonEventKind.ANSWER:
                wp = "" if e.waypoints is None else f"\n  waypoints from the answer: {e.waypoints}"
                text = e.text.strip() or "(no printable text)"
                self._print(f"answer (tick {e.tick}, {e.tokens} tokens over {e.ticks} ticks, "
                            f"{e.detail}):\n  {text}{wp}")
            elif e.kind in (ReasonEventKind.ABORT, ReasonEventKind.FAULT):
                self._print(f"tick {e.tick}: reasoning {e.kind}: {e.detail}")
        line = self.format(rec)
        if self.tty:
            self.out.write("\r" + line + "\x1b[K")
            self.out.flush()
            self._dirty = True
        elif rec.tick % self.every == 0:
            self.out.write(line + "\n")
            self.out.flush()

    def format(self, rec) -> str:
        c = rec.controls
        if any(e.kind == ReasonEventKind.ANSWER for e in rec.events):
            reasoning = "answer done"
        elif rec.reason_tokens or rec.reason_steps:
            reasoning = f"reasoning {rec.reason_tokens}/{self.max_tokens}"
        else:
            reasoning = "reasoning idle"
        speed = "  -.- m/s" if rec.speed is None else f"{rec.speed:5.1f} m/s"
        return (f"tick {rec.tick:6d}  plan {rec.latency_ms:6.1f} ms"
                f"{' MISS' if rec.missed else '     '}  {reasoning:<18}  speed {speed}  "
                f"steer {c.steer:+.2f}  throttle {c.throttle:.2f}  brake {c.brake:.0f}  "
                f"{rec.action}")

    def _print(self, text: str) -> None:
        self.end()
        self.out.write(text + "\n")
        self.out.flush()

    def end(self) -> None:
        if self._dirty:
            self.out.write("\r\x1b[K")
            self._dirty = False


class JsonLog:
    """`--log FILE`: one JSON line per tick, written whole with no buffer in between, so a
    signal or a kill leaves every tick logged so far, each line complete. A write that
    fails (a full disk) raises, for the loop to count; whatever part of the line reached
    the file is cut off again (where the file can be truncated), so it stays whole lines."""

    observer_name = "--log"

    def __init__(self, path: str):
        self.f = open(path, "wb", buffering=0)
        self._good = 0                  # bytes of complete lines in the file

    def __call__(self, rec) -> None:
        line = (json.dumps(rec.to_dict(), default=float) + "\n").encode("utf-8")
        try:
            _write_all(self.f, line)
        except OSError:
            self._cut_back()
            raise
        self._good += len(line)

    def _cut_back(self) -> None:
        try:
            self.f.truncate(self._good)
            self.f.seek(self._good)
        except OSError:                 # a pipe, a device: nothing to cut
            pass

    def close(self) -> None:
        try:
            self.f.close()
        except OSError:
            pass


def _write_all(f, data: bytes) -> None:
    """Write all of data to an unbuffered file (a short write is continued)."""
    view, done = memoryview(data), 0
    while done < len(data):
        n = f.write(view[done:])
        if not n:
            raise OSError(f"write to {f.name} made no progress")
        done += n


def check_log_path(log: str, bundle_dir: Path, inputs=()) -> str | None:
    """Why --log must not be written there, or None (edge.paths.output_problem: not the
    bundle nor any input, nor a special file). Truncating a bundle file under the running
    loop is what gave SIGBUS."""
    from edge.paths import output_problem
    return output_problem("--log", log, [bundle_dir, *inputs])


class SignalStop:
    """SIGINT, SIGTERM and SIGHUP end the loop cleanly: the tick in progress completes (its control
    published, its log line written), then the summary, exit 0. A second signal stops at
    once (KeyboardInterrupt). Installed only from the main thread."""

    # SIGHUP (the terminal closed) as SIGTERM: the summary and a whole log, exit 0
    SIGNALS = tuple(s for s in (signal.SIGINT, signal.SIGTERM, getattr(signal, "SIGHUP", None))
                    if s is not None)

    def __init__(self):
        self.why: str | None = None
        self.loop = None
        self._old: dict = {}

    def install(self) -> "SignalStop":
        try:
            self._old = {s: signal.signal(s, self._handle) for s in self.SIGNALS}
        except ValueError:              # not the main thread: leave the defaults
            self._old = {}
        return self

    def attach(self, loop) -> None:
        self.loop = loop
        if self.why:
            loop.request_stop(self.why)

    def _handle(self, signum, frame) -> None:
        if self.why is not None:
            raise KeyboardInterrupt
        self.why = signal.Signals(signum).name
        if self.loop is not None:
            self.loop.request_stop(self.why)

    def restore(self) -> None:
        for s, old in self._old.items():
            signal.signal(s, old)
        self._old = {}


MAX_SECONDS = 1e8               # ~3 years


def check_stop(ticks: int | None, seconds: float | None) -> str | None:
    """The problem with --ticks / --seconds, or None. NaN compares false with everything,
    so each bound is written as `lo <= x <= hi` (a NaN fails it): `--seconds nan` ran
    for ever."""
    if ticks is not None and not 1 <= ticks <= MAX_TICKS:
        return f"--ticks must be in 1..{MAX_TICKS}, got {ticks}"
    if seconds is not None and not 0 < seconds <= MAX_SECONDS:
        return f"--seconds must be a finite number in (0, {MAX_SECONDS:g}], got {seconds}"
    return None


def _err(msg: str) -> int:
    print(f"dsdrive-edge run: {msg}", file=sys.stderr)
    return 2


def run_main(args) -> int:
    """Load, verify, warm up, then tick until --ticks/--seconds, the source's end, SIGINT
    (Ctrl-C) or SIGTERM."""
    signals = SignalStop().install()
    try:
        return _run_main(args, signals)
    finally:
        signals.restore()


def _run_main(args, signals: SignalStop) -> int:
    from cli.prepare import SetupError, host_note, prepare
    from edge.paths import default_bundle_dir

    out = Out(sys.stdout)
    say = (lambda *a: None) if args.quiet else out.say
    problem = check_stop(args.ticks, args.seconds)
    if problem:
        return _err(problem)
    if args.log:
        from edge.paths import command_inputs
        why = check_log_path(args.log, Path(args.bundle) if args.bundle else default_bundle_dir(),
                             command_inputs(args.bundle, args.profile, args.source))
        if why:
            return _err(why)
    try:
        p = prepare(args.profile, args.bundle, args.source)
    except SetupError as e:
        return _err(str(e))
    from runtime.loop import LoopOptions, build_loop
    profile, bundle, bundle_dir, stages = p.profile, p.bundle, p.bundle_dir, p.stages
    errors, tokenizer, source = p.golden_errors, p.tokenizer, p.source
    if p.profile_why:
        say(p.profile_why)
    about = [bundle.config.name, ", ".join(sorted({s.precision for s in bundle.stages.values()}))]
    if bundle.target:
        about.append(f"target {bundle.target}")
    on_ov = [f"{n} ({stages.openvino_precision.get(n, 'f32')})"
             for n, b in stages.backends.items() if b == "openvino"]
    if on_ov:
        about.append(f"on OpenVINO: {', '.join(on_ov)}")
    say(f"bundle {bundle_dir} ({'; '.join(about)}); golden check ok "
        f"(max err {max(errors.values()):.2g})")
    for note in stages.notes:
        say(f"note: {note}")
    note = host_note(profile)
    if note:
        say(note)

    status = StatusLine(out, profile.loop.tick_hz, bundle.config.reasoning.max_new_tokens,
                        quiet=args.quiet)
    try:
        loop = build_loop(bundle, profile, stages, source, tokenizer,
                          LoopOptions(reasoning=not args.no_reasoning, frame_feed=True,
                                      observers=(status,)))
    except (MemoryError, RuntimeError) as e:    # "can't start new thread" under ulimit -v
        if not isinstance(e, MemoryError) and "thread" not in str(e):
            raise
        from cli.prepare import memory_line
        return _err(f"{e}; {memory_line(bundle_dir)}")
    signals.attach(loop)
    try:
        return _run_loop(args, loop, profile, bundle, status, out, note)
    finally:
        loop.close()


def _run_loop(args, loop, profile, bundle, status, out: Out, note) -> int:
    from runtime.memory import MemoryBudgetError

    say = (lambda *a: None) if args.quiet else out.say
    log = None
    need = loop.memory_need()
    budget = profile.loop.memory_budget_mb
    say(f"memory: {need.describe()}; budget {budget:.0f} MB")
    if need.total_mb > budget:
        return _err(f"the bundle needs ~{need.total_mb:.0f} MB before arenas, over the "
                    f"{profile.name} profile's budget of {budget:g} MB")
    try:
        report = loop.start()
    except MemoryBudgetError as e:
        return _err(str(e))
    say(f"warm-up {report.warmup_s:.1f} s; resident {report.rss_after_mb:.0f} MB of "
        f"{budget:.0f} MB; tick {profile.loop.tick_hz:g} Hz, planning deadline "
        f"{profile.loop.planning_deadline_ms_p99:g} ms")
    if not report.first_frame:
        say(f"note: no frame from the source within {loop.options.first_frame_wait_s:g} s; ticking with "
            f"SAFE_STOP until frames arrive")
    try:
        if args.log:
            log = JsonLog(args.log)
            loop.add_observer(log)
    except OSError as e:
        return _err(f"--log {args.log}: {e}")
    rc = 0
    try:
        loop.run(ticks=args.ticks, seconds=args.seconds)
    except KeyboardInterrupt:           # a second signal, or one outside the handler
        _end(status)
        out.say("interrupted")
    except Exception as e:              # the loop itself handles stage and frame faults
        _end(status)
        _stderr(f"dsdrive-edge run: failed at tick {loop.summary.ticks}: {type(e).__name__}: {e}")
        rc = 1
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
    return rc


def _end(status: StatusLine) -> None:
    try:
        status.end()
    except OSError:
        pass


def _stderr(text: str) -> None:
    try:
        print(text, file=sys.stderr, flush=True)
    except OSError:
        pass
