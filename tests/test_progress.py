"""runtime/progress.py: the one progress writer of quantize and train."""
from __future__ import annotations

import io

from runtime.progress import Progress


class Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_steps_and_statuses_on_a_tty_redraw_in_place():
    out, err = Tty(), io.StringIO()
    p = Progress(out, err=err, prog="dsdrive-edge quantize")
    p("step", "export encoder")
    p("status", "50%")
    p("warn", "openvino failed")
    p("done", "1.0 s")
    text = out.getvalue()
    assert text.startswith("[ 1] export encoder ... \r\x1b[K[ 1] export encoder ... 50%")
    assert text.endswith("[ 1] export encoder ... 1.0 s\n")
    assert err.getvalue() == "dsdrive-edge quantize: warning: openvino failed\n"


def test_off_a_tty_statuses_are_dropped_or_throttled():
    out = io.StringIO()
    p = Progress(out)
    p.step("calibrate")
    p.status("frame 3/8")
    p.done("2.0 s")
    assert out.getvalue() == "[ 1] calibrate ... 2.0 s\n"
    log = io.StringIO()
    t = Progress(log, every_s=3600.0)
    t.status("step 1/100")
    t.status("step 2/100")                  # within the hour: dropped
    t.log("fit done")
    assert log.getvalue() == "step 1/100\nfit done\n"


def test_quiet_keeps_only_warnings():
    out, err = io.StringIO(), io.StringIO()
    p = Progress(out, quiet=True, err=err, prog="x")
    for kind in ("step", "status", "log", "done"):
        p(kind, "m")
    p("warn", "w")
    assert out.getvalue() == "" and err.getvalue() == "x: warning: w\n"
