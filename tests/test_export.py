"""Stage export (tiny): declared I/O, onnx.checker, fp32 onnxruntime == PyTorch within 1e-4."""
from __future__ import annotations

import numpy as np
import onnx
import pytest
import torch

from quantize.bundle_writer import check_graph_io
from quantize.export import ExportError, check_stage, declare_io
from edge.contract import STAGES, max_reason_t
from quantize.stages import run_torch
from tests.tiny_stages import ort_run

ATOL = 1e-4


def _assert_close(stage, st, feeds):
    ref = run_torch(st.modules[stage], st.specs[stage], feeds)
    out = ort_run(st.paths[stage], feeds)
    for o, spec in zip(out, st.specs[stage].outputs):
        assert o.shape == ref[spec.name].shape, (stage, spec.name)
        np.testing.assert_allclose(o, ref[spec.name], rtol=0, atol=ATOL,
                                   err_msg=f"{stage}.{spec.name}")


@pytest.mark.parametrize("stage", STAGES)
def test_stage_passes_checker_and_declares_the_table(st, stage):
    check_stage(st.paths[stage])                      # full_check: with shape inference
    graph = onnx.load(str(st.paths[stage]), load_external_data=False)
    check_graph_io(graph, st.specs[stage])
    assert graph.opset_import[0].version >= 17


@pytest.mark.parametrize("stage", STAGES)
def test_fp32_onnxruntime_matches_pytorch(st, stage):
    _assert_close(stage, st, st.feeds[stage])


@pytest.mark.parametrize("stage,T,past", [("backbone", 1, 0), ("backbone", 1, 30),
                                          ("backbone", 64, 0), ("backbone", 13, 100),
                                          ("reason", 1, 17), ("reason", 17, 0),
                                          ("reason", 5, 20)])
def test_cached_stages_match_at_every_length(st, stage, T, past):
    """T is dynamic (1..64 backbone, 1..17 reason); stale slots past past_len are ignored."""
    feeds = dict(st.feeds[stage])
    d = st.cfg.backbone.dim
    feeds["embeds"] = np.random.default_rng(T).standard_normal((1, T, d), dtype=np.float32)
    feeds["past_len"] = np.array([past], np.int64)
    _assert_close(stage, st, feeds)


def test_export_attention_is_the_reference_forward_cached(st):
    """grouped_cached_attention (the export path) == LlamaBackbone.forward_cached, and both
    == the full causal forward over [prefix ; new]."""
    llm = st.model.llm_model
    rng = np.random.default_rng(3)
    prefix = torch.from_numpy(rng.standard_normal((1, 9, st.cfg.backbone.dim), dtype=np.float32))
    new = torch.from_numpy(rng.standard_normal((1, 4, st.cfg.backbone.dim), dtype=np.float32))
    k, v = llm.empty_cache(1, st.cfg.max_seq_len)
    k.normal_(), v.normal_()                              # stale slots hold garbage
    with torch.no_grad():
        _, pk, pv = llm.forward_cached(prefix, torch.tensor([0]), k, v)
        k[:, :, :, :9], v[:, :, :, :9] = pk, pv
        ref = llm.forward_cached(new, torch.tensor([9]), k, v)
        ours = st.modules["backbone"](new, torch.tensor([9]), k, v)
        full = llm(torch.cat([prefix, new], 1))[:, 9:]
    for a, b in zip(ref, ours):
        torch.testing.assert_close(b, a, rtol=0, atol=1e-5)
    torch.testing.assert_close(ours[0], full, rtol=0, atol=1e-4)


def test_reason_stage_logits_are_the_tied_projection_of_the_last_token(st):
    feeds = st.feeds["reason"]
    assert feeds["embeds"].shape[1] == max_reason_t(st.cfg)
    head, llm = st.model.reasoning_head, st.model.llm_model
    t = {k: torch.from_numpy(v) for k, v in feeds.items()}
    with torch.no_grad():
        hidden, _, _ = head.forward_cached(t["embeds"], t["past_len"], t["past_key"],
                                           t["past_value"])
        want = llm.lm_logits(hidden[0, -1])
    got = ort_run(st.paths["reason"], feeds)[0][0]
    np.testing.assert_allclose(got, want.numpy(), rtol=0, atol=ATOL * max(1, float(want.abs().max())))


def test_declare_io_refuses_a_graph_that_contradicts_the_table(st):
    graph = onnx.load(str(st.paths["plan_heads"]), load_external_data=False)
    graph.graph.input[0].type.tensor_type.shape.dim[1].dim_value = 7      # D is 64
    with pytest.raises(ExportError, match="plan_heads: input hidden dim 1 is 7"):
        declare_io(graph, st.specs["plan_heads"])
    graph = onnx.load(str(st.paths["plan_heads"]), load_external_data=False)
    graph.graph.output[0].name = "wp"
    with pytest.raises(ExportError, match="outputs"):
        declare_io(graph, st.specs["plan_heads"])


def test_vision_attention_is_fused_and_nothing_masked_is(st):
    """quantize.fuse: the vision transformer's unmasked attentions (1 encoder self, 3 x
    decoder self + cross) become MultiHeadAttention; the Q-Former's masked ones and the
    cached decoders' stay decomposed (their masks are not that pattern)."""
    from edge.config import TINY
    v = TINY.vision
    want = v.enc_layers + 2 * v.dec_layers
    for stage in STAGES:
        g = onnx.load(str(st.paths[stage]), load_external_data=False)
        mha = [n for n in g.graph.node if n.op_type == "MultiHeadAttention"]
        props = {p.key: p.value for p in g.metadata_props}
        if stage == "encoder":
            assert len(mha) == want and all(n.domain == "com.microsoft" for n in mha)
            assert {a.i for n in mha for a in n.attribute if a.name == "num_heads"} == {v.n_heads}
            assert props["dsdrive.fused_attention"] == str(want)
            left = [n.name for n in g.graph.node if n.op_type == "Softmax"]
            assert left and all("Qformer" in n for n in left)
        else:
            assert not mha and "dsdrive.fused_attention" not in props, stage


def test_encoder_batchnorm_is_folded_into_its_convolutions(st):
    """quantize.fold at export: no BatchNormalization reads a Conv's output any more (the
    int8 passes see folded weights); those behind a ReLU (PointPillars) stay."""
    g = onnx.load(str(st.paths["encoder"]), load_external_data=False)
    producer = {o: n.op_type for n in g.graph.node for o in n.output}
    behind = [producer.get(n.input[0]) for n in g.graph.node if n.op_type == "BatchNormalization"]
    props = {p.key: p.value for p in g.metadata_props}
    assert "Conv" not in behind and int(props["dsdrive.folded_batchnorm"]) > 0
    assert set(behind) <= {"Relu"}
