"""The Orin projection side by side (issue "real time on two CPU cores", item 6): bundles
(the compact default, the LMDrive-sized one) on orin, orin-nx-16gb and orin-nano-8gb,
from each stage graph's counted work and each profile's peaks and efficiencies
(runtime.verdict.project, as `profile` projects): a roofline, not a measurement. The
planning step is encoder + backbone frame step + plan heads (preprocessing runs on the
device's CPU and is not modelled); DSDrive's paper reports 0.05 s a step on a desktop GPU.

    python bench/orin_projection.py BUNDLE [BUNDLE ...] [--profiles orin,orin-nx-16gb,...]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from runtime.bundle import load_bundle                 # noqa: E402
from runtime.profiler import count_stages              # noqa: E402
from runtime.profiles import load_profile              # noqa: E402
from runtime.verdict import project                    # noqa: E402

PAPER_MS = 50.0                # DSDrive's planning step on its desktop GPU
PLANNING = ("encoder", "backbone", "plan_heads")


def rows(bundle_dir: str, profiles: list[str]) -> list[dict]:
    bundle = load_bundle(bundle_dir)
    costs = count_stages(bundle)
    out = []
    for name in profiles:
        prof = load_profile(name)
        ms = {s: project(costs[s], prof.device, prof.projection).ms for s in costs}
        plan = sum(ms[s] for s in PLANNING)
        tokens = bundle.config.reasoning.max_new_tokens + 1
        out.append({"bundle": bundle.config.name, "profile": name, **ms, "planning": plan,
                    "gflop": sum(costs[s].flops for s in PLANNING) / 1e9,
                    "answer_s": tokens * ms["reason"] / 1e3,
                    "deadline": prof.loop.planning_deadline_ms_p99})
    return out


def table(all_rows: list[dict]) -> str:
    head = ("| bundle | profile | GFLOP a step | encoder | backbone | plan heads | planning "
            "step, ms | vs paper 50 ms | deadline | token ms | full answer s |")
    lines = [head, "|" + " --- |" * 2 + " ---: |" * 9]
    for r in all_rows:
        lines.append(f"| {r['bundle']} | {r['profile']} | {r['gflop']:.1f} | {r['encoder']:.2f} "
                     f"| {r['backbone']:.2f} | {r['plan_heads']:.2f} | {r['planning']:.2f} "
                     f"| {r['planning'] / PAPER_MS:.2f}x | {r['deadline']:g} | {r['reason']:.2f} "
                     f"| {r['answer_s']:.2f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("bundles", nargs="+", metavar="BUNDLE")
    ap.add_argument("--profiles", default="orin,orin-nx-16gb,orin-nano-8gb")
    a = ap.parse_args(argv)
    print(table([r for b in a.bundles for r in rows(b, a.profiles.split(","))]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
