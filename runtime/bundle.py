"""Read and verify a bundle directory (docs/design.md, manifest.json version 1). No torch.

`load_bundle` refuses, with a one-line BundleError, before any graph is parsed by
onnxruntime: an unknown format or version, a missing file, a size or sha256 mismatch, a
path that is absolute, has `..` or resolves (through a symlink) outside the directory,
an ONNX external-data location that does any of those or is not hashed in the manifest,
and a manifest I/O table that disagrees with the design table for its model config.
`check_session_io` then holds each onnxruntime session to the manifest's table.

External-data locations are read through the onnx package's protobuf (a base
dependency): every TensorProto the model holds, found by reflection, and only their
`external_data` entries.
"""
from __future__ import annotations

import math
import re
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath, PureWindowsPath

import numpy as np

from edge.config import ConfigError, ModelConfig
from edge.files import ZIP_MAGIC, read_npy, read_npy_header
from edge.schema import JSON_WORDS, SchemaError, convert
from edge.targets import BACKENDS, ONNXRUNTIME, TARGETS
from edge.token_table import BLOCK, Q8Table
from edge.contract import (FORMAT, MANIFEST, STAGES, TOKENIZER_CONFIG, VERSION, Precision,
                           TensorSpec, io_mismatch, sha256_file, stage_specs)

STAGE_PRECISIONS = tuple(Precision)  # what quantize writes
MANIFEST_MAX_BYTES = 16 << 20         # a real manifest is a few KB
MANIFEST_MAX_DEPTH = 32               # nesting of objects and lists (ours: 6)
TENSOR_MAX_BYTES = 4 << 30            # one I/O tensor of the table (smol's KV cache: 12 MB)
GOLDEN_MAX_BYTES = 1 << 30            # one golden array (the table's shape bounds it first)
MAX_TOLERANCE = 1e3                   # golden atol; see also golden_check's relative rule
# onnxruntime NodeArg.type -> numpy dtype name
ORT_TYPES = {"tensor(float)": "float32", "tensor(float16)": "float16",
             "tensor(double)": "float64", "tensor(int64)": "int64", "tensor(int32)": "int32",
             "tensor(int8)": "int8", "tensor(uint8)": "uint8", "tensor(bool)": "bool"}


class BundleError(ValueError):
    """The bundle cannot be used; the message is one line naming the file and the reason."""


@dataclass(frozen=True)
class StageEntry:
    """One stage as the manifest declares it, with its files resolved inside the bundle."""
    name: str
    path: Path                          # the .onnx file
    precision: str                      # "fp32" | "int8" | ...
    quantization: dict
    inputs: tuple[TensorSpec, ...]
    outputs: tuple[TensorSpec, ...]
    data_files: tuple[Path, ...]        # external-data files the graph reads
    backend: str = "onnxruntime"        # the runtime the graph is built for (edge.targets)

    @property
    def weight_bytes(self) -> int:
        return self.path.stat().st_size + sum(p.stat().st_size for p in self.data_files)

    def input(self, name: str) -> TensorSpec:
        return next(t for t in self.inputs if t.name == name)

    def output(self, name: str) -> TensorSpec:
        return next(t for t in self.outputs if t.name == name)


@dataclass(frozen=True)
class Bundle:
    root: Path
    manifest: dict
    config: ModelConfig
    stages: dict[str, StageEntry]       # STAGES order
    embeddings: np.ndarray | Q8Table    # [V, D], read into memory we own (no memory map)
    tokenizer_path: Path
    golden_path: Path
    tolerance: dict[str, float]         # stage -> atol of the golden check
    target: str | None = None           # edge.targets name; None: built before targets

    @property
    def weight_bytes(self) -> int:
        return sum(s.weight_bytes for s in self.stages.values())


def load_bundle(root: str | Path, verify_hashes: bool = True) -> Bundle:
    """Verify the bundle at root against its manifest and return it (BundleError if not)."""
    root = Path(root)
    if not root.is_dir():
        raise BundleError(f"{root}: no bundle directory there")
    real_root = root.resolve()
    manifest = _read_manifest(root)
    files = _check_files(root, real_root, manifest["files"], verify_hashes)
    try:
        cfg = ModelConfig.from_dict(manifest["model"], "model.")
    except ConfigError as e:
        raise BundleError(f"{root / MANIFEST}: {e}") from None
    stages = _read_stages(root, real_root, manifest["stages"], files, cfg)
    emb = _read_embeddings(root, real_root, manifest["embeddings"], files, cfg)
    tok = _listed(root, real_root, manifest["tokenizer"], files, "tokenizer")
    side = tok.with_name(TOKENIZER_CONFIG)        # edge.tokenizer reads it when present
    if side.exists():
        _listed(root, real_root, side.relative_to(root).as_posix(), files, "tokenizer config")
    golden = manifest["golden"]
    if not isinstance(golden, dict) or "file" not in golden:
        raise BundleError(f"{root / MANIFEST}: golden must be {{file, tolerance}}")
    golden_path = _listed(root, real_root, golden["file"], files, "golden")
    tol = golden.get("tolerance", {})
    if not isinstance(tol, dict) or set(tol) != set(STAGES) or not all(
            isinstance(v, (int, float)) and not isinstance(v, bool)
            and 0 <= v <= MAX_TOLERANCE for v in tol.values()):
        raise BundleError(f"{root / MANIFEST}: golden tolerance must give a finite atol in "
                          f"[0, {MAX_TOLERANCE:g}] for each of {', '.join(STAGES)}")
    return Bundle(root=root, manifest=manifest, config=cfg, stages=stages, embeddings=emb,
                  tokenizer_path=tok, golden_path=golden_path,
                  tolerance={k: float(v) for k, v in tol.items()},
                  target=_read_target(root, manifest.get("target"), stages))


def _read_target(root: Path, target, stages: dict[str, StageEntry]) -> str | None:
    """The target the bundle was built for (edge.targets); None for a bundle written
    before targets, whose stages are all onnxruntime's. Each stage's backend must be one
    its target runs."""
    if target is None:
        if any(s.backend != ONNXRUNTIME for s in stages.values()):
            raise BundleError(f"{root / MANIFEST}: stages name backends but no target")
        return None
    name = target.get("name") if isinstance(target, dict) else None
    if name not in TARGETS:
        raise BundleError(f"{root / MANIFEST}: target must be {{name: one of "
                          f"{', '.join(TARGETS)}}}, got {str(target)[:60]}")
    for s in stages.values():
        if s.backend not in TARGETS[name]:
            raise BundleError(f"{root / MANIFEST}: stage {s.name} backend {s.backend} is not "
                              f"one target {name} runs ({', '.join(TARGETS[name])})")
    return name


def check_session_io(entry: StageEntry, session) -> None:
    """Raise BundleError unless the session's inputs/outputs match the manifest's table
    (edge.contract.io_mismatch)."""
    def table(args) -> tuple[TensorSpec, ...]:
        return tuple(TensorSpec(a.name, ORT_TYPES.get(a.type, a.type),
                                tuple("?" if d is None else d for d in a.shape)) for a in args)
    for side, declared, actual in (("input", entry.inputs, session.get_inputs()),
                                   ("output", entry.outputs, session.get_outputs())):
        why = io_mismatch(side, table(actual), declared, "in the graph", "in the manifest")
        if why:
            raise BundleError(f"{entry.path.name}: {why}")


# --- manifest and files --------------------------------------------------------------

def _depth(obj) -> int:
    """Nesting depth of JSON values, walked without recursion."""
    deepest, todo = 0, [(obj, 1)]
    while todo:
        x, d = todo.pop()
        if isinstance(x, (dict, list)):
            deepest = max(deepest, d)
            if d <= MANIFEST_MAX_DEPTH:
                todo.extend((v, d + 1) for v in (x.values() if isinstance(x, dict) else x))
    return deepest


def parse_manifest_text(text: str, path: Path) -> object:
    """json.loads, strict (edge.files.loads_strict): NaN, Infinity, 1e999 and duplicate
    keys refused, nesting (before parsing) and size bounded."""
    if len(text) > MANIFEST_MAX_BYTES:
        raise BundleError(f"{path}: {len(text)} bytes, more than a manifest can be "
                          f"({MANIFEST_MAX_BYTES >> 20} MB)")
    from edge.files import loads_strict
    try:
        value = loads_strict(text, MANIFEST_MAX_DEPTH)
    except RecursionError:
        raise BundleError(f"{path}: not valid JSON (nested too deep)") from None
    except ValueError as e:             # JSONDecodeError, a non-finite number, a 5000-digit int
        raise BundleError(f"{path}: not valid JSON ({str(e).splitlines()[0]})") from None
    if _depth(value) > MANIFEST_MAX_DEPTH:
        raise BundleError(f"{path}: nested deeper than {MANIFEST_MAX_DEPTH} levels")
    return value


def _read_manifest(root: Path) -> dict:
    real_root = root.resolve()
    path = root / MANIFEST
    if not path.is_file():
        raise BundleError(f"{path}: missing (not a bundle, or an unfinished one)")
    safe_path(root, real_root, MANIFEST, "manifest")   # a symlink out of the bundle: refused
    try:
        with open(path, "rb") as f:
            text = f.read(MANIFEST_MAX_BYTES + 1).decode("utf-8")
    except UnicodeDecodeError:
        raise BundleError(f"{path}: not valid JSON (not UTF-8)") from None
    except OSError as e:
        raise BundleError(f"{path}: unreadable ({e.strerror or e})") from None
    manifest = parse_manifest_text(text, path)
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        got = manifest.get("format") if isinstance(manifest, dict) else None
        raise BundleError(f"{path}: format {got!r} is not {FORMAT!r}")
    version = manifest.get("version")
    if version != VERSION or isinstance(version, bool):
        if isinstance(version, int) and not isinstance(version, bool) and version > VERSION:
            raise BundleError(f"{path}: manifest version {version} is newer than this runtime "
                              f"reads ({VERSION}); upgrade dsdrive-edge")
        raise BundleError(f"{path}: unknown manifest version {version!r} (this runtime reads {VERSION})")
    try:
        convert(manifest, ManifestHead, JSON_WORDS)
    except SchemaError as e:
        raise BundleError(f"{path}: {e}") from None
    return manifest


@dataclass(frozen=True)
class ManifestHead:
    """manifest.json's top level as quantize writes it (docs/design.md), declared; the
    model config, stages, files, golden set and accuracy have their own readers below."""
    format: str
    version: int
    preset: str
    model: dict
    stages: dict[str, dict]
    embeddings: dict
    tokenizer: str
    golden: dict
    files: dict[str, dict]
    created: str = ""
    versions: dict[str, str] = field(default_factory=dict)
    weights: dict[str, str] = field(default_factory=dict)
    accuracy: dict = field(default_factory=dict)
    target: dict | None = None
    build: dict | None = None


def safe_path(root: Path, real_root: Path, rel: object, what: str, base: Path | None = None) -> Path:
    """root/rel (or base/rel), refusing absolute paths, `..` and anything resolving outside."""
    if not isinstance(rel, str) or not rel or "\x00" in rel:
        raise BundleError(f"{root}: {what} path {rel!r} is not a file name")
    if (PurePosixPath(rel).is_absolute() or PureWindowsPath(rel).is_absolute()
            or PureWindowsPath(rel).drive or rel.startswith(("/", "\\"))):
        raise BundleError(f"{root}: {what} path {rel!r} is absolute")
    if ".." in re.split(r"[\\/]", rel):
        raise BundleError(f"{root}: {what} path {rel!r} leaves the bundle directory (..)")
    path = (base or root) / rel
    try:
        path.resolve().relative_to(real_root)
    except ValueError:
        raise BundleError(f"{root}: {what} path {rel!r} resolves outside the bundle directory "
                          f"(symlink)") from None
    return path


def _check_files(root: Path, real_root: Path, files: dict, verify_hashes: bool) -> dict[str, Path]:
    """Every listed file exists inside root with its size and sha256. Returns rel -> path."""
    out = {}
    for rel, meta in files.items():
        path = safe_path(root, real_root, rel, "file")
        size_ok = isinstance(meta, dict) and isinstance(meta.get("bytes"), int) \
            and not isinstance(meta.get("bytes"), bool) and meta["bytes"] >= 0
        if not size_ok or not isinstance(meta.get("sha256"), str) \
                or not re.fullmatch(r"[0-9a-fA-F]{64}", meta["sha256"]):
            raise BundleError(f"{root / MANIFEST}: files[{rel!r}] needs bytes (an integer >= 0) "
                              f"and sha256 (64 hex digits)")
        if not path.is_file():
            raise BundleError(f"{path}: missing (listed in the manifest)")
        size = path.stat().st_size
        if size != meta["bytes"]:
            raise BundleError(f"{path}: {size} bytes, the manifest says {meta['bytes']} (truncated "
                              f"or replaced)")
        if verify_hashes and sha256_file(path) != meta["sha256"].lower():
            raise BundleError(f"{path}: sha256 mismatch (corrupted or modified)")
        out[PurePosixPath(rel).as_posix()] = path
    return out


def _listed(root: Path, real_root: Path, rel: object, files: dict[str, Path], what: str) -> Path:
    path = safe_path(root, real_root, rel, what)
    key = PurePosixPath(str(rel)).as_posix()
    if key not in files:
        raise BundleError(f"{root}: {what} file {rel!r} is not listed (hashed) in the manifest")
    return path


def _spec(r: object) -> TensorSpec | None:
    if not isinstance(r, dict) or not isinstance(r.get("name"), str) \
            or not isinstance(r.get("dtype"), str) or not isinstance(r.get("shape"), list):
        return None
    shape = r["shape"]
    if not all(isinstance(x, str) or isinstance(x, int) and not isinstance(x, bool) and x >= 0
               for x in shape):
        return None
    return TensorSpec(r["name"], r["dtype"], tuple(shape))


def _specs(rows: object, where: str) -> tuple[TensorSpec, ...]:
    """The I/O rows of one side, each {name: str, dtype: str, shape: [int >= 0 | str]}."""
    specs = [_spec(r) for r in rows] if isinstance(rows, list) else [None]
    if None in specs:
        raise BundleError(f"{where}: I/O rows need name, dtype and shape (a list of sizes "
                          f"and symbols)")
    return tuple(specs)


def _check_tensor_sizes(specs: tuple[TensorSpec, ...], where: str) -> None:
    """Bound what the runtime preallocates from the table (symbolic dims count as 1)."""
    for t in specs:
        n = math.prod(x for x in t.shape if isinstance(x, int)) * 4
        if n > TENSOR_MAX_BYTES:
            raise BundleError(f"{where}: tensor {t.name} {list(t.shape)} is over "
                              f"{TENSOR_MAX_BYTES >> 30} GB")


def _read_stages(root, real_root, stages: dict, files, cfg: ModelConfig) -> dict[str, StageEntry]:
    if set(stages) != set(STAGES):
        missing = sorted(set(STAGES) - set(stages))
        raise BundleError(f"{root / MANIFEST}: stages {sorted(stages)} are not {list(STAGES)}"
                          + (f" (missing {', '.join(missing)})" if missing else ""))
    design = stage_specs(cfg)
    out = {}
    for name in STAGES:
        st = stages[name]
        where = f"{root / MANIFEST}: stage {name}"
        if not isinstance(st, dict) or "file" not in st:
            raise BundleError(f"{where}: needs file, inputs, outputs")
        if not isinstance(st.get("quantization", {}), dict):
            raise BundleError(f"{where}: quantization must be an object")
        if st.get("precision") not in STAGE_PRECISIONS:
            raise BundleError(f"{where}: precision {st.get('precision')!r:.40} is not one of "
                              f"{', '.join(STAGE_PRECISIONS)}")
        if st.get("backend", ONNXRUNTIME) not in BACKENDS:
            raise BundleError(f"{where}: backend {st.get('backend')!r:.40} is not one of "
                              f"{', '.join(BACKENDS)}")
        path = _listed(root, real_root, st["file"], files, f"stage {name}")
        inputs, outputs = _specs(st.get("inputs"), where), _specs(st.get("outputs"), where)
        _check_tensor_sizes(inputs + outputs, where)
        want = design[name]
        for side, have, exp in (("input", inputs, want.inputs), ("output", outputs, want.outputs)):
            why = io_mismatch(side, have, exp, "in the manifest",
                              f"in the design table of preset {cfg.name!r}")
            if why:
                raise BundleError(f"{where}: {why}")
        data = tuple(_external_data(root, real_root, path, files))
        out[name] = StageEntry(name=name, path=path, precision=st["precision"],
                               quantization=dict(st.get("quantization") or {}),
                               inputs=inputs, outputs=outputs, data_files=data,
                               backend=st.get("backend", ONNXRUNTIME))
    return out


def _read_embeddings(root, real_root, emb: dict, files, cfg: ModelConfig) -> np.ndarray | Q8Table:
    """The token table: fp32 [V, D], or Q8_0 (int8 [V, D] + fp16 scales [V, D/32],
    edge.token_table), as the manifest says and the files hold."""
    if not isinstance(emb, dict) or "file" not in emb:
        raise BundleError(f"{root / MANIFEST}: embeddings must be {{file, dtype, shape}}")
    want = [cfg.backbone.vocab_size, cfg.backbone.dim]
    q8 = emb.get("dtype") == "int8"
    if q8 and (emb.get("format") != "Q8_0" or emb.get("block_size") != BLOCK
               or not isinstance(emb.get("scales"), dict) or "file" not in emb["scales"]):
        raise BundleError(f"{root / MANIFEST}: an int8 token table must be format Q8_0, "
                          f"block_size {BLOCK}, with its scales {{file, dtype, shape}}")
    table = _read_npy_as(root, real_root, emb, files, want, "int8" if q8 else "float32")
    if q8:
        scales = _read_npy_as(root, real_root, emb["scales"], files,
                              [want[0], want[1] // BLOCK], "float16")
        if not np.isfinite(scales).all():
            raise BundleError(f"{root / MANIFEST}: the token table's scales are not all finite")
        scales.flags.writeable = False
        table = Q8Table(table, scales)
    return table


def _read_npy_as(root, real_root, entry: dict, files, want: list[int], dtype: str) -> np.ndarray:
    """entry's .npy, read into memory we own (a memory map of a file truncated under the
    loop is a SIGBUS), refused unless it is `dtype` `want` as the manifest says too."""
    path = _listed(root, real_root, entry["file"], files, "embeddings")
    try:
        table = read_npy(path)
    except (ValueError, OSError, EOFError) as e:
        raise BundleError(f"{path}: not a readable .npy ({e})") from None
    shape, name = list(table.shape), table.dtype.name
    if name == "float16" and dtype == "float32":
        raise BundleError(f"{path}: a float16 token table, as bundles had before the Q8_0 "
                          f"table; rebuild the bundle with `dsdrive-edge quantize`")
    if shape != want or shape != entry.get("shape") or name != entry.get("dtype") or name != dtype:
        raise BundleError(f"{path}: {name} {shape}, the manifest says "
                          f"{entry.get('dtype')} {entry.get('shape')}, the model needs {dtype} "
                          f"{want}")
    table.flags.writeable = False           # shared by the planner and the reasoner
    return table


# --- .npz, read by its exact format ---------------------------------------------------

def _first_line(e: BaseException) -> str:
    text = str(e).strip()
    return text.splitlines()[0] if text else type(e).__name__


class NpzReader:
    """The members of an .npz (a zip of .npy files), each read only after its header's
    shape and dtype were checked, and bounded by what the header declares."""

    def __init__(self, path: Path):
        self.path = path
        with open(path, "rb") as f:
            if f.read(4) != ZIP_MAGIC:
                raise ValueError("not a zip archive")
        self.zip = zipfile.ZipFile(path)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.zip.close()

    def read(self, key: str, spec: TensorSpec, max_dim: int) -> np.ndarray:
        """Member `key` as spec says it is: its dtype, its int dims, a symbol in 1..max_dim.
        KeyError when missing; ValueError (and zip errors) when not as declared."""
        info = self.zip.getinfo(f"{key}.npy")
        with self.zip.open(info) as f:
            shape, dtype, offset = read_npy_header(f)
            ok = dtype.name == spec.dtype and len(shape) == len(spec.shape) and all(
                (1 <= n <= max_dim) if isinstance(m, str) else n == m
                for n, m in zip(shape, spec.shape))
            if not ok:
                raise ValueError(f"{key} is {dtype.name} {list(shape)}, the I/O table says "
                                 f"{spec.dtype} {list(spec.shape)}")
            nbytes = math.prod(shape) * dtype.itemsize
            if nbytes > GOLDEN_MAX_BYTES or info.file_size != offset + nbytes:
                raise ValueError(f"{key}: {info.file_size} bytes stored, the header needs "
                                 f"{offset + nbytes}")
            data = f.read(nbytes)
            if len(data) != nbytes or f.read(1):     # reading to the end checks the CRC
                raise ValueError(f"{key}: truncated")
        return np.frombuffer(data, dtype=dtype).reshape(shape)


NPZ_ERRORS = (ValueError, OSError, EOFError, zipfile.BadZipFile, zlib.error,
              NotImplementedError)   # NotImplementedError: an unknown zip compression


# --- ONNX external data --------------------------------------------------------------

def _external_data(root: Path, real_root: Path, onnx_path: Path, files: dict[str, Path]):
    """Yield the external-data files the graph names, each checked like a manifest path."""
    try:
        locations = onnx_external_locations(onnx_path)
    except ValueError as e:
        raise BundleError(f"{onnx_path}: not a readable ONNX model ({e})") from None
    hashed = {p.resolve().relative_to(real_root).as_posix() for p in files.values()}
    for loc in dict.fromkeys(locations):
        path = safe_path(root, real_root, loc, f"{onnx_path.name} external data",
                         base=onnx_path.parent)
        key = path.resolve().relative_to(real_root).as_posix()
        if key not in hashed:
            raise BundleError(f"{onnx_path}: external data {loc!r} is not listed (hashed) in the "
                              f"manifest")
        yield path


def onnx_external_locations(path: Path) -> list[str]:
    """The `location` of every tensor stored as external data in the ONNX file at path."""
    with open(path, "rb") as f:
        return onnx_external_locations_in(f.read())


def onnx_external_locations_in(model: bytes) -> list[str]:
    """onnx_external_locations of an ONNX model's bytes (read, never memory-mapped: a
    file truncated while mapped is a SIGBUS), parsed by the onnx package's protobuf."""
    import onnx
    from google.protobuf.message import DecodeError
    if not model:
        raise ValueError("empty file")
    try:
        proto = onnx.ModelProto.FromString(model)
    except (DecodeError, RecursionError) as e:
        raise ValueError(f"not an ONNX protobuf ({_first_line(e) or 'cannot parse it'})") from None
    out: list[str] = []
    _tensor_locations(proto, onnx.TensorProto, out)
    return out


def _tensor_locations(msg, tensor_type, out: list[str], depth: int = 0) -> None:
    """Every TensorProto under msg, wherever the schema lets one sit (initializers, sparse
    initializers, node attributes, subgraphs, functions, training graphs): by reflection
    over the message's set fields, so no place is left out."""
    if depth > 64:
        raise ValueError("nesting too deep")
    if isinstance(msg, tensor_type):
        for entry in msg.external_data:
            if entry.key == "location":
                if not isinstance(entry.value, str):   # upb gives bytes that are not UTF-8
                    raise ValueError("external data location is not UTF-8")
                out.append(entry.value)
        return
    for fd, value in msg.ListFields():
        if fd.message_type is not None:
            for child in (value if fd.is_repeated else (value,)):
                _tensor_locations(child, tensor_type, out, depth + 1)


class _Accuracy:
    """The manifest's accuracy summary, read field by field: BundleError naming the field
    when one `inspect` shows is missing or not a number."""

    def __init__(self, acc: dict, where: Path):
        self.acc, self.where = acc, where

    def _get(self, dotted: str):
        x = self.acc
        for key in dotted.split("."):
            if not isinstance(x, dict) or key not in x:
                raise BundleError(f"{self.where}: accuracy.{dotted} is missing")
            x = x[key]
        return x

    def has(self, *keys: str) -> bool:
        x = self.acc
        for key in keys:
            if not isinstance(x, dict) or not x.get(key):
                return False
            x = x[key]
        return True

    def num(self, dotted: str) -> float:
        x = self._get(dotted)
        if x in ("inf", "-inf", "nan"):     # how the writer stores a non-finite figure
            return float(x)
        if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
            raise BundleError(f"{self.where}: accuracy.{dotted} must be a number, got "
                              f"{type(x).__name__}")
        return float(x)


def describe_bundle(bundle: Bundle) -> str:
    """`dsdrive-edge inspect DIR`: stages, precisions, sizes and the accuracy summary.
    BundleError when an accuracy field it shows has the wrong type."""
    m = bundle.manifest
    lines = [f"bundle {bundle.root}: preset {bundle.config.name}, manifest v{m.get('version')}, "
             f"created {m.get('created', '?')}",
             f"{'stage':<12}{'precision':<11}{'MB':>9}  inputs -> outputs"]
    for name, st in bundle.stages.items():
        io = (", ".join(t.name for t in st.inputs) + " -> "
              + ", ".join(t.name for t in st.outputs))
        lines.append(f"{name:<12}{st.precision:<11}{st.weight_bytes / 2**20:>9.1f}  {io}")
    table = bundle.embeddings
    kind = "Q8_0" if isinstance(table, Q8Table) else table.dtype.name
    lines.append(f"total weights {bundle.weight_bytes / 2**20:.1f} MB; token table "
                 f"{kind} {list(table.shape)}, {table.nbytes / 2**20:.1f} MB")
    lines += [f"weights {part}: {src}" for part, src in (m.get("weights") or {}).items()]
    lines += [f"built with {k} {v}" for k, v in (m.get("versions") or {}).items()]
    acc = _Accuracy(m.get("accuracy") or {}, bundle.root / MANIFEST)
    if acc.has("waypoint_error_m", "all"):
        wp = "waypoint_error_m.all."
        lines.append(f"accuracy vs fp32 PyTorch: waypoint error mean {acc.num(wp + 'mean'):.4f} m, "
                     f"p99 {acc.num(wp + 'p99'):.4f} m, max {acc.num(wp + 'max'):.4f} m")
    if acc.has("perplexity"):
        lines.append(f"perplexity ({acc.num('perplexity.text_tokens'):.0f} tokens): "
                     f"{acc.num('perplexity.fp32'):.3f} -> {acc.num('perplexity.candidate'):.3f} "
                     f"(x{acc.num('perplexity.ratio'):.4f})")
    if acc.has("reasoning"):
        lines.append(f"reasoning tokens agreeing ({acc.num('reasoning.answers'):.0f} x "
                     f"{acc.num('reasoning.tokens'):.0f}): {acc.num('reasoning.agreement'):.3f}")
    return "\n".join(lines)
