"""`quantize --target`: the graphs a target runs best, each stage's backend chosen by
measurement on this host (edge.targets).

- orin: every stage on onnxruntime (the graphs of quantize.precision).
- x86-cpu: each stage also gets an OpenVINO graph (standard ONNX operators only):
  - encoder: the fp32 export with BatchNorm folded; OpenVINO computes it in bf16 where
    the CPU has it (AMX), else in fp32;
  - backbone, reason at int8: weight-only int8, one symmetric scale per 32 input rows of
    each output channel, as Cast -> Mul -> Reshape -> MatMul, which OpenVINO's CPU plugin
    runs as compressed weights;
    at fp32: the fp32 export;
  - backbone at int4, from a checkpoint with Q4_1 blocks (SmolLM2): the blocks as
    compressed weights, Cast(q as uint8) -> Sub(zero point -m/d) -> Mul(d), computed in
    fp32 (quantize.native; onnxruntime's Cast takes no uint4, and the fallback must run);
    what has no blocks gets the int8 groups above;
  - plan_heads, and the other int4 stages: onnxruntime only (no OpenVINO graph).
  Both graphs are timed on this host, interleaved, on the stage's usual call (a frame for
  the encoder, the 4-token frame step and the 1-token reasoning step on a half-full
  cache), and the resident memory each adds is measured; OpenVINO's is kept when its
  median is at least MARGIN faster and it adds at most MAX_EXTRA_MB more.
`--backend STAGE=BACKEND` fixes a stage's backend instead of measuring it.
"""
from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import onnx
from onnx import helper, numpy_helper

from edge.contract import (MAX_BACKBONE_T, STAGES, Precision, StageSpec, max_reason_t,
                           stage_specs)
from edge.targets import ONNXRUNTIME, OPENVINO, TARGETS
from quantize.fuse import set_nodes
from quantize.stage_set import StageSet

MARGIN = 0.10                   # OpenVINO must be >= 10% faster (median) to be chosen,
# and add at most this much resident memory over onnxruntime's (MB): the loop's memory is
# a fixed budget. The smol backbone on OpenVINO with a static model for the 4-token step
# and a dynamic one for the prefill (each with its weights) took ~660 MB against
# onnxruntime's ~235 MB: not worth 400 MB on a 2 GB device. With the static model alone
# (runtime.ov_backend.STATIC_ONLY) int8 takes 412 MB against 266 MB, for 18.9 ms a step
# against 26.4 ms, and is chosen (2026-12-21, the 2-core AVX2 host).
MAX_EXTRA_MB = 256
RUNS = {"encoder": 5, "backbone": 30, "plan_heads": 30, "reason": 30}
WARMUP = 2
MIN_WEIGHT_ELEMENTS = 4096      # smaller matmul weights stay fp32 (norm-sized, no gain)
# Input rows per int8 scale. smol backbone, hidden-state cosine to fp32 on the golden
# frame step (min over 4 tokens): one scale per output channel 0.99964, 64 rows 0.99949,
# 32 rows 0.99980 (onnxruntime's MatMulNBits 8-bit, 32 rows asymmetric: 0.99951); the
# 4-token step took 16.3 / 16.5 / 16.8 ms on OpenVINO (onnxruntime's: 24.9 ms).
GROUP = 32
DECODERS = ("backbone", "reason")
# An OpenVINO graph is shipped only within max(2 x onnxruntime's error, this x the output
# scale) of PyTorch on the stage's example feeds: a bf16 or compiler fault that runs but
# computes garbage costs the stage its OpenVINO graph, not the bundle its accuracy.
FP32_SLACK = 1e-4


class TargetError(ValueError):
    """A target or backend choice that cannot be built (one line)."""


@dataclass
class Candidate:
    """One stage graph for one backend."""
    backend: str
    path: Path
    settings: dict = field(default_factory=dict)    # recorded in the manifest's quantization


def parse_backends(spec: str | None, target: str) -> dict[str, str]:
    """'encoder=openvino,reason=onnxruntime' -> {stage: backend}, each one `target` runs."""
    if target not in TARGETS:
        raise TargetError(f"unknown target {target!r}; known: {', '.join(TARGETS)}")
    out = {}
    for item in filter(None, (spec or "").split(",")):
        stage, _, backend = item.strip().partition("=")
        if stage not in STAGES or backend not in TARGETS[target]:
            raise TargetError(f"--backend {item.strip()!r}: give STAGE=BACKEND with STAGE one of "
                              f"{', '.join(STAGES)} and BACKEND one target {target} runs "
                              f"({', '.join(TARGETS[target])})")
        out[stage] = backend
    return out


def weight_only_int8(model: onnx.ModelProto, group: int = GROUP) -> int:
    """Each MatMul whose right input is a 2-D initializer [K, N] of at least
    MIN_WEIGHT_ELEMENTS reads it as int8 [K/g, g, N] -> Cast -> Mul(scale [K/g, 1, N]) ->
    Reshape [K, N]: symmetric, scale = max |w| over each group of g input rows / 127 (one
    group of K where g does not divide K). OpenVINO runs that chain as compressed weights;
    onnxruntime folds it into fp32 weights at load. In place; returns the count."""
    g = model.graph
    inits = {i.name: i for i in g.initializer}
    users = {}
    for node in g.node:
        for i in node.input:
            users[i] = users.get(i, 0) + 1
    nodes, count = [], 0
    for node in g.node:
        w_name = node.input[1] if node.op_type == "MatMul" and len(node.input) == 2 else None
        if w_name in inits and users.get(w_name) == 1:
            w = numpy_helper.to_array(inits[w_name])
            if w.ndim == 2 and w.size >= MIN_WEIGHT_ELEMENTS and w.dtype == np.float32:
                nodes += _int8_weight(g, inits[w_name], w, group if w.shape[0] % group == 0
                                      else w.shape[0])
                count += 1
        nodes.append(node)
    set_nodes(g, nodes, drop=())
    return count


def _int8_weight(graph, init, w: np.ndarray, group: int) -> list:
    """Replace initializer `init` (w [K, N]) with its int8 groups; the nodes that rebuild it."""
    k, n = w.shape
    wg = w.reshape(k // group, group, n)
    scale = np.maximum(np.abs(wg).max(axis=1, keepdims=True), 1e-30) / 127.0     # [K/g, 1, N]
    q = np.clip(np.round(wg / scale), -127, 127).astype(np.int8)
    name = init.name
    graph.initializer.remove(init)
    graph.initializer.extend([numpy_helper.from_array(q, f"{name}_int8"),
                              numpy_helper.from_array(scale.astype(np.float32), f"{name}_scale"),
                              numpy_helper.from_array(np.array([k, n], np.int64), f"{name}_shape")])
    return [helper.make_node("Cast", [f"{name}_int8"], [f"{name}_float"], name=f"{name}_cast",
                             to=onnx.TensorProto.FLOAT),
            helper.make_node("Mul", [f"{name}_float", f"{name}_scale"], [f"{name}_scaled"],
                             name=f"{name}_scale_mul"),
            helper.make_node("Reshape", [f"{name}_scaled", f"{name}_shape"], [name],
                             name=f"{name}_reshape")]


# Ops whose second input indexes the first: a value there must be exact.
INDEX_OPS = ("ScatterElements", "ScatterND", "GatherElements", "GatherND", "Gather")
FLOAT_TYPES = {onnx.TensorProto.FLOAT, onnx.TensorProto.FLOAT16, onnx.TensorProto.BFLOAT16,
               onnx.TensorProto.DOUBLE}
SHAPE_OPS = ("Shape", "Size")   # read a tensor's shape, never its values


def float_index_path(model: onnx.ModelProto) -> str | None:
    """Where a floating-point value flows into an index input (a scatter's or gather's
    indices), or None. A backend that computes floats at bf16 or fp16 may round such a
    value to an index that does not exist (the pillar scatter's cells up to 57599 did);
    integer arithmetic from integer inputs cannot. Shape reads are not value flows."""
    inferred = onnx.shape_inference.infer_shapes(model)
    g = inferred.graph
    types = {v.name: v.type.tensor_type.elem_type for v in (*g.input, *g.value_info, *g.output)}
    types.update({i.name: i.data_type for i in g.initializer})
    producer = {o: n for n in g.node for o in n.output}
    for node in g.node:
        if node.op_type not in INDEX_OPS or len(node.input) < 2:
            continue
        seen, stack = set(), [node.input[1]]
        while stack:
            name = stack.pop()
            if not name or name in seen:
                continue
            seen.add(name)
            src = producer.get(name)
            if types.get(name) in FLOAT_TYPES:
                made = f"{src.op_type} '{src.name}'" if src is not None else f"input '{name}'"
                return f"{node.op_type} '{node.name}' indices come from float {made}"
            if src is not None and src.op_type not in SHAPE_OPS:
                stack.extend(src.input)
    return None


def standard_ops_only(model: onnx.ModelProto) -> str | None:
    """The first operator outside the standard ONNX domain, or None."""
    for node in model.graph.node:
        if node.domain not in ("", "ai.onnx"):
            return f"{node.domain}.{node.op_type}"
    return None


def openvino_candidate(name: str, precision: str, fp32_path: Path, dst: Path,
                       blocks=None, bf16: bool = True) -> Candidate | None:
    """The stage's OpenVINO graph at dst from its fp32 export, or None (no such graph).
    blocks: () -> (source, {weight name: Q4_1 blocks}) of the backbone checkpoint (an int4
    backbone's graph needs them). bf16: the encoder computes at bf16 where the CPU can
    (False: at f32, as on a CPU without BF16)."""
    from quantize.export import save_model
    from quantize.fold import fold_batchnorm
    from runtime.ov_backend import bf16_supported
    if name == "encoder" and precision in (Precision.FP32, Precision.INT8):
        model = onnx.load(str(fp32_path))
        folded = fold_batchnorm(model)
        # bf16 only where the CPU computes it and no float value becomes an index (the
        # pillar cells come in as integers since the bf16 scatter broke: issue 20).
        unsafe = float_index_path(model) if bf16 and bf16_supported() else None
        compute = "bf16" if bf16 and bf16_supported() and unsafe is None else "f32"
        settings = {"method": "fp32 graph, BatchNorm folded, OpenVINO CPU plugin",
                    "batchnorm_folded": folded, "inference_precision": compute}
        if unsafe:
            settings["f32_because"] = unsafe
    elif name in DECODERS and precision == Precision.INT8:
        model = onnx.load(str(fp32_path))
        n = weight_only_int8(model)
        settings = {"method": f"weight-only int8, symmetric, {GROUP}-row groups "
                              f"(Cast -> Mul -> MatMul), OpenVINO CPU plugin",
                    "bits": 8, "group_size": GROUP, "symmetric": True,
                    "weights_quantized": n, "inference_precision": "f32"}
    elif name == "backbone" and precision == Precision.INT4 and blocks is not None:
        from quantize.native import apply_native_q4_decompress
        source, found = blocks()
        if not found:
            return None                 # no checkpoint blocks: int4 stays onnxruntime's RTN
        model, done, differ, worst = apply_native_q4_decompress(onnx.load(str(fp32_path)), found)
        n = weight_only_int8(model)     # what the checkpoint has no blocks for
        settings = {"method": "the checkpoint's own Q4_1 blocks as compressed weights "
                              "(uint8 -> Cast -> Sub -m/d -> Mul d -> MatMul), OpenVINO CPU "
                              "plugin, fp32 compute",
                    "source": source, "bits": 4, "block_size": 32, "checkpoint_weights": len(done),
                    "bit_exact": False, "max_weight_error_rel": worst,
                    "int8_weights": n, "inference_precision": "f32"}
        if differ:
            settings["not_on_the_checkpoint_grid"] = differ
    elif name in DECODERS and precision == Precision.FP32:
        model = onnx.load(str(fp32_path))
        settings = {"method": "fp32 graph, OpenVINO CPU plugin", "inference_precision": "f32"}
    else:
        return None
    other = standard_ops_only(model)
    if other:
        raise TargetError(f"{name}: the OpenVINO graph has a non-standard operator {other}")
    save_model(model, dst)
    return Candidate(OPENVINO, dst, settings)


def max_tokens(cfg, name: str) -> int:
    """The largest token count a stage is called with (1 for fixed-shape stages)."""
    return {"backbone": MAX_BACKBONE_T, "reason": max_reason_t(cfg)}.get(name, 1)


def timing_feeds(spec: StageSpec, example: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The stage's usual call: the example inputs, except that a decoder runs its step
    (4 tokens for the backbone, 1 for the reasoning head) at a half-full cache."""
    if spec.name not in DECODERS:
        return example
    from runtime.stages import STEP_T
    t, d = STEP_T[spec.name], example["embeds"].shape[2]
    cache = example["past_key"].shape
    rng = np.random.default_rng(0)
    return {"embeds": rng.standard_normal((1, t, d)).astype(np.float32),
            "past_len": np.array([cache[3] // 2], np.int64),
            "past_key": np.zeros(cache, np.float32), "past_value": np.zeros(cache, np.float32)}


def _runner(spec: StageSpec, cand: Candidate, threads: int) -> Callable[[dict], object]:
    from runtime.stages import FIXED_SHAPE_STAGES, cpu_session, open_ov_stage
    if cand.backend == ONNXRUNTIME:
        sess = cpu_session(cand.path, threads, fixed_shapes=spec.name in FIXED_SHAPE_STAGES)
        return lambda feeds: sess.run(None, feeds)
    run = open_ov_stage(cand.path, spec, threads,     # as runtime.stages.BundleStages does
                        {"INFERENCE_PRECISION_HINT": cand.settings["inference_precision"]})
    return lambda feeds: run.run(feeds, feeds["embeds"].shape[1] if "embeds" in feeds else 0)


def _largest_call(spec: StageSpec, feeds: dict[str, np.ndarray], max_t: int) -> dict:
    """A decoder's step feeds widened to its largest call (the instruction prefill), so
    that the resident memory counts the buffers that call needs."""
    if "embeds" not in feeds:
        return feeds
    return dict(feeds, embeds=np.zeros((1, max_t, feeds["embeds"].shape[2]), np.float32),
                past_len=np.zeros(1, np.int64))


def resident_mb() -> float:
    import psutil
    return psutil.Process().memory_info().rss / 2**20


def _resident_added(spec: StageSpec, cand: Candidate, feeds: dict, max_t: int,
                    threads: int) -> float:
    """Resident MB this process grows by opening the candidate and running its largest
    and its usual call. Meant for a fresh process (resident_added): in one that has freed
    memory before, the allocator reuses it and the growth reads near 0."""
    import onnxruntime  # noqa: F401  (the runtimes' own code is not the stage's)
    if cand.backend == OPENVINO:
        import openvino  # noqa: F401
    from runtime.ov_backend import STATIC_ONLY
    from runtime.stages import STEP_T
    if cand.backend == OPENVINO and spec.name in STATIC_ONLY:
        max_t = STEP_T[spec.name]         # its largest call (the planner splits a prefill)
    before = resident_mb()
    run = _runner(spec, cand, threads)
    run(_largest_call(spec, feeds, max_t))
    run(feeds)
    return resident_mb() - before


def resident_added(cfg, spec: StageSpec, cand: Candidate, feeds: dict, max_t: int,
                   threads: int, timeout_s: float = 600) -> float:
    """_resident_added in a fresh Python process (`python -m quantize.target`), its
    inputs in a temporary folder: the preset's config, the candidate, the feeds (.npz)."""
    with tempfile.TemporaryDirectory(prefix="dsdrive-resident-") as tmp:
        np.savez(Path(tmp) / "feeds.npz", **feeds)
        job = {"config": cfg.to_dict(), "stage": spec.name, "backend": cand.backend,
               "path": str(cand.path), "settings": cand.settings, "max_t": max_t,
               "threads": threads}
        (Path(tmp) / "job.json").write_text(json.dumps(job, default=str))
        try:
            done = subprocess.run([sys.executable, "-m", "quantize.target", tmp],
                                  timeout=timeout_s, capture_output=True, text=True,
                                  cwd=Path(__file__).resolve().parents[1])
        except subprocess.TimeoutExpired:
            raise TargetError(f"{spec.name}: measuring {cand.backend}'s memory took over "
                              f"{timeout_s:g} s") from None
    lines = done.stdout.strip().splitlines()
    if done.returncode != 0 or not lines:
        err = (done.stderr.strip().splitlines() or ["no output"])[-1]
        raise TargetError(f"{spec.name}: measuring {cand.backend}'s memory failed ({err})")
    return float(lines[-1])


def _resident_job(folder: str) -> None:
    """The child side of resident_added: prints the MB."""
    from edge.config import ModelConfig
    job = json.loads((Path(folder) / "job.json").read_text())
    spec = stage_specs(ModelConfig.from_dict(job["config"]))[job["stage"]]
    with np.load(Path(folder) / "feeds.npz", allow_pickle=False) as z:
        feeds = {k: z[k] for k in z.files}
    cand = Candidate(job["backend"], Path(job["path"]), job["settings"])
    print(_resident_added(spec, cand, feeds, job["max_t"], job["threads"]))


def measure(cfg, spec: StageSpec, cands: list[Candidate], feeds: dict[str, np.ndarray],
            threads: int | None = None, runs: int | None = None, max_t: int = 1
            ) -> tuple[dict[str, float], dict[str, float]]:
    """({backend: median ms of one call}, {backend: resident MB its runtime adds, opened
    with its largest call, max_t tokens for a decoder, in a fresh process}); the
    candidates timed in turn (interleaved) in this one."""
    threads = threads or os.cpu_count() or 1
    memory = {c.backend: resident_added(cfg, spec, c, feeds, max_t, threads) for c in cands}
    runners = {c.backend: _runner(spec, c, threads) for c in cands}
    for run in runners.values():
        for _ in range(WARMUP):
            run(feeds)
    times = {b: [] for b in runners}
    for _ in range(runs or RUNS[spec.name]):
        for b, run in runners.items():
            t0 = time.perf_counter()
            run(feeds)
            times[b].append((time.perf_counter() - t0) * 1e3)
    return {b: statistics.median(ts) for b, ts in times.items()}, memory


def pick(ms: dict[str, float], mb: dict[str, float] | None = None) -> str:
    """OpenVINO when measured, at least MARGIN faster than onnxruntime and adding at most
    MAX_EXTRA_MB of resident memory over it."""
    ov, ort = ms.get(OPENVINO), ms.get(ONNXRUNTIME)
    if ov is None or ort is None or ov > (1 - MARGIN) * ort:
        return ONNXRUNTIME
    extra = (mb or {}).get(OPENVINO, 0.0) - (mb or {}).get(ONNXRUNTIME, 0.0)
    return OPENVINO if extra <= MAX_EXTRA_MB else ONNXRUNTIME


def output_scale(outs: dict[str, np.ndarray]) -> float:
    """max(1, max |out|): the unit the fp32 tolerances are stated in."""
    return max(1.0, max(float(np.abs(v).max()) for v in outs.values()))


def _accuracy(spec: StageSpec, cands: list[Candidate], feeds: dict[str, np.ndarray],
              torch_out: dict[str, np.ndarray], threads: int) -> dict[str, float]:
    """{backend: max |output - PyTorch's|} of each candidate on the stage's example feeds.
    Also the candidate's first run: a backend that cannot load or run it raises here."""
    names = [t.name for t in spec.outputs]
    out = {}
    for c in cands:
        got = _runner(spec, c, threads)(feeds)
        got = [got[n] for n in names] if isinstance(got, dict) else list(got)
        out[c.backend] = max(float(np.abs(np.asarray(o, np.float32) - torch_out[n]).max())
                             for o, n in zip(got, names))
    return out


def accurate_enough(err: dict[str, float], torch_out: dict[str, np.ndarray]) -> str | None:
    """Why OpenVINO's graph is not accurate enough to ship, or None: it may be off PyTorch
    by twice onnxruntime's own error, or by FP32_SLACK of the output scale."""
    allowed = max(2.0 * err[ONNXRUNTIME], FP32_SLACK * output_scale(torch_out))
    if not np.isfinite(err[OPENVINO]) or err[OPENVINO] > allowed:
        return (f"its output is off PyTorch's by {err[OPENVINO]:.3g} (onnxruntime's by "
                f"{err[ONNXRUNTIME]:.3g}; allowed {allowed:.3g})")
    return None


def _try_openvino(opts, cfg, name: str, s: StageSet, ort: Candidate, dst: Path, steps,
                  record, blocks=None) -> Candidate | None:
    """Stage `name`'s OpenVINO candidate, built, run once against PyTorch and (unless
    --backend fixes it) timed against onnxruntime's; None where it has none or loses.
    Raises whatever the optional backend raises."""
    spec = stage_specs(cfg)[name]
    prec, feeds, torch_out = s.precisions[name], s.feeds[name], s.torch_outs[name]
    for bf16 in (True, False):
        ov = openvino_candidate(name, prec, s.fp32[name], dst, blocks, bf16=bf16)
        if ov is None:
            if name in opts.backends:
                raise TargetError(f"no OpenVINO graph for {name} at {prec}")
            return None
        err = _accuracy(spec, [ort, ov], feeds, torch_out, os.cpu_count() or 1)
        why = accurate_enough(err, torch_out)
        if not why or ov.settings["inference_precision"] != "bf16":
            break
        # bf16 rounds the encoder's inputs (the LiDAR points' coordinates among them): on
        # the AVX-512 BF16 EPYC it came 0.59 off PyTorch against onnxruntime int8's 0.23
        record.setdefault("bf16_refused", {})[name] = why
        steps.status(f"{name}: OpenVINO at bf16 {why}; trying f32")
    record["error_vs_pytorch"][name] = err
    if why:
        raise TargetError(why)
    if name in opts.backends:
        return ov
    with steps.step(f"target.{name}", f"{name}: timing onnxruntime and OpenVINO here"):
        ms, mb = measure(cfg, spec, [ort, ov], timing_feeds(spec, feeds), max_t=max_tokens(cfg, name))
    record["measured_ms"][name], record["resident_mb"][name] = ms, mb
    choice = pick(ms, mb)
    steps.status(f"{name}: onnxruntime {ms[ONNXRUNTIME]:.1f} ms {mb[ONNXRUNTIME]:.0f} MB, "
                 f"OpenVINO {ms[OPENVINO]:.1f} ms {mb[OPENVINO]:.0f} MB "
                 f"({ov.settings['inference_precision']}) -> {choice}")
    return ov if choice == OPENVINO else None


def choose_backends(opts, cfg, s: StageSet, openvino_path, steps, blocks=None) -> dict:
    """Each stage's backend for opts.target: an OpenVINO graph (at openvino_path(stage))
    where the target runs OpenVINO and the stage has one, checked against PyTorch's
    outputs (s.torch_outs) and timed against onnxruntime's on this host unless
    opts.backends fixes it. steps: step(name, message) wraps each timing, status(line),
    warn(line). Moves the stages that win in s (graph, settings, precision, backend);
    returns the manifest's target record.

    OpenVINO is optional: where it fails to convert, load, run, measure or match PyTorch
    for a stage, that stage keeps onnxruntime, one warn() line names the stage and the
    reason, and the record's `fallbacks` keeps it. Only a stage that --backend fixes on
    OpenVINO fails the build (TargetError, one line). blocks: openvino_candidate's."""
    from runtime.ov_backend import INSTALL, available, first_line
    record = {"name": opts.target, "measured_ms": {}, "resident_mb": {}, "error_vs_pytorch": {},
              "fallbacks": {},
              "rule": f"OpenVINO where >= {MARGIN:.0%} faster and <= {MAX_EXTRA_MB} MB more "
                      f"resident memory, and within twice onnxruntime's error to PyTorch",
              "fixed": dict(opts.backends)}
    if OPENVINO not in TARGETS[opts.target]:
        return record
    if not available():
        if OPENVINO in opts.backends.values():
            raise TargetError(f"--backend asks for OpenVINO, which is not installed or does not "
                              f"import (install it: {INSTALL})")
        steps.warn(f"OpenVINO is not installed or does not import: every stage stays on "
                   f"onnxruntime (install it: {INSTALL})")
        record["note"] = "OpenVINO not installed when built"
        return record
    for name in STAGES:
        if opts.backends.get(name) == ONNXRUNTIME:
            continue
        ort = Candidate(ONNXRUNTIME, s.paths[name], s.settings[name])
        try:
            ov = _try_openvino(opts, cfg, name, s, ort, openvino_path(name), steps, record, blocks)
        except Exception as e:        # an optional backend may raise anything: keep onnxruntime
            why = first_line(e)
            if name in opts.backends:
                raise TargetError(f"--backend {name}=openvino: {why}") from None
            record["fallbacks"][name] = why
            steps.warn(f"{name}: OpenVINO failed, keeping onnxruntime ({why})")
            continue
        if ov is not None:
            s.backends[name], s.paths[name] = OPENVINO, ov.path
            s.settings[name] = dict(ov.settings, exporter=s.settings[name].get("exporter"))
            s.precisions[name] = Precision.FP32 if name == "encoder" else s.precisions[name]
    return record


if __name__ == "__main__":          # resident_added's child: python -m quantize.target FOLDER
    _resident_job(sys.argv[1])
