"""What a bundle was built from, as one key: `quantize --reuse` skips the build when the
bundle at --out carries the same key (a `make demo` re-run takes seconds, not minutes).

The key hashes the options that shape the bundle, every weight file's bytes (sha256; the
SmolLM2 GGUF found through its package), the library versions and the source of the
packages that make and read bundles (edge, runtime, quantize): a code change rebuilds.
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, fields
from pathlib import Path

from edge.contract import sha256_file

_PACKAGES = ("edge", "runtime", "quantize")
_SKIP = ("out", "workdir")            # where it goes, not what it is


def _weight_files(weights) -> dict[str, str]:
    """{part: source or 'source sha256'} of the weight sources given (None: defaults)."""
    from edge.model.build import SMOLLM2
    out = {}
    for f in fields(weights) if weights is not None else ():
        src = getattr(weights, f.name)
        if not src:
            continue
        if src == SMOLLM2:
            from edge.weights.gguf_llama import find_smollm2_gguf
            src = str(find_smollm2_gguf())
        p = Path(src)
        out[f.name] = f"{src} {sha256_file(p)}" if p.is_file() else str(src)
    return out


def code_digest() -> str:
    """sha256 over the packages' .py files (path and bytes), in path order."""
    root = Path(__file__).resolve().parent.parent
    h = hashlib.sha256()
    for pkg in _PACKAGES:
        for p in sorted((root / pkg).rglob("*.py")):
            h.update(p.relative_to(root).as_posix().encode() + b"\0" + p.read_bytes())
    return h.hexdigest()


def build_key(opts) -> dict:
    """{'key': 16 hex digits, 'inputs': what was hashed} for quantize.pipeline's options."""
    from edge.model.build import default_weights
    from edge.config import get_preset
    from quantize.bundle_writer import versions
    weights = opts.weights if opts.weights is not None else default_weights(get_preset(opts.preset))
    options = {k: v for k, v in asdict(opts).items() if k not in _SKIP and k != "weights"}
    inputs = {"options": options, "weights": _weight_files(weights),
              "versions": versions(), "code": code_digest()}
    text = json.dumps(inputs, sort_keys=True, default=str)
    return {"key": hashlib.sha256(text.encode()).hexdigest()[:16], "inputs": inputs}
