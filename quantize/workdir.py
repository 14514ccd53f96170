"""`quantize --workdir DIR`: where the export stages keep their outputs.

Layout (every stage's output, so a failing stage can be opened):

    DIR/dsdrive-workdir.json        marker: format, version, preset, created
    DIR/fp32/<stage>.onnx[.data]    export: the torch graph, I/O declared, nodes named
    DIR/fused/<stage>.onnx[.data]   fold and fuse: what every precision starts from
    DIR/quantized/<stage>.onnx[.data]  quantize: the graphs the bundle ships
    DIR/report.json                 evaluate: the accuracy report (before the bound check)

Without --workdir the same layout goes to a temporary directory, removed at the end.
The quantizer's scratch files never go to DIR. Like --out, DIR is checked before any
work: a new path, an empty directory, or one this module wrote (the marker, and nothing
but the layout's files). Reusing one first removes the outputs of the run before.
"""
from __future__ import annotations

import datetime as _dt
import json
import shutil
import tempfile
from pathlib import Path

from edge.contract import STAGES
from quantize.bundle_writer import BundleWriteError, check_dir, jsonable, read_marker

FORMAT = "dsdrive-edge-workdir"
VERSION = 1
MARKER = "dsdrive-workdir.json"
GRAPH_DIRS = ("fp32", "fused", "quantized", "openvino")       # in stage order
REPORT = "report.json"
# What a graph folder may hold: quantize.export.save_model writes <stage>.onnx + .data.
GRAPH_FILES = {f"{s}.onnx{ext}" for s in STAGES for ext in ("", ".data")}


class WorkdirError(BundleWriteError):
    """The work directory cannot be used as asked (one-line message)."""


def is_our_workdir(path: Path) -> bool:
    """A directory this module wrote: our marker, and only the layout's files in it."""
    if read_marker(path, MARKER, FORMAT) is None:
        return False
    for p in path.iterdir():
        if p.is_symlink():
            return False
        if p.name in (MARKER, REPORT) and p.is_file():
            continue
        if not (p.name in GRAPH_DIRS and p.is_dir()):
            return False
        if any(f.is_symlink() or not f.is_file() or f.name not in GRAPH_FILES
               for f in p.iterdir()):
            return False
    return True


def check_workdir(path: Path, out: Path | None = None) -> None:
    """Raise WorkdirError unless `path` can hold the stage outputs (see the module
    docstring) without losing anything, and lies apart from the bundle directory `out`
    (the writer would refuse an --out holding it, or delete it with an old bundle)."""
    path = Path(path)
    try:
        check_dir(path, "--workdir", is_our_workdir,
                  "exists and is not a work directory written by dsdrive-edge quantize "
                  "(refusing to use it; give a new or empty directory)")
    except BundleWriteError as e:
        raise WorkdirError(str(e)) from None
    if out is not None:
        w, o = path.resolve(), Path(out).resolve()
        if w == o or o in w.parents or w in o.parents:
            raise WorkdirError(f"--workdir {path}: must lie outside the bundle directory "
                               f"{out} (and not contain it)")


class Workdir:
    """The stage outputs' directory for one build; `close()` removes what is temporary."""

    def __init__(self, root: Path, keep: bool):
        self.root, self.keep = Path(root), keep
        # The quantizer's own temporary files (recipe passes): never kept.
        self.scratch = Path(tempfile.mkdtemp(prefix="dsdrive-quantize-scratch-"))

    @classmethod
    def open(cls, path: Path | None, preset: str, out: Path | None = None) -> "Workdir":
        """A kept work directory at `path` (checked, the run before's outputs removed,
        the marker written), or a temporary one when path is None."""
        if path is None:
            return cls(Path(tempfile.mkdtemp(prefix="dsdrive-quantize-")), keep=False)
        path = Path(path)
        check_workdir(path, out)         # again: the directory may have changed meanwhile
        for name in GRAPH_DIRS:          # checked above: only files of our layout
            shutil.rmtree(path / name, ignore_errors=True)
        (path / REPORT).unlink(missing_ok=True)
        path.mkdir(parents=True, exist_ok=True)
        created = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
        (path / MARKER).write_text(json.dumps({"format": FORMAT, "version": VERSION,
                                               "preset": preset, "created": created}) + "\n")
        return cls(path, keep=True)

    def graph(self, kind: str, file: str) -> Path:
        """Where stage `file` (e.g. encoder.onnx) of step `kind` (GRAPH_DIRS) goes."""
        if kind not in GRAPH_DIRS:
            raise ValueError(f"unknown graph folder {kind!r}; known: {', '.join(GRAPH_DIRS)}")
        folder = self.root / kind
        folder.mkdir(parents=True, exist_ok=True)
        return folder / file

    def save_report(self, report: dict) -> None:
        (self.root / REPORT).write_text(json.dumps(jsonable(report), indent=2) + "\n")

    def close(self) -> None:
        shutil.rmtree(self.scratch, ignore_errors=True)
        if not self.keep:
            shutil.rmtree(self.root, ignore_errors=True)

    def __enter__(self) -> "Workdir":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
