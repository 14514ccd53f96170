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
from edge.imageops import resize_crop_reference
from edge.sensors import (VIEWS, Preprocessor, alloc_inputs, preprocess, preprocess_image,
                          preprocess_lidar, preprocess_lidar_reference, preprocess_reference)
from edge.sources import SyntheticSource


def _ms(fn, *args) -> tuple[float, object]:
    t0 = time.perf_counter()
    out = fn(*args)
    return (time.perf_counter() - t0) * 1e3, out


def _normalise(hwc: np.ndarray) -> np.ndarray:
    hwc *= sensors._PIXEL_SCALE
    hwc += sensors._PIXEL_BIAS
    return np.ascontiguousarray(hwc.transpose(2, 0, 1))[None]


def run(frames: int, warmup: int, seed: int) -> dict[str, dict[str, list[float]]]:
    src = SyntheticSource(seed)
    t: dict[str, dict[str, list[float]]] = {"old": {}, "new": {}}
    diff: dict[str, float] = {}
    bufs = alloc_inputs()
    one, two = Preprocessor(threads=1), Preprocessor(threads=2)
    for i in range(warmup + frames):
        f = src.next_frame()
        row: dict[str, dict[str, float]] = {"old": {}, "new": {}}
        norm = 0.0
        for view, (cam, size, crop, method) in VIEWS.items():
            img = getattr(f, cam)
            row["old"][view], hwc = _ms(resize_crop_reference, img, size, crop, method)
            ms, old = _ms(_normalise, hwc)
            norm += ms
            row["new"][view], new = _ms(preprocess_image, img, view)
            diff[view] = max(diff.get(view, 0.0), float(np.abs(new - old).max()))
        row["old"]["normalise"] = norm
        row["old"]["lidar"], (old, _) = _ms(preprocess_lidar_reference, f.lidar, np.random.default_rng(i))
        row["new"]["lidar"], (new, _) = _ms(preprocess_lidar, f.lidar, np.random.default_rng(i))
        diff["lidar"] = max(diff.get("lidar", 0.0), float(np.abs(new - old).max()))
        row["old"]["preprocess"], old = _ms(preprocess_reference, f, np.random.default_rng(i))
        row["new"]["preprocess"], new = _ms(preprocess, f, np.random.default_rng(i))
        row["new"]["preprocess out="], _ = _ms(preprocess, f, np.random.default_rng(i), bufs)
        row["new"]["Preprocessor(1)"], _ = _ms(one, f, np.random.default_rng(i))
        row["new"]["Preprocessor(2)"], got = _ms(two, f, np.random.default_rng(i))
        diff["Preprocessor(2)"] = max(diff.get("Preprocessor(2)", 0.0),
                                      max(float(np.abs(got[k] - old[k]).max()) for k in got))
        diff["preprocess"] = max(diff.get("preprocess", 0.0),
                                 max(float(np.abs(new[k] - old[k]).max()) for k in new))
        if i >= warmup:
            for side in ("old", "new"):
                for part, ms in row[side].items():
                    t[side].setdefault(part, []).append(ms)
    two.close()
    return t, diff


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--warmup", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    t, diff = run(a.frames, a.warmup, a.seed)
    load = " ".join(f"{x:.2f}" for x in os.getloadavg())
    print(f"preprocess speed: {a.frames} SyntheticSource frames (after {a.warmup} warm-up), "
          f"old and new interleaved; load average {load} (1, 5, 15 min), {os.cpu_count()} CPUs")
    print(f"{'part':<18}{'old ms':>9}{'new ms':>9}{'old/new':>9}{'max |new-old|':>15}")
    parts = list(dict.fromkeys(list(t["old"]) + list(t["new"])))
    for part in parts:
        old = statistics.median(t["old"][part]) if part in t["old"] else None
        new = statistics.median(t["new"][part]) if part in t["new"] else None
        ratio = f"{old / new:9.1f}" if old and new else f"{'':9}"
        d = f"{diff[part]:15.4f}" if part in diff else ""
        print(f"{part:<18}{old if old is not None else float('nan'):9.3f}"
              f"{new if new is not None else float('nan'):9.3f}{ratio}{d}")
    print("(max |new-old| in normalised units; 1 uint8 level = 1 / (255 * std) = 0.0171-0.0175)")


if __name__ == "__main__":
    main()
