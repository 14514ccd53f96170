"""The token table as Q8_0 (edge.token_table): exact for SmolLM2's own table, within half a
step elsewhere, and read back from a bundle only as the manifest says."""
from __future__ import annotations

import numpy as np
import pytest

from edge.token_table import BLOCK, Q8Table
from runtime.bundle import describe_bundle, load_bundle
from tests.test_bundle_loader import _manifest, _refused, _rehash, _write_manifest


def test_smollm2_table_is_its_checkpoint_q8_0_bit_for_bit():
    """SmolLM2's GGUF stores token_embd as Q8_0: quantizing our fp32 table (the GGUF
    dequantized) gives back the file's own int8 and fp16 bytes, and widens to fp32 exactly."""
    gguf = pytest.importorskip("gguf")
    from edge.weights.gguf_llama import find_smollm2_gguf
    t = next(t for t in gguf.GGUFReader(str(find_smollm2_gguf())).tensors
             if t.name == "token_embd.weight")
    assert t.tensor_type.name == "Q8_0"
    v, d = int(t.shape[1]), int(t.shape[0])                     # GGUF lists [D, V]
    w = gguf.dequantize(t.data, t.tensor_type).reshape(v, d).astype(np.float32)
    raw = np.frombuffer(t.data.tobytes(), np.uint8).reshape(v, d // BLOCK, 2 + BLOCK)
    table = Q8Table.quantize(w)
    assert np.array_equal(table.d, raw[:, :, :2].copy().view(np.float16)[..., 0])
    assert np.array_equal(table.q, raw[:, :, 2:].view(np.int8).reshape(v, d))
    assert np.array_equal(table.dequantize(), w)
    assert table.nbytes == v * d + v * d // BLOCK * 2           # 1.06 bytes a weight


def test_any_table_is_within_half_a_step_and_rows_match_the_whole():
    rng = np.random.default_rng(0)
    w = (rng.standard_normal((50, 96)) * rng.uniform(0.01, 3, (50, 1))).astype(np.float32)
    w[7, 32:64] = 0.0                                            # an all-zero block: d = 0
    table = Q8Table.quantize(w)
    full = table.dequantize()
    step = np.repeat(table.d.astype(np.float32), BLOCK, axis=1)
    assert np.all(np.abs(full - w) <= step / 2 * (1 + 1e-3) + 1e-12)
    assert np.all(full[7, 32:64] == 0) and table.d[7, 1] == 0
    for t in (0, 7, 49):
        assert table[t].dtype == np.float32 and np.array_equal(table[t], full[t])


def test_bad_shapes_are_refused():
    with pytest.raises(ValueError, match="multiple of 32"):
        Q8Table(np.zeros((4, 40), np.int8), np.zeros((4, 1), np.float16))
    with pytest.raises(ValueError, match="fp16 scales"):
        Q8Table(np.zeros((4, 64), np.int8), np.zeros((4, 2), np.float32))


@pytest.fixture(scope="module")
def q8_bundle(tmp_path_factory):
    """tests/test_bundle_loader.make_bundle's small bundle with its table stored as Q8_0 (the
    `bundle` fixture is the same with the fp32 table)."""
    from tests.test_bundle_loader import make_bundle
    with pytest.MonkeyPatch.context() as mp:        # versions() would import torch (3 s)
        mp.setattr("quantize.bundle_writer.versions", lambda: {"torch": "n/a"})
        return make_bundle(tmp_path_factory.mktemp("q8") / "bundle", q8=True)


@pytest.fixture
def q8_dir(q8_bundle, tmp_path):
    """A copy of `q8_bundle` for a test to change."""
    import shutil
    return shutil.copytree(q8_bundle, tmp_path / "bundle")


def test_a_q8_bundle_loads_its_table_as_written(q8_bundle, bundle):
    table = load_bundle(q8_bundle).embeddings
    assert isinstance(table, Q8Table) and not table.q.flags.writeable
    fp32 = load_bundle(bundle).embeddings                        # the same table, stored fp32
    assert np.array_equal(table.dequantize(), Q8Table.quantize(fp32).dequantize())
    e = _manifest(q8_bundle)["embeddings"]
    assert (e["dtype"], e["format"], e["block_size"], e["scales"]["dtype"]) == \
        ("int8", "Q8_0", 32, "float16")
    assert "token table Q8_0 [300, 64], 0.0 MB" in describe_bundle(load_bundle(q8_bundle))


@pytest.mark.parametrize("edit, words", [
    (lambda e: e.pop("scales"), ("Q8_0", "scales")),
    (lambda e: e.update(block_size=16), ("block_size 32",)),
    (lambda e: e.update(format="Q4_0"), ("format Q8_0",)),
    (lambda e: e["scales"].update(shape=[300, 4]), ("embed_scales.npy", "float16 [300, 2]")),
])
def test_a_manifest_that_misstates_the_table_is_refused(q8_dir, edit, words):
    m = _manifest(q8_dir)
    edit(m["embeddings"])
    _write_manifest(q8_dir, m)
    _refused(q8_dir, *words)


def test_non_finite_scales_are_refused(q8_dir):
    scales = np.load(q8_dir / "embed_scales.npy")
    scales[3, 1] = np.inf
    np.save(q8_dir / "embed_scales.npy", scales)
    _rehash(q8_dir, "embed_scales.npy")
    _refused(q8_dir, "scales", "finite")


def test_an_old_float16_table_is_refused_with_what_to_do(q8_dir, bundle):
    np.save(q8_dir / "embed_tokens.npy", load_bundle(bundle).embeddings.astype(np.float16))
    _rehash(q8_dir, "embed_tokens.npy")
    m = _manifest(q8_dir)
    m["embeddings"] = {"file": "embed_tokens.npy", "dtype": "float16", "shape": [300, 64]}
    _write_manifest(q8_dir, m)
    _refused(q8_dir, "float16 token table", "rebuild the bundle")
