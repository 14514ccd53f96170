"""Measurements behind the default precision mix: size, time and accuracy per variant.

    python -m quantize.measure [--preset smol] [--json FILE]

Exports the fp32 stages once, runs the PyTorch reference once over the evaluation frames,
then for each variant quantizes what it needs, times every stage in onnxruntime and
builds the accuracy report. Variants: the named mixes fp32, int8, int4 of
quantize.precision, and int4-aligned: the int4 mix without its K permutation, so its
blocks of 32 coincide with the blocks of SmolLM2's Q4_1 GGUF (the backbone's weights come
dequantized from them). "Aligned" can mislead both ways: float zero points (HQQ) re-find
the source grid almost exactly, while onnxruntime's integer zero points cannot sit on
Q4_1's per-block offsets and turn them into one bias per block. The int4 mix (permuted K)
is the number to expect from weights that were never 4-bit.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from quantize.precision import MIXES, RECIPES, QuantContext, Recipe, WeightOnly, quantize_stage
from edge.contract import STAGES


# variant -> {stage: (precision, recipe or None for the table's)}
def variants() -> dict[str, dict[str, tuple[str, Recipe | None]]]:
    mix = lambda name: {s: (p, None) for s, p in MIXES[name].items()}
    aligned = lambda stage: Recipe(tuple(replace(p, permute_k=False) if isinstance(p, WeightOnly)
                                         else p for p in RECIPES[(stage, "int4")].passes))
    return {
        "fp32": mix("fp32"),
        "int8": mix("int8"),
        "int4": mix("int4"),
        "int4-aligned": {**mix("int4"), "backbone": ("int4", aligned("backbone")),
                         "reason": ("int4", aligned("reason"))},
    }


def time_stage(path: Path, feeds: dict[str, np.ndarray], threads: int, reps: int) -> dict:
    """Wall ms (min, median) of one stage call after a warm-up, `threads` intra-op threads."""
    import onnxruntime as ort
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.log_severity_level = 3
    s = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
    s.run(None, feeds)
    wall, cpu = [], []
    for _ in range(reps):
        t, c = time.perf_counter(), time.process_time()
        s.run(None, feeds)
        wall.append((time.perf_counter() - t) * 1e3)
        cpu.append((time.process_time() - c) * 1e3)
    return {"min_ms": min(wall), "median_ms": statistics.median(wall),
            "cpu_ms_min": min(cpu)}


def timing_feeds(feeds: dict[str, dict]) -> dict[str, dict]:
    """The stage calls a planning tick and a reasoning token make."""
    bb1 = dict(feeds["backbone"], embeds=feeds["backbone"]["embeds"][:, :1].copy())
    r1 = dict(feeds["reason"], embeds=feeds["reason"]["embeds"][:, :1].copy(),
              past_len=np.array([17], np.int64))
    return {"encoder": ("encoder", feeds["encoder"]),
            "backbone T=4": ("backbone", feeds["backbone"]),
            "backbone T=1": ("backbone", bb1),
            "plan_heads": ("plan_heads", feeds["plan_heads"]),
            "reason T=1": ("reason", r1)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m quantize.measure", description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", default="smol")
    ap.add_argument("--variants", default=",".join(variants()))
    ap.add_argument("--eval-instructions", type=int, default=6)
    ap.add_argument("--eval-frames", type=int, default=8)
    ap.add_argument("--calib-frames", type=int, default=16)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", metavar="FILE")
    ap.add_argument("--work", metavar="DIR", default=None)
    args = ap.parse_args(argv)

    import tempfile

    from edge.config import get_preset
    from edge.model.build import build_model
    from quantize.export import export_stage
    from quantize.pipeline import load_tokenizer, stage_bytes
    from quantize.report import (OrtSide, TorchSide, calibration_feeds, compare, eval_data,
                                 format_reports, run_side)
    from edge.contract import stage_specs
    from quantize.stages import example_inputs, stage_modules

    log = lambda m: print(m, file=sys.stderr, flush=True)
    t0 = time.perf_counter()
    cfg = get_preset(args.preset)
    model, prov = build_model(cfg)
    tok = load_tokenizer(None, cfg)
    calib = calibration_feeds(cfg, tok, args.calib_frames)
    data = eval_data(cfg, tok, args.eval_instructions, args.eval_frames)
    first = calib[0]
    feeds = example_inputs(model, {k: v for k, v in first.items() if not k.startswith("instr")},
                           first["instruction_ids"], first["instruction_mask"], bos_id=tok.bos_id)
    specs, mods = stage_specs(cfg), stage_modules(model)
    work = Path(args.work or tempfile.mkdtemp(prefix="dsdrive-measure-"))
    fp32 = {}
    for n in STAGES:
        t = time.perf_counter()
        fp32[n] = export_stage(mods[n], specs[n], feeds[n], work / "fp32" / specs[n].file)
        log(f"export {n}: {time.perf_counter() - t:.1f} s")
    n_tok = min(64, cfg.reasoning.max_new_tokens)
    t = time.perf_counter()
    ref = run_side(TorchSide(model), data, n_tok)
    log(f"reference: {time.perf_counter() - t:.1f} s")
    table32 = model.llm_model.embed_tokens.weight.detach().numpy()

    built: dict[tuple, tuple[Path, float]] = {}

    def stage_path(stage: str, prec: str, recipe) -> Path:
        key = (stage, prec, repr(recipe))
        if key not in built:
            dst = work / f"{stage}-{prec}-{len(built)}" / specs[stage].file
            dst.parent.mkdir(parents=True)
            t = time.perf_counter()
            ctx = QuantContext(calibration=lambda: iter(calib), workdir=work)
            quantize_stage(stage, prec, fp32[stage], dst, ctx, recipe=recipe)
            built[key] = dst, time.perf_counter() - t
            log(f"quantize {stage} {prec}: {built[key][1]:.1f} s")
        return built[key][0]

    results = {}
    for name in args.variants.split(","):
        var = variants()[name]
        paths = {s: stage_path(s, p, r) for s, (p, r) in var.items()}
        all_fp32 = all(p == "fp32" for p, _ in var.values())
        table = table32 if all_fp32 else table32.astype(np.float16)
        t = time.perf_counter()
        side = OrtSide(paths, cfg, table, label=name)
        cand = run_side(side, data, n_tok)
        rep = compare(ref, cand, data, cfg, table32, side)
        log(f"evaluate {name}: {time.perf_counter() - t:.1f} s")
        times = {k: time_stage(paths[s], f, args.threads, args.reps)
                 for k, (s, f) in timing_feeds(feeds).items()}
        results[name] = {"precision": {s: p for s, (p, _) in var.items()},
                         "bytes": {s: stage_bytes(paths[s]) for s in STAGES},
                         "embeddings_bytes": int(table.nbytes),
                         "quantize_s": {s: built[(s, p, repr(r))][1] for s, (p, r) in var.items()},
                         "times": times, "accuracy": rep}
    print(format_tables(results, cfg.name, args.threads))
    print()
    print(format_reports({k: v["accuracy"] for k, v in results.items()}))
    log(f"total {time.perf_counter() - t0:.0f} s")
    if args.json:
        Path(args.json).write_text(json.dumps({"preset": cfg.name, "weights": prov,
                                               "results": results}, indent=2, default=float))
    return 0


def format_tables(results: dict, preset: str, threads: int) -> str:
    names = list(results)
    w = max(12, *(len(n) + 2 for n in names))
    out = [f"{preset}: stage size (MB) per variant"]
    out.append(f"{'stage':<14}" + "".join(f"{n:>{w}}" for n in names))
    for s in STAGES:
        out.append(f"{s:<14}" + "".join(
            f"{results[n]['bytes'][s] / 2**20:>{w - 6}.1f} {results[n]['precision'][s]:>5}"
            for n in names))
    out.append(f"{'embeddings':<14}" + "".join(
        f"{results[n]['embeddings_bytes'] / 2**20:>{w}.1f}" for n in names))
    out.append("")
    out.append(f"{preset}: stage time, ms (min / median of wall, {threads} threads, this host)")
    out.append(f"{'call':<14}" + "".join(f"{n:>{w + 6}}" for n in names))
    for k in next(iter(results.values()))["times"]:
        out.append(f"{k:<14}" + "".join(
            f"{results[n]['times'][k]['min_ms']:>{w - 2}.1f} /{results[n]['times'][k]['median_ms']:>6.1f}"
            for n in names))
    return "\n".join(out)


if __name__ == "__main__":
    sys.exit(main())
