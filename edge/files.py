"""Reading input files into memory we own, refusing what could block or blow up. No torch.

Used for replay frames (world.replay) and the bundle's token table (runtime.bundle):
- only a regular file is read (opened O_NONBLOCK, so a FIFO nobody writes or a device
  is refused at once instead of blocking the reader for good), and only up to a size;
- a .npy header is checked against the file's size before anything is allocated (a
  header may claim any shape), and never as a memory map: a file truncated under a
  running process is then a SIGBUS, where a copy we own cannot change.
Errors are ValueError (FileRefused) with a one-line message; callers add the path.
"""
from __future__ import annotations

import math
import os
import stat
from pathlib import Path

import numpy as np

NPY_MAGIC = b"\x93NUMPY"
ZIP_MAGIC = b"PK\x03\x04"


class FileRefused(ValueError):
    """Not a regular file, over its size limit, or a .npy whose header lies."""


def open_regular(path: str | os.PathLike, max_bytes: int | None = None):
    """path opened for binary reading; FileRefused unless it is a regular file of at most
    max_bytes (OSError when it cannot be opened at all)."""
    flags = os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0)
    fd = os.open(path, flags)
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise FileRefused("not a regular file (a FIFO, socket or device)")
        if max_bytes is not None and st.st_size > max_bytes:
            raise FileRefused(f"{st.st_size} bytes, more than the {max_bytes} allowed")
    except BaseException:
        os.close(fd)
        raise
    return os.fdopen(fd, "rb")


def read_npy_header(f) -> tuple[tuple[int, ...], np.dtype, int]:
    """(shape, dtype, data offset) of the .npy at f's position; ValueError unless it is a
    C-order .npy of plain numbers (a zip, a pickle or an object dtype is refused)."""
    start = f.tell()
    magic = f.read(len(NPY_MAGIC))
    if magic != NPY_MAGIC:
        kind = "a zip (.npz)" if magic[:4] == ZIP_MAGIC else "empty" if not magic else "not .npy"
        raise FileRefused(f"{kind}, not an .npy array")
    f.seek(start)
    major, _ = np.lib.format.read_magic(f)
    if major == 1:
        shape, fortran, dtype = np.lib.format.read_array_header_1_0(f)
    elif major in (2, 3):
        shape, fortran, dtype = np.lib.format.read_array_header_2_0(f)
    else:
        raise FileRefused(f"npy version {major} unknown")
    if dtype.hasobject:
        raise FileRefused("holds Python objects in dtype (Object arrays cannot be loaded)")
    if fortran:
        raise FileRefused("Fortran-ordered array")
    if not all(isinstance(x, int) and x >= 0 for x in shape):
        raise FileRefused(f"bad shape {shape}")
    return tuple(shape), dtype, f.tell() - start


def read_npy(path: str | os.PathLike, max_bytes: int | None = None) -> np.ndarray:
    """A .npy file read into memory (no pickle, no memory map), its header checked against
    the file's size first. FileRefused or ValueError for anything else, OSError when it
    cannot be read."""
    with open_regular(path, max_bytes) as f:
        shape, dtype, offset = read_npy_header(f)
        have = os.fstat(f.fileno()).st_size - offset
        need = math.prod(shape) * dtype.itemsize
        if need != have:
            raise FileRefused(f"the header says {list(shape)} {dtype} ({need} bytes), the file "
                              f"holds {have} bytes of data")
        out = np.empty(shape, dtype)
        if need and f.readinto(memoryview(out.reshape(-1).view(np.uint8))) != need:
            raise FileRefused(f"{need} bytes when opened, fewer when read (truncated)")
        return out


def read_bytes(path: str | os.PathLike, max_bytes: int | None = None) -> bytes:
    """A regular file's bytes (FileRefused / OSError as open_regular)."""
    with open_regular(Path(path), max_bytes) as f:
        return f.read()


def read_buffer(path: str | os.PathLike, max_bytes: int | None = None) -> bytearray:
    """A regular file's bytes in one allocation of its size (a whole-file read() can hold
    a large file two or three times over for a moment). FileRefused when it changed size
    while read; OSError as open_regular."""
    with open_regular(Path(path), max_bytes) as f:
        size = os.fstat(f.fileno()).st_size
        buf = bytearray(size)
        view, done = memoryview(buf), 0
        while done < size:
            n = f.readinto(view[done:])
            if not n:
                raise FileRefused(f"{size} bytes when opened, {done} when read (truncated)")
            done += n
        view.release()
        return buf


class AtomicFile:
    """A file written whole or not at all: a temporary created exclusively in the
    destination's folder (O_EXCL, never through a link someone placed there), renamed over
    the destination on success, removed on any failure (a full disk, `ulimit -f`, a
    signal's exception). `path` names the temporary, for writers that take a path.

        with AtomicFile(out) as tmp:
            save_file(state, str(tmp.path))
    """

    def __init__(self, dest: str | os.PathLike):
        self.dest = Path(dest)
        self.path: Path | None = None

    def __enter__(self) -> "AtomicFile":
        import tempfile
        fd, name = tempfile.mkstemp(prefix=f".{self.dest.name}.", suffix=".part",
                                    dir=self.dest.parent if str(self.dest.parent) else ".")
        os.close(fd)
        self.path = Path(name)
        return self

    def write_bytes(self, data: bytes) -> None:
        with open(self.path, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())

    def __exit__(self, exc_type, exc, tb) -> bool:
        if exc_type is None:
            os.replace(self.path, self.dest)
        else:
            try:
                os.unlink(self.path)
            except OSError:
                pass
        return False


def write_atomic(dest: str | os.PathLike, data: bytes | str) -> None:
    """dest's whole content, atomically (AtomicFile)."""
    with AtomicFile(dest) as tmp:
        tmp.write_bytes(data.encode() if isinstance(data, str) else data)


class StrictJsonError(ValueError):
    """JSON that is valid only loosely: a duplicate key, NaN / Infinity, a float past
    float64, nesting past the limit (one line)."""


def max_nesting(text: str, quotes: str = '"', comment: str | None = None) -> int:
    """Deepest [ / { nesting outside strings and comments, counted before parsing so that a
    deeply nested file cannot exhaust the parser. A backslash escapes within "..." (JSON's
    and TOML's basic strings); '...' (TOML's literal strings) has no escapes. TOML's
    triple-quoted strings come out right by parity (three quotes open, close, open)."""
    depth = best = 0
    quote, escaped, in_comment = None, False, False
    for ch in text:
        if in_comment:
            in_comment = ch != "\n"
        elif quote:
            if escaped:
                escaped = False
            elif ch == "\\" and quote == '"':
                escaped = True
            elif ch == quote:
                quote = None
        elif ch in quotes:
            quote = ch
        elif ch == comment:
            in_comment = True
        elif ch in "[{":
            depth += 1
            best = max(best, depth)
        elif ch in "]}":
            depth -= 1
    return best


def loads_strict(text: str, max_depth: int = 32):
    """json.loads refusing what a file we trust must not hold: nesting past max_depth
    (checked before parsing), duplicate keys (the last one would silently win), NaN,
    Infinity and numbers past float64. StrictJsonError / json.JSONDecodeError (both
    ValueError)."""
    import json
    import math as _math
    if max_nesting(text) > max_depth:
        raise StrictJsonError(f"nested deeper than {max_depth} levels")

    def pairs(items):
        out = {}
        for k, v in items:
            if k in out:
                raise StrictJsonError(f"duplicate key {k!r}")
            out[k] = v
        return out

    def constant(name):
        raise StrictJsonError(f"{name} is not a number JSON allows")

    def number(text):
        v = float(text)
        if not _math.isfinite(v):
            raise StrictJsonError(f"number {text[:20]} is out of range")
        return v
    return json.loads(text, object_pairs_hook=pairs, parse_constant=constant, parse_float=number)
