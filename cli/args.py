"""Argument builders the commands share, so an option reads the same everywhere."""
from __future__ import annotations

import argparse
import re

SOURCE_HELP = "synthetic | synthetic:SEED | replay:DIR (default: synthetic)"
# Upper bounds of every count option, checked at parse time (README, "Limits"): a count
# past them is a mistake, and some would exhaust memory or libgomp before any work.
MAX_FRAMES = 100_000               # frames per drive (train), evaluation / calibration frames
MAX_THREADS = 256
MAX_STEPS = 10_000_000
MAX_BATCH = 1024
MAX_ANSWERS = 10_000


class OneLineParser(argparse.ArgumentParser):
    """argparse, but a usage error is one line on stderr (exit 2), not usage + message."""

    def error(self, message: str):
        # "argument --ticks: must be in 1..N, got 0" reads "--ticks must be in 1..N, got 0"
        m = re.fullmatch(r"argument (-[^:]+): (must .*)", message)
        if m:
            message = f"{m.group(1).split('/')[-1]} {m.group(2)}"
        self.exit(2, f"{self.prog}: {message} (see --help)\n")


def count(lo: int, hi: int):
    """An argparse type: an integer in [lo, hi] (a bool or anything else refused)."""
    def parse(text: str) -> int:
        try:
            v = int(text, 10)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be an integer in {lo}..{hi}, got {text!r}") from None
        if not lo <= v <= hi:
            raise argparse.ArgumentTypeError(f"must be in {lo}..{hi}, got {v}")
        return v
    parse.__name__ = f"integer {lo}..{hi}"
    return parse


def add_preset(p: argparse.ArgumentParser, default: str | None) -> None:
    """--preset NAME (default given by the caller's options dataclass; None: no default)."""
    from edge.config import PRESETS
    tail = f" (default: {default})" if default else ""
    p.add_argument("--preset", default=default, help=f"{' | '.join(PRESETS)}{tail}")


def add_device(p: argparse.ArgumentParser) -> None:
    """What run and profile both take: --profile, --bundle, --source, --no-reasoning."""
    p.add_argument("--profile", required=True,
                   help="device profile: a shipped name (orin, cpu-2core, ...), a .toml path, "
                        "or auto (the shipped profile that matches this host)")
    p.add_argument("--bundle", metavar="DIR",
                   help="bundle directory (default: the one `dsdrive-edge quantize` builds)")
    p.add_argument("--source", default="synthetic", metavar="SPEC", help=SOURCE_HELP)
    p.add_argument("--no-reasoning", action="store_true", help="plan only; no reasoning answers")


def open_source(spec: str, tick_hz: float):
    """world.source.open_source, imported only when called: after runtime.prepare has
    checked the address-space limit, since the world's modules load numba and numpy."""
    from world.source import open_source as opener
    return opener(spec, tick_hz)
