"""The four stages behind one narrow interface, each on its backend (onnxruntime, or
OpenVINO through runtime.ov_backend). No torch.

Interface (runtime.backend.StageBackend, whose implementations that module lists; _Bound
and _OvBound are runtime.backend.StageRunners, one per stage):
    encode(inputs)                      -> frame_tokens [4, D]
    backbone(embeds [T,D], past_len, cache) -> (hidden [T,D], new_key, new_value [L,1,KVH,T,hd])
    plan(hidden [D])                    -> (waypoints [5,2] m, p_end)
    reason_step(embeds [T,D], past_len, cache) -> (logits [V], new_key, new_value)
`cache` is a runtime.kvcache.KVCache; stages read it and never write it: the caller
commits new_key/new_value (runtime.driver owns the KV strategy). Returned arrays are views
of preallocated buffers, valid until the next call of the same method.
"""
from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from edge.heads import p_end_from_logits
from edge.files import read_buffer, read_bytes
from edge.contract import MAX_BACKBONE_T, STAGES, TOKENS_PER_FRAME, max_reason_t, stage_specs
from edge.targets import ONNXRUNTIME, OPENVINO, build_command, profile_target
from runtime import ov_backend
from runtime.bundle import (NPZ_ERRORS, Bundle, BundleError, NpzReader, StageEntry, _first_line,
                            check_session_io, onnx_external_locations_in)

METHODS = ("encode", "backbone", "plan", "reason_step")      # interface, in tick order
PROVIDER_ALIASES = {"cpu": "CPUExecutionProvider", "cuda": "CUDAExecutionProvider",
                    "tensorrt": "TensorrtExecutionProvider", "trt": "TensorrtExecutionProvider",
                    "coreml": "CoreMLExecutionProvider", "openvino": "OpenVINOExecutionProvider"}
FIXED_SHAPE_STAGES = ("encoder", "plan_heads")   # memory patterns pay off only for fixed shapes
# The token count a decoder stage is called with on nearly every call (the frame step,
# the reasoning step): OpenVINO compiles a static model for it (runtime.ov_backend).
STEP_T = {"backbone": TOKENS_PER_FRAME, "reason": 1}


class StageError(RuntimeError):
    """A stage was called with inputs it cannot take, or produced unusable output."""


def choose_providers(wanted: list[str], available: list[str]) -> tuple[list[str], list[str]]:
    """(providers to use, in the profile's order, CPU always last; the unavailable ones)."""
    names = [PROVIDER_ALIASES.get(p.lower(), p) for p in wanted]
    chosen = [p for p in names if p in available and p != "CPUExecutionProvider"]
    missing = [p for p in names if p not in available]
    return chosen + ["CPUExecutionProvider"], missing


def check_feeds(entry, feeds: dict[str, np.ndarray], t: int) -> None:
    """StageError unless every input is a contiguous array of the table's dtype and shape
    (the dynamic dimension at t)."""
    for spec in entry.inputs:
        arr = feeds[spec.name]
        shape = tuple(t if isinstance(d, str) else d for d in spec.shape)
        if arr.dtype.name != spec.dtype or arr.shape != shape or not arr.flags.c_contiguous:
            raise StageError(f"{entry.name} input {spec.name}: {arr.dtype.name} "
                             f"{list(arr.shape)}, expected contiguous {spec.dtype} {list(shape)}")


class _OvBound:
    """One stage on OpenVINO (runtime.ov_backend), called as _Bound is.

    pad_t: the runner has a static model for pad_t tokens only; a call with fewer tokens
    runs padded with zero rows after its own (causal attention: a row never sees a later
    one, so the real rows come out as they would alone) and gets its outputs' first t
    rows. More than pad_t tokens is the caller's to split (BundleStages.max_call_tokens)."""

    def __init__(self, runner, entry, pad_t: int | None = None):
        self.runner, self.entry, self.pad_t = runner, entry, pad_t
        if pad_t:
            emb = next(x for x in entry.inputs if x.name == "embeds")
            self._padded = np.zeros((1, pad_t, emb.shape[2]), np.float32)
            # output -> its token axis (the dimension the table names T)
            self._t_axis = {o.name: o.shape.index("T") for o in entry.outputs if "T" in o.shape}

    def run(self, feeds: dict[str, np.ndarray], t: int = 0) -> dict[str, np.ndarray]:
        check_feeds(self.entry, feeds, t)
        if not self.pad_t or t == self.pad_t:
            return self.runner.run(feeds, t)
        if t > self.pad_t:
            raise StageError(f"{self.entry.name}: {t} tokens in one call; this backend takes "
                             f"at most {self.pad_t}")
        self._padded[0, :t] = feeds["embeds"][0]
        self._padded[0, t:] = 0.0
        out = self.runner.run(dict(feeds, embeds=self._padded), self.pad_t)
        return {n: (v[(slice(None),) * self._t_axis[n] + (slice(0, t),)]
                    if n in self._t_axis else v) for n, v in out.items()}


def open_ov_stage(path: Path, entry, threads: int | None, config: dict) -> _OvBound:
    """A stage on OpenVINO as the runtime runs it (entry: a StageEntry or StageSpec): a
    static model for its step's token count (STEP_T), alone and padded for the
    STATIC_ONLY stages, beside the dynamic one for the rest. Raises OpenVinoError."""
    alone = entry.name in ov_backend.STATIC_ONLY
    runner = ov_backend.OvRunner(path, [t.name for t in entry.inputs],
                                 [t.name for t in entry.outputs], threads, config,
                                 STEP_T.get(entry.name), alone)
    return _OvBound(runner, entry, STEP_T[entry.name] if alone else None)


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
        check_feeds(self.entry, feeds, t)
        for name in self.inputs:
            self.io.bind_cpu_input(name, feeds[name])
        views = {}
        for name, (spec, buf) in self.out.items():
            shape = tuple(t if isinstance(d, str) else d for d in spec.shape)
            view = buf[:math.prod(shape)].reshape(shape)
            self.io.bind_output(name, "cpu", 0, buf.dtype, list(shape), view.ctypes.data)
            views[name] = view
        self.session.run_with_iobinding(self.io)
        return views


def _weight_bytes(entry) -> int:
    """A stage's file bytes, 0 where they cannot be sized (opening it will say why)."""
    try:
        return entry.weight_bytes
    except OSError:
        return 0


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


def session_options(ort, intra_threads: int | None = None, inter_threads: int = 1,
                    fixed_shapes: bool = True):
    """The one SessionOptions recipe: every session we open (the loop's stages, the
    quantizer's parity and timing runs, the report, training features) gets it; memory
    patterns pay off only for fixed shapes, threads None are onnxruntime's default."""
    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    if intra_threads:
        so.intra_op_num_threads = intra_threads
    so.inter_op_num_threads = inter_threads
    so.enable_mem_pattern = fixed_shapes
    so.enable_cpu_mem_arena = True
    # Fatal only: onnxruntime's own error lines (an allocation failing while a session is
    # created, say) reach stderr in colour beside our one-line reason; every error it has
    # also comes back as an exception, which we report.
    so.log_severity_level = 4
    ort.set_default_logger_severity(4)
    # The four stages run one after another on the same cores: a pool left spinning
    # after its run competes with the next stage's threads.
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return so


def cpu_session(path: Path, intra_threads: int | None = None, fixed_shapes: bool = True):
    """A CPU-provider session on one stage file, weights in onnxruntime's own memory
    (open_session), options from session_options: for offline runs (parity, timing,
    features) outside a bundle."""
    import onnxruntime as ort
    so = session_options(ort, intra_threads, 1, fixed_shapes)
    return open_session(ort, Path(path), so, providers=["CPUExecutionProvider"])


def stage_backends(bundle: Bundle, profile, on_device: bool, openvino_installed: bool
                   ) -> tuple[dict[str, str], list[str]]:
    """({stage: the backend it runs on here}, notes). BundleError, on the profile's own
    device, for a bundle built for another target or a stage whose backend the profile
    does not run; elsewhere (a try-out or a projection on a host that is not the device)
    such stages run on onnxruntime, said in a note."""
    want = profile_target(profile.device.arch, profile.device.tegra)
    allowed = profile.runtime.backends
    fix = f"`{build_command(want)} --out DIR`"
    if on_device and bundle.target is not None and bundle.target != want:
        raise BundleError(f"{bundle.root}: built for target {bundle.target}; this "
                          f"{profile.device.name} runs target {want} (build it: {fix})")
    chosen, moved, missing = {}, [], []
    for name, entry in bundle.stages.items():
        b = entry.backend
        if b not in allowed and on_device:
            raise BundleError(f"{bundle.root}: stage {name} is built for {b}, which profile "
                              f"{profile.name} does not run (build it: {fix})")
        if b == OPENVINO and OPENVINO not in allowed:
            moved.append(name)
            b = ONNXRUNTIME
        elif b == OPENVINO and not openvino_installed:
            missing.append(name)
            b = ONNXRUNTIME
        chosen[name] = b
    notes = []
    if moved:
        notes.append(f"stages {', '.join(moved)} are built for OpenVINO (target "
                     f"{bundle.target}); profile {profile.name} runs onnxruntime, so they do "
                     f"here, slower (on the device itself this bundle is refused: {fix})")
    if missing:
        notes.append(f"OpenVINO is not installed: stages {', '.join(missing)} run on "
                     f"onnxruntime, slower (install it: {ov_backend.INSTALL})")
    return chosen, notes


class BundleStages:
    """The four stages, each on the backend its graph is built for, configured from a
    device profile.

    Backends (edge.targets): each stage runs on the one its manifest names, or on
    onnxruntime (every stage graph is ONNX) with a line in `notes`, or the bundle is
    refused on the profile's own device: stage_backends.

    onnxruntime: the profile's providers, in its order, those this build lacks left out
    (listed in `unavailable` and `notes`), options from session_options (the CPU arena on,
    so after a warm-up at the largest shapes steady-state ticks allocate nothing big).
    OpenVINO: runtime.ov_backend, with the profile's runtime.openvino settings. Threads:
    the profile's, capped at this host's cores (oversubscribing only adds contention).
    """

    def __init__(self, bundle: Bundle, profile, host_cores: int | None = None,
                 on_device: bool | None = None):
        import onnxruntime as ort
        from runtime.profiles import host_matches
        self.bundle, self.cfg = bundle, bundle.config
        rt = profile.runtime
        self.providers, self.unavailable = choose_providers(list(rt.providers),
                                                            ort.get_available_providers())
        opts = {PROVIDER_ALIASES.get(k.lower(), k): dict(v)
                for k, v in rt.provider_options.items()}
        self.provider_options = [opts.get(p, {}) for p in self.providers]
        self.openvino_config = dict(rt.openvino)
        cores = host_cores or os.cpu_count() or 1
        self.intra_threads = min(rt.intra_op_threads, cores)       # validated >= 1 by the profile
        self.inter_threads = min(rt.inter_op_threads, cores)
        self.notes = []
        if self.unavailable:
            self.notes.append(f"providers not available here: {', '.join(self.unavailable)}; "
                              f"using {', '.join(self.providers)}")
        if self.intra_threads < rt.intra_op_threads:
            self.notes.append(f"intra-op threads capped at this host's {cores} cores "
                              f"(profile asks {rt.intra_op_threads})")
        on_device = host_matches(profile) if on_device is None else on_device
        self.backends, notes = stage_backends(bundle, profile, on_device, ov_backend.available())
        self.notes += notes
        self._open(ort, bundle.stages)

    @classmethod
    def from_files(cls, cfg, paths: dict[str, Path], threads: int | None = None,
                   backends: dict[str, str] | None = None,
                   settings: dict[str, dict] | None = None) -> "BundleStages":
        """The four stages from stage files outside a bundle (the quantizer's candidates,
        which the accuracy report drives): onnxruntime's CPU provider or OpenVINO as
        `backends` says (default: onnxruntime), with each stage's recorded `settings`
        (the manifest's quantization: OpenVINO's inference precision), `threads` intra-op
        threads (None: the runtime's default), each session checked against
        edge.contract's table."""
        import onnxruntime as ort
        self = cls.__new__(cls)
        self.bundle, self.cfg = None, cfg
        self.providers, self.unavailable = ["CPUExecutionProvider"], []
        self.provider_options, self.notes, self.openvino_config = [{}], [], {}
        self.intra_threads, self.inter_threads = threads, 1
        self.backends = {n: (backends or {}).get(n, ONNXRUNTIME) for n in STAGES}
        specs = stage_specs(cfg)
        self._open(ort, {n: StageEntry(n, Path(paths[n]), "", dict((settings or {}).get(n, {})),
                                       specs[n].inputs, specs[n].outputs, (), self.backends[n])
                         for n in STAGES})
        return self

    def _open(self, ort, entries) -> None:
        """A session (onnxruntime, its I/O checked) or a compiled model (OpenVINO), and
        its bound buffers, for each stage entry."""
        self.sessions, self._bound = {}, {}
        self.openvino_precision: dict[str, str] = {}    # OpenVINO stage -> compute precision
        max_t = {"encoder": 0, "backbone": MAX_BACKBONE_T, "plan_heads": 0,
                 "reason": max_reason_t(self.cfg)}
        # Largest first: opening a stage holds about two more copies of its weights for a
        # moment (open_session), best paid while little else is resident. llama-1b int4's
        # 728 MB backbone opened second had the run peak at 3280 MB, 700 over its steady set.
        for name in sorted(entries, key=lambda n: _weight_bytes(entries[n]), reverse=True):
            entry = entries[name]
            if self.backends[name] == OPENVINO:
                self._bound[name] = self._ov_stage(entry)
                continue
            sess = self._session(ort, entry, fixed=name in FIXED_SHAPE_STAGES)
            check_session_io(entry, sess)
            self.sessions[name] = sess
            self._bound[name] = _Bound(sess, entry, max_t[name])
        self._bound = {n: self._bound[n] for n in entries}                 # STAGES order
        self.sessions = {n: self.sessions[n] for n in entries if n in self.sessions}
        d = self.cfg.backbone.dim
        self._embeds = {"backbone": np.zeros(MAX_BACKBONE_T * d, np.float32),
                        "reason": np.zeros(max_reason_t(self.cfg) * d, np.float32)}
        self._past_len = np.zeros(1, np.int64)
        self._hidden = np.zeros((1, d), np.float32)

    def _ov_stage(self, entry) -> _OvBound:
        # The precision the stage was built and measured at (never the plugin's default,
        # which is bf16 on AMX hosts), then the profile's settings.
        config = {"INFERENCE_PRECISION_HINT": entry.quantization.get("inference_precision", "f32"),
                  **self.openvino_config}
        self.openvino_precision[entry.name] = str(config["INFERENCE_PRECISION_HINT"])
        try:
            return open_ov_stage(entry.path, entry, self.intra_threads, config)
        except ov_backend.OpenVinoError as e:
            raise BundleError(str(e)) from None

    def _session(self, ort, entry, fixed: bool):
        so = session_options(ort, self.intra_threads, self.inter_threads, fixed)
        try:
            return open_session(ort, entry.path, so, providers=self.providers,
                                provider_options=self.provider_options)
        except BundleError:
            raise
        except Exception as e:       # onnxruntime raises its own Fail / InvalidGraph types
            raise BundleError(f"{entry.path}: onnxruntime cannot load it "
                              f"({_first_line(e)})") from None

    def run_outputs(self, name: str, feeds: dict[str, np.ndarray]) -> list[np.ndarray]:
        """One stage on arbitrary inputs (the golden check): its outputs, in table order,
        as arrays of their own."""
        bound = self._bound[name]
        if name in self.sessions:
            return self.sessions[name].run([t.name for t in bound.entry.outputs], feeds)
        t = feeds["embeds"].shape[1] if "embeds" in feeds else 0
        out = bound.run(feeds, t)
        return [np.array(out[t.name]) for t in bound.entry.outputs]

    def max_call_tokens(self, stage: str) -> int:
        """The most tokens one call of a decoder stage may take here: the table's bound,
        or the static count of an OpenVINO stage compiled for it alone (_OvBound)."""
        bound = self._bound[stage]
        if isinstance(bound, _OvBound) and bound.pad_t:
            return bound.pad_t
        return MAX_BACKBONE_T if stage == "backbone" else max_reason_t(self.cfg)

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
        limit = self.max_call_tokens(stage)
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


def golden_check(bundle: Bundle, stages: BundleStages) -> dict[str, float]:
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
                got = stages.run_outputs(name, feeds)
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
