"""The LMDrive history rules: stride, newest frame, and the three resets."""
import numpy as np

from edge.config import HistoryConfig
from edge.history import (RESET_END, RESET_INSTRUCTION, RESET_MAX_FRAMES, History,
                          apply_repeat_penalty, context_frames, context_rows, kept_frames,
                          pad_instruction, sequence_layout)


def test_kept_frames_stride_plus_newest():
    assert kept_frames(0, 4) == []
    assert kept_frames(1, 4) == [0]
    assert kept_frames(5, 4) == [0, 4]            # newest (4) is on the stride: once
    assert kept_frames(7, 4) == [0, 4, 6]         # newest 6 is transient
    assert kept_frames(9, 4) == [0, 4, 8]


def test_strided_frames_form_a_stable_prefix():
    for n in range(1, 60):
        a, b = kept_frames(n, 4), kept_frames(n + 1, 4)
        stable_a = [f for f in a if f % 4 == 0]
        assert b[:len(stable_a)] == stable_a


def test_instruction_change_resets_before_the_step():
    h = History(HistoryConfig())
    for _ in range(6):
        h.start_frame("turn left")
    index, reason = h.start_frame("go straight")
    assert (index, reason) == (0, RESET_INSTRUCTION)
    assert h.kept() == [0]


def test_first_frame_is_not_a_reset():
    h = History(HistoryConfig())
    assert h.start_frame("turn left") == (0, None)


def test_end_probability_resets_after_the_step():
    h = History(HistoryConfig())
    h.start_frame("turn left")
    h.start_frame("turn left")
    assert h.finish_frame(0.75) is False          # at the threshold: no reset
    assert h.start_frame("turn left") == (2, None)
    assert h.finish_frame(0.76) is True
    assert h.start_frame("turn left") == (0, RESET_END)


def test_more_than_max_frames_resets():
    h = History(HistoryConfig(max_frames=400))
    for i in range(400):
        assert h.start_frame("x")[0] == i
    assert h.kept()[-1] == 399 and len(h.kept()) == 101
    assert h.start_frame("x") == (0, RESET_MAX_FRAMES)


def test_notice_budget_is_shared_by_the_history():
    h = History(HistoryConfig(max_notice_tokens=5))
    h.start_frame("x", [1, 2, 3])
    h.start_frame("x", [4, 5, 6])
    assert h.notice_of(0) == [1, 2, 3] and h.notice_of(1) == [4, 5]
    h.start_frame("y")
    assert h.notice_of(0) == [] and h.notice_tokens_used == 0


def test_context_is_the_newest_kept_frames_oldest_first():
    assert context_frames(0, 4, 4) == []
    assert context_frames(3, 4, 4) == [0, 2]                  # shorter history: fewer
    assert context_frames(14, 4, 4) == [4, 8, 12, 13]         # 13 is the transient newest
    assert context_frames(13, 4, 2) == [8, 12]


def test_layout_rows_follow_instruction_frames_and_notices():
    starts, length = sequence_layout(5, [0, 4, 6], {4: [7, 7]})
    assert starts == {0: 5, 4: 9, 6: 15} and length == 19     # frame 4's notice: rows 13, 14
    assert context_rows(starts, [4, 6]) == [9, 10, 11, 12, 15, 16, 17, 18]


def test_instruction_is_cut_and_padded_with_a_mask():
    ids, mask = pad_instruction(list(range(1, 80)), 64)
    assert ids.shape == mask.shape == (1, 64) and ids.dtype == mask.dtype == np.int64
    assert ids[0, -1] == 64 and mask.sum() == 64
    out = (np.full((1, 4), 9, np.int64), np.full((1, 4), 9, np.int64))
    ids, mask = pad_instruction([3, 5], 4, out=out)
    assert ids is out[0] and ids.tolist() == [[3, 5, 0, 0]] and mask.tolist() == [[1, 1, 0, 0]]


def test_repeat_penalty_covers_the_set_of_generated_ids():
    logits = np.array([2.0, -2.0, 0.5, 3.0], np.float32)
    got = apply_repeat_penalty(logits, [0, 1, 0], 2.0)        # 0 twice: penalised once
    assert got is logits and logits.tolist() == [1.0, -4.0, 0.5, 3.0]
    assert apply_repeat_penalty(logits, np.array([], np.int64), 2.0).tolist() == [1.0, -4.0, 0.5, 3.0]
