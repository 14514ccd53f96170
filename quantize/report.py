"""The accuracy report (issue 3 item 4): stage graphs against the fp32 PyTorch reference.

Both sides see the same preprocessed frames from SyntheticSource, with several
instructions, and the history rules of edge.history (frames 0, 4, 8, ... plus the
newest). For every step: waypoint error (m) per horizon, P(end) and its flag
(> end_threshold), and the cosine of the hidden state the heads read. Once per episode:
greedy reasoning tokens from that step's context, free-running and teacher-forced. Once:
perplexity of the backbone on a fixed English text.

The reference side recomputes the whole sequence every step (the oracle). The candidate
side drives the stage files through the runtime's own stage driver (runtime.driver:
Planner and Reasoner over runtime.stages.BundleStages), so the report scores the path that
ships: the instruction and the strided frames stay in the backbone's KV cache, an
off-stride newest frame is transient, prefill goes in chunks, the context rows and the
repeat penalty are the runtime's; token embeddings from the bundle's table (Q8_0 unless
every stage is fp32). Logits for perplexity use the fp32 tied table on both sides, so the
perplexity measures the backbone (and the embedding table), not an LM head the runtime
never runs.
"""
from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from edge.config import N_WAYPOINTS, TOKENS_PER_FRAME, ModelConfig
from edge.heads import p_end_from_logits
from edge.history import (context_frames, context_rows, kept_frames, pad_instruction,
                          sequence_layout)
from runtime.driver import Planner, Reasoner, cache_shape
from runtime.stages import BundleStages

# Fixed English text for the backbone's perplexity (plain prose, ~640 tokens), scored in
# windows of the backbone's KV cache length (text_window), each from position 0.
PERPLEXITY_TEXT = (
    "The history of the automobile begins with steam engines in the eighteenth century, "
    "but the modern car took shape only when the internal combustion engine became light "
    "and reliable enough to power a small carriage. In the first years of the twentieth "
    "century, cars were built by hand and bought by the wealthy, who drove them on roads "
    "made for horses. Mass production changed that. Moving assembly lines cut the time "
    "needed to build a car from many hours to a few, and prices fell until a factory "
    "worker could afford the car he helped to build. Cities grew outward along new roads, "
    "and governments began to write traffic laws, paint lines on the streets and install "
    "the first electric traffic lights. Over the following decades, engineers added "
    "safety glass, seat belts, crumple zones and airbags, while fuel injection and "
    "electronic controls made engines cleaner and more efficient. Today the car is "
    "changing again. Electric motors are replacing engines, and computers are learning "
    "to drive. A self-driving car must see the road with cameras and laser scanners, "
    "understand where other vehicles and people are going, and plan a safe path many "
    "times every second. It has to follow the rules of the road, respond to spoken "
    "instructions from its passengers, and explain what it is doing when asked. Doing "
    "all of this on a small computer inside the car, with a strict limit on power and "
    "memory, is one of the hardest problems in engineering today, and it is the reason "
    "why researchers work so hard to make large models smaller and faster without "
    "making them less careful. "
    "A river begins as rain that falls on high ground. The water runs together into small "
    "streams, and the streams join to form a river that cuts a valley through the hills "
    "on its way to the sea. Near its source the river is fast and narrow, and it carries "
    "sand and stones that scrape the rock of its bed. Lower down, where the land is flat, "
    "it slows and spreads out, dropping the mud it carried and building wide fields that "
    "flood in the spring. For thousands of years people have settled along such rivers. "
    "The water gave them something to drink, fish to eat and a road for boats, and the "
    "rich soil of the flood plain grew more food than the dry land around it. The first "
    "cities rose on the banks of great rivers, and the people who lived there learned to "
    "build canals, to measure the seasons and to keep written records of the harvest. "
    "Rivers also divided people. A wide river was hard to cross, so it often became a "
    "border between tribes and later between countries. Bridges changed that. The oldest "
    "were simple logs or ropes, but later builders learned to raise arches of stone that "
    "still stand today, and in the last two centuries engineers have hung roads from "
    "steel cables across rivers more than a mile wide. Today many rivers are held back by "
    "dams that store water for farms and cities and turn it into electric power. The "
    "dams bring light and water to millions of people, but they also block the fish that "
    "swim upstream to lay their eggs and trap the mud that once renewed the fields below. "
    "Finding a balance between these needs is a question that every country with a great "
    "river must answer, and the answer changes as the climate changes and the rain falls "
    "in new places and at new times of the year."
)
HORIZONS_S = tuple(0.5 * (i + 1) for i in range(N_WAYPOINTS))   # waypoint spacing 0.5 s


def text_window(cfg: ModelConfig) -> int:
    """Tokens per perplexity window: the backbone cache's slots (the stage I/O table)."""
    return cache_shape(cfg, "backbone")[3]


# ----------------------------------------------------------------------------- data

@dataclass
class Episode:
    instruction: str
    instruction_ids: np.ndarray          # [1, 64] int64
    instruction_mask: np.ndarray         # [1, 64] int64
    frames: list[dict[str, np.ndarray]]  # preprocessed sensors per frame (encoder inputs)

    @property
    def n_instr(self) -> int:
        return int(self.instruction_mask.sum())

    def encoder_feeds(self, i: int) -> dict[str, np.ndarray]:
        return {**self.frames[i], "instruction_ids": self.instruction_ids,
                "instruction_mask": self.instruction_mask}


@dataclass
class EvalData:
    episodes: list[Episode]
    text_ids: list[int]
    bos_id: int
    seed: int
    tokenizer: object = None             # what tokenized it (the candidate's stage driver reads it)

    def text_windows(self, length: int) -> list[list[int]]:
        return [self.text_ids[i:i + length] for i in range(0, len(self.text_ids), length)
                if len(self.text_ids[i:i + length]) > 1]

    @property
    def n_frames(self) -> int:
        return sum(len(e.frames) for e in self.episodes)


def eval_data(cfg: ModelConfig, tokenizer, episodes: int = 6, frames: int = 8,
              seed: int = 1, tick_gap: int = 3) -> EvalData:
    """`episodes` instructions x `frames` frames from SyntheticSource(seed).

    Frames are `tick_gap` ticks apart so the scene moves between them; each episode has
    its own instruction (the source's list, cycled) and starts where the last one ended.
    """
    from edge.sensors import preprocess
    from world.source import DEFAULT_INSTRUCTIONS, SyntheticSource
    source = SyntheticSource(seed=seed)
    rng = np.random.default_rng(seed)
    out = []
    for e in range(episodes):
        text = DEFAULT_INSTRUCTIONS[e % len(DEFAULT_INSTRUCTIONS)]
        ids, mask = pad_instruction(tokenizer.encode(text), cfg.history.max_instruction_tokens)
        sensors = []
        for _ in range(frames):
            for _ in range(tick_gap - 1):
                source.next_frame()
            sensors.append(preprocess(source.next_frame(), rng, cfg.vision))
        out.append(Episode(text, ids, mask, sensors))
    return EvalData(out, tokenizer.encode(PERPLEXITY_TEXT), tokenizer.bos_id, seed, tokenizer)


def calibration_feeds(cfg: ModelConfig, tokenizer, n: int, seed: int = 7):
    """Encoder inputs for static calibration: n frames of SyntheticSource(seed) (not the
    evaluation seed), instructions cycled per frame. Returns a list (re-iterable)."""
    data = eval_data(cfg, tokenizer, episodes=n, frames=1, seed=seed, tick_gap=7)
    return [e.encoder_feeds(0) for e in data.episodes]


# ----------------------------------------------------------------------------- the two sides

@dataclass
class SideResults:
    """Per-step outputs of one side over an EvalData."""
    waypoints: list[np.ndarray] = field(default_factory=list)    # [5, 2] per step
    p_end: list[float] = field(default_factory=list)
    hidden: list[np.ndarray] = field(default_factory=list)       # [D] the heads read
    frame_tokens: list[np.ndarray] = field(default_factory=list)  # [4, D] per frame
    contexts: list[np.ndarray] = field(default_factory=list)     # per episode, [C, D]
    reasoning: list[list[int]] = field(default_factory=list)     # per episode
    text_hidden: list[np.ndarray] = field(default_factory=list)  # per text window, [n, D]

    def add_step(self, waypoints, p_end: float, hidden, frame_tokens) -> None:
        """One step's outputs, copied (a side may hand over views of its buffers)."""
        self.waypoints.append(np.array(waypoints, np.float32))
        self.p_end.append(float(p_end))
        self.hidden.append(np.array(hidden, np.float32))
        self.frame_tokens.append(np.array(frame_tokens, np.float32))


class TorchSide:
    """The fp32 PyTorch reference (edge.model.dsdrive.DSDrive), recomputing the whole
    sequence every step: the oracle."""

    label = "PyTorch fp32"

    def __init__(self, model):
        import torch
        self.torch = torch
        self.model = model.eval()
        self.cfg = model.cfg
        self.table = model.llm_model.embed_tokens.weight.detach().numpy()   # [V, D] fp32

    def encode(self, feeds: dict[str, np.ndarray]) -> np.ndarray:
        from edge.model.dsdrive import SENSOR_INPUTS
        t = {k: self.torch.from_numpy(np.ascontiguousarray(v)) for k, v in feeds.items()}
        with self.torch.no_grad():
            out = self.model.encode_frame({k: t[k] for k in SENSOR_INPUTS},
                                          t["instruction_ids"], t["instruction_mask"])
        return out[0].numpy()                                                 # [4, D]

    def embed(self, ids) -> np.ndarray:
        return self.table[np.asarray(ids, dtype=np.int64)]

    def hidden(self, embeds: np.ndarray) -> np.ndarray:
        with self.torch.no_grad():
            return self.model.llm_model(self.torch.from_numpy(embeds)[None])[0].numpy()

    def heads(self, hidden: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        with self.torch.no_grad():
            wp, end = self.model.heads(self.torch.from_numpy(hidden)[None])
        return wp[0].numpy(), end[0].numpy()

    def run_episode(self, ep: Episode, data: EvalData, res: SideResults,
                    say: Callable[[int], None]) -> None:
        """Each step: [instruction ; kept frames] from position 0 through the backbone."""
        stride = self.cfg.history.stride
        instr = self.embed(ep.instruction_ids[0, :ep.n_instr])               # [n, D]
        tokens = []
        for i in range(len(ep.frames)):
            say(i)
            tokens.append(self.encode(ep.encoder_feeds(i)))
            kept = kept_frames(i + 1, stride)
            starts, _ = sequence_layout(ep.n_instr, kept)
            seq = np.concatenate([instr] + [tokens[f] for f in kept], 0).astype(np.float32)
            hidden = self.hidden(seq)
            row = hidden[starts[kept[-1]] + TOKENS_PER_FRAME - 1]          # the newest's 4th
            wp, end = self.heads(row)
            res.add_step(wp, p_end_from_logits(end), row, tokens[-1])
        frames = context_frames(len(ep.frames), stride, self.cfg.reasoning.context_frames)
        res.contexts.append(hidden[context_rows(starts, frames)])

    def generate(self, context: np.ndarray, n: int, bos_id: int) -> list[int]:
        """n greedy tokens (EOS does not stop: agreement is counted over n)."""
        from edge.model.reasoning import generate
        m = self.model
        return generate(m.reasoning_head, self.torch.from_numpy(context),
                        embed_fn=m.llm_model.embed_tokens, logits_fn=m.llm_model.lm_logits,
                        bos_id=bos_id, eos_id=-1, max_new_tokens=n,
                        repeat_penalty=self.cfg.reasoning.repeat_penalty)

    def text_hidden(self, ids: list[int]) -> np.ndarray:
        return self.hidden(self.embed(ids))


class GraphSide:
    """Candidate stage files, driven as the runtime drives a bundle: runtime.stages.BundleStages
    (each stage on its backend, `backends`; its OpenVINO settings in `settings`)
    under runtime.driver's Planner and Reasoner. Each episode is one fresh history on both
    sides: the P(end) reset is off here (P(end) is scored on its own), the other history
    rules are the runtime's. Needs the EvalData's tokenizer (run_episode binds it)."""

    def __init__(self, paths: dict[str, Path], cfg: ModelConfig, table: np.ndarray,
                 label: str = "onnx", threads: int | None = None,
                 backends: dict[str, str] | None = None, settings: dict[str, dict] | None = None):
        self.stages = BundleStages.from_files(cfg, paths, threads, backends, settings)
        self.cfg, self.label = cfg, label
        self.table = table                                  # [V, D] bundle dtype
        self._tokenizer = None
        self.planner: Planner | None = None
        self.reasoner: Reasoner | None = None
        self._context = np.zeros((cfg.reasoning.context_frames * TOKENS_PER_FRAME,
                                  cfg.backbone.dim), np.float32)

    def _bind(self, tokenizer) -> None:
        """A Planner and a Reasoner for this tokenizer (once)."""
        if tokenizer is None:
            raise ValueError("GraphSide needs EvalData.tokenizer (eval_data sets it)")
        if tokenizer is not self._tokenizer:
            history = dataclasses.replace(self.cfg.history, end_threshold=1.0)  # P(end) <= 1
            self.planner = Planner(self.stages, self.cfg, tokenizer, self.table, history=history)
            self.reasoner = Reasoner(self.stages, self.cfg, tokenizer, self.table,
                                     stop_at_eos=False)
            self._tokenizer = tokenizer

    def run_episode(self, ep: Episode, data: EvalData, res: SideResults,
                    say: Callable[[int], None]) -> None:
        self._bind(data.tokenizer)
        self.planner.restart()
        for i, sensors in enumerate(ep.frames):
            say(i)
            plan = self.planner.plan_inputs(sensors, ep.instruction)
            res.add_step(plan.waypoints, plan.p_end, plan.hidden, plan.frame_tokens)
        c = self.planner.context_rows(self._context)
        res.contexts.append(self._context[:c].copy())

    def generate(self, context: np.ndarray, n: int, bos_id: int) -> list[int]:
        """n greedy tokens through the Reasoner (BOS: the tokenizer's, as bos_id)."""
        if n <= 0:
            return []
        self.reasoner.start_rows(context, n)
        while not self.reasoner.step():
            pass
        return self.reasoner.answer_ids()

    def forced(self, context: np.ndarray, tokens: list[int], bos_id: int) -> list[int]:
        """Greedy choice at each position when fed the reference's tokens."""
        picks = []
        self.reasoner.start_rows(context, len(tokens))
        for t in tokens:
            self.reasoner.step(force=t)
            picks.append(self.reasoner.pick)
        return picks

    def text_hidden(self, ids: list[int]) -> np.ndarray:
        """Hidden states [n, D] of ids from position 0, through the cache in chunks."""
        out = np.zeros((len(ids), self.cfg.backbone.dim), np.float32)
        self.planner.restart()
        self.planner.append_tokens(ids, hidden=out)
        self.planner.restart()
        return out


# ----------------------------------------------------------------------------- running

def run_side(side, data: EvalData, reason_tokens: int,
             progress: Callable[[str], None] = lambda s: None) -> SideResults:
    """Every step of every episode through `side` (TorchSide or GraphSide)."""
    res = SideResults()
    for e_i, ep in enumerate(data.episodes):
        side.run_episode(ep, data, res, lambda i: progress(
            f"{side.label}: episode {e_i + 1}/{len(data.episodes)} frame {i + 1}"))
    if reason_tokens:
        for e_i, ctx in enumerate(res.contexts):
            progress(f"{side.label}: reasoning {e_i + 1}/{len(res.contexts)}")
            res.reasoning.append(side.generate(ctx, reason_tokens, data.bos_id))
    progress(f"{side.label}: perplexity text")
    res.text_hidden = [side.text_hidden(w) for w in data.text_windows(text_window(side.cfg))]
    return res


def _exp(x: float) -> float:
    """exp that says inf instead of raising: random-weight backbones (llama-1b untrained)
    have mean NLLs past float range."""
    return math.exp(x) if x < 709.0 else float("inf")


def _nll(hiddens: list[np.ndarray], table: np.ndarray, windows: list[list[int]]) -> float:
    """Mean next-token NLL (nats) over all windows, logits = hidden @ table.T (fp32, tied)."""
    total, count = 0.0, 0
    for hidden, ids in zip(hiddens, windows):
        logits = hidden[:-1].astype(np.float64) @ table.T.astype(np.float64)  # [n-1, V]
        logits -= logits.max(-1, keepdims=True)
        logp = logits - np.log(np.exp(logits).sum(-1, keepdims=True))
        total -= float(logp[np.arange(len(ids) - 1), np.asarray(ids[1:])].sum())
        count += len(ids) - 1
    return total / count


def answer_agreement(ref: list[int], cand: list[int], eos: int | None) -> tuple[float, int]:
    """(agreement, the reference answer's length) over the answers as the runtime writes
    them: each side's tokens up to and with its first EOS (all n when none). Positions
    compared in order; an answer longer than the other counts its extra tokens as
    disagreeing. The positional agreement over all n tokens also counts what a greedy
    decoder writes after EOS, which no answer contains."""
    def cut(ids: list[int]) -> list[int]:
        return ids[:ids.index(eos) + 1] if eos is not None and eos in ids else ids
    r, c = cut(ref), cut(cand)
    same = sum(a == b for a, b in zip(r, c))
    return same / max(len(r), len(c)), len(r)


def compare(ref: SideResults, cand: SideResults, data: EvalData, cfg: ModelConfig,
            table: np.ndarray, cand_side: GraphSide | None = None) -> dict:
    """The report dict: reference vs candidate."""
    wp_r, wp_c = np.stack(ref.waypoints), np.stack(cand.waypoints)          # [N, 5, 2]
    err = np.linalg.norm(wp_c - wp_r, axis=-1)                              # [N, 5] m
    pe_r, pe_c = np.array(ref.p_end), np.array(cand.p_end)
    thr = cfg.history.end_threshold
    hr, hc = np.stack(ref.hidden), np.stack(cand.hidden)
    cos = (hr * hc).sum(-1) / (np.linalg.norm(hr, axis=-1) * np.linalg.norm(hc, axis=-1))
    fr, fc = np.stack(ref.frame_tokens).reshape(-1, cfg.backbone.dim), \
        np.stack(cand.frame_tokens).reshape(-1, cfg.backbone.dim)
    fcos = (fr * fc).sum(-1) / (np.linalg.norm(fr, axis=-1) * np.linalg.norm(fc, axis=-1))
    windows = data.text_windows(text_window(cfg))
    nll_r = _nll(ref.text_hidden, table, windows)
    nll_c = _nll(cand.text_hidden, table, windows)
    rep = {
        "reference": "PyTorch fp32 reference (edge.model.dsdrive)",
        "samples": {"steps": int(err.shape[0]), "episodes": len(data.episodes),
                    "instructions": sorted({e.instruction for e in data.episodes}),
                    "source": f"SyntheticSource(seed={data.seed})"},
        "waypoint_error_m": {
            "horizons_s": list(HORIZONS_S),
            "mean": err.mean(0).tolist(), "p99": np.percentile(err, 99, axis=0).tolist(),
            "max": err.max(0).tolist(),
            "all": {"mean": float(err.mean()), "p99": float(np.percentile(err, 99)),
                    "max": float(err.max())}},
        "p_end": {"max_abs_diff": float(np.abs(pe_c - pe_r).max()),
                  "mean_abs_diff": float(np.abs(pe_c - pe_r).mean()),
                  "flag_agreement": float(((pe_c > thr) == (pe_r > thr)).mean()),
                  "threshold": thr},
        "hidden_cosine": {"min": float(cos.min()), "mean": float(cos.mean())},
        "frame_token_cosine": {"min": float(fcos.min()), "mean": float(fcos.mean())},
        "perplexity": {"text_tokens": len(data.text_ids), "windows": len(windows),
                       "fp32": _exp(nll_r),
                       "candidate": _exp(nll_c), "ratio": _exp(nll_c - nll_r)},
    }
    if ref.reasoning:
        n = len(ref.reasoning[0])
        same = [np.mean([a == b for a, b in zip(r, c)]) for r, c in zip(ref.reasoning, cand.reasoning)]
        prefix = [next((i for i, (a, b) in enumerate(zip(r, c)) if a != b), len(r))
                  for r, c in zip(ref.reasoning, cand.reasoning)]
        eos = data.tokenizer.eos_id if data.tokenizer is not None else None
        answers = [answer_agreement(r, c, eos) for r, c in zip(ref.reasoning, cand.reasoning)]
        rep["reasoning"] = {"tokens": n, "answers": len(ref.reasoning),
                            "agreement": float(np.mean(same)),
                            "identical_prefix_mean": float(np.mean(prefix))}
        if eos is not None:
            rep["reasoning"]["answer_agreement"] = float(np.mean([a for a, _ in answers]))
            rep["reasoning"]["answer_tokens_mean"] = float(np.mean([k for _, k in answers]))
        if cand_side is not None:
            forced = [np.mean([a == b for a, b in zip(r, cand_side.forced(ctx, r, data.bos_id))])
                      for r, ctx in zip(ref.reasoning, cand.contexts)]
            rep["reasoning"]["teacher_forced_agreement"] = float(np.mean(forced))
    return rep


# ----------------------------------------------------------------------------- printing

def _num(v: float) -> str:
    return f"{v:.4f}" if abs(v) < 1e5 else f"{v:.3e}"


def report_rows(rep: dict) -> list[tuple[str, str]]:
    """(metric, value) rows of one report."""
    w, rows = rep["waypoint_error_m"], []
    for stat in ("mean", "p99", "max"):
        per = " ".join(f"{x:.4f}" for x in w[stat])
        rows.append((f"waypoint err {stat} (m) @{'/'.join(f'{h:g}' for h in w['horizons_s'])}s",
                     f"{per} | all {w['all'][stat]:.4f}"))
    pe = rep["p_end"]
    rows.append(("P(end) |diff| max / mean", f"{pe['max_abs_diff']:.2e} / {pe['mean_abs_diff']:.2e}"))
    rows.append((f"P(end) > {pe['threshold']:g} flag agreement", f"{pe['flag_agreement']:.3f}"))
    rows.append(("backbone hidden cosine min / mean",
                 f"{rep['hidden_cosine']['min']:.6f} / {rep['hidden_cosine']['mean']:.6f}"))
    rows.append(("frame token cosine min / mean",
                 f"{rep['frame_token_cosine']['min']:.6f} / {rep['frame_token_cosine']['mean']:.6f}"))
    pp = rep["perplexity"]
    rows.append((f"perplexity ({pp['text_tokens']} tokens) fp32 -> this",
                 f"{_num(pp['fp32'])} -> {_num(pp['candidate'])} ({(pp['ratio'] - 1) * 100:+.2f}%)"))
    if "reasoning" in rep:
        r = rep["reasoning"]
        tf = r.get("teacher_forced_agreement")
        rows.append((f"reasoning tokens agree ({r['answers']} x {r['tokens']})",
                     f"{r['agreement']:.3f}, identical prefix {r['identical_prefix_mean']:.1f}"
                     + (f", teacher-forced {tf:.3f}" if tf is not None else "")))
        if "answer_agreement" in r:
            rows.append((f"answers agree, up to EOS ({r['answer_tokens_mean']:.1f} tokens mean)",
                         f"{r['answer_agreement']:.3f}"))
    return rows


def format_reports(reports: dict[str, dict]) -> str:
    """One table, a column per report (e.g. {'int8': rep, 'int4': rep})."""
    labels = list(reports)
    rows = {label: report_rows(r) for label, r in reports.items()}
    names = [m for m, _ in rows[labels[0]]]
    w0 = max(len(n) for n in names) + 2
    widths = [max(len(label), *(len(v) for _, v in rows[label])) + 2 for label in labels]
    first = next(iter(reports.values()))["samples"]
    out = [f"accuracy vs the PyTorch fp32 reference: {first['steps']} steps, "
           f"{first['episodes']} instructions, {first['source']}",
           "".join([f"{'metric':<{w0}}"] + [f"{label:<{w}}" for label, w in zip(labels, widths)]),
           "-" * (w0 + sum(widths))]
    for i, n in enumerate(names):
        out.append("".join([f"{n:<{w0}}"] + [f"{rows[label][i][1]:<{w}}"
                                             for label, w in zip(labels, widths)]))
    return "\n".join(out)
