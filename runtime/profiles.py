"""Device profiles: a target device's facts and the deployment knobs for it (no torch).

A profile is a TOML file. The shipped ones live in the `profiles` package
(`profiles/*.toml`, named by stem: `orin`, `cpu-2core`, ...); a user's own file is named
by path (anything ending in `.toml` or containing a path separator). It is parsed once,
at the edge of the program, into frozen dataclasses whose field types are the schema
(msgspec constraints, checked by edge.schema).

Validation is strict and every failure is one `ProfileError` line that names the file
and the `table.key`: malformed TOML (with the parser's line and column), a missing or
unknown table or key, a wrong type (ints are accepted for floats, bools never for
numbers), a non-finite or out-of-range value (every number has a lower and an upper
bound, e.g. tick_hz in [0.01, 1000]: 1e-300 Hz made the period overflow), and these
cross-field rules:

- `loop.planning_deadline_ms_p99` must not exceed the tick period (1000 / tick_hz). A
  plan that arrives after the next tick has started is already stale, and a single
  planning thread cannot run ticks back to back with a deadline above the period;
  equal to the period is allowed.
- `loop.memory_budget_mb` must fit in `device.memory_gb`.
- `runtime.intra_op_threads` must not exceed `device.cpu_cores` (oversubscription).
- `device.dla_int8_tops` must be below `device.int8_tops` (it is a share of it).
- `runtime.provider_options` may only name providers listed in `runtime.providers`. The
  options inside are the provider's own (strings, ints, floats, bools) and are passed to
  onnxruntime unchecked: the one place unknown keys are accepted.
- `runtime.backends` (optional, default ["onnxruntime"]): the stage backends the device
  runs (edge.targets.BACKENDS), most preferred first; `runtime.openvino` (optional): the
  OpenVINO CPU plugin's own settings for its stages (e.g. INFERENCE_PRECISION_HINT),
  passed on like provider_options.

Schema (version 1): see `profiles/orin.toml` for a commented example.
"""
from __future__ import annotations

import contextlib
import os
import platform
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from types import MappingProxyType
from typing import Annotated, Any, Literal, Mapping

from msgspec import Meta

from edge.schema import TEXT, SchemaError, convert
from edge.targets import BACKENDS, ONNXRUNTIME

SCHEMA_VERSION = 1
PRECISIONS = ("fp32", "fp16", "int8", "int4")   # keys of projection.compute_efficiency
PROFILES_PACKAGE = "profiles"


class ProfileError(ValueError):
    """A profile that cannot be used; the message is one line naming file and key."""


# SIMD classes, slowest first per architecture: what decides which kernels a host runs.
# x86: avx2 (AVX2 + FMA, no AVX-512), avx512 (AVX-512 with VNNI and BF16), amx (Intel AMX
# tiles: int8 and bf16 matrix units); arm: neon. A host with less than avx2 is "baseline".
ISA_CLASSES = ("baseline", "avx2", "avx512", "amx", "neon")
# Every number a profile gives is bounded on both sides, so no product or quotient the
# runtime forms from it overflows or rounds to nothing (1e-300 Hz made the period inf).
def _num(kind, **bounds):
    return Annotated[kind, Meta(**bounds)]


Text = Annotated[str, Meta(min_length=TEXT[0], max_length=TEXT[1], pattern=r"\S")]   # not blank
Settings = Mapping[str, Any]        # a backend's own settings: scalars, passed on unchecked


@dataclass(frozen=True)
class Device:
    """Published facts of the target device. Peaks are dense (no structured sparsity)."""
    name: Text
    memory_gb: _num(float, gt=0, le=1e5)          # total, shared by CPU and GPU on Jetson
    bandwidth_gbs: _num(float, gt=0, le=1e5)      # DRAM peak, GB/s (1e9 bytes/s)
    int8_tops: _num(float, gt=0, le=1e6)          # whole module, dense, 1e12 ops/s (DLA in)
    dla_int8_tops: _num(float, ge=0, le=1e6)      # the part of int8_tops on the DLAs (0: none)
    fp16_tflops: _num(float, gt=0, le=1e6)        # GPU tensor cores (or the CPU's fp16 SIMD)
    fp32_tflops: _num(float, gt=0, le=1e6)        # CUDA cores (or the CPU's fp32 SIMD)
    cpu_cores: _num(int, ge=1, le=4096)
    cpu_name: Text
    arch: Literal["aarch64", "x86_64"]            # platform.machine() of the device
    tegra: bool                                   # a Jetson (has /etc/nv_tegra_release)
    isa: Literal[ISA_CLASSES]                     # the device's SIMD class, from /proc/cpuinfo

    def peak_ops_per_s(self, precision: str) -> float:
        """Dense peak, ops/s, that onnxruntime's providers can reach at `precision`.

        int8 excludes the DLA share: the TensorRT EP uses the DLAs only when asked
        (trt_dla_enable), and then only for the layers they support. `precision` is one of
        fp32, fp16, int8 (int4 work runs at the peak the projection's int4_compute names).
        """
        peaks = {"fp32": self.fp32_tflops * 1e12, "fp16": self.fp16_tflops * 1e12,
                 "int8": (self.int8_tops - self.dla_int8_tops) * 1e12}
        try:
            return peaks[precision]
        except KeyError:
            raise ValueError(f"no peak for precision {precision!r}; known: {', '.join(peaks)}") from None


@dataclass(frozen=True)
class RuntimeSettings:
    providers: tuple[str, ...]                # onnxruntime EP names, most preferred first
    intra_op_threads: _num(int, ge=1, le=4096)
    inter_op_threads: _num(int, ge=1, le=4096)
    provider_options: Mapping[str, Settings] = field(default_factory=dict, hash=False)  # EP -> its options
    backends: tuple[str, ...] = (ONNXRUNTIME,)      # stage backends (edge.targets), preferred first
    openvino: Settings = field(default_factory=dict, hash=False)  # the CPU plugin's settings

    def __post_init__(self):
        p = self.providers
        bad = [x for x in p if not x.endswith("ExecutionProvider")]
        why = ("must list at least one provider" if not p else "lists a provider twice"
               if len(set(p)) != len(p) else bad and f"{bad[0]!r} is not an onnxruntime "
                                                     f"provider name (…ExecutionProvider)")
        if why:
            raise ValueError(f"providers {why}")
        b = self.backends
        if not b or len(set(b)) != len(b) or not set(b) <= set(BACKENDS):
            raise ValueError(f"backends must list, once each, some of {', '.join(BACKENDS)}, "
                             f"got {list(b)!s:.60}")
        for ep, opts in self.provider_options.items():
            if ep not in p:
                raise ValueError(f"provider_options.{ep} names a provider not in "
                                 f"runtime.providers")
            _scalars(opts, f"provider_options.{ep}")
        _scalars(self.openvino, "openvino")
        _read_only(self, "provider_options", {k: MappingProxyType(dict(v))
                                              for k, v in self.provider_options.items()})
        _read_only(self, "openvino", self.openvino)


@dataclass(frozen=True)
class LoopSettings:
    tick_hz: _num(float, ge=0.01, le=1000)               # a 100 s to a 1 ms period
    planning_deadline_ms_p99: _num(float, gt=0, le=1e5)  # p99 of the planning tick, ms
    memory_budget_mb: _num(float, gt=0, le=1e8)          # resident set limit, MB (2**20 bytes)
    reasoning_every_ticks: _num(int, ge=1, le=1_000_000)  # start an answer every N ticks
    reasoning_answer_s: _num(float, gt=0, le=3600)       # a full answer must complete within
    safety_margin: _num(float, ge=0, lt=1)   # the scheduler inflates step costs by (1 + this)

    @property
    def tick_period_ms(self) -> float:
        return 1000.0 / self.tick_hz


@dataclass(frozen=True)
class Projection:
    """How host-counted work is projected to the device (see runtime.verdict.project)."""
    compute_efficiency: Mapping[str, float] = field(hash=False)  # precision -> fraction of peak
    bandwidth_efficiency: _num(float, gt=0, le=1)  # fraction of bandwidth_gbs reached
    int4_compute: Literal["fp32", "fp16", "int8"]  # the peak int4 (weight-only) work runs at
    node_overhead_us: _num(float, ge=0, le=1e6)    # fixed cost per ONNX node that does work

    def __post_init__(self):
        e = self.compute_efficiency
        missing, unknown = [p for p in PRECISIONS if p not in e], [k for k in e if k not in PRECISIONS]
        if missing or unknown:
            raise ValueError(f"compute_efficiency needs exactly the keys {', '.join(PRECISIONS)}"
                             + (f"; missing {', '.join(missing)}" if missing else "")
                             + (f"; unknown {', '.join(unknown)}" if unknown else ""))
        for p in PRECISIONS:
            if not 0 < e[p] <= 1:
                raise ValueError(f"compute_efficiency.{p} must be in (0, 1], got {e[p]!r}")
        _read_only(self, "compute_efficiency", {p: float(e[p]) for p in PRECISIONS})


def _scalars(table: Mapping, key: str) -> None:
    for k, x in table.items():
        if not isinstance(x, (str, int, float, bool)):
            raise ValueError(f"{key}.{k} must be a string, number or bool, got "
                             f"{type(x).__name__}")


def _read_only(obj, name: str, value: dict) -> None:
    object.__setattr__(obj, name, MappingProxyType(dict(value)))   # frozen: set once, here


@dataclass(frozen=True)
class _Document:
    """A profile file as written (the TOML's tables)."""
    version: int
    device: Device
    runtime: RuntimeSettings
    loop: LoopSettings
    projection: Projection


@dataclass(frozen=True)
class Profile:
    name: str                 # the file's stem
    path: str                 # where it was read from
    version: int
    device: Device
    runtime: RuntimeSettings
    loop: LoopSettings
    projection: Projection

    @property
    def tick_period_ms(self) -> float:
        return self.loop.tick_period_ms

    def to_dict(self) -> dict:
        """Plain JSON-able dict (for reports)."""
        return _plain(self)


def _plain(x):
    """Dataclasses, mappings and tuples -> dicts and lists (asdict cannot copy a mappingproxy)."""
    if hasattr(x, "__dataclass_fields__"):
        return {f: _plain(getattr(x, f)) for f in x.__dataclass_fields__}
    if isinstance(x, Mapping):
        return {k: _plain(v) for k, v in x.items()}
    if isinstance(x, tuple):
        return [_plain(v) for v in x]
    return x


# ---- reading: the declared types checked by edge.schema (msgspec), one line each ----

def parse_profile(data: dict, name: str, where: str, path: str | None = None) -> Profile:
    """Validate a parsed TOML document and build the Profile.

    `where` names the document in errors; `path` (default: `where`) is recorded in it.
    """
    if "version" not in data:
        raise ProfileError(f"{where}: missing version (this runtime reads version = {SCHEMA_VERSION})")
    version = data["version"]
    if isinstance(version, bool) or version != SCHEMA_VERSION:
        raise ProfileError(f"{where}: version must be {SCHEMA_VERSION}, got {version!r}")
    unknown = [k for k in data if k != "version" and k not in _TABLES]
    missing = [k for k in _TABLES if k not in data]
    if unknown or missing:
        raise ProfileError(f"{where}: unknown table or key {unknown[0]!r} (known: version, "
                           f"{', '.join(_TABLES)})" if unknown else
                           f"{where}: missing table [{missing[0]}]")
    try:
        doc = convert(data, _Document)
    except SchemaError as e:
        raise ProfileError(f"{where}: {e}") from None
    dev, rt, lp = doc.device, doc.runtime, doc.loop
    period_ms, problem = 1000.0 / lp.tick_hz, None
    if lp.planning_deadline_ms_p99 > period_ms:
        problem = (f"loop.planning_deadline_ms_p99 {lp.planning_deadline_ms_p99:g} exceeds the "
                   f"tick period {period_ms:g} ms (1000 / tick_hz)")
    elif lp.memory_budget_mb > dev.memory_gb * 1024:
        problem = (f"loop.memory_budget_mb {lp.memory_budget_mb:g} exceeds device.memory_gb "
                   f"{dev.memory_gb:g} GB")
    elif rt.intra_op_threads > dev.cpu_cores:
        problem = (f"runtime.intra_op_threads {rt.intra_op_threads} exceeds device.cpu_cores "
                   f"{dev.cpu_cores}")
    elif dev.dla_int8_tops >= dev.int8_tops:
        problem = "device.dla_int8_tops must be below device.int8_tops (it is the DLA share of it)"
    if problem:
        raise ProfileError(f"{where}: {problem}")
    return Profile(name=name, path=path or where, version=version, device=dev, runtime=rt,
                   loop=lp, projection=doc.projection)


_TABLES = {"device": Device, "runtime": RuntimeSettings, "loop": LoopSettings,
           "projection": Projection}


def list_profiles() -> list[str]:
    """Names of the profiles shipped in the `profiles` package, sorted."""
    root = resources.files(PROFILES_PACKAGE)
    return sorted(p.name[:-len(".toml")] for p in root.iterdir() if p.name.endswith(".toml"))


MAX_PROFILE_BYTES = 1 << 16        # a profile is ~3 KB
MAX_TOML_DEPTH = 8                 # tables in tables: a profile has 3 levels


def load_profile(name_or_path: str) -> Profile:
    """Load and validate a profile: a shipped name (`orin`) or a path to a .toml file.

    Raises ProfileError with one line: unknown name (listing the known ones), unreadable
    file, malformed TOML, or any schema violation (see the module docstring).
    """
    if name_or_path.endswith(".toml") or "/" in name_or_path or os.sep in name_or_path:
        path = Path(name_or_path)
        where, name = str(path), path.stem
        from edge.files import FileRefused, read_bytes
        try:
            text = read_bytes(path, MAX_PROFILE_BYTES)   # a regular file, at once (no FIFO wait)
        except FileNotFoundError:
            raise ProfileError(f"{where}: no such profile file") from None
        except FileRefused as e:
            raise ProfileError(f"{where}: cannot read profile: {e}") from None
        except OSError as e:
            raise ProfileError(f"{where}: cannot read profile: {e.strerror or e}") from None
    else:
        res = resources.files(PROFILES_PACKAGE) / f"{name_or_path}.toml"
        if not res.is_file():
            raise ProfileError(f"unknown profile {name_or_path!r}; known: "
                               f"{', '.join(list_profiles())} (or give a path to a .toml file)")
        where, name = f"profiles/{name_or_path}.toml", name_or_path
        text, path = res.read_bytes(), res
    from edge.files import max_nesting
    if max_nesting(text.decode("utf-8", "replace"), "\"'", "#") > MAX_TOML_DEPTH:
        raise ProfileError(f"{where}: nested deeper than {MAX_TOML_DEPTH} levels")
    try:
        data = tomllib.loads(text.decode("utf-8"))
    except UnicodeDecodeError:
        raise ProfileError(f"{where}: not UTF-8 text") from None
    except tomllib.TOMLDecodeError as e:
        raise ProfileError(f"{where}: malformed TOML: {e}") from None
    return parse_profile(data, name, where, path=str(path))


# ---- is this host the profile's device? -----------------------------------------------

@dataclass(frozen=True)
class HostFingerprint:
    machine: str       # platform.machine()
    cpu_count: int     # CPUs present (online or not: nvpmodel takes Jetson cores offline)
    tegra: bool        # /etc/nv_tegra_release exists
    memory_gb: float   # MemTotal, GiB
    isa: str = "baseline"   # ISA_CLASSES, from the CPU flags (isa_class)


def isa_class(flags: set[str], machine: str) -> str:
    """The SIMD class of a CPU from its /proc/cpuinfo flags (ISA_CLASSES)."""
    if machine not in ("x86_64", "AMD64"):
        return "neon"
    if {"amx_tile", "amx_int8"} <= flags:
        return "amx"
    if {"avx512f", "avx512_vnni"} <= flags:
        return "avx512"
    return "avx2" if {"avx2", "fma"} <= flags else "baseline"


def cpu_flags() -> set[str]:
    """This host's CPU flags (the first 'flags' line of /proc/cpuinfo; empty elsewhere)."""
    with contextlib.suppress(OSError):
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as f:
            for line in f:
                if line.startswith(("flags", "Features")):
                    return set(line.split(":", 1)[1].split())
    return set()


def _cpus_present() -> int:
    """Count CPUs in /sys/devices/system/cpu/present ("0-11", "0,2-3"); os.cpu_count() else."""
    try:
        spec = Path("/sys/devices/system/cpu/present").read_text().strip()
        n = 0
        for part in spec.split(","):
            lo, _, hi = part.partition("-")
            n += int(hi or lo) - int(lo) + 1
        return n
    except (OSError, ValueError):
        return os.cpu_count() or 1


def host_fingerprint() -> HostFingerprint:
    import psutil
    return HostFingerprint(machine=platform.machine(), cpu_count=_cpus_present(),
                           tegra=Path("/etc/nv_tegra_release").exists(),
                           memory_gb=psutil.virtual_memory().total / 2**30,
                           isa=isa_class(cpu_flags(), platform.machine()))


def host_matches(profile: Profile, host: HostFingerprint | None = None) -> bool:
    """Is this host the profile's device, so that times measured here are verified?

    Compares the machine architecture, the Jetson marker, the CPU count and, for a
    non-Jetson profile, the SIMD class (device.isa: an AVX2-only host is not an AMX one,
    whatever its core count). For Jetson profiles the memory must also be within 25% of
    device.memory_gb (MemTotal is below the module's size by the carve-outs), which tells
    AGX Orin 64GB, Orin NX 16GB and Orin Nano 8GB apart; Orin NX 8GB and Orin Nano 8GB
    (both 6 cores, 8 GB) cannot be told apart this way. For a non-Jetson profile the
    memory is not compared: it describes a host class, not one machine.
    """
    h = host or host_fingerprint()
    d = profile.device
    if h.machine != d.arch or h.tegra != d.tegra or h.cpu_count != d.cpu_cores:
        return False
    if not d.tegra and h.isa != d.isa:
        return False                      # another SIMD class: another device's speed
    return not d.tegra or abs(h.memory_gb - d.memory_gb) <= 0.25 * d.memory_gb


# ---- --profile auto -------------------------------------------------------------------

AUTO = "auto"
FALLBACK_BY_ARCH = {"x86_64": "cpu-2core", "aarch64": "orin"}   # nearest shipped device class


def auto_profile(host: HostFingerprint | None = None) -> tuple[Profile, str]:
    """The shipped profile whose device this host is, and one line saying why.

    The first shipped profile (by name) that `host_matches` wins. When none does, the
    nearest of this architecture (FALLBACK_BY_ARCH) is used and the line says so; an
    architecture with no shipped profile is a ProfileError.
    """
    h = host or host_fingerprint()
    seen = (f"{h.machine}, {h.cpu_count} CPUs, {h.isa}, {h.memory_gb:.0f} GiB"
            + (", Jetson" if h.tegra else ""))
    for name in list_profiles():
        p = load_profile(name)
        if host_matches(p, h):
            return p, (f"profile auto: {name} ({p.device.name}): this host ({seen}) matches its "
                       f"architecture, CPU count and "
                       f"{'memory' if p.device.tegra else 'SIMD class'}")
    name = FALLBACK_BY_ARCH.get(h.machine)
    if name is None:
        raise ProfileError(f"profile auto: no shipped profile for this host ({seen}); name one "
                           f"of {', '.join(list_profiles())} or a .toml path")
    return load_profile(name), (f"profile auto: {name}: no shipped profile describes this host "
                                f"({seen}); {name} is the nearest for {h.machine}, and its "
                                f"times are this host's")
