"""The OpenVINO stage backend: one stage graph compiled for OpenVINO's CPU plugin. No torch.

OpenVINO is an optional install (`pip install 'dsdrive-edge[openvino]'`, which `make
install` does); `available()` says whether this host has it. The ONNX decoder is chosen
here (the frontend named "onnx"), never by the file's content, and the weights are read
into memory at load (no memory map: a bundle file truncated under a running loop must not
reach it, as for onnxruntime, runtime.stages.open_session).

A decoder stage is called at one token count far more often than any other (the
backbone's 4-token frame step, the reasoning head's 1-token step). OpenVINO runs a graph
compiled for a static shape faster than the dynamic one (the smol backbone's frame step,
2 threads, the 2-core AVX2 host: 24.0 ms static, 28.0 ms dynamic, onnxruntime's 29.6 ms;
`python bench/backend_speed.py --workdir WD`), so such a stage gets a static model for
that count. Each compiled model keeps its own weights (they are not shared): the smol
backbone with a static and a dynamic model took ~660 MB resident against onnxruntime's
~235 MB. So the backbone gets the static model only (STATIC_ONLY): a call with fewer
tokens is padded to the static count (runtime.stages; causal attention keeps the real
rows exact) and the planner splits a longer prefill into calls of that count. The
reasoning head keeps both (its prefill would be one call per token).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

INSTALL = "pip install 'dsdrive-edge[openvino]'"
# Settings every compiled model gets; a profile's runtime.openvino table goes on top.
# Dynamic quantization off: on AVX-512 VNNI / AMX hosts the CPU plugin otherwise quantizes
# the activations of weight-compressed MatMuls to int8 by default, and the same int8
# backbone gave 3.4e-3 off onnxruntime there (1e-4 x scale on AVX2 hosts, where it is off):
# a bundle must compute alike on every host class its golden set is checked on.
BASE_CONFIG = {"PERFORMANCE_HINT": "LATENCY", "NUM_STREAMS": 1,
               "DYNAMIC_QUANTIZATION_GROUP_SIZE": 0}
STATIC_ONLY = ("backbone",)      # stages compiled for their step's token count alone


class OpenVinoError(RuntimeError):
    """OpenVINO cannot load or compile a stage (one line)."""


def available() -> bool:
    try:
        import openvino  # noqa: F401
    except Exception:            # ImportError, or a broken install's OSError / RuntimeError
        return False
    return True


def bf16_supported() -> bool:
    """Does this CPU plugin compute bf16 natively (AMX / AVX512-BF16)?"""
    import openvino as ov
    return "BF16" in ov.Core().get_property("CPU", "OPTIMIZATION_CAPABILITIES")


def first_line(e: BaseException) -> str:
    """An exception as one line (<= 300 characters): what a status line or error shows."""
    text = str(e).strip()
    return text.splitlines()[0][:300] if text else type(e).__name__


def read_onnx(path: Path):
    """The stage graph as an ov.Model, through the ONNX frontend, weights read (not mapped)."""
    from openvino.frontend import FrontEndManager
    try:
        fe = FrontEndManager().load_by_framework("onnx")
        return fe.convert(fe.load(str(path), False))
    except Exception as e:            # the frontend raises its own GeneralFailure types
        raise OpenVinoError(f"{path}: openvino cannot read it ({first_line(e)})") from None


class OvRunner:
    """One stage on OpenVINO's CPU plugin: run(feeds, t) -> {output name: array}.

    `static_t`: the token count to compile a static model for (None: fixed-shape stages
    and stages without one); `static_only`: no dynamic model beside it (every call must
    have static_t tokens). Outputs are views of OpenVINO's output tensors, valid until
    the next run of this runner.
    """

    def __init__(self, path: Path, input_names: list[str], output_names: list[str],
                 threads: int | None, config: dict | None = None, static_t: int | None = None,
                 static_only: bool = False):
        import openvino as ov
        self.output_names = list(output_names)
        cfg = dict(BASE_CONFIG, **(config or {}))
        if threads:
            cfg["INFERENCE_NUM_THREADS"] = int(threads)
        core = ov.Core()
        model = read_onnx(path)
        for side, want, ports in (("inputs", input_names, model.inputs),
                                  ("outputs", output_names, model.outputs)):
            have = sorted(p.get_any_name() for p in ports)
            if have != sorted(want):
                raise OpenVinoError(f"{path}: the graph's {side} {have} are not the "
                                    f"manifest's {sorted(want)}")
        self._requests = {}              # token count (None: any) -> InferRequest
        try:
            if static_t is not None:
                fixed = model.clone()
                dim = model.input("embeds").get_partial_shape()[2].get_length()
                fixed.reshape({"embeds": [1, static_t, dim]})
                self._requests[static_t] = core.compile_model(fixed, "CPU", cfg).create_infer_request()
                del fixed
            if static_t is None or not static_only:
                self._requests[None] = core.compile_model(model, "CPU", cfg).create_infer_request()
        except Exception as e:
            raise OpenVinoError(f"{path}: openvino cannot compile it ({first_line(e)})") from None
        del model

    def run(self, feeds: dict[str, np.ndarray], t: int = 0) -> dict[str, np.ndarray]:
        req = self._requests.get(t if t in self._requests else None)
        if req is None:
            raise OpenVinoError(f"compiled for {sorted(self._requests)} tokens only, not {t}")
        req.infer(feeds, share_inputs=True, share_outputs=True)
        return {n: req.get_tensor(n).data for n in self.output_names}
