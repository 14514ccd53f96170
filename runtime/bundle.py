"""Read and verify a bundle directory (docs/design.md, manifest.json version 1). No torch.

`load_bundle` refuses, with a one-line BundleError, before any graph is parsed by
onnxruntime: an unknown format or version, a missing file, a size or sha256 mismatch, a
path that is absolute, has `..` or resolves (through a symlink) outside the directory,
an ONNX external-data location that does any of those or is not hashed in the manifest,
and a manifest I/O table that disagrees with the design table for its model config.
`check_session_io` then holds each onnxruntime session to the manifest's table.

External-data locations are read with the small protobuf walker below, not with the
`onnx` package (not part of the on-device install): it visits every TensorProto the
ONNX schema can hold (initializers, sparse initializers, node attributes, subgraphs,
functions, training graphs) and reads only their `external_data` entries, skipping raw
payloads by length, so a large inline-weight file costs a scan of its headers only.
"""
from __future__ import annotations

import hashlib
import json
import re
from dataclasses import dataclass
from pathlib import Path, PurePosixPath, PureWindowsPath

import numpy as np

from edge.config import ModelConfig
from edge.files import read_npy
from quantize.spec import STAGES, TensorSpec, stage_specs

FORMAT = "dsdrive-edge-bundle"
VERSION = 1
MANIFEST = "manifest.json"
TOKENIZER_CONFIG = "tokenizer_config.json"   # beside tokenizer.json (edge.tokenizer.CONFIG_NAME)
REQUIRED_KEYS = ("format", "version", "preset", "model", "stages", "embeddings", "tokenizer",
                 "golden", "files")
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
    embeddings: np.ndarray              # [V, D], read into memory we own (no memory map)
    tokenizer_path: Path
    golden_path: Path
    tolerance: dict[str, float]         # stage -> atol of the golden check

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
        cfg = ModelConfig.from_dict(manifest["model"])
    except (KeyError, TypeError, ValueError) as e:
        raise BundleError(f"{root / MANIFEST}: model config unreadable ({type(e).__name__}: {e})") from None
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
            isinstance(v, (int, float)) and v >= 0 for v in tol.values()):
        raise BundleError(f"{root / MANIFEST}: golden tolerance must give an atol >= 0 for each "
                          f"of {', '.join(STAGES)}")
    return Bundle(root=root, manifest=manifest, config=cfg, stages=stages, embeddings=emb,
                  tokenizer_path=tok, golden_path=golden_path,
                  tolerance={k: float(v) for k, v in tol.items()})


def check_session_io(entry: StageEntry, session) -> None:
    """Raise BundleError unless the session's inputs/outputs match the manifest's table:
    same names, dtypes and ranks; every static dim equal; a dim the manifest calls
    symbolic must not be fixed in the graph."""
    for side, declared, actual in (("input", entry.inputs, session.get_inputs()),
                                   ("output", entry.outputs, session.get_outputs())):
        have = {a.name: a for a in actual}
        if set(have) != {t.name for t in declared}:
            raise BundleError(f"{entry.path.name}: graph {side}s {sorted(have)} disagree with the "
                              f"manifest's {sorted(t.name for t in declared)}")
        for t in declared:
            a = have[t.name]
            dtype = ORT_TYPES.get(a.type, a.type)
            shape = list(a.shape)
            ok = dtype == t.dtype and len(shape) == len(t.shape) and all(
                (g == m) if isinstance(m, int) else not isinstance(g, int)
                for g, m in zip(shape, t.shape))
            if not ok:
                raise BundleError(f"{entry.path.name}: {side} {t.name} is {dtype} {shape} in the "
                                  f"graph, {t.dtype} {list(t.shape)} in the manifest")


# --- manifest and files --------------------------------------------------------------

def _read_manifest(root: Path) -> dict:
    path = root / MANIFEST
    if not path.is_file():
        raise BundleError(f"{path}: missing (not a bundle, or an unfinished one)")
    try:
        manifest = json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise BundleError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        got = manifest.get("format") if isinstance(manifest, dict) else None
        raise BundleError(f"{path}: format {got!r} is not {FORMAT!r}")
    version = manifest.get("version")
    if version != VERSION or isinstance(version, bool):
        if isinstance(version, int) and not isinstance(version, bool) and version > VERSION:
            raise BundleError(f"{path}: manifest version {version} is newer than this runtime "
                              f"reads ({VERSION}); upgrade dsdrive-edge")
        raise BundleError(f"{path}: unknown manifest version {version!r} (this runtime reads {VERSION})")
    missing = [k for k in REQUIRED_KEYS if k not in manifest]
    if missing:
        raise BundleError(f"{path}: missing keys {', '.join(missing)}")
    if not isinstance(manifest["files"], dict) or not isinstance(manifest["stages"], dict):
        raise BundleError(f"{path}: files and stages must be objects")
    return manifest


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


def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def _check_files(root: Path, real_root: Path, files: dict, verify_hashes: bool) -> dict[str, Path]:
    """Every listed file exists inside root with its size and sha256. Returns rel -> path."""
    out = {}
    for rel, meta in files.items():
        path = safe_path(root, real_root, rel, "file")
        if not isinstance(meta, dict) or not isinstance(meta.get("bytes"), int) \
                or not isinstance(meta.get("sha256"), str):
            raise BundleError(f"{root / MANIFEST}: files[{rel!r}] needs bytes and sha256")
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


def _specs(rows: object, where: str) -> tuple[TensorSpec, ...]:
    try:
        return tuple(TensorSpec(r["name"], r["dtype"], tuple(r["shape"])) for r in rows)
    except (KeyError, TypeError) as e:
        raise BundleError(f"{where}: I/O rows need name, dtype, shape ({e})") from None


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
        path = _listed(root, real_root, st["file"], files, f"stage {name}")
        inputs, outputs = _specs(st.get("inputs"), where), _specs(st.get("outputs"), where)
        want = design[name]
        for side, have, exp in (("inputs", inputs, want.inputs), ("outputs", outputs, want.outputs)):
            if not _same_table(have, exp):
                raise BundleError(f"{where}: {side} {[t.to_dict() for t in have]} disagree with the "
                                  f"design table {[t.to_dict() for t in exp]} for preset "
                                  f"{cfg.name!r}")
        data = tuple(_external_data(root, real_root, path, files))
        out[name] = StageEntry(name=name, path=path, precision=str(st.get("precision", "?")),
                               quantization=dict(st.get("quantization") or {}),
                               inputs=inputs, outputs=outputs, data_files=data)
    return out


def _same_table(have: tuple[TensorSpec, ...], want: tuple[TensorSpec, ...]) -> bool:
    """Same names, order and dtypes; ints equal; a symbolic dim stays symbolic."""
    if len(have) != len(want):
        return False
    for h, w in zip(have, want):
        if h.name != w.name or h.dtype != w.dtype or len(h.shape) != len(w.shape):
            return False
        for a, b in zip(h.shape, w.shape):
            if isinstance(b, str) != isinstance(a, str) or (isinstance(b, int) and a != b):
                return False
    return True


def _read_embeddings(root, real_root, emb: dict, files, cfg: ModelConfig) -> np.ndarray:
    if not isinstance(emb, dict) or "file" not in emb:
        raise BundleError(f"{root / MANIFEST}: embeddings must be {{file, dtype, shape}}")
    path = _listed(root, real_root, emb["file"], files, "embeddings")
    try:        # into memory we own: a memory map of a file truncated under the loop is a SIGBUS
        table = read_npy(path)
    except (ValueError, OSError, EOFError) as e:
        raise BundleError(f"{path}: not a readable .npy ({e})") from None
    want = (cfg.backbone.vocab_size, cfg.backbone.dim)
    if table.shape != want or list(table.shape) != list(emb.get("shape", [])) \
            or table.dtype.name != emb.get("dtype") or table.dtype.name not in ("float32", "float16"):
        raise BundleError(f"{path}: {table.dtype.name} {list(table.shape)}, the manifest says "
                          f"{emb.get('dtype')} {emb.get('shape')} and the model {list(want)} "
                          f"(float32 or float16)")
    table.flags.writeable = False           # shared by the planner and the reasoner
    return table


# --- ONNX external data --------------------------------------------------------------

def _external_data(root: Path, real_root: Path, onnx_path: Path, files: dict[str, Path]):
    """Yield the external-data files the graph names, each checked like a manifest path."""
    try:
        locations = onnx_external_locations(onnx_path)
    except ValueError as e:
        raise BundleError(f"{onnx_path}: not a readable ONNX model ({e})") from None
    hashed = {p.resolve().relative_to(real_root).as_posix() for p in files.values()}
    seen = set()
    for loc in locations:
        if loc in seen:
            continue
        seen.add(loc)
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
    file truncated while mapped is a SIGBUS)."""
    if not model:
        raise ValueError("empty file")
    out: list[str] = []
    _walk(memoryview(model), 0, len(model), "model", out)
    return out


# message -> {field number: message type of that (repeated) field}; only the paths that
# can reach a TensorProto. Field numbers from onnx/onnx.proto (IR version 10).
_SCHEMA = {
    "model": {7: "graph", 20: "training", 25: "function"},
    "training": {1: "graph", 2: "graph"},
    "function": {7: "node"},
    "graph": {1: "node", 5: "tensor", 15: "sparse"},
    "node": {5: "attribute"},
    "attribute": {5: "tensor", 6: "graph", 10: "tensor", 11: "graph", 22: "sparse", 23: "sparse"},
    "sparse": {1: "tensor", 2: "tensor"},
}
_TENSOR_EXTERNAL_DATA = 13       # TensorProto.external_data: repeated StringStringEntryProto


def _walk(buf, start: int, end: int, kind: str, out: list[str], depth: int = 0) -> None:
    if depth > 64:
        raise ValueError("nesting too deep")
    for field, wire, value in _fields(buf, start, end):
        if wire != 2:
            continue
        if kind == "tensor":
            if field == _TENSOR_EXTERNAL_DATA:
                entry = {f: bytes(buf[s:e]) for f, w, (s, e) in
                         ((f, w, v) for f, w, v in _fields(buf, *value) if w == 2)}
                if entry.get(1) == b"location":
                    try:
                        out.append(entry.get(2, b"").decode("utf-8"))
                    except UnicodeDecodeError:
                        raise ValueError("external data location is not UTF-8") from None
            continue
        child = _SCHEMA[kind].get(field)
        if child:
            _walk(buf, value[0], value[1], child, out, depth + 1)


def _varint(buf, i: int) -> tuple[int, int]:
    result = shift = 0
    while True:
        if i >= len(buf):
            raise ValueError("truncated varint")
        b = buf[i]
        i += 1
        result |= (b & 0x7F) << shift
        if not b & 0x80:
            return result, i
        shift += 7
        if shift > 63:
            raise ValueError("varint too long")


def _fields(buf, start: int, end: int):
    """(field number, wire type, value) of one message; value is (start, end) for wire 2."""
    i = start
    while i < end:
        key, i = _varint(buf, i)
        field, wire = key >> 3, key & 7
        if wire == 0:
            value, i = _varint(buf, i)
        elif wire == 1:
            value, i = None, i + 8
        elif wire == 5:
            value, i = None, i + 4
        elif wire == 2:
            n, i = _varint(buf, i)
            value, i = (i, i + n), i + n
        else:
            raise ValueError(f"unsupported protobuf wire type {wire}")
        if i > end:
            raise ValueError("truncated message")
        yield field, wire, value


def describe_bundle(bundle: Bundle) -> str:
    """`dsdrive-edge inspect DIR`: stages, precisions, sizes and the accuracy summary."""
    m = bundle.manifest
    lines = [f"bundle {bundle.root}: preset {bundle.config.name}, manifest v{m.get('version')}, "
             f"created {m.get('created', '?')}",
             f"{'stage':<12}{'precision':<11}{'MB':>9}  inputs -> outputs"]
    for name, st in bundle.stages.items():
        io = (", ".join(t.name for t in st.inputs) + " -> "
              + ", ".join(t.name for t in st.outputs))
        lines.append(f"{name:<12}{st.precision:<11}{st.weight_bytes / 2**20:>9.1f}  {io}")
    lines.append(f"total weights {bundle.weight_bytes / 2**20:.1f} MB; token table "
                 f"{bundle.embeddings.dtype} {list(bundle.embeddings.shape)}")
    for part, src in (m.get("weights") or {}).items():
        lines.append(f"weights {part}: {src}")
    for k, v in (m.get("versions") or {}).items():
        lines.append(f"built with {k} {v}")
    acc = m.get("accuracy") or {}
    wp, ppl, rs = acc.get("waypoint_error_m", {}).get("all"), acc.get("perplexity"), \
        acc.get("reasoning")
    if wp:
        lines.append(f"accuracy vs fp32 PyTorch: waypoint error mean {wp['mean']:.4f} m, "
                     f"p99 {wp['p99']:.4f} m, max {wp['max']:.4f} m")
    if ppl:
        lines.append(f"perplexity ({ppl.get('text_tokens')} tokens): {ppl['fp32']:.3f} -> "
                     f"{ppl['candidate']:.3f} (x{ppl['ratio']:.4f})")
    if rs:
        lines.append(f"reasoning tokens agreeing ({rs.get('answers')} x {rs.get('tokens')}): "
                     f"{rs.get('agreement', 0):.3f}")
    return "\n".join(lines)
