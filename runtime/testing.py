"""Test doubles for the stage interface, the clock and the tokenizer. No torch.

They drive the real loop and stage driver in tests, the hardening matrix and benchmarks
that need no bundle: `FakeClock` (settable time), `FakeStages` (numpy stages of the
right shapes, deterministic, with a configurable cost per call), `FaultyStages` (wraps
any stages; armed `Fault`s raise, sleep or return NaN), `FakeTokenizer`.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from edge.config import N_WAYPOINTS, TOKENS_PER_FRAME, ModelConfig
from edge.heads import p_end_from_logits
from edge.contract import stage_specs
from runtime.stages import METHODS, StageError


class FakeClock:
    """A settable clock for tests: call it for the time (s); sleep/advance move it on."""

    def __init__(self, start: float = 0.0):
        self.t = float(start)

    def __call__(self) -> float:
        return self.t

    def sleep(self, seconds: float) -> None:
        if seconds > 0:
            self.t += seconds

    advance = sleep


# --- fault injection (tests, the hardening matrix) ---------------------------------------

class InjectedFault(RuntimeError):
    """Raised by FaultyStages where a fault was armed."""


@dataclass
class Fault:
    """A fault armed on one interface method.

    kind: 'raise' (InjectedFault), 'sleep' (`seconds` more before the call: a slow stage),
    'nan' (the first output filled with NaN). times: calls it fires on (None: every call
    until cleared); after: calls it lets through first.
    """
    method: str
    kind: str = "raise"
    times: int | None = 1
    after: int = 0
    seconds: float = 0.0

    def __post_init__(self):
        if self.method not in METHODS or self.kind not in ("raise", "sleep", "nan"):
            raise ValueError(f"no fault {self.kind!r} on {self.method!r}")


class FaultyStages:
    """Wraps any stages object; armed faults fire on its interface methods."""

    def __init__(self, stages, faults: tuple[Fault, ...] = (), sleep: Callable[[float], None] = time.sleep):
        self.inner, self.sleep = stages, sleep
        self.faults: list[Fault] = list(faults)
        self.fired = {m: 0 for m in METHODS}

    def arm(self, fault: Fault) -> None:
        self.faults.append(fault)

    def clear(self) -> None:
        self.faults.clear()

    def __getattr__(self, name):            # sessions, notes, providers ... of the inner
        return getattr(self.inner, name)

    def _call(self, method: str, *args):
        nan = False
        for f in list(self.faults):
            if f.method != method:
                continue
            if f.after > 0:
                f.after -= 1
                continue
            if f.times is not None:
                f.times -= 1
                if f.times <= 0:
                    self.faults.remove(f)
            self.fired[method] += 1
            if f.kind == "raise":
                raise InjectedFault(f"injected fault in {method}")
            if f.kind == "sleep":
                self.sleep(f.seconds)
            nan = nan or f.kind == "nan"
        out = getattr(self.inner, method)(*args)
        if nan:
            first = np.full(np.shape(out[0] if isinstance(out, tuple) else out), np.nan, np.float32)
            out = (first,) + tuple(out[1:]) if isinstance(out, tuple) else first
        return out

    def encode(self, inputs):
        return self._call("encode", inputs)

    def backbone(self, embeds, past_len, cache):
        return self._call("backbone", embeds, past_len, cache)

    def plan(self, hidden):
        return self._call("plan", hidden)

    def reason_step(self, embeds, past_len, cache):
        return self._call("reason_step", embeds, past_len, cache)


# --- a numpy stand-in for a bundle (tests, profiler tests) -------------------------------

class FakeTokenizer:
    """Bytes -> ids (3 + byte % (V - 3)); BOS 1, EOS 2. Round-trips ASCII text."""
    bos_id, eos_id = 1, 2

    def __init__(self, vocab_size: int):
        self.vocab_size = vocab_size

    def encode(self, text: str) -> list[int]:
        return [3 + b % (self.vocab_size - 3) for b in text.encode("utf-8")]

    def decode(self, ids) -> str:
        return "".join(chr(i - 3) if 3 <= i < 3 + 128 else "?" for i in ids if i > 2)


class FakeStages:
    """Deterministic numpy stages with the real interface and the real shapes.

    The decoders are genuine small causal attention stacks over the KV cache (RoPE-like
    position terms in the keys, per-layer K/V from the layer's input), so caching
    strategies can be checked against full recomputation exactly. `cost_s` maps a method
    to seconds (or a function of T) spent per call through `advance` (a fake clock).
    """

    def __init__(self, cfg: ModelConfig, seed: int = 0, cost_s: dict | None = None,
                 advance: Callable[[float], None] | None = None, end_bias: float = -4.0):
        self.cfg, self.cost_s, self.advance = cfg, dict(cost_s or {}), advance
        specs = stage_specs(cfg)
        rng = np.random.default_rng(seed)
        d, v = cfg.backbone.dim, cfg.backbone.vocab_size
        self.bb_shape = specs["backbone"].inputs[2].shape
        self.rs_shape = specs["reason"].inputs[2].shape
        w = lambda *s: (rng.standard_normal(s) / math.sqrt(s[-2] if len(s) > 1 else 1)).astype(np.float32)
        self.w_enc = w(10, TOKENS_PER_FRAME * d)
        self.bb = self._stack(w, self.bb_shape, d)
        self.rs = self._stack(w, self.rs_shape, d)
        self.w_wp = w(d, 2 * N_WAYPOINTS)
        self.w_end = w(d, 2)
        self.end_bias = np.array([0.0, end_bias], np.float32)
        self.embeddings = (rng.standard_normal((v, d)) * 0.5).astype(np.float32)
        self.tokenizer = FakeTokenizer(v)
        self.calls = {m: 0 for m in METHODS}

    @staticmethod
    def _stack(w, shape, d):
        n_layers, _, kvh, _, hd = shape
        return {"q": w(n_layers, kvh, d, hd), "k": w(n_layers, kvh, d, hd),
                "v": w(n_layers, kvh, d, hd), "o": w(n_layers, kvh, hd, d) * 0.5}

    def _spend(self, method: str, t: int = 1) -> None:
        self.calls[method] += 1
        c = self.cost_s.get(method)
        if c is not None and self.advance is not None:
            self.advance(c(t) if callable(c) else c)

    def encode(self, inputs):
        self._spend("encode")
        feats = np.array([inputs[k].mean() for k in ("front", "left", "right", "rear", "focus",
                                                     "lidar")]
                         + [float((inputs["lidar_cells"] >= 0).mean()), inputs["speed"].reshape(-1)[0],
                            float((inputs["instruction_ids"] * inputs["instruction_mask"]).sum() % 97) / 97,
                            float(inputs["instruction_mask"].sum()) / 64], np.float32)
        return np.tanh(feats @ self.w_enc).reshape(TOKENS_PER_FRAME, -1)

    def backbone(self, embeds, past_len, cache):
        self._spend("backbone", embeds.shape[0])
        return self._attend(self.bb, embeds, past_len, cache)

    def plan(self, hidden):
        self._spend("plan")
        wp = (hidden @ self.w_wp).reshape(N_WAYPOINTS, 2) * 3.0
        return wp, p_end_from_logits(hidden @ self.w_end + self.end_bias)

    def reason_step(self, embeds, past_len, cache):
        self._spend("reason_step", embeds.shape[0])
        hidden, k, v = self._attend(self.rs, embeds, past_len, cache)
        return hidden[-1] @ self.embeddings.T * 4.0, k, v

    @staticmethod
    def _attend(wts, x, past_len, cache):
        t = x.shape[0]
        n_layers, _, kvh, _, hd = cache.shape
        if past_len + t > cache.slots:
            raise StageError(f"fake decoder: {t} tokens at {past_len} overflow {cache.slots} slots")
        pos = (past_len + np.arange(t))[:, None] * (1.0 / 10.0 ** (np.arange(hd) / hd))
        new_k = np.zeros((n_layers, 1, kvh, t, hd), np.float32)
        new_v = np.zeros_like(new_k)
        causal = np.tril(np.ones((t, t), bool))
        h = np.asarray(x, np.float32)
        for layer in range(n_layers):
            q = np.einsum("td,hde->hte", h, wts["q"][layer])
            k = np.tanh(np.einsum("td,hde->hte", h, wts["k"][layer]) + np.sin(pos))
            v = np.tanh(np.einsum("td,hde->hte", h, wts["v"][layer]))
            new_k[layer, 0], new_v[layer, 0] = k, v
            keys = np.concatenate([cache.key[layer, 0, :, :past_len], k], axis=1)
            vals = np.concatenate([cache.value[layer, 0, :, :past_len], v], axis=1)
            s = q @ keys.transpose(0, 2, 1) / math.sqrt(hd)               # (KVH, T, P+T)
            s[:, :, past_len:] = np.where(causal, s[:, :, past_len:], -np.inf)
            a = np.exp(s - s.max(-1, keepdims=True))
            a /= a.sum(-1, keepdims=True)
            h = h + np.einsum("hte,hed->td", a @ vals, wts["o"][layer])
        h = h / np.sqrt((h * h).mean(-1, keepdims=True) + 1e-5)
        return h.astype(np.float32), new_k, new_v
