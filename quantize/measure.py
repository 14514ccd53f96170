"""Measurements behind the default precision mix: size, time and accuracy per variant.

    python -m quantize.measure [--preset smol] [--json FILE]

Exports the fp32 stages once, runs the PyTorch reference once over the evaluation frames,
then for each variant quantizes what it needs, times every stage in onnxruntime and
builds the accuracy report. Variants: the named mixes fp32, int8, int4 of
quantize.precision (int4's backbone stores SmolLM2's own Q4_1 blocks, exact: see
quantize.native); int4-rtn: the int4 mix with its backbone re-quantized round to nearest
(K permuted), the number to expect from weights that were never 4-bit; and int4-aligned:
int4-rtn without its K permutation, so its blocks of 32 coincide with the checkpoint's.
"Aligned" can mislead both ways: float zero points (HQQ) re-find the source grid almost
exactly, while onnxruntime's integer zero points cannot sit on Q4_1's per-block offsets
and turn them into one bias per block.

A variant may also be a precision spec with '+' for ',' ("int8+encoder=fp32": the int8 mix
with an fp32 encoder), which tells which stage an accuracy figure comes from. An item
STAGE~REGEX keeps the weights that REGEX names (fullmatch, quantize.export's names) fp32 in
that stage's recipe ("int8+backbone~.*down_proj.*": the int8 mix, the backbone's down
projections fp32), which tells which layers an error comes from. `--weights` takes
quantize's PART=SOURCE items (the trained heads: lmdrive=FILE).
"""
from __future__ import annotations

import argparse
import json
import re
import statistics
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from edge.config import get_preset
from edge.contract import STAGES, Precision
from quantize.pipeline import (Data, QuantizeOptions, Reference, blocks_reader, build,
                               evaluate, export, fold_fuse, read_data, reference_results,
                               stage_bytes, token_tables)
from quantize.precision import (MIXES, RECIPES, CheckpointBlocks, PrecisionError,
                                QuantContext, Recipe,
                                parse_precision, quantize_stage, recipe_for)

Variant = dict[str, tuple[Precision, Recipe | None]]     # stage -> (precision, recipe or None
                                                          # for the table's)


def variants() -> dict[str, Variant]:
    mix = lambda name: {s: (p, None) for s, p in MIXES[name].items()}
    # the int4 recipes without the checkpoint's own blocks: RTN (K permuted)
    rtn = lambda stage: Recipe(tuple(p for p in RECIPES[(stage, Precision.INT4)].passes
                                     if not isinstance(p, CheckpointBlocks)))
    aligned = lambda stage: rtn(stage).with_options(permute_k=False)
    fp32_compute = lambda stage: RECIPES[(stage, Precision.INT8)].with_options(accuracy_level=1)
    return {
        "fp32": mix("fp32"),
        "int8": mix("int8"),
        "int4": mix("int4"),
        "int4-rtn": {**mix("int4"), "backbone": (Precision.INT4, rtn("backbone"))},
        "int4-aligned": {**mix("int4"), "backbone": (Precision.INT4, aligned("backbone")),
                         "reason": (Precision.INT4, aligned("reason"))},
        # the int8 mix with the backbone's and reason stage's MatMulNBits computing in fp32
        # (accuracy_level 1) instead of quantizing activations to int8 per block (4)
        "int8-fp32-compute": {**mix("int8"),
                              "backbone": (Precision.INT8, fp32_compute("backbone")),
                              "reason": (Precision.INT8, fp32_compute("reason"))},
    }


DEFAULT_VARIANTS = ("fp32", "int8", "int4", "int4-rtn")


def variant(name: str) -> Variant:
    """A named variant, or a precision spec with '+' for ',' and STAGE~REGEX items
    (PrecisionError if neither)."""
    named = variants()
    if name in named:
        return named[name]
    items = name.split("+")
    keeps = [i.partition("~") for i in items if "~" in i]
    spec = ",".join(i for i in items if "~" not in i)
    var = {s: (p, None) for s, p in parse_precision(spec).items()}
    for stage, _, regex in keeps:
        if stage not in var:
            raise PrecisionError(f"bad item {stage}~{regex!r}: STAGE one of {', '.join(STAGES)}")
        try:
            re.compile(regex)
        except re.error as e:
            raise PrecisionError(f"bad regex in {stage}~{regex!r}: {e}") from None
        prec, recipe = var[stage]
        recipe = recipe or recipe_for(stage, prec)
        if not recipe.passes:
            raise PrecisionError(f"{stage}~{regex!r}: {stage} is {prec} here, nothing to keep")
        var[stage] = (prec, Recipe(tuple(replace(p, exclude=(*p.exclude, regex))
                                         for p in recipe.passes)))
    return var


def time_stage(stage: str, path: Path, feeds: dict[str, np.ndarray], threads: int,
               reps: int) -> dict:
    """Wall ms (min, median) of one stage call after a warm-up, `threads` intra-op threads,
    in a session as the runtime opens it (runtime.stages.cpu_session)."""
    from runtime.stages import FIXED_SHAPE_STAGES, cpu_session
    s = cpu_session(path, threads, fixed_shapes=stage in FIXED_SHAPE_STAGES)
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


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    d = QuantizeOptions
    ap = argparse.ArgumentParser(prog="python -m quantize.measure",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", default=d.preset)
    ap.add_argument("--variants", default=",".join(DEFAULT_VARIANTS),
                    help="names, or precision specs with '+' for ',' (int8+encoder=fp32)")
    ap.add_argument("--weights", action="append", default=[], metavar="PART=SOURCE",
                    help="as quantize's; the preset's default weights with none")
    ap.add_argument("--eval-instructions", type=int, default=d.eval_episodes)
    ap.add_argument("--eval-frames", type=int, default=d.eval_frames)
    ap.add_argument("--calib-frames", type=int, default=d.calib_frames)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", metavar="FILE")
    ap.add_argument("--work", metavar="DIR", default=None)
    return ap.parse_args(argv)


class Builds:
    """Quantized stage graphs under `work`, each (stage, precision, recipe) built once."""

    def __init__(self, work: Path, fp32: dict[str, Path], data: Data, log, blocks=None):
        self.work, self.fp32, self.data, self.log = work, fp32, data, log
        self.blocks = blocks                                   # pipeline.blocks_reader's
        self.built: dict[tuple, tuple[Path, float]] = {}      # key -> (path, seconds)

    def path(self, stage: str, prec: Precision, recipe: Recipe | None) -> tuple[Path, float]:
        key = (stage, prec, repr(recipe))
        if key not in self.built:
            dst = self.work / f"{stage}-{prec}-{len(self.built)}" / self.fp32[stage].name
            dst.parent.mkdir(parents=True)
            t = time.perf_counter()
            ctx = QuantContext(calibration=lambda: iter(self.data.calib), workdir=self.work,
                               checkpoint_blocks=self.blocks)
            quantize_stage(stage, prec, self.fp32[stage], dst, ctx, recipe=recipe)
            self.built[key] = dst, time.perf_counter() - t
            self.log(f"quantize {stage} {prec}: {self.built[key][1]:.1f} s")
        return self.built[key]


def measure_variant(name: str, var: Variant, ref: Reference, data: Data, ref_results,
                    builds: Builds, args, log) -> dict:
    """Sizes, quantization and stage times, and the accuracy report of one variant."""
    made = {s: builds.path(s, p, r) for s, (p, r) in var.items()}
    paths = {s: path for s, (path, _) in made.items()}
    precision = {s: p for s, (p, _) in var.items()}
    t = time.perf_counter()
    rep = evaluate(ref, data, ref_results, paths, precision, QuantizeOptions.reason_tokens,
                   label=name)
    log(f"evaluate {name}: {time.perf_counter() - t:.1f} s")
    table = token_tables(ref.model, precision)[1]
    return {"precision": precision,
            "bytes": {s: stage_bytes(paths[s]) for s in STAGES},
            "embeddings_bytes": int(table.nbytes),
            "quantize_s": {s: seconds for s, (_, seconds) in made.items()},
            "times": {k: time_stage(s, paths[s], f, args.threads, args.reps)
                      for k, (s, f) in timing_feeds(data.feeds).items()},
            "accuracy": rep}


def main(argv: list[str] | None = None) -> int:
    import tempfile
    from quantize.report import format_reports
    args = parse_args(argv)
    log = lambda m: print(m, file=sys.stderr, flush=True)
    t0 = time.perf_counter()
    cfg = get_preset(args.preset)
    try:                                    # PrecisionError or a bad --weights item
        variant_of = {name: variant(name) for name in args.variants.split(",")}
        weights = weights_of(cfg, args.weights)
    except ValueError as e:
        print(f"measure: {e}", file=sys.stderr)
        return 2
    ref = build(cfg, weights)
    data = read_data(ref, args.calib_frames, args.eval_instructions, args.eval_frames)
    work = Path(args.work or tempfile.mkdtemp(prefix="dsdrive-measure-"))
    fp32 = {}
    for n in STAGES:
        t = time.perf_counter()
        raw = export(n, ref, data, work / "export" / f"{n}.onnx", QuantizeOptions.exporter)
        fp32[n] = fold_fuse(n, ref.cfg, raw, data, work / "fp32" / f"{n}.onnx").path
        log(f"export {n}: {time.perf_counter() - t:.1f} s")
    t = time.perf_counter()
    ref_results = reference_results(ref, data, QuantizeOptions.reason_tokens)
    log(f"reference: {time.perf_counter() - t:.1f} s")
    builds = Builds(work, fp32, data, log, blocks_reader(ref))
    results = {name: measure_variant(name, var, ref, data, ref_results, builds, args, log)
               for name, var in variant_of.items()}
    print(format_tables(results, ref.cfg.name, args.threads))
    print()
    print(format_reports({k: v["accuracy"] for k, v in results.items()}))
    log(f"total {time.perf_counter() - t0:.0f} s")
    if args.json:
        Path(args.json).write_text(json.dumps({"preset": ref.cfg.name, "weights": ref.provenance,
                                               "results": results}, indent=2, default=float))
    return 0


def weights_of(cfg, items: list[str]):
    """--weights items on top of the preset's default weights (None: the default)."""
    if not items:
        return None
    from edge.model.build import WeightSources, default_weights
    given = WeightSources.parse(items)
    base = default_weights(cfg)
    return replace(base, **{k: v for k, v in vars(given).items() if v is not None})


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
