"""The stages on their way into a bundle: one record the pipeline's steps pass along, in
place of a dozen per-stage dicts as positional arguments. No torch."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from edge.contract import STAGES
from edge.targets import ONNXRUNTIME


@dataclass
class StageSet:
    """Per stage name (edge.contract.STAGES). quantize.target.choose_backends moves a stage
    to OpenVINO in place: its shipped graph, settings, precision and backend."""
    paths: dict[str, Path]                     # the graph each stage ships
    precisions: dict[str, str]
    settings: dict[str, dict] = field(default_factory=dict)    # its recipe's record
    backends: dict[str, str] = field(default_factory=lambda: dict.fromkeys(STAGES, ONNXRUNTIME))
    fp32: dict[str, Path] = field(default_factory=dict)        # export's graphs (OpenVINO's source)
    feeds: dict[str, dict] = field(default_factory=dict)       # example inputs, name -> array
    torch_outs: dict[str, dict] = field(default_factory=dict)  # PyTorch's outputs on feeds
