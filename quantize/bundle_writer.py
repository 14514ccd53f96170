"""Write a bundle directory: stage graphs, token table, tokenizer, golden set, manifest v1.

The manifest follows docs/design.md exactly; every file but the manifest is listed in
`files` with its sha256 and size, external-data files included. The directory is written
next to its final place and renamed into it, so a crash never leaves a half bundle where
`run` looks for one. Only a bundle this writer made is ever replaced (`check_out_dir`).
"""
from __future__ import annotations

import datetime as _dt
import importlib
import json
import os
import shutil
import tempfile
import uuid
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import onnx

from edge.config import ModelConfig
from edge.contract import (EMBEDDING_SCALES, EMBEDDINGS, FORMAT, GOLDEN, MANIFEST, STAGES,
                           TOKENIZER, VERSION, StageSpec, TensorSpec, io_mismatch, sha256_file,
                           stage_specs)
from edge.paths import folder_problem
from edge.token_table import BLOCK, Q8Table, stored_table

EXTERNAL_MIN_BYTES = 1024     # initializers at least this big go to <stage>.onnx.data


class BundleWriteError(RuntimeError):
    """The bundle cannot be written as asked (one-line message)."""


@dataclass
class StageArtifact:
    """One stage ready for the bundle: its final graph and how it was made."""
    model: onnx.ModelProto | Path       # a graph (external data loaded) or its .onnx file
    precision: str                      # "fp32" | "int8" | "int4"
    quantization: dict = field(default_factory=dict)   # settings, recorded as given
    backend: str = "onnxruntime"        # the runtime the graph is built for (edge.targets)


def _version_of(module: str) -> str:
    try:
        return importlib.import_module(module).__version__
    except ImportError:                 # the writer itself needs no torch, nor OpenVINO
        return "not installed"


def versions() -> dict[str, str]:
    import onnxruntime
    try:
        from importlib.metadata import version
        own = version("dsdrive-edge")
    except Exception:
        own = "unknown"
    return {"torch": _version_of("torch"), "onnx": onnx.__version__,
            "onnxruntime": onnxruntime.__version__, "openvino": _version_of("openvino"),
            "dsdrive_edge": own}


def _dim(d) -> int | str:
    return d.dim_value if d.HasField("dim_value") else (d.dim_param or "?")


def graph_table(values) -> tuple[TensorSpec, ...]:
    """A graph's inputs or outputs as an I/O table (numpy dtype names)."""
    out = []
    for v in values:
        t = v.type.tensor_type
        dtype = np.dtype(onnx.helper.tensor_dtype_to_np_dtype(t.elem_type)).name
        out.append(TensorSpec(v.name, dtype, tuple(_dim(d) for d in t.shape.dim)))
    return tuple(out)


def check_graph_io(model: onnx.ModelProto, spec: StageSpec) -> None:
    """Raise BundleWriteError when the graph's I/O disagrees with the stage table."""
    for side, have, want in (("input", model.graph.input, spec.inputs),
                             ("output", model.graph.output, spec.outputs)):
        why = io_mismatch(side, graph_table(have), want, "of the graph", "in the stage table")
        if why:
            raise BundleWriteError(f"{spec.name}: {why}")


def load_stage_model(model: onnx.ModelProto | Path, with_data: bool = True) -> onnx.ModelProto:
    if isinstance(model, onnx.ModelProto):
        return model
    return onnx.load(str(model), load_external_data=with_data)


def save_stage(model: onnx.ModelProto, path: Path) -> list[str]:
    """Save a graph with its large initializers in `<file>.data` beside it.

    The caller's proto is left as it was (onnx's external-data save rewrites the one it
    is given). Returns the names of the files written (relative to path's folder).
    """
    model, given = onnx.ModelProto(), model
    model.CopyFrom(given)
    data_name = path.name + ".data"
    big = any(t.raw_data and len(t.raw_data) >= EXTERNAL_MIN_BYTES or
              t.data_location == onnx.TensorProto.EXTERNAL for t in model.graph.initializer)
    if not big:
        onnx.save_model(model, str(path))
        return [path.name]
    onnx.save_model(model, str(path), save_as_external_data=True, all_tensors_to_one_file=True,
                    location=data_name, size_threshold=EXTERNAL_MIN_BYTES)
    return [path.name, data_name]


def jsonable(obj):
    """numpy scalars and tuples in reports -> plain JSON."""
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not np.isfinite(obj):     # JSON has no inf / nan
        return str(obj)
    return obj


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def read_marker(folder: Path, name: str, fmt: str) -> dict | None:
    """The JSON object in folder/name when folder is a real directory and the object's
    `format` is fmt (our manifest or work-directory marker), else None."""
    if folder.is_symlink() or not folder.is_dir():
        return None
    try:
        obj = json.loads((folder / name).read_text())
    except (OSError, UnicodeDecodeError, ValueError, RecursionError):
        return None
    return obj if isinstance(obj, dict) and obj.get("format") == fmt else None


def is_our_bundle(path: Path) -> bool:
    """A directory this writer made: a manifest of our format, and nothing in it that the
    manifest does not list (a file a user added is not ours to delete)."""
    manifest = read_marker(path, MANIFEST, FORMAT)
    if manifest is None or not isinstance(manifest.get("files"), dict):
        return False
    listed = {MANIFEST, *map(str, manifest["files"])}
    dirs = {p.parent.as_posix() for p in map(Path, listed)} - {"."}
    for p in path.rglob("*"):
        rel = p.relative_to(path).as_posix()
        if p.is_symlink() or not (rel in listed and p.is_file() or rel in dirs and p.is_dir()):
            return False
    return True


def check_dir(path: Path, flag: str, is_ours, not_ours: str) -> None:
    """Raise BundleWriteError ("{flag} {path}: ...") unless `path` can be written without
    losing anything: a path that does not exist yet under a writable directory (parents
    are created), an empty directory, or a directory is_ours(path) accepts. Refused: a
    file, a symlink, any other directory (never deleted or overwritten; `not_ours` says
    why), a place that cannot be written."""
    path = Path(path)
    if path.is_symlink():
        raise BundleWriteError(f"{flag} {path}: is a symlink; give the directory itself")
    if path.exists():
        if not path.is_dir():
            raise BundleWriteError(f"{flag} {path}: exists and is not a directory")
        if any(path.iterdir()) and not is_ours(path):
            raise BundleWriteError(f"{flag} {path}: {not_ours}")
    why = folder_problem(path.parent if path.parent != path else path)
    if why:
        raise BundleWriteError(f"{flag} {path}: {why}")


def check_out_dir(out_dir: Path) -> None:
    """check_dir for --out, where a bundle this writer made is replaced. Called by
    `quantize` before any work and again before the swap."""
    check_dir(out_dir, "--out", is_our_bundle,
              "exists and is not a bundle written by dsdrive-edge (refusing to replace it; "
              "give a new or empty directory)")


def swap_in(new: Path, out_dir: Path) -> None:
    """Put the finished directory `new` at out_dir with renames only.

    An old bundle of ours is first renamed aside (`.NAME.old-…`, same parent), the new one
    renamed into place, and only then the old one removed; if the second rename fails the
    old one is put back. A crash between the two renames leaves the old bundle, whole, in
    `.NAME.old-…` and no bundle at out_dir (never a half one).
    """
    check_out_dir(out_dir)              # again: the directory may have changed meanwhile
    if not out_dir.exists() or not any(out_dir.iterdir()):
        os.rename(new, out_dir)         # onto an empty directory: atomic replace
        return
    old = out_dir.parent / f".{out_dir.name}.old-{uuid.uuid4().hex[:12]}"
    os.rename(out_dir, old)
    try:
        os.rename(new, out_dir)
    except BaseException:
        os.rename(old, out_dir)
        raise
    shutil.rmtree(old)                  # checked above: only files of our manifest


def _check_inputs(out_dir: Path, cfg: ModelConfig, stages: dict[str, StageArtifact],
                  embed_tokens: np.ndarray, golden_tolerance: dict[str, float],
                  overwrite: bool) -> dict[str, StageSpec]:
    """Everything write_bundle can refuse before writing a byte; returns the stage table."""
    if set(stages) != set(STAGES):
        raise BundleWriteError(f"stages {sorted(stages)} are not {list(STAGES)}")
    if out_dir.exists() and not overwrite:
        raise BundleWriteError(f"{out_dir} exists (pass overwrite to replace it)")
    specs = stage_specs(cfg)
    for name in STAGES:
        check_graph_io(load_stage_model(stages[name].model, with_data=False), specs[name])
    missing = set(golden_tolerance) ^ set(STAGES)
    if missing:
        raise BundleWriteError(f"golden tolerance must name every stage, not {sorted(missing)}")
    vocab, dim = cfg.backbone.vocab_size, cfg.backbone.dim
    if tuple(embed_tokens.shape) != (vocab, dim):
        raise BundleWriteError(f"embed_tokens shape {embed_tokens.shape} is not ({vocab}, {dim})")
    check_out_dir(out_dir)
    return specs


def _write_files(tmp: Path, specs: dict[str, StageSpec], stages: dict[str, StageArtifact],
                 embed_tokens: np.ndarray, tokenizer, golden: dict[str, np.ndarray]
                 ) -> tuple[dict, np.ndarray]:
    """Stage graphs, token table, tokenizer and golden set into tmp; returns the
    manifest's `stages` and the table as stored."""
    manifest_stages = {}
    for name in STAGES:
        art, spec = stages[name], specs[name]
        save_stage(load_stage_model(art.model), tmp / spec.file)
        manifest_stages[name] = {"file": spec.file, "precision": art.precision,
                                 "backend": art.backend,
                                 "quantization": jsonable(art.quantization),
                                 **spec.io_dict()}
    table = embed_tokens if isinstance(embed_tokens, Q8Table) else \
        stored_table(embed_tokens, all(stages[n].precision == "fp32" for n in STAGES))
    if isinstance(table, Q8Table):
        np.save(tmp / EMBEDDINGS, table.q)
        np.save(tmp / EMBEDDING_SCALES, table.d)
    else:
        np.save(tmp / EMBEDDINGS, table)
    if hasattr(tokenizer, "save"):
        tokenizer.save(tmp / TOKENIZER)
    else:
        shutil.copyfile(tokenizer, tmp / TOKENIZER)
    np.savez_compressed(tmp / GOLDEN, **{k: np.asarray(v) for k, v in golden.items()})
    return manifest_stages, table


def embeddings_entry(table: np.ndarray | Q8Table) -> dict:
    """The manifest's `embeddings`: the table's file, dtype and shape, and a Q8_0 table's
    scales (edge.token_table)."""
    if not isinstance(table, Q8Table):
        return {"file": EMBEDDINGS, "dtype": table.dtype.name, "shape": list(table.shape)}
    return {"file": EMBEDDINGS, "dtype": "int8", "shape": list(table.shape),
            "format": "Q8_0", "block_size": BLOCK,
            "scales": {"file": EMBEDDING_SCALES, "dtype": "float16",
                       "shape": list(table.d.shape)}}


def file_table(root: Path) -> dict[str, dict]:
    """{relative path: {sha256, bytes}} of every file under root, made world-readable."""
    files = {}
    for p in sorted(root.rglob("*")):
        if p.is_file():
            p.chmod(0o644)              # onnx writes external data 0600
            files[p.relative_to(root).as_posix()] = {"sha256": sha256_file(p),
                                                     "bytes": p.stat().st_size}
    return files


def write_bundle(out_dir: Path, *, cfg: ModelConfig, stages: dict[str, StageArtifact],
                 embed_tokens: np.ndarray, tokenizer, golden: dict[str, np.ndarray],
                 golden_tolerance: dict[str, float], weights: dict[str, str],
                 accuracy: dict, overwrite: bool = True, build: dict | None = None,
                 target: dict | None = None) -> Path:
    """Write the bundle into out_dir (an old bundle of ours there is replaced whole when
    overwrite; anything else there is refused, see check_out_dir). Returns out_dir.

    tokenizer: an object with `save(path)` (edge.tokenizer.Tokenizer) or the path of a
    tokenizer.json to copy. golden: {"{stage}.in.{name}" | "{stage}.out.{name}": array}.
    embed_tokens [V, D]: a Q8Table as it is, or fp32, stored as fp32 when every stage is
    fp32, else as Q8_0 (edge.token_table.stored_table).
    build: what the bundle was built from (quantize.build_key), kept as the manifest's
    "build" for `quantize --reuse`. target: {name, measured_ms, ...} (quantize.target),
    the manifest's "target"; None writes none (every stage then must be onnxruntime's).
    """
    out_dir = Path(out_dir)
    specs = _check_inputs(out_dir, cfg, stages, embed_tokens, golden_tolerance, overwrite)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    # Beside its final place (same file system, so the swap is a rename), under a name
    # no one else uses: nothing that was there is touched.
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.tmp-", dir=out_dir.parent))
    tmp.chmod(0o777 & ~_umask())        # mkdtemp makes it 0700; a bundle is as mkdir makes it
    try:
        manifest_stages, table = _write_files(tmp, specs, stages, embed_tokens, tokenizer,
                                              golden)
        manifest = {
            "format": FORMAT,
            "version": VERSION,
            "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
            "preset": cfg.name,
            "model": cfg.to_dict(),
            "stages": manifest_stages,
            "embeddings": embeddings_entry(table),
            "tokenizer": TOKENIZER,
            "golden": {"file": GOLDEN,
                       "tolerance": {n: float(golden_tolerance[n]) for n in STAGES}},
            "files": file_table(tmp),
            "versions": versions(),
            "weights": dict(weights),
            "accuracy": jsonable(accuracy),
        }
        if target is not None:
            manifest["target"] = jsonable(target)
        if build is not None:
            manifest["build"] = jsonable(build)
        (tmp / MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n")
        swap_in(tmp, out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out_dir
