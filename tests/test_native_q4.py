"""Checkpoint-native 4-bit (quantize.native): a GGUF's own Q4_1 blocks go into the stage
graph as they are, and the weights the graph computes with are the checkpoint's, bit for
bit."""
from __future__ import annotations

import gguf
import numpy as np
import onnx
import pytest
from onnx import numpy_helper

from edge.config import TINY
from edge.model.build import WeightSources, backbone_gguf, build_model
from edge.weights.gguf_llama import read_gguf_llama
from quantize.export import export_stage
from quantize.native import (OFFSETS_SUFFIX, checkpoint_blocks, integer_zero_points, pack_nbits, parse_q4_1,
                             read_checkpoint_blocks)
from quantize.precision import (RECIPES, CheckpointBlocks, QuantContext, Recipe,
                                quantize_stage)
from tests.gguf_files import write_gguf
from tests.tiny_stages import ort_run, tiny_stages

Q4_1 = gguf.GGMLQuantizationType.Q4_1


def test_parse_q4_1_matches_gguf_dequantize():
    w = np.random.default_rng(0).standard_normal((6, 96)).astype(np.float32)
    raw = gguf.quants.quantize(w, Q4_1)
    b = parse_q4_1(raw, 6, 96)
    assert b.q.min() == 0 and b.q.max() == 15 and b.q.dtype == np.uint8
    np.testing.assert_array_equal(b.dequantize(), gguf.quants.dequantize(raw, Q4_1))
    with pytest.raises(ValueError, match="does not hold"):
        parse_q4_1(raw, 6, 64)


def test_integer_zero_points_rebuild_each_weight_bit_for_bit():
    w = np.random.default_rng(1).standard_normal((8, 64)).astype(np.float32) + 0.3
    b = parse_q4_1(gguf.quants.quantize(w, Q4_1), 8, 64)
    z, r = integer_zero_points(b)
    assert z is not None and z.max() <= 15
    assert np.all(np.abs(r) <= 0.5 * b.d + 1e-12)     # the residual is under half a step
    qb = b.q.reshape(8, 2, 32).astype(np.float32)
    again = (b.d[..., None] * (qb - z[..., None]) + r[..., None]).reshape(8, 64)
    np.testing.assert_array_equal(again, b.dequantize())


def test_pack_nbits_puts_even_weights_in_the_low_nibble():
    q = np.arange(64, dtype=np.uint8).reshape(1, 64) % 16
    packed = pack_nbits(q)
    assert packed.shape == (1, 2, 16)
    assert packed[0, 0, 0] == (0 | 1 << 4) and packed[0, 1, 15] == (14 | 15 << 4)


@pytest.fixture(scope="module")
def q4_checkpoint(tmp_path_factory):
    """The tiny backbone's seeded weights written as a Q4_1 GGUF, the tiny model rebuilt
    from it, and its backbone stage exported at fp32."""
    path = tmp_path_factory.mktemp("gguf") / "tiny-q4.gguf"
    seeded, _ = build_model(TINY)
    write_gguf(path, TINY.backbone, seeded.llm_model.state_dict(), q4_1=True)
    weights = WeightSources(backbone=str(path))
    model, prov = build_model(TINY, weights)
    st = tiny_stages()
    from quantize.stages import stage_modules
    fp32 = path.parent / "fp32" / "backbone.onnx"
    export_stage(stage_modules(model)["backbone"], st.specs["backbone"], st.feeds["backbone"],
                 fp32)
    return path, weights, fp32, st


def _graph_weights(path) -> dict[str, np.ndarray]:
    """{weight name: W [K, N]} rebuilt from each checkpoint-native MatMulNBits: unpacked
    here from the graph's own tensors (not by quantize.native's packer)."""
    g = onnx.load(str(path)).graph
    inits = {t.name: numpy_helper.to_array(t) for t in g.initializer}
    out = {}
    for node in g.node:
        if node.op_type != "MatMulNBits" or not node.name.endswith("_nbits"):
            continue
        w = node.name[:-len("_nbits")]
        attr = {a.name: a.i for a in node.attribute}
        k, n, blk = attr["K"], attr["N"], attr["block_size"]
        b, s, zp = (inits[i] for i in node.input[1:4])
        nb = k // blk
        q = np.stack([b & 15, b >> 4], -1).reshape(n, nb, blk).astype(np.float32)
        z = np.stack([zp & 15, zp >> 4], -1).reshape(n, -1)[:, :nb].astype(np.float32)
        r = inits[f"{w}{OFFSETS_SUFFIX}"].T                                       # [N, K/32]
        out[w] = (s.reshape(n, nb)[..., None] * (q - z[..., None])
                  + r[..., None]).reshape(n, k).T
    return out


def test_the_stage_computes_with_the_checkpoints_own_weights(q4_checkpoint):
    """Every matmul weight of the int4 backbone comes from the checkpoint's blocks, and
    the graph's weights equal the checkpoint's dequantized ones bit for bit; the manifest
    settings say so."""
    path, weights, fp32, st = q4_checkpoint
    assert backbone_gguf(TINY, weights) == path
    ctx = QuantContext(checkpoint_blocks=lambda: checkpoint_blocks(path, 4, 2))
    dst = fp32.parent.parent / "int4" / "backbone.onnx"
    settings = quantize_stage("backbone", "int4", fp32, dst, ctx)
    first = settings["passes"][0]
    n_weights = 7 * TINY.backbone.n_layers
    assert (first["checkpoint_weights"], first["source"], first["bit_exact"]) == \
        (n_weights, "gguf:tiny-q4.gguf", True)
    assert settings["fp32_weights"] == []
    _, state = read_gguf_llama(path)                  # gguf.quants' dequantization
    got = _graph_weights(dst)
    assert len(got) == n_weights
    for name, w in got.items():
        hf = name.removeprefix("llm.").removesuffix("_t")
        np.testing.assert_array_equal(w, state[hf].numpy().T, err_msg=name)
    # fp32 compute (accuracy level 0): the same function as the fp32 graph
    exact = fp32.parent.parent / "int4-l0" / "backbone.onnx"
    quantize_stage("backbone", "int4", fp32, exact, ctx,
                   recipe=Recipe((CheckpointBlocks(accuracy_level=0),)))
    for a, b in zip(ort_run(exact, st.feeds["backbone"]), ort_run(fp32, st.feeds["backbone"])):
        np.testing.assert_allclose(a, b, rtol=0, atol=2e-5 * max(1.0, float(np.abs(b).max())))


def test_a_weight_off_the_checkpoint_grid_goes_to_the_next_pass(q4_checkpoint):
    """A graph weight that is not the checkpoint's (fine-tuned, another source) is not
    replaced by blocks it does not match: it is named, and RTN takes it."""
    path, _, fp32, _ = q4_checkpoint
    source, blocks = checkpoint_blocks(path, 4, 2)
    name = "llm.layers.1.mlp.up_proj.weight_t"
    b = blocks[name]
    moved = dict(blocks)
    moved[name] = type(b)(b.q, b.d, b.m + np.float32(1e-3))
    ctx = QuantContext(checkpoint_blocks=lambda: (source, moved))
    dst = fp32.parent.parent / "int4-moved" / "backbone.onnx"
    settings = quantize_stage("backbone", "int4", fp32, dst, ctx)
    native, rtn = settings["passes"][:2]
    assert native["not_on_the_checkpoint_grid"] == [name]
    assert native["checkpoint_weights"] == 7 * TINY.backbone.n_layers - 1
    assert "k_permuted" in rtn and settings["fp32_weights"] == []
    assert name not in _graph_weights(dst)


def test_without_blocks_int4_is_round_to_nearest():
    """The seeded tiny backbone (no checkpoint) and a GGUF without Q4_1: RTN, as before."""
    st = tiny_stages()
    dst = st.work / "q-noblocks" / "backbone.onnx"
    settings = quantize_stage("backbone", "int4", st.paths["backbone"], dst, QuantContext())
    native = settings["passes"][0]
    assert native["checkpoint_weights"] == 0 and native["source"].startswith("none")
    assert settings["fp32_weights"] == []
    assert isinstance(RECIPES[("backbone", "int4")].passes[0], CheckpointBlocks)


def test_an_f32_gguf_has_no_blocks(tmp_path):
    path = tmp_path / "f32.gguf"
    seeded, _ = build_model(TINY)
    write_gguf(path, TINY.backbone, seeded.llm_model.state_dict())
    assert read_checkpoint_blocks(path, 4, 2) == {}


def test_the_openvino_form_rebuilds_each_weight_within_an_ulp_and_runs_on_both(q4_checkpoint):
    """The int4 backbone's OpenVINO graph (quantize.target): uint8 blocks with a float zero
    point -m/d, standard operators only, so onnxruntime (the fallback) runs it too; its
    weights are the checkpoint's within fp32 rounding, its outputs the fp32 graph's."""
    from quantize.target import openvino_candidate, standard_ops_only
    path, _, fp32, st = q4_checkpoint
    dst = fp32.parent.parent / "ov" / "backbone.onnx"
    cand = openvino_candidate("backbone", "int4", fp32, dst, lambda: checkpoint_blocks(path, 4, 2))
    n_weights = 7 * TINY.backbone.n_layers
    assert cand.settings["checkpoint_weights"] == n_weights and cand.settings["int8_weights"] == 0
    assert cand.settings["max_weight_error_rel"] <= 1e-6
    g = onnx.load(str(dst))
    assert standard_ops_only(g) is None
    inits = {t.name: numpy_helper.to_array(t) for t in g.graph.initializer}
    _, state = read_gguf_llama(path)
    for hf, want in state.items():
        w = f"llm.{hf}_t"
        if f"{w}_u8" not in inits:
            continue
        q, c, d = inits[f"{w}_u8"], inits[f"{w}_c"], inits[f"{w}_d"]
        rebuilt = ((q.astype(np.float32) - c) * d).reshape(want.shape[::-1])
        np.testing.assert_allclose(rebuilt, want.numpy().T, rtol=0,
                                   atol=1e-6 * float(want.abs().max()), err_msg=w)
    for a, b in zip(ort_run(dst, st.feeds["backbone"]), ort_run(fp32, st.feeds["backbone"])):
        np.testing.assert_allclose(a, b, rtol=0, atol=2e-5 * max(1.0, float(np.abs(b).max())))
    assert openvino_candidate("backbone", "int4", fp32, dst, lambda: (None, {})) is None
