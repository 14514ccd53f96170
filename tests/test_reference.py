"""The reference model and agent: shapes, history semantics, determinism."""
from __future__ import annotations

import dataclasses
import subprocess
import sys

import numpy as np
import pytest
import torch

from edge.config import TINY, TOKENS_PER_FRAME, VISUAL_TOKENS
from edge.model.dsdrive import ReferenceAgent, pad_instruction
from edge.sensors import preprocess
from world.source import SyntheticSource

VISION = TINY.vision

NO_END_RESET = dataclasses.replace(TINY.history, end_threshold=1.1)   # untrained end head


def _sensors(frame, seed=0, vision=VISION):
    return {k: torch.from_numpy(v) for k, v in preprocess(frame, np.random.default_rng(seed), vision).items()}


def test_visual_tokens_and_frame_tokens_shapes(tiny_model, frames):
    frame = next(frames)
    s = _sensors(frame)
    with torch.no_grad():
        visual = tiny_model.visual_encoder(*(s[k] for k in
                 ("front", "left", "right", "rear", "focus", "lidar", "lidar_cells", "speed")))
        ids, mask = pad_instruction([10, 20, 30], 64)
        tokens = tiny_model.encode_frame(s, torch.from_numpy(ids), torch.from_numpy(mask))
    assert visual.shape == (1, VISUAL_TOKENS, TINY.vision.d_model)
    assert tokens.shape == (1, TOKENS_PER_FRAME, TINY.backbone.dim)


def test_frame_tokens_depend_on_the_instruction(tiny_model, frames):
    s = _sensors(next(frames))
    outs = []
    for ids in ([10, 20, 30], [40, 50]):
        i, m = pad_instruction(ids, 64)
        with torch.no_grad():
            outs.append(tiny_model.encode_frame(s, torch.from_numpy(i), torch.from_numpy(m)))
    assert (outs[0] - outs[1]).abs().max() > 1e-4


def test_agent_one_frame(tiny_model, tokenizer, frames):
    agent = ReferenceAgent(tiny_model, tokenizer)
    r = agent.step(next(frames), reason=True)
    assert r.waypoints.shape == (5, 2) and np.isfinite(r.waypoints).all()
    assert 0.0 <= r.p_end <= 1.0
    assert r.hidden.shape == (TINY.backbone.dim,)
    assert r.kept == [0] and r.frame_index == 0
    n_instr = len(tokenizer.encode(agent.history.instruction))
    assert r.sequence_length >= n_instr + TOKENS_PER_FRAME
    assert len(r.reasoning_ids) <= TINY.reasoning.max_new_tokens
    assert isinstance(r.reasoning_text, str)


def test_agent_follows_stride_and_is_deterministic(tiny_model, tokenizer):
    runs = []
    for _ in range(2):
        agent = ReferenceAgent(tiny_model, tokenizer, history=NO_END_RESET)
        src = iter(SyntheticSource(seed=3))
        runs.append([agent.step(next(src)) for _ in range(7)])
    assert [r.kept for r in runs[0]][-1] == [0, 4, 6]
    for a, b in zip(*runs):
        np.testing.assert_array_equal(a.waypoints, b.waypoints)


def test_newest_frame_only_sees_its_causal_prefix(tiny_model, tokenizer):
    """Transient frames leave no trace: step 6's result does not depend on frames 5's content."""
    src = list(f for _, f in zip(range(8), SyntheticSource(seed=5)))
    a = ReferenceAgent(tiny_model, tokenizer, history=NO_END_RESET)
    ra = [a.step(f) for f in src[:7]]
    b = ReferenceAgent(tiny_model, tokenizer, history=NO_END_RESET)
    swapped = src[:5] + [src[1]] + [src[6]]            # a different transient frame 5
    rb = [b.step(f) for f in swapped]
    # Frame 6 differs only through LiDAR shuffle order (float sums): 1e-5 m.
    np.testing.assert_allclose(ra[6].waypoints, rb[6].waypoints, atol=1e-5)
    assert np.abs(ra[5].waypoints - rb[5].waypoints).max() > 1e-6


def test_inspect_smol_counts():
    out = subprocess.run([sys.executable, "-m", "cli.main", "inspect", "--preset", "smol", "--json"],
                         capture_output=True, text=True, check=True).stdout
    import json
    parts = {r["part"]: r["parameters"] for r in json.loads(out)["parts"]}
    assert parts["backbone"] == 134_515_008
    assert 2.0e6 < parts["vision encoder"] < 2.5e6       # the compact encoder (COMPACT_VISION)
    out = subprocess.run([sys.executable, "-m", "cli.main", "inspect", "--preset", "smol-lmdrive",
                          "--json"], capture_output=True, text=True, check=True).stdout
    parts = {r["part"]: r["parameters"] for r in json.loads(out)["parts"]}
    assert 29e6 < parts["vision encoder"] < 33e6         # LMDrive's encoder


@pytest.mark.slow
def test_smol_one_frame(tokenizer):
    """smol with the real SmolLM2 backbone and the shipped perception weights: the shapes
    of MODEL_SPEC on one frame."""
    from edge.config import SMOL
    from edge.model.build import build_model, shipped_weights
    model, prov = build_model(SMOL)
    assert prov["backbone"].startswith("gguf:")
    shipped = "perception" in shipped_weights("smol")
    assert prov["vision"].startswith("safetensors:") == shipped, prov["vision"]
    frame = next(iter(SyntheticSource(seed=1)))
    s = _sensors(frame, vision=SMOL.vision)
    with torch.no_grad():
        visual = model.visual_encoder(*(s[k] for k in
                 ("front", "left", "right", "rear", "focus", "lidar", "lidar_cells", "speed")))
    assert visual.shape == (1, 106, 256)
    r = ReferenceAgent(model, tokenizer).step(frame)
    assert r.waypoints.shape == (5, 2) and 0.0 <= r.p_end <= 1.0
    assert r.sequence_length == len(tokenizer.encode(frame.instruction)) + 4
