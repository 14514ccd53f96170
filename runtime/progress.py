"""One progress writer for the long jobs (quantize, train, perception training). No torch.

- `step(msg)` opens a numbered line ("[ 3] export encoder ... "), `done(msg)` ends it;
- `status(msg)` is transient: redrawn in place on a TTY; off a TTY it is dropped, or with
  `every_s` written as its own line at most every `every_s` seconds (a training log stays
  readable and still shows it is alive);
- `log(msg)` is a line of its own (an open status is cleared first);
- `warn(msg)` goes to `err` as "PROG: warning: msg" even when quiet, without breaking an
  open step line.
Calling the writer as `progress(kind, msg)` with kind step / done / status / log / warn is
the callback quantize's pipeline takes. quiet: only warnings.
"""
from __future__ import annotations

import sys
import time


class Progress:
    def __init__(self, out, quiet: bool = False, err=None, every_s: float | None = None,
                 prog: str = "dsdrive-edge"):
        self.out, self.quiet, self.err = out, quiet, err or sys.stderr
        self.every_s, self.prog = every_s, prog
        self.tty = hasattr(out, "isatty") and out.isatty()
        self.n = 0
        self._status = False            # a transient status is on the screen
        self._line = ""                 # the open step line, redrawn after a status
        self._last = float("-inf")      # when the last off-TTY status line was written

    def __call__(self, kind: str, msg: str) -> None:
        {"step": self.step, "done": self.done, "status": self.status, "log": self.log,
         "warn": self.warn}[kind](msg)

    def _write(self, text: str) -> None:
        self.out.write(text)
        self.out.flush()

    def _clear(self, redraw: bool = False) -> None:
        if self._status:
            self.out.write("\r\x1b[K" + (self._line if redraw else ""))
            self._status = False

    def step(self, msg: str) -> None:
        if self.quiet:
            return
        self._clear()
        self.n += 1
        self._line = f"[{self.n:>2}] {msg} ... "
        self._write(self._line)

    def done(self, msg: str) -> None:
        if self.quiet:
            return
        self._clear(redraw=True)
        self._write(f"{msg}\n")
        self._line = ""

    def status(self, msg: str) -> None:
        if self.quiet:
            return
        if self.tty:
            self._write(f"\r\x1b[K{self._line}{msg}")
            self._status = True
            return
        now = time.monotonic()
        if self.every_s is not None and not self._line and now - self._last >= self.every_s:
            self._write(msg + "\n")
            self._last = now

    def log(self, msg: str) -> None:
        if self.quiet:
            return
        self._clear(redraw=False)
        self._write(msg + "\n")
        if self._line:
            self._write(self._line)

    def warn(self, msg: str) -> None:
        open_line = not self.quiet and self._line
        if open_line:
            self._clear()
            self._write("\n")                   # the open step line ends here
        self.err.write(f"{self.prog}: warning: {msg}\n")
        self.err.flush()
        if open_line:
            self._write(self._line)
