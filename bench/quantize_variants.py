"""Size, time and accuracy per precision variant, side by side (quantize.measure's
command line): the measurements behind the default precision mix.

    python bench/quantize_variants.py [--preset smol] [--variants fp32,int8,int4,int4-rtn]
                                      [--weights PART=SOURCE] [--json FILE]

Variants and what each measures: quantize/measure.py.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from edge.config import get_preset                                        # noqa: E402
from edge.contract import STAGES                                          # noqa: E402
from quantize.measure import (DEFAULT_VARIANTS, Builds, measure_variant,  # noqa: E402
                              variant, weights_of)
from quantize.pipeline import (QuantizeOptions, blocks_reader, build, export,  # noqa: E402
                               fold_fuse, read_data, reference_results)


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    d = QuantizeOptions
    ap = argparse.ArgumentParser(prog="bench/quantize_variants.py",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", default=d.preset)
    ap.add_argument("--variants", default=",".join(DEFAULT_VARIANTS),
                    help="names, or precision specs with '+' for ',' (int8+encoder=fp32)")
    ap.add_argument("--weights", action="append", default=[], metavar="PART=SOURCE",
                    help="as quantize's; the preset's default weights with none")
    ap.add_argument("--eval-instructions", type=int, default=d.eval_episodes)
    ap.add_argument("--eval-frames", type=int, default=d.eval_frames)
    ap.add_argument("--calib-frames", type=int, default=d.calib_frames)
    ap.add_argument("--reason-tokens", type=int, default=d.reason_tokens,
                    help="greedy reasoning tokens compared per instruction (<= 128)")
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", metavar="FILE")
    ap.add_argument("--work", metavar="DIR", default=None)
    return ap.parse_args(argv)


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
    ref_results = reference_results(ref, data, args.reason_tokens)
    log(f"reference: {time.perf_counter() - t:.1f} s")
    builds = Builds(work, fp32, data, log, blocks_reader(ref))
    results = {name: measure_variant(name, var, ref, data, ref_results, builds,
                                     args.threads, args.reps, log, args.reason_tokens)
               for name, var in variant_of.items()}
    print(format_tables(results, ref.cfg.name, args.threads))
    print()
    print(format_reports({k: v["accuracy"] for k, v in results.items()}))
    log(f"total {time.perf_counter() - t0:.0f} s")
    if args.json:
        Path(args.json).write_text(json.dumps({"preset": ref.cfg.name, "weights": ref.provenance,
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
