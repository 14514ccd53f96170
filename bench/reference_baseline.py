"""Baseline: the PyTorch fp32 reference with full recomputation, as the paper's code runs.

Times ReferenceAgent.step for a preset at several history lengths on N threads, in one
history of synthetic frames (P(end) resets off: the heads are untrained). Every later
speed-up is a ratio against these figures.

    python bench/reference_baseline.py --preset smol --frames 1 10 100 --threads 2
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import time

import torch

from edge.config import get_preset
from edge.model.build import build_model
from edge.model.dsdrive import ReferenceAgent
from world.source import SyntheticSource
from edge.tokenizer import Tokenizer
from edge.weights.gguf_llama import find_smollm2_gguf


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="smol")
    ap.add_argument("--frames", type=int, nargs="+", default=[1, 10, 100],
                    help="history lengths (frames) at which to report the step time")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--window", type=int, default=3, help="steps per reported median")
    ap.add_argument("--json", default=None, help="write results here")
    args = ap.parse_args()

    torch.set_num_threads(args.threads)
    cfg = get_preset(args.preset)
    model, prov = build_model(cfg)
    tok = Tokenizer.from_gguf(find_smollm2_gguf())
    history = dataclasses.replace(cfg.history, end_threshold=1.1)
    agent = ReferenceAgent(model, tok, history=history)
    src = iter(SyntheticSource(seed=0))
    last = max(args.frames)
    times = []
    for i in range(1, last + 1):
        t0 = time.perf_counter()
        r = agent.step(next(src))
        times.append((time.perf_counter() - t0) * 1e3)
        if i in args.frames or i % 25 == 0:
            print(f"  step {i:4d}: {times[-1]:8.1f} ms  (sequence {r.sequence_length} tokens)",
                  flush=True)
    rows = []
    for n in args.frames:
        window = times[max(0, n - args.window):n]
        rows.append({"frames": n, "step_ms_median": statistics.median(window),
                     "steps_in_median": len(window)})
    print(f"\nreference step, preset {args.preset}, fp32, {args.threads} threads "
          f"(backbone: {prov['backbone']})")
    print("| history (frames) | step ms (median) |\n| ---: | ---: |")
    for r in rows:
        print(f"| {r['frames']} | {r['step_ms_median']:.1f} |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"preset": args.preset, "threads": args.threads, "rows": rows,
                       "provenance": prov}, f, indent=2)


if __name__ == "__main__":
    main()
