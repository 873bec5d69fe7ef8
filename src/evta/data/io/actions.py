"""An episode's actions as one row per stored frame: the layout LeRobot's ``action`` feature and the paper's
HDF5 ``actions`` dataset share.

An episode has ``T+1`` stored frames. Stored every env step (``frame_skip`` 1) it keeps the ``T`` actions
between them; stored every ``k = frame_skip`` steps it keeps one action per env step, up to ``T*k`` of them
(the last gap may be shorter when the env ended the episode off the grid). Row ``i`` holds the actions from
frame ``i`` to frame ``i+1``, flattened: with ``steps_per_row`` ``c`` it is ``[a_{ic}, …, a_{ic+c-1}]``,
``c * action_dim`` numbers (env step ``s`` of the row at columns ``s*A … s*A+A-1``). Rows past the last
action — the last frame's always, and the tail of a short last gap — are zeros; the number of real actions
(``env_steps``) is recorded beside them so a reader can drop the padding.

A LeRobot policy trained on such a dataset predicts ``c`` env steps' actions per frame (an action chunk of
``c``), which is what it must execute between two frames it sees.
"""

from __future__ import annotations

import numpy as np

from evta.data.episode import Episode


def fits(episode: Episode, steps_per_row: int) -> bool:
    """Whether ``episode``'s actions fill ``num_frames - 1`` rows of ``steps_per_row`` env steps each (the last
    row at least partly)."""
    if episode.actions is None:
        return False
    gaps = episode.num_frames - 1
    n = len(episode.actions)
    if gaps == 0:
        return n == 0
    return (gaps - 1) * steps_per_row < n <= gaps * steps_per_row


def steps_per_row(episode: Episode) -> int | None:
    """Env steps one frame's row holds for ``episode``: its ``frame_skip`` when it keeps an action per env
    step, 1 when it keeps one per stored frame; None without actions or when neither fits."""
    for candidate in dict.fromkeys((int(episode.frame_skip), 1)):
        if fits(episode, candidate):
            return candidate
    return None


def action_rows(episode: Episode, per_row: int) -> np.ndarray:
    """``float32 [num_frames, per_row * action_dim]``: row ``i`` the actions from frame ``i`` to ``i+1``,
    zero-padded (the caller checked :func:`fits`)."""
    assert episode.actions is not None
    dim = episode.actions.shape[1]
    flat = np.zeros((episode.num_frames * per_row, dim), np.float32)
    flat[: len(episode.actions)] = episode.actions
    return flat.reshape(episode.num_frames, per_row * dim)


def actions_from_rows(rows: np.ndarray, per_row: int, env_steps: int | None = None) -> np.ndarray:
    """Inverse of :func:`action_rows`: the env-step actions of ``rows`` (all but the last row), the first
    ``env_steps`` of them when given."""
    rows = np.asarray(rows, dtype=np.float32)
    if rows.shape[1] % per_row:
        raise ValueError(f"rows of {rows.shape[1]} numbers cannot hold {per_row} actions each")
    flat = rows[:-1].reshape(-1, rows.shape[1] // per_row)
    return np.ascontiguousarray(flat if env_steps is None else flat[:env_steps])


__all__ = ["fits", "steps_per_row", "action_rows", "actions_from_rows"]
