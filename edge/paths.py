"""Where dsdrive-edge keeps its state. DSDRIVE_EDGE_HOME overrides (tests stay hermetic)."""
from __future__ import annotations

import os
from pathlib import Path

from edge.config import DEFAULT_PRESET

DEFAULT_BUNDLE_NAME = f"{DEFAULT_PRESET}-default"   # the default preset, default precision mix


def home() -> Path:
    """State directory: $DSDRIVE_EDGE_HOME, else ~/.cache/dsdrive-edge."""
    env = os.environ.get("DSDRIVE_EDGE_HOME")
    return Path(env) if env else Path.home() / ".cache" / "dsdrive-edge"


def default_bundle_dir() -> Path:
    """The bundle `quantize` builds with no arguments and `run` / `profile` use by default."""
    return home() / "bundles" / DEFAULT_BUNDLE_NAME
