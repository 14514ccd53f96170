"""The on-device path never imports torch (nor the onnx package, absent from the base
install): importing the runtime and running ticks leaves both out of sys.modules."""
import subprocess
import sys

SCRIPT = r"""
import sys
import runtime.loop, runtime.bundle, runtime.stages, cli.run_cmd, runtime.memory
import runtime.scheduler, runtime.kvcache, runtime.profiler, runtime.stats, runtime.trace
import edge.sensors, edge.control, world.source, world.replay, world.teacher
import dataclasses
from edge.config import TINY, with_overrides
from world.source import SyntheticSource
from runtime.loop import Loop, LoopOptions
from runtime.testing import FakeClock
from runtime.profiles import load_profile
from runtime.testing import FakeStages

cfg = with_overrides(TINY, backbone=dataclasses.replace(TINY.backbone, vocab_size=300))
clock = FakeClock()
st = FakeStages(cfg, cost_s={"encode": 0.05}, advance=clock.advance)
loop = Loop(st, SyntheticSource(seed=0), load_profile("cpu-2core"), cfg=cfg,
            tokenizer=st.tokenizer, embeddings=st.embeddings,
            options=LoopOptions(clock=clock, sleep=clock.sleep))
summary = loop.run(ticks=2)
assert summary.planned == 2 and summary.answers >= 1, summary.to_dict()
bad = [m for m in ("torch", "onnx") if m in sys.modules]
print("imported:", bad)
sys.exit(1 if bad else 0)
"""


def test_runtime_path_imports_no_torch():
    r = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
