"""Bundles for bench/compare.py: built once with quantize.pipeline.build_bundle into a cache
dir, reused when the manifest there says the same preset and precisions.

    python bench/compare_bundles.py --preset smol --mixes int8 int8@orin int4 fp32
"""
from __future__ import annotations

import argparse
import json
import sys
import time
import traceback
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
OUT = ROOT / "bench" / "out"


# "<preset>-<n>L": the preset with only n backbone layers, for presets whose full build does
# not fit this host (llama-1b: ~5 GB fp32, the export holds it twice next to the model).
# Everything else (encoder, reasoning head, the 128256-row token table, the KV layout per
# layer) is the preset's own; compare.py scales the backbone's time and weights by layers.
SHALLOW = {"llama-1b-2L": ("llama-1b", 2)}


def register_shallow() -> None:
    """Add the SHALLOW configs to edge.config.PRESETS in this process (get_preset reads it)."""
    import dataclasses

    from edge import config
    for name, (base, layers) in SHALLOW.items():
        cfg = config.get_preset(base)
        config.PRESETS[name] = dataclasses.replace(
            cfg, name=name, backbone=dataclasses.replace(cfg.backbone, n_layers=layers))


def _tolerate_overflowing_perplexity() -> None:
    """Workaround: quantize.report.compare takes math.exp of the mean NLL, which overflows
    (OverflowError) for random-weight llama-1b (NLL > 709 with a 128256-token vocabulary),
    failing the whole build after the export. Here exp saturates to inf instead; the report
    is not the bench's concern. (Bug reported, quantize/ is not this bench's to edit.)"""
    import math
    import types

    import quantize.report as report

    def exp(x):
        try:
            return math.exp(x)
        except OverflowError:
            return math.inf
    names = {k: getattr(math, k) for k in dir(math) if not k.startswith("_")}
    report.math = types.SimpleNamespace(**{**names, "exp": exp})


def split_mix(mix: str) -> tuple[str, str]:
    """'int8@orin' -> ('int8', 'orin'); a mix without '@' is for this host's target (on
    x86: OpenVINO for the stages where it measures faster, edge.targets)."""
    from edge.targets import host_target
    name, _, target = mix.partition("@")
    return name, target or host_target()


def bundle_dir(preset: str, mix: str) -> Path:
    return OUT / "bundles" / f"{preset}-{mix.replace('@', '-')}"


def cached(preset: str, mix: str) -> Path | None:
    """The cached bundle if its manifest matches preset, target and the mix's precisions
    (an OpenVINO encoder is fp32 whatever the mix asked), else None."""
    from quantize.precision import MIXES
    d = bundle_dir(preset, mix)
    try:
        m = json.loads((d / "manifest.json").read_text())
    except (OSError, ValueError):
        return None
    name, target = split_mix(mix)
    want = dict(MIXES[name])
    got = {s: e.get("precision") for s, e in m.get("stages", {}).items()}
    if m.get("stages", {}).get("encoder", {}).get("backend") == "openvino":
        want["encoder"] = "fp32"
    same = m.get("preset") == preset and m.get("target", {}).get("name") == target
    return d if same and got == want else None


def build(preset: str, mix: str, log=print) -> dict:
    """Build (or reuse) one bundle; returns {dir, reused, wall_s, timings, error}."""
    from quantize.pipeline import QuantizeOptions, build_bundle
    from quantize.precision import MIXES
    register_shallow()
    _tolerate_overflowing_perplexity()
    hit = cached(preset, mix)
    if hit is not None:
        return {"dir": str(hit), "reused": True}
    d = bundle_dir(preset, mix)
    d.parent.mkdir(parents=True, exist_ok=True)
    # The smallest accuracy evaluation the options allow: accuracy is not the bench's job.
    name, target = split_mix(mix)
    opts = QuantizeOptions(preset=preset, precision=dict(MIXES[name]), out=d, eval_episodes=1,
                           eval_frames=1, calib_frames=2, reason_tokens=1, target=target)
    t0 = time.perf_counter()
    say = lambda kind, msg: log(f"  [{preset}-{mix}] {kind}: {msg}") if kind != "status" else None
    try:
        res = build_bundle(opts, say)
    except Exception as e:
        return {"dir": str(d), "reused": False, "wall_s": time.perf_counter() - t0,
                "error": f"{type(e).__name__}: {e}", "trace": traceback.format_exc(limit=3)}
    return {"dir": str(d), "reused": False, "wall_s": time.perf_counter() - t0,
            "timings": res.timings}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="smol")
    ap.add_argument("--mixes", nargs="+", default=["int8", "int4", "fp32"])
    args = ap.parse_args()
    for mix in args.mixes:
        r = build(args.preset, mix, log=lambda m: print(m, flush=True))
        print(json.dumps({"mix": mix, **{k: v for k, v in r.items() if k != "trace"}}), flush=True)
        if "trace" in r:
            print(r["trace"], flush=True)
        log = OUT / f"build-{args.preset}.jsonl"
        with open(log, "a") as f:
            f.write(json.dumps({"mix": mix, **r}) + "\n")


if __name__ == "__main__":
    main()
