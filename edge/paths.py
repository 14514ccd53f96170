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


def output_problem(option: str, path: str | os.PathLike, inputs=()) -> str | None:
    """Why `option path` must not be written (one line), or None. Refused, before any
    work: a directory; an existing file that is not a regular file (a FIFO, a socket, a
    device: writing could block or go nowhere); one of the command's `inputs` (files or
    directories) or a path inside one, symlinks resolved, or another name (a hard link)
    of a file there; a folder that cannot be created or written (probed, since os.access
    says yes to root). Missing parent folders are allowed (the caller creates them)."""
    import stat
    path = Path(path)
    where = f"{option} {path}"
    try:
        st = os.stat(path)
    except FileNotFoundError:
        st = None
    except NotADirectoryError:
        return f"{where}: a folder on its path is not a directory"
    except OSError as e:
        return f"{where}: cannot use it ({e.strerror or e})"
    if st is not None and stat.S_ISDIR(st.st_mode):
        return f"{where}: is a directory"
    if st is not None and not stat.S_ISREG(st.st_mode):
        return f"{where}: not a regular file (devices, pipes and sockets are refused)"
    target = path.resolve()
    for src in inputs:
        src = Path(src)
        if not os.path.lexists(src):
            continue
        root = src.resolve()
        if target == root or root in target.parents:
            kind = ("the input" if not root.is_dir() else "inside the bundle directory"
                    if (root / "manifest.json").is_file() else "inside the input")
            return f"{where}: {kind} {src}; write it elsewhere"
        if st is None:
            continue
        files = [root] if not root.is_dir() else (
            Path(d, n) for d, _, names in os.walk(root) for n in names)
        for f in files:
            try:
                b = os.stat(f)
            except OSError:
                continue
            if (b.st_dev, b.st_ino) == (st.st_dev, st.st_ino):
                what = "bundle" if (root / "manifest.json").is_file() else "input"
                return f"{where}: is the {what} file {f} (a link to it); write it elsewhere"
    why = folder_problem(path.parent)
    if why:
        return f"{where}: {why}"
    try:
        if st is not None:
            with open(path, "ab"):         # writable, content untouched
                pass
    except OSError as e:
        return f"{where}: cannot write there ({e.strerror or e})"
    return None


def folder_problem(folder: Path) -> str | None:
    """Why nothing can be created at or under `folder` (its nearest existing ancestor is
    not a directory, or a real probe fails: os.access says yes to root), or None."""
    import tempfile
    base = Path(folder)
    while not os.path.lexists(base) and base != base.parent:
        base = base.parent
    if not base.is_dir():
        return f"{base} is not a directory"
    try:
        os.rmdir(tempfile.mkdtemp(prefix=".dsdrive-probe-", dir=base))
    except OSError as e:
        return f"cannot write in {base} ({e.strerror or e})"
    return None


def outputs_problem(outputs: dict[str, list[Path]], inputs=()) -> str | None:
    """The first problem with a command's outputs (option -> files), or None once every
    file passed output_problem and its folder exists (created). Two options naming one
    file are refused."""
    every = [Path(p).resolve() for files in outputs.values() for p in files]
    if len(set(every)) != len(every):
        return f"{', '.join(outputs)} must name different files"
    for option, files in outputs.items():
        for path in files:
            why = output_problem(option, path, inputs)
            if why:
                return why
    for option, files in outputs.items():
        for path in files:
            try:
                Path(path).parent.mkdir(parents=True, exist_ok=True)
            except OSError as e:
                return f"{option} {path}: cannot create its folder ({e.strerror or e})"
    return None


def command_inputs(bundle: str | None, profile: str | None, source: str | None) -> list[Path]:
    """The files and folders a run or profile reads: the bundle, a profile given as a
    path, a replay directory (outputs must not overwrite any of them)."""
    out = [Path(bundle) if bundle else default_bundle_dir()]
    if profile and (os.sep in profile or profile.endswith(".toml")):
        out.append(Path(profile))
    if source and source.startswith("replay:"):
        out.append(Path(source.split(":", 1)[1]))
    return out
