"""`quantize` end to end, in named stages, each a function with explicit inputs and outputs:

    build      preset + weights        -> Reference (torch model, provenance, tokenizer)
    read_data  Reference + counts      -> Data (calibration frames, evaluation data, feeds)
    export     Reference + Data        -> Fp32Graph per stage  (workdir fp32/, parity)
    fold_fuse  Fp32Graph               -> Fp32Graph per stage  (workdir fused/, parity)
    quantize   fused graph + precision -> quantized graph + settings  (workdir quantized/)
    evaluate   Reference + graphs      -> the accuracy report  (workdir report.json)
    write      graphs + report         -> the bundle at --out
    verify     the bundle directory    -> runtime.bundle.Bundle (it loads)

`build_bundle` runs them in that order; quantize.measure (bench/quantize_variants.py)
reuses build .. fold_fuse and evaluate. Library code: raises QuantizeError (one line) and
reports progress through a callback; training.quantize_job calls it for the command.
"""
from __future__ import annotations

import contextlib
import functools
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import onnx

from edge.config import DEFAULT_PRESET, ModelConfig, get_preset
from edge.contract import STAGES, Precision, StageSpec, stage_specs
from edge.model.build import backbone_gguf, build_model
from edge.targets import ONNXRUNTIME, host_target
from edge.token_table import Q8Table, stored_table
from edge.tokenizer import Tokenizer
from edge.weights.gguf_llama import find_smollm2_gguf
from quantize.build_key import build_key
from quantize.bundle_writer import BundleWriteError, StageArtifact, check_out_dir, write_bundle
from quantize.export import ExportError, check_stage, export_graph, fold_and_fuse, save_model
from quantize.gptq import backbone_calibration
from quantize.native import checkpoint_blocks
from quantize.precision import (DEFAULT_SPEC, PrecisionError, QuantContext, parse_precision,
                                quantize_stage, resolve_precision)
from quantize.report import GraphSide, TorchSide, calibration_feeds, compare, eval_data, run_side
from quantize.stage_set import StageSet
from quantize.stages import STAGE_MODULES, example_inputs, run_torch
from quantize.target import TargetError, choose_backends, output_scale, parse_backends
from quantize.workdir import Workdir, WorkdirError, check_workdir
from runtime.bundle import BundleError, load_bundle
from runtime.stages import FIXED_SHAPE_STAGES, BundleStages, cpu_session

FP32_ATOL = 1e-4          # fp32 graph vs PyTorch, per unit of output scale (max(1, |out|max))

Progress = Callable[[str, str], None]      # (kind: step | done | status, message)
Status = Callable[[str], None]


class QuantizeError(RuntimeError):
    """quantize cannot produce the bundle as asked (one-line message)."""


class BackendChoiceError(QuantizeError):
    """A stage's backend that --backend fixed cannot be built or run (exit 2: what was
    asked for cannot be had; an optional backend that fails otherwise costs a warning)."""


@dataclass
class QuantizeOptions:
    """What `quantize` builds. The defaults are the CLI's (cli/quantize_cmd.py reads them
    from here): the default preset, the default precision mix, 6 x 8 evaluation frames,
    16 calibration frames, 64 reasoning tokens compared."""
    preset: str = DEFAULT_PRESET
    weights: object | None = None            # edge.model.build.WeightSources; None = default
    # stage -> fp32|int8|int4; stages left out take the default mix (as --precision does)
    precision: dict[str, str] = field(default_factory=lambda: parse_precision(DEFAULT_SPEC))
    out: Path | None = None
    workdir: Path | None = None               # keep every stage's outputs here (else a temp dir)
    eval_episodes: int = 6                    # instructions
    eval_frames: int = 8                      # frames per instruction (= steps)
    calib_frames: int = 16                    # encoder static-int8 calibration frames
    int4_method: str = "rtn"                  # int4 off the checkpoint's grid (INT4_METHODS)
    reason_tokens: int = 64                   # greedy tokens compared (<= max_new_tokens)
    max_waypoint_error: float | None = None   # m, against the p99 over all horizons
    exporter: str = "dynamo"
    seed: int = 1                             # SyntheticSource seed of the evaluation frames
    target: str = field(default_factory=host_target)   # edge.targets: the graphs it runs best
    backends: dict[str, str] = field(default_factory=dict)  # stage -> backend, fixed (not timed)


@dataclass
class BuildResult:
    out: Path
    manifest: dict
    report: dict
    sizes: dict[str, int]                     # stage -> bytes (graph + external data)
    parity: dict[str, float]                  # fp32 graph vs PyTorch, max abs diff
    timings: dict[str, float]                 # step -> s


@dataclass
class Reference:
    """build's output: the fp32 PyTorch reference and what it was built from."""
    cfg: ModelConfig
    model: object                             # edge.model.dsdrive.DSDrive
    provenance: dict[str, str]                # part -> weight source (the manifest's weights)
    tokenizer: object                         # edge.tokenizer.Tokenizer
    backbone_gguf: Path | None = None         # the GGUF the backbone came from (its blocks)
    # token_tables' results by "every stage fp32": made once, not per evaluation and write
    tables: dict = field(default_factory=dict, repr=False, compare=False)


@dataclass
class Data:
    """read_data's output: SyntheticSource frames for calibration, evaluation and export."""
    calib: list[dict[str, np.ndarray]]        # encoder inputs, one dict per frame
    eval: object                              # quantize.report.EvalData
    feeds: dict[str, dict[str, np.ndarray]]   # stage -> example inputs (export, golden set)
    backbone_calib: Callable[[], list] | None = None  # GPTQ's feeds (quantize.gptq), made once


@dataclass
class Fp32Graph:
    """One stage at fp32 (export's or fold_fuse's output) and its distance from PyTorch."""
    path: Path
    torch_out: dict[str, np.ndarray]          # the stage wrapper's outputs on Data.feeds
    parity: float                             # max |graph - PyTorch| over its outputs


# ----------------------------------------------------------------------------- helpers

def load_tokenizer(weights, cfg: ModelConfig):
    """The backbone's tokenizer: from a Hugging Face folder's tokenizer.json, else from the
    GGUF (SmolLM2's when no backbone weights are given: its 49152-token vocabulary is
    every preset's but llama-1b's)."""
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


def _ort_run(path: Path, spec: StageSpec, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    s = cpu_session(path, fixed_shapes=spec.name in FIXED_SHAPE_STAGES)
    return dict(zip([t.name for t in spec.outputs],
                    s.run(None, {t.name: feeds[t.name] for t in spec.inputs})))


def token_tables(ref: Reference, precisions: dict[str, str]
                 ) -> tuple[np.ndarray, np.ndarray | Q8Table]:
    """(the fp32 token table [V, D], the table as the bundle stores it: fp32 when every
    stage is fp32, else Q8_0, edge.token_table), made once per reference: Q8_0 of
    llama-1b's 128256 x 2048 table took 8.8 s and 2.1 GB of temporaries here."""
    all_fp32 = all(p == Precision.FP32 for p in precisions.values())
    if all_fp32 not in ref.tables:
        table32 = ref.model.llm_model.embed_tokens.weight.detach().numpy()
        ref.tables[all_fp32] = (table32, stored_table(table32, all_fp32))
    return ref.tables[all_fp32]


def golden_set(cfg: ModelConfig, s: StageSet) -> tuple[dict[str, np.ndarray], dict[str, float]]:
    """golden.npz arrays ({stage}.in/out.{name}) from the bundle's own graphs, each on its
    backend, and the atol per stage the runtime holds itself to.

    fp32: 1e-4 x output scale (another host's fp32 kernels differ by rounding only).
    Quantized, or computed at bf16 by OpenVINO: the graph's own distance from fp32
    PyTorch on these inputs (at least the fp32 atol): a host that lands farther from
    golden than quantization moved the graph from fp32 is broken.
    """
    stages = BundleStages.from_files(cfg, s.paths, None, s.backends, s.settings)
    specs = stage_specs(cfg)
    golden, tol = {}, {}
    for name in STAGES:
        feeds = s.feeds[name]
        outs = dict(zip([t.name for t in specs[name].outputs],
                        stages.run_outputs(name, {t.name: feeds[t.name]
                                                  for t in specs[name].inputs})))
        golden.update({f"{name}.in.{k}": v for k, v in feeds.items()})
        golden.update({f"{name}.out.{k}": v for k, v in outs.items()})
        base = FP32_ATOL * output_scale(outs)
        exact = (s.precisions[name] == Precision.FP32
                 and s.settings[name].get("inference_precision", "f32") == "f32")
        tol[name] = base if exact else max(base, _max_abs(outs, s.torch_outs[name]))
        if s.backends[name] != ONNXRUNTIME:
            # The runtime's fallback (onnxruntime on the same graph, where OpenVINO is
            # missing) computes it with other kernels: its distance is admitted too.
            fallback = _ort_run(s.paths[name], specs[name], feeds)
            tol[name] = max(tol[name], _max_abs(fallback, outs))
    return golden, tol


# ----------------------------------------------------------------------------- the stages

def build(cfg: ModelConfig, weights=None) -> Reference:
    """The fp32 PyTorch model with its weights (edge.model.build) and its tokenizer."""
    model, provenance = build_model(cfg, weights)
    return Reference(cfg, model, provenance, load_tokenizer(weights, cfg),
                     backbone_gguf(cfg, weights))


def read_data(ref: Reference, calib_frames: int, eval_episodes: int, eval_frames: int,
              seed: int = 1) -> Data:
    """Calibration frames, evaluation episodes and each stage's example inputs (from the
    first calibration frame)."""
    calib = calibration_feeds(ref.cfg, ref.tokenizer, calib_frames)
    data = eval_data(ref.cfg, ref.tokenizer, eval_episodes, eval_frames, seed=seed)
    first = calib[0]
    feeds = example_inputs(ref.model, {k: v for k, v in first.items()
                                       if not k.startswith("instruction")},
                           first["instruction_ids"], first["instruction_mask"],
                           bos_id=ref.tokenizer.bos_id)
    backbone_calib = functools.cache(lambda: backbone_calibration(ref, ref.tokenizer))
    return Data(calib, data, feeds, backbone_calib)


def _checked(name: str, what: str, path: Path, spec: StageSpec, feeds: dict[str, np.ndarray],
             torch_out: dict[str, np.ndarray]) -> Fp32Graph:
    """The graph at path against PyTorch's outputs; QuantizeError past FP32_ATOL."""
    parity = _max_abs(_ort_run(path, spec, feeds), torch_out)
    if parity > FP32_ATOL * output_scale(torch_out):
        raise QuantizeError(f"{name}: {what} differs from PyTorch by {parity:.2e} "
                            f"(> {FP32_ATOL:g} x output scale)")
    return Fp32Graph(path, torch_out, parity)


def export(name: str, ref: Reference, data: Data, dst: Path, exporter: str) -> Fp32Graph:
    """Stage `name` exported at fp32 to dst (as exported: I/O declared, nodes named),
    checked (onnx.checker) and held to PyTorch within FP32_ATOL x output scale."""
    spec, feeds = stage_specs(ref.cfg)[name], data.feeds[name]
    module = STAGE_MODULES[name](ref.model).eval()
    try:
        save_model(export_graph(module, spec, feeds, exporter), dst)
    except ExportError as e:
        raise QuantizeError(str(e)) from e
    check_stage(dst)
    return _checked(name, "fp32 graph", dst, spec, feeds, run_torch(module, spec, feeds))


def fold_fuse(name: str, cfg: ModelConfig, src: Fp32Graph, data: Data, dst: Path) -> Fp32Graph:
    """src's graph with BatchNorm folded and attention fused (quantize.export.fold_and_fuse)
    at dst, checked and held to PyTorch again: what every precision starts from."""
    model = onnx.load(str(src.path))
    fold_and_fuse(model)
    save_model(model, dst)
    check_stage(dst)
    return _checked(name, "fp32 graph (folded and fused)", dst, stage_specs(cfg)[name],
                    data.feeds[name], src.torch_out)


def blocks_reader(ref: Reference):
    """() -> (source, {weight name: Q4_1 blocks}) of the reference's backbone GGUF."""
    bb = ref.cfg.backbone
    return lambda: checkpoint_blocks(ref.backbone_gguf, bb.n_heads, bb.n_kv_heads)


def quantize(name: str, precision: str, src: Path, dst: Path, data: Data, scratch: Path,
             status: Status = lambda m: None, blocks=None, int4_method: str = "rtn") -> dict:
    """src (fp32) -> dst in `precision` through the stage's recipe; returns its settings.
    blocks: blocks_reader's function (the checkpoint's own 4-bit blocks), or None."""
    ctx = QuantContext(calibration=stage_calibration(name, data), checkpoint_blocks=blocks,
                       workdir=scratch, log=status)
    return quantize_stage(name, precision, src, dst, ctx, int4_method=int4_method)


def stage_calibration(name: str, data: Data) -> Callable[[], list]:
    """The stage's calibration feeds: the backbone's sequences (GPTQ), else encoder frames."""
    if name == "backbone" and data.backbone_calib is not None:
        return data.backbone_calib
    return lambda: iter(data.calib)


def reference_results(ref: Reference, data: Data, reason_tokens: int,
                      status: Status = lambda m: None):
    """The PyTorch side of the accuracy report over the evaluation data (SideResults)."""
    return run_side(TorchSide(ref.model), data.eval, _n_tokens(ref.cfg, reason_tokens), status)


def evaluate(ref: Reference, data: Data, ref_results, s: StageSet, reason_tokens: int,
             label: str = "bundle", status: Status = lambda m: None) -> dict:
    """The accuracy report of the stage graphs s.paths, each on its backend, against
    reference_results."""
    table32, table = token_tables(ref, s.precisions)
    side = GraphSide(s.paths, ref.cfg, table, label=label, backends=s.backends,
                     settings=s.settings or None)
    cand = run_side(side, data.eval, _n_tokens(ref.cfg, reason_tokens), status)
    return compare(ref_results, cand, data.eval, ref.cfg, table32, side)


def _n_tokens(cfg: ModelConfig, reason_tokens: int) -> int:
    return min(reason_tokens, cfg.reasoning.max_new_tokens)


def check_accuracy(report: dict, max_waypoint_error: float | None) -> None:
    """QuantizeError when the waypoint error p99 exceeds the bound (no bundle written)."""
    p99 = report["waypoint_error_m"]["all"]["p99"]
    if max_waypoint_error is not None and p99 > max_waypoint_error:
        raise QuantizeError(f"waypoint error p99 {p99:.4f} m exceeds --max-waypoint-error "
                            f"{max_waypoint_error:g} m; no bundle written (try a "
                            f"higher precision, e.g. --precision int8 or fp32)")


def write(out: Path, ref: Reference, s: StageSet, report: dict, build: dict | None = None,
          target: dict | None = None) -> None:
    """The bundle at out: graphs, token table, tokenizer, golden set, manifest (with
    `build`, what it was built from: quantize.build_key; `target` and each stage's
    backend, quantize.target)."""
    golden, tol = golden_set(ref.cfg, s)
    arts = {n: StageArtifact(s.paths[n], s.precisions[n], s.settings[n], s.backends[n])
            for n in STAGES}
    try:
        write_bundle(Path(out), cfg=ref.cfg, stages=arts,
                     embed_tokens=token_tables(ref, s.precisions)[1],
                     tokenizer=ref.tokenizer, golden=golden, golden_tolerance=tol,
                     weights=ref.provenance, accuracy=report, build=build, target=target)
    except (BundleWriteError, OSError) as e:
        raise QuantizeError(f"writing the bundle to {out}: {e}") from None


def verify(out: Path):
    """The written bundle through the runtime's loader (hashes, I/O tables, versions)."""
    try:
        return load_bundle(Path(out))
    except BundleError as e:
        raise QuantizeError(f"the written bundle does not load: {e}") from None


# ----------------------------------------------------------------------------- the sequence

def check_options(opts: QuantizeOptions) -> tuple[ModelConfig, dict[str, Precision]]:
    """What build_bundle refuses before any work: the preset, the precision, --out and
    --workdir (the CLI runs the same checks first, for exit code 2)."""
    if opts.out is None:
        raise QuantizeError("no output directory given")
    try:
        cfg = get_preset(opts.preset)
        precisions = resolve_precision(opts.precision)
        check_out_dir(Path(opts.out))
        parse_backends(",".join(f"{k}={v}" for k, v in opts.backends.items()), opts.target)
        if opts.workdir is not None:
            check_workdir(Path(opts.workdir), Path(opts.out))
    except (ValueError, PrecisionError, BundleWriteError, WorkdirError) as e:
        raise QuantizeError(str(e)) from None
    return cfg, precisions


def build_bundle(opts: QuantizeOptions, progress: Progress = lambda kind, msg: None
                 ) -> BuildResult:
    """Build and write the bundle for opts; returns what was written and measured.

    progress(kind, message): kind "step" starts a step, "done" ends it, "status" is a
    transient line inside a step, "warn" a line that must stay (an optional backend that
    failed for a stage). With opts.workdir every stage's output stays there,
    and an error names the folder.
    """
    cfg, prec = check_options(opts)
    steps = _Steps(progress)
    with Workdir.open(opts.workdir, cfg.name, Path(opts.out)) as work:
        try:
            result = _run_stages(opts, cfg, prec, work, steps)
        except QuantizeError as e:
            if not work.keep:
                raise
            raise type(e)(f"{e} (stage outputs so far: {work.root})") from None
    result.timings = steps.total()
    return result


def _run_stages(opts: QuantizeOptions, cfg: ModelConfig, prec: dict[str, Precision],
                work: Workdir, run: "_Steps") -> BuildResult:
    """build -> read_data -> export -> fold_fuse -> quantize -> choose_backends -> evaluate
    -> write -> verify."""
    with run.step("model", f"building the {cfg.name} reference model"):
        ref = build(cfg, opts.weights)
    with run.step("data", "reading sensor frames (SyntheticSource) for calibration and "
                          "evaluation"):
        data = read_data(ref, opts.calib_frames, opts.eval_episodes, opts.eval_frames, opts.seed)
    files = {n: sp.file for n, sp in stage_specs(cfg).items()}
    raw, fused = {}, {}
    for name in STAGES:
        with run.step(f"export.{name}", f"exporting {name} (fp32, {opts.exporter})"):
            raw[name] = export(name, ref, data, work.graph("fp32", files[name]), opts.exporter)
            fused[name] = fold_fuse(name, cfg, raw[name], data, work.graph("fused", files[name]))
    s = StageSet(paths={n: work.graph("quantized", files[n]) for n in STAGES}, precisions=prec,
                 fp32={n: raw[n].path for n in STAGES}, feeds=data.feeds,
                 torch_outs={n: raw[n].torch_out for n in STAGES})
    for name in STAGES:
        with run.step(f"quantize.{name}", f"{name}: {prec[name]}"):
            s.settings[name] = quantize(name, prec[name], fused[name].path, s.paths[name], data,
                                        work.scratch, run.status, blocks_reader(ref),
                                        opts.int4_method)
            s.settings[name]["exporter"] = opts.exporter
    try:
        target = choose_backends(opts, cfg, s, lambda n: work.graph("openvino", files[n]), run,
                                 blocks_reader(ref))
    except TargetError as e:
        raise BackendChoiceError(str(e)) from None
    parity = {n: fused[n].parity for n in STAGES}
    with run.step("evaluate", "accuracy against the PyTorch fp32 reference"):
        report = evaluate(ref, data, reference_results(ref, data, opts.reason_tokens, run.status),
                          s, opts.reason_tokens, status=run.status)
        report["precision"] = dict(prec)
        report["backends"] = dict(s.backends)
        report["backend_fallbacks"] = dict(target.get("fallbacks", {}))
        report["fp32_stage_parity_max_abs"] = parity
        work.save_report(report)
    check_accuracy(report, opts.max_waypoint_error)
    with run.step("write", f"writing the bundle to {opts.out}"):
        write(opts.out, ref, s, report, build_key(opts), target)
    with run.step("verify", "verifying the written bundle (runtime.bundle.load_bundle)"):
        bundle = verify(opts.out)
    sizes = {n: stage_bytes(s.paths[n]) for n in STAGES}
    return BuildResult(Path(opts.out), bundle.manifest, report, sizes, parity, {})


class _Steps:
    """Progress lines and timings of build_bundle's steps."""

    def __init__(self, progress: Progress):
        self.progress, self.timings, self.t0 = progress, {}, time.perf_counter()

    @contextlib.contextmanager
    def step(self, name: str, msg: str):
        """Time the block as step `name`; its "done" line only when it ends without error."""
        self.progress("step", msg)
        t = time.perf_counter()
        try:
            yield
        finally:
            self.timings[name] = time.perf_counter() - t
        self.progress("done", f"{self.timings[name]:.1f} s")

    def status(self, msg: str) -> None:
        self.progress("status", msg)

    def warn(self, msg: str) -> None:
        self.progress("warn", msg)

    def total(self) -> dict[str, float]:
        self.timings["total"] = time.perf_counter() - self.t0
        return self.timings
