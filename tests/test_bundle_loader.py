"""Bundle loading: a valid bundle loads and runs; each kind of bad bundle is refused with
one line naming what is wrong, before onnxruntime parses anything.

`make_bundle` writes a complete small bundle (TINY shapes, a 300-token vocabulary) from
hand-made ONNX graphs through the real bundle writer; other tests reuse it.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from pathlib import Path

import numpy as np
import pytest

from edge.config import TINY, with_overrides
from edge.contract import stage_specs
from runtime.bundle import BundleError, load_bundle, onnx_external_locations
from runtime.profiles import load_profile

onnx = pytest.importorskip("onnx")
from onnx import TensorProto, helper, numpy_helper  # noqa: E402

CFG = with_overrides(TINY, backbone=dataclasses.replace(TINY.backbone, vocab_size=300))


# --- a small valid bundle ----------------------------------------------------------------

def _io(spec_rows, elem):
    return [helper.make_tensor_value_info(t.name, elem[t.dtype], list(t.shape)) for t in spec_rows]


def _graph(spec, nodes, inits):
    elem = {"float32": TensorProto.FLOAT, "int64": TensorProto.INT64}
    g = helper.make_graph(nodes, spec.name, _io(spec.inputs, elem), _io(spec.outputs, elem),
                          initializer=[numpy_helper.from_array(v, k) for k, v in inits.items()])
    return helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)], ir_version=9)


def _kv_nodes(prefix, shape, hd):
    """new_key/new_value [L,1,KVH,T,hd] from the first hd features of embeds [1,T,D]."""
    L, _, kvh, _, _ = shape
    return ([helper.make_node("Slice", ["embeds", f"{prefix}zero", f"{prefix}hd", f"{prefix}ax2"], [f"{prefix}x"]),
             helper.make_node("Unsqueeze", [f"{prefix}x", f"{prefix}ax01"], [f"{prefix}x5"]),
             helper.make_node("Expand", [f"{prefix}x5", f"{prefix}kvshape"], ["new_key"]),
             helper.make_node("Neg", ["new_key"], ["new_value"])],
            {f"{prefix}zero": np.array([0], np.int64), f"{prefix}hd": np.array([hd], np.int64),
             f"{prefix}ax2": np.array([2], np.int64), f"{prefix}ax01": np.array([0, 1], np.int64),
             f"{prefix}kvshape": np.array([L, 1, kvh, 1, 1], np.int64)})


def stage_graphs(cfg=CFG, seed=0):
    specs = stage_specs(cfg)
    rng = np.random.default_rng(seed)
    d, v = cfg.backbone.dim, cfg.backbone.vocab_size
    f32 = lambda *s: (rng.standard_normal(s) * 0.3).astype(np.float32)

    enc = _graph(specs["encoder"], [
        helper.make_node("ReduceMean", ["front"], ["m"], keepdims=0),
        helper.make_node("ReduceSum", ["speed"], ["s"], keepdims=0),
        helper.make_node("Mul", ["w1", "m"], ["a"]), helper.make_node("Mul", ["w2", "s"], ["b"]),
        helper.make_node("Add", ["a", "b"], ["c"]), helper.make_node("Tanh", ["c"], ["frame_tokens"]),
    ], {"w1": f32(1, 4, d), "w2": f32(1, 4, d)})

    bb_shape = specs["backbone"].inputs[2].shape
    kv, kv_init = _kv_nodes("k", bb_shape, bb_shape[4])
    backbone = _graph(specs["backbone"], [
        helper.make_node("Cast", ["past_len"], ["pf"], to=TensorProto.FLOAT),
        helper.make_node("Mul", ["pf", "eps"], ["pe"]),
        helper.make_node("Add", ["embeds", "pe"], ["e2"]),
        helper.make_node("Tanh", ["e2"], ["hidden"]), *kv,
    ], {"eps": np.array([1e-3], np.float32), **kv_init})

    plan = _graph(specs["plan_heads"], [
        helper.make_node("MatMul", ["hidden", "w_wp"], ["wp"]),
        helper.make_node("Reshape", ["wp", "wp_shape"], ["waypoints"]),
        helper.make_node("MatMul", ["hidden", "w_end"], ["el"]),
        helper.make_node("Add", ["el", "b_end"], ["end_logits"]),
    ], {"w_wp": f32(d, 10), "wp_shape": np.array([1, 5, 2], np.int64), "w_end": f32(d, 2),
        "b_end": np.array([0.0, -5.0], np.float32)})

    rs_shape = specs["reason"].inputs[2].shape
    kv, kv_init = _kv_nodes("r", rs_shape, rs_shape[4])
    reason = _graph(specs["reason"], [
        helper.make_node("Slice", ["embeds", "last", "big", "ax1"], ["xl"]),
        helper.make_node("Reshape", ["xl", "row"], ["x2"]),
        helper.make_node("MatMul", ["x2", "w_voc"], ["logits"]), *kv,
    ], {"last": np.array([-1], np.int64), "big": np.array([1 << 30], np.int64),
        "ax1": np.array([1], np.int64), "row": np.array([1, d], np.int64),
        "w_voc": f32(d, v) * 3, **kv_init})
    return {"encoder": enc, "backbone": backbone, "plan_heads": plan, "reason": reason}


def byte_tokenizer():
    """A byte-level tokenizer: 256 byte tokens + <s> (256) and </s> (257)."""
    from tokenizers import Tokenizer as HF
    from tokenizers import decoders, models, pre_tokenizers
    from tokenizers.pre_tokenizers import ByteLevel

    from edge.tokenizer import Tokenizer
    alphabet = ByteLevel.alphabet()
    vocab = {ch: i for i, ch in enumerate(sorted(alphabet))}
    vocab.update({"<s>": 256, "</s>": 257})
    tok = HF(models.BPE(vocab=vocab, merges=[]))
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    return Tokenizer(tok, "<s>", "</s>", None, "test")


def golden_for(graphs, cfg=CFG, seed=1):
    import onnxruntime as ort
    rng = np.random.default_rng(seed)
    out = {}
    for name, spec in stage_specs(cfg).items():
        t = 4 if name == "backbone" else 3
        feeds = {}
        for s in spec.inputs:
            shape = [t if isinstance(x, str) else x for x in s.shape]
            feeds[s.name] = (np.array([5], np.int64) if s.name == "past_len"
                             else np.zeros(shape, np.int64) if s.dtype == "int64"
                             else rng.standard_normal(shape).astype(np.float32))
        sess = ort.InferenceSession(graphs[name].SerializeToString(), providers=["CPUExecutionProvider"])
        res = sess.run(None, feeds)
        out.update({f"{name}.in.{k}": v for k, v in feeds.items()})
        out.update({f"{name}.out.{s.name}": r for s, r in zip(spec.outputs, res)})
    return out


def make_bundle(root: Path, cfg=CFG, q8: bool = False) -> Path:
    """fp32 stages; the token table fp32, or Q8_0 with q8 (tests/test_token_table.py)."""
    from edge.token_table import Q8Table
    from quantize.bundle_writer import StageArtifact, write_bundle
    graphs = stage_graphs(cfg)
    emb = (np.random.default_rng(2).standard_normal((cfg.backbone.vocab_size, cfg.backbone.dim))
           * 0.5).astype(np.float32)
    return write_bundle(Path(root), cfg=cfg,
                        stages={k: StageArtifact(g, "fp32") for k, g in graphs.items()},
                        embed_tokens=Q8Table.quantize(emb) if q8 else emb, tokenizer=byte_tokenizer(), golden=golden_for(graphs, cfg),
                        golden_tolerance={k: 1e-5 for k in graphs},
                        weights={"all": "untrained (seed 0)"}, accuracy={})


def _manifest(d: Path) -> dict:
    return json.loads((d / "manifest.json").read_text())


def _write_manifest(d: Path, m: dict) -> None:
    (d / "manifest.json").write_text(json.dumps(m))


def _rehash(d: Path, rel: str) -> None:
    m = _manifest(d)
    data = (d / rel).read_bytes()
    m["files"][rel] = {"sha256": hashlib.sha256(data).hexdigest(), "bytes": len(data)}
    _write_manifest(d, m)


def _refused(d: Path, *words: str) -> str:
    with pytest.raises(BundleError) as e:
        load_bundle(d)
    msg = str(e.value)
    assert "\n" not in msg
    for w in words:
        assert w in msg, msg
    return msg


# --- the valid bundle --------------------------------------------------------------------

def test_valid_bundle_loads(bundle_dir):
    b = load_bundle(bundle_dir)
    assert b.config == CFG
    assert list(b.stages) == ["encoder", "backbone", "plan_heads", "reason"]
    assert b.embeddings.shape == (300, CFG.backbone.dim)
    # in memory we own, read-only (a memory map of a file truncated under the loop is a SIGBUS)
    assert not isinstance(b.embeddings, np.memmap) and not b.embeddings.flags.writeable
    assert [p.name for p in b.stages["plan_heads"].data_files] == ["plan_heads.onnx.data"]
    assert b.weight_bytes > 0 and set(b.tolerance) == set(b.stages)


def test_external_locations_match_onnx(bundle_dir):
    from onnx.external_data_helper import _get_all_tensors
    for name in ("plan_heads", "reason", "encoder"):
        path = bundle_dir / f"{name}.onnx"
        model = onnx.load(str(path), load_external_data=False)
        want = [e.value for t in _get_all_tensors(model) for e in t.external_data if e.key == "location"]
        assert onnx_external_locations(path) == want


def test_stages_run_and_golden_check(bundle_dir):
    from runtime.kvcache import KVCache
    from runtime.stages import BundleStages, golden_check
    b = load_bundle(bundle_dir)
    st = BundleStages(b, load_profile("cpu-2core"))
    errs = golden_check(b, st)
    assert set(errs) == set(b.stages) and max(errs.values()) <= 1e-5
    cache = KVCache(b.stages["backbone"].input("past_key").shape)
    x = np.random.default_rng(0).standard_normal((4, CFG.backbone.dim)).astype(np.float32)
    hidden, k, v = st.backbone(x, 7, cache)
    np.testing.assert_allclose(hidden, np.tanh(x + 7e-3), atol=1e-6)
    assert k.shape == (CFG.backbone.n_layers, 1, CFG.backbone.n_kv_heads, 4, CFG.backbone.head_dim)
    np.testing.assert_array_equal(k[1, 0, 0], x[:, :CFG.backbone.head_dim])
    wp, p_end = st.plan(hidden[-1])
    assert wp.shape == (5, 2) and 0.0 <= p_end < 0.05


def test_golden_mismatch_names_the_stage(bundle_dir):
    from runtime.stages import BundleStages, golden_check
    g = dict(np.load(bundle_dir / "golden.npz"))
    g["plan_heads.out.waypoints"] = g["plan_heads.out.waypoints"] + 0.5
    np.savez(bundle_dir / "golden.npz", **g)
    _rehash(bundle_dir, "golden.npz")
    b = load_bundle(bundle_dir)
    with pytest.raises(BundleError, match=r"stage plan_heads \(waypoints\) max \|err\| 0.5"):
        golden_check(b, BundleStages(b, load_profile("cpu-2core")))


# --- refusals ----------------------------------------------------------------------------

def test_byte_flipped(bundle_dir):
    p = bundle_dir / "backbone.onnx"
    data = bytearray(p.read_bytes())
    data[len(data) // 2] ^= 0x01
    p.write_bytes(bytes(data))
    _refused(bundle_dir, "backbone.onnx", "sha256 mismatch")


def test_truncated_file(bundle_dir):
    p = bundle_dir / "plan_heads.onnx.data"
    p.write_bytes(p.read_bytes()[:100])
    _refused(bundle_dir, "plan_heads.onnx.data", "100 bytes", "truncated")


def test_truncated_onnx_even_when_rehashed(bundle_dir):
    p = bundle_dir / "encoder.onnx"
    p.write_bytes(p.read_bytes()[:-7])
    _rehash(bundle_dir, "encoder.onnx")
    _refused(bundle_dir, "encoder.onnx", "not a readable ONNX model")


def test_missing_file(bundle_dir):
    (bundle_dir / "reason.onnx").unlink()
    _refused(bundle_dir, "reason.onnx", "missing")


# manifest edit -> words in the refusal
MANIFEST_EDITS = {
    "missing stage": (lambda m: m["stages"].pop("reason"), ["missing reason"]),
    "newer version": (lambda m: m.update(version=2), ["version 2 is newer", "upgrade"]),
    "dotdot path": (lambda m: m["files"].update({"../outside.bin": {"sha256": "0" * 64,
                                                                   "bytes": 1}}),
                    ["'../outside.bin'", "leaves the bundle directory"]),
    "absolute path": (lambda m: m["stages"]["encoder"].update(file="/etc/passwd"),
                      ["'/etc/passwd'", "absolute"]),
    "table disagrees with design": (
        lambda m: m["stages"]["backbone"]["inputs"][2]["shape"].__setitem__(3, 100),
        ["stage backbone", "in the design table"]),
}


@pytest.mark.parametrize("edit", list(MANIFEST_EDITS))
def test_manifest_edit_is_refused(edit, bundle_dir):
    change, words = MANIFEST_EDITS[edit]
    m = _manifest(bundle_dir)
    change(m)
    _write_manifest(bundle_dir, m)
    _refused(bundle_dir, *words)


def test_unknown_version_and_format(bundle_dir):
    m = _manifest(bundle_dir)
    m["version"] = "1"
    _write_manifest(bundle_dir, m)
    _refused(bundle_dir, "unknown manifest version '1'")
    m["version"], m["format"] = 1, "something-else"
    _write_manifest(bundle_dir, m)
    _refused(bundle_dir, "format 'something-else'")


def test_symlink_leaving_the_directory(bundle_dir, tmp_path):
    outside = tmp_path / "elsewhere.json"
    outside.write_bytes((bundle_dir / "tokenizer.json").read_bytes())
    (bundle_dir / "tokenizer.json").unlink()
    os.symlink(outside, bundle_dir / "tokenizer.json")
    _refused(bundle_dir, "tokenizer.json", "outside the bundle directory")


def _relocate_external(bundle_dir: Path, location: str) -> None:
    path = bundle_dir / "plan_heads.onnx"
    model = onnx.load(str(path), load_external_data=False)
    for t in model.graph.initializer:
        for e in t.external_data:
            if e.key == "location":
                e.value = location
    path.write_bytes(model.SerializeToString())
    _rehash(bundle_dir, "plan_heads.onnx")


def test_external_data_outside_the_directory(bundle_dir, tmp_path):
    (tmp_path / "evil.data").write_bytes((bundle_dir / "plan_heads.onnx.data").read_bytes())
    _relocate_external(bundle_dir, "../evil.data")
    _refused(bundle_dir, "plan_heads.onnx external data", "'../evil.data'", "leaves")
    _relocate_external(bundle_dir, str(tmp_path / "evil.data"))
    _refused(bundle_dir, "absolute")


def test_external_data_not_hashed(bundle_dir):
    (bundle_dir / "unlisted.data").write_bytes((bundle_dir / "plan_heads.onnx.data").read_bytes())
    _relocate_external(bundle_dir, "unlisted.data")
    _refused(bundle_dir, "'unlisted.data'", "not listed (hashed)")


def _graph_wider(d: Path, _=None) -> None:
    """plan_heads.onnx whose input is 1 wider than the manifest (and design) say."""
    spec = stage_specs(CFG)["plan_heads"]
    w = CFG.backbone.dim + 1
    bad = dataclasses.replace(spec, inputs=(dataclasses.replace(spec.inputs[0], shape=(1, w)),))
    model = _graph(bad, [helper.make_node("MatMul", ["hidden", "w"], ["wp"]),
                         helper.make_node("Reshape", ["wp", "s"], ["waypoints"]),
                         helper.make_node("MatMul", ["hidden", "w2"], ["end_logits"])],
                   {"w": np.zeros((w, 10), np.float32), "s": np.array([1, 5, 2], np.int64),
                    "w2": np.zeros((w, 2), np.float32)})
    (d / "plan_heads.onnx").write_bytes(model.SerializeToString())
    _rehash(d, "plan_heads.onnx")


def test_graph_disagrees_with_manifest(bundle_dir):
    from runtime.stages import BundleStages
    _graph_wider(bundle_dir)
    b = load_bundle(bundle_dir)
    with pytest.raises(BundleError, match=r"plan_heads.onnx: input hidden is float32 \[1, 65\] "
                                          r"in the graph, float32 \[1, 64\] in the manifest"):
        BundleStages(b, load_profile("cpu-2core"))


def test_no_directory(tmp_path):
    _refused(tmp_path / "nothing", "no bundle directory")
    (tmp_path / "empty").mkdir()
    _refused(tmp_path / "empty", "manifest.json", "missing")


def test_inspect_bundle_prints_stages_and_precisions(bundle_dir, capsys):
    from cli.main import main
    assert main(["inspect", str(bundle_dir)]) == 0
    out = capsys.readouterr().out
    for stage in ("encoder", "backbone", "plan_heads", "reason"):
        assert stage in out
    assert "fp32" in out
    bad = bundle_dir / "manifest.json"
    bad.write_text("{")
    assert main(["inspect", str(bundle_dir)]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1
