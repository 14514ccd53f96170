"""The default bundle's trained heads: one recipe per preset, trained once per home.

`dsdrive-edge quantize` with no `--weights lmdrive=` asks `default_heads(preset)` for the
heads of the default bundle. The checkpoint lives at
$DSDRIVE_EDGE_HOME/training/heads-<preset>-default.safetensors; it is reused while its
metadata names this recipe (the hash of the recipe's options and the feature cache's
version), and trained anew otherwise (features are cached too, so a retrain after a
recipe change reuses every drive it already encoded). Presets without a recipe (tiny,
llama-1b) keep seeded heads.
"""
from __future__ import annotations

import hashlib
import json
from collections.abc import Callable
from dataclasses import asdict, replace
from pathlib import Path

from training.bridge import BridgeFitOptions
from training.features import FEATURES_VERSION
from training.fit import FitOptions
from training.train import CHECKPOINT_FORMAT, TrainOptions, TrainResult, is_ours, train

# Fixed step counts, so the heads (and every figure measured on them) are the same on a
# fast host and a slow one (time boxes made the int8 waypoint p99 move 0.14-0.22 m between
# retrains). Seeds 0 (what `run --source synthetic` drives), 1 (quantize's evaluation
# frames) and 10-39 (the perception stage's) are not trained on here; held out: 1000-1003.
# The world's drives (world/): 16 of 60 s (about 2400 samples; only the strided frames
# are rendered and encoded, ~0.1 s each with the compact encoder), two fits of fixed step
# counts. This recipe made the heads the repository ships (edge/model/weights/README.md).
RECIPES: dict[str, TrainOptions] = {
    "smol": TrainOptions(preset="smol", sources=["synthetic:2-17"],
                         holdout=["synthetic:1000-1003"], frames=600, answers=40, threads=2,
                         fit=FitOptions(steps=400, batch=16),
                         bridge=BridgeFitOptions(steps=1500)),
}


def recipe_key(opts: TrainOptions) -> str:
    """A short hash of what makes the heads: the options (less the output path), the
    feature cache's version and the checkpoint format."""
    d = {k: v for k, v in asdict(opts).items() if k != "out"}
    text = json.dumps({"train": d, "features": FEATURES_VERSION, "format": CHECKPOINT_FORMAT},
                      sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def default_heads_path(preset: str) -> Path:
    from edge.paths import home
    return home() / "training" / f"heads-{preset}-default.safetensors"


def stored_recipe(path: Path) -> str | None:
    """The recipe key in a checkpoint of ours, None for anything else."""
    if not is_ours(path):
        return None
    from safetensors import safe_open
    with safe_open(str(path), "pt") as f:
        return (f.metadata() or {}).get("recipe")


def default_heads(preset: str, log: Callable[[str], None] = lambda m: None,
                  status: Callable[[str], None] = lambda m: None
                  ) -> tuple[Path, TrainResult | None] | None:
    """(checkpoint, the training result or None when reused) for `preset`'s recipe, or
    None when the preset has none. Raises TrainError / TrainingDataError (one line)."""
    opts = RECIPES.get(preset)
    if opts is None:
        return None
    path = default_heads_path(preset)
    key = recipe_key(opts)
    if stored_recipe(path) == key:
        log(f"heads: reusing {path} (recipe {key})")
        return path, None
    log(f"heads: training the {preset} default heads once for this home, "
        f"into {path} (recipe {key})")
    return path, train(replace(opts, out=path), log, status, recipe=key)
