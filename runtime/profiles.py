"""Device profiles: a target device's facts and the deployment knobs for it (no torch).

A profile is a TOML file. The shipped ones live in the `profiles` package
(`profiles/*.toml`, named by stem: `orin`, `cpu-2core`, ...); a user's own file is named
by path (anything ending in `.toml` or containing a path separator). It is parsed once,
at the edge of the program, into frozen dataclasses.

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

import math
import os
import platform
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from types import MappingProxyType
from typing import Any, Callable, Mapping

from edge.targets import BACKENDS, ONNXRUNTIME

SCHEMA_VERSION = 1
PRECISIONS = ("fp32", "fp16", "int8", "int4")   # keys of projection.compute_efficiency
PROFILES_PACKAGE = "profiles"


class ProfileError(ValueError):
    """A profile that cannot be used; the message is one line naming file and key."""


@dataclass(frozen=True)
class Device:
    """Published facts of the target device. Peaks are dense (no structured sparsity)."""
    name: str
    memory_gb: float          # total, shared by CPU and GPU on Jetson
    bandwidth_gbs: float      # DRAM peak, GB/s (1e9 bytes/s)
    int8_tops: float          # whole module, dense, 1e12 ops/s (DLA included)
    dla_int8_tops: float      # the part of int8_tops on the DLAs (0 when none)
    fp16_tflops: float        # GPU tensor cores (or the CPU's fp16 SIMD), dense
    fp32_tflops: float        # CUDA cores (or the CPU's fp32 SIMD)
    cpu_cores: int
    cpu_name: str
    arch: str                 # platform.machine() of the device: "aarch64", "x86_64"
    tegra: bool               # a Jetson (has /etc/nv_tegra_release)
    isa: str = "neon"         # the device's SIMD class (ISA_CLASSES), from /proc/cpuinfo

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
    intra_op_threads: int
    inter_op_threads: int
    provider_options: Mapping[str, Mapping[str, Any]] = field(hash=False)  # EP -> options (read-only)
    backends: tuple[str, ...] = (ONNXRUNTIME,)      # stage backends, edge.targets
    openvino: Mapping[str, Any] = field(default_factory=lambda: MappingProxyType({}), hash=False)


@dataclass(frozen=True)
class LoopSettings:
    tick_hz: float
    planning_deadline_ms_p99: float           # p99 of the planning tick must stay under this
    memory_budget_mb: float                   # resident set limit, MB (2**20 bytes)
    reasoning_every_ticks: int                # start an answer every N ticks
    reasoning_answer_s: float                 # a full answer must complete within this
    safety_margin: float                      # the scheduler inflates predicted step costs by (1 + this)

    @property
    def tick_period_ms(self) -> float:
        return 1000.0 / self.tick_hz


@dataclass(frozen=True)
class Projection:
    """How host-counted work is projected to the device (see runtime.verdict.project)."""
    compute_efficiency: Mapping[str, float] = field(hash=False)  # precision -> fraction of peak, (0, 1]
    bandwidth_efficiency: float               # fraction of bandwidth_gbs reached, (0, 1]
    int4_compute: str                         # the peak int4 (weight-only) work runs at
    node_overhead_us: float                   # fixed cost per ONNX node that does work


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


# ---- schema: table -> key -> (kind, range check) --------------------------------------

def _positive(v, hi: float = 1e9):
    return "must be > 0" if not v > 0 else None if v <= hi else f"must be at most {hi:g}"


def _non_negative(v, hi: float = 1e9):
    return "must be >= 0" if not v >= 0 else None if v <= hi else f"must be at most {hi:g}"


def _at_least_one(v, hi: int = 4096):
    return "must be >= 1" if not v >= 1 else None if v <= hi else f"must be at most {hi}"


def _upto(check, hi):
    """check with an upper bound: every number a profile gives is also bounded above, so
    no product or quotient the runtime forms from it overflows or rounds to nothing."""
    return lambda v: check(v, hi)


def _tick_hz(v):
    # 1000 Hz: a 1 ms period; 0.01 Hz: a 100 s period (1e-300 Hz made the period inf)
    return "must be > 0" if not v > 0 else None if 0.01 <= v <= 1000 else "must be in [0.01, 1000] Hz"


def _fraction(v):
    return None if 0 < v <= 1 else "must be in (0, 1]"


def _margin(v):
    return None if 0 <= v < 1 else "must be in [0, 1)"


def _non_empty(v):
    return None if v.strip() and len(v) <= 200 else "must be 1 to 200 characters"


def _int4_compute(v):
    return None if v in ("fp32", "fp16", "int8") else "must be one of fp32, fp16, int8"


def _arch(v):
    return None if v in ("aarch64", "x86_64") else "must be aarch64 or x86_64"


# SIMD classes, slowest first per architecture: what decides which kernels a host runs.
# x86: avx2 (AVX2 + FMA, no AVX-512), avx512 (AVX-512 with VNNI and BF16), amx (Intel AMX
# tiles: int8 and bf16 matrix units); arm: neon. A host with less than avx2 is "baseline".
ISA_CLASSES = ("baseline", "avx2", "avx512", "amx", "neon")


def _isa(v):
    return None if v in ISA_CLASSES else f"must be one of {', '.join(ISA_CLASSES)}"


def _providers(v):
    if not v:
        return "must list at least one provider"
    if len(set(v)) != len(v):
        return "lists a provider twice"
    bad = [p for p in v if not p.endswith("ExecutionProvider")]
    return f"{bad[0]!r} is not an onnxruntime provider name (…ExecutionProvider)" if bad else None


def _efficiencies(v):
    for p, x in v.items():
        if not 0 < x <= 1:
            return f"{p} must be in (0, 1]"
    return None


Check = Callable[[Any], "str | None"]
_SCHEMA: dict[str, dict[str, tuple[str, Check | None]]] = {
    "device": {
        "name": ("str", _non_empty),
        "memory_gb": ("float", _upto(_positive, 1e5)),           # GB
        "bandwidth_gbs": ("float", _upto(_positive, 1e5)),       # GB/s
        "int8_tops": ("float", _upto(_positive, 1e6)),
        "dla_int8_tops": ("float", _upto(_non_negative, 1e6)),
        "fp16_tflops": ("float", _upto(_positive, 1e6)),
        "fp32_tflops": ("float", _upto(_positive, 1e6)),
        "cpu_cores": ("int", _at_least_one),
        "cpu_name": ("str", _non_empty),
        "arch": ("str", _arch),
        "tegra": ("bool", None),
        "isa": ("str", _isa),
    },
    "runtime": {
        "providers": ("str_list", _providers),
        "intra_op_threads": ("int", _at_least_one),
        "inter_op_threads": ("int", _at_least_one),
    },
    "loop": {
        "tick_hz": ("float", _tick_hz),
        "planning_deadline_ms_p99": ("float", _upto(_positive, 1e5)),   # ms
        "memory_budget_mb": ("float", _upto(_positive, 1e8)),           # MB
        "reasoning_every_ticks": ("int", _upto(_at_least_one, 1_000_000)),
        "reasoning_answer_s": ("float", _upto(_positive, 3600)),         # s
        "safety_margin": ("float", _margin),
    },
    "projection": {
        "compute_efficiency": ("efficiency_table", _efficiencies),
        "bandwidth_efficiency": ("float", _fraction),
        "int4_compute": ("str", _int4_compute),
        "node_overhead_us": ("float", _upto(_non_negative, 1e6)),       # us
    },
}
_OPTIONAL = {("runtime", "provider_options"), ("runtime", "backends"), ("runtime", "openvino")}


def _type_name(v) -> str:
    return {bool: "a bool", int: "an int", float: "a float", str: "a string",
            list: "a list", dict: "a table"}.get(type(v), type(v).__name__)


def _convert(kind: str, v):
    """Return (value, None) or (None, problem) for one field of the given kind."""
    if kind == "float":
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            return None, f"must be a number, got {_type_name(v)}"
        if not math.isfinite(v):
            return None, f"must be finite, got {v}"
        return float(v), None
    if kind == "int":
        if isinstance(v, bool) or not isinstance(v, int):
            return None, f"must be an integer, got {_type_name(v)}"
        return v, None
    if kind == "str":
        return (v, None) if isinstance(v, str) else (None, f"must be a string, got {_type_name(v)}")
    if kind == "bool":
        return (v, None) if isinstance(v, bool) else (None, f"must be true or false, got {_type_name(v)}")
    if kind == "str_list":
        if not isinstance(v, list) or not all(isinstance(x, str) for x in v):
            return None, "must be a list of strings"
        return tuple(v), None
    if kind == "efficiency_table":
        if not isinstance(v, dict):
            return None, f"must be a table {{{', '.join(f'{p} = …' for p in PRECISIONS)}}}"
        missing = [p for p in PRECISIONS if p not in v]
        unknown = [k for k in v if k not in PRECISIONS]
        if missing or unknown:
            return None, (f"needs exactly the keys {', '.join(PRECISIONS)}"
                          + (f"; missing {', '.join(missing)}" if missing else "")
                          + (f"; unknown {', '.join(unknown)}" if unknown else ""))
        out = {}
        for p in PRECISIONS:
            x, problem = _convert("float", v[p])
            if problem:
                return None, f"{p} {problem}"
            out[p] = x
        return MappingProxyType(out), None
    raise AssertionError(kind)


def _provider_options(raw, providers, where: str) -> Mapping[str, Mapping[str, Any]]:
    if not isinstance(raw, dict):
        raise ProfileError(f"{where}: runtime.provider_options must be a table of tables")
    out = {}
    for ep, opts in raw.items():
        if ep not in providers:
            raise ProfileError(f"{where}: runtime.provider_options.{ep} names a provider "
                               f"not in runtime.providers")
        out[ep] = _scalar_table(opts, f"runtime.provider_options.{ep}", where)
    return MappingProxyType(out)


def _scalar_table(opts, key: str, where: str) -> Mapping[str, Any]:
    """A table of a runtime's own settings: strings, finite numbers and bools only."""
    if not isinstance(opts, dict):
        raise ProfileError(f"{where}: {key} must be a table")
    for k, x in opts.items():
        if not isinstance(x, (str, int, float, bool)):
            raise ProfileError(f"{where}: {key}.{k} must be a string, number or bool, "
                               f"got {_type_name(x)}")
        if isinstance(x, float) and not math.isfinite(x):
            raise ProfileError(f"{where}: {key}.{k} must be finite, got {x}")
    return MappingProxyType(dict(opts))


def _backends(raw, where: str) -> tuple[str, ...]:
    if (not isinstance(raw, list) or not raw or len(set(raw)) != len(raw)
            or not all(isinstance(b, str) and b in BACKENDS for b in raw)):
        raise ProfileError(f"{where}: runtime.backends must list, once each, some of "
                           f"{', '.join(BACKENDS)}, got {str(raw)[:60]}")
    return tuple(raw)


def parse_profile(data: dict, name: str, where: str, path: str | None = None) -> Profile:
    """Validate a parsed TOML document and build the Profile.

    `where` names the document in errors; `path` (default: `where`) is recorded in it.
    """
    if "version" not in data:
        raise ProfileError(f"{where}: missing version (this runtime reads version = {SCHEMA_VERSION})")
    version = data["version"]
    if isinstance(version, bool) or version != SCHEMA_VERSION:
        raise ProfileError(f"{where}: version must be {SCHEMA_VERSION}, got {version!r}")
    unknown = [k for k in data if k != "version" and k not in _SCHEMA]
    if unknown:
        raise ProfileError(f"{where}: unknown table or key {unknown[0]!r} "
                           f"(known: version, {', '.join(_SCHEMA)})")
    values: dict[str, dict[str, Any]] = {}
    for table, fields in _SCHEMA.items():
        raw = data.get(table)
        if raw is None:
            raise ProfileError(f"{where}: missing table [{table}]")
        if not isinstance(raw, dict):
            raise ProfileError(f"{where}: {table} must be a table, got {_type_name(raw)}")
        extra = [k for k in raw if k not in fields and (table, k) not in _OPTIONAL]
        if extra:
            raise ProfileError(f"{where}: unknown key {table}.{extra[0]} "
                               f"(known: {', '.join(fields)})")
        vals = {}
        for key, (kind, check) in fields.items():
            if key not in raw:
                raise ProfileError(f"{where}: missing {table}.{key}")
            v, problem = _convert(kind, raw[key])
            if problem is None and check is not None:
                problem = check(v)
            if problem:
                shown = f", got {raw[key]!r}" if kind in ("float", "int") and "got" not in problem else ""
                raise ProfileError(f"{where}: {table}.{key} {problem}{shown}")
            vals[key] = v
        values[table] = vals

    dev, rt, lp = values["device"], values["runtime"], values["loop"]
    rt["provider_options"] = _provider_options(
        data["runtime"].get("provider_options", {}), rt["providers"], where)
    rt["backends"] = _backends(data["runtime"].get("backends", [ONNXRUNTIME]), where)
    rt["openvino"] = _scalar_table(data["runtime"].get("openvino", {}), "runtime.openvino", where)
    period_ms = 1000.0 / lp["tick_hz"]
    if lp["planning_deadline_ms_p99"] > period_ms:
        raise ProfileError(f"{where}: loop.planning_deadline_ms_p99 {lp['planning_deadline_ms_p99']:g} "
                           f"exceeds the tick period {period_ms:g} ms (1000 / tick_hz)")
    if lp["memory_budget_mb"] > dev["memory_gb"] * 1024:
        raise ProfileError(f"{where}: loop.memory_budget_mb {lp['memory_budget_mb']:g} exceeds "
                           f"device.memory_gb {dev['memory_gb']:g} GB")
    if rt["intra_op_threads"] > dev["cpu_cores"]:
        raise ProfileError(f"{where}: runtime.intra_op_threads {rt['intra_op_threads']} exceeds "
                           f"device.cpu_cores {dev['cpu_cores']}")
    if dev["dla_int8_tops"] >= dev["int8_tops"]:
        raise ProfileError(f"{where}: device.dla_int8_tops must be below device.int8_tops "
                           f"(it is the DLA share of it)")
    return Profile(name=name, path=path or where, version=version,
                   device=Device(**dev), runtime=RuntimeSettings(**rt),
                   loop=LoopSettings(**lp), projection=Projection(**values["projection"]))


def _is_path(name_or_path: str) -> bool:
    return name_or_path.endswith(".toml") or "/" in name_or_path or os.sep in name_or_path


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
    if _is_path(name_or_path):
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
        text = res.read_bytes()
        path = res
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
    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as f:
            for line in f:
                if line.startswith(("flags", "Features")):
                    return set(line.split(":", 1)[1].split())
    except OSError:
        pass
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
    whatever its core count). For Jetson
    profiles the memory must also be within 25% of device.memory_gb (MemTotal is below the
    module's size by the carve-outs), which tells AGX Orin 64GB, Orin NX 16GB and Orin
    Nano 8GB apart; Orin NX 8GB and Orin Nano 8GB (both 6 cores, 8 GB) cannot be told
    apart this way. For a non-Jetson profile the memory is not compared: it describes a
    host class, not one machine.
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
