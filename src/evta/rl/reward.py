"""The reward in RL: the transform and its anchoring (one function, used by the online wrapper, offline
relabelling, the RL drivers and RLER alike), and :class:`RewardSpec`, the one description of which reward
a run optimises (``evta rl``, ``experiments/paper/rl_table.py`` and RLER build the same object).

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

from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:  # pragma: no cover
    from evta.data.episode import Episode
    from evta.models.base import SuccessModel

SUCCESS_OUTCOME = 1.0  # the environment's outcome at a success, z = 1
BASELINE_KINDS = ("sparse", "recap")
"""Rewards without a model (:mod:`evta.rl.baseline_rewards`)."""
MODEL_KINDS = ("mc", "progress", "evta", "evta_soft")
"""Rewards ``p̂ − 1`` of a success-probability model, named by the objective it was trained with."""
REWARDS = BASELINE_KINDS + MODEL_KINDS
TRANSFORM = "p-1"
"""How a model's p̂ becomes a reward: :func:`dense_reward` (``p̂ − 1``, anchored at the first success)."""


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


class RewardSpec:
    """The reward a run optimises: its ``kind`` (:data:`REWARDS`), the model behind it (a directory, or a
    model already loaded), and how it is applied. One object serves every algorithm: :meth:`episode` gives
    a finished episode's step rewards (GRPO, offline relabelling), :meth:`wrap` puts the same reward into an
    env, step by step (PPO). A model reward is always ``p̂ − 1`` (:data:`TRANSFORM`); the model reads its
    own observation set, and ``cameras`` / ``size`` say what the training env must render for it (the
    policy reads the state)."""

    def __init__(self, kind: str, max_steps: int, model_dir: str | None = None, obs_set: str | None = None,
                 model: Any = None):
        if kind not in REWARDS:
            raise ValueError(f"reward: unknown {kind!r}; choose from {REWARDS}")
        self.kind, self.max_steps, self.model_dir = kind, max_steps, model_dir
        self.model = model
        self.cameras: tuple[str, ...] = ()
        self.size = 64
        self.obs_set: str | None = None
        if kind in BASELINE_KINDS:
            self.model = None
            return
        from evta.models.factory import load_model, observation_spec

        if self.model is None:
            if not model_dir:
                raise ValueError(f"reward {kind} needs a reward model directory")
            self.model = load_model(model_dir, expect={"obs_set": obs_set} if obs_set else None)
        self.obs_set = self.model.config.obs_set  # both backbones record it
        spec = observation_spec(self.model)
        self.cameras = tuple(k for k, v in spec.items() if v["kind"] == "image")
        if self.cameras:
            height = spec[self.cameras[0]]["shape"][0]
            # a model that reads any size (the VLM) resizes to its image_size: render at that size
            self.size = int(height if height is not None else self.model.config.image_size[0])

    def episode(self, ep: Episode) -> np.ndarray:
        """Step rewards ``[T]`` of a finished episode."""
        if self.model is None:
            from evta.rl.baseline_rewards import baseline_reward

            return baseline_reward(self.kind, len(ep.actions), success_step_of(ep), self.max_steps)
        return episode_rewards(self.model, ep)[1]

    def wrap(self, env: Any) -> Any:
        """``env`` whose step reward is this reward (the online view of :meth:`episode`)."""
        if self.model is None:
            from evta.rl.baseline_rewards import BaselineRewardWrapper

            return BaselineRewardWrapper(env, self.kind, self.max_steps)
        from evta.rl.wrapper import SuccessRewardWrapper

        return SuccessRewardWrapper(env, self.model)

    def describe(self) -> dict[str, Any]:
        """What a run's record says about its reward."""
        return {"kind": self.kind, "model": self.model_dir, "obs_set": self.obs_set,
                "transform": TRANSFORM if self.model is not None else self.kind}
