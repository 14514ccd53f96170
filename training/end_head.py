"""The end-of-instruction head, fitted on the histories the loop really has.

The drives' truth holds `end` on the END_TAIL frames after a manoeuvre completes, and
the features reset the history on each of them (as the loop does after P(end) fires), so
every tail frame is a one-frame episode labelled end, while almost every other sample has
a longer history. Fitted on that, the head learns "one frame of history means the end":
in the loop the first frame then gives P(end) ~0.96, the history resets, the next frame
is again a first frame, and the loop resets on every tick (bench/heldout.py saw end
precision 0.07 and 7% of frames without a wrong reset).

So the head is fitted on each episode's rows and on every sample again as a one-frame
history ([instruction][its 4 tokens][its notice]: what the loop has on the tick after any
reset), with the backbone and llm_proj frozen: the rows are computed once, then the head
(LMDrive's Linear-ReLU-Linear) is fitted afresh on them, its input standardised and the
standardisation folded into the first layer (training.fit.fold_input_norm).

    python -m training.end_head --heads IN.safetensors --out OUT.safetensors
        refits the end head of a heads checkpoint on the default recipe's drives
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from edge.config import TOKENS_PER_FRAME
from edge.model.dsdrive import DSDrive, mlp_head
from training.bridge import Episode, episode_rows, episodes
from training.features import DriveSamples


@dataclass(frozen=True)
class EndFitOptions:
    # full-batch AdamW on the frozen rows; on the smol recipe's rows (held out 1000-1003,
    # threshold 0.75) 100-600 steps at 1e-3-3e-3 all gave episode precision 0.94-0.98,
    # recall 0.35-0.48, one-frame false fires 1.5-4%: this one fired least
    steps: int = 200
    lr: float = 1e-3
    weight_decay: float = 0.05
    seed: int = 0


@dataclass
class EndRows:
    hidden: np.ndarray              # [M, D] final-norm row of each sample's last frame token
    end: np.ndarray                 # [M] bool: the truth
    single: np.ndarray              # [M] bool: the sample seen as a one-frame history


def _single_rows(model: DSDrive, drive: DriveSamples, ep: Episode, rows: np.ndarray
                 ) -> torch.Tensor:
    """[len(rows), D]: each sample as the only frame of its history."""
    bb = model.llm_model
    instr = bb.embed_tokens(torch.tensor(ep.instruction))                   # [Li, D]
    tokens = model.llm_proj(torch.from_numpy(drive.bridge[rows]))          # [n, 4, D]
    out = torch.empty(len(rows), tokens.shape[-1])
    plain = [k for k, r in enumerate(rows) if not drive.notices[r]]
    if plain:
        x = torch.cat([instr.expand(len(plain), -1, -1), tokens[plain]], 1)
        out[plain] = bb(x)[:, -1]
    for k, r in enumerate(rows):
        if drive.notices[r]:
            x = torch.cat([instr, tokens[k], bb.embed_tokens(torch.tensor(drive.notices[r]))])
            out[k] = bb(x[None])[0, len(ep.instruction) + TOKENS_PER_FRAME - 1]
    return out


@torch.no_grad()
def end_rows(model: DSDrive, drives: list[DriveSamples],
             progress: Callable[[int, int], None] = lambda i, n: None) -> EndRows:
    """Every sample's row in its episode, and again (samples past an episode's first) as a
    one-frame history."""
    hidden, end, single = [], [], []
    eps = episodes(drives)
    for i, ep in enumerate(eps):
        progress(i, len(eps))
        drive = drives[ep.drive]
        hidden.append(episode_rows(model, drive, ep)[:, -1].numpy())
        end.append(drive.end[ep.rows])
        single.append(np.zeros(len(ep.rows), bool))
        if len(ep.rows) > 1:
            later = ep.rows[1:]
            hidden.append(_single_rows(model, drive, ep, later).numpy())
            end.append(drive.end[later])
            single.append(np.ones(len(later), bool))
    progress(len(eps), len(eps))
    return EndRows(np.concatenate(hidden).astype(np.float32), np.concatenate(end).astype(bool),
                   np.concatenate(single))


def fit_end_head(model: DSDrive, rows: EndRows, opts: EndFitOptions,
                 progress: Callable[[int, int, float], None] = lambda s, n, l: None
                 ) -> list[float]:
    """Replace model.end_predictor with one fitted on `rows` (CE); returns the losses."""
    from training.fit import fold_input_norm, input_norm
    torch.manual_seed(opts.seed)
    head = mlp_head(rows.hidden.shape[1], 2)
    mean, std = input_norm(rows.hidden)
    x = (torch.from_numpy(rows.hidden) - mean) / std
    y = torch.from_numpy(rows.end.astype(np.int64))
    optim = torch.optim.AdamW(head.parameters(), lr=opts.lr, weight_decay=opts.weight_decay)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(optim, opts.steps, eta_min=opts.lr * 0.1)
    losses = []
    for s in range(opts.steps):
        loss = F.cross_entropy(head(x), y)
        optim.zero_grad(set_to_none=True)
        loss.backward()
        optim.step()
        sched.step()
        losses.append(float(loss.detach()))
        progress(s + 1, opts.steps, losses[-1])
    fold_input_norm(head, mean, std)
    model.end_predictor.load_state_dict(head.state_dict())
    return losses


@torch.no_grad()
def end_metrics(model: DSDrive, rows: EndRows, threshold: float) -> dict:
    """Precision / recall of P(end) > threshold, over the episodes' rows and over the
    one-frame histories, and how often a one-frame history that ends nothing fires (the
    loop's reset-every-tick failure)."""
    from edge.heads import p_end_from_logits
    logits = model.end_predictor(torch.from_numpy(rows.hidden)).numpy()
    pred = np.array([p_end_from_logits(z) for z in logits]) > threshold

    def pr(mask):
        t, p = rows.end[mask], pred[mask]
        return {"samples": int(mask.sum()), "positives": int(t.sum()),
                "precision": float(t[p].mean()) if p.any() else None,
                "recall": float(p[t].mean()) if t.any() else None}
    neg_single = rows.single & ~rows.end
    return {"threshold": threshold, "episodes": pr(~rows.single), "one_frame": pr(rows.single),
            "one_frame_false_fire": float(pred[neg_single].mean()) if neg_single.any() else None}


def refit_main(argv=None) -> int:
    """Refit the end head of a heads checkpoint on the default recipe's drives (the
    features come from the home's cache, or are encoded once)."""
    import argparse
    import json
    import sys
    from dataclasses import asdict, replace
    from pathlib import Path
    from edge.files import AtomicFile
    from edge.model.build import build_model, default_weights
    from quantize.pipeline import load_tokenizer
    from training.default import RECIPES
    from training.train import (TrainError, _samples, check_output, parse_sources,
                                refit_end, report_path_for, save_checkpoint)
    ap = argparse.ArgumentParser(description="refit the end head of a heads checkpoint")
    ap.add_argument("--preset", default="smol", choices=sorted(RECIPES))
    ap.add_argument("--heads", type=Path, required=True, help="the heads checkpoint to refit")
    ap.add_argument("--out", type=Path, required=True, help="the refitted .safetensors")
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args(argv)
    recipe = RECIPES[a.preset]
    try:
        check_output(a.out)
        if not a.heads.is_file():
            raise TrainError(f"--heads {a.heads}: no such file")
    except TrainError as e:
        print(f"end_head: {e}", file=sys.stderr)
        return 2
    torch.set_num_threads(max(1, a.threads))
    from edge.config import get_preset
    cfg = get_preset(a.preset)
    model, _ = build_model(cfg, replace(default_weights(cfg), lmdrive=str(a.heads)))
    model.eval()
    tok = load_tokenizer(None, cfg)
    say = lambda m: print(m, flush=True)                                  # noqa: E731
    drives = (parse_sources(recipe.sources, recipe.frames),
              parse_sources(recipe.holdout, recipe.frames))
    train_s, held_s = _samples(model, tok, cfg, drives, say, lambda m: None)
    opts = recipe.end or EndFitOptions()
    report = refit_end(model, cfg, opts, train_s, held_s, say, lambda m: None)
    from safetensors import safe_open
    with safe_open(str(a.heads), "pt") as f:
        meta = dict(f.metadata() or {})
    meta.update(end_refit=json.dumps(asdict(opts)), end_refit_of=a.heads.name)
    # the old recipe key would claim a recipe these heads were not made by
    save_checkpoint(model, a.out, {k: v for k, v in meta.items() if k not in ("format", "recipe")})
    with AtomicFile(report_path_for(a.out)) as tmp:
        tmp.path.write_text(json.dumps({"format": "dsdrive-edge-heads-report", "end_fit": report,
                                        "heads": str(a.heads)}, indent=1))
    h = report["heldout"]
    say(f"{a.out}: held-out end flag, episodes P {h['episodes']['precision']} R "
        f"{h['episodes']['recall']}; one-frame false fires {h['one_frame_false_fire']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(refit_main())
