"""The perception stage (LMDrive's stage 1, `dsdrive-edge train --stage perception`): the
vision encoder, ln_vision, the Q-Former and its query tokens learn to see, from synthetic
drives with the world's truth as targets. The backbone is not involved.

LMDrive's pretraining losses on the encoder's decoder queries (train_pretrain.py weights
detection 0.5, waypoints 0.5, light 0.1): a detection grid on the BEV queries (a car's
centre marks its cell: objectness, offset, yaw, size, speed), waypoints from the 5
waypoint queries, the light's state and distance from the light query. Then, so that the
4 tokens the backbone reads carry the facts the heads and answers need, a probe on the
Q-Former's output learns lane, bend, light, lead car, speed and waypoints (weight 0.5,
0.2 each class). BatchNorm trains here (and only here).
"""
from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from edge.config import N_WAYPOINTS, ModelConfig
from training.perception_data import DET_CHANNELS, FACTS, PerceptionCache, from_u8
from world.truth import LIGHT_STATES, constant_velocity_waypoints

PARTS = ("visual_encoder", "ln_vision", "Qformer", "query_tokens")
DERIVED = ("Qformer.bert.embeddings.word_embeddings.weight",)   # words_from_backbone: derived
N_LIGHT = len(LIGHT_STATES)
# probe outputs: lane 3, bend 3, light 4, lead 1 logit, FACTS minus "lead", 10 waypoints
_REG = tuple(f for f in FACTS if f != "lead")
PROBE_OUT = 3 + 3 + N_LIGHT + 1 + len(_REG) + 2 * N_WAYPOINTS
WEIGHTS = {"det": 0.5, "waypoints": 0.5, "light": 0.1, "probe_waypoints": 0.5,
           "probe_classes": 0.2, "probe_facts": 0.2}


class PerceptionHeads(nn.Module):
    """Training-only readouts: det/light/wp on the encoder's queries, probe on the
    Q-Former's 4 output tokens."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        c, h = cfg.vision.d_model, cfg.qformer.hidden
        self.det = nn.Linear(c, DET_CHANNELS)
        self.light = nn.Linear(c, N_LIGHT + 1)
        self.wp = nn.Linear(c, 2)
        self.probe = nn.Sequential(nn.Linear(4 * h, 256), nn.ReLU(), nn.Linear(256, PROBE_OUT))

    def forward(self, hs: torch.Tensor, q: torch.Tensor, n_bev: int) -> dict[str, torch.Tensor]:
        b = hs.shape[0]
        p = self.probe(q.reshape(b, -1))
        k = np.cumsum([0, 3, 3, N_LIGHT, 1, len(_REG), 2 * N_WAYPOINTS])
        return {"det": self.det(hs[:, :n_bev]), "light": self.light(hs[:, n_bev]),
                "waypoints": self.wp(hs[:, n_bev + 1:n_bev + 1 + N_WAYPOINTS]) * 10.0,
                "lane": p[:, k[0]:k[1]], "bend": p[:, k[1]:k[2]], "probe_light": p[:, k[2]:k[3]],
                "lead": p[:, k[3]], "facts": p[:, k[4]:k[5]],
                "probe_waypoints": p[:, k[5]:k[6]].reshape(b, N_WAYPOINTS, 2) * 10.0}


def batch_tensors(cache: PerceptionCache, rows: np.ndarray, pillar_cells) -> dict:
    """Model inputs and targets of cache rows (sorted for the memory map)."""
    a = cache.arrays
    rows = np.sort(rows)
    n = int(a["npoints"][rows].max(initial=1))
    lidar = torch.from_numpy(a["lidar"][rows][:, :max(n, 1)].astype(np.float32))
    npts = torch.from_numpy(a["npoints"][rows].astype(np.int64))
    sides = from_u8(a["sides"][rows])                                     # [B, 4, 3, S, S]
    t = lambda k: torch.from_numpy(np.ascontiguousarray(a[k][rows]))
    return {"front": torch.from_numpy(from_u8(a["front"][rows])),
            "left": torch.from_numpy(sides[:, 0]), "right": torch.from_numpy(sides[:, 1]),
            "rear": torch.from_numpy(sides[:, 2]), "focus": torch.from_numpy(sides[:, 3]),
            "lidar": lidar, "lidar_cells": pillar_cells(lidar, npts),
            "speed": t("speed")[:, None], "ids": t("ids"), "mask": t("mask"),
            "det": t("det"), "waypoints": t("waypoints"), "facts": t("facts"),
            "classes": t("classes")}


SENSORS = ("front", "left", "right", "rear", "focus", "lidar", "lidar_cells", "speed")


def mirror(x: dict, flip: torch.Tensor, swap_ids: dict[int, int], pillar_cells, bev: int) -> dict:
    """The world mirrored left-right for the samples where flip [B] is True: images
    flipped (left and right views swapped), LiDAR y negated (cells recomputed), and every
    target mirrored (BEV columns and yaw, waypoint x, lane and bend left <-> right, lane
    offset and curvature negated); the instruction's 'left' and 'right' tokens swapped
    (swap_ids), so a lane change still says where it goes. Data, twice over, and a
    symmetry the model should have."""
    if not bool(flip.any()):
        return x
    x = dict(x)
    f = flip
    hflip = lambda t: torch.where(f.view(-1, *[1] * (t.dim() - 1)), t.flip(-1), t)
    left, right = x["left"], x["right"]
    x["left"] = hflip(torch.where(f.view(-1, 1, 1, 1), right, left))
    x["right"] = hflip(torch.where(f.view(-1, 1, 1, 1), left, right))
    for k in ("front", "rear", "focus"):
        x[k] = hflip(x[k])
    lidar = x["lidar"].clone()
    lidar[f, :, 1] = -lidar[f, :, 1]                    # rotated frame: x' forward, y' right
    valid = x["lidar_cells"] >= 0
    x["lidar"] = lidar
    cells = pillar_cells(lidar, torch.full((lidar.shape[0],), lidar.shape[1]))
    # padding rows are zeros at (0, 0): keep the original validity of each row
    x["lidar_cells"] = torch.where(valid, cells, -1)
    det = x["det"].view(-1, bev, bev, x["det"].shape[-1])
    mdet = det.flip(2).clone()
    mdet[..., 2] = torch.where(mdet[..., 0] > 0.5, 1.0 - mdet[..., 2], mdet[..., 2])
    mdet[..., 3] = -mdet[..., 3]
    x["det"] = torch.where(f.view(-1, 1, 1, 1), mdet, det).view_as(x["det"])
    wp = x["waypoints"].clone()
    wp[f, :, 0] = -wp[f, :, 0]
    x["waypoints"] = wp
    facts = x["facts"].clone()
    for name in ("lane_offset", "curvature"):
        facts[f, FACTS.index(name)] = -facts[f, FACTS.index(name)]
    x["facts"] = facts
    cls = x["classes"].clone()
    cls[f, 0] = 2 - cls[f, 0]                            # lanes 0 <-> 2
    bend = cls[f, 1]
    cls[f, 1] = torch.where(bend == 1, 2, torch.where(bend == 2, 1, bend))
    x["classes"] = cls
    ids = x["ids"].clone()
    for a, b in swap_ids.items():
        ids[f] = torch.where(x["ids"][f] == a, b, ids[f])
    x["ids"] = ids
    return x


def left_right_ids(tokenizer) -> dict[int, int]:
    """{id of 'left': id of 'right', and back} as the instructions tokenise them."""
    a = tokenizer.encode("Change to the left lane.")
    b = tokenizer.encode("Change to the right lane.")
    pairs = [(x, y) for x, y in zip(a, b) if x != y]
    return {**dict(pairs), **{y: x for x, y in pairs}} if len(a) == len(b) else {}


def forward(model, heads: PerceptionHeads, x: dict) -> dict[str, torch.Tensor]:
    enc = model.visual_encoder
    hs = enc.decode(*(x[k] for k in SENSORS))                             # [B, n_bev + 6, C]
    visual = model.ln_vision(enc.pool(hs))
    q = model.Qformer(model.query_tokens.expand(hs.shape[0], -1, -1), visual, x["ids"], x["mask"])
    return heads(hs, q, model.cfg.vision.bev_size ** 2)


def _masked_l1(pred, target):
    ok = torch.isfinite(target)
    return F.l1_loss(pred[ok], target[ok]) if ok.any() else pred.sum() * 0


def losses(p: dict, x: dict) -> dict[str, torch.Tensor]:
    det = x["det"]
    pos = det[..., 0] > 0.5
    obj = F.binary_cross_entropy_with_logits(p["det"][..., 0], det[..., 0],
                                             pos_weight=torch.tensor(10.0))
    box = F.l1_loss(p["det"][..., 1:][pos], det[..., 1:][pos]) if pos.any() else obj * 0
    cls = x["classes"]
    facts = x["facts"]
    light_d = facts[:, FACTS.index("light_distance")]
    out = {
        "det": obj + box,
        "waypoints": F.l1_loss(p["waypoints"], x["waypoints"]),
        "light": F.cross_entropy(p["light"][:, :N_LIGHT], cls[:, 2])
                 + _masked_l1(p["light"][:, N_LIGHT], light_d),
        "probe_waypoints": F.l1_loss(p["probe_waypoints"], x["waypoints"]),
        "probe_classes": (F.cross_entropy(p["lane"], cls[:, 0]) + F.cross_entropy(p["bend"], cls[:, 1])
                          + F.cross_entropy(p["probe_light"], cls[:, 2])
                          + F.binary_cross_entropy_with_logits(p["lead"], facts[:, FACTS.index("lead")])),
        "probe_facts": _masked_l1(p["facts"], facts[:, [FACTS.index(f) for f in _REG]]),
    }
    out["total"] = sum(WEIGHTS[k] * v for k, v in out.items())
    return out


@dataclass
class PerceptionOptions:
    steps: int = 3000
    batch: int = 12
    lr: float = 3e-4
    min_lr: float = 3e-5
    warmup: int = 100
    weight_decay: float = 0.01
    seed: int = 0
    checkpoint_every: int = 200
    eval_every: int = 1000
    mirror: float = 0.0          # share of training samples mirrored left-right (mirror())


def _lr(step: int, o: PerceptionOptions) -> float:
    if step < o.warmup:
        return o.lr * (step + 1) / o.warmup
    f = (step - o.warmup) / max(1, o.steps - o.warmup)
    return o.min_lr + 0.5 * (o.lr - o.min_lr) * (1 + math.cos(math.pi * min(f, 1.0)))


def trainable(model) -> list[nn.Parameter]:
    ps = [*model.visual_encoder.parameters(), *model.ln_vision.parameters(),
          *model.Qformer.parameters(), model.query_tokens]
    return [p for p in ps if p.requires_grad]


def fit(model, cache: PerceptionCache, opts: PerceptionOptions, checkpoint: Path | None = None,
        holdout: PerceptionCache | None = None, progress=lambda step, total, losses: None,
        log=lambda msg: None, swap_ids: dict[int, int] | None = None
        ) -> tuple[PerceptionHeads, dict]:
    """Train the perception parts of `model` in place; returns (heads, report). With
    `checkpoint`, the state every checkpoint_every steps goes there and a run resumes
    from it (same options)."""
    torch.manual_seed(opts.seed)
    heads = PerceptionHeads(model.cfg)
    for p in model.parameters():
        p.requires_grad_(False)
    for name in PARTS:
        part = getattr(model, name)
        for p in ([part] if isinstance(part, nn.Parameter) else part.parameters()):
            p.requires_grad_(True)
    for name in derived(model):
        model.get_parameter(name).requires_grad_(False)
    params = trainable(model) + list(heads.parameters())
    optim = torch.optim.AdamW(params, lr=opts.lr, weight_decay=opts.weight_decay)
    step, history, evals = _resume(checkpoint, opts, model, heads, optim, log)
    rng = np.random.default_rng([opts.seed, step] if step else opts.seed)  # resumed: own stream
    cells = model.visual_encoder.lidar_backbone.point_pillar_net.pillar_cells
    t0 = time.perf_counter()
    while step < opts.steps:
        model.train()
        heads.train()
        for g in optim.param_groups:
            g["lr"] = _lr(step, opts)
        x = batch_tensors(cache, rng.choice(len(cache), opts.batch, replace=False), cells)
        if opts.mirror > 0:
            flip = torch.from_numpy(rng.random(opts.batch) < opts.mirror)
            x = mirror(x, flip, swap_ids or {}, cells, model.cfg.vision.bev_size)
        out = losses(forward(model, heads, x), x)
        optim.zero_grad(set_to_none=True)
        out["total"].backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        optim.step()
        step += 1
        history.append({k: round(float(v.detach()), 4) for k, v in out.items()})
        progress(step, opts.steps, history[-1])
        if holdout is not None and (step % opts.eval_every == 0 or step == opts.steps):
            evals.append({"step": step, **evaluate(model, heads, holdout)})
            log(f"step {step}: held out {json.dumps(evals[-1])}")
        if checkpoint is not None and (step % opts.checkpoint_every == 0 or step == opts.steps):
            _save(checkpoint, opts, model, heads, optim, step, history, evals)
    model.eval()
    heads.eval()
    for p in params:
        p.requires_grad_(False)
    report = {"steps": step, "seconds_this_run": round(time.perf_counter() - t0, 1),
              "options": asdict(opts), "final_losses": _mean(history[-50:]),
              "heldout": evals[-1] if evals else None, "evals": evals}
    return heads, report


def _resume(checkpoint: Path | None, opts: PerceptionOptions, model, heads, optim, log
            ) -> tuple[int, list, list]:
    """(step, history, evals) from `checkpoint` when it was written with the same options;
    (0, [], []) otherwise. The model's trained parts, the heads and the optimizer load."""
    if checkpoint is None or not checkpoint.is_file():
        return 0, [], []
    state = torch.load(checkpoint, weights_only=True)
    if state["opts"] != asdict(opts):
        return 0, [], []
    model.load_state_dict(state["model"], strict=False)
    heads.load_state_dict(state["heads"])
    optim.load_state_dict(state["optim"])
    log(f"resumed at step {state['step']} from {checkpoint}")
    return state["step"], state["history"], state["evals"]


def _save(checkpoint: Path, opts: PerceptionOptions, model, heads, optim, step: int,
          history: list, evals: list) -> None:
    from edge.files import AtomicFile
    with AtomicFile(checkpoint) as tmp:
        torch.save({"opts": asdict(opts),
                    "model": {k: v for k, v in model.state_dict().items()
                              if k.split(".")[0] in PARTS},
                    "heads": heads.state_dict(), "optim": optim.state_dict(),
                    "step": step, "history": history, "evals": evals}, tmp.path)


def _mean(rows: list[dict]) -> dict:
    return {k: round(float(np.mean([r[k] for r in rows])), 4) for k in rows[0]} if rows else {}


@torch.no_grad()
def evaluate(model, heads: PerceptionHeads, cache: PerceptionCache, batch: int = 16) -> dict:
    """Held-out figures: waypoint ADE (encoder queries, Q-Former probe, constant velocity),
    light / lane / bend / lead accuracy, lead gap error, detection precision and recall."""
    model.eval()
    heads.eval()
    cells = model.visual_encoder.lidar_backbone.point_pillar_net.pillar_cells
    acc = {k: [] for k in ("ade_enc", "ade_probe", "ade_cv", "light_enc", "light", "lane",
                           "bend", "lead", "gap_err", "tp", "fp", "fn")}
    for i in range(0, len(cache), batch):
        x = batch_tensors(cache, np.arange(i, min(i + batch, len(cache))), cells)
        p = forward(model, heads, x)
        wp = x["waypoints"]
        ade = lambda q: (q - wp).norm(dim=-1).mean(-1)
        cv = torch.from_numpy(np.stack([constant_velocity_waypoints(float(v)) for v in x["speed"][:, 0]]))
        acc["ade_enc"] += ade(p["waypoints"]).tolist()
        acc["ade_probe"] += ade(p["probe_waypoints"]).tolist()
        acc["ade_cv"] += ade(cv).tolist()
        cls = x["classes"]
        acc["light_enc"] += (p["light"][:, :N_LIGHT].argmax(1) == cls[:, 2]).tolist()
        acc["light"] += (p["probe_light"].argmax(1) == cls[:, 2]).tolist()
        acc["lane"] += (p["lane"].argmax(1) == cls[:, 0]).tolist()
        acc["bend"] += (p["bend"].argmax(1) == cls[:, 1]).tolist()
        lead = x["facts"][:, FACTS.index("lead")] > 0.5
        acc["lead"] += ((p["lead"] > 0) == lead).tolist()
        gap = x["facts"][:, FACTS.index("lead_gap")] * 50
        pred_gap = p["facts"][:, _REG.index("lead_gap")] * 50
        acc["gap_err"] += (pred_gap - gap)[lead].abs().tolist()
        hit, want = torch.sigmoid(p["det"][..., 0]) > 0.5, x["det"][..., 0] > 0.5
        acc["tp"].append(int((hit & want).sum()))
        acc["fp"].append(int((hit & ~want).sum()))
        acc["fn"].append(int((~hit & want).sum()))
    tp, fp, fn = sum(acc["tp"]), sum(acc["fp"]), sum(acc["fn"])
    m = lambda k: round(float(np.mean(acc[k])), 4) if acc[k] else None
    return {"samples": len(cache), "ade_enc_m": m("ade_enc"), "ade_probe_m": m("ade_probe"),
            "ade_cv_m": m("ade_cv"), "light_acc_enc": m("light_enc"), "light_acc": m("light"),
            "lane_acc": m("lane"), "bend_acc": m("bend"), "lead_acc": m("lead"),
            "lead_gap_mae_m": m("gap_err"),
            "det_precision": round(tp / max(tp + fp, 1), 4), "det_recall": round(tp / max(tp + fn, 1), 4)}


def derived(model) -> tuple[str, ...]:
    """The weights this stage neither trains nor saves: a word table made from the backbone's."""
    return DERIVED if model.cfg.qformer.words_from_backbone else ()


def perception_state(model) -> dict[str, torch.Tensor]:
    """The trained parts' weights in DSDrive key names (a derived word table left out)."""
    skip = derived(model)
    return {k: v.detach().clone().contiguous() for k, v in model.state_dict().items()
            if k.split(".")[0] in PARTS and k not in skip and not k.endswith("position_ids")}
