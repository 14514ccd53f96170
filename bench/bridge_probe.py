"""Where the ego speed survives in the frozen model: a leave-one-seed-out ridge probe.

For frames of several synthetic drives, it reads four places of the seeded smol model
(the vision encoder's 6 query tokens, its 100 BEV tokens averaged, the Q-Former's output,
llm_proj's output) and fits speed from each with kernel ridge regression, holding each
drive out in turn. A place where the held-out rmse is near 0 carries the speed linearly.
Motivates fitting llm_proj in `dsdrive-edge train` (docs/design.md, training section).

    python bench/bridge_probe.py [--seeds 5] [--every 10] [--frames 200]
"""
from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from edge.config import get_preset
from edge.history import pad_instruction
from edge.model.build import build_model
from edge.model.dsdrive import SENSOR_INPUTS
from edge.sensors import preprocess
from world.source import SyntheticSource
from quantize.pipeline import load_tokenizer

PLACES = ("encoder queries [6x256]", "encoder BEV mean [256]", "Q-Former out [4x768]",
          "llm_proj out [4xD]")


@torch.no_grad()
def encode(model, tok, cfg, f) -> tuple[torch.Tensor, torch.Tensor]:
    """One frame through the frozen encoder -> (visual tokens [1, 106, 256], Q-Former output
    [1, 4, 768])."""
    s = {k: torch.from_numpy(v) for k, v in preprocess(f, np.random.default_rng(0), cfg.vision).items()}
    ids, mask = pad_instruction(tok.encode(f.instruction), cfg.history.max_instruction_tokens)
    vis = model.visual_encoder(*(s[k] for k in SENSOR_INPUTS))
    q = model.Qformer(model.query_tokens, model.ln_vision(vis), torch.from_numpy(ids),
                      torch.from_numpy(mask))
    return vis, q


@torch.no_grad()
def features(model, tok, cfg, seeds: int, every: int, frames: int):
    rows, speed, seed_of = {p: [] for p in PLACES}, [], []
    for seed in range(seeds):
        src = SyntheticSource(seed=seed)
        for i in range(0, frames, every):
            f = src.frame_at(i)
            vis, q = encode(model, tok, cfg, f)
            for place, x in zip(PLACES, (vis[0, -6:], vis[0, :100].mean(0), q[0],
                                         model.llm_proj(q)[0])):
                rows[place].append(x.flatten().numpy())
            speed.append(f.speed)
            seed_of.append(seed)
    return {p: np.array(v, np.float64) for p, v in rows.items()}, np.array(speed), np.array(seed_of)


def loso_predict(X: np.ndarray, Y: np.ndarray, seeds: np.ndarray, lam: float) -> np.ndarray:
    """Kernel ridge (linear kernel, standardised features) of Y [N] or [N, K] from X [N, F],
    each seed's frames predicted by a fit on the other seeds' -> predictions, Y's shape."""
    P = np.zeros(Y.shape, np.float64)
    for s in np.unique(seeds):
        tr, te = seeds != s, seeds == s
        mu, sd = X[tr].mean(0), X[tr].std(0) + 1e-6
        Z, Zt = (X[tr] - mu) / sd, (X[te] - mu) / sd
        y0 = Y[tr].mean(0)
        a = np.linalg.solve(Z @ Z.T + lam * np.eye(int(tr.sum())), Y[tr] - y0)
        P[te] = Zt @ Z.T @ a + y0
    return P


def loso_rmse(X: np.ndarray, v: np.ndarray, seeds: np.ndarray, lam: float) -> float:
    """Held-out rmse of loso_predict."""
    return float(np.sqrt(((loso_predict(X, v, seeds, lam) - v) ** 2).mean()))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--every", type=int, default=10, help="frame step within a drive")
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    cfg = get_preset("smol")
    model, _ = build_model(cfg)
    t0 = time.perf_counter()
    X, v, seeds = features(model, load_tokenizer(None, cfg), cfg, args.seeds, args.every,
                           args.frames)
    print(f"{len(v)} frames of {args.seeds} drives in {time.perf_counter() - t0:.0f} s; "
          f"speed std {v.std():.2f} m/s")
    for place in PLACES:
        best = min(loso_rmse(X[place], v, seeds, lam) for lam in (1e-2, 1.0, 100.0))
        print(f"{place:<26} held-out speed rmse {best:.2f} m/s (best of 3 ridge strengths)")


if __name__ == "__main__":
    main()
