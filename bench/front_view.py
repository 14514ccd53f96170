"""The README's picture: the front camera of a held-out drive with the true boxes (green),
the planning head's waypoints (red) and the ground truth's (white), from the shipped
bundle on the runtime path.

    python bench/front_view.py [--bundle DIR] [--seed 1000] [--tick 120] [--out docs/img/front_view.png]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> None:
    from PIL import Image, ImageDraw
    from edge.paths import default_bundle_dir
    from edge.tokenizer import Tokenizer
    from runtime.bundle import load_bundle
    from runtime.loop import LoopOptions, build_loop
    from runtime.profiles import load_profile
    from runtime.stages import BundleStages
    from runtime.testing import FakeClock
    from world.render import CAMERAS, CameraRays
    from world.source import SyntheticSource
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--bundle", type=Path, default=None)
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--tick", type=int, default=120)
    ap.add_argument("--out", type=Path, default=Path("docs/img/front_view.png"))
    a = ap.parse_args()
    bundle = load_bundle(a.bundle or default_bundle_dir())
    profile = load_profile("cpu-2core")
    src = SyntheticSource(seed=a.seed)
    frames = [src.frame_at(i) for i in range(a.tick + 1)]
    clock, recs = FakeClock(), []
    loop = build_loop(bundle, profile, BundleStages(bundle, profile), iter(frames),
                      Tokenizer.from_file(bundle.tokenizer_path),
                      LoopOptions(reasoning=False, clock=clock, sleep=clock.sleep,
                                  observers=(recs.append,)))
    loop.run()
    loop.close()
    f, rec = frames[a.tick], recs[a.tick]
    rays = CameraRays(CAMERAS[0])
    img = Image.fromarray(f.front)
    draw = ImageDraw.Draw(img)
    s = CAMERAS[0].scale

    def px(points):                          # rig [K, 3] -> full-resolution pixels
        x, y, d = rays.project(np.asarray(points, float))
        return [(float(u) * s, float(v) * s) for u, v, dd in zip(x, y, d) if dd > 0.5]
    for b in f.truth.box_array():
        x, y, _, ln, wd, ht, yaw, _ = b
        c, sn = np.cos(yaw), np.sin(yaw)
        corners = [(x + c * dx - sn * dy, y + sn * dx + c * dy, z)
                   for z in (0.0, ht) for dx, dy in ((-ln / 2, -wd / 2), (-ln / 2, wd / 2),
                                                     (ln / 2, wd / 2), (ln / 2, -wd / 2))]
        pts = px(corners)
        if len(pts) == 8:
            for i in range(4):
                for j, k in ((i, (i + 1) % 4), (i + 4, (i + 1) % 4 + 4), (i, i + 4)):
                    draw.line([pts[j], pts[k]], fill=(40, 230, 60), width=3)
    for wp, colour in ((src.waypoints_at(a.tick), (255, 255, 255)), (rec.waypoints, (255, 40, 40))):
        rig = [(-float(v), -float(u), 0.0) for u, v in wp]          # model (+x right, -y fwd)
        for u, v in px(rig):
            draw.ellipse([u - 9, v - 9, u + 9, v + 9], outline=colour, width=4)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    img.resize((800, 600)).save(a.out)
    print(f"{a.out}: seed {a.seed} tick {a.tick}, {len(f.truth.boxes)} boxes, plan "
          f"{np.round(rec.waypoints, 1).tolist()}")


if __name__ == "__main__":
    main()
