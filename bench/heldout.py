"""The shipped bundle on held-out drives, on the runtime path (issue "the car sees"):
planning ADE / FDE against constant velocity at 10 Hz, the answers' facts against the
truth, the answer's waypoints against the plan, and the end-of-instruction flag.

The loop (runtime.loop, the bundle's own stages) runs on SyntheticSource frames of held-out
seeds at 10 Hz with a clock that stands still, so every answer that the profile schedules
(one every `reasoning_every_ticks` ticks) completes: the same code path as `run`, timing
aside. Truth comes from the source, never into the loop.

    python bench/heldout.py [--bundle DIR] [--seeds 1000-1003] [--frames 600]
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from edge.history import RESET_END                                 # noqa: E402
from edge.tokenizer import Tokenizer                                 # noqa: E402
from runtime.bundle import load_bundle                               # noqa: E402
from runtime.loop import LoopOptions, build_loop                     # noqa: E402
from runtime.profiles import load_profile                            # noqa: E402
from runtime.stages import BundleStages                              # noqa: E402
from runtime.testing import FakeClock                                # noqa: E402
from world.road import curvature_sign                                # noqa: E402
from world.source import SyntheticSource                             # noqa: E402
from world.teacher import LANES, answer_facts                        # noqa: E402
from world.truth import constant_velocity_waypoints                  # noqa: E402


class Recorded:
    """A source that keeps each frame's truth and ground-truth waypoints."""

    def __init__(self, src: SyntheticSource, frames: int):
        self.src, self.frames, self.i = src, frames, 0
        self.truth, self.gt = [], []

    def __iter__(self):
        return self

    def __next__(self):
        if self.i >= self.frames:
            raise StopIteration
        f = self.src.frame_at(self.i)
        self.truth.append(f.truth)
        self.gt.append(self.src.waypoints_at(self.i))
        self.i += 1
        return f

    next_frame = __next__


def evaluate_seed(bundle, stages, profile, tok, seed: int, frames: int) -> dict:
    src = Recorded(SyntheticSource(seed=seed, tick_hz=10.0), frames)
    clock = FakeClock()
    recs = []
    loop = build_loop(bundle, profile, stages, src, tok,
                      LoopOptions(clock=clock, sleep=clock.sleep, observers=(recs.append,)))
    loop.run()
    loop.close()
    out = {"ade": [], "fde": [], "cv_ade": [], "cv_fde": [], "end_pred": [], "end_true": [],
           "reset_wrong": 0, "ticks": 0, "facts": [], "answer_vs_plan": []}
    plan_at = {}
    for k, r in enumerate(recs):
        if r.waypoints is None or k >= len(src.truth):
            continue
        t, gt = src.truth[k], src.gt[k]
        cv = constant_velocity_waypoints(t.speed)
        out["ade"].append(float(np.linalg.norm(r.waypoints - gt, axis=1).mean()))
        out["fde"].append(float(np.linalg.norm(r.waypoints[-1] - gt[-1])))
        out["cv_ade"].append(float(np.linalg.norm(cv - gt, axis=1).mean()))
        out["cv_fde"].append(float(np.linalg.norm(cv[-1] - gt[-1])))
        out["end_pred"].append(bool(r.p_end > bundle.config.history.end_threshold))
        out["end_true"].append(bool(t.end))
        out["ticks"] += 1
        plan_at[r.tick] = r.waypoints
        for ev in r.events:
            if ev.kind != "answer" or not ev.text:
                continue
            start = r.tick - max(ev.ticks, 1) + 1
            truth = src.truth[start]
            facts = answer_facts(ev.text)
            gap_ok = (facts["lead_gap"] == math.inf if truth.lead_distance is None
                      else facts["lead_gap"] is not None and abs(facts["lead_gap"] - truth.lead_distance) <= 5)
            out["facts"].append({"bend": facts["bend"] == curvature_sign(truth.road_curvature),
                                 "lead": bool(gap_ok),
                                 "lane": facts["lane"] == LANES[truth.lane]})
            if ev.waypoints is not None and start in plan_at:
                out["answer_vs_plan"].append(float(np.linalg.norm(
                    np.asarray(ev.waypoints) - plan_at[start], axis=1).mean()))
    # a history reset on a frame that does not end an instruction
    for k, r in enumerate(recs[1:], 1):
        if r.reset == RESET_END and k - 1 < len(src.truth) and not src.truth[k - 1].end:
            out["reset_wrong"] += 1
    return out


def summarise(rows: list[dict]) -> dict:
    cat = lambda k: [x for r in rows for x in r[k]]
    pred, true = np.array(cat("end_pred")), np.array(cat("end_true"))
    tp = int((pred & true).sum())
    facts = cat("facts")
    share = lambda k: round(float(np.mean([f[k] for f in facts])), 3) if facts else None
    ade, cv = float(np.mean(cat("ade"))), float(np.mean(cat("cv_ade")))
    ticks = sum(r["ticks"] for r in rows)
    return {"frames": ticks, "ade_m": round(ade, 3), "cv_ade_m": round(cv, 3),
            "ade_over_cv": round(ade / cv, 3), "fde_m": round(float(np.mean(cat("fde"))), 3),
            "cv_fde_m": round(float(np.mean(cat("cv_fde"))), 3),
            "answers": len(facts), "bend_right": share("bend"), "lead_gap_within_5m": share("lead"),
            "lane_right": share("lane"),
            "answer_waypoints_to_plan_m": (round(float(np.mean(cat("answer_vs_plan"))), 3)
                                           if cat("answer_vs_plan") else None),
            "end_precision": round(tp / max(int(pred.sum()), 1), 3),
            "end_recall": round(tp / max(int(true.sum()), 1), 3),
            "no_wrong_reset": round(1 - sum(r["reset_wrong"] for r in rows) / max(ticks, 1), 4)}


def main() -> None:
    from edge.paths import default_bundle_dir
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--bundle", type=Path, default=None)
    ap.add_argument("--seeds", default="1000-1003")
    ap.add_argument("--frames", type=int, default=600)
    ap.add_argument("--profile", default="cpu-2core")
    ap.add_argument("--out", type=Path, default=Path("bench/out/heldout.json"))
    a = ap.parse_args()
    from training.features import parse_seeds
    bundle = load_bundle(a.bundle or default_bundle_dir())
    profile = load_profile(a.profile)
    stages = BundleStages(bundle, profile)
    tok = Tokenizer.from_file(bundle.tokenizer_path)
    t0 = time.perf_counter()
    rows = [evaluate_seed(bundle, stages, profile, tok, s, a.frames) for s in parse_seeds(a.seeds)]
    result = {"bundle": str(bundle.root), "seeds": a.seeds, "frames_per_seed": a.frames,
              "seconds": round(time.perf_counter() - t0), **summarise(rows)}
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(result, indent=1))
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
