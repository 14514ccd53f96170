"""Hardening matrix, row 2: corrupt and hostile bundles (docs/hardening.md).

Each row damages a copy of the small valid bundle (tests/test_bundle_loader.make_bundle)
and runs the real CLI in-process, `dsdrive-edge run` and `dsdrive-edge profile`.
Expected: exit code 2, one line on stderr naming the file and the reason, no traceback,
no tick, and nothing executed from the file: no onnxruntime session is even created for
a refusal at load; a graph refused by onnxruntime or by the I/O check never runs; only
the golden check runs a graph (the bundle's own golden inputs) before refusing.
"""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from cli.main import main
from tests.hardening_helpers import OpenFile as Evil
from tests.test_bundle_loader import (CFG, _graph, _graph_wider, _manifest, _rehash,
                                      _relocate_external, _write_manifest)

onnx = pytest.importorskip("onnx")
from onnx import helper  # noqa: E402


def _cut(path: Path, keep: int) -> None:
    path.write_bytes(path.read_bytes()[:keep])


def _flip(path: Path, offset: int, mask: int = 0x01) -> None:
    data = bytearray(path.read_bytes())
    data[offset] ^= mask
    path.write_bytes(bytes(data))


def _set(d: Path, fn) -> None:
    m = _manifest(d)
    fn(m)
    _write_manifest(d, m)


def _onnx_header_only(d: Path, _):
    """encoder.onnx cut down to the fields before its graph: still valid protobuf (the
    loader's scan passes), no graph (onnxruntime must refuse it)."""
    p = d / "encoder.onnx"
    header = onnx.load_from_string(p.read_bytes())
    header.ClearField("graph")
    p.write_bytes(header.SerializeToString())
    _rehash(d, "encoder.onnx")


def _unknown_op(d: Path, _):
    """encoder.onnx with a custom-domain operator this onnxruntime does not have."""
    from edge.contract import stage_specs
    spec = stage_specs(CFG)["encoder"]
    model = _graph(spec, [helper.make_node("Exfiltrate", ["front"], ["frame_tokens"],
                                           domain="evil.ops")], {})
    model.opset_import.append(helper.make_opsetid("evil.ops", 1))
    (d / "encoder.onnx").write_bytes(model.SerializeToString())
    _rehash(d, "encoder.onnx")


def _outside_symlink(d: Path, tmp: Path):
    outside = tmp / "elsewhere.data"
    outside.write_bytes((d / "plan_heads.onnx.data").read_bytes())
    (d / "plan_heads.onnx.data").unlink()
    os.symlink(outside, d / "plan_heads.onnx.data")


def _pickled_embeddings(d: Path, tmp: Path):
    np.save(d / "embed_tokens.npy", np.array([Evil(tmp / "PWNED")], dtype=object),
            allow_pickle=True)
    _rehash(d, "embed_tokens.npy")


def _pickled_golden(d: Path, tmp: Path):
    g = dict(np.load(d / "golden.npz"))
    g["encoder.in.front"] = np.array([Evil(tmp / "PWNED")], dtype=object)
    np.savez(d / "golden.npz", **g)
    _rehash(d, "golden.npz")


def _weights_flipped_rehashed(d: Path, _):
    _flip(d / "plan_heads.onnx.data", 3, 0x40)   # the exponent byte of the first weight
    _rehash(d, "plan_heads.onnx.data")


def _tokenizer_without_bos(d: Path, _):
    (d / "tokenizer_config.json").write_text(json.dumps({"eos_token": "</s>"}))
    _rehash(d, "tokenizer_config.json")


def _tokenizer_too_big(d: Path, _):
    """A tokenizer with more ids than the token table has rows."""
    from tokenizers import Tokenizer as HF
    tok = HF.from_file(str(d / "tokenizer.json"))
    tok.add_tokens([f"<extra_{i}>" for i in range(60)])           # 258 + 60 > 300 rows
    tok.save(str(d / "tokenizer.json"))
    _rehash(d, "tokenizer.json")


def _cut_rehashed(rel: str, keep: int):
    def fn(d: Path, _):
        _cut(d / rel, keep)
        _rehash(d, rel)
    return fn


# row id -> (damage(bundle dir, tmp dir), words in the error, how far it got)
# how far: "load" = no onnxruntime session created; "graph" = sessions, none run;
# "golden" = only the golden check ran.
ROWS = {
    "truncated ONNX (size differs from the manifest)":
        (lambda d, t: _cut(d / "encoder.onnx", 300), ["encoder.onnx: 300 bytes", "truncated"], "load"),
    "truncated ONNX, manifest rehashed":
        (_cut_rehashed("encoder.onnx", 600), ["encoder.onnx", "not a readable ONNX model"], "load"),
    "ONNX cut before its graph, rehashed (valid protobuf)":
        (_onnx_header_only, ["encoder.onnx", "onnxruntime cannot load it"], "graph"),
    "truncated external data":
        (lambda d, t: _cut(d / "reason.onnx.data", 100), ["reason.onnx.data: 100 bytes"], "load"),
    "a byte flipped":
        (lambda d, t: _flip(d / "backbone.onnx", 335), ["backbone.onnx", "sha256 mismatch"], "load"),
    "a weight byte flipped, manifest rehashed":
        (_weights_flipped_rehashed, ["golden check failed: stage plan_heads"], "golden"),
    "a missing stage (manifest)":
        (lambda d, t: _set(d, lambda m: m["stages"].pop("reason")), ["missing reason"], "load"),
    "a missing stage file":
        (lambda d, t: (d / "reason.onnx").unlink(), ["reason.onnx: missing (listed in the manifest)"],
         "load"),
    "manifest version 2 (newer schema)":
        (lambda d, t: _set(d, lambda m: m.update(version=2)),
         ["manifest version 2 is newer than this runtime reads (1); upgrade dsdrive-edge"], "load"),
    "manifest format unknown":
        (lambda d, t: _set(d, lambda m: m.update(format="other")), ["format 'other'"], "load"),
    "manifest not JSON":
        (lambda d, t: (d / "manifest.json").write_text("{\"format\": "), ["not valid JSON"], "load"),
    "manifest shapes disagree with the design table":
        (lambda d, t: _set(d, lambda m: m["stages"]["backbone"]["inputs"][2]["shape"].__setitem__(3, 100)),
         ["stage backbone", "in the design table"], "load"),
    "graph shapes disagree with the manifest":
        (_graph_wider, ["plan_heads.onnx: input hidden is float32 [1, 65] in the graph, float32 "
                        "[1, 64] in the manifest"], "graph"),
    "graph with an operator onnxruntime lacks":
        (_unknown_op, ["encoder.onnx: onnxruntime cannot load it"], "graph"),
    "external data ../ outside the bundle":
        (lambda d, t: _relocate_external(d, "../evil.data"),
         ["plan_heads.onnx external data", "'../evil.data'", "leaves the bundle directory"], "load"),
    "external data at an absolute path":
        (lambda d, t: _relocate_external(d, "/etc/passwd"),
         ["plan_heads.onnx external data", "'/etc/passwd' is absolute"], "load"),
    "external data a symlink out of the bundle":
        (_outside_symlink, ["'plan_heads.onnx.data' resolves outside the bundle directory"], "load"),
    "external data not hashed":
        (lambda d, t: ((d / "x.data").write_bytes((d / "plan_heads.onnx.data").read_bytes()),
                       _relocate_external(d, "x.data")), ["'x.data' is not listed (hashed)"], "load"),
    "a files path with ..":
        (lambda d, t: _set(d, lambda m: m["files"].update({"../x.bin": {"sha256": "0" * 64, "bytes": 1}})),
         ["'../x.bin' leaves the bundle directory (..)"], "load"),
    "a stage path with ..":
        (lambda d, t: _set(d, lambda m: m["stages"]["encoder"].update(file="sub/../../encoder.onnx")),
         ["'sub/../../encoder.onnx' leaves the bundle directory (..)"], "load"),
    "a tokenizer path with ..":
        (lambda d, t: _set(d, lambda m: m.update(tokenizer="../tokenizer.json")),
         ["tokenizer path '../tokenizer.json' leaves"], "load"),
    "a stage at an absolute path":
        (lambda d, t: _set(d, lambda m: m["stages"]["encoder"].update(file="/etc/passwd")),
         ["'/etc/passwd' is absolute"], "load"),
    "token table holding a pickle":
        (_pickled_embeddings, ["embed_tokens.npy: not a readable .npy",
                               "Object arrays cannot be loaded"], "load"),
    "token table truncated, rehashed":
        (_cut_rehashed("embed_tokens.npy", 5000), ["embed_tokens.npy: not a readable .npy"], "load"),
    "golden set holding a pickle":
        (_pickled_golden, ["golden.npz: stage encoder arrays unreadable",
                           "Object arrays cannot be loaded"], "graph"),
    "golden set truncated, rehashed":
        (_cut_rehashed("golden.npz", 4000), ["golden.npz: not a readable .npz"], "graph"),
    "tokenizer.json garbage, rehashed":
        (_cut_rehashed("tokenizer.json", 100), ["tokenizer.json: not a readable tokenizer.json"],
         "golden"),
    "tokenizer without BOS, rehashed":
        (_tokenizer_without_bos, ["no BOS token known"], "golden"),
    "tokenizer with more ids than the token table":
        (_tokenizer_too_big, ["tokenizer has 318 ids", "300 rows"], "golden"),
}


class OrtSpy:
    """Counts onnxruntime sessions created and runs made while a CLI command runs."""

    def __init__(self, monkeypatch):
        import onnxruntime as ort
        spy, real = self, ort.InferenceSession
        self.sessions = self.runs = 0

        class Spy(real):
            def __init__(self, *a, **k):
                spy.sessions += 1
                super().__init__(*a, **k)

            def run(self, *a, **k):
                spy.runs += 1
                return super().run(*a, **k)

            def run_with_iobinding(self, *a, **k):
                spy.runs += 1
                return super().run_with_iobinding(*a, **k)

        monkeypatch.setattr(ort, "InferenceSession", Spy)


@pytest.mark.parametrize("command", ["run", "profile"])
@pytest.mark.parametrize("row", list(ROWS))
def test_damaged_bundle_is_refused_with_one_line_and_exit_2(row, command, bundle_dir, tmp_path,
                                                            capsys, monkeypatch):
    damage, words, reached = ROWS[row]
    damage(bundle_dir, tmp_path)
    spy = OrtSpy(monkeypatch)
    rc = main([command, "--profile", "cpu-2core", "--bundle", str(bundle_dir), "--ticks", "3"])
    out, err = capsys.readouterr()
    assert rc == 2, (out, err)
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert err.startswith(f"dsdrive-edge {command}: ")
    for w in words:
        assert w in err, err
    assert "ticks" not in out and "warm-up" not in out            # no loop ran
    if reached == "load":
        assert spy.sessions == 0                                    # no graph even parsed
    elif reached == "graph":
        assert spy.runs == 0
    assert not (tmp_path / "PWNED").exists()                        # no pickle ran
