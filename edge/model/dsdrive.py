"""The DSDrive reference model in eager PyTorch fp32: the oracle every fast path is held to.

Submodule names follow LMDrive's checkpoints (docs/design.md), so loading is a rename-free
copy. `ReferenceAgent` recomputes the whole sequence every step, as the LMDrive agent does.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch
from torch import nn

from edge.config import N_WAYPOINTS, TOKENS_PER_FRAME, HistoryConfig, ModelConfig
from edge.heads import p_end_from_logits
from edge.history import History, context_rows, pad_instruction, sequence_layout
from edge.model.llama import LlamaBackbone
from edge.model.qformer import QFormer
from edge.model.reasoning import ReasoningHead, generate
from edge.model.vision import VisionEncoder
from edge.sensors import Frame, preprocess

SENSOR_INPUTS = ("front", "left", "right", "rear", "focus", "lidar", "lidar_cells", "speed")


def mlp_head(dim: int, out: int) -> nn.Sequential:
    """LMDrive's `waypoints_predictor` / `end_predictor`: Linear(D, D), ReLU, Linear(D, out)."""
    return nn.Sequential(nn.Linear(dim, dim), nn.ReLU(), nn.Linear(dim, out))


class DSDrive(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        d, q = cfg.backbone.dim, cfg.qformer
        self.visual_encoder = VisionEncoder(cfg.vision)
        self.ln_vision = nn.LayerNorm(cfg.vision.d_model)
        self.query_tokens = nn.Parameter(torch.randn(1, q.n_query, q.hidden) * 0.02)
        self.Qformer = QFormer(q, cfg.vision.d_model, cfg.backbone.vocab_size)
        self.llm_proj = nn.Linear(q.hidden, d)
        self.llm_model = LlamaBackbone(cfg.backbone)
        self.waypoints_predictor = mlp_head(d, 2 * N_WAYPOINTS)
        self.end_predictor = mlp_head(d, 2)
        self.reasoning_head = ReasoningHead(cfg.reasoning, d)

    def encode_frame(self, sensors: dict[str, torch.Tensor], instruction_ids: torch.Tensor,
                     instruction_mask: torch.Tensor) -> torch.Tensor:
        """One frame's sensors + the instruction [1,64] -> 4 backbone tokens [1, 4, D]."""
        return self.llm_proj(self.bridge_input(sensors, instruction_ids, instruction_mask))

    def bridge_input(self, sensors: dict[str, torch.Tensor], instruction_ids: torch.Tensor,
                     instruction_mask: torch.Tensor) -> torch.Tensor:
        """encode_frame before llm_proj: the Q-Former's output [1, 4, 768] (the frozen part
        of the encoder stage when training fits llm_proj)."""
        visual = self.visual_encoder(*(sensors[k] for k in SENSOR_INPUTS))   # [1, 106, 256]
        visual = self.ln_vision(visual)
        queries = self.query_tokens.expand(visual.shape[0], -1, -1)
        return self.Qformer(queries, visual, instruction_ids, instruction_mask)

    def heads(self, hidden: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Final-norm hidden [B, D] -> waypoints [B, 5, 2] (m), end logits [B, 2]."""
        wp = self.waypoints_predictor(hidden).reshape(-1, N_WAYPOINTS, 2)
        return wp, self.end_predictor(hidden)

    def embed_tokens(self, ids: list[int]) -> torch.Tensor:
        """Token ids -> backbone embeddings [len, D]."""
        return self.llm_model.embed_tokens(torch.tensor(ids, dtype=torch.long))

    def reason(self, context: torch.Tensor, bos_id: int, eos_id: int) -> list[int]:
        """Greedy think-and-answer tokens from context hidden states [C, D]."""
        r = self.cfg.reasoning
        return generate(self.reasoning_head, context,
                        embed_fn=lambda ids: self.llm_model.embed_tokens(ids),
                        logits_fn=self.llm_model.lm_logits,
                        bos_id=bos_id, eos_id=eos_id,
                        max_new_tokens=r.max_new_tokens, repeat_penalty=r.repeat_penalty)


@dataclass
class StepResult:
    waypoints: np.ndarray          # [5, 2] m, the newest frame's
    p_end: float
    hidden: np.ndarray             # [D] final-norm hidden the heads read
    frame_index: int               # newest frame's index in the history
    kept: list[int]                # frame indices in the sequence
    reset_reason: str | None       # reset applied before this step
    sequence_length: int
    reasoning_ids: list[int] = field(default_factory=list)
    reasoning_text: str | None = None


class ReferenceAgent:
    """The LMDrive agent's inference loop with full recomputation every step.

    Preprocessing uses one seeded generator consumed once per step, the same contract the
    runtime keeps, so both see identical inputs for the same frames.
    """

    def __init__(self, model: DSDrive, tokenizer, seed: int = 0,
                 history: HistoryConfig | None = None):
        self.model = model.eval()
        self.tok = tokenizer
        self.cfg = model.cfg
        self.history = History(history or self.cfg.history)
        self.rng = np.random.default_rng(seed)
        self.frame_tokens: dict[int, torch.Tensor] = {}   # index -> [4, D]
        self.instr_ids: list[int] = []

    @torch.no_grad()
    def step(self, frame: Frame, reason: bool = False) -> StepResult:
        h = self.history.cfg
        notice = self.tok.encode(frame.notice) if frame.notice else None
        index, reset = self.history.start_frame(frame.instruction, notice)
        if index == 0:
            self.frame_tokens.clear()
            self.instr_ids = self.tok.encode(frame.instruction)[:h.max_instruction_tokens]
        ids, mask = pad_instruction(self.instr_ids, h.max_instruction_tokens)
        sensors = {k: torch.from_numpy(v) for k, v in preprocess(frame, self.rng, self.cfg.vision).items()}
        self.frame_tokens[index] = self.model.encode_frame(
            sensors, torch.from_numpy(ids), torch.from_numpy(mask))[0]
        kept = self.history.kept()
        notices = {f: self.history.notice_of(f) for f in kept if self.history.notice_of(f)}
        starts, length = sequence_layout(len(self.instr_ids), kept, notices)
        parts = [self.model.embed_tokens(self.instr_ids)]
        for f in kept:
            parts.append(self.frame_tokens[f])
            if f in notices:
                parts.append(self.model.embed_tokens(notices[f]))
        embeds = torch.cat(parts, 0)[None]                       # [1, S, D]
        hidden = self.model.llm_model(embeds)[0]                  # [S, D]
        head_pos = starts[kept[-1]] + TOKENS_PER_FRAME - 1        # the newest frame's 4th token
        wp, end_logits = self.model.heads(hidden[head_pos][None])
        # .float(): under autocast (bench/compare.py's bf16 peer) the heads give bf16
        p_end = p_end_from_logits(end_logits.float().numpy())
        result = StepResult(waypoints=wp[0].float().numpy(), p_end=p_end,
                            hidden=hidden[head_pos].float().numpy(),
                            frame_index=index, kept=kept, reset_reason=reset,
                            sequence_length=length)
        if reason:
            rows = context_rows(starts, self.history.context(self.cfg.reasoning.context_frames))
            result.reasoning_ids = self.model.reason(hidden[rows], self.tok.bos_id, self.tok.eos_id)
            result.reasoning_text = self.tok.decode(result.reasoning_ids)
        self.history.finish_frame(p_end)
        return result
