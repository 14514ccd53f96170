"""The GEMM probe of runtime/allowance.py beside the bundle's encoder, three times: the
reference for `profile --allowance-reference` is the probe figure at which this host class
runs the encoder at the quiet time its profile records (cpu-2core: 1.24 s a frame).
Usage: python bench/allowance_reference.py BUNDLE_DIR
"""
import sys, time, numpy as np
from runtime.allowance import probe_gflops
from runtime.bundle import load_bundle
from runtime.profiles import load_profile
from runtime.stages import BundleStages
b = load_bundle(sys.argv[1]); prof = load_profile("cpu-2core")
st = BundleStages(b, prof)
ins = {t.name: np.zeros(t.shape, t.dtype) for t in b.stages["encoder"].inputs}
st.encode(ins)
for k in range(3):
    g = probe_gflops()
    ts = []
    for _ in range(3):
        t = time.perf_counter(); st.encode(ins); ts.append(time.perf_counter() - t)
    e = float(np.median(ts))
    print(f"probe {g:.1f} GFLOP/s  encoder {e*1e3:.0f} ms  -> reference for 1240 ms: {g * e / 1.24:.1f}")
