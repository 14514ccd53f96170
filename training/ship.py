"""Write a trained checkpoint as the weights the repository ships for a preset
(edge/model/weights/<preset>-<part>.safetensors): fp16 (half the bytes; the fp32
reference then is these fp16 values), with the source's metadata and sha256.

    python -m training.ship --preset smol --part perception FILE.safetensors
    python -m training.ship --preset smol --part heads FILE.safetensors
"""
from __future__ import annotations

import argparse
import hashlib
import sys
from pathlib import Path

MAX_MB = 25                  # a shipped file; 30 MB for all of them together


def ship(preset: str, part: str, src: Path) -> Path:
    import torch
    from safetensors import safe_open
    from safetensors.torch import save_file
    from edge.files import AtomicFile
    from edge.model.build import SHIPPED
    from edge.weights.safe import read_safetensors
    state = {k: v.to(torch.float16) if v.is_floating_point() else v
             for k, v in read_safetensors(str(src)).items()}
    with safe_open(str(src), "pt") as f:
        meta = dict(f.metadata() or {})
    meta.update(source=src.name, source_sha256=hashlib.sha256(src.read_bytes()).hexdigest(),
                dtype="float16")
    dst = SHIPPED / f"{preset}-{part}.safetensors"
    dst.parent.mkdir(parents=True, exist_ok=True)
    with AtomicFile(dst) as tmp:
        save_file(state, str(tmp.path), metadata=meta)
    mb = dst.stat().st_size / 2**20
    total = sum(p.stat().st_size for p in SHIPPED.glob("*.safetensors")) / 2**20
    if mb > MAX_MB or total > 30:
        raise SystemExit(f"{dst}: {mb:.1f} MB ({total:.1f} MB shipped in all): over the "
                         f"{MAX_MB} MB / 30 MB limits")
    return dst


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", default="smol")
    ap.add_argument("--part", choices=("perception", "heads"), required=True)
    ap.add_argument("src", type=Path)
    a = ap.parse_args(argv)
    dst = ship(a.preset, a.part, a.src)
    print(f"{dst}: {dst.stat().st_size / 2**20:.1f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
