"""Fit the heads on the backbone rows of cached samples (DSDrive's loss); with
planning=False the reasoning head alone, after training.bridge fitted llm_proj and the
planning heads on whole episodes.

loss = lambda1 * L1(waypoints) + lambda2 * CE(answer tokens) + lambda3 * CE(end), all
teacher-forced. The backbone's token table is frozen and tied (answer embeddings and
logits), so the answer CE runs over a candidate vocabulary: every token the teacher
uses, EOS, each one's nearest tokens in the table (the hard negatives), and `negatives`
tokens drawn afresh each step from the rest (a sampled softmax: the 49152-way logits
cost about 4x the reasoning head itself per token, forward and backward). The decoder's
repeat penalty (docs/design.md) is applied inside the training logits to the tokens the
answer has already produced, so the head learns margins that survive it at inference.
"""
from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np
import torch
import torch.nn.functional as F

from edge.history import penalised_values
from edge.model.dsdrive import DSDrive


@dataclass(frozen=True)
class FitOptions:
    steps: int                      # optimizer steps (training.train.default_fit: per preset)
    batch: int = 16
    lr: float = 1e-3
    weight_decay: float = 0.01
    warmup: int = 20
    lambda_wp: float = 1.0          # L1, m
    lambda_answer: float = 1.0      # CE, nats per token
    lambda_end: float = 0.2         # CE; LMDrive's weight
    negatives: int = 1024           # random tokens per step, on top of the hard ones
    hard_negatives: int = 16        # per teacher token: its nearest tokens by e_c . e_j
    time_budget_s: float | None = None   # stop early (after a step) when spent
    seed: int = 0


@dataclass
class Batch:
    hidden: torch.Tensor        # [B, D] the planning heads' input (newest frame, 4th token)
    context: torch.Tensor       # [B, C, D]
    context_len: int            # C: every sample of a batch has the same
    answer: torch.Tensor        # [B, A] int64 token ids, EOS appended, padded with -1
    waypoints: torch.Tensor     # [B, 5, 2]
    end: torch.Tensor           # [B] int64


class Dataset:
    """Samples stacked from every drive, bucketed by context length."""

    def __init__(self, drives, tokenizer, max_answer: int, eos_id: int | None):
        self.context = np.concatenate([d.context for d in drives])
        self.context_len = np.concatenate([d.context_len for d in drives])
        self.waypoints = np.concatenate([d.waypoints for d in drives])
        self.end = np.concatenate([d.end for d in drives]).astype(np.int64)
        self.speed = np.concatenate([d.speed for d in drives])
        self.texts = [t for d in drives for t in d.answers]
        ids = [tokenizer.encode(t)[:max_answer] for t in self.texts]
        if eos_id is not None:            # EOS ends the answer only when it fits the budget
            ids = [a + [eos_id] if len(a) < max_answer else a for a in ids]
        width = max(len(a) for a in ids)
        self.answer = np.full((len(ids), width), -1, np.int64)
        for n, a in enumerate(ids):
            self.answer[n, :len(a)] = a
        self.hidden = np.stack([c[n - 1] for c, n in zip(self.context, self.context_len)])

    def __len__(self) -> int:
        return len(self.end)

    def vocabulary(self) -> np.ndarray:
        return np.unique(self.answer[self.answer >= 0])

    def batch(self, idx: np.ndarray) -> Batch:
        c = int(self.context_len[idx].max())
        a = self.answer[idx]
        a = a[:, :int((a >= 0).sum(1).max())]
        return Batch(torch.from_numpy(self.hidden[idx]), torch.from_numpy(self.context[idx, :c]),
                     c, torch.from_numpy(a), torch.from_numpy(self.waypoints[idx]),
                     torch.from_numpy(self.end[idx]))

    def batches(self, rng: np.random.Generator, size: int):
        """Endless shuffled batches, each from one context-length bucket."""
        buckets = [np.flatnonzero(self.context_len == c) for c in np.unique(self.context_len)]
        weights = np.array([len(b) for b in buckets], np.float64)
        while True:
            b = buckets[rng.choice(len(buckets), p=weights / weights.sum())]
            yield self.batch(rng.choice(b, min(size, len(b)), replace=False))


def answer_inputs(model: DSDrive, batch: Batch, bos_id: int) -> tuple[torch.Tensor, torch.Tensor]:
    """[context ; BOS ; answer[:-1]] embeds [B, C+A, D] and the target mask [B, A]."""
    emb = model.llm_model.embed_tokens
    a = batch.answer
    valid = a >= 0
    prev = torch.cat([torch.full_like(a[:, :1], bos_id), a[:, :-1].clamp(min=0)], 1)
    return torch.cat([batch.context, emb(prev).detach()], 1), valid


def penalised(logits: torch.Tensor, seen: torch.Tensor, p: float) -> torch.Tensor:
    """The decoder's repeat penalty where `seen` (bool, logits' shape) is set."""
    if p == 1.0:
        return logits
    return torch.where(seen, penalised_values(logits, p, torch.where), logits)


def seen_before(answer: torch.Tensor, cand: torch.Tensor) -> torch.Tensor:
    """[B, A] ids (-1 pad), [K] candidates -> [B, A, K]: candidate k was generated before
    position t (the penalty set when predicting answer[t])."""
    hit = (answer[:, :, None] == cand[None, None, :]).to(torch.int32)      # [B, A, K]
    return hit.cumsum(1) - hit > 0


def losses(model: DSDrive, batch: Batch, cand: torch.Tensor, bos_id: int,
           opts: FitOptions, norm: tuple[torch.Tensor, torch.Tensor] | None = None
           ) -> dict[str, torch.Tensor]:
    """The three losses (and their weighted sum under 'total') of one batch. norm: the
    planning heads' input is standardised, (hidden - mean) / std, while fitting."""
    hidden = batch.hidden if norm is None else (batch.hidden - norm[0]) / norm[1]
    wp, end_logits = model.heads(hidden)
    l_wp = F.l1_loss(wp, batch.waypoints)
    l_end = F.cross_entropy(end_logits, batch.end)
    x, valid = answer_inputs(model, batch, bos_id)
    hid = model.reasoning_head(x)[:, batch.context_len:]                      # [B, A, D]
    table = model.llm_model.embed_tokens.weight.detach()
    logits = hid @ table[cand].T                                               # [B, A, K]
    logits = penalised(logits, seen_before(batch.answer, cand),
                       model.cfg.reasoning.repeat_penalty)
    lookup = torch.full((int(table.shape[0]),), -1, dtype=torch.long)
    lookup[cand] = torch.arange(len(cand))
    target = lookup[batch.answer.clamp(min=0)]
    l_ans = F.cross_entropy(logits[valid], target[valid])
    total = opts.lambda_wp * l_wp + opts.lambda_answer * l_ans + opts.lambda_end * l_end
    return {"total": total, "waypoints": l_wp, "answer": l_ans, "end": l_end}


def input_norm(hidden: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-feature mean and std [D] of the planning heads' input (std floored)."""
    h = torch.from_numpy(hidden).double()
    mean, std = h.mean(0), h.std(0)
    return mean.float(), std.clamp(min=1e-3 * float(std.max()) + 1e-6).float()


@torch.no_grad()
def fold_input_norm(head: torch.nn.Sequential, mean: torch.Tensor, std: torch.Tensor) -> None:
    """Linear(W, b) on (x - mean) / std == Linear(W / std, b - (W / std) mean) on x: the
    standardisation moves into the first layer, the module keeps LMDrive's shape."""
    lin = head[0]
    w = lin.weight / std
    lin.bias.sub_(w @ mean)
    lin.weight.copy_(w)


@torch.no_grad()
def hard_negatives(table: torch.Tensor, vocab: torch.Tensor, k: int) -> torch.Tensor:
    """The k tokens outside vocab with the largest e_c . e_j for each teacher token c: the
    ones a hidden state pushed toward e_c scores highest, so the sampled softmax must see
    them every step (the table is tied and frozen). -> [<= k * len(vocab)] ids."""
    if k <= 0:
        return vocab[:0]
    scores = table[vocab] @ table.T                               # [K, V]
    scores[:, vocab] = -float("inf")
    return torch.unique(scores.topk(k, dim=1).indices.reshape(-1))


def trainable_parameters(model: DSDrive, planning: bool = True) -> list[torch.nn.Parameter]:
    """The heads (the reasoning head alone when not planning); everything else frozen."""
    for p in model.parameters():
        p.requires_grad_(False)
    params = [*model.reasoning_head.parameters()]
    if planning:
        params += [*model.waypoints_predictor.parameters(), *model.end_predictor.parameters()]
    for p in params:
        p.requires_grad_(True)
    return params


class Schedule:
    """Linear warm-up then cosine to 0.1x over `total` steps; with a time budget, `total`
    shrinks after `probe` steps to the steps that fit, and `advance` says stop once spent."""

    def __init__(self, optim, steps: int, warmup: int, budget_s: float | None, probe: int):
        self.total, self.warmup, self.budget_s, self.probe = steps, warmup, budget_s, probe
        self.step, self.t0 = 0, time.perf_counter()
        self.sched = torch.optim.lr_scheduler.LambdaLR(optim, self.factor)

    def factor(self, s: int) -> float:
        return (min(1.0, (s + 1) / self.warmup)
                * (0.1 + 0.45 * (1 + math.cos(math.pi * min(s, self.total) / self.total))))

    def advance(self) -> bool:
        """After an optimizer step: step the rate; True when fitting should stop."""
        self.sched.step()
        self.step += 1
        spent = time.perf_counter() - self.t0
        if self.budget_s is not None and self.step == self.probe:
            self.total = max(self.step, min(self.total, int(self.budget_s / (spent / self.step))))
        over = self.budget_s is not None and spent > self.budget_s
        return over or self.step >= self.total


def fit(model: DSDrive, data: Dataset, bos_id: int, eos_id: int | None, opts: FitOptions,
        progress: Callable[[int, int, dict], None] = lambda s, n, l: None,
        planning: bool = True) -> list[dict]:
    """Train the heads in place; returns the per-step losses (floats). planning=False fits
    the reasoning head alone (training.bridge fitted the planning heads)."""
    rng = np.random.default_rng(opts.seed)
    gen = torch.Generator().manual_seed(opts.seed)
    params = trainable_parameters(model, planning)
    if not planning:
        opts = replace(opts, lambda_wp=0.0, lambda_end=0.0)
    optim = torch.optim.AdamW(params, lr=opts.lr, weight_decay=opts.weight_decay)
    vocab = torch.from_numpy(data.vocabulary())
    if eos_id is not None:
        vocab = torch.unique(torch.cat([vocab, torch.tensor([eos_id])]))
    vocab = torch.cat([vocab, hard_negatives(model.llm_model.embed_tokens.weight.detach(),
                                             vocab, opts.hard_negatives)])
    others = torch.ones(model.llm_model.embed_tokens.weight.shape[0], dtype=torch.bool)
    others[vocab] = False
    others = torch.nonzero(others)[:, 0]
    norm = input_norm(data.hidden)
    model.train()
    model.visual_encoder.eval()                 # frozen (its BatchNorm keeps its statistics)
    batches = data.batches(rng, opts.batch)
    sched = Schedule(optim, opts.steps, opts.warmup, opts.time_budget_s, probe=3)
    history, stop = [], False
    while not stop:
        neg = others[torch.randperm(len(others), generator=gen)[:opts.negatives]]
        cand = torch.cat([vocab, neg])
        out = losses(model, next(batches), cand, bos_id, opts, norm)
        optim.zero_grad(set_to_none=True)
        out["total"].backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        optim.step()
        history.append({k: float(v.detach()) for k, v in out.items()})
        stop = sched.advance()
        progress(sched.step, sched.total, history[-1])
    model.eval()
    for head in (model.waypoints_predictor, model.end_predictor) if planning else ():
        fold_input_norm(head, *norm)
    for p in model.parameters():
        p.requires_grad_(False)
    return history
