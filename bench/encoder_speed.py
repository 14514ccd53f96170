"""Vision encoder speed on this host: eager PyTorch fp32 vs onnxruntime fp32 vs int8.

Builds the VisionEncoder of a preset (random init, torch.manual_seed(0): speed and the
int8 error scale do not depend on trained weights much, but report them as untrained),
exports it (torch.onnx dynamo, opset 18), quantizes it, and times every variant on
preprocessed SyntheticSource frames: median and min of --runs timed runs after --warmup,
the variants interleaved round by round so a noisy neighbour on the host hits them alike
(plus the process CPU time per run, which a neighbour disturbs less).
Error = max |tokens - eager fp32 tokens| over the 106 x d_model output on a frame not used
for calibration. ONNX files and profiles go to --work (default: a fresh dir under /tmp).

    python bench/encoder_speed.py                          # all variants, 2 threads
    python bench/encoder_speed.py --variants eager ort-fp32 --runs 20
    python bench/encoder_speed.py --profile                # + ORT per-op / per-node profile
    python bench/encoder_speed.py --threads 1 --allow-spinning 0   # steadiest on a busy host
    python bench/encoder_speed.py --variants ort-int8-static-mha ov-fp32 ov-int8 --allow-spinning 0

The ov-* variants run OpenVINO's CPU plugin (pip install openvino; ov-int8 also nncf) on
the fp32 graph with BatchNorm folded (quantize.fold); each row also gives the resident
memory its model added when it was loaded.
"""
from __future__ import annotations

import argparse
import collections
import os
import statistics
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import psutil
import torch

from edge.config import VisionConfig, get_preset
from edge.model.dsdrive import SENSOR_INPUTS as SENSORS
from edge.model.vision import VisionEncoder
from edge.sensors import preprocess
from world.source import SyntheticSource
from ort_profile import profile



# ----------------------------------------------------------------------------- models

def export_fp32(enc: VisionEncoder, feed: dict[str, np.ndarray], path: Path) -> Path:
    args = tuple(torch.from_numpy(feed[k]) for k in SENSORS)
    torch.onnx.export(enc, args, str(path), dynamo=True, opset_version=18, optimize=True,
                      input_names=list(SENSORS), output_names=["visual"], external_data=False)
    return path


@dataclass(frozen=True)
class Build:
    """What the model builders need: the work dir, calibration frames, attention heads."""
    work: Path
    calib: list[dict[str, np.ndarray]]
    heads: int


def preprocessed(b: Build, src: str) -> Path:
    """ORT's recommended pre-quantization pass: shape inference + basic fusions (BN into Conv)."""
    from onnxruntime.quantization.shape_inference import quant_pre_process
    out = b.work / f"prep-{src}.onnx"
    if not out.exists():
        quant_pre_process(str(MODELS[src](b)), str(out), skip_symbolic_shape=True)
    return out


def activation_matmuls(path: Path) -> list[str]:
    """MatMul nodes with no constant operand (attention QK^T and AV): the ones a
    weights-only int8 variant leaves in fp32."""
    import onnx
    g = onnx.load(str(path), load_external_data=False).graph
    consts = {i.name for i in g.initializer} | {o for n in g.node if n.op_type == "Constant"
                                                for o in n.output}
    return [n.name for n in g.node if n.op_type == "MatMul" and not set(n.input) & consts]


class FrameReader:
    """onnxruntime CalibrationDataReader over preprocessed frames."""

    def __init__(self, feeds: list[dict[str, np.ndarray]]):
        self._it = iter(feeds)

    def get_next(self):
        return next(self._it, None)


def int8_static(b: Build, name: str, op_types: list[str] | None, keep_attention: bool,
                src: str = "fp32") -> Path:
    """QDQ, u8 activations (MinMax over `calib`) x s8 weights per channel: the u8s8 form
    MLAS runs on VNNI/AMX. op_types None = the quantizer's default (every op it knows,
    Softmax/Concat/Add/... included); keep_attention leaves QK^T and AV in fp32."""
    from onnxruntime.quantization import QuantFormat, QuantType, quantize_static
    out = b.work / f"{name}.onnx"
    if not out.exists():
        prep = preprocessed(b, src)
        quantize_static(str(prep), str(out), FrameReader(b.calib), quant_format=QuantFormat.QDQ,
                        per_channel=True, activation_type=QuantType.QUInt8,
                        weight_type=QuantType.QInt8, op_types_to_quantize=op_types,
                        nodes_to_exclude=activation_matmuls(prep) if keep_attention else None)
    return out


def int8_dynamic(b: Build, name: str, op_types: list[str]) -> Path:
    """Weights int8 per channel, activations quantized at run time. The exporter's
    value_info is dropped first: the dynamic quantizer's re-inference trips over it."""
    import onnx
    from onnxruntime.quantization import QuantType, quantize_dynamic
    out = b.work / f"{name}.onnx"
    if not out.exists():
        model = onnx.load(str(b.work / "fp32.onnx"))
        del model.graph.value_info[:]
        quantize_dynamic(model, str(out), op_types_to_quantize=op_types,
                         per_channel=True, weight_type=QuantType.QInt8)
    return out


def replace_sdpa_with_mha(b: Build, name: str) -> Path:
    """fp32.onnx with each unmasked attention as one com.microsoft.MultiHeadAttention
    (quantize.fuse, the rewrite the pipeline applies at export)."""
    import onnx
    from quantize.fuse import fuse_attention
    out = b.work / f"{name}.onnx"
    if out.exists():
        return out
    model = onnx.load(str(b.work / "fp32.onnx"))
    if not fuse_attention(model):
        raise ValueError("no attention matched quantize.fuse's pattern")
    onnx.save(model, str(out))
    return out


def folded(b: Build, name: str) -> Path:
    """fp32.onnx with Conv -> BatchNormalization folded (quantize.fold, as at export)."""
    import onnx
    from quantize.fold import fold_batchnorm
    out = b.work / f"{name}.onnx"
    if not out.exists():
        model = onnx.load(str(b.work / "fp32.onnx"))
        fold_batchnorm(model)
        onnx.save(model, str(out))
    return out


def nncf_int8(b: Build, name: str) -> Path:
    """NNCF post-training int8 of the folded graph, transformer preset (the default preset
    loses too much: frame-token cosine 0.969 in the issue's exploration), embedding
    Gathers left out (NNCF 3.4 needs it); saved as OpenVINO IR."""
    import nncf
    import openvino as ov
    out = b.work / f"{name}.xml"
    if not out.exists():
        model = ov.Core().read_model(str(folded(b, "fp32-folded")))
        names = [i.get_any_name() for i in model.inputs]
        data = nncf.Dataset(b.calib, lambda f: {n: f[n] for n in names})
        q = nncf.quantize(model, data, subset_size=len(b.calib), model_type=nncf.ModelType.TRANSFORMER,
                          ignored_scope=nncf.IgnoredScope(types=["Gather"]))
        ov.save_model(q, str(out))
    return out


WEIGHT_OPS = ["Conv", "MatMul", "Gemm"]
MODELS = {   # name -> Build -> onnx path (fp32.onnx is exported by main first)
    "fp32": lambda b: b.work / "fp32.onnx",
    "fp32-mha": lambda b: replace_sdpa_with_mha(b, "fp32-mha"),
    "int8-static": lambda b: int8_static(b, "int8-static", WEIGHT_OPS, True),
    "int8-static-mha": lambda b: int8_static(b, "int8-static-mha", WEIGHT_OPS, True, "fp32-mha"),
    "int8-static-conv": lambda b: int8_static(b, "int8-static-conv", ["Conv"], True),
    "int8-static-all": lambda b: int8_static(b, "int8-static-all", None, False),
    "int8-dynamic": lambda b: int8_dynamic(b, "int8-dynamic", ["MatMul", "Gemm"]),
    "int8-dynamic-conv": lambda b: int8_dynamic(b, "int8-dynamic-conv",
                                                ["MatMul", "Gemm", "Conv"]),
    "fp32-folded": lambda b: folded(b, "fp32-folded"),
    "int8-nncf": lambda b: nncf_int8(b, "int8-nncf"),
}


# ----------------------------------------------------------------------------- variants

@dataclass(frozen=True)
class OrtVariant:
    model: str                                   # key of MODELS
    level: str = "all"                           # ORT graph optimization level
    config: dict[str, str] = field(default_factory=dict)   # session config entries
    note: str = ""


@dataclass(frozen=True)
class OvVariant:
    model: str                                   # key of MODELS
    note: str = ""


def ov_runner(path: Path, threads: int, feed: dict[str, np.ndarray]):
    """OpenVINO CPU, latency hint, one stream: the settings a 2-core loop would use."""
    import openvino as ov
    compiled = ov.Core().compile_model(str(path), "CPU", {
        "PERFORMANCE_HINT": "LATENCY", "INFERENCE_NUM_THREADS": threads, "NUM_STREAMS": 1})
    req = compiled.create_infer_request()
    inputs = {i.get_any_name(): feed[i.get_any_name()] for i in compiled.inputs}
    return lambda: (req.infer(inputs), req.get_output_tensor(0).data.copy())[1]


VARIANTS: dict[str, OrtVariant | OvVariant | None] = {
    "eager": None,                                # torch fp32 reference
    "ort-fp32": OrtVariant("fp32", note="ORT_ENABLE_ALL (NCHWc)"),
    "ort-fp32-nospin": OrtVariant("fp32", config={"session.intra_op.allow_spinning": "0"},
                                  note="allow_spinning=0"),
    "ort-fp32-extended": OrtVariant("fp32", level="extended", note="no NCHWc layout"),
    "ort-fp32-mha": OrtVariant("fp32-mha", note="attention -> com.microsoft MHA (quantize.fuse)"),
    "ort-int8-static": OrtVariant("int8-static",
                                  note="QDQ u8s8/ch, Conv+MatMul+Gemm weights; attention fp32"),
    "ort-int8-static-mha": OrtVariant("int8-static-mha",
                                      note="int8-static + MHA rewrite (quantize.fuse)"),
    "ort-int8-static-conv": OrtVariant("int8-static-conv", note="QDQ u8s8/ch, convs only"),
    "ort-int8-static-all": OrtVariant("int8-static-all",
                                      note="QDQ quantizer defaults (Softmax, Concat, ... too)"),
    "ort-int8-dynamic": OrtVariant("int8-dynamic", note="dynamic, MatMul/Gemm (convs fp32)"),
    "ort-int8-dynamic-conv": OrtVariant("int8-dynamic-conv", note="dynamic, + Conv (ConvInteger)"),
    "ov-fp32": OvVariant("fp32-folded", note="OpenVINO CPU fp32, BN folded"),
    "ov-int8": OvVariant("int8-nncf", note="OpenVINO CPU, NNCF int8 (transformer preset)"),
}
LEVELS = {"basic": "ORT_ENABLE_BASIC", "extended": "ORT_ENABLE_EXTENDED",
          "all": "ORT_ENABLE_ALL"}


def session(path: Path, v: OrtVariant, threads: int, profile_prefix: str | None = None,
            spinning: str | None = None):
    import onnxruntime as ort
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.graph_optimization_level = getattr(ort.GraphOptimizationLevel, LEVELS[v.level])
    config = dict(v.config)
    if spinning is not None:
        config.setdefault("session.intra_op.allow_spinning", spinning)
    for k, val in config.items():
        so.add_session_config_entry(k, val)
    if profile_prefix:
        so.enable_profiling = True
        so.profile_file_prefix = profile_prefix
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


# ----------------------------------------------------------------------------- measuring

def frames(n: int, seed: int = 0) -> list[dict[str, np.ndarray]]:
    src, rng = iter(SyntheticSource(seed=seed)), np.random.default_rng(seed)
    vision = VisionConfig()                 # the LMDrive-sized encoder this bench times
    return [preprocess(next(src), rng, vision) for _ in range(n)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="smol")
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    ap.add_argument("--runs", type=int, default=10, help="timed runs per variant")
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--allow-spinning", choices=("0", "1"), default=None,
                    help="session.intra_op.allow_spinning for every ORT variant (ORT default 1)")
    ap.add_argument("--calib", type=int, default=4, help="calibration frames (int8 static)")
    ap.add_argument("--work", default=None, help="dir for .onnx files and profiles (reused)")
    ap.add_argument("--profile", action="store_true", help="also print ORT profiles")
    ap.add_argument("--top", type=int, default=15)
    args = ap.parse_args()

    torch.set_num_threads(args.threads)
    work = Path(args.work or tempfile.mkdtemp(prefix="encoder_speed_", dir="/tmp"))
    work.mkdir(parents=True, exist_ok=True)
    cfg = get_preset(args.preset).vision
    torch.manual_seed(0)
    enc = VisionEncoder(cfg)
    data = frames(args.calib + 1)
    calib, feed = data[:args.calib], data[args.calib]          # timed frame not calibrated on
    targs = tuple(torch.from_numpy(feed[k]) for k in SENSORS)
    with torch.no_grad():
        ref = enc(*targs).numpy()
    if not (work / "fp32.onnx").exists():
        t = time.perf_counter()
        export_fp32(enc, feed, work / "fp32.onnx")
        print(f"exported {work / 'fp32.onnx'} in {time.perf_counter() - t:.0f} s")

    build = Build(work, calib, cfg.n_heads)
    runners, notes = {}, {}
    for name in args.variants:
        v = VARIANTS[name]
        if v is None:
            runners[name] = lambda: enc(*targs).numpy()
            notes[name] = "torch fp32 (reference)"
            continue
        t, rss0 = time.perf_counter(), psutil.Process().memory_info().rss
        path = MODELS[v.model](build)
        if isinstance(v, OvVariant):
            runners[name] = ov_runner(path, args.threads, feed)
        else:
            sess = session(path, v, args.threads, spinning=args.allow_spinning)
            runners[name] = lambda s=sess: s.run(None, feed)[0]
        runners[name]()                     # first run: lazily packed weights counted too
        grew = (psutil.Process().memory_info().rss - rss0) / 2**20
        print(f"{name}: {path.name} ready in {time.perf_counter() - t:.0f} s, resident "
              f"+{grew:.0f} MB", flush=True)
        notes[name] = f"{v.note}; +{grew:.0f} MB resident"

    times, cpu, errs = collections.defaultdict(list), collections.defaultdict(list), {}
    with torch.no_grad():
        for name, run in runners.items():
            for _ in range(args.warmup):
                out = run()
            errs[name] = (float(np.abs(out - ref).max()), float(np.abs(out - ref).mean()))
        for _ in range(args.runs):                              # interleaved rounds
            for name, run in runners.items():
                c, t = time.process_time(), time.perf_counter()
                run()
                times[name].append((time.perf_counter() - t) * 1e3)
                cpu[name].append((time.process_time() - c) * 1e3)

    base = statistics.median(times[args.variants[0]])
    print(f"\nVisionEncoder ({args.preset}, untrained seed 0), 1 frame, {args.threads} threads, "
          f"{args.runs} runs after {args.warmup} warm-up, allow_spinning "
          f"{args.allow_spinning or 'default'}, load avg {os.getloadavg()[0]:.1f}")
    print(f"| variant | median ms | min ms | CPU ms | x vs {args.variants[0]} | max abs err | "
          f"mean abs err | notes |\n| --- | ---: | ---: | ---: | ---: | ---: | ---: | --- |")
    for name in runners:
        med = statistics.median(times[name])
        print(f"| {name} | {med:.0f} | {min(times[name]):.0f} | {statistics.median(cpu[name]):.0f} "
              f"| {base / med:.2f} | {errs[name][0]:.2e} | {errs[name][1]:.2e} | {notes[name]} |")
    print(f"(output scale: max |tokens| = {np.abs(ref).max():.2f}. CPU ms = process CPU time per "
          f"run, median: steadier than wall time on a shared host, but it counts spin-waiting)")

    if args.profile:
        for name in args.variants:
            v = VARIANTS[name]
            if not isinstance(v, OrtVariant):
                continue
            print(f"\nprofile {name}:")
            sess = session(MODELS[v.model](build), v, args.threads,
                           str(work / f"profile_{name}"), args.allow_spinning)
            profile(sess, feed, args.runs, args.top)


if __name__ == "__main__":
    main()
