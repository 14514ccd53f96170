"""Stage backends and targets: OpenVINO beside onnxruntime behind one stage interface.

- edge.targets, the profile's runtime.backends / runtime.openvino, the manifest's target and
  per-stage backend: each bad value refused in one line.
- runtime.stages.stage_backends: on the profile's own device a bundle of another target is
  refused with the command that builds the right one; elsewhere, or without OpenVINO, the
  stages run on onnxruntime and a note says so.
- quantize.target: the weight-only int8 graph against its fp32 graph, the choice rule.
- A tiny bundle with its encoder, backbone and reasoning head on OpenVINO, built by the real
  pipeline: it loads, passes its golden check on OpenVINO and on the onnxruntime fallback,
  and plans the same waypoints both ways (stated tolerance: 0.02 m).
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from edge.contract import STAGES
from edge.targets import TARGETS, host_target, profile_target
from runtime.bundle import BundleError, load_bundle
from runtime.profiles import ProfileError, load_profile, parse_profile
from tests.test_bundle_loader import _manifest, _refused, _write_manifest

onnx = pytest.importorskip("onnx")
from onnx import TensorProto, helper, numpy_helper  # noqa: E402

PLAN_TOLERANCE_M = 0.02       # waypoints, OpenVINO stages vs the same graphs on onnxruntime


# --- targets and profiles ----------------------------------------------------------------

def test_targets_of_hosts_and_profiles():
    assert host_target("x86_64") == "x86-cpu" and host_target("aarch64") == "orin"
    assert profile_target("aarch64", True) == "orin" and profile_target("x86_64", False) == "x86-cpu"
    assert TARGETS["orin"] == ("onnxruntime",)
    assert load_profile("cpu-2core").runtime.backends == ("openvino", "onnxruntime")
    assert load_profile("orin").runtime.backends == ("onnxruntime",)


def _profile_doc(**runtime) -> dict:
    import tomllib
    from importlib import resources
    doc = tomllib.loads(resources.files("profiles").joinpath("cpu-2core.toml").read_text())
    doc["runtime"].update(runtime)
    return doc


@pytest.mark.parametrize("runtime, words", [
    ({"backends": ["tensorflow"]}, "runtime.backends must list"),
    ({"backends": ["openvino", "openvino"]}, "runtime.backends must list"),
    ({"backends": []}, "runtime.backends must list"),
    ({"backends": "openvino"}, "runtime.backends must be a list, got a string"),
    ({"openvino": {"INFERENCE_NUM_THREADS": float("inf")}}, "runtime.openvino.INFERENCE_NUM_THREADS must be finite"),
    ({"openvino": {"X": [1]}}, "runtime.openvino.X must be a string, number or bool"),
    ({"openvino": 3}, "runtime.openvino must be a table"),
])
def test_profile_backend_settings_are_validated(runtime, words):
    with pytest.raises(ProfileError) as e:
        parse_profile(_profile_doc(**runtime), "p", "p.toml")
    assert words in str(e.value) and "\n" not in str(e.value)


# --- the manifest's target and backends -----------------------------------------------------

def test_a_bundle_without_target_is_all_onnxruntime(bundle_dir):
    b = load_bundle(bundle_dir)
    assert b.target is None and {s.backend for s in b.stages.values()} == {"onnxruntime"}


@pytest.mark.parametrize("edit, words", [
    (lambda m: m["stages"]["backbone"].update(backend="tensorflow"), ["stage backbone", "backend 'tensorflow'"]),
    (lambda m: m["stages"]["backbone"].update(backend="openvino"), ["name backends but no target"]),
    (lambda m: m.update(target={"name": "mars"}), ["target must be"]),
    (lambda m: m.update(target="x86-cpu"), ["target must be"]),
    (lambda m: (m.update(target={"name": "orin"}), m["stages"]["encoder"].update(backend="openvino")),
     ["stage encoder backend openvino", "target orin"]),
])
def test_bad_target_or_backend_is_refused(bundle_dir, edit, words):
    m = _manifest(bundle_dir)
    edit(m)
    _write_manifest(bundle_dir, m)
    _refused(bundle_dir, *words)


def _as_target(bundle_dir: Path, target: str, backends: dict[str, str]) -> None:
    m = _manifest(bundle_dir)
    m["target"] = {"name": target}
    for name, b in backends.items():
        m["stages"][name]["backend"] = b
    _write_manifest(bundle_dir, m)


def test_run_on_the_device_refuses_another_targets_bundle(bundle_dir):
    from runtime.stages import stage_backends
    _as_target(bundle_dir, "orin", {})
    b = load_bundle(bundle_dir)
    with pytest.raises(BundleError) as e:
        stage_backends(b, load_profile("cpu-2core"), on_device=True, openvino_installed=True)
    assert "built for target orin" in str(e.value)
    assert "dsdrive-edge quantize --target x86-cpu" in str(e.value)
    # not on the device: it runs (a try-out), every stage where it was built
    assert stage_backends(b, load_profile("cpu-2core"), False, True) == (
        dict.fromkeys(STAGES, "onnxruntime"), [])


def test_openvino_stages_fall_back_to_onnxruntime_with_a_note(bundle_dir):
    from runtime.stages import stage_backends
    _as_target(bundle_dir, "x86-cpu", {"backbone": "openvino"})
    b = load_bundle(bundle_dir)
    chosen, notes = stage_backends(b, load_profile("cpu-2core"), True, True)
    assert chosen["backbone"] == "openvino" and notes == []
    chosen, notes = stage_backends(b, load_profile("cpu-2core"), True, openvino_installed=False)
    assert chosen["backbone"] == "onnxruntime"
    assert len(notes) == 1 and "OpenVINO is not installed" in notes[0]
    assert "pip install 'dsdrive-edge[openvino]'" in notes[0]
    chosen, notes = stage_backends(b, load_profile("orin"), False, True)
    assert chosen["backbone"] == "onnxruntime" and "profile orin runs onnxruntime" in notes[0]
    with pytest.raises(BundleError) as e:                   # on an Orin: refused
        stage_backends(b, load_profile("orin"), True, True)
    assert "dsdrive-edge quantize --target orin" in str(e.value)


# --- quantize.target -----------------------------------------------------------------------

def _matmul_model(w: np.ndarray) -> onnx.ModelProto:
    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, [3, w.shape[0]])
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, [3, w.shape[1]])
    g = helper.make_graph([helper.make_node("MatMul", ["x", "w"], ["y"])], "g", [x], [y],
                          initializer=[numpy_helper.from_array(w, "w")])
    return helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)], ir_version=9)


def test_weight_only_int8_keeps_each_output_within_its_group_steps():
    import onnxruntime as ort
    from quantize.target import standard_ops_only, weight_only_int8
    rng = np.random.default_rng(0)
    w = (rng.standard_normal((64, 96)) * rng.uniform(0.01, 3, 96)).astype(np.float32)
    w[5, 7] = 40.0                                          # an outlier: only its group pays
    x = rng.standard_normal((3, 64)).astype(np.float32)
    model = _matmul_model(w)
    assert weight_only_int8(model, group=32) == 1
    assert [n.op_type for n in model.graph.node] == ["Cast", "Mul", "Reshape", "MatMul"]
    assert standard_ops_only(model) is None
    q = {i.name: numpy_helper.to_array(i) for i in model.graph.initializer}
    assert q["w_int8"].dtype == np.int8 and q["w_int8"].shape == (2, 32, 96)
    y = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"]).run(None, {"x": x})[0]
    step = np.repeat(np.abs(w.reshape(2, 32, 96)).max(axis=1) / 127, 32, axis=0)    # [64, 96]
    bound = 0.5 * np.abs(x) @ step + 1e-5                  # half a step per weight, summed
    assert np.all(np.abs(y - x @ w) <= bound)
    scale = q["w_scale"]                                    # [2, 1, 96]
    assert scale[0, 0, 7] == pytest.approx(40 / 127) and scale[1, 0, 7] < 0.1 * scale[0, 0, 7]
    odd = _matmul_model(np.ones((72, 80), np.float32))      # 32 does not divide 72: one group
    assert weight_only_int8(odd, group=32) == 1
    assert numpy_helper.to_array(odd.graph.initializer[-3]).shape == (1, 72, 80)
    assert weight_only_int8(_matmul_model(np.ones((8, 8), np.float32))) == 0     # too small


def test_choice_needs_a_clear_margin_and_backends_parse():
    from quantize.target import TargetError, parse_backends, pick
    assert pick({"onnxruntime": 10.0, "openvino": 8.9}) == "openvino"
    assert pick({"onnxruntime": 10.0, "openvino": 9.5}) == "onnxruntime"
    assert pick({"onnxruntime": 10.0}) == "onnxruntime"
    fast = {"onnxruntime": 10.0, "openvino": 5.0}
    assert pick(fast, {"onnxruntime": 200.0, "openvino": 400.0}) == "openvino"
    assert pick(fast, {"onnxruntime": 200.0, "openvino": 500.0}) == "onnxruntime"    # +300 MB
    assert parse_backends("encoder=openvino, reason=onnxruntime", "x86-cpu") == {
        "encoder": "openvino", "reason": "onnxruntime"}
    for spec, target in (("encoder=openvino", "orin"), ("head=openvino", "x86-cpu"),
                         ("encoder", "x86-cpu")):
        with pytest.raises(TargetError):
            parse_backends(spec, target)
    with pytest.raises(TargetError):
        parse_backends(None, "mars")


def test_quantize_cli_refuses_a_backend_its_target_does_not_run(tmp_path, capsys):
    from cli.main import main
    rc = main(["quantize", "--preset", "tiny", "--target", "orin", "--backend",
               "backbone=openvino", "--out", str(tmp_path / "b")])
    err = capsys.readouterr().err
    assert rc == 2 and "backbone=openvino" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "b").exists()


# --- a tiny bundle on OpenVINO, through the real pipeline -----------------------------------

@pytest.fixture(scope="module")
def ov_bundle(tmp_path_factory):
    pytest.importorskip("openvino")
    from quantize.pipeline import QuantizeOptions, build_bundle
    out = tmp_path_factory.mktemp("ov") / "tiny-ov"
    fixed = {"encoder": "openvino", "backbone": "openvino", "plan_heads": "onnxruntime",
             "reason": "openvino"}
    build_bundle(QuantizeOptions(preset="tiny", out=out, eval_episodes=2, eval_frames=3,
                                 calib_frames=2, reason_tokens=8, target="x86-cpu",
                                 backends=fixed))
    return out


def test_openvino_bundle_records_its_target_and_runs_there(ov_bundle):
    from runtime.stages import BundleStages, _OvBound, golden_check
    m = json.loads((ov_bundle / "manifest.json").read_text())
    assert m["target"]["name"] == "x86-cpu" and m["target"]["fixed"]["encoder"] == "openvino"
    assert m["stages"]["backbone"]["backend"] == "openvino"
    assert m["stages"]["backbone"]["quantization"]["inference_precision"] == "f32"
    assert m["stages"]["encoder"]["precision"] == "fp32"          # the fp32 graph OpenVINO runs
    assert m["accuracy"]["backends"]["reason"] == "openvino"
    b = load_bundle(ov_bundle)
    st = BundleStages(b, load_profile("cpu-2core"), on_device=True)
    assert isinstance(st._bound["backbone"], _OvBound) and "plan_heads" in st.sessions
    assert st.notes == [] or all("OpenVINO" not in n for n in st.notes)
    errors = golden_check(b, st)
    assert all(errors[n] <= b.tolerance[n] for n in STAGES)


def _plan(bundle, stages, frames) -> np.ndarray:
    """Waypoints [ticks, 5, 2] of 6 planning ticks on the bundle's stages."""
    from edge.tokenizer import Tokenizer
    from runtime.driver import Planner
    planner = Planner(stages, bundle.config, Tokenizer.from_file(bundle.tokenizer_path),
                      bundle.embeddings, seed=0)
    return np.stack([np.array(planner.plan_tick(next(frames)).waypoints) for _ in range(6)])


def test_openvino_and_its_onnxruntime_fallback_plan_alike(ov_bundle, frames):
    from runtime.stages import BundleStages, golden_check
    b = load_bundle(ov_bundle)
    on_ov = BundleStages(b, load_profile("cpu-2core"), on_device=True)
    on_ort = BundleStages(b, load_profile("orin"), on_device=False)
    assert set(on_ort.sessions) == set(STAGES)
    assert any("built for OpenVINO" in n for n in on_ort.notes)
    golden_check(b, on_ort)                                   # the fallback is admitted
    from world.source import SyntheticSource
    a = _plan(b, on_ov, iter(SyntheticSource(seed=3)))
    c = _plan(b, on_ort, iter(SyntheticSource(seed=3)))
    assert np.all(np.isfinite(a)) and np.max(np.abs(a - c)) <= PLAN_TOLERANCE_M


def test_an_openvino_backbone_has_its_4_token_model_alone_and_pads_shorter_calls(ov_bundle):
    """The backbone on OpenVINO is compiled for the frame step alone (memory: one copy of
    its weights); a call of 1-3 tokens runs padded and gives the rows a call of its own
    length gives on onnxruntime; more than 4 is refused, and the planner splits its
    prefill into calls of 4."""
    from runtime.kvcache import KVCache
    from runtime.driver import Planner, cache_shape
    from runtime.stages import BundleStages, StageError
    from edge.tokenizer import Tokenizer
    b = load_bundle(ov_bundle)
    on_ov = BundleStages(b, load_profile("cpu-2core"), on_device=True)
    on_ort = BundleStages(b, load_profile("orin"), on_device=False)
    assert on_ov.max_call_tokens("backbone") == 4 and on_ort.max_call_tokens("backbone") == 64
    assert list(on_ov._bound["backbone"].runner._requests) == [4]
    compiled = on_ov._bound["backbone"].runner._requests[4].get_compiled_model()
    # no int8 activations on VNNI / AMX hosts either (runtime.ov_backend.BASE_CONFIG)
    assert int(compiled.get_property("DYNAMIC_QUANTIZATION_GROUP_SIZE")) == 0
    cache = KVCache(cache_shape(b.config, "backbone"))
    rng = np.random.default_rng(0)
    cache.key[:] = rng.standard_normal(cache.key.shape).astype(np.float32) * 0.1
    cache.value[:] = rng.standard_normal(cache.value.shape).astype(np.float32) * 0.1
    d = b.config.backbone.dim
    for t in (1, 3, 4):
        x = rng.standard_normal((t, d)).astype(np.float32)
        got = [np.array(a) for a in on_ov.backbone(x, 7, cache)]
        want = on_ort.backbone(x, 7, cache)
        for g, w in zip(got, want):
            assert g.shape == w.shape
            np.testing.assert_allclose(g, w, rtol=0, atol=1e-4 * max(1.0, float(np.abs(w).max())))
    with pytest.raises(StageError, match=r"T in 1\.\.4"):
        on_ov.backbone(np.zeros((5, d), np.float32), 0, cache)
    planner = Planner(on_ov, b.config, Tokenizer.from_file(b.tokenizer_path), b.embeddings)
    assert planner.max_t == 4
    planner.append_tokens(list(range(10, 19)))          # 9 tokens: calls of 4, 4 and 1
    assert planner.cache.length == 9


def test_an_openvino_graph_that_disagrees_with_the_manifest_is_refused(ov_bundle, tmp_path):
    import shutil
    from runtime.stages import BundleStages
    d = tmp_path / "b"
    shutil.copytree(ov_bundle, d)
    # the backbone graph swapped for the planning heads' (valid ONNX with other input and
    # output names), rehashed so that the loader lets it through to OpenVINO
    import hashlib
    m = _manifest(d)
    (d / "backbone.onnx").write_bytes((d / "plan_heads.onnx").read_bytes())
    data = (d / "backbone.onnx").read_bytes()
    m["files"]["backbone.onnx"] = {"sha256": hashlib.sha256(data).hexdigest(), "bytes": len(data)}
    _write_manifest(d, m)
    with pytest.raises(BundleError) as e:
        BundleStages(load_bundle(d), load_profile("cpu-2core"), on_device=True)
    assert "backbone.onnx" in str(e.value) and "\n" not in str(e.value)


def test_a_timed_build_records_its_measurements_and_follows_its_rule(tmp_path):
    pytest.importorskip("openvino")
    from quantize.pipeline import QuantizeOptions, build_bundle
    from quantize.target import pick
    out = tmp_path / "tiny-timed"
    build_bundle(QuantizeOptions(preset="tiny", out=out, eval_episodes=1, eval_frames=2,
                                 calib_frames=2, reason_tokens=4, target="x86-cpu"))
    m = json.loads((out / "manifest.json").read_text())
    t = m["target"]
    assert set(t["measured_ms"]) == set(t["resident_mb"]) == {"encoder", "backbone", "reason"}
    for name, ms in t["measured_ms"].items():
        assert all(np.isfinite(v) and v > 0 for v in ms.values())
        assert m["stages"][name]["backend"] == pick(ms, t["resident_mb"][name])
    assert m["stages"]["plan_heads"]["backend"] == "onnxruntime"
    load_bundle(out)


def test_every_stage_backend_implements_the_protocols():
    """runtime.backend's Protocols: BundleStages and the test doubles are StageBackends,
    the onnxruntime and OpenVINO per-stage wrappers are StageRunners, method by method
    with the Protocol's parameter names."""
    import inspect
    from runtime.backend import StageBackend, StageRunner
    from runtime.stages import BundleStages, _Bound, _OvBound
    from runtime.testing import FakeStages, FaultyStages
    pairs = [(StageBackend, c) for c in (BundleStages, FakeStages, FaultyStages)]
    pairs += [(StageRunner, c) for c in (_Bound, _OvBound)]
    for proto, cls in pairs:
        assert issubclass(cls, proto), cls
        for name in ("run",) if proto is StageRunner else ("encode", "backbone", "plan", "reason_step"):
            want = list(inspect.signature(getattr(proto, name)).parameters)
            got = list(inspect.signature(getattr(cls, name)).parameters)
            assert got == want, (cls.__name__, name, got, want)
    assert not issubclass(object, StageBackend)
