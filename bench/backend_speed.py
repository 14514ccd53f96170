"""Each stage's onnxruntime graph against its OpenVINO graph on this host, interleaved.

Reads a quantize work directory (`dsdrive-edge quantize --workdir WD`; its quantized/ and
openvino/ graphs) and times, per stage, one usual call (quantize.target.timing_feeds: a
frame for the encoder, the 4-token frame step and the 1-token reasoning step on a
half-full cache): onnxruntime on quantized/, OpenVINO on openvino/ with the static-shape
model the runtime uses for that step, and OpenVINO's dynamic-shape model. Medians of
--runs rounds, the variants in turn within each round; also each output's max |diff|
from the onnxruntime graph's.

    python bench/backend_speed.py --workdir WD [--preset smol] [--runs 30] [--threads 2]
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main(argv=None) -> int:
    from edge.config import get_preset
    from edge.contract import STAGES, stage_specs
    from quantize.target import timing_feeds
    from runtime.ov_backend import OvRunner
    from runtime.stages import FIXED_SHAPE_STAGES, STEP_T, cpu_session
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workdir", required=True, type=Path)
    ap.add_argument("--preset", default="smol")
    ap.add_argument("--runs", type=int, default=30)
    ap.add_argument("--threads", type=int, default=min(2, os.cpu_count() or 1))
    ap.add_argument("--precision", default="f32", help="OpenVINO INFERENCE_PRECISION_HINT")
    a = ap.parse_args(argv)
    specs = stage_specs(get_preset(a.preset))
    print(f"host: {os.cpu_count()} cores, load {os.getloadavg()[0]:.2f}; threads {a.threads}; "
          f"{a.runs} rounds (encoder: {max(3, a.runs // 6)})")
    print(f"{'stage':<11}{'onnxruntime':>13}{'OV static':>11}{'OV dynamic':>12}{'x static':>10}"
          f"{'max|diff|':>11}")
    for name in STAGES:
        ov_path = a.workdir / "openvino" / specs[name].file
        if not ov_path.exists():
            continue
        spec = specs[name]
        rng = np.random.default_rng(0)
        example = {t.name: (rng.standard_normal([1 if isinstance(d, str) else d for d in t.shape])
                            .astype(np.float32) if t.dtype == "float32"
                            else np.zeros([d for d in t.shape], np.int64))
                   for t in spec.inputs}
        if name == "encoder":
            example["lidar_cells"][:] = -1
            example["lidar_cells"][0, :100] = np.arange(100)      # 100 points in the first cells
        feeds = timing_feeds(spec, example)
        t = STEP_T.get(name, 0)
        sess = cpu_session(a.workdir / "quantized" / spec.file, a.threads,
                           fixed_shapes=name in FIXED_SHAPE_STAGES)
        cfg = {"INFERENCE_PRECISION_HINT": a.precision}
        ins, outs = [x.name for x in spec.inputs], [x.name for x in spec.outputs]
        static = OvRunner(ov_path, ins, outs, a.threads, cfg, STEP_T.get(name))
        dynamic = OvRunner(ov_path, ins, outs, a.threads, cfg, None)
        runs = {"ort": lambda: sess.run(None, feeds), "static": lambda: static.run(feeds, t),
                "dynamic": lambda: dynamic.run(feeds, -1)}
        want = sess.run(None, feeds)
        got = static.run(feeds, t)
        diff = max(float(np.max(np.abs(got[o] - w))) for o, w in zip(outs, want))
        times = {k: [] for k in runs}
        for f in runs.values():
            f(), f()
        for _ in range(max(3, a.runs // 6) if name == "encoder" else a.runs):
            for k, f in runs.items():
                t0 = time.perf_counter()
                f()
                times[k].append((time.perf_counter() - t0) * 1e3)
        med = {k: statistics.median(v) for k, v in times.items()}
        print(f"{name:<11}{med['ort']:>10.2f} ms{med['static']:>8.2f} ms{med['dynamic']:>9.2f} ms"
              f"{med['ort'] / med['static']:>9.2f}x{diff:>11.3g}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
