"""The accuracy report scores the path that ships.

Its candidate side (quantize.report.GraphSide: the runtime's Planner and Reasoner over the
stage files, the stable prefix in the KV cache, an off-stride newest frame transient) is
held against a direct recomputation of the same graphs: the whole sequence from position 0
every step, in chunks of <= 64 from an empty cache (what the report did before it drove
the runtime's code). Tolerance: waypoints within 1e-4 m, P(end) within 1e-5, the hidden
rows, context rows and perplexity-text rows within 1e-4 of their scale, the greedy and
teacher-forced tokens identical; for fp32 graphs and for int8 decoders (observed ~1e-6).
"""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from edge.config import TINY, TOKENS_PER_FRAME
from edge.contract import STAGES, stage_specs
from edge.heads import p_end_from_logits
from edge.tokenizer import Tokenizer
from quantize.precision import quantize_stage
from quantize.report import (GraphSide, TorchSide, answer_agreement, compare, eval_data,
                             run_side, text_window)
from runtime.bundle import load_bundle
from runtime.stages import cpu_session

REASON_TOKENS = 12
# The seeded tiny head's argmax is nearly one token whatever the context, so the candidate
# test decodes with a strong repeat penalty (applied outside the graphs: same stage files)
# to make the answers vary, and with them the penalty, the cache and the teacher forcing.
STRONG = dataclasses.replace(TINY, reasoning=dataclasses.replace(TINY.reasoning,
                                                                 repeat_penalty=5.0))


class Recompute:
    """The same graphs, the whole sequence from position 0 every step (the oracle here;
    its own cache arrays, chunking, context rows and penalty, independent of runtime/)."""

    def __init__(self, paths, cfg, table):
        self.s = {n: cpu_session(paths[n]) for n in STAGES}
        self.cfg, self.table = cfg, table
        specs = stage_specs(cfg)
        self.shape = {n: specs[n].inputs[2].shape for n in ("backbone", "reason")}

    def _run(self, stage, embeds, past, k, v):
        out, nk, nv = self.s[stage].run(None, {
            "embeds": embeds[None].astype(np.float32), "past_len": np.array([past], np.int64),
            "past_key": k, "past_value": v})
        k[:, :, :, past:past + len(embeds)], v[:, :, :, past:past + len(embeds)] = nk, nv
        return out[0]

    def hidden(self, embeds):                                 # [N, D] -> [N, D]
        k, v = (np.zeros(self.shape["backbone"], np.float32) for _ in range(2))
        return np.concatenate([self._run("backbone", embeds[s:s + 64], s, k, v)
                               for s in range(0, len(embeds), 64)])

    def episode(self, ep):
        embed = lambda ids: self.table[np.asarray(ids)].astype(np.float32)
        instr, tokens, steps = embed(ep.instruction_ids[0, :ep.n_instr]), [], []
        for i in range(len(ep.frames)):
            tokens.append(self.s["encoder"].run(None, ep.encoder_feeds(i))[0][0])
            kept = [f for f in range(i + 1) if f % 4 == 0] + ([i] if i % 4 else [])
            hidden = self.hidden(np.concatenate([instr] + [tokens[f] for f in kept]))
            wp, end = self.s["plan_heads"].run(None, {"hidden": hidden[-1][None]})
            steps.append((wp[0], p_end_from_logits(end[0]), hidden[-1]))
        recent = kept[-self.cfg.reasoning.context_frames:]
        rows = [ep.n_instr + TOKENS_PER_FRAME * kept.index(f) + j
                for f in recent for j in range(TOKENS_PER_FRAME)]
        return steps, tokens, hidden[rows]

    def answer(self, context, bos_id, n, forced=None):
        """n greedy picks; fed the picks, or `forced` tokens (teacher forcing)."""
        p, picks, fed = self.cfg.reasoning.repeat_penalty, [], []
        k, v = (np.zeros(self.shape["reason"], np.float32) for _ in range(2))
        x, past = np.concatenate([context, self.table[[bos_id]].astype(np.float32)]), 0
        while len(picks) < n:
            logits = self._run("reason", x, past, k, v)
            past += len(x)
            for t in set(fed):
                logits[t] = logits[t] / p if logits[t] > 0 else logits[t] * p
            picks.append(int(np.argmax(logits)))
            fed.append(picks[-1] if forced is None else forced[len(picks) - 1])
            x = self.table[[fed[-1]]].astype(np.float32)
        return picks


@pytest.fixture(scope="module")
def setup(tiny_fp32_bundle, tmp_path_factory):
    bundle = load_bundle(tiny_fp32_bundle)
    tok = Tokenizer.from_file(bundle.tokenizer_path)
    # 2 episodes x 10 frames: the last step keeps frames 0, 4, 8 and a transient 9, all
    # four of them the reasoning context
    data = eval_data(TINY, tok, episodes=2, frames=10, seed=3)
    fp32 = {n: e.path for n, e in bundle.stages.items()}
    work = tmp_path_factory.mktemp("int8-decoders")
    int8 = dict(fp32)
    for n in ("backbone", "reason"):
        int8[n] = work / f"{n}.onnx"
        quantize_stage(n, "int8", fp32[n], int8[n])
    return bundle, tok, data, {"fp32": fp32, "int8 decoders": int8}


@pytest.mark.parametrize("variant", ["fp32", "int8 decoders"])
def test_candidate_side_agrees_with_a_recomputation_of_the_same_graphs(setup, variant):
    bundle, tok, data, paths = setup
    table = bundle.embeddings
    side = GraphSide(paths[variant], STRONG, table, label=variant)
    got = run_side(side, data, REASON_TOKENS)
    oracle = Recompute(paths[variant], STRONG, table)
    step = 0
    for e, ep in enumerate(data.episodes):
        steps, tokens, context = oracle.episode(ep)
        for i, (wp, p_end, hidden) in enumerate(steps):
            where = f"episode {e} frame {i}"
            np.testing.assert_allclose(got.waypoints[step], wp, atol=1e-4, err_msg=where)
            assert abs(got.p_end[step] - p_end) < 1e-5, where
            scale = float(np.abs(hidden).max())
            np.testing.assert_allclose(got.hidden[step], hidden, atol=1e-4 * scale, err_msg=where)
            np.testing.assert_allclose(got.frame_tokens[step], tokens[i], atol=1e-6, err_msg=where)
            step += 1
        assert got.contexts[e].shape == context.shape == (4 * TOKENS_PER_FRAME, TINY.backbone.dim)
        np.testing.assert_allclose(got.contexts[e], context,
                                   atol=1e-4 * float(np.abs(context).max()))
        want = oracle.answer(context, tok.bos_id, REASON_TOKENS)
        assert got.reasoning[e] == want, f"episode {e}"
        assert len(want) == REASON_TOKENS                      # EOS did not stop it
        assert len(set(want)) > REASON_TOKENS // 2, want       # the penalty is at work
        teacher = [(t * 7 + 3) % TINY.backbone.vocab_size for t in want]   # not its own picks
        assert side.forced(got.contexts[e], teacher, tok.bos_id) == \
            oracle.answer(context, tok.bos_id, REASON_TOKENS, forced=teacher)
    windows = data.text_windows(text_window(TINY))
    assert len(windows) == len(got.text_hidden) >= 2
    for w, h in zip(windows, got.text_hidden):
        ref = oracle.hidden(table[np.asarray(w)].astype(np.float32))
        np.testing.assert_allclose(h, ref, atol=1e-4 * float(np.abs(ref).max()))


def test_fp32_candidate_matches_the_pytorch_reference(setup, tiny_model):
    """The report itself on fp32 graphs: what the exactness test holds for the loop."""
    bundle, tok, data, paths = setup
    ref = run_side(TorchSide(tiny_model), data, REASON_TOKENS)
    side = GraphSide(paths["fp32"], TINY, bundle.embeddings)
    rep = compare(ref, run_side(side, data, REASON_TOKENS), data, TINY, bundle.embeddings, side)
    assert rep["samples"]["steps"] == 20
    assert rep["waypoint_error_m"]["all"]["max"] < 1e-3
    assert rep["p_end"]["max_abs_diff"] < 1e-4 and rep["p_end"]["flag_agreement"] == 1.0
    assert rep["hidden_cosine"]["min"] > 0.99999
    assert abs(rep["perplexity"]["ratio"] - 1) < 1e-4
    assert rep["reasoning"]["agreement"] == 1.0
    assert rep["reasoning"]["teacher_forced_agreement"] == 1.0
    assert rep["reasoning"]["answer_agreement"] == 1.0


@pytest.mark.parametrize("ref, cand, want", [
    ([5, 6, 2, 9, 9], [5, 6, 2, 7, 7], (1.0, 3)),       # what follows EOS (2) is no answer
    ([5, 6, 7, 2], [5, 8, 7, 2], (0.75, 4)),
    ([5, 6, 2], [5, 6, 7, 7, 2], (2 / 5, 3)),           # the longer answer's extra tokens
    ([5, 6, 7], [5, 6, 7], (1.0, 3)),                   # no EOS: every token
])
def test_answer_agreement_counts_the_answers_up_to_their_eos(ref, cand, want):
    assert answer_agreement(ref, cand, eos=2) == want
