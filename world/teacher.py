"""The teacher for the reasoning head: think-and-answer text from ground truth (no torch).

DSDrive's teacher (MODEL_SPEC 9) is a VLM prompted in four parts (scene, key objects,
plan, explanation) with the ground-truth waypoints, so its answer ends in them. This one
writes the same parts from `world.truth.DriveTruth` with templates, short enough that the
whole answer fits `ReasoningConfig.max_new_tokens` (128 SmolLM2 tokens for smol; the
waypoints alone take about 65, digits being single tokens). The final answer is
`edge.answer.format_waypoints` of the waypoints rounded to 0.1 m: finer digits are noise
a head cannot read from one frame, and 0.1 m is well inside the 0.5 m answer goal.
Every fact it states is one the world rendered (the light only when one is in range).
"""
from __future__ import annotations

import numpy as np

from edge.answer import format_waypoints
from world.road import curvature_sign
from world.truth import DriveTruth

WAYPOINT_ROUNDING = 0.1      # m
LANES = ("left", "middle", "right")

_SCENE = {
    "straight": ("The road ahead is straight.", "We are on a straight road."),
    "left": ("The road bends to the left.", "The road curves left ahead."),
    "right": ("The road bends to the right.", "The road curves right ahead."),
}
_LEAD = {
    "none": ("No vehicle is ahead in our lane.", "Our lane ahead is clear."),
    "stopped": ("A stopped car is {d} m ahead.", "The car {d} m ahead has stopped."),
    "moving": ("A car is {d} m ahead in our lane.", "The lead car is {d} m ahead."),
}
_LIGHT = "The traffic light ahead is {state}."
_LANE = ("We are in the {lane} lane.", "We drive in the {lane} lane.")
_PLAN = {
    "done": "The instruction is complete.",
    "stay": "Stay stopped behind it.",
    "stop": "Slow down and stop behind it.",
    "light_stop": "Stop at the light.",
    "light_wait": "Wait for the green light.",
    "slow": "Slow down.",
    "faster": "Speed up.",
    "keep": "Keep the current speed.",
    "change_left": "Change to the left lane.",
    "change_right": "Change to the right lane.",
}


def plan_of(truth: DriveTruth, speed: float, waypoints: np.ndarray) -> str:
    """A plan key of _PLAN from the ground truth and its waypoints [5, 2]."""
    wp = np.asarray(waypoints, np.float64)
    v_end = float(np.linalg.norm(wp[4] - wp[3])) / 0.5          # m/s, 2-2.5 s ahead
    if truth.end:
        return "done"
    if truth.manoeuvre in ("change_left", "change_right") and abs(wp[4, 0]) > 1.0:
        return truth.manoeuvre
    red = truth.light_state in ("red", "yellow")
    lead = truth.lead_distance is not None
    light_first = red and (not lead or (truth.light_distance or 0.0) < truth.lead_distance)
    if light_first and v_end < 1.0:
        return "light_wait" if speed < 0.5 else "light_stop"
    if lead and speed < 0.5 and v_end < 0.5:
        return "stay"
    if lead and v_end < 1.0:
        return "stop"
    if v_end < speed - 1.0:
        return "slow"
    if v_end > speed + 1.0:
        return "faster"
    return "keep"


def teacher_text(truth: DriveTruth, speed: float, waypoints: np.ndarray, variant: int) -> str:
    """Think-and-answer text for one frame; `variant` picks the templates (deterministic)."""
    pick = lambda options, k: options[(variant >> k) % len(options)]
    parts = [pick(_SCENE[curvature_sign(truth.road_curvature)], 0)]
    if truth.lead_distance is None:
        parts.append(pick(_LEAD["none"], 1))
    else:
        kind = "stopped" if (truth.lead_speed or 0.0) < 0.2 else "moving"
        parts.append(pick(_LEAD[kind], 1).format(d=int(round(truth.lead_distance))))
    if truth.light_state != "none":
        parts.append(_LIGHT.format(state=truth.light_state))
    parts.append(pick(_LANE, 2).format(lane=LANES[min(max(truth.lane, 0), 2)]))
    parts.append(f"Plan: {_PLAN[plan_of(truth, speed, waypoints)]}")
    step = WAYPOINT_ROUNDING
    rounded = np.round(np.asarray(waypoints, np.float64) / step) * step
    return " ".join(parts) + " " + format_waypoints(rounded)


def answer_facts(text: str) -> dict:
    """The facts an answer states, read back from the teacher's templates: bend
    ('straight' | 'left' | 'right' | None), lead gap (m; inf: says no car; None: says
    nothing), lane ('left' | 'middle' | 'right' | None), light state (or None)."""
    import re
    t = text.lower()
    bend = ("left" if re.search(r"(bends|curves) (to the )?left", t) else
            "right" if re.search(r"(bends|curves) (to the )?right", t) else
            "straight" if "straight" in t.split("plan:")[0] else None)
    m = re.search(r"(\d+) m ahead", t)
    gap = float(m.group(1)) if m else (float("inf") if ("no vehicle" in t or "clear" in t)
                                       else None)
    m = re.search(r"in the (left|middle|right) lane", t)
    light = re.search(r"light ahead is (red|yellow|green)", t)
    return {"bend": bend, "lead_gap": gap, "lane": m.group(1) if m else None,
            "light": light.group(1) if light else None}
