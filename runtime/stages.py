"""The four stages behind one narrow interface, and its test doubles. No torch.

Interface (what the loop calls; OrtStages, FakeStages and FaultyStages implement it):
    encode(inputs)                      -> frame_tokens [4, D]
    backbone(embeds [T,D], past_len, cache) -> (hidden [T,D], new_key, new_value [L,1,KVH,T,hd])
    plan(hidden [D])                    -> (waypoints [5,2] m, p_end)
    reason_step(embeds [T,D], past_len, cache) -> (logits [V], new_key, new_value)
`cache` is a runtime.kvcache.KVCache; stages read it and never write it: the caller
commits new_key/new_value (runtime.loop owns the KV strategy). Returned arrays are views
of preallocated buffers, valid until the next call of the same method.
"""
from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from edge.heads import p_end_from_logits  # noqa: F401  (re-exported)
from edge.config import N_WAYPOINTS, TOKENS_PER_FRAME, ModelConfig
from edge.files import read_buffer, read_bytes
from quantize.spec import MAX_BACKBONE_T, STAGES, max_reason_t, stage_specs
from runtime.bundle import (NPZ_ERRORS, Bundle, BundleError, NpzReader, _first_line,
                            check_session_io, onnx_external_locations_in)

METHODS = ("encode", "backbone", "plan", "reason_step")      # interface, in tick order
METHOD_STAGE = dict(zip(METHODS, STAGES))                    # method -> bundle stage
PROVIDER_ALIASES = {"cpu": "CPUExecutionProvider", "cuda": "CUDAExecutionProvider",
                    "tensorrt": "TensorrtExecutionProvider", "trt": "TensorrtExecutionProvider",
                    "coreml": "CoreMLExecutionProvider", "openvino": "OpenVINOExecutionProvider"}
FIXED_SHAPE_STAGES = ("encoder", "plan_heads")   # memory patterns pay off only for fixed shapes


class StageError(RuntimeError):
    """A stage was called with inputs it cannot take, or produced unusable output."""


def choose_providers(wanted: list[str], available: list[str]) -> tuple[list[str], list[str]]:
    """(providers to use, in the profile's order, CPU always last; the unavailable ones)."""
    names = [PROVIDER_ALIASES.get(p.lower(), p) for p in wanted]
    chosen = [p for p in names if p in available and p != "CPUExecutionProvider"]
    missing = [p for p in names if p not in available]
    return chosen + ["CPUExecutionProvider"], missing


class _Bound:
    """One session with its IOBinding and output buffers sized for the largest T.

    Inputs are bound in place (bind_cpu_input does not copy a contiguous array of the
    right dtype); outputs are written into the preallocated buffers, viewed at the call's T.
    """

    def __init__(self, session, entry, max_t: int):
        self.session, self.entry, self.io = session, entry, session.io_binding()
        self.inputs = {t.name: t for t in entry.inputs}
        self.out = {}
        for t in entry.outputs:
            n = math.prod(max_t if isinstance(d, str) else d for d in t.shape)
            self.out[t.name] = (t, np.zeros(n, dtype=t.dtype))

    def run(self, feeds: dict[str, np.ndarray], t: int = 0) -> dict[str, np.ndarray]:
        for name, spec in self.inputs.items():
            arr = feeds[name]
            shape = tuple(t if isinstance(d, str) else d for d in spec.shape)
            if arr.dtype.name != spec.dtype or arr.shape != shape or not arr.flags.c_contiguous:
                raise StageError(f"{self.entry.name} input {name}: {arr.dtype.name} "
                                 f"{list(arr.shape)}, expected contiguous {spec.dtype} {list(shape)}")
            self.io.bind_cpu_input(name, arr)
        views = {}
        for name, (spec, buf) in self.out.items():
            shape = tuple(t if isinstance(d, str) else d for d in spec.shape)
            view = buf[:math.prod(shape)].reshape(shape)
            self.io.bind_output(name, "cpu", 0, buf.dtype, list(shape), view.ctypes.data)
            views[name] = view
        self.session.run_with_iobinding(self.io)
        return views


def read_stage(path: Path) -> tuple[bytes, dict[str, bytearray]]:
    """A stage's ONNX bytes and its external data {location: bytes}, read into memory we
    own (BundleError when they cannot be read)."""
    try:
        model = read_bytes(path)
        data = {loc: read_buffer(path.parent / loc)
                for loc in dict.fromkeys(onnx_external_locations_in(model))}
    except (OSError, ValueError) as e:
        raise BundleError(f"{path}: cannot read the stage into memory ({e})") from None
    return model, data


def open_session(ort, path: Path, so, **kw):
    """An InferenceSession whose weights onnxruntime holds in its own memory. Given a path,
    onnxruntime memory-maps external data and keeps some of it mapped for the session's
    life: a .data file truncated under the running loop was then a SIGBUS that killed the
    process with no control published. So the external data is read here and handed over
    from memory (onnxruntime copies what it needs while the session is created; our
    buffers go when this returns): a bundle file changed afterwards cannot touch the loop.
    Costs, while one session is created, about two more copies of that stage's external
    data (bench/owned_weights.py); the resident set after is the same. A model with its
    weights inline is parsed from its path (onnxruntime maps nothing then; from bytes it
    would keep the bytes for the session's life)."""
    model, data = read_stage(path)
    if not data:
        return ort.InferenceSession(str(path), sess_options=so, **kw)
    so.add_external_initializers_from_files_in_memory(
        list(data), list(data.values()), [len(b) for b in data.values()])
    return ort.InferenceSession(model, sess_options=so, **kw)


class OrtStages:
    """One onnxruntime InferenceSession per stage, configured from a device profile.

    Providers: the profile's, in its order, those this onnxruntime build lacks left out
    (listed in `unavailable` and `notes`). Threads: the profile's, capped at this host's
    cores (oversubscribing a small host only adds contention). Graph optimisation level
    ALL; memory patterns on for the fixed-shape stages only; the CPU arena on, so after a
    warm-up at the largest shapes steady-state ticks allocate nothing big.
    """

    def __init__(self, bundle: Bundle, profile, host_cores: int | None = None):
        import onnxruntime as ort
        self.bundle, self.cfg = bundle, bundle.config
        rt = profile.runtime
        self.providers, self.unavailable = choose_providers(list(rt.providers),
                                                            ort.get_available_providers())
        opts = {PROVIDER_ALIASES.get(k.lower(), k): dict(v)
                for k, v in (getattr(rt, "provider_options", None) or {}).items()}
        self.provider_options = [opts.get(p, {}) for p in self.providers]
        cores = host_cores or os.cpu_count() or 1
        self.intra_threads = max(1, min(int(rt.intra_op_threads), cores))
        self.inter_threads = max(1, min(int(rt.inter_op_threads), cores))
        self.notes = []
        if self.unavailable:
            self.notes.append(f"providers not available here: {', '.join(self.unavailable)}; "
                              f"using {', '.join(self.providers)}")
        if self.intra_threads < rt.intra_op_threads:
            self.notes.append(f"intra-op threads capped at this host's {cores} cores "
                              f"(profile asks {rt.intra_op_threads})")
        self.sessions = {}
        self._bound = {}
        max_t = {"encoder": 0, "backbone": MAX_BACKBONE_T, "plan_heads": 0,
                 "reason": max_reason_t(self.cfg)}
        for name, entry in bundle.stages.items():
            sess = self._session(ort, entry, fixed=name in FIXED_SHAPE_STAGES)
            check_session_io(entry, sess)
            self.sessions[name] = sess
            self._bound[name] = _Bound(sess, entry, max_t[name])
        d = self.cfg.backbone.dim
        self._embeds = {"backbone": np.zeros(MAX_BACKBONE_T * d, np.float32),
                        "reason": np.zeros(max_reason_t(self.cfg) * d, np.float32)}
        self._past_len = np.zeros(1, np.int64)
        self._hidden = np.zeros((1, d), np.float32)

    def _session(self, ort, entry, fixed: bool):
        so = ort.SessionOptions()
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        so.intra_op_num_threads = self.intra_threads
        so.inter_op_num_threads = self.inter_threads
        so.enable_mem_pattern = fixed
        so.enable_cpu_mem_arena = True
        so.log_severity_level = 3
        # The four stages run one after another on the same cores: a pool left spinning
        # after its run competes with the next stage's threads.
        so.add_session_config_entry("session.intra_op.allow_spinning", "0")
        try:
            return open_session(ort, entry.path, so, providers=self.providers,
                                provider_options=self.provider_options)
        except BundleError:
            raise
        except Exception as e:       # onnxruntime raises its own Fail / InvalidGraph types
            first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
            raise BundleError(f"{entry.path}: onnxruntime cannot load it ({first})") from None

    # --- the interface ------------------------------------------------------------------

    def encode(self, inputs: dict[str, np.ndarray]) -> np.ndarray:
        return self._bound["encoder"].run(inputs)["frame_tokens"][0]        # (4, D)

    def backbone(self, embeds: np.ndarray, past_len: int, cache):
        return self._decoder("backbone", embeds, past_len, cache, "hidden")

    def plan(self, hidden: np.ndarray) -> tuple[np.ndarray, float]:
        self._hidden[0] = hidden
        out = self._bound["plan_heads"].run({"hidden": self._hidden})
        return out["waypoints"][0], p_end_from_logits(out["end_logits"][0])

    def reason_step(self, embeds: np.ndarray, past_len: int, cache):
        return self._decoder("reason", embeds, past_len, cache, "logits")

    def _decoder(self, stage: str, embeds, past_len: int, cache, first: str):
        t = embeds.shape[0]
        limit = MAX_BACKBONE_T if stage == "backbone" else max_reason_t(self.cfg)
        if not 1 <= t <= limit or past_len + t > cache.slots:
            raise StageError(f"{stage}: {t} tokens at past_len {past_len} (T in 1..{limit}, "
                             f"{cache.slots} cache slots)")
        buf = self._embeds[stage][:t * embeds.shape[1]].reshape(1, t, embeds.shape[1])
        buf[0] = embeds
        self._past_len[0] = past_len
        out = self._bound[stage].run({"embeds": buf, "past_len": self._past_len,
                                      "past_key": cache.key, "past_value": cache.value}, t)
        return out[first][0], out["new_key"], out["new_value"]


# atol at most this x the golden output's scale (max(1, |out|max)): an atol of the scale
# itself accepts an all-zero output, twice it any sign. Quantized tiny int8 encoder: 0.45.
GOLDEN_TOLERANCE_SCALE = 1.0


def golden_check(bundle: Bundle, stages: OrtStages) -> dict[str, float]:
    """Run each stage on golden.npz inputs; max |err| per stage. BundleError past tolerance.

    Each golden array is read only after its .npy header matched the stage's I/O table
    (runtime.bundle.NpzReader), so a header claiming 10^11 floats allocates nothing. A
    tolerance above GOLDEN_TOLERANCE_SCALE x the output's scale would accept outputs of the
    wrong sign (a flipped weight moves them by up to twice the scale): refused.
    """
    errors = {}
    try:
        golden = NpzReader(bundle.golden_path)
    except NPZ_ERRORS as e:
        raise BundleError(f"{bundle.golden_path}: not a readable .npz ({_first_line(e)})") from None
    dynamic = {n: max((hi for _, hi in s.dynamic.values()), default=1)
               for n, s in stage_specs(bundle.config).items()}
    with golden:
        for name, entry in bundle.stages.items():
            try:
                feeds = {t.name: golden.read(f"{name}.in.{t.name}", t, dynamic[name])
                         for t in entry.inputs}
                want = [golden.read(f"{name}.out.{t.name}", t, dynamic[name])
                        for t in entry.outputs]
            except KeyError as e:
                raise BundleError(f"{bundle.golden_path}: no {e.args[0]}") from None
            except NPZ_ERRORS as e:     # pickled, cut, bad CRC, a header not the table's
                raise BundleError(f"{bundle.golden_path}: stage {name} arrays unreadable "
                                  f"({_first_line(e)})") from None
            tol = bundle.tolerance[name]
            scale = max([1.0] + [float(np.max(np.abs(w))) for w in want if w.size])
            if not tol <= GOLDEN_TOLERANCE_SCALE * scale:
                raise BundleError(f"golden check: stage {name} tolerance {tol:.3g} is over "
                                  f"{GOLDEN_TOLERANCE_SCALE:g} x its output scale {scale:.3g} "
                                  f"(it would accept an all-zero output, or one of the wrong sign)")
            try:
                got = stages.sessions[name].run([t.name for t in entry.outputs], feeds)
            except Exception as e:
                raise BundleError(f"golden check: stage {name} failed to run ({e})") from None
            worst, where = 0.0, entry.outputs[0].name
            for t, g, w in zip(entry.outputs, got, want):
                if g.shape != w.shape:
                    raise BundleError(f"golden check: stage {name} output {t.name} shape "
                                      f"{list(g.shape)}, golden {list(w.shape)}")
                err = float(np.max(np.abs(g.astype(np.float64) - w))) if g.size else 0.0
                if not np.isfinite(err) or err > worst:
                    worst, where = (math.inf if not np.isfinite(err) else err), t.name
            if worst > tol:
                raise BundleError(f"golden check failed: stage {name} ({where}) max |err| "
                                  f"{worst:.3g} > tolerance {tol:.3g}")
            errors[name] = worst
    return errors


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
        self.faults: list[Fault] = []
        self.fired = {m: 0 for m in METHODS}
        for f in faults:
            self.arm(f)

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
            first = out[0] if isinstance(out, tuple) else out
            first = np.array(first, dtype=np.float32)
            first.fill(np.nan)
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
                         + [inputs["num_points"][0] / 40000.0, inputs["speed"].reshape(-1)[0],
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
