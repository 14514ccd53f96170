"""`quantize --out`: nothing that is not a bundle of ours is deleted or overwritten (issue 12.1).

The CLI refuses a bad --out before any work (exit 2, one line); the writer builds the new
bundle beside the old one and swaps it in with renames.
"""
from __future__ import annotations

import os
from pathlib import Path

import pytest

from cli.main import main
from quantize.bundle_writer import BundleWriteError, check_out_dir, is_our_bundle
from tests.test_bundle_loader import make_bundle


def _quantize(capsys, out) -> tuple[int, str]:
    rc = main(["quantize", "--preset", "tiny", "--precision", "int8", "--out", str(out)])
    err = capsys.readouterr().err
    return rc, err


def _one_line(err: str) -> None:
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err


@pytest.mark.parametrize("name, sub, file, text, words", [
    ("v", "sub", "precious.txt", "x", "is not a bundle written by dsdrive-edge"),
    ("home", ".config", "notes.md", "mine", ""),
], ids=["not a bundle", "home-like"])
def test_cli_refuses_a_directory_that_is_not_a_bundle_and_keeps_it(name, sub, file, text, words,
                                                                   tmp_path, capsys, monkeypatch):
    v = tmp_path / name
    (v / sub).mkdir(parents=True)
    (v / file).write_text(text)
    monkeypatch.setattr("quantize.pipeline.build_bundle", lambda *a, **k: pytest.fail("work began"))
    rc, err = _quantize(capsys, v)
    assert rc == 2 and words in err
    _one_line(err)
    assert (v / file).read_text() == text and (v / sub).is_dir()


@pytest.mark.parametrize("case", ["a file", "under a file", "unwritable"])
def test_cli_refuses_a_file_or_an_unwritable_place_before_work(case, tmp_path, capsys, monkeypatch):
    f = tmp_path / "f.txt"
    f.write_text("keep")
    out = {"a file": f, "under a file": f / "sub", "unwritable": Path("/proc/dsdrive-bundle")}[case]
    monkeypatch.setattr("quantize.pipeline.build_bundle", lambda *a, **k: pytest.fail("work began"))
    rc, err = _quantize(capsys, out)
    assert rc == 2, err
    _one_line(err)
    assert err.startswith("dsdrive-edge quantize: --out")
    assert f.read_text() == "keep"


def test_cli_refuses_a_non_finite_max_waypoint_error(tmp_path, capsys):
    for bad in ("nan", "inf", "-1", "1e9"):
        rc = main(["quantize", "--preset", "tiny", "--out", str(tmp_path / "b"),
                   "--max-waypoint-error", bad])
        err = capsys.readouterr().err
        assert rc == 2 and "--max-waypoint-error" in err, (bad, err)
        _one_line(err)


def _no_leftovers(parent: Path) -> None:
    assert not [p.name for p in parent.iterdir() if p.name.startswith(".")]


@pytest.fixture
def writer_env(monkeypatch):
    monkeypatch.setattr("quantize.bundle_writer.versions", lambda: {"torch": "n/a"})


def test_writer_replaces_its_own_bundle_by_rename(writer_env, tmp_path):
    out = make_bundle(tmp_path / "b")
    inode = os.stat(out).st_ino
    make_bundle(out)
    assert is_our_bundle(out)
    assert os.stat(out).st_ino != inode               # a new directory, swapped in
    assert out.stat().st_mode & 0o755 == 0o755         # readable by others, as mkdir makes it
    _no_leftovers(tmp_path)


def test_writer_refuses_a_bundle_holding_a_users_file(writer_env, tmp_path):
    out = make_bundle(tmp_path / "b")
    (out / "my-notes.txt").write_text("mine")
    with pytest.raises(BundleWriteError, match="not a bundle written by dsdrive-edge"):
        make_bundle(out)
    assert (out / "my-notes.txt").read_text() == "mine"
    _no_leftovers(tmp_path)


def test_writer_refuses_other_directories_and_takes_empty_ones(writer_env, tmp_path):
    other = tmp_path / "other"
    other.mkdir()
    (other / "x").write_text("x")
    with pytest.raises(BundleWriteError):
        make_bundle(other)
    assert (other / "x").read_text() == "x"
    empty = tmp_path / "empty"
    empty.mkdir()
    assert is_our_bundle(make_bundle(empty))
    _no_leftovers(tmp_path)


def test_a_failed_write_keeps_the_old_bundle(writer_env, tmp_path, monkeypatch):
    out = make_bundle(tmp_path / "b")
    before = sorted(p.name for p in out.iterdir())

    def boom(*a, **k):
        raise OSError(28, "No space left on device")
    monkeypatch.setattr("quantize.bundle_writer.np.savez_compressed", boom)
    with pytest.raises(OSError):
        make_bundle(out)
    assert sorted(p.name for p in out.iterdir()) == before and is_our_bundle(out)
    _no_leftovers(tmp_path)


def test_check_out_dir_refuses_a_symlink(tmp_path):
    real = tmp_path / "real"
    real.mkdir()
    (tmp_path / "link").symlink_to(real)
    with pytest.raises(BundleWriteError, match="symlink"):
        check_out_dir(tmp_path / "link")


def test_cli_refuses_frame_counts_past_the_bound(tmp_path, capsys):
    rc = main(["quantize", "--preset", "tiny", "--out", str(tmp_path / "b"),
               "--calib-frames", "100000000"])
    err = capsys.readouterr().err
    assert rc == 2 and "--calib-frames must be at most 10000, got 100000000" in err
    _one_line(err)


# ----------------------------------------------------------------------------- --workdir

def _quantize_with_workdir(capsys, out, workdir, *extra) -> tuple[int, str]:
    rc = main(["quantize", "--preset", "tiny", "--precision", "int8", "--out", str(out),
               "--workdir", str(workdir), *extra])
    return rc, capsys.readouterr().err


def test_cli_refuses_a_workdir_that_is_not_ours_and_keeps_it(tmp_path, capsys, monkeypatch):
    w = tmp_path / "w"
    (w / "fp32").mkdir(parents=True)
    (w / "fp32" / "notes.txt").write_text("mine")
    monkeypatch.setattr("quantize.pipeline.build_bundle", lambda *a, **k: pytest.fail("work began"))
    rc, err = _quantize_with_workdir(capsys, tmp_path / "b", w)
    assert rc == 2 and err.startswith(f"dsdrive-edge quantize: --workdir {w}: exists and is "
                                      f"not a work directory written by dsdrive-edge"), err
    _one_line(err)
    assert (w / "fp32" / "notes.txt").read_text() == "mine"
    assert not (tmp_path / "b").exists()


@pytest.mark.parametrize("case", ["same", "inside out", "holds out", "a file"])
def test_cli_refuses_a_workdir_overlapping_out_or_a_file(case, tmp_path, capsys, monkeypatch):
    f = tmp_path / "f.txt"
    f.write_text("keep")
    b, d = tmp_path / "b", tmp_path / "d"
    out, workdir = {"same": (b, b), "inside out": (b, b / "work"), "holds out": (d / "b", d),
                    "a file": (b, f)}[case]
    monkeypatch.setattr("quantize.pipeline.build_bundle", lambda *a, **k: pytest.fail("work began"))
    rc, err = _quantize_with_workdir(capsys, out, workdir)
    assert rc == 2 and err.startswith("dsdrive-edge quantize: --workdir"), err
    _one_line(err)
    assert f.read_text() == "keep"


def test_a_workdir_of_ours_is_reused_and_only_our_outputs_removed(tmp_path):
    from quantize.workdir import MARKER, Workdir, WorkdirError, check_workdir, is_our_workdir
    root = tmp_path / "w"
    with Workdir.open(root, "tiny") as work:
        work.graph("fp32", "encoder.onnx").write_bytes(b"old graph")
        work.save_report({"waypoint_error_m": 1.0})
        scratch = work.scratch
    assert not scratch.exists()                       # the quantizer's scratch never stays
    assert is_our_workdir(root) and (root / MARKER).is_file()
    check_workdir(root)                               # ours: accepted again
    with Workdir.open(root, "tiny"):
        pass
    assert not (root / "fp32").exists() and not (root / "report.json").exists()
    (root / "fused").mkdir()
    (root / "fused" / "encoder.onnx.bak").write_text("a user's copy")
    assert not is_our_workdir(root)
    with pytest.raises(WorkdirError, match="not a work directory written by dsdrive-edge"):
        Workdir.open(root, "tiny")
    assert (root / "fused" / "encoder.onnx.bak").read_text() == "a user's copy"
    with Workdir.open(None, "tiny") as temp:          # no --workdir: a temporary one
        assert temp.root.is_dir()
    assert not temp.root.exists()


def test_workdir_keeps_every_stage_output_when_a_stage_fails(tmp_path, capsys):
    """The accuracy bound fails after evaluate: no bundle, but every stage's output stays
    in the workdir, and the error says where."""
    import json

    import onnx
    from edge.contract import STAGES
    out, work = tmp_path / "b", tmp_path / "work"
    rc, err = _quantize_with_workdir(capsys, out, work, "--eval-instructions", "1",
                                     "--eval-frames", "1", "--calib-frames", "1",
                                     "--max-waypoint-error", "0", "--quiet")
    last = err.strip().splitlines()[-1]
    assert rc == 1 and "exceeds --max-waypoint-error 0 m" in last and str(work) in last, err
    assert not out.exists()
    for kind in ("fp32", "fused", "quantized"):
        assert sorted(p.name for p in (work / kind).glob("*.onnx")) == sorted(
            f"{s}.onnx" for s in STAGES), kind
    meta = lambda kind: {p.key: p.value for p in onnx.load(
        str(work / kind / "encoder.onnx"), load_external_data=False).metadata_props}
    assert "dsdrive.folded_batchnorm" not in meta("fp32")      # as exported
    assert int(meta("fused")["dsdrive.folded_batchnorm"]) > 0  # folded and fused
    quantized = onnx.load(str(work / "quantized" / "backbone.onnx"), load_external_data=False)
    assert any(n.op_type == "MatMulNBits" for n in quantized.graph.node)
    report = json.loads((work / "report.json").read_text())
    assert report["precision"]["backbone"] == "int8" and report["waypoint_error_m"]["all"]["p99"] > 0
    assert set(report["fp32_stage_parity_max_abs"]) == set(STAGES)
    assert not [p for p in tmp_path.iterdir() if p.name not in ("b", "work")]
