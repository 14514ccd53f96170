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
from tests.test_bundle_loader import bundle_template, make_bundle  # noqa: F401  (fixture)


def _quantize(capsys, out) -> tuple[int, str]:
    rc = main(["quantize", "--preset", "tiny", "--precision", "int8", "--out", str(out)])
    err = capsys.readouterr().err
    return rc, err


def _one_line(err: str) -> None:
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err


def test_cli_refuses_a_directory_that_is_not_a_bundle_and_keeps_it(tmp_path, capsys, monkeypatch):
    v = tmp_path / "v"
    (v / "sub").mkdir(parents=True)
    (v / "precious.txt").write_text("x")
    monkeypatch.setattr("quantize.pipeline.build_bundle", lambda *a, **k: pytest.fail("work began"))
    rc, err = _quantize(capsys, v)
    assert rc == 2 and "is not a bundle written by dsdrive-edge" in err
    _one_line(err)
    assert (v / "precious.txt").read_text() == "x" and (v / "sub").is_dir()


def test_cli_refuses_a_home_like_directory(tmp_path, capsys, monkeypatch):
    home = tmp_path / "home"
    (home / ".config").mkdir(parents=True)
    (home / "notes.md").write_text("mine")
    monkeypatch.setattr("quantize.pipeline.build_bundle", lambda *a, **k: pytest.fail("work began"))
    rc, err = _quantize(capsys, home)
    assert rc == 2
    _one_line(err)
    assert (home / "notes.md").exists()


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
