"""The runtime's KV strategy is exact: cached stable prefix + transient newest frame gives
the reference's full recomputation, tick after tick, through resets and notices.

Tolerance: waypoints within 1e-3 m (fp32 ONNX vs eager PyTorch; observed ~1e-6).
"""
from __future__ import annotations

import dataclasses

import numpy as np

from edge.config import TINY
from edge.history import RESET_END, RESET_INSTRUCTION, RESET_MAX_FRAMES
from edge.model.build import build_model
from edge.model.dsdrive import ReferenceAgent
from world.source import SyntheticSource
from edge.tokenizer import Tokenizer
from runtime.bundle import load_bundle
from runtime.driver import Planner, Reasoner
from runtime.profiles import load_profile
from runtime.stages import BundleStages

TICKS = 60
NOTICE = "Watch out for the cyclist on the right."


END_FROM_TICK = 40      # the P(end) threshold drops here (see below)


def test_runtime_matches_reference_recomputation(tiny_fp32_bundle):
    bundle = load_bundle(tiny_fp32_bundle)
    stages = BundleStages(bundle, load_profile("cpu-2core"))
    tok = Tokenizer.from_file(bundle.tokenizer_path)
    model, _ = build_model(TINY)            # the same seeded weights the bundle was built from
    src = SyntheticSource(seed=0, instruction_every=30)
    frames = [src.next_frame() for _ in range(TICKS)]
    for i in (9, 10, 13, 22):               # notices on strided and transient frames
        frames[i] = dataclasses.replace(frames[i], notice=NOTICE)
    # Resets: max frames at tick 20, the instruction at 30, P(end) from END_FROM_TICK on.
    # The end head is untrained and its P(end) sits near 0.6 on every frame, so the P(end)
    # reset is provoked by lowering the threshold on both sides at one tick: from then on
    # every step ends its history (a chain of resets that must stay exact too).
    history = dataclasses.replace(TINY.history, max_frames=20, end_threshold=1.1)

    ref = ReferenceAgent(model, tok, seed=0, history=history)
    planner = Planner(stages, TINY, tok, bundle.embeddings, history=history, seed=0)
    reasoner = Reasoner(stages, TINY, tok, bundle.embeddings)
    worst, resets, answers = 0.0, set(), 0
    for i, frame in enumerate(frames):
        if i == END_FROM_TICK:
            for h in (ref.history, planner.history):
                h.cfg = dataclasses.replace(h.cfg, end_threshold=0.5)
        reason = i % 15 == 5
        r = ref.step(frame, reason=reason)
        p = planner.plan_tick(frame)
        assert (p.frame_index, p.reset) == (r.frame_index, r.reset_reason), f"tick {i}"
        worst = max(worst, float(np.abs(r.waypoints - p.waypoints).max()))
        assert abs(r.p_end - p.p_end) < 1e-4, f"tick {i}"
        resets.add(r.reset_reason)
        if reason:
            reasoner.start(planner, i, "test")
            while not reasoner.step():
                pass
            assert reasoner.answer_ids() == r.reasoning_ids, f"tick {i}: answers differ"
            answers += 1
    assert worst < 1e-3, worst
    assert {RESET_INSTRUCTION, RESET_MAX_FRAMES, RESET_END} <= resets, resets
    assert answers == TICKS // 15
