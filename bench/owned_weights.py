"""What reading ONNX weights into memory we own costs (docs/hardening.md, round 2, R.6).

Writes one MatMul graph whose weight (--mb MB) is external data, then, each in a fresh
interpreter, builds an onnxruntime session from the path (onnxruntime memory-maps the
data) and from memory (runtime.stages.open_session, as BundleStages does: the data read and
handed over with add_external_initializers_from_files_in_memory), runs it once, and prints creation
time, resident set after, peak resident set, and how many mappings of the .data file are
left (Linux: /proc). Not a test.

    python bench/owned_weights.py --mb 256 --work /tmp/owned
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

CHILD = r"""
import json, sys, time
from pathlib import Path
import numpy as np, onnxruntime as ort
mode, model = sys.argv[1], Path(sys.argv[2])
def status_mb(key):      # VmRSS now, VmHWM peak (per process image: ru_maxrss is not,
    for line in open("/proc/self/status"):    # it keeps the parent's across exec)
        if line.startswith(key + ":"):
            return int(line.split()[1]) / 1024
so = ort.SessionOptions()
so.log_severity_level = 3
t0 = time.perf_counter()
if mode == "path":
    sess = ort.InferenceSession(str(model), so, providers=["CPUExecutionProvider"])
else:
    from runtime.stages import open_session
    sess = open_session(ort, model, so, providers=["CPUExecutionProvider"])
create_s = time.perf_counter() - t0
sess.run(None, {"x": np.ones((1, 1024), np.float32)})
maps = sum(1 for line in open("/proc/self/maps") if model.name + ".data" in line)
print(json.dumps({"mode": mode, "create_s": round(create_s, 3), "rss_mb": round(status_mb("VmRSS")),
                  "peak_mb": round(status_mb("VmHWM")),
                  "data_mappings": maps}))
"""


def write_model(work: Path, mb: int) -> Path:
    import numpy as np
    import onnx
    from onnx import TensorProto, helper, numpy_helper
    cols = mb * (1 << 20) // (4 * 1024)                   # fp32 [1024, cols] = mb MB
    w = (np.random.default_rng(0).standard_normal((1024, cols)) * 0.01).astype(np.float32)
    graph = helper.make_graph(
        [helper.make_node("MatMul", ["x", "w"], ["y"])], "g",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 1024])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, cols])],
        [numpy_helper.from_array(w, "w")])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    work.mkdir(parents=True, exist_ok=True)
    path = work / "big.onnx"
    for old in (path, work / "big.onnx.data"):     # onnx appends to an existing data file
        old.unlink(missing_ok=True)
    onnx.save_model(model, str(path), save_as_external_data=True, location="big.onnx.data",
                    size_threshold=0)
    return path


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mb", type=int, default=256)
    ap.add_argument("--work", default="/tmp/owned-weights")
    ap.add_argument("--repeat", type=int, default=2)
    args = ap.parse_args()
    model = write_model(Path(args.work), args.mb)
    root = Path(__file__).resolve().parents[1]
    for _ in range(args.repeat):
        for mode in ("path", "memory"):
            out = subprocess.run([sys.executable, "-c", CHILD, mode, str(model)], cwd=root,
                                 capture_output=True, text=True, check=True)
            print(json.dumps(json.loads(out.stdout.strip().splitlines()[-1])))
    return 0


if __name__ == "__main__":
    sys.exit(main())
