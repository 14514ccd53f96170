"""How good can trained heads get on the seeded encoder? A leave-one-drive-out ridge bound.

`dsdrive-edge train` fits llm_proj and the heads; the vision encoder, ln_vision and the
Q-Former stay frozen with seeded weights (LMDrive freezes a *pretrained* encoder, whose
weights we do not have). Whatever the heads learn must be read out of those frozen
features. This bench reads the ground-truth waypoints [5, 2] out of each place, holding
each drive out in turn, and prints the held-out ADE beside constant velocity's on the same
frames:

- the encoder's 106 visual tokens [106 x 256] (everything the Q-Former can see), ridge;
- the Q-Former's output [4 x 768] (what llm_proj and the backbone see), ridge;
- the simulator's true state (speed, curvature ahead, lead gap and speed, lane,
  manoeuvre, end): ridge on it and its pairwise products, and a small MLP (what perfect
  perception would give a head of the planning head's size), also on `--oracle-seeds`
  (no encoder needed, so many more drives, held out in 8 groups of drives): whether the
  data or the features limit it.

Each readout predicts the residual from constant velocity (a readout that learns nothing
scores constant velocity), so a ratio near 1 means the place does not carry the plan in
a form that readout can use. Each ridge gets the best of 7 strengths, chosen on the same
held-out drives: an optimistic bound, not a fit to report as a result.

    python bench/waypoint_bound.py [--seeds 2-7] [--every 4] [--frames 200] [--cache F.npz]
                                   [--oracle-seeds 2-41]
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

from bridge_probe import encode, loso_predict
from edge.config import get_preset
from world.truth import constant_velocity_waypoints
from edge.model.build import build_model
from world.source import SyntheticSource
from quantize.pipeline import load_tokenizer
from training.features import parse_seeds

MANOEUVRES = ("follow", "change_left", "change_right")
LAMBDAS = (1e-1, 1e1, 1e2, 1e3, 1e4, 1e5, 1e6)
ORACLE_FOLDS = 8                # --oracle-seeds' drives held out in 8 groups
N_BASE = 9                      # truth_state's features before the pairwise products


def truth_state(f) -> list[float]:
    """The simulator's state of one frame as regression features (no lead: 60 m ahead at
    the speed limit's 15 m/s, so 'no lead' reads as 'far and fast')."""
    t = f.truth
    gap = 60.0 if t.lead_distance is None else t.lead_distance
    lead_v = 15.0 if t.lead_speed is None else t.lead_speed
    base = [f.speed, 100 * t.road_curvature, gap / 10, lead_v, float(t.end), float(t.lane),
            *(float(t.manoeuvre == m) for m in MANOEUVRES)]
    pairs = [a * b for i, a in enumerate(base) for b in base[i:]]
    return base + pairs


def truth_samples(seeds: list[int], every: int, frames: int,
                  on_frame=lambda f: None) -> dict[str, np.ndarray]:
    """Per frame: the true state, the ground truth [10], the speed and the seed;
    on_frame(frame) sees each frame too."""
    state, wps, speed, seed_of = [], [], [], []
    for seed in seeds:
        src = SyntheticSource(seed=seed)
        for i in range(0, frames, every):
            f = src.frame_at(i)
            on_frame(f)
            state.append(truth_state(f))
            wps.append(src.waypoints_at(i).reshape(-1))
            speed.append(f.speed)
            seed_of.append(seed)
    return {"state": np.array(state, np.float64), "wps": np.array(wps, np.float64),
            "speed": np.array(speed), "seed": np.array(seed_of)}


def samples(model, tok, cfg, seeds: list[int], every: int, frames: int):
    """truth_samples() with each frame's places: visual tokens and Q-Former output."""
    vis_rows, q_rows = [], []

    def encode_into(f):
        vis, q = encode(model, tok, cfg, f)                # [1, 106, 256], [1, 4, 768]
        vis_rows.append(vis[0].flatten().numpy())
        q_rows.append(q[0].flatten().numpy())
    got = truth_samples(seeds, every, frames, encode_into)
    return {"visual": np.array(vis_rows, np.float32), "qformer": np.array(q_rows, np.float32),
            **got}


def cv_of(speed: np.ndarray) -> np.ndarray:
    """Constant velocity's waypoints per frame -> [N, 10]."""
    return np.stack([constant_velocity_waypoints(v).reshape(-1) for v in speed])


def cached_samples(path: Path | None, key: str, compute) -> dict[str, np.ndarray]:
    """The samples from path when it holds this key's, else computed (and saved to path
    when it is free). A file with another key is refused: it is not ours to replace."""
    if path is not None and path.exists():
        with np.load(path, allow_pickle=False) as z:
            if str(z["key"]) != key:
                raise SystemExit(f"{path}: holds samples for {z['key']}, not {key}; "
                                 f"give another --cache")
            return {k: z[k] for k in z.files if k != "key"}
    got = compute()
    if path is not None:
        np.savez(path, key=key, **got)
    return got


def mlp_predict(X: np.ndarray, Y: np.ndarray, seeds: np.ndarray, hidden: int = 256,
                steps: int = 2000) -> np.ndarray:
    """A 2-layer MLP (GELU, Adam, weight decay) of Y [N, K] from X [N, F], each seed's
    frames predicted by a fit on the other seeds' -> predictions [N, K]."""
    P = np.zeros(Y.shape, np.float64)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)                 # a net this small runs ~5x faster on one thread
    for s in np.unique(seeds):
        tr, te = seeds != s, seeds == s
        mu, sd = X[tr].mean(0), X[tr].std(0) + 1e-6
        x = torch.tensor((X[tr] - mu) / sd, dtype=torch.float32)
        y = torch.tensor(Y[tr], dtype=torch.float32)
        torch.manual_seed(0)
        net = torch.nn.Sequential(torch.nn.Linear(X.shape[1], hidden), torch.nn.GELU(),
                                  torch.nn.Linear(hidden, Y.shape[1]))
        opt = torch.optim.AdamW(net.parameters(), lr=3e-3, weight_decay=1e-2)
        for _ in range(steps):
            opt.zero_grad()
            (net(x) - y).abs().mean().backward()          # L1, as the waypoint loss
            opt.step()
        with torch.no_grad():
            P[te] = net(torch.tensor((X[te] - mu) / sd, dtype=torch.float32)).numpy()
    torch.set_num_threads(threads)
    return P


def ade(pred: np.ndarray, truth: np.ndarray) -> float:
    """Mean over frames and the 5 points of the Euclidean error, m ([N, 10] each)."""
    return float(np.linalg.norm((pred - truth).reshape(-1, 5, 2), axis=-1).mean())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", default="2-7", help="synthetic drives (N-M or a list)")
    ap.add_argument("--every", type=int, default=4, help="frame step within a drive")
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--cache", type=Path, help="an .npz keeping the samples between runs")
    ap.add_argument("--oracle-seeds", default="2-41",
                    help="drives for the oracle MLP alone ('' to skip)")
    args = ap.parse_args()
    seeds = parse_seeds(args.seeds)
    if len(seeds) < 2 or args.every < 1 or args.frames < args.every:
        ap.error("need >= 2 seeds, --every >= 1 and --frames >= --every")
    torch.set_num_threads(args.threads)
    cfg = get_preset("smol")
    t0 = time.perf_counter()
    key = f"seeds={seeds} every={args.every} frames={args.frames} smol seeded"
    got = cached_samples(args.cache, key, lambda: samples(
        build_model(cfg)[0], load_tokenizer(None, cfg), cfg, seeds, args.every, args.frames))
    wps, seed_of = got["wps"], got["seed"]
    cv_wps = cv_of(got["speed"])
    cv = ade(cv_wps, wps)
    res = wps - cv_wps                                     # what a readout must add, [N, 10]
    print(f"{len(wps)} frames of {len(seeds)} drives in {time.perf_counter() - t0:.0f} s; "
          f"constant velocity ADE {cv:.3f} m\n")
    print("| place | readout | held-out ADE m | / constant velocity |\n"
          "| --- | --- | ---: | ---: |")
    rows = [("visual tokens [106x256]", got["visual"]), ("Q-Former output [4x768]", got["qformer"]),
            ("true state + pairs (oracle)", got["state"])]
    for place, X in rows:
        X = X.astype(np.float64)
        err, lam = min((ade(cv_wps + loso_predict(X, res, seed_of, lam), wps), lam)
                       for lam in LAMBDAS)
        print(f"| {place} | ridge, strength {lam:g} | {err:.3f} | {err / cv:.2f} |")
    err = ade(cv_wps + mlp_predict(got["state"][:, :N_BASE], res, seed_of), wps)
    print(f"| true state (oracle) | MLP 9-256-10 | {err:.3f} | {err / cv:.2f} |")
    if args.oracle_seeds:
        more = parse_seeds(args.oracle_seeds)
        o = truth_samples(more, args.every, args.frames)
        o_cv = cv_of(o["speed"])
        folds = o["seed"] % ORACLE_FOLDS         # whole drives held out, 8 folds
        err = ade(o_cv + mlp_predict(o["state"][:, :N_BASE], o["wps"] - o_cv, folds), o["wps"])
        o_base = ade(o_cv, o["wps"])
        print(f"| true state (oracle), {len(more)} drives ({len(o['wps'])} frames; constant "
              f"velocity {o_base:.3f} m) | MLP 9-256-10 | {err:.3f} | {err / o_base:.2f} |")


if __name__ == "__main__":
    main()
