"""Torch wrappers that give each stage exactly the I/O of docs/design.md's stage table.

Each wrapper holds references to the reference model's submodules (no copies, no new
weights), so a stage's fp32 graph computes what the reference computes; tests hold every
stage to the reference within 1e-4. `example_inputs` gives realistic inputs per stage.

Export trick (measured on smol, one thread: backbone int4 T=1 27 -> 19 ms): the cached
decoder stages use `grouped_cached_attention`, the same math as the reference's
`forward_cached` arranged for ONNX. The reference concatenates the cache with the new keys
and repeats KV heads to the query heads (repeat_interleave), which in ONNX copies the whole
[KVH, S, hd] cache twice per layer per call. Here the query heads that share a KV head are
stacked as rows, scores against the cache and against the new tokens are computed apart,
and one softmax runs over both: no cache-sized copies but the per-layer slice.
"""
from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from edge.config import TOKENS_PER_FRAME, ModelConfig
from edge.model.dsdrive import SENSOR_INPUTS, DSDrive
from edge.model.llama import Attention, DecoderStack, rotate_half
from edge.contract import StageSpec, max_reason_t, stage_specs


class EncoderStage(nn.Module):
    """Sensors + instruction -> frame_tokens [1, 4, D]: vision, ln_vision, Q-Former, llm_proj.
    project=False stops before llm_proj: the Q-Former's output [1, 4, 768], the frozen part
    that training caches (training/features.py)."""

    def __init__(self, model: DSDrive, project: bool = True):
        super().__init__()
        self.model, self.project = model, project

    def forward(self, front, left, right, rear, focus, lidar, lidar_cells, speed,
                instruction_ids, instruction_mask):
        sensors = dict(zip(SENSOR_INPUTS, (front, left, right, rear, focus, lidar,
                                           lidar_cells, speed)))
        encode = self.model.encode_frame if self.project else self.model.bridge_input
        return encode(sensors, instruction_ids, instruction_mask)


def grouped_cached_attention(attn: Attention, x, cos, sin, past_ok, causal, past_k, past_v):
    """Attention.forward with a cache, without concatenating or repeating the cache.

    x [B,T,D]; cos/sin [B,1,T,hd]; past_ok [1,S] bool (slot < past_len); causal
    [rep*T, T] bool (row r*T + t attends new token j <= t); past_k/v [B,KVH,S,hd].
    Returns (out [B,T,D], k [B,KVH,T,hd] after RoPE, v [B,KVH,T,hd]).
    """
    B, T, _ = x.shape
    H, KVH, hd = attn.n_heads, attn.n_kv_heads, attn.head_dim
    rep = H // KVH
    q = attn.q_proj(x).view(B, T, H, hd).transpose(1, 2)                   # (B, H, T, hd)
    k = attn.k_proj(x).view(B, T, KVH, hd).transpose(1, 2)                 # (B, KVH, T, hd)
    v = attn.v_proj(x).view(B, T, KVH, hd).transpose(1, 2)
    q = q * cos + rotate_half(q) * sin
    k = k * cos + rotate_half(k) * sin
    # query head h = g * rep + r reads KV head g (repeat_interleave): rows (r, t) of group g
    qg = q.reshape(B, KVH, rep * T, hd) * (1.0 / math.sqrt(hd))            # (B, KVH, rep*T, hd)
    s_past = (qg @ past_k.transpose(-1, -2)).masked_fill(~past_ok, float("-inf"))   # (.., S)
    s_new = (qg @ k.transpose(-1, -2)).masked_fill(~causal, float("-inf"))          # (.., T)
    S = past_k.shape[2]
    p = torch.cat([s_past, s_new], -1).softmax(-1)     # every row attends itself: no empty row
    out = p[..., :S] @ past_v + p[..., S:] @ v                             # (B, KVH, rep*T, hd)
    out = out.reshape(B, H, T, hd).transpose(1, 2).reshape(B, T, H * hd)
    return attn.o_proj(out), k, v


def cached_stack_forward(stack: DecoderStack, embeds, past_len, past_key, past_value):
    """DecoderStack.forward_cached (same I/O and math) through grouped_cached_attention."""
    B, T, _ = embeds.shape
    S = past_key.shape[3]
    idx = torch.arange(T, device=embeds.device)
    slots = torch.arange(S, device=embeds.device)
    cos, sin = stack.rope((past_len + idx)[None].expand(B, T), embeds.dtype)
    attn0 = stack.layers[0].self_attn
    rep = attn0.n_heads // attn0.n_kv_heads
    past_ok = (slots < past_len)[None, :]                                   # (1, S)
    causal = (idx[None, :] <= idx[:, None]).repeat(rep, 1)                  # (rep*T, T)
    x, keys, values = embeds, [], []
    for i, layer in enumerate(stack.layers):
        h, k, v = grouped_cached_attention(layer.self_attn, layer.input_layernorm(x), cos, sin,
                                           past_ok, causal, past_key[i], past_value[i])
        x = x + h
        x = x + layer.mlp(layer.post_attention_layernorm(x))
        keys.append(k)
        values.append(v)
    return stack.norm(x), torch.stack(keys), torch.stack(values)


class BackboneStage(nn.Module):
    """embeds [1,T,D], past_len [1], past K/V [L,1,KVH,S,hd] -> hidden, new K/V [L,1,KVH,T,hd]."""

    def __init__(self, model: DSDrive):
        super().__init__()
        self.llm = model.llm_model

    def forward(self, embeds, past_len, past_key, past_value):
        return cached_stack_forward(self.llm, embeds, past_len, past_key, past_value)


class PlanHeadsStage(nn.Module):
    """hidden [1, D] -> waypoints [1, 5, 2] (m), end_logits [1, 2]."""

    def __init__(self, model: DSDrive):
        super().__init__()
        self.model = model

    def forward(self, hidden):
        return self.model.heads(hidden)


class ReasonStage(nn.Module):
    """One reasoning step: embeds [1,T,D] + cache -> logits [1,V] of the last new token.

    The vocabulary projection is tied to the backbone's token table; it is held here
    transposed ([D, V], a plain MatMul weight) so weight-only quantizers can take it.
    """

    def __init__(self, model: DSDrive):
        super().__init__()
        self.head = model.reasoning_head
        self.register_buffer("vocab_t", model.llm_model.embed_tokens.weight.detach().T.contiguous(),
                             persistent=False)

    def forward(self, embeds, past_len, past_key, past_value):
        hidden, new_key, new_value = cached_stack_forward(self.head, embeds, past_len, past_key,
                                                          past_value)
        return hidden[:, -1] @ self.vocab_t, new_key, new_value     # [1, V]


STAGE_MODULES = {"encoder": EncoderStage, "backbone": BackboneStage,
                 "plan_heads": PlanHeadsStage, "reason": ReasonStage}


def stage_modules(model: DSDrive) -> dict[str, nn.Module]:
    return {name: cls(model).eval() for name, cls in STAGE_MODULES.items()}


def _zeros(spec: StageSpec, name: str) -> np.ndarray:
    t = next(t for t in spec.inputs if t.name == name)
    return np.zeros(t.shape, dtype=t.dtype)


def example_inputs(model: DSDrive, sensors: dict[str, np.ndarray], instruction_ids: np.ndarray,
                   instruction_mask: np.ndarray, bos_id: int = 1,
                   seed: int = 0) -> dict[str, dict[str, np.ndarray]]:
    """Realistic inputs per stage, from one preprocessed frame and an instruction.

    Backbone: a 4-token frame step after the instruction prefix is cached (past_len > 0).
    Reason: a prefill of [context ; BOS-like row] with T = context rows + 1, empty cache.
    Unused cache slots hold seeded noise: the stages must ignore them.
    """
    cfg: ModelConfig = model.cfg
    specs = stage_specs(cfg)
    rng = np.random.default_rng(seed)
    with torch.no_grad():
        enc_in = {**sensors, "instruction_ids": instruction_ids,
                  "instruction_mask": instruction_mask}
        t = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in enc_in.items()}
        frame = model.encode_frame({k: t[k] for k in SENSOR_INPUTS}, t["instruction_ids"],
                                   t["instruction_mask"])                   # [1, 4, D]
        n_instr = int(instruction_mask.sum())
        instr = model.llm_model.embed_tokens(t["instruction_ids"][:, :n_instr])   # [1, n, D]
        pk = torch.from_numpy(rng.standard_normal(_zeros(specs["backbone"], "past_key").shape,
                                                  dtype=np.float32))
        pv = torch.from_numpy(rng.standard_normal(pk.shape, dtype=np.float32))
        _, k, v = model.llm_model.forward_cached(instr, torch.tensor([0]), pk, pv)
        pk[:, :, :, :n_instr], pv[:, :, :, :n_instr] = k, v
        hidden = model.llm_model.forward(torch.cat([instr, frame], 1))[:, -1]   # [1, D]
        c = max_reason_t(cfg) - 1
        rows = torch.cat([frame] * (c // TOKENS_PER_FRAME), 1)               # [1, C, D]
        bos = model.llm_model.embed_tokens(torch.tensor([[bos_id]]))
        rk = rng.standard_normal(_zeros(specs["reason"], "past_key").shape, dtype=np.float32)
        rv = rng.standard_normal(rk.shape, dtype=np.float32)
    return {
        "encoder": {k: np.ascontiguousarray(v) for k, v in enc_in.items()},
        "backbone": {"embeds": frame.numpy(), "past_len": np.array([n_instr], np.int64),
                     "past_key": pk.numpy(), "past_value": pv.numpy()},
        "plan_heads": {"hidden": hidden.numpy()},
        "reason": {"embeds": torch.cat([rows, bos], 1).numpy(),
                   "past_len": np.array([0], np.int64), "past_key": rk, "past_value": rv},
    }


@torch.no_grad()
def run_torch(module: nn.Module, spec: StageSpec, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Run a stage wrapper on numpy feeds (table order) -> {output name: array}."""
    args = [torch.from_numpy(np.ascontiguousarray(feeds[t.name])) for t in spec.inputs]
    out = module(*args)
    out = out if isinstance(out, tuple) else (out,)
    return {t.name: o.numpy() for t, o in zip(spec.outputs, out)}
