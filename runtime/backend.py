"""The stage backend's two interfaces, as typing.Protocols. No torch.

StageBackend is what runtime.driver calls, a stage per method (shapes in runtime.stages'
docstring): runtime.stages.BundleStages, and runtime.testing's FakeStages and
FaultyStages. StageRunner is one stage's graph on one engine: onnxruntime
(runtime.stages._Bound) or OpenVINO (runtime.stages._OvBound over runtime.ov_backend).
Both are runtime_checkable: tests/test_backends.py holds every implementation to them.
"""
from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class StageRunner(Protocol):
    def run(self, feeds: dict[str, np.ndarray], t: int = 0) -> dict[str, np.ndarray]:
        """The stage's outputs by name; t: the call's token count (decoder stages)."""


@runtime_checkable
class StageBackend(Protocol):
    def encode(self, inputs: dict[str, np.ndarray]) -> np.ndarray:
        """Preprocessed sensors -> frame_tokens [4, D]."""

    def backbone(self, embeds: np.ndarray, past_len: int, cache) -> tuple:
        """embeds [T, D] after past_len cached rows -> (hidden [T, D], new_key, new_value)."""

    def plan(self, hidden: np.ndarray) -> tuple[np.ndarray, float]:
        """hidden [D] -> (waypoints [5, 2] m, p_end)."""

    def reason_step(self, embeds: np.ndarray, past_len: int, cache) -> tuple:
        """embeds [T, D] -> (logits [V], new_key, new_value)."""
