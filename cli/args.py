"""Argument builders the commands share, so an option reads the same everywhere."""
from __future__ import annotations

import argparse

SOURCE_HELP = "synthetic | synthetic:SEED | replay:DIR (default: synthetic)"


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
