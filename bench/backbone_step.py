"""The backbone's 4-token frame step and the reasoning head's 1-token step, candidate
graphs side by side on this host (issue "real time on two CPU cores": the step near its
bandwidth bound). Interleaved rounds, medians; each candidate's output against the fp32
graph's on the same feeds (max |diff|, hidden-row cosine).

Candidates, built from a quantize work directory's fp32 graphs (fused/):
- ort-fp32;  ort-int8 (MatMulNBits 8-bit, blocks of 32, accuracy level 4: the default);
- ort-int4-b32 / ort-int4-b128 (MatMulNBits 4-bit, asymmetric, accuracy level 4);
- backbone only, from SmolLM2's own Q4_1 blocks (quantize.native): ort-native-l4 / -l0
  (MatMulNBits with integer zero points + the fp32 residual offsets, accuracy level 4 /
  0 = fp32 compute) and ov-native (uint8 -> Cast -> Sub -> Mul of the blocks, OpenVINO);
- ov-fp32, ov-int8 (Cast -> Mul weights, 32-row groups: quantize.target), and ov-int4
  (DequantizeLinear of int4 blocks of 32 along K, opset 21), each as OpenVINO's static
  model for the call's token count.

    python bench/backbone_step.py --workdir WD [--runs 40] [--threads 2] [--stages backbone,reason]
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import onnx
from onnx import helper, numpy_helper

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def int4_dq(model: onnx.ModelProto, block: int = 32) -> int:
    """Each MatMul with a 2-D float initializer [K, N] (K % block == 0) reads it through
    DequantizeLinear(int4 [K, N], scale [K/block, N], zero point int4; axis 0) — blocked
    int4, asymmetric, round to nearest. In place; returns the count."""
    g = model.graph
    inits = {i.name: i for i in g.initializer}
    nodes, n = [], 0
    for node in g.node:
        w_name = node.input[1] if node.op_type == "MatMul" else None
        if w_name in inits:
            w = numpy_helper.to_array(inits[w_name])
            if w.ndim == 2 and w.shape[0] % block == 0 and w.size >= 4096 and w.dtype == np.float32:
                k, m = w.shape
                wb = w.reshape(k // block, block, m)
                lo, hi = wb.min(1, keepdims=True), wb.max(1, keepdims=True)
                scale = np.maximum(hi - lo, 1e-12) / 15.0
                zp = np.clip(np.round(-lo / scale), 0, 15)
                q = np.clip(np.round(wb / scale + zp), 0, 15).astype(np.uint8).reshape(k, m)
                g.initializer.remove(inits[w_name])
                g.initializer.extend([
                    helper.make_tensor(f"{w_name}_q4", onnx.TensorProto.UINT4, [k, m], q.flatten().tolist()),
                    numpy_helper.from_array(scale[:, 0].astype(np.float32), f"{w_name}_s"),
                    helper.make_tensor(f"{w_name}_z4", onnx.TensorProto.UINT4, [k // block, m],
                                       zp[:, 0].astype(np.uint8).flatten().tolist())])
                nodes.append(helper.make_node("DequantizeLinear", [f"{w_name}_q4", f"{w_name}_s",
                                                                   f"{w_name}_z4"], [w_name],
                                              axis=0, block_size=block, name=f"{w_name}_dq"))
                n += 1
        nodes.append(node)
    del g.node[:]
    g.node.extend(nodes)
    for op in model.opset_import:
        if op.domain in ("", "ai.onnx"):
            op.version = max(op.version, 21)
    return n


def candidates(workdir: Path, name: str, tmp: Path) -> dict[str, tuple[str, Path]]:
    from quantize.export import save_model
    from quantize.precision import WeightOnly, apply_weight_only
    from quantize.target import weight_only_int8
    fp32 = workdir / "fused" / f"{name}.onnx"
    out = {"ort-fp32": ("ort", fp32), "ov-fp32": ("ov", fp32)}
    q8 = workdir / "quantized" / f"{name}.onnx"
    if q8.exists():
        out["ort-int8"] = ("ort", q8)
    for block in (32, 128):
        p = tmp / f"{name}-int4-b{block}.onnx"
        save_model(apply_weight_only(onnx.load(str(fp32)), WeightOnly(bits=4, block_size=block,
                                                                     symmetric=False)), p)
        out[f"ort-int4-b{block}"] = ("ort", p)
    if name == "backbone":          # the checkpoint's own Q4_1 blocks (quantize.native)
        from edge.weights.gguf_llama import find_smollm2_gguf
        from quantize.native import (apply_native_q4, apply_native_q4_decompress,
                                     read_checkpoint_blocks)
        blocks = read_checkpoint_blocks(find_smollm2_gguf(), 9, 3)
        for level in (0, 4):
            m, done, _ = apply_native_q4(onnx.load(str(fp32)), blocks, level)
            if done:
                save_model(m, tmp / f"{name}-native-l{level}.onnx")
                out[f"ort-native-l{level}"] = ("ort", tmp / f"{name}-native-l{level}.onnx")
        m, done, _, _ = apply_native_q4_decompress(onnx.load(str(fp32)), blocks)
        save_model(m, tmp / f"{name}-ov-native.onnx")
        out["ov-native"] = ("ov", tmp / f"{name}-ov-native.onnx")
    m = onnx.load(str(fp32))
    weight_only_int8(m)
    save_model(m, tmp / f"{name}-ov-int8.onnx")
    out["ov-int8"] = ("ov", tmp / f"{name}-ov-int8.onnx")
    m = onnx.load(str(fp32))
    int4_dq(m)
    save_model(m, tmp / f"{name}-ov-int4.onnx")
    out["ov-int4"] = ("ov", tmp / f"{name}-ov-int4.onnx")
    return out


def main(argv=None) -> int:
    from edge.config import get_preset
    from edge.contract import stage_specs
    from quantize.target import timing_feeds
    from runtime.ov_backend import OvRunner
    from runtime.stages import STEP_T, cpu_session
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--workdir", required=True, type=Path)
    ap.add_argument("--preset", default="smol")
    ap.add_argument("--runs", type=int, default=40)
    ap.add_argument("--threads", type=int, default=min(2, os.cpu_count() or 1))
    ap.add_argument("--stages", default="backbone,reason")
    a = ap.parse_args(argv)
    specs = stage_specs(get_preset(a.preset))
    print(f"host: {os.cpu_count()} cores, load {os.getloadavg()[0]:.2f}; threads {a.threads}; "
          f"{a.runs} interleaved rounds; ms per call (median), max |diff| and min cosine of "
          f"the first output against ort-fp32")
    with tempfile.TemporaryDirectory(prefix="dsdrive-step-") as tmp:
        for name in a.stages.split(","):
            spec = specs[name]
            rng = np.random.default_rng(0)
            example = {t.name: (rng.standard_normal([1 if isinstance(d, str) else d for d in t.shape])
                                .astype(np.float32) if t.dtype == "float32"
                                else np.zeros(t.shape, np.int64)) for t in spec.inputs}
            feeds = timing_feeds(spec, example)
            t = STEP_T[name]
            ins, outs = [x.name for x in spec.inputs], [x.name for x in spec.outputs]
            runners = {}
            for label, (kind, path) in candidates(a.workdir, name, Path(tmp)).items():
                try:
                    if kind == "ort":
                        sess = cpu_session(path, a.threads)
                        runners[label] = (lambda s: lambda: s.run(None, feeds)[0])(sess)
                    else:
                        r = OvRunner(path, ins, outs, a.threads, {"INFERENCE_PRECISION_HINT": "f32"}, t)
                        runners[label] = (lambda r: lambda: np.array(r.run(feeds, t)[outs[0]]))(r)
                except Exception as e:      # a candidate this host's runtimes cannot run
                    print(f"{name} {label}: cannot run ({str(e).splitlines()[0][:120]})")
            ref = runners["ort-fp32"]()
            times = {k: [] for k in runners}
            for f in runners.values():
                f(), f()
            for _ in range(a.runs):
                for k, f in runners.items():
                    t0 = time.perf_counter()
                    f()
                    times[k].append((time.perf_counter() - t0) * 1e3)
            print(f"\n{name} ({t}-token step, half-full cache)")
            for k, f in runners.items():
                y = f().reshape(ref.shape)
                cos = np.sum(y * ref, -1) / (np.linalg.norm(y, axis=-1) * np.linalg.norm(ref, axis=-1) + 1e-12)
                print(f"  {k:<14}{statistics.median(times[k]):>8.2f} ms   max|diff| "
                      f"{float(np.abs(y - ref).max()):.3g}   cos min {float(cos.min()):.6f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
