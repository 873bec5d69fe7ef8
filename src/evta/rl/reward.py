"""The reward transform and its anchoring: one function, used by the online wrapper, offline
relabelling, the RL drivers and RLER alike.

``r_t = p̂_t − 1`` (a failure-probability penalty, the paper's Eq. reward-transformation). In RL the
step at which the episode first succeeds gets the environment's outcome instead (``z − 1`` with
``z = 1``, i.e. 0 under ``p − 1``), and steps after the first success get 0: the model is never asked
to score beyond the outcome it was trained to predict.

Step ``t`` is the transition ``o_t, a_t → o_{t+1}``; its reward is scored on the window ending at the
observation it leads to, ``o_{t+1}``. For an episode with ``T+1`` observations
``model.predict(episode)`` gives ``p̂`` at every observation and :func:`episode_rewards` the ``T``
step rewards.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # pragma: no cover
    from evta.data.episode import Episode
    from evta.models.base import SuccessModel

SUCCESS_OUTCOME = 1.0  # the environment's outcome at a success, z = 1


def dense_reward(p: np.ndarray, success_step: int | None = None,
                 outcome: float = SUCCESS_OUTCOME) -> np.ndarray:
    """Per-step rewards ``p̂ − 1`` from per-step success probabilities ``p`` (one per step).

    ``success_step``: index of the first step whose resulting observation is a success (``None`` if the
    episode never succeeds). That step gets ``outcome − 1`` (0 for a success) and later steps get 0.
    A failure keeps ``p̂ − 1`` everywhere, including a time-limit truncation (not a terminal outcome).
    """
    p = np.asarray(p, dtype=np.float64)
    if p.ndim != 1:
        raise ValueError(f"dense_reward: p must be one probability per step [T], got shape {p.shape}")
    if p.size and (not np.isfinite(p).all() or p.min() < 0.0 or p.max() > 1.0):
        raise ValueError("dense_reward: p must hold probabilities in [0, 1]")
    r = p - 1.0
    if success_step is not None:
        if not 0 <= success_step < len(p):
            raise ValueError(f"dense_reward: success_step {success_step} outside the {len(p)} steps")
        r[success_step] = float(outcome) - 1.0
        r[success_step + 1:] = 0.0
    return r.astype(np.float32)


def step_reward(p: float, success: bool, after_success: bool = False,
                outcome: float = SUCCESS_OUTCOME) -> float:
    """The same transform for one online step (the wrapper's view): ``p̂ − 1``, anchored at success."""
    if after_success:
        return 0.0
    if success:
        return float(outcome) - 1.0
    return float(p) - 1.0


def success_step_of(episode: Episode) -> int | None:
    """The step index of an episode's first success: episodes end at their first success (protocol)."""
    return episode.num_frames - 2 if episode.success and episode.num_frames >= 2 else None


def episode_rewards(model: SuccessModel, episode: Episode, batch_size: int = 256) -> tuple[np.ndarray, np.ndarray]:
    """``(p̂ at every observation [T+1], step rewards [T])`` for one stored episode.

    Step rewards are defined per environment step, so the episode must store every step
    (``frame_skip == 1``).
    """
    if episode.frame_skip != 1:
        raise ValueError(f"episode {episode.name!r}: field 'frame_skip': per-step rewards need every step "
                         f"stored (frame_skip 1), got {episode.frame_skip}")
    p = model.predict(episode, batch_size=batch_size)
    return p, dense_reward(p[1:], success_step_of(episode))
