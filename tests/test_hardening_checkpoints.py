"""Hardening matrix, row 3: hostile and damaged checkpoints (docs/hardening.md).

The readers of edge/weights (export side, torch allowed). Expected: a CheckpointError whose
message is one line naming the file; a pickle that would run code when unpickled never
runs it (its marker file is never created).
"""
from __future__ import annotations

import json
import os
import pickle
import struct
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from edge.weights.checkpoint import CheckpointError, read_torch_checkpoint  # noqa: E402
from tests.hardening_helpers import OpenFile  # noqa: E402


class System:
    """Unpickling runs a shell command through os.system."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def _one_line(e: pytest.ExceptionInfo, path: Path, *words: str) -> str:
    msg = str(e.value)
    assert "\n" not in msg and str(path) in msg, msg
    for w in words:
        assert w in msg, msg
    return msg


# --- a pickle that would run code -------------------------------------------------------

@pytest.mark.parametrize("payload", [OpenFile, System])
@pytest.mark.parametrize("container", ["raw pickle", "torch.save zip"])
def test_code_carrying_pickle_is_refused_without_running(payload, container, tmp_path):
    marker = tmp_path / "PWNED"
    path = tmp_path / "vision-encoder-r50.pth.tar"
    evil = {"state_dict": {"weight": payload(marker)}}
    if container == "raw pickle":
        path.write_bytes(pickle.dumps(evil, protocol=2))
    else:
        torch.save(evil, path)
    with pytest.raises(CheckpointError) as e:
        read_torch_checkpoint(path, "state_dict")
    _one_line(e, path, "not a safe weights-only checkpoint")
    assert not marker.exists()


def test_code_carrying_pickle_through_the_vision_loader(tmp_path):
    from edge.weights.vision_ckpt import load_vision_encoder
    marker = tmp_path / "PWNED"
    path = tmp_path / "vision-encoder-r50.pth.tar"
    torch.save({"state_dict": {"rgb_backbone.conv1.weight": OpenFile(marker)}}, path)
    with pytest.raises(CheckpointError) as e:
        load_vision_encoder(torch.nn.Linear(2, 2), path)
    _one_line(e, path)
    assert not marker.exists()


def test_truncated_torch_checkpoint(tmp_path):
    path = tmp_path / "ckpt.pth"
    torch.save({"state_dict": {"w": torch.ones(64, 64)}}, path)
    path.write_bytes(path.read_bytes()[:1000])
    with pytest.raises(CheckpointError) as e:
        read_torch_checkpoint(path, "state_dict")
    _one_line(e, path, "not a safe weights-only checkpoint")


# --- safetensors ------------------------------------------------------------------------

def _safetensors(path: Path) -> int:
    from safetensors.torch import save_file
    save_file({"model.embed_tokens.weight": torch.ones(64, 32),
               "model.norm.weight": torch.ones(32)}, str(path))
    return path.stat().st_size


TRUNCATIONS = {"inside the data": lambda n: n // 2, "inside the header": lambda n: 20,
               "inside the length field": lambda n: 5, "empty": lambda n: 0}


@pytest.mark.parametrize("where", list(TRUNCATIONS))
def test_truncated_safetensors(where, tmp_path):
    from edge.weights.safe import read_safetensors
    path = tmp_path / "model.safetensors"
    n = _safetensors(path)
    path.write_bytes(path.read_bytes()[:TRUNCATIONS[where](n)])
    with pytest.raises(CheckpointError) as e:
        read_safetensors(path)
    _one_line(e, path, "unreadable safetensors")


@pytest.mark.parametrize("where", list(TRUNCATIONS))
def test_truncated_safetensors_in_an_hf_folder(where, tmp_path):
    from edge.weights.hf_llama import read_hf_llama
    path = tmp_path / "model.safetensors"
    n = _safetensors(path)
    path.write_bytes(path.read_bytes()[:TRUNCATIONS[where](n)])
    (tmp_path / "config.json").write_text(json.dumps({
        "model_type": "llama", "hidden_size": 32, "num_attention_heads": 4,
        "num_hidden_layers": 1, "intermediate_size": 64, "vocab_size": 64}))
    with pytest.raises(CheckpointError) as e:
        read_hf_llama(tmp_path)
    _one_line(e, path, "unreadable safetensors")


def test_safetensors_header_claiming_more_than_the_file(tmp_path):
    from edge.weights.safe import read_safetensors
    path = tmp_path / "model.safetensors"
    _safetensors(path)
    data = bytearray(path.read_bytes())
    data[:8] = struct.pack("<Q", 1 << 40)             # a 1 TB header
    path.write_bytes(bytes(data))
    with pytest.raises(CheckpointError) as e:
        read_safetensors(path)
    _one_line(e, path, "unreadable safetensors")


def test_hf_folder_of_another_architecture(tmp_path):
    from edge.weights.hf_llama import read_hf_llama
    _safetensors(tmp_path / "model.safetensors")
    (tmp_path / "config.json").write_text(json.dumps({"model_type": "qwen2"}))
    with pytest.raises(CheckpointError) as e:
        read_hf_llama(tmp_path)
    _one_line(e, tmp_path / "config.json", "model_type is 'qwen2', expected 'llama'")


# --- GGUF -------------------------------------------------------------------------------

def _gguf(path: Path, arch: str) -> None:
    import gguf
    w = gguf.GGUFWriter(str(path), arch)
    w.add_block_count(1)
    w.add_embedding_length(32)
    w.add_feed_forward_length(64)
    w.add_head_count(4)
    w.add_layer_norm_rms_eps(1e-5)
    w.add_tensor("token_embd.weight", np.ones((64, 32), np.float32))
    w.write_header_to_file()
    w.write_kv_data_to_file()
    w.write_tensors_to_file()
    w.close()


@pytest.mark.parametrize("arch", ["gpt2", "qwen2", "bert"])
def test_gguf_of_another_architecture(arch, tmp_path):
    from edge.weights.gguf_llama import read_gguf_llama
    path = tmp_path / f"{arch}.gguf"
    _gguf(path, arch)
    with pytest.raises(CheckpointError) as e:
        read_gguf_llama(path)
    _one_line(e, path, f"general.architecture is '{arch}', expected 'llama'")


@pytest.mark.parametrize("keep", [0, 3, 40, "half"])
def test_truncated_or_foreign_gguf(keep, tmp_path):
    from edge.weights.gguf_llama import read_gguf_llama
    path = tmp_path / "model.gguf"
    _gguf(path, "llama")
    data = path.read_bytes()
    path.write_bytes(data[:len(data) // 2] if keep == "half" else data[:keep])
    with pytest.raises(CheckpointError) as e:
        read_gguf_llama(path)
    _one_line(e, path)


def test_gguf_tokenizer_of_another_kind(tmp_path):
    """The tokenizer reader of the same file refuses a non-BPE vocabulary with one line."""
    import gguf

    from edge.tokenizer import Tokenizer, TokenizerError
    path = tmp_path / "spm.gguf"
    w = gguf.GGUFWriter(str(path), "llama")
    w.add_tokenizer_model("llama")                  # SentencePiece, not byte-level BPE
    w.add_token_list(["<unk>", "<s>", "</s>", "a"])
    w.write_header_to_file()
    w.write_kv_data_to_file()
    w.write_tensors_to_file()
    w.close()
    with pytest.raises(TokenizerError) as e:
        Tokenizer.from_gguf(path)
    _one_line(e, path, "tokenizer model 'llama' is not supported")
