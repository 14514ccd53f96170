"""Deployment targets and stage backends: which runtime a bundle's stages are built for.

A target is a class of device with the runtimes that serve it, fastest first:
- x86-cpu: x86-64 CPUs. OpenVINO's CPU plugin where it measures faster for a stage,
  onnxruntime's CPU provider elsewhere (`quantize --target x86-cpu` measures, per stage).
- orin: Jetson Orin. onnxruntime with the TensorRT / CUDA providers.
Every stage graph is ONNX, and an OpenVINO stage's graph uses standard operators only,
so onnxruntime can run any stage (slower where OpenVINO was chosen): the runtime's
fallback when OpenVINO is not installed.
"""
from __future__ import annotations

import platform

ONNXRUNTIME, OPENVINO = "onnxruntime", "openvino"
BACKENDS = (ONNXRUNTIME, OPENVINO)
TARGETS: dict[str, tuple[str, ...]] = {"x86-cpu": (OPENVINO, ONNXRUNTIME),
                                       "orin": (ONNXRUNTIME,)}
X86 = ("x86_64", "AMD64", "x86-64")


def host_target(machine: str | None = None) -> str:
    """The target that suits this host: x86-cpu on x86-64, orin elsewhere (aarch64)."""
    return "x86-cpu" if (machine or platform.machine()) in X86 else "orin"


def profile_target(arch: str, tegra: bool) -> str:
    """The target a device profile's device belongs to."""
    return "orin" if tegra or arch not in X86 else "x86-cpu"


def build_command(target: str) -> str:
    return f"dsdrive-edge quantize --target {target}"
