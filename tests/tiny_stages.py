"""The tiny preset's four stages exported once per test process (shared by test_export,
test_quantize and test_bundle_writer; a plain cache, since fixtures do not cross files
without a conftest)."""
from __future__ import annotations

import atexit
import functools
import shutil
import tempfile
from pathlib import Path
from types import SimpleNamespace

import numpy as np


@functools.lru_cache(maxsize=None)
def tiny_stages() -> SimpleNamespace:
    from edge.config import TINY
    from edge.model.build import build_model
    from edge.model.dsdrive import pad_instruction
    from edge.sensors import preprocess
    from world.source import DEFAULT_INSTRUCTIONS, SyntheticSource
    from quantize.export import export_stage
    from quantize.pipeline import load_tokenizer
    from edge.contract import STAGES, stage_specs
    from quantize.stages import example_inputs, stage_modules

    model, _ = build_model(TINY)
    tok = load_tokenizer(None, TINY)
    # the instruction text these tolerances were set on (the drive picks its own)
    frame = SyntheticSource(seed=0, instructions=DEFAULT_INSTRUCTIONS).next_frame()
    sensors = preprocess(frame, np.random.default_rng(0), TINY.vision)
    ids, mask = pad_instruction(tok.encode(frame.instruction), TINY.history.max_instruction_tokens)
    feeds = example_inputs(model, sensors, ids, mask, bos_id=tok.bos_id)
    specs, modules = stage_specs(TINY), stage_modules(model)
    work = Path(tempfile.mkdtemp(prefix="dsdrive-test-stages-"))
    atexit.register(shutil.rmtree, work, True)
    paths = {n: export_stage(modules[n], specs[n], feeds[n], work / "fp32" / specs[n].file)
             for n in STAGES}
    return SimpleNamespace(cfg=TINY, model=model, tokenizer=tok, feeds=feeds, specs=specs,
                           modules=modules, paths=paths, work=work)


def ort_run(path: Path, feeds: dict[str, np.ndarray]) -> list[np.ndarray]:
    import onnxruntime as ort
    so = ort.SessionOptions()
    so.log_severity_level = 3
    s = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
    return s.run(None, {i.name: feeds[i.name] for i in s.get_inputs()})
