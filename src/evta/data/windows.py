"""The window protocol: anchor indices, left padding, ``x_t`` and ``x_t⁺``.

One implementation used by training, scoring, metrics and the RL wrapper alike.

``x_t`` is the ``w``-frame window ``[t-(w-1)s, …, t-s, t]``; indices before 0 are padding (index
``-1``, mask ``False``). ``x_t⁺`` is ``x_t`` with the one frame ``min(t+s, T)`` appended (``w+1``
frames, the paper's released code); the "shifted" variant is the ``w``-frame window ending at
``min(t+s, T)``. All indices are in stored frames; see :func:`index_stride` for episodes that store
every k-th environment step.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

import numpy as np

PAD = -1


@dataclasses.dataclass
class WindowJob:
    """Windows of one episode to score: its task, its observation arrays (``[T+1, ...]`` per key) and
    ``indices [B, w]`` into those frames (what :func:`evta.models.scoring.score_jobs` takes)."""

    task: str
    observations: Mapping[str, np.ndarray]
    indices: np.ndarray

    @property
    def num_windows(self) -> int:
        return int(self.indices.shape[0])


def index_stride(stride: int, frame_skip: int) -> int:
    """The protocol stride (in environment steps) expressed in stored frames."""
    if stride % frame_skip != 0:
        raise ValueError(
            f"stride {stride} is not a multiple of the episode's frame_skip {frame_skip}: the window "
            "needs frames that were not stored")
    return stride // frame_skip


def window_indices(anchors: np.ndarray | int, window: int, stride: int) -> np.ndarray:
    """``[N, w]`` frame indices of ``x_t`` for each anchor, oldest first, ``PAD`` before frame 0."""
    anchors = np.atleast_1d(np.asarray(anchors, dtype=np.int64))
    offsets = stride * np.arange(-(window - 1), 1, dtype=np.int64)
    idx = anchors[:, None] + offsets[None, :]
    idx[idx < 0] = PAD
    return idx


def next_window_indices(anchors: np.ndarray | int, last: int, window: int, stride: int,
                        shifted: bool = False) -> np.ndarray:
    """Frame indices of ``x_t⁺``: ``[N, w+1]`` (default) or ``[N, w]`` for the shifted variant."""
    anchors = np.atleast_1d(np.asarray(anchors, dtype=np.int64))
    nxt = np.minimum(anchors + stride, last)
    if shifted:
        return window_indices(nxt, window, stride)
    return np.concatenate([window_indices(anchors, window, stride), nxt[:, None]], axis=1)


def terminal_flags(anchors: np.ndarray, last: int) -> np.ndarray:
    """``d_t = [t == T]``."""
    return (np.asarray(anchors) == last).astype(np.float32)


def eval_anchors(num_frames: int, every: int) -> np.ndarray:
    """VOC/VROC anchors ``range(k, T, k)`` with ``T = num_frames - 1``."""
    return np.arange(every, num_frames - 1, every, dtype=np.int64)


def reversed_anchors(num_frames: int, every: int) -> np.ndarray:
    """Anchors of the reversed presentation, as indices into the reversed episode, in presentation order.

    Original anchor ``a`` (from :func:`eval_anchors`, listed last-first) becomes ``T - a``; its forward
    window in the reversed episode is the original ``[a+(w-1)s, …, a]``, padded beyond the end.
    """
    last = num_frames - 1
    return last - eval_anchors(num_frames, every)[::-1]


def compact(indices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Frames needed by a set of windows, each once: ``(unique_frames, local_indices)``.

    ``local_indices`` has the shape of ``indices`` and points into ``unique_frames`` (``PAD`` stays).
    Encoding ``unique_frames`` once and gathering with ``local_indices`` is the per-frame cache.
    """
    flat = indices.reshape(-1)
    valid = flat[flat != PAD]
    unique, inverse = np.unique(valid, return_inverse=True)
    local = np.full(flat.shape, PAD, dtype=np.int64)
    local[flat != PAD] = inverse
    return unique, local.reshape(indices.shape)
