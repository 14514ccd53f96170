"""Device profiles: the shipped ones load, a bad one gives one clear line."""
from __future__ import annotations

import re
from pathlib import Path

import pytest

from runtime.profiles import (HostFingerprint, ProfileError, host_matches, list_profiles,
                              load_profile)

SHIPPED = ["cpu-2core", "cpu-2core-10hz", "cpu-2core-amx", "cpu-2core-avx512",
           "cpu-2core-avx512-10hz", "orin", "orin-nano-8gb", "orin-nx-16gb"]
ORIN_TEXT = (Path(__file__).resolve().parents[1] / "profiles" / "orin.toml").read_text()


def test_shipped_profiles_are_listed_and_load():
    assert list_profiles() == SHIPPED
    for name in SHIPPED:
        p = load_profile(name)
        assert p.name == name and p.version == 1
        assert p.loop.planning_deadline_ms_p99 <= p.tick_period_ms
        assert p.loop.memory_budget_mb <= p.device.memory_gb * 1024
        assert p.runtime.providers[-1] == "CPUExecutionProvider"


def test_orin_figures_and_tick_period():
    p = load_profile("orin")
    assert p.tick_period_ms == pytest.approx(100.0)
    assert p.device.bandwidth_gbs == 204.8
    assert p.device.int8_tops == pytest.approx(275 / 2)
    # the runtime reaches the GPU's share of the int8 TOPS, not the DLAs'
    assert p.device.peak_ops_per_s("int8") == pytest.approx(85e12)
    assert p.runtime.providers[0] == "TensorrtExecutionProvider"
    assert p.runtime.provider_options["TensorrtExecutionProvider"]["trt_fp16_enable"] is True
    assert load_profile("cpu-2core").tick_period_ms == pytest.approx(200.0)
    assert hash(p) == hash(load_profile("orin"))            # usable as a cache key


def test_profile_by_path_and_to_dict(tmp_path):
    f = tmp_path / "mine.toml"
    f.write_text(ORIN_TEXT.replace("tick_hz = 10.0", "tick_hz = 20.0")
                 .replace("planning_deadline_ms_p99 = 50.0", "planning_deadline_ms_p99 = 40.0"))
    p = load_profile(str(f))
    assert p.name == "mine" and p.loop.tick_hz == 20.0 and p.tick_period_ms == 50.0
    d = p.to_dict()
    assert d["runtime"]["providers"][0] == "TensorrtExecutionProvider"
    assert d["projection"]["compute_efficiency"]["int8"] == 0.3


def _error(tmp_path, text: str) -> str:
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(ProfileError) as e:
        load_profile(str(f))
    msg = str(e.value)
    assert "\n" not in msg and str(f) in msg
    return msg


def test_malformed_toml_names_file_line_and_column(tmp_path):
    msg = _error(tmp_path, ORIN_TEXT.replace("tick_hz = 10.0", "tick_hz = = 10"))
    assert "malformed TOML" in msg and re.search(r"line \d+, column \d+", msg)


@pytest.mark.parametrize("old,new,expect", [
    ("bandwidth_gbs = 204.8", "", "missing device.bandwidth_gbs"),
    ("[projection]", "[projection]\nturbo = true", "unknown key projection.turbo"),
    ("version = 1", "version = 1\n[extra]\nx = 1", "unknown table or key 'extra'"),
    ("version = 1", "version = 2", "version must be 1"),
    ("tick_hz = 10.0", 'tick_hz = "fast"', "loop.tick_hz must be a number, got a string"),
    ("cpu_cores = 12", "cpu_cores = 12.5", "device.cpu_cores must be an integer"),
    ("tegra = true", "tegra = 1", "device.tegra must be true or false"),
    ("memory_gb = 64.0", "memory_gb = -1.0", "device.memory_gb must be > 0, got -1.0"),
    ("tick_hz = 10.0", "tick_hz = 0", "loop.tick_hz must be in [0.01, 1000], got 0"),
    ("planning_deadline_ms_p99 = 50.0", "planning_deadline_ms_p99 = 100.5",
     "exceeds the tick period 100 ms"),
    ("memory_budget_mb = 8192", "memory_budget_mb = 70000", "exceeds device.memory_gb 64"),
    ("intra_op_threads = 4", "intra_op_threads = 16", "exceeds device.cpu_cores 12"),
    ("safety_margin = 0.2", "safety_margin = 1.0", "loop.safety_margin must be in [0, 1)"),
    ("bandwidth_efficiency = 0.7", "bandwidth_efficiency = 1.5", "must be in (0, 1]"),
    (", int4 = 0.3 }", " }", "projection.compute_efficiency needs exactly the keys"),
    ('int4_compute = "fp16"', 'int4_compute = "int2"', "projection.int4_compute must be one of"),
    ('"CPUExecutionProvider"]', '"CPU"]', "'CPU' is not an onnxruntime provider name"),
    ("[runtime.provider_options.TensorrtExecutionProvider]",
     "[runtime.provider_options.OpenVINOExecutionProvider]", "not in runtime.providers"),
])
def test_bad_profile_gives_one_clear_line(tmp_path, old, new, expect):
    assert old in ORIN_TEXT
    msg = _error(tmp_path, ORIN_TEXT.replace(old, new, 1))
    assert expect in msg, msg


def test_deadline_equal_to_period_is_allowed(tmp_path):
    f = tmp_path / "edge.toml"
    f.write_text(ORIN_TEXT.replace("planning_deadline_ms_p99 = 50.0", "planning_deadline_ms_p99 = 100"))
    assert load_profile(str(f)).loop.planning_deadline_ms_p99 == 100.0


def test_unknown_name_and_missing_file():
    with pytest.raises(ProfileError, match=r"unknown profile 'xavier'; known: cpu-2core, cpu-2core-10hz, cpu-2core-amx, "):
        load_profile("xavier")
    with pytest.raises(ProfileError, match="no such profile file"):
        load_profile("/nonexistent/dir/p.toml")


def test_host_matches():
    orin, cpu = load_profile("orin"), load_profile("cpu-2core")
    ci = HostFingerprint(machine="x86_64", cpu_count=2, tegra=False, memory_gb=23.5, isa="avx2")
    agx = HostFingerprint(machine="aarch64", cpu_count=12, tegra=True, memory_gb=61.4, isa="neon")
    assert host_matches(cpu, ci) and not host_matches(orin, ci)
    assert host_matches(orin, agx) and not host_matches(cpu, agx)
    assert not host_matches(load_profile("orin-nano-8gb"), agx)
    assert not host_matches(cpu, HostFingerprint("x86_64", 4, False, 23.5, "avx2"))
    amx = HostFingerprint("x86_64", 2, False, 23.5, "amx")       # same cores, faster class
    assert not host_matches(cpu, amx) and host_matches(load_profile("cpu-2core-amx"), amx)
    assert not host_matches(orin, HostFingerprint("aarch64", 12, True, 30.0))   # AGX Orin 32GB
    assert isinstance(host_matches(cpu), bool)            # the real host, whatever it is


def test_profile_auto_picks_the_matching_device_and_says_why():
    from runtime.profiles import HostFingerprint, ProfileError, auto_profile
    p, why = auto_profile(HostFingerprint("x86_64", 2, False, 23.5, "avx2"))
    assert p.name == "cpu-2core" and "matches" in why and "SIMD class" in why
    assert p.loop.tick_hz == 5.0       # the gated rate; cpu-2core-10hz (same device) is named
    assert load_profile("cpu-2core-10hz").loop.planning_deadline_ms_p99 == 100.0
    for isa, name in (("avx512", "cpu-2core-avx512"), ("amx", "cpu-2core-amx")):
        assert auto_profile(HostFingerprint("x86_64", 2, False, 23.5, isa))[0].name == name
    p, why = auto_profile(HostFingerprint("aarch64", 12, True, 61.4, "neon"))   # AGX Orin 64GB
    assert p.name == "orin" and "memory" in why
    p, why = auto_profile(HostFingerprint("x86_64", 16, False, 64.0))
    assert p.name == "cpu-2core" and "nearest" in why and "16 CPUs" in why
    with pytest.raises(ProfileError, match="no shipped profile"):
        auto_profile(HostFingerprint("riscv64", 4, False, 8.0))


@pytest.mark.parametrize("flags, machine, isa", [
    ({"avx2", "fma", "sse4_2"}, "x86_64", "avx2"),
    ({"avx2", "fma", "avx512f", "avx512_vnni", "avx512_bf16"}, "x86_64", "avx512"),
    ({"avx2", "fma", "avx512f", "avx512_vnni", "amx_tile", "amx_int8", "amx_bf16"}, "x86_64", "amx"),
    ({"sse4_2"}, "x86_64", "baseline"),
    ({"asimd"}, "aarch64", "neon"),
])
def test_isa_class_from_cpu_flags(flags, machine, isa):
    from runtime.profiles import isa_class
    assert isa_class(flags, machine) == isa
