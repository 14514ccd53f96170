"""Quantized stages (tiny) stay within the stated tolerances; settings are recorded."""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import onnx
import pytest

from quantize.bundle_writer import check_graph_io
from quantize.export import check_stage
from quantize.precision import (MIXES, RECIPES, TOLERANCE, PrecisionError, QuantContext,
                                Recipe, WeightOnly, parse_precision, quantize_stage)
from quantize.report import calibration_feeds
from quantize.stages import run_torch
from tests.tiny_stages import ort_run, tiny_stages


@pytest.fixture(scope="module")
def calib(st):
    return calibration_feeds(st.cfg, st.tokenizer, 4)


@pytest.fixture(scope="module")
def quantized(st, calib):
    """(stage, precision) -> (path, settings) for every recipe."""
    out = {}
    for (stage, prec) in RECIPES:
        dst = st.work / f"q-{prec}" / f"{stage}.onnx"
        ctx = QuantContext(calibration=lambda: iter(calib), workdir=st.work)
        out[(stage, prec)] = dst, quantize_stage(stage, prec, st.paths[stage], dst, ctx)
    return out


@pytest.mark.parametrize("stage,prec", sorted(RECIPES))
def test_quantized_stage_within_stated_tolerance(st, quantized, stage, prec):
    path, _ = quantized[(stage, prec)]
    check_stage(path)
    graph = onnx.load(str(path), load_external_data=False)
    check_graph_io(graph, st.specs[stage])       # same I/O as the table
    feeds = st.feeds[stage]
    ref = run_torch(st.modules[stage], st.specs[stage], feeds)
    for out, spec in zip(ort_run(path, feeds), st.specs[stage].outputs):
        want = ref[spec.name]
        err = float(np.abs(out - want).max()) / float(np.abs(want).max())
        assert err <= TOLERANCE[prec], f"{stage} {prec} {spec.name}: relative error {err:.4f}"
        assert err > 0, f"{stage} {prec} {spec.name}: bit-exact, so nothing was quantized"


@pytest.mark.parametrize("stage,prec", sorted(RECIPES))
def test_quantized_weights_shrink_and_settings_are_recorded(st, quantized, stage, prec):
    path, settings = quantized[(stage, prec)]
    data = lambda p: p.with_name(p.name + ".data")
    size = lambda p: p.stat().st_size + (data(p).stat().st_size if data(p).exists() else 0)
    if stage != "plan_heads":                  # tiny's heads are mostly graph, not weights
        assert size(path) < 0.6 * size(st.paths[stage])
    assert settings["fp32_weights"] == []       # every weight matrix quantized
    assert settings["passes"], settings
    for p in settings["passes"]:
        if "block_size" in p:
            assert {"bits", "block_size", "symmetric", "accuracy_level"} <= set(p)
        if p["method"].startswith("static"):
            assert p["calibration"]["frames"] == 4


def test_int4_block_size_changes_the_graph(st):
    """The recorded block size is the one in the graph (MatMulNBits attribute)."""
    dst = st.work / "q-b128" / "backbone.onnx"
    rec = Recipe((WeightOnly(bits=4, block_size=16),))
    settings = quantize_stage("backbone", "int4", st.paths["backbone"], dst, recipe=rec)
    assert settings["passes"][0]["block_size"] == 16
    graph = onnx.load(str(dst), load_external_data=False)
    blocks = {a.i for n in graph.graph.node if n.op_type == "MatMulNBits"
              for a in n.attribute if a.name == "block_size"}
    assert blocks == {16}


def test_excluded_weight_stays_fp32():
    st = tiny_stages()
    dst = st.work / "q-keep" / "reason.onnx"
    rec = Recipe((WeightOnly(bits=4, block_size=32, exclude=("vocab_t",)),))
    settings = quantize_stage("reason", "int4", st.paths["reason"], dst, recipe=rec)
    assert settings["fp32_weights"] == ["vocab_t"]
    assert settings["passes"][0]["exclude"] == ["vocab_t"]


def test_int4_backbone_keeps_down_projections_at_8_bits(quantized):
    """Without checkpoint blocks (tiny is seeded) the int4 backbone is RTN 4-bit with K
    permuted, the down projections 8-bit (tests/test_native_q4.py: with blocks)."""
    path, settings = quantized[("backbone", "int4")]
    native, first, second = settings["passes"]
    assert native["checkpoint_weights"] == 0
    assert (first["bits"], first["symmetric"], first["k_permuted"]["seed"]) == (4, False, 0)
    assert second["bits"] == 8
    graph = onnx.load(str(path), load_external_data=False)
    bits = {}
    for n in graph.graph.node:
        if n.op_type == "MatMulNBits":
            bits[n.input[1]] = next(a.i for a in n.attribute if a.name == "bits")
    assert bits and all((b == 8) == (".mlp.down_proj." in w) for w, b in bits.items())


def test_parse_precision():
    assert parse_precision("int8") == MIXES["int8"]
    assert parse_precision(None) == MIXES["default"]
    assert parse_precision("default,backbone=int4")["backbone"] == "int4"
    p = parse_precision("encoder=fp32,reason=int4")
    assert p == {**MIXES["default"], "encoder": "fp32", "reason": "int4"}
    assert MIXES["int8"]["plan_heads"] == MIXES["int4"]["plan_heads"] == "fp32"
    with pytest.raises(PrecisionError, match="unknown precision mix 'int3'"):
        parse_precision("int3")
    with pytest.raises(PrecisionError, match="STAGE=PRECISION"):
        parse_precision("int8,heads=int4")
    with pytest.raises(PrecisionError, match="unknown precision 'int2' for backbone"):
        parse_precision("backbone=int2")


@pytest.mark.parametrize("argv,needle", [
    (["--precision", "int3"], "unknown precision mix 'int3'"),
    (["--preset", "huge"], "unknown preset 'huge'"),
    (["--weights", "llm=x"], "bad --weights 'llm=x'"),
    (["--eval-frames", "0"], "--eval-frames must be >= 1"),
    (["--reason-tokens", "129"], "--reason-tokens must be in 1..128"),
    (["--reason-tokens", "0"], "--reason-tokens must be in 1..128"),
])
def test_cli_usage_errors_are_one_line(capsys, argv, needle):
    from cli.main import main
    assert main(["quantize", *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert needle in err and "\n" not in err and "Traceback" not in err


def test_cli_default_out_is_the_default_bundle(monkeypatch, tmp_path):
    import argparse
    from edge.paths import default_bundle_dir
    from cli.quantize_cmd import add_quantize_parser
    from training.quantize_job import QuantizeRequest, out_dir
    _out_dir = lambda a: out_dir(QuantizeRequest(preset=a.preset, precision=a.precision, out=a.out))
    parser = argparse.ArgumentParser()
    add_quantize_parser(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["quantize"])
    assert (args.preset, args.precision, args.out) == ("smol", "default", None)
    assert _out_dir(args) == default_bundle_dir()
    args = parser.parse_args(["quantize", "--preset", "tiny", "--precision", "int4"])
    assert _out_dir(args).name == "tiny-int4"


def test_cli_defaults_are_the_options_defaults():
    """One place for the defaults: `quantize` with no arguments builds what
    QuantizeOptions() builds (the int8 mix, not all-fp32), and the default preset is
    edge.config's for quantize, train and measure."""
    import argparse
    from cli.quantize_cmd import add_quantize_parser
    from cli.train_cmd import add_train_parser
    from edge.config import DEFAULT_PRESET, PRESETS
    import importlib.util
    script = Path(__file__).resolve().parents[1] / "bench" / "quantize_variants.py"
    spec = importlib.util.spec_from_file_location("quantize_variants", script)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    parse_args = bench.parse_args
    from quantize.pipeline import QuantizeOptions
    from training.train import FIT_SCHEDULE, TrainOptions
    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers(dest="command")
    add_quantize_parser(sub)
    add_train_parser(sub)
    args, opts = parser.parse_args(["quantize"]), QuantizeOptions()
    assert opts.precision == parse_precision(args.precision) == MIXES["int8"]
    assert (args.preset, args.eval_instructions, args.eval_frames, args.calib_frames) == \
        (opts.preset, opts.eval_episodes, opts.eval_frames, opts.calib_frames)
    m = parse_args([])
    assert (m.preset, m.eval_instructions, m.eval_frames, m.calib_frames) == \
        (opts.preset, opts.eval_episodes, opts.eval_frames, opts.calib_frames)
    t = parser.parse_args(["train", "--out", "h.safetensors"])
    assert (t.preset, t.answers) == (TrainOptions.preset, TrainOptions.answers)
    # --frames, --threads, --steps, --batch, --lr: None, resolved by the stage (heads:
    # TrainOptions / FitOptions; perception: PerceptionTrainOptions)
    assert (t.frames, t.threads, t.steps, t.batch, t.lr) == (None,) * 5
    assert opts.preset == m.preset == t.preset == DEFAULT_PRESET
    assert set(FIT_SCHEDULE) == set(PRESETS)          # every preset has its fit schedule


def test_measure_variants_take_precision_specs_and_weights():
    """`measure --variants int8+encoder=fp32` is the int8 mix with an fp32 encoder (which
    stage an accuracy figure comes from); a bad spec is refused; --weights goes on top of
    the preset's default weights."""
    from edge.config import get_preset
    from quantize.measure import variant, weights_of
    assert {s: p for s, (p, _) in variant("int8+encoder=fp32").items()} == \
        {**MIXES["int8"], "encoder": "fp32"}
    assert variant("int4") == variant("int4")
    with pytest.raises(PrecisionError):
        variant("int8+wheels=fp32")
    # STAGE~REGEX: that stage's recipe with those weights left fp32, in every pass
    kept = variant("int8+backbone~.*down_proj.*")
    assert kept["backbone"][0] == "int8" and kept["encoder"] == variant("int8")["encoder"]
    assert [p.exclude for p in kept["backbone"][1].passes] == [(".*down_proj.*",)]
    int4 = variant("int4+backbone~x")["backbone"][1]
    assert [p.exclude[-1] for p in int4.passes] == ["x", "x", "x"]
    for bad, why in (("int8+wheels~x", "STAGE one of"), ("int8+backbone~(", "bad regex"),
                     ("int8+backbone=fp32+backbone~x", "nothing to keep")):
        with pytest.raises(PrecisionError, match=re.escape(why)):
            variant(bad)
    w = weights_of(get_preset("smol"), ["lmdrive=heads.safetensors"])
    assert (w.backbone, w.lmdrive) == ("smollm2", "heads.safetensors")
    assert weights_of(get_preset("smol"), []) is None


def test_options_precision_takes_the_default_mix_for_stages_left_out():
    from quantize.precision import resolve_precision
    assert resolve_precision({"backbone": "int4"}) == {**MIXES["default"], "backbone": "int4"}
    with pytest.raises(PrecisionError, match="unknown stage 'heads'"):
        resolve_precision({"heads": "int8"})
    with pytest.raises(PrecisionError, match="unknown precision 'int2' for reason"):
        resolve_precision({"reason": "int2"})


def test_a_recipe_applies_any_pass_through_its_apply(st):
    """A recipe runs whatever passes it holds (no dispatch on their types): a pass that
    only renames the graph is recorded as it reports itself."""
    from dataclasses import dataclass

    @dataclass(frozen=True)
    class Rename:
        name: str

        def apply(self, model, ctx, workdir):
            model.graph.name = self.name
            return model, {"method": "rename", "to": self.name}

    dst = st.work / "q-rename" / "plan_heads.onnx"
    settings = quantize_stage("plan_heads", "fp32", st.paths["plan_heads"], dst,
                              recipe=Recipe((Rename("renamed"),)))
    assert settings["passes"] == [{"method": "rename", "to": "renamed"}]
    assert onnx.load(str(dst), load_external_data=False).graph.name == "renamed"
    with pytest.raises(PrecisionError, match="unknown precision 'int3'"):
        quantize_stage("plan_heads", "int3", st.paths["plan_heads"], dst)


def test_with_options_changes_only_the_passes_that_have_the_field():
    from edge.contract import Precision
    rec = RECIPES[("reason", Precision.INT4)]
    aligned = rec.with_options(permute_k=False)
    assert [p.permute_k for p in rec.passes] == [True, False]
    assert [p.permute_k for p in aligned.passes] == [False, False]
    assert [p.exclude for p in aligned.passes] == [p.exclude for p in rec.passes]
    enc = RECIPES[("encoder", Precision.INT8)]
    assert enc.with_options(permute_k=False) == enc     # no pass of it has the field


def test_permuted_k_graph_is_exact_in_fp32():
    """permute_k (the int4 recipes) reorders each MatMul's K axis and its input: the same
    function, so only the quantization blocks move."""
    from quantize.export import save_model
    from quantize.precision import permute_matmul_k
    st = tiny_stages()
    dst = st.work / "permuted" / "backbone.onnx"
    graph = onnx.load(str(st.paths["backbone"]))
    n_matmul = sum(n.op_type == "MatMul" for n in graph.graph.node)
    save_model(permute_matmul_k(graph, skip=set()), dst)
    check_stage(dst)
    gathers = sum(n.name.endswith("_kperm_gather") for n in graph.graph.node)
    assert 0 < gathers < n_matmul                     # shared by MatMuls with one input
    for a, b in zip(ort_run(dst, st.feeds["backbone"]), ort_run(st.paths["backbone"], st.feeds["backbone"])):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-5)
