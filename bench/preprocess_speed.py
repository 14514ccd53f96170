"""Preprocessing speed on this host: the numpy reference vs the compiled path (edge/kernels.py).

Times both on --frames SyntheticSource frames, interleaved frame by frame (old part, new
part, next part...) so a noisy neighbour on the host hits them alike, after --warmup
frames (the first compiled call loads or builds numba's cache). Prints per-part medians
in ms, old / new ratio, and the max |new - old| of each output:

- each view: old = resize_crop_reference, new = the fused resize + crop + normalise
  (so the new column includes what the old one spends in "normalise");
- normalise: old only (uint8 values * scale + bias, then the NCHW transpose, all views);
- lidar: pad / sample / rotate of the raw sweep;
- preprocess: the whole call (validate included); new with fresh outputs, with
  alloc_inputs() buffers (out=), and as Preprocessor (own buffers) on 1 and 2 threads.

    python bench/preprocess_speed.py                   # 200 frames
    python bench/preprocess_speed.py --frames 500 --warmup 20
"""
from __future__ import annotations

import argparse
import os
import statistics
import time

import numpy as np

from edge import sensors
from edge.config import VisionConfig
from edge.imageops import resize_crop_reference
from edge.sensors import (VIEWS, Preprocessor, alloc_inputs, preprocess, preprocess_image,
                          preprocess_lidar, preprocess_lidar_reference, preprocess_reference)
from world.source import SyntheticSource

VISION = VisionConfig()          # the grid the LiDAR cells are computed for


_CPU: list[float] = []          # process CPU ms of each _ms call, in call order


def _ms(fn, *args) -> tuple[float, object]:
    """Wall ms of fn(*args) (and its process CPU ms, appended to _CPU), and its result."""
    c0, t0 = time.process_time(), time.perf_counter()
    out = fn(*args)
    wall = (time.perf_counter() - t0) * 1e3
    _CPU.append((time.process_time() - c0) * 1e3)
    return wall, out


def _normalise(hwc: np.ndarray) -> np.ndarray:
    hwc *= sensors._PIXEL_SCALE
    hwc += sensors._PIXEL_BIAS
    return np.ascontiguousarray(hwc.transpose(2, 0, 1))[None]


def run(frames: int, warmup: int, seed: int):
    """-> (wall ms, CPU ms: {"old" | "new": {part: [per frame]}}, max |new - old| per part)."""
    src = SyntheticSource(seed)
    t: dict[str, dict[str, list[float]]] = {"old": {}, "new": {}}
    cpu: dict[str, dict[str, list[float]]] = {"old": {}, "new": {}}
    diff: dict[str, float] = {}
    bufs = alloc_inputs()
    one, two = Preprocessor(VISION, threads=1), Preprocessor(VISION, threads=2)
    for i in range(warmup + frames):
        f = src.next_frame()
        row: dict[str, dict[str, float]] = {"old": {}, "new": {}}
        crow: dict[str, dict[str, float]] = {"old": {}, "new": {}}
        norm = cnorm = 0.0
        for view, (cam, size, crop, method) in VIEWS.items():
            img = getattr(f, cam)
            row["old"][view], hwc = _ms(resize_crop_reference, img, size, crop, method)
            crow["old"][view] = _CPU[-1]
            ms, old = _ms(_normalise, hwc)
            norm, cnorm = norm + ms, cnorm + _CPU[-1]
            row["new"][view], new = _ms(preprocess_image, img, view)
            crow["new"][view] = _CPU[-1]
            diff[view] = max(diff.get(view, 0.0), float(np.abs(new - old).max()))
        row["old"]["normalise"], crow["old"]["normalise"] = norm, cnorm
        row["old"]["lidar"], (old, _) = _ms(preprocess_lidar_reference, f.lidar, np.random.default_rng(i))
        crow["old"]["lidar"] = _CPU[-1]
        row["new"]["lidar"], (new, _) = _ms(preprocess_lidar, f.lidar, np.random.default_rng(i))
        crow["new"]["lidar"] = _CPU[-1]
        diff["lidar"] = max(diff.get("lidar", 0.0), float(np.abs(new - old).max()))
        row["old"]["preprocess"], old = _ms(preprocess_reference, f, np.random.default_rng(i), VISION)
        crow["old"]["preprocess"] = _CPU[-1]
        row["new"]["preprocess"], new = _ms(preprocess, f, np.random.default_rng(i), VISION)
        crow["new"]["preprocess"] = _CPU[-1]
        row["new"]["preprocess out="], _ = _ms(preprocess, f, np.random.default_rng(i), VISION, bufs)
        crow["new"]["preprocess out="] = _CPU[-1]
        row["new"]["Preprocessor(1)"], _ = _ms(one, f, np.random.default_rng(i))
        crow["new"]["Preprocessor(1)"] = _CPU[-1]
        row["new"]["Preprocessor(2)"], got = _ms(two, f, np.random.default_rng(i))
        crow["new"]["Preprocessor(2)"] = _CPU[-1]
        diff["Preprocessor(2)"] = max(diff.get("Preprocessor(2)", 0.0),
                                      max(float(np.abs(got[k] - old[k]).max()) for k in got))
        diff["preprocess"] = max(diff.get("preprocess", 0.0),
                                 max(float(np.abs(new[k] - old[k]).max()) for k in new))
        if i >= warmup:
            for side in ("old", "new"):
                for part, ms in row[side].items():
                    t[side].setdefault(part, []).append(ms)
                    cpu[side].setdefault(part, []).append(crow[side][part])
    two.close()
    return t, cpu, diff


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--warmup", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    t, cpu, diff = run(a.frames, a.warmup, a.seed)
    load = " ".join(f"{x:.2f}" for x in os.getloadavg())
    print(f"preprocess speed: {a.frames} SyntheticSource frames (after {a.warmup} warm-up), "
          f"old and new interleaved; load average {load} (1, 5, 15 min), {os.cpu_count()} CPUs")
    print("medians, ms: wall, and process CPU time (less disturbed by neighbours; both "
          "threads for Preprocessor(2))")
    print(f"{'part':<17}{'old wall':>9}{'new wall':>9}{'ratio':>7}{'old cpu':>9}{'new cpu':>9}"
          f"{'ratio':>7}{'max|new-old|':>14}")

    def med(d, side, part):
        return statistics.median(d[side][part]) if part in d[side] else None

    def cell(x, w=9):
        return f"{x:{w}.3f}" if x is not None else f"{'-':>{w}}"

    def ratio(o, n):
        return f"{o / n:7.1f}" if o and n else f"{'':7}"

    for part in dict.fromkeys(list(t["old"]) + list(t["new"])):
        ow, nw, oc, nc = med(t, "old", part), med(t, "new", part), med(cpu, "old", part), med(cpu, "new", part)
        d = f"{diff[part]:14.4f}" if part in diff else ""
        print(f"{part:<17}{cell(ow)}{cell(nw)}{ratio(ow, nw)}{cell(oc)}{cell(nc)}{ratio(oc, nc)}{d}")
    print("(new views include their normalisation; max |new-old| in normalised units: one uint8 "
          "level = 1 / (255 * std) = 0.0171-0.0175)")


if __name__ == "__main__":
    main()
