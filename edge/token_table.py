"""The token table as a bundle stores it: llama.cpp's Q8_0, int8 in blocks of 32 along D.

Row t of the table [V, D] is q[t] (int8) times one fp16 scale d per block of 32:
w = d * q, d = max|w| / 127 over the block (llama.cpp's quantize_row_q8_0). Half the bytes
of fp16 (1.06 bytes a weight with the scales): llama-1b's 128256 x 2048 table is 259 MB
instead of 501. SmolLM2's GGUF stores its table as Q8_0, so for smol this is the
checkpoint's own table, exact: d is recovered bit for bit from max|w| (= 127 d exactly in
fp32), and q with it. Only the rows the loop embeds are widened to fp32 (a few per tick).
"""
from __future__ import annotations

import numpy as np

BLOCK = 32          # weights per scale along D (Q8_0's QK8_0)


class Q8Table:
    """q [V, D] int8, d [V, D / BLOCK] fp16; `table[t]` is row t as fp32 [D]."""

    def __init__(self, q: np.ndarray, d: np.ndarray):
        v, dim = q.shape
        if q.dtype != np.int8 or d.dtype != np.float16 or d.shape != (v, dim // BLOCK) \
                or dim % BLOCK:
            raise ValueError(f"a Q8_0 table is int8 [V, D] with D a multiple of {BLOCK} and "
                             f"fp16 scales [V, D/{BLOCK}]; got {q.dtype} {list(q.shape)} and "
                             f"{d.dtype} {list(d.shape)}")
        self.q, self.d = q, d
        self.shape = q.shape
        self.nbytes = q.nbytes + d.nbytes

    @classmethod
    def quantize(cls, w: np.ndarray) -> Q8Table:
        """Q8_0 of an fp32 table [V, D] (D a multiple of BLOCK), as llama.cpp rounds it."""
        v, dim = w.shape
        blocks = np.asarray(w, np.float32).reshape(v, dim // BLOCK, BLOCK)
        d = (np.abs(blocks).max(-1) / 127.0).astype(np.float16)              # [V, D/32]
        d32 = d.astype(np.float32)[..., None]
        inv = np.divide(1.0, d32, out=np.zeros_like(d32), where=d32 != 0)
        q = np.clip(np.rint(blocks * inv), -127, 127).astype(np.int8)
        return cls(q.reshape(v, dim), d)

    def __getitem__(self, t) -> np.ndarray:
        """Row t as fp32 [D] (an int token id)."""
        q = self.q[t].reshape(-1, BLOCK).astype(np.float32)
        return (q * self.d[t].astype(np.float32)[:, None]).reshape(-1)

    def dequantize(self) -> np.ndarray:
        """The whole table as fp32 [V, D] (offline: tests and the accuracy report)."""
        v, dim = self.shape
        q = self.q.reshape(v, dim // BLOCK, BLOCK).astype(np.float32)
        return (q * self.d.astype(np.float32)[..., None]).reshape(v, dim)


def stored_table(w: np.ndarray, all_fp32: bool) -> np.ndarray | Q8Table:
    """The table as a bundle stores it: Q8_0 unless every stage is fp32 (or D is not a
    multiple of BLOCK, which no preset has): then fp32."""
    if all_fp32 or w.shape[1] % BLOCK:
        return np.ascontiguousarray(w, np.float32)
    return Q8Table.quantize(w)
