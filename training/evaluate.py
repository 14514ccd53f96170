"""Held-out metrics of trained heads: waypoints against constant velocity, end, answers."""
from __future__ import annotations

import numpy as np
import torch

from edge.answer import parse_waypoints
from world.truth import constant_velocity_waypoints
from edge.heads import p_end_from_logits
from edge.model.dsdrive import DSDrive
from training.fit import Dataset, answer_inputs, penalised, seen_before


@torch.no_grad()
def planning_metrics(model: DSDrive, data: Dataset) -> dict:
    """ADE / FDE of the waypoint head and of constant velocity on the same frames; end."""
    wp, end_logits = model.heads(torch.from_numpy(data.hidden))
    wp = wp.numpy()
    gt = data.waypoints
    cv = np.stack([constant_velocity_waypoints(v) for v in data.speed])
    err = np.linalg.norm(wp - gt, axis=-1)            # [N, 5] m
    cv_err = np.linalg.norm(cv - gt, axis=-1)
    p_end = np.array([p_end_from_logits(z) for z in end_logits.numpy()])
    pred = p_end > 0.5
    true = data.end.astype(bool)
    return {
        "frames": int(len(gt)),
        "ade_m": float(err.mean()), "cv_ade_m": float(cv_err.mean()),
        "ade_over_cv": float(err.mean() / max(cv_err.mean(), 1e-9)),
        "fde_m": float(err[:, -1].mean()), "fde_p99_m": float(np.percentile(err[:, -1], 99)),
        "cv_fde_m": float(cv_err[:, -1].mean()),
        "cv_fde_p99_m": float(np.percentile(cv_err[:, -1], 99)),
        "end_positives": int(true.sum()),
        "end_accuracy": float((pred == true).mean()),
        "end_recall": float(pred[true].mean()) if true.any() else None,
        "end_precision": float(true[pred].mean()) if pred.any() else None,
    }


@torch.no_grad()
def teacher_forced_accuracy(model: DSDrive, data: Dataset, bos_id: int, idx: np.ndarray,
                            batch: int = 8) -> float:
    """Share of teacher tokens (EOS included) that are the full-vocabulary argmax, with the
    repeat penalty applied as the decoder would after a correct prefix."""
    table = model.llm_model.embed_tokens.weight
    every = torch.arange(table.shape[0])
    right = total = 0
    p = model.cfg.reasoning.repeat_penalty
    for c in np.unique(data.context_len[idx]):
        rows = idx[data.context_len[idx] == c]
        for s in range(0, len(rows), batch):
            b = data.batch(rows[s:s + batch])
            x, valid = answer_inputs(model, b, bos_id)
            hid = model.reasoning_head(x)[:, b.context_len:]
            logits = hid @ table.T                                         # [B, A, V]
            logits = penalised(logits, seen_before(b.answer, every), p)
            hit = (logits.argmax(-1) == b.answer) & valid
            right += int(hit.sum())
            total += int(valid.sum())
    return right / max(total, 1)


@torch.no_grad()
def answer_metrics(model: DSDrive, data: Dataset, tokenizer, idx: np.ndarray) -> dict:
    """Greedy answers (the runtime's decoding) on key frames: parse rate, their waypoints
    against the planning head's and the ground truth's; three examples."""
    wp_head, _ = model.heads(torch.from_numpy(data.hidden[idx]))
    parsed, to_head, to_gt, examples = 0, [], [], []
    for n, k in enumerate(idx):
        ctx = torch.from_numpy(data.context[k, :data.context_len[k]])
        ids = model.reason(ctx, tokenizer.bos_id, tokenizer.eos_id)
        text = tokenizer.decode(ids)
        wp = parse_waypoints(text)
        if wp is not None:
            parsed += 1
            to_head.append(float(np.linalg.norm(wp - wp_head[n].numpy(), axis=-1).mean()))
            to_gt.append(float(np.linalg.norm(wp - data.waypoints[k], axis=-1).mean()))
        if len(examples) < 3:
            examples.append({"answer": text, "teacher": data.texts[k]})
    return {
        "answers": int(len(idx)), "parse_rate": parsed / max(len(idx), 1),
        "to_planning_head_m": float(np.mean(to_head)) if to_head else None,
        "to_ground_truth_m": float(np.mean(to_gt)) if to_gt else None,
        "examples": examples,
    }
