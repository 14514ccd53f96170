"""The backbone over whole episodes: hidden rows for every sample, and fitting llm_proj.

An episode (one history) is the sequence the runtime builds tick by tick:
[instruction][4 tokens of frame 0][notice?][4 of frame 4]... Attention is causal and the
strided frames are the stable prefix, so ONE full causal pass over it gives, at each
frame's 4 token rows, exactly the hidden rows the runtime's cached step computes on the
tick where that frame is the newest (MODEL_SPEC 5). Training uses that: the frame tokens
are llm_proj(Q-Former output), so gradients reach llm_proj (LMDrive trains it; the
backbone stays frozen) through every later position of the episode.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from edge.config import TOKENS_PER_FRAME
from edge.model.dsdrive import DSDrive
from training.features import DriveSamples


@dataclass(frozen=True)
class BridgeFitOptions:
    epochs: float = 12.0            # passes over the episodes
    steps: int | None = None        # optimizer steps (one episode each); None: from epochs
    lr: float = 3e-3               # 1e-3 was slower to fit in a 4-minute budget
    weight_decay: float = 0.05     # 0.5: held-out ADE 1.84 m against 1.66 (one run each)
    warmup: int = 10                # steps
    lambda_wp: float = 1.0          # L1, m
    lambda_end: float = 0.2         # CE; LMDrive's weight
    time_budget_s: float | None = None
    seed: int = 0


@dataclass
class Episode:
    drive: int                      # index into the drives list
    rows: np.ndarray                # [n] sample indices within that drive, in order
    instruction: list[int]


def episodes(drives: list[DriveSamples]) -> list[Episode]:
    return [Episode(d, np.flatnonzero(s.episode == e), s.instructions[int(e)])
            for d, s in enumerate(drives) for e in np.unique(s.episode)]


def episode_rows(model: DSDrive, drive: DriveSamples, ep: Episode) -> torch.Tensor:
    """Final-norm hidden rows of the episode's frames [n, 4, D] (grad flows to llm_proj
    when enabled)."""
    bb = model.llm_model
    parts, starts, pos = [bb.embed_tokens(torch.tensor(ep.instruction))], [], len(ep.instruction)
    tokens = model.llm_proj(torch.from_numpy(drive.bridge[ep.rows]))          # [n, 4, D]
    for k, r in enumerate(ep.rows):
        parts.append(tokens[k])
        starts.append(pos)
        pos += TOKENS_PER_FRAME
        if drive.notices[r]:
            parts.append(bb.embed_tokens(torch.tensor(drive.notices[r])))
            pos += len(drive.notices[r])
    if pos > model.cfg.max_seq_len:
        raise ValueError(f"an episode of {pos} tokens exceeds the backbone's "
                         f"{model.cfg.max_seq_len}")
    hidden = bb(torch.cat(parts)[None])[0]                                    # [T, D]
    idx = torch.tensor(starts)[:, None] + torch.arange(TOKENS_PER_FRAME)[None]
    return hidden[idx]


@torch.no_grad()
def fill_context(model: DSDrive, drives: list[DriveSamples]) -> None:
    """Set every drive's context [N, C, D] / context_len [N] for the current llm_proj:
    the newest `context_frames` kept frames' rows of the sample's episode, oldest first."""
    cf = model.cfg.reasoning.context_frames
    C = cf * TOKENS_PER_FRAME
    D = model.cfg.backbone.dim
    for drive in drives:
        drive.context = np.zeros((len(drive.frame), C, D), np.float32)
        drive.context_len = np.zeros(len(drive.frame), np.int64)
    for ep in episodes(drives):
        drive = drives[ep.drive]
        rows = episode_rows(model, drive, ep).numpy()                          # [m, 4, D]
        for k, r in enumerate(ep.rows):
            ctx = rows[max(0, k + 1 - cf):k + 1].reshape(-1, D)
            drive.context[r, :len(ctx)] = ctx
            drive.context_len[r] = len(ctx)


def _norm(model: DSDrive, drives, eps: list[Episode]) -> tuple[torch.Tensor, torch.Tensor]:
    from training.fit import input_norm
    with torch.no_grad():
        h = torch.cat([episode_rows(model, drives[e.drive], e)[:, -1] for e in eps])
    return input_norm(h.numpy())


def fit_bridge(model: DSDrive, drives: list[DriveSamples], opts: BridgeFitOptions,
               progress: Callable[[int, int, dict], None] = lambda s, n, l: None
               ) -> list[dict]:
    """Fit llm_proj, the waypoint and the end head on whole episodes (L1 + CE(end));
    returns per-step losses. The heads' input is standardised while fitting, then folded
    into their first layer (training.fit.fold_input_norm)."""
    from training.fit import Schedule, fold_input_norm
    eps = episodes(drives)
    rng = np.random.default_rng(opts.seed)
    for p in model.parameters():
        p.requires_grad_(False)
    params = [*model.llm_proj.parameters(), *model.waypoints_predictor.parameters(),
              *model.end_predictor.parameters()]
    for p in params:
        p.requires_grad_(True)
    mean, std = _norm(model, drives, eps)
    optim = torch.optim.AdamW(params, lr=opts.lr, weight_decay=opts.weight_decay)
    total = opts.steps if opts.steps is not None else max(1, int(opts.epochs * len(eps)))
    sched = Schedule(optim, total, opts.warmup, opts.time_budget_s, probe=5)
    history, stop = [], False
    model.train()
    model.visual_encoder.eval()                 # frozen (its BatchNorm keeps its statistics)
    while not stop:
        ep = eps[rng.integers(len(eps))]
        drive = drives[ep.drive]
        hidden = (episode_rows(model, drive, ep)[:, -1] - mean) / std         # [n, D]
        wp, end_logits = model.heads(hidden)
        l_wp = F.l1_loss(wp, torch.from_numpy(drive.waypoints[ep.rows]))
        l_end = F.cross_entropy(end_logits, torch.from_numpy(drive.end[ep.rows].astype(np.int64)))
        loss = opts.lambda_wp * l_wp + opts.lambda_end * l_end
        optim.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        optim.step()
        history.append({"total": float(loss.detach()), "waypoints": float(l_wp.detach()),
                        "end": float(l_end.detach())})
        stop = sched.advance()
        progress(sched.step, sched.total, history[-1])
    model.eval()
    for head in (model.waypoints_predictor, model.end_predictor):
        fold_input_norm(head, mean, std)
    for p in model.parameters():
        p.requires_grad_(False)
    return history
