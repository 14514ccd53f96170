"""Tiny llama GGUF files written in tests (llama.cpp's layout: Q and K rows permuted for its
adjacent-pair RoPE), at F32 or with the layers' matrices as Q4_1 blocks."""
from __future__ import annotations

import gguf
import numpy as np
import torch

from edge.config import BackboneConfig
from edge.weights.gguf_llama import BLOCK_NAMES, GLOBAL_NAMES


def permute_like_llama_cpp(w: torch.Tensor, n_heads: int):
    """convert_hf_to_gguf.py's permute (HF rotate_half rows -> adjacent pairs)."""
    rows, cols = w.shape
    return w.reshape(n_heads, 2, rows // n_heads // 2, cols).swapaxes(1, 2).reshape(rows, cols)


def write_gguf(path, cfg: BackboneConfig, state, arch="llama", skip=(), q4_1=False):
    """state: HF-named tensors. q4_1: the layers' weight matrices as Q4_1 blocks
    (gguf.quants, llama.cpp's reference rounding), the rest F32."""
    w = gguf.GGUFWriter(str(path), arch)
    w.add_block_count(cfg.n_layers)
    w.add_embedding_length(cfg.dim)
    w.add_feed_forward_length(cfg.ffn_dim)
    w.add_head_count(cfg.n_heads)
    w.add_head_count_kv(cfg.n_kv_heads)
    w.add_rope_freq_base(cfg.rope_theta)
    w.add_layer_norm_rms_eps(cfg.norm_eps)
    w.add_vocab_size(cfg.vocab_size)
    w.add_rope_dimension_count(cfg.head_dim)
    names = dict((h, g) for g, h in GLOBAL_NAMES.items())
    for i in range(cfg.n_layers):
        names.update({f"layers.{i}.{h}": f"blk.{i}.{g}" for g, h in BLOCK_NAMES.items()})
    for hf_name, gguf_name in names.items():
        if gguf_name in skip:
            continue
        t = state[hf_name]
        if hf_name.endswith("q_proj.weight"):
            t = permute_like_llama_cpp(t, cfg.n_heads)
        elif hf_name.endswith("k_proj.weight"):
            t = permute_like_llama_cpp(t, cfg.n_kv_heads)
        t = np.ascontiguousarray(t.detach().numpy(), dtype=np.float32)
        if q4_1 and gguf_name.startswith("blk.") and t.ndim == 2:
            q4 = gguf.GGMLQuantizationType.Q4_1
            w.add_tensor(gguf_name, gguf.quants.quantize(t, q4), raw_dtype=q4)
        else:
            w.add_tensor(gguf_name, t)
    w.write_header_to_file()
    w.write_kv_data_to_file()
    w.write_tensors_to_file()
    w.close()
