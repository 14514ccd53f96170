"""Hardening round 2, issue 12 items 8-9: manifest contents that must be refused with one
line (exit 2), never a traceback, in `run`, `profile` and `inspect` (docs/hardening.md,
"Round 2"). Each row damages a copy of the small valid bundle and runs the real CLI
in-process; the rows are the issue's examples and the rest of each class.
"""
from __future__ import annotations

import io
import json
import os
import zipfile
from pathlib import Path

import numpy as np
import pytest

from cli.main import main
from tests.test_bundle_loader import _manifest, _rehash, _write_manifest

ALL = ("run", "profile", "inspect")
LOADED = ("run", "profile")          # rows refused by the golden check (inspect runs none)


def _set(fn):
    def damage(d: Path, _):
        m = _manifest(d)
        fn(m)
        _write_manifest(d, m)
    return damage


def _text(fn):
    def damage(d: Path, _):
        p = d / "manifest.json"
        p.write_text(fn(p.read_text()))
    return damage


def _deep(text: str) -> str:
    return text.rstrip()[:-1] + ', "deep": ' + "[" * 100_000 + "]" * 100_000 + "}"


def _tolerance_literal(word: str):
    return _text(lambda t: t.replace('"plan_heads": 1e-05', f'"plan_heads": {word}', 1))


def _npz_as_embeddings(d: Path, _):
    table = np.load(d / "embed_tokens.npy")
    with open(d / "embed_tokens.npy", "wb") as f:
        np.savez(f, table=table)
    _rehash(d, "embed_tokens.npy")


def _empty_embeddings(d: Path, _):
    (d / "embed_tokens.npy").write_bytes(b"")
    _rehash(d, "embed_tokens.npy")


def _golden_header_claims(d: Path, _):
    """golden.npz whose encoder.in.front member's header says 10^11 floats (373 GiB)."""
    members = dict(np.load(d / "golden.npz"))
    head = io.BytesIO()
    np.lib.format.write_array_header_2_0(head, {"descr": "<f4", "fortran_order": False,
                                                "shape": (10**11,)})
    with zipfile.ZipFile(d / "golden.npz", "w") as z:
        for k, v in members.items():
            buf = io.BytesIO()
            np.save(buf, v)
            z.writestr(f"{k}.npy", head.getvalue() + b"\0" * 64 if k == "encoder.in.front"
                       else buf.getvalue())
    _rehash(d, "golden.npz")


def _golden_not_npy_member(d: Path, _):
    members = dict(np.load(d / "golden.npz"))
    with zipfile.ZipFile(d / "golden.npz", "w") as z:
        for k, v in members.items():
            buf = io.BytesIO()
            np.save(buf, v)
            z.writestr(f"{k}.npy", b"%!PS-Adobe" if k == "plan_heads.in.hidden" else buf.getvalue())
    _rehash(d, "golden.npz")


def _flipped_plan_heads_loose_tolerance(d: Path, _):
    """Plan-head weights sign-flipped, rehashed, and a tolerance wide enough to pass them."""
    import onnx
    from onnx import numpy_helper
    p = d / "plan_heads.onnx"
    model = onnx.load(str(p))
    for t in model.graph.initializer:
        if t.name == "w_wp":
            t.CopyFrom(numpy_helper.from_array(-numpy_helper.to_array(t), t.name))
    onnx.save_model(model, str(p), save_as_external_data=True, all_tensors_to_one_file=True,
                    location="plan_heads.onnx.data", size_threshold=1024)
    _rehash(d, "plan_heads.onnx")
    _rehash(d, "plan_heads.onnx.data")
    m = _manifest(d)
    m["golden"]["tolerance"]["plan_heads"] = 100.0
    _write_manifest(d, m)


def _manifest_symlink_out(d: Path, tmp: Path):
    outside = tmp / "elsewhere.json"
    outside.write_text((d / "manifest.json").read_text())
    (d / "manifest.json").unlink()
    os.symlink(outside, d / "manifest.json")


# row -> (damage, words in the error, commands that refuse it)
ROWS = {
    "manifest nested 100000 deep": (_text(_deep), ["not valid JSON"], ALL),
    "manifest nested 40 deep": (_set(lambda m: m.update(x=json.loads("[" * 40 + "]" * 40))),
                                ["nested deeper than 32"], ALL),
    "a 5000-digit integer": (_text(lambda t: t.replace('"version": 1', '"version": ' + "9" * 5000)),
                             ["not valid JSON"], ALL),
    "quantization a list": (_set(lambda m: m["stages"]["encoder"].update(quantization=[1, 2])),
                            ["stage encoder: quantization must be an object"], ALL),
    "quantization a string": (_set(lambda m: m["stages"]["reason"].update(quantization="int8")),
                              ["stage reason: quantization must be an object"], ALL),
    "precision a number": (_set(lambda m: m["stages"]["reason"].update(precision=8)),
                           ["stage reason: precision 8 is not one of fp32, int8, int4"], ALL),
    "precision unknown": (_set(lambda m: m["stages"]["encoder"].update(precision="fp64")),
                          ["stage encoder: precision 'fp64' is not one of"], ALL),
    "I/O shape a string": (_set(lambda m: m["stages"]["plan_heads"]["inputs"][0].update(shape="1x64")),
                           ["I/O rows need name, dtype and shape"], ALL),
    "I/O rows an object": (_set(lambda m: m["stages"]["plan_heads"].update(inputs={"a": 1})),
                           ["I/O rows need name, dtype and shape"], ALL),
    "embeddings a list": (_set(lambda m: m.update(embeddings=[1])), ["embeddings must be"], ALL),
    "embeddings shape a number": (_set(lambda m: m["embeddings"].update(shape=5)),
                                  ["embed_tokens.npy: float32 [300, 64], the manifest says"], ALL),
    "token table an .npz, rehashed": (_npz_as_embeddings,
                                      ["embed_tokens.npy: not a readable .npy", "a zip (.npz)"], ALL),
    "token table 0 bytes, rehashed": (_empty_embeddings,
                                      ["embed_tokens.npy: not a readable .npy (empty"], ALL),
    "golden header claims 10^11 floats": (_golden_header_claims,
                                          ["golden.npz: stage encoder arrays unreadable",
                                           "[100000000000]", "the I/O table says"], LOADED),
    "golden member not an .npy": (_golden_not_npy_member,
                                  ["golden.npz: stage plan_heads arrays unreadable", "not .npy"],
                                  LOADED),
    "history.stride 0": (_set(lambda m: m["model"]["history"].update(stride=0)),
                         ["model.history.stride must be in [1, "], ALL),
    "backbone.n_heads 0": (_set(lambda m: m["model"]["backbone"].update(n_heads=0)),
                           ["model.backbone.n_heads must be in [1, "], ALL),
    "history.max_frames a string": (_set(lambda m: m["model"]["history"].update(max_frames="400")),
                                    ["model.history.max_frames must be an integer, got a string"], ALL),
    "backbone.dim not a multiple of n_heads": (_set(lambda m: m["model"]["backbone"].update(n_heads=3)),
                                               ["backbone.dim must be a multiple of backbone.n_heads"],
                                               ALL),
    "an unknown model field": (_set(lambda m: m["model"]["history"].update(strid=4)),
                               ["unknown key model.history.strid"], ALL),
    "model a list": (_set(lambda m: m.update(model=[1])), ["model must be an object"], ALL),
    "a lone surrogate in a value and in a key (found by the fuzz test)": (
        _set(lambda m: m["model"]["qformer"].update({"ffn_dim": "\ud800", "\udc00": 1})),
        ["model.qformer.ffn_dim is not valid Unicode text"], ALL),
    "rope_scaling a list": (_set(lambda m: m["model"]["backbone"].update(rope_scaling=[1])),
                            ["model.backbone.rope_scaling must be an object"], ALL),
    "vocab_size huge": (_set(lambda m: m["model"]["backbone"].update(vocab_size=10**12)),
                        ["model.backbone.vocab_size must be in"], ALL),
    "tolerance Infinity": (_tolerance_literal("Infinity"), ["not valid JSON", "Infinity"], ALL),
    "tolerance NaN": (_tolerance_literal("NaN"), ["not valid JSON", "NaN"], ALL),
    "tolerance 1e999": (_tolerance_literal("1e999"), ["not valid JSON", "1e999"], ALL),
    "tolerance -Infinity elsewhere": (_text(lambda t: t.replace('"version": 1', '"version": 1, "x": -Infinity')),
                                      ["not valid JSON"], ALL),
    "tolerance huge but finite": (_set(lambda m: m["golden"]["tolerance"].update(encoder=1e6)),
                                  ["golden tolerance must give a finite atol"], ALL),
    "tolerance true": (_set(lambda m: m["golden"]["tolerance"].update(encoder=True)),
                       ["golden tolerance must give a finite atol"], ALL),
    "flipped plan heads, rehashed, tolerance 100": (_flipped_plan_heads_loose_tolerance,
                                                    ["stage plan_heads tolerance 100 is over"], LOADED),
    "manifest.json a symlink out of the bundle": (_manifest_symlink_out,
                                                  ["manifest path 'manifest.json' resolves outside"],
                                                  ALL),
    "files bytes negative": (_set(lambda m: m["files"]["golden.npz"].update(bytes=-1)),
                             ["files['golden.npz'] needs bytes"], ALL),
    "files sha256 not hex": (_set(lambda m: m["files"]["golden.npz"].update(sha256="zz")),
                             ["files['golden.npz'] needs bytes"], ALL),
    "weights a list": (_set(lambda m: m.update(weights=["a"])), ["weights must be an object"], ALL),
    "accuracy a string": (_set(lambda m: m.update(accuracy="good")), ["accuracy must be an object"], ALL),
    "accuracy waypoint mean a string": (
        _set(lambda m: m.update(accuracy={"waypoint_error_m": {"all": {"mean": "x", "p99": 1, "max": 1}}})),
        ["accuracy.waypoint_error_m.all.mean must be a number"], ("inspect",)),
    "accuracy perplexity a list": (
        _set(lambda m: m.update(accuracy={"perplexity": [1, 2]})),
        ["accuracy.perplexity.text_tokens is missing"], ("inspect",)),
    "accuracy reasoning without its counts": (
        _set(lambda m: m.update(accuracy={"reasoning": {"agreement": None}})),
        ["accuracy.reasoning.answers is missing"], ("inspect",)),
}


def _cli(command: str, bundle: Path) -> list[str]:
    if command == "inspect":
        return ["inspect", str(bundle)]
    return [command, "--profile", "cpu-2core", "--bundle", str(bundle), "--ticks", "2"]


CASES = [(row, cmd) for row, (_, _, cmds) in ROWS.items() for cmd in ALL]


@pytest.mark.parametrize("row,command", CASES)
def test_manifest_damage_gives_one_line_and_exit_2(row, command, bundle_dir, tmp_path, capsys):
    damage, words, refusing = ROWS[row]
    damage(bundle_dir, tmp_path)
    rc = main(_cli(command, bundle_dir))
    out, err = capsys.readouterr()
    assert "Traceback" not in err
    if command not in refusing:             # profile: 1 when this host misses a target
        assert rc in ((0, 1) if command == "profile" else (0,)), err
        return
    assert rc == 2, (out, err)
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert err.startswith(f"dsdrive-edge {command}: ")
    for w in words:
        assert w in err, err
    assert "warm-up" not in out


def test_the_valid_bundle_inspects_and_a_writers_inf_figure_shows(bundle_dir, capsys):
    m = _manifest(bundle_dir)
    m["accuracy"] = {"perplexity": {"text_tokens": 10, "fp32": "inf", "candidate": 3.0, "ratio": "nan"}}
    _write_manifest(bundle_dir, m)
    assert main(["inspect", str(bundle_dir)]) == 0
    assert "perplexity (10 tokens): inf -> 3.000" in capsys.readouterr().out
