"""`quantize` end to end: reference model -> fp32 stage graphs -> chosen precisions ->
accuracy report -> golden set -> verified bundle.

Library code: raises QuantizeError (one line) and reports progress through a callback;
cli/quantize_cmd.py prints.
"""
from __future__ import annotations

import shutil
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from edge.config import ModelConfig, get_preset
from edge.contract import STAGES, stage_specs

FP32_ATOL = 1e-4          # fp32 graph vs PyTorch, per unit of output scale (max(1, |out|max))


class QuantizeError(RuntimeError):
    """quantize cannot produce the bundle as asked (one-line message)."""


@dataclass
class QuantizeOptions:
    preset: str = "smol"
    weights: object | None = None            # edge.model.build.WeightSources; None = default
    precision: dict[str, str] = field(default_factory=dict)   # stage -> fp32|int8|int4
    out: Path | None = None
    eval_episodes: int = 6                    # instructions
    eval_frames: int = 8                      # frames per instruction (= steps)
    calib_frames: int = 16                    # encoder static-int8 calibration frames
    reason_tokens: int = 64                   # greedy tokens compared (<= max_new_tokens)
    max_waypoint_error: float | None = None   # m, against the p99 over all horizons
    exporter: str = "dynamo"
    seed: int = 1


@dataclass
class BuildResult:
    out: Path
    manifest: dict
    report: dict
    sizes: dict[str, int]                     # stage -> bytes (graph + external data)
    parity: dict[str, float]                  # fp32 graph vs PyTorch, max abs diff
    timings: dict[str, float]                 # step -> s


def load_tokenizer(weights, cfg: ModelConfig):
    """The backbone's tokenizer: from a Hugging Face folder's tokenizer.json, else from the
    GGUF (SmolLM2's when no backbone weights are given: its 49152-token vocabulary is
    every preset's but llama-1b's)."""
    from edge.tokenizer import Tokenizer
    from edge.weights.gguf_llama import find_smollm2_gguf
    src = getattr(weights, "backbone", None)
    if src and Path(src).is_dir():
        return Tokenizer.from_file(Path(src) / "tokenizer.json")
    if src and str(src).endswith(".gguf"):
        return Tokenizer.from_gguf(src)
    return Tokenizer.from_gguf(find_smollm2_gguf())


def stage_bytes(path: Path) -> int:
    data = path.with_name(path.name + ".data")
    return path.stat().st_size + (data.stat().st_size if data.exists() else 0)


def _max_abs(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> float:
    return max(float(np.abs(a[k].astype(np.float64) - b[k]).max()) for k in a)


def _scale(outs: dict[str, np.ndarray]) -> float:
    return max(1.0, max(float(np.abs(v).max()) for v in outs.values()))


def _ort_run(path: Path, spec, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    import onnxruntime as ort
    so = ort.SessionOptions()
    so.log_severity_level = 3
    s = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
    return dict(zip([t.name for t in spec.outputs],
                    s.run(None, {t.name: feeds[t.name] for t in spec.inputs})))


def golden_set(paths: dict[str, Path], specs, feeds: dict[str, dict], torch_outs: dict[str, dict],
               precisions: dict[str, str]) -> tuple[dict[str, np.ndarray], dict[str, float]]:
    """golden.npz arrays ({stage}.in/out.{name}) from the bundle's own graphs, and the atol
    per stage the runtime holds itself to.

    fp32: 1e-4 x output scale (another host's fp32 kernels differ by rounding only).
    Quantized: the graph's own distance from fp32 PyTorch on these inputs (at least the
    fp32 atol): a host that lands farther from golden than quantization moved the graph
    from fp32 is broken.
    """
    golden, tol = {}, {}
    for name in STAGES:
        outs = _ort_run(paths[name], specs[name], feeds[name])
        for k, v in feeds[name].items():
            golden[f"{name}.in.{k}"] = v
        for k, v in outs.items():
            golden[f"{name}.out.{k}"] = v
        base = FP32_ATOL * _scale(outs)
        tol[name] = base if precisions[name] == "fp32" else max(base, _max_abs(outs, torch_outs[name]))
    return golden, tol


def build_bundle(opts: QuantizeOptions,
                 progress: Callable[[str, str], None] = lambda kind, msg: None) -> BuildResult:
    """Build and write the bundle for opts; returns what was written and measured.

    progress(kind, message): kind "step" starts a step, "done" ends it, "status" is a
    transient line inside a step.
    """
    from edge.model.build import build_model
    from quantize.bundle_writer import BundleWriteError, StageArtifact, write_bundle
    from quantize.export import export_stage
    from quantize.precision import QuantContext, quantize_stage
    from quantize.report import OrtSide, TorchSide, calibration_feeds, compare, eval_data, run_side
    from quantize.stages import example_inputs, run_torch, stage_modules

    if opts.out is None:
        raise QuantizeError("no output directory given")
    try:
        cfg = get_preset(opts.preset)
    except ValueError as e:
        raise QuantizeError(str(e)) from None
    precisions = {s: opts.precision.get(s, "fp32") for s in STAGES}
    timings: dict[str, float] = {}
    t_all = time.perf_counter()

    def step(name: str, msg: str):
        progress("step", msg)
        return _Timer(name, timings, progress)

    with step("model", f"building the {cfg.name} reference model"):
        model, provenance = build_model(cfg, opts.weights)
        tokenizer = load_tokenizer(opts.weights, cfg)
    with step("data", "reading sensor frames (SyntheticSource) for calibration and evaluation"):
        calib = calibration_feeds(cfg, tokenizer, opts.calib_frames)
        data = eval_data(cfg, tokenizer, opts.eval_episodes, opts.eval_frames, seed=opts.seed)
        first = calib[0]
        feeds = example_inputs(model, {k: v for k, v in first.items()
                                       if not k.startswith("instruction")},
                               first["instruction_ids"], first["instruction_mask"],
                               bos_id=tokenizer.bos_id)
    specs, modules = stage_specs(cfg), stage_modules(model)
    work = Path(tempfile.mkdtemp(prefix="dsdrive-quantize-"))
    try:
        fp32_paths, final_paths, settings, parity, torch_outs = {}, {}, {}, {}, {}
        for name in STAGES:
            with step(f"export.{name}", f"exporting {name} (fp32, {opts.exporter})"):
                fp32_paths[name] = export_stage(modules[name], specs[name], feeds[name],
                                                work / "fp32" / specs[name].file, opts.exporter)
                torch_outs[name] = run_torch(modules[name], specs[name], feeds[name])
                parity[name] = _max_abs(_ort_run(fp32_paths[name], specs[name], feeds[name]),
                                        torch_outs[name])
                if parity[name] > FP32_ATOL * _scale(torch_outs[name]):
                    raise QuantizeError(f"{name}: fp32 graph differs from PyTorch by "
                                        f"{parity[name]:.2e} (> {FP32_ATOL:g} x output scale)")
        for name in STAGES:
            with step(f"quantize.{name}", f"{name}: {precisions[name]}"):
                final_paths[name] = work / "final" / specs[name].file
                final_paths[name].parent.mkdir(parents=True, exist_ok=True)
                ctx = QuantContext(calibration=lambda: iter(calib), workdir=work,
                                   log=lambda m: progress("status", m))
                settings[name] = quantize_stage(name, precisions[name], fp32_paths[name],
                                                final_paths[name], ctx)
                settings[name]["exporter"] = opts.exporter
        all_fp32 = all(p == "fp32" for p in precisions.values())
        table32 = model.llm_model.embed_tokens.weight.detach().numpy()
        table = table32 if all_fp32 else table32.astype(np.float16)
        with step("evaluate", "accuracy against the PyTorch fp32 reference"):
            n_tok = min(opts.reason_tokens, cfg.reasoning.max_new_tokens)
            status = lambda m: progress("status", m)
            ref = run_side(TorchSide(model), data, n_tok, status)
            cand_side = OrtSide(final_paths, cfg, table, label="bundle")
            cand = run_side(cand_side, data, n_tok, status)
            report = compare(ref, cand, data, cfg, table32, cand_side)
            report["precision"] = dict(precisions)
            report["fp32_stage_parity_max_abs"] = parity
        p99 = report["waypoint_error_m"]["all"]["p99"]
        if opts.max_waypoint_error is not None and p99 > opts.max_waypoint_error:
            raise QuantizeError(f"waypoint error p99 {p99:.4f} m exceeds --max-waypoint-error "
                                f"{opts.max_waypoint_error:g} m; no bundle written (try a "
                                f"higher precision, e.g. --precision int8 or fp32)")
        with step("write", f"writing the bundle to {opts.out}"):
            golden, tol = golden_set(final_paths, specs, feeds, torch_outs, precisions)
            arts = {n: StageArtifact(final_paths[n], precisions[n], settings[n]) for n in STAGES}
            try:
                write_bundle(Path(opts.out), cfg=cfg, stages=arts, embed_tokens=table,
                             tokenizer=tokenizer, golden=golden, golden_tolerance=tol,
                             weights=provenance, accuracy=report)
            except (BundleWriteError, OSError) as e:
                raise QuantizeError(f"writing the bundle to {opts.out}: {e}") from None
        with step("verify", "verifying the written bundle (runtime.bundle.load_bundle)"):
            from runtime.bundle import BundleError, load_bundle
            try:
                bundle = load_bundle(Path(opts.out))
            except BundleError as e:
                raise QuantizeError(f"the written bundle does not load: {e}") from None
        sizes = {n: stage_bytes(final_paths[n]) for n in STAGES}
    finally:
        shutil.rmtree(work, ignore_errors=True)
    timings["total"] = time.perf_counter() - t_all
    return BuildResult(Path(opts.out), bundle.manifest, report, sizes, parity, timings)


class _Timer:
    def __init__(self, name, timings, progress):
        self.name, self.timings, self.progress = name, timings, progress

    def __enter__(self):
        self.t = time.perf_counter()
        return self

    def __exit__(self, exc_type, exc, tb):
        dt = time.perf_counter() - self.t
        self.timings[self.name] = dt
        if exc_type is None:
            self.progress("done", f"{dt:.1f} s")
        return False
