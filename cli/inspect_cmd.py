"""`dsdrive-edge inspect`: parameter counts per module of a preset, or a bundle's manifest."""
from __future__ import annotations

import json
import sys
from pathlib import Path

# Report rows: (label, submodule names of DSDrive).
PARTS = (
    ("vision encoder", ("visual_encoder",)),
    ("Q-Former", ("query_tokens", "ln_vision", "Qformer")),
    ("projection", ("llm_proj",)),
    ("backbone", ("llm_model",)),
    ("waypoint head", ("waypoints_predictor",)),
    ("end head", ("end_predictor",)),
    ("reasoning head", ("reasoning_head",)),
)


def count_parameters(preset: str) -> list[dict]:
    """Parameters per part, counted on the meta device (no memory allocated).

    The reasoning head's vocabulary projection is tied to the backbone's token table,
    so it is counted once, in the backbone.
    """
    import torch
    from edge.config import get_preset
    from edge.model.dsdrive import DSDrive
    cfg = get_preset(preset)
    with torch.device("meta"):
        model = DSDrive(cfg)
    rows = []
    for label, names in PARTS:
        n = 0
        for name in names:
            obj = getattr(model, name)
            n += obj.numel() if isinstance(obj, torch.nn.Parameter) else sum(
                p.numel() for p in obj.parameters())
        rows.append({"part": label, "parameters": n, "fp32_mb": n * 4 / 2**20})
    total = sum(r["parameters"] for r in rows)
    rows.append({"part": "total", "parameters": total, "fp32_mb": total * 4 / 2**20})
    return rows


def add_inspect_parser(sub) -> None:
    from cli.args import add_preset
    p = sub.add_parser("inspect", help="parameter counts of a preset, or a bundle's manifest")
    p.add_argument("bundle", nargs="?", help="bundle directory (omit to inspect --preset)")
    add_preset(p, None)
    p.add_argument("--json", action="store_true", help="machine-readable output")


def inspect_main(args) -> int:
    if args.bundle:
        from runtime.bundle import BundleError, describe_bundle, load_bundle
        try:
            bundle = load_bundle(Path(args.bundle))
            text = json.dumps(bundle.manifest, indent=2) if args.json else describe_bundle(bundle)
        except BundleError as e:
            print(f"dsdrive-edge inspect: {e}", file=sys.stderr)
            return 2
        print(text)
        return 0
    from edge.config import DEFAULT_PRESET, PRESETS
    preset = args.preset or DEFAULT_PRESET
    if preset not in PRESETS:
        print(f"dsdrive-edge inspect: unknown preset {preset!r}; known: {', '.join(PRESETS)}",
              file=sys.stderr)
        return 2
    rows = count_parameters(preset)
    if args.json:
        print(json.dumps({"preset": preset, "parts": rows}, indent=2))
        return 0
    print(f"preset {preset}")
    print(f"{'part':<16}{'parameters':>15}{'fp32 MB':>10}")
    for r in rows:
        print(f"{r['part']:<16}{r['parameters']:>15,}{r['fp32_mb']:>10.1f}")
    return 0
