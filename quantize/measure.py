"""Measurements behind the default precision mix: size, time and accuracy per variant.

    python bench/quantize_variants.py [--preset smol] [--json FILE]   (its command line)

Exports the fp32 stages once, runs the PyTorch reference once over the evaluation frames,
then for each variant quantizes what it needs, times every stage in onnxruntime and
builds the accuracy report. Variants: the named mixes fp32, int8, int4 of
quantize.precision (int4's backbone stores SmolLM2's own Q4_1 blocks, exact: see
quantize.native); int4-rtn: the int4 mix with its backbone re-quantized round to nearest
(K permuted), the number to expect from weights that were never 4-bit; int4-gptq: the
same, calibrated (quantize.gptq); and int4-aligned: int4-rtn without its K permutation,
so its blocks of 32 coincide with the checkpoint's.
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

import re
import statistics
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from edge.contract import STAGES, Precision
from quantize.pipeline import (Data, QuantizeOptions, Reference, evaluate, stage_bytes,
                               stage_calibration, token_tables)
from quantize.precision import (GPTQ_BACKBONE, MIXES, RECIPES, CheckpointBlocks,
                                PrecisionError, QuantContext, Recipe, parse_precision,
                                quantize_stage, recipe_for)
from quantize.stage_set import StageSet

Variant = dict[str, tuple[Precision, Recipe | None]]  # stage -> (precision, recipe; None: table's)


def variants() -> dict[str, Variant]:
    mix = lambda name: {s: (p, None) for s, p in MIXES[name].items()}
    # an int4 recipe without the checkpoint's own blocks; rtn: the table's (K permuted)
    no_blocks = lambda r: Recipe(tuple(p for p in r.passes if not isinstance(p, CheckpointBlocks)))
    rtn = lambda stage: no_blocks(RECIPES[(stage, Precision.INT4)])
    aligned = lambda stage: rtn(stage).with_options(permute_k=False)
    fp32_compute = lambda stage, prec=Precision.INT8: \
        RECIPES[(stage, prec)].with_options(accuracy_level=1)
    return {
        "fp32": mix("fp32"),
        "int8": mix("int8"),
        "int4": mix("int4"),
        "int4-rtn": {**mix("int4"), "backbone": (Precision.INT4, rtn("backbone"))},
        # calibrated (quantize.gptq) instead of RTN, again without the checkpoint's blocks
        "int4-gptq": {**mix("int4"), "backbone": (Precision.INT4, no_blocks(GPTQ_BACKBONE))},
        # the same with the reason stage's layers at 8 bits (its projection is 8-bit in both)
        "int4-gptq-reason8": {**mix("int4"),
                              "backbone": (Precision.INT4, no_blocks(GPTQ_BACKBONE)),
                              "reason": (Precision.INT8, None)},
        "int4-aligned": {**mix("int4"), "backbone": (Precision.INT4, aligned("backbone")),
                         "reason": (Precision.INT4, aligned("reason"))},
        # the int8 mix with the backbone's and reason stage's MatMulNBits computing in fp32
        # (accuracy_level 1) instead of quantizing activations to int8 per block (4)
        "int8-fp32-compute": {**mix("int8"),
                              "backbone": (Precision.INT8, fp32_compute("backbone")),
                              "reason": (Precision.INT8, fp32_compute("reason"))},
        # the int4 mix so: the checkpoint's blocks then compute as exactly as they are stored
        "int4-fp32-compute": {**mix("int4"),
                              "backbone": (Precision.INT4, fp32_compute("backbone", Precision.INT4)),
                              "reason": (Precision.INT4, fp32_compute("reason", Precision.INT4))},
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
            ctx = QuantContext(calibration=stage_calibration(stage, self.data), workdir=self.work,
                               checkpoint_blocks=self.blocks)
            quantize_stage(stage, prec, self.fp32[stage], dst, ctx, recipe=recipe)
            self.built[key] = dst, time.perf_counter() - t
            self.log(f"quantize {stage} {prec}: {self.built[key][1]:.1f} s")
        return self.built[key]


def measure_variant(name: str, var: Variant, ref: Reference, data: Data, ref_results,
                    builds: Builds, threads: int, reps: int, log,
                    reason_tokens: int = QuantizeOptions.reason_tokens) -> dict:
    """Sizes, quantization and stage times, and the accuracy report of one variant."""
    made = {s: builds.path(s, p, r) for s, (p, r) in var.items()}
    paths = {s: path for s, (path, _) in made.items()}
    precision = {s: p for s, (p, _) in var.items()}
    t = time.perf_counter()
    rep = evaluate(ref, data, ref_results, StageSet(paths, precision), reason_tokens,
                   label=name)
    log(f"evaluate {name}: {time.perf_counter() - t:.1f} s")
    table = token_tables(ref, precision)[1]
    return {"precision": precision,
            "bytes": {s: stage_bytes(paths[s]) for s in STAGES},
            "embeddings_bytes": int(table.nbytes),
            "quantize_s": {s: seconds for s, (_, seconds) in made.items()},
            "times": {k: time_stage(s, paths[s], f, threads, reps)
                      for k, (s, f) in timing_feeds(data.feeds).items()},
            "accuracy": rep}


def weights_of(cfg, items: list[str]):
    """--weights items on top of the preset's default weights (None: the default)."""
    if not items:
        return None
    from edge.model.build import WeightSources, default_weights
    given = WeightSources.parse(items)
    base = default_weights(cfg)
    return replace(base, **{k: v for k, v in vars(given).items() if v is not None})
