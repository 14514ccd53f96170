"""Export one stage wrapper to ONNX with the stage table's declared I/O, then check it.

Opset 18 (ScatterElements with reduction="max" for the pillar max). Two exporters:
"dynamo" (torch.export, torch's default) and "legacy" (TorchScript, dynamo=False); both
are told the table's names and dynamic axis "T", and the saved graph's I/O is rewritten
to the table's exact shapes (fixed dims as ints, "T" as the symbol), so the manifest and
the graph say the same thing whichever exporter ran.

torch is imported by the functions that export, so the graph helpers here (save_model,
quiet_logs, check_stage) and the modules that use them load without it.
"""
from __future__ import annotations

import ast
import contextlib
import io
import logging
import tempfile
import warnings
from collections import Counter
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import onnx

from quantize.fold import fold_batchnorm
from quantize.fuse import fuse_attention
from edge.contract import StageSpec

if TYPE_CHECKING:
    import torch

OPSET = 18
EXPORTERS = ("dynamo", "legacy")


class ExportError(RuntimeError):
    """A stage did not export or its graph disagrees with the stage table (one line)."""


def _torch_args(spec: StageSpec, feeds: dict[str, np.ndarray]) -> tuple[torch.Tensor, ...]:
    import torch
    return tuple(torch.from_numpy(np.ascontiguousarray(feeds[t.name])) for t in spec.inputs)


def _dynamic_shapes(spec: StageSpec) -> dict:
    import torch
    dims = {sym: torch.export.Dim(sym, min=lo, max=hi) for sym, (lo, hi) in spec.dynamic.items()}
    return {t.name: ({i: dims[d] for i, d in enumerate(t.shape) if isinstance(d, str)} or None)
            for t in spec.inputs}


def _dynamic_axes(spec: StageSpec) -> dict:
    return {t.name: named for t in spec.inputs + spec.outputs
            if (named := {i: d for i, d in enumerate(t.shape) if isinstance(d, str)})}


def declare_io(model: onnx.ModelProto, spec: StageSpec) -> None:
    """Rewrite the graph's I/O to the table's names, dtypes and shapes (in place).

    Raises ExportError when the exported graph has other names or dtypes, or a fixed
    dimension that contradicts the table (that is a wrapper bug, not a naming detail).
    """
    for side, values, table in (("input", model.graph.input, spec.inputs),
                                ("output", model.graph.output, spec.outputs)):
        names = [v.name for v in values]
        if names != [t.name for t in table]:
            raise ExportError(f"{spec.name}: graph {side}s {names} are not the table's "
                              f"{[t.name for t in table]}")
        for v, t in zip(values, table):
            tt = v.type.tensor_type
            dtype = np.dtype(onnx.helper.tensor_dtype_to_np_dtype(tt.elem_type)).name
            if dtype != t.dtype:
                raise ExportError(f"{spec.name}: {side} {t.name} is {dtype}, the table says {t.dtype}")
            have = list(tt.shape.dim)
            if have and len(have) != len(t.shape):
                raise ExportError(f"{spec.name}: {side} {t.name} has rank {len(have)}, "
                                  f"the table says {list(t.shape)}")
            for i, want in enumerate(t.shape):
                if have and have[i].HasField("dim_value") and isinstance(want, int) \
                        and have[i].dim_value != want:
                    raise ExportError(f"{spec.name}: {side} {t.name} dim {i} is "
                                      f"{have[i].dim_value}, the table says {want}")
            # ints -> dim_value, symbols ("T") -> dim_param
            tt.shape.CopyFrom(onnx.helper.make_tensor_type_proto(tt.elem_type, t.shape)
                              .tensor_type.shape)


def export_graph(module: torch.nn.Module, spec: StageSpec, feeds: dict[str, np.ndarray],
                 exporter: str = "dynamo") -> onnx.ModelProto:
    """Export `module` (a quantize.stages wrapper) at fp32: the graph with the table's I/O
    (declare_io) and nodes and weights named after modules, not yet folded or fused.

    feeds: example inputs by table name (a dynamic T must be > 1: torch.export
    specialises size-1 dimensions).
    """
    import torch
    if exporter not in EXPORTERS:
        raise ExportError(f"unknown exporter {exporter!r}; known: {', '.join(EXPORTERS)}")
    args = _torch_args(spec, feeds)
    names = dict(input_names=[t.name for t in spec.inputs],
                 output_names=[t.name for t in spec.outputs], opset_version=OPSET)
    log = io.StringIO()
    try:
        with torch.no_grad(), warnings.catch_warnings(), contextlib.redirect_stdout(log), \
                quiet_logs(), tempfile.TemporaryDirectory(prefix="dsdrive-export-") as tmp:
            warnings.simplefilter("ignore")
            if exporter == "dynamo":
                program = torch.onnx.export(module, args, dynamo=True, optimize=True,
                                            dynamic_shapes=_dynamic_shapes(spec), **names)
                model = program.model_proto
            else:                       # TorchScript writes a file (> 2 GB: external data)
                path = str(Path(tmp) / spec.file)
                torch.onnx.export(module, args, path, dynamo=False, do_constant_folding=True,
                                  dynamic_axes=_dynamic_axes(spec), **names)
                model = onnx.load(path)
    except Exception as e:
        first = (str(e).strip().splitlines() or [type(e).__name__])[0]
        raise ExportError(f"{spec.name}: {exporter} export failed: {first[:300]}") from e
    declare_io(model, spec)
    name_after_modules(model)
    model.producer_name = f"dsdrive-edge quantize ({exporter} exporter)"
    return model


def fold_and_fuse(model: onnx.ModelProto) -> dict[str, int]:
    """Rewrite an exported graph in place: BatchNorm folded into its Conv (quantize.fold),
    unmasked attention fused (quantize.fuse). Both counts go into the graph's metadata
    (`dsdrive.folded_batchnorm`, `dsdrive.fused_attention`): inspect and the tests see
    them. Returns {metadata key: count}."""
    counts = {"dsdrive.folded_batchnorm": fold_batchnorm(model),
              "dsdrive.fused_attention": fuse_attention(model)}
    for key, count in counts.items():
        if count:
            prop = model.metadata_props.add()
            prop.key, prop.value = key, str(count)
    return counts


def export_stage(module: torch.nn.Module, spec: StageSpec, feeds: dict[str, np.ndarray],
                 path: Path, exporter: str = "dynamo") -> Path:
    """export_graph, then fold_and_fuse, saved at `path` (large initializers in
    `<path>.data`) and checked; returns path. The graph every precision starts from."""
    model = export_graph(module, spec, feeds, exporter)
    fold_and_fuse(model)
    save_model(model, path)
    check_stage(path)
    return Path(path)


@contextlib.contextmanager
def quiet_logs():
    """torch.onnx's and onnxscript's chatter (optimizer notes, torchvision absent) and
    onnxruntime.quantization's advice (on the root logger): errors only, for the call."""
    loggers = [logging.getLogger(n) for n in ("torch.onnx", "onnxscript", "onnx_ir", None)]
    levels = [lg.level for lg in loggers]
    # Its import calls logging.basicConfig(level=INFO): import it now, restore after.
    import onnxruntime.quantization.matmul_nbits_quantizer  # noqa: F401
    for lg in loggers:
        lg.setLevel(logging.ERROR)
    try:
        yield
    finally:
        for lg, lv in zip(loggers, levels):
            lg.setLevel(lv)


def _scope(node: onnx.NodeProto) -> str | None:
    """The innermost module path the dynamo exporter recorded for a node, e.g.
    'llm.layers.0.self_attn.q_proj' (None for nodes outside any submodule)."""
    for p in node.metadata_props:
        if p.key == "pkg.torch.onnx.name_scopes":
            try:
                scopes = ast.literal_eval(p.value)
            except (ValueError, SyntaxError):
                return None
            return scopes[-2] if len(scopes) >= 2 and scopes[-2] else None
    return None


def name_after_modules(model: onnx.ModelProto) -> None:
    """Name nodes `/llm/layers/0/self_attn/q_proj/MatMul` and the weights the exporter
    folded (`val_26`, a transposed Linear weight) `llm.layers.0.self_attn.q_proj.weight_t`,
    so quantization settings, exclusions and profiles speak in checkpoint names."""
    inits = {t.name: t for t in model.graph.initializer}
    users = Counter(i for n in model.graph.node for i in n.input)
    taken = set(inits) | {n.name for n in model.graph.node}
    def fresh(base: str) -> str:
        name, k = base, 1
        while name in taken:
            name, k = f"{base}_{k}", k + 1
        taken.add(name)
        return name
    for n in model.graph.node:
        scope = _scope(n)
        if scope is None:
            continue
        n.name = fresh(f"/{scope.replace('.', '/')}/{n.op_type}")
        for j, i in enumerate(n.input):
            t = inits.get(i)
            if t is not None and i.startswith("val_") and users[i] == 1 and len(t.dims) >= 2:
                t.name = fresh(f"{scope}.weight" + ("_t" if n.op_type == "MatMul" else ""))
                n.input[j] = t.name


def save_model(model: onnx.ModelProto, path: Path) -> None:
    """Save with every initializer >= 1 KiB in `<name>.data` beside the graph."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    data = path.with_name(path.name + ".data")
    if data.exists():
        data.unlink()              # onnx appends to an existing data file
    onnx.save_model(model, str(path), save_as_external_data=True, all_tensors_to_one_file=True,
                    location=data.name, size_threshold=1024)


def check_stage(path: Path) -> None:
    """onnx.checker on a saved stage (path form: external data and > 2 GB graphs work)."""
    onnx.checker.check_model(str(path), full_check=True)
