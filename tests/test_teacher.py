"""The teacher's think-and-answer text (world/teacher.py)."""
from __future__ import annotations

import numpy as np

from edge.answer import parse_waypoints
from edge.config import SMOL
from world.source import SyntheticSource
from world.teacher import teacher_text


def test_teacher_answers_parse_fit_and_vary(tokenizer):
    src = SyntheticSource(seed=3)
    texts, lengths = set(), []
    for i in range(0, 1600, 16):
        f = src.frame_at(i)
        gt = src.waypoints_at(i)
        text = teacher_text(f.truth, f.speed, gt, variant=i // 8)
        assert text.isascii()
        np.testing.assert_allclose(parse_waypoints(text), gt, atol=0.051)   # 0.1 m rounding
        ids = tokenizer.encode(text)
        assert tokenizer.decode(ids) == text                  # SmolLM2 round-trips it
        lengths.append(len(ids))
        texts.add(text.split(" Waypoints")[0])
    assert max(lengths) <= SMOL.reasoning.max_new_tokens
    assert len(texts) > 20                                   # templates and facts vary
    joined = " ".join(texts)
    for phrase in ("ahead", "lane", "Plan: Slow down", "stop", "traffic light ahead is red"):
        assert phrase in joined
