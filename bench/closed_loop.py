"""Closed loop on held-out routes (issue "the car sees"): the loop's controls drive the ego
car in the world (world.closed_loop), side by side for the shipped bundle on the runtime
path, a truth-fed oracle planner and a lane-keeping constant-speed baseline, all through
LMDrive's PID controller. Reports LangAuto's Route Completion, Infraction Score and
Driving Score per policy, and per episode whether the car stopped behind a stopped lead
without touching it and moved again, stopped at red lights, and kept moving on free road.

    python bench/closed_loop.py [--bundle DIR] [--seeds 2000-2005] [--route-m 400]
                                [--policies model,oracle,lane-keeping]
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from edge.control import Controller                                  # noqa: E402
from world.closed_loop import (ClosedLoopRoute, lane_keeping_waypoints,  # noqa: E402
                               oracle_waypoints)
from world.source import renderer                                    # noqa: E402


class RouteFrames:
    """The route's frames for the loop: rendered now, until the route is done."""

    def __init__(self, route: ClosedLoopRoute):
        self.route = route

    def __iter__(self):
        return self

    def __next__(self):
        if self.route.done:
            raise StopIteration
        return self.route.frame(renderer())

    next_frame = __next__


def episode_checks(route: ClosedLoopRoute, speeds: list[float], truths: list) -> dict:
    """Per episode kind: the stop-and-go, red-light and free-road behaviours."""
    w = route.world
    out = {"follow_stop": [], "follow_light": [], "free_road_moving": None}
    collided = {f for k, f in route.score.events if k == "collision"}
    for ep in w.episodes:
        end = ep.done_frame if ep.done_frame is not None else len(truths)
        span = range(ep.start_frame, min(end + 80, len(truths)))
        if ep.start_frame >= len(truths) - 50:
            continue                                  # began as the route ended: not judged
        done = ep.done_frame is not None and not ep.timed_out
        if ep.kind == "follow_stop":
            moved_again = any(speeds[k] > 2.0 for k in range(end, min(end + 150, len(speeds))))
            out["follow_stop"].append({"stopped_behind": done, "no_contact": not (collided & set(span)),
                                       "moved_again": done and (moved_again or end + 150 > len(speeds))})
        elif ep.kind == "follow_light":
            ran = any(f in span for k, f in route.score.events if k == "red_light")
            out["follow_light"].append({"stopped_at_red": done,
                                        "no_red_light_run": not ran})
    free = [speeds[k] for k, t in enumerate(truths) if t.lead_distance is None
            and t.light_state in ("none", "green") and k > 30]
    out["free_road_moving"] = round(float(np.mean(np.array(free) > 3.0)), 3) if free else None
    return out


def drive(seed: int, route_m: float, max_ticks: int, policy: str, bundle=None, stages=None,
          profile=None, tok=None) -> dict:
    route = ClosedLoopRoute(seed, route_m, max_ticks)
    speeds, truths = [], []
    t0 = time.perf_counter()
    if policy == "model":
        from runtime.loop import LoopOptions, build_loop
        from runtime.testing import FakeClock
        clock = FakeClock()

        def actuate(c):
            truths.append(route.truth())
            speeds.append(route.world.ego.v)
            route.apply(c.steer, c.throttle, c.brake)
        loop = build_loop(bundle, profile, stages, RouteFrames(route), tok,
                          LoopOptions(reasoning=False, clock=clock, sleep=clock.sleep,
                                      actuator=actuate))
        loop.run()
        loop.close()
    else:
        plan = oracle_waypoints if policy == "oracle" else lane_keeping_waypoints
        ctl = Controller()
        while not route.done:
            truths.append(route.truth())
            speeds.append(route.world.ego.v)
            c = ctl.step(plan(route.world), route.world.ego.v)
            route.apply(c.steer, c.throttle, c.brake)
    score = route.score.to_dict()
    score.pop("events")
    return {"seed": seed, "policy": policy, **score, "episodes": episode_checks(route, speeds, truths),
            "seconds": round(time.perf_counter() - t0, 1)}


def table(rows: list[dict]) -> dict:
    out = {}
    for p in sorted({r["policy"] for r in rows}):
        rs = [r for r in rows if r["policy"] == p]
        stops = [e for r in rs for e in r["episodes"]["follow_stop"]]
        lights = [e for r in rs for e in r["episodes"]["follow_light"]]
        free = [r["episodes"]["free_road_moving"] for r in rs if r["episodes"]["free_road_moving"] is not None]
        m = lambda k: round(float(np.mean([r[k] for r in rs])), 3)
        out[p] = {"routes": len(rs), "route_completion": m("route_completion"),
                  "infraction_score": m("infraction_score"), "driving_score": m("driving_score"),
                  "collisions": sum(r["collisions"] for r in rs), "red_lights": sum(r["red_lights"] for r in rs),
                  "lane_deviations": sum(r["lane_deviations"] for r in rs),
                  "stop_and_go_ok": f"{sum(all(e.values()) for e in stops)}/{len(stops)}",
                  "red_light_stops_ok": f"{sum(all(e.values()) for e in lights)}/{len(lights)}",
                  "free_road_moving": round(float(np.mean(free)), 3) if free else None}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--bundle", type=Path, default=None)
    ap.add_argument("--seeds", default="2000-2005")
    ap.add_argument("--route-m", type=float, default=400.0)
    ap.add_argument("--max-ticks", type=int, default=1200)
    ap.add_argument("--policies", default="model,oracle,lane-keeping")
    ap.add_argument("--profile", default="cpu-2core")
    ap.add_argument("--out", type=Path, default=Path("bench/out/closed_loop.json"))
    a = ap.parse_args()
    from training.features import parse_seeds
    policies = a.policies.split(",")
    ctx = {}
    if "model" in policies:
        from edge.paths import default_bundle_dir
        from edge.tokenizer import Tokenizer
        from runtime.bundle import load_bundle
        from runtime.profiles import load_profile
        from runtime.stages import BundleStages
        bundle = load_bundle(a.bundle or default_bundle_dir())
        profile = load_profile(a.profile)
        ctx = {"bundle": bundle, "profile": profile, "stages": BundleStages(bundle, profile),
               "tok": Tokenizer.from_file(bundle.tokenizer_path)}
    rows = []
    for seed in parse_seeds(a.seeds):
        for p in policies:
            rows.append(drive(seed, a.route_m, a.max_ticks, p, **(ctx if p == "model" else {})))
            r = rows[-1]
            print(f"seed {seed} {p}: {r['ended']}, RC {r['route_completion']:.2f} IS "
                  f"{r['infraction_score']:.2f} DS {r['driving_score']:.2f} ({r['seconds']} s)",
                  flush=True)
    result = {"seeds": a.seeds, "route_m": a.route_m, "table": table(rows), "routes": rows}
    if "model" in result["table"] and "oracle" in result["table"]:
        result["model_over_oracle_ds"] = round(result["table"]["model"]["driving_score"]
                                               / max(result["table"]["oracle"]["driving_score"], 1e-9), 3)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(result, indent=1))
    print(json.dumps(result["table"], indent=1))


if __name__ == "__main__":
    main()
