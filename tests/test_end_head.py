"""The end head's refit (training/end_head.py): one-frame rows are the loop's rows after a
reset, the fit learns from them, and the metrics see the reset-every-tick failure."""
from __future__ import annotations

import numpy as np
import torch

from edge.config import TINY
from edge.model.build import build_model


def _drive(n=9, notice_at=(4,), seed=0):
    """Two episodes of one drive: samples 0-5 (a notice on sample 4) and 6-8."""
    from training.features import DriveSamples
    rng = np.random.default_rng(seed)
    notices = [[7, 8] if i in notice_at else [] for i in range(n)]
    episode = np.array([0] * 6 + [1] * (n - 6))
    return DriveSamples(
        bridge=rng.standard_normal((n, 4, TINY.qformer.hidden)).astype(np.float32),
        episode=episode, instructions=[[1, 2, 3], [4, 5]], notices=notices,
        waypoints=np.zeros((n, 5, 2), np.float32), end=np.arange(n) % 3 == 2,
        speed=np.ones(n, np.float32), frame=np.arange(n), answers=[""] * n)


def test_one_frame_rows_are_each_sample_alone_in_its_history():
    """A sample past its episode's first, seen as the only frame ([instruction][its 4
    tokens][its notice]): the same row a one-sample episode gives (what the loop has on
    the tick after a reset), notice or not."""
    from training.bridge import Episode, episode_rows
    from training.end_head import end_rows
    torch.manual_seed(0)
    model, _ = build_model(TINY)
    model.eval()
    drive = _drive()
    rows = end_rows(model, [drive])
    assert len(rows.end) == 9 + 5 + 2                    # each sample, and 5 + 2 alone
    single = rows.hidden[rows.single]
    later = [1, 2, 3, 4, 5, 7, 8]
    with torch.no_grad():
        for k, r in enumerate(later):
            ep = Episode(0, np.array([r]), drive.instructions[int(drive.episode[r])])
            want = episode_rows(model, drive, ep)[0, -1].numpy()
            np.testing.assert_allclose(single[k], want, rtol=1e-4, atol=1e-4)
    np.testing.assert_array_equal(rows.end[rows.single], drive.end[later])


def test_fit_end_head_learns_the_rows_and_folds_its_input_norm():
    """Separable rows with features on very different scales: the refitted head (its
    standardisation folded into the first layer) gets them right on raw rows."""
    from training.end_head import EndFitOptions, EndRows, end_metrics, fit_end_head
    rng = np.random.default_rng(1)
    d = TINY.backbone.dim
    hidden = (rng.standard_normal((400, d)) * np.linspace(0.01, 50, d) + 3).astype(np.float32)
    end = hidden[:, 5] > np.median(hidden[:, 5])
    rows = EndRows(hidden, end, np.arange(400) % 2 == 0)
    model, _ = build_model(TINY)
    losses = fit_end_head(model, rows, EndFitOptions(steps=150, lr=3e-3))
    assert losses[-1] < 0.3 * losses[0]
    m = end_metrics(model, rows, 0.5)
    assert m["episodes"]["precision"] > 0.9 and m["episodes"]["recall"] > 0.9
    assert m["one_frame_false_fire"] < 0.1


def test_end_metrics_see_a_head_that_fires_on_every_first_frame():
    """The shipped heads before the refit: P(end) high whenever the history is one frame.
    The episode rows look fine; the one-frame false fire rate says the loop would reset
    on every tick."""
    from training.end_head import EndRows, end_metrics
    model, _ = build_model(TINY)
    d = TINY.backbone.dim
    single = np.array([False] * 4 + [True] * 4)
    hidden = np.zeros((8, d), np.float32)
    hidden[single, 0] = 1.0                               # one-frame rows: feature 0 set
    with torch.no_grad():
        for p in model.end_predictor.parameters():
            p.zero_()
        model.end_predictor[0].weight[0, 0] = 10.0        # ReLU(10 x0) -> logit 1
        model.end_predictor[2].weight[1, 0] = 1.0
    end = np.array([False, False, True, False, True, False, False, False])
    m = end_metrics(model, EndRows(hidden, end, single), 0.75)
    assert m["episodes"]["precision"] is None and m["episodes"]["recall"] == 0.0
    assert m["one_frame"] == {"samples": 4, "positives": 1, "precision": 0.25, "recall": 1.0}
    assert m["one_frame_false_fire"] == 1.0
