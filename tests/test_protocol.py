"""The window protocol against hand-computed cases (DESIGN.md: w=5, s=2, zero-left padding, x_t⁺)."""

import numpy as np
import pytest

from evta.data.windows import (
    PAD,
    compact,
    eval_anchors,
    index_stride,
    next_window_indices,
    reversed_anchors,
    terminal_flags,
    window_indices,
)


def test_window_indices_hand_computed():
    idx = window_indices([0, 3, 8, 10], window=5, stride=2)
    assert idx.tolist() == [[PAD, PAD, PAD, PAD, 0], [PAD, PAD, PAD, 1, 3], [0, 2, 4, 6, 8], [2, 4, 6, 8, 10]]


def test_next_window_appends_one_frame_clamped_at_terminal():
    last = 10
    idx = next_window_indices([0, 8, 9, 10], last, window=5, stride=2)
    assert idx.tolist() == [[PAD, PAD, PAD, PAD, 0, 2], [0, 2, 4, 6, 8, 10], [1, 3, 5, 7, 9, 10],
                            [2, 4, 6, 8, 10, 10]]
    shifted = next_window_indices([0, 9], last, window=5, stride=2, shifted=True)
    assert shifted.tolist() == [[PAD, PAD, PAD, 0, 2], [2, 4, 6, 8, 10]]
    assert terminal_flags(np.array([0, 9, 10]), last).tolist() == [0.0, 0.0, 1.0]


def test_eval_and_reversed_anchors():
    # T = 20: anchors range(5, 20, 5)
    assert eval_anchors(21, 5).tolist() == [5, 10, 15]
    # reversed presentation: original anchors listed last-first, as indices into the reversed episode
    assert reversed_anchors(21, 5).tolist() == [5, 10, 15]
    assert reversed_anchors(23, 5).tolist() == [22 - 20, 22 - 15, 22 - 10, 22 - 5]
    # window of reversed anchor = original frames [a+8, a+6, ..., a] (beyond-the-end padded)
    last = 22
    r = reversed_anchors(23, 5)[0]  # original anchor 20
    orig = last - window_indices(r, 5, 2)[0]
    assert [int(o) if i >= 0 else PAD for o, i in zip(orig, window_indices(r, 5, 2)[0])] == [PAD, PAD, PAD, 22, 20]


def test_compact_is_a_per_frame_cache():
    idx = window_indices(np.arange(0, 6), 5, 2)
    frames, local = compact(idx)
    assert frames.tolist() == [0, 1, 2, 3, 4, 5]
    restored = np.where(local >= 0, frames[np.maximum(local, 0)], PAD)
    assert (restored == idx).all()


def test_index_stride_follows_frame_skip():
    assert index_stride(2, 1) == 2
    assert index_stride(2, 2) == 1
    with pytest.raises(ValueError, match="frame_skip"):
        index_stride(2, 3)
