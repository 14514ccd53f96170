"""`dsdrive-edge train --stage perception`: render the drives once into caches, train the
perception parts (training/perception.py), write them as safetensors and a report.

The caches live under $DSDRIVE_EDGE_HOME/training/perception/<spec> and are reused; the
fit checkpoints beside the output (FILE.ckpt) every 200 steps, so an interrupted run
resumes where it stopped when given the same options.
"""
from __future__ import annotations

import hashlib
import json
import platform
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import torch

from edge.files import AtomicFile, write_atomic
from training.perception import PerceptionOptions, fit, left_right_ids, perception_state
from training.perception_data import CacheSpec, build_cache

FORMAT = "dsdrive-edge-perception-v1"


@dataclass
class PerceptionTrainOptions:
    preset: str = "smol"
    # 120 drives of 40 s: a first run on 30 drives of 80 s (the same 6000 samples per
    # seed... half) fitted its training drives (waypoint probe 0.36 m) far better than the
    # held-out ones (0.95 m, constant velocity 1.03 m): more drives, fewer frames each.
    seeds: tuple[int, ...] = tuple(range(10, 130))
    holdout: tuple[int, ...] = tuple(range(1000, 1004))
    frames: int = 400                 # a training drive's frames (10 Hz)
    holdout_frames: int = 600
    stride: int = 4                   # frames between samples
    out: Path = Path("perception.safetensors")
    fit: PerceptionOptions = field(default_factory=lambda: PerceptionOptions(mirror=0.5))
    threads: int = 2
    workers: int = 2                  # processes rendering the caches


def cache_root(spec: CacheSpec) -> Path:
    from edge.paths import home
    key = hashlib.sha256(json.dumps(asdict(spec), sort_keys=True).encode()).hexdigest()[:12]
    return home() / "training" / "perception" / f"{spec.preset}-{key}"


def train_perception(opts: PerceptionTrainOptions, log: Callable[[str], None] = print,
                     status: Callable[[str], None] = lambda m: None) -> dict:
    """Caches, fit, checkpoint at opts.out (+ .json report); returns the report."""
    from edge.config import get_preset
    from edge.model.build import build_model
    from training.train import CHECKPOINT_FORMAT, check_output, report_path_for
    cfg = get_preset(opts.preset)
    check_output(opts.out)
    torch.set_num_threads(opts.threads)
    t0 = time.perf_counter()
    caches = {}
    for name, seeds, frames in (("train", opts.seeds, opts.frames),
                                ("holdout", opts.holdout, opts.holdout_frames)):
        spec = CacheSpec(seeds=tuple(seeds), frames=frames, stride=opts.stride, preset=cfg.name)
        root = cache_root(spec)
        log(f"perception: {name} frames of seeds {seeds[0]}-{seeds[-1]} -> {root}")
        caches[name] = build_cache(root, spec, cfg, opts.workers,
                                   lambda d, n, w=name: status(f"rendering {w}: seed {d}/{n}"))
    log(f"perception: {len(caches['train'])} training and {len(caches['holdout'])} held-out "
        f"samples ({time.perf_counter() - t0:.0f} s)")
    model, _ = build_model(cfg)
    # The backbone is not trained here, nor run: its token table made the Q-Former's
    # word table (derive_qformer_words); free its ~0.6 GB.
    model.llm_model = torch.nn.Module()
    ckpt = opts.out.with_suffix(".ckpt")

    def progress(step, total, losses):
        status(f"step {step}/{total}: loss {losses['total']:.3f} (det {losses['det']:.3f}, "
               f"waypoints {losses['waypoints']:.2f}, probe {losses['probe_waypoints']:.2f})")

    from quantize.pipeline import load_tokenizer
    swap = left_right_ids(load_tokenizer(None, cfg))
    heads, report = fit(model, caches["train"], opts.fit, ckpt, caches["holdout"], progress, log,
                        swap)
    from safetensors.torch import save_file
    meta = {"format": CHECKPOINT_FORMAT, "stage": "perception", "preset": cfg.name,
            "data": f"synthetic seeds {opts.seeds[0]}-{opts.seeds[-1]}, {opts.frames} frames "
                    f"every {opts.stride}", "steps": str(report["steps"])}
    with AtomicFile(opts.out) as tmp:
        save_file(perception_state(model), str(tmp.path), metadata=meta)
    report = {"format": CHECKPOINT_FORMAT + "-report", "stage": "perception",
              "preset": cfg.name, "train_seeds": list(opts.seeds),
              "holdout_seeds": list(opts.holdout), "frames": opts.frames,
              "stride": opts.stride, "samples": {k: len(c) for k, c in caches.items()},
              "host": platform.processor() or platform.machine(),
              "seconds_total": round(time.perf_counter() - t0, 1), **report}
    rep = report_path_for(opts.out)
    write_atomic(rep, json.dumps(report, indent=1))
    return report
