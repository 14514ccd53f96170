"""DSDrive's reasoning head: Qwen2-style decoder layers over [context ; answer tokens].

The layers are the backbone's (edge/model/llama.py) with bias on q/k/v. The head has no
token table of its own: answer tokens are embedded with the backbone's `embed_tokens`
and logits use the same table (tied), so `generate` takes both as functions.
"""
from __future__ import annotations

from collections.abc import Callable, Iterable

import torch

from edge import history
from edge.config import ReasoningConfig
from edge.model.llama import DecoderStack


class ReasoningHead(DecoderStack):
    """Qwen2 layers (`layers.{i}.self_attn.{q,k,v,o}_proj`, `mlp.{gate,up,down}_proj`,
    `input_layernorm`, `post_attention_layernorm`) and a final `norm`; width `dim`.
    forward / forward_cached as LlamaBackbone's, returning final-norm hidden states."""

    def __init__(self, cfg: ReasoningConfig, dim: int):
        super().__init__(dim, cfg.n_layers, cfg.n_heads, cfg.n_kv_heads, cfg.ffn_dim,
                         cfg.norm_eps, bias=True, rope_theta=cfg.rope_theta)
        self.cfg = cfg


def apply_repeat_penalty(logits: torch.Tensor, generated_ids: Iterable[int],
                         p: float) -> torch.Tensor:
    """The decoder's repeat penalty (edge.history.apply_repeat_penalty, the one rule the
    runtime applies too) on logits [V]; returns a new tensor, the input left as it was."""
    out = history.apply_repeat_penalty(logits.detach().cpu().numpy().copy(),
                                       list(generated_ids), p)
    return torch.from_numpy(out).to(logits.device)


@torch.no_grad()
def generate(head: DecoderStack, context: torch.Tensor,
             embed_fn: Callable[[torch.Tensor], torch.Tensor],
             logits_fn: Callable[[torch.Tensor], torch.Tensor],
             bos_id: int, eos_id: int, max_new_tokens: int,
             repeat_penalty: float) -> list[int]:
    """Greedy answer from BOS until EOS (not included) or max_new_tokens.

    context [C,D] (the context rows, oldest first); embed_fn(ids [N] int64) -> [N,D];
    logits_fn(hidden [D]) -> [V]. The repeat penalty covers the tokens generated so far
    in this answer only (not the context, not BOS). Prefills [context ; embed(BOS)]
    through forward_cached, then feeds one token per step.
    """
    if max_new_tokens <= 0:
        return []
    C, device = context.shape[0], context.device
    past_key, past_value = head.empty_cache(1, C + 1 + max_new_tokens, context.dtype)
    bos = embed_fn(torch.tensor([bos_id], device=device))
    x = torch.cat([context, bos.to(context.dtype)])[None]               # (1, C+1, D)
    past, out = 0, []
    while True:
        hidden, k, v = head.forward_cached(x, torch.tensor([past], device=device),
                                           past_key, past_value)
        T = x.shape[1]
        past_key[:, :, :, past:past + T] = k
        past_value[:, :, :, past:past + T] = v
        past += T
        logits = apply_repeat_penalty(logits_fn(hidden[0, -1]), out, repeat_penalty)
        token = int(logits.argmax())
        if token == eos_id:
            return out
        out.append(token)
        if len(out) == max_new_tokens:
            return out
        x = embed_fn(torch.tensor([token], device=device)).to(context.dtype)[None]   # (1, 1, D)
