"""How well a reward reads a set of rollouts: terminal quality of a success model, and the within-group
ranking that GRPO's group-relative advantage sees (rollouts of one initial layout form a group).

:func:`reward_quality` is the one implementation behind RLER's drift measurement
(:mod:`evta.pipelines.rler`) and the RL table's reward gate (``experiments/paper/rl_table.py``).

Keys (each only where it can be computed):

* ``n``, ``n_success``;
* with a model: ``mse`` (terminal p̂ against the episode's target), ``tau_a`` (Kendall τ_a of terminal p̂
  against success, per task), ``brier`` (every frame against the outcome), ``residual`` (the
  temporal-consistency residual mean(p̂_{t+s} − p̂_t)), ``mean_p``;
* with groups: ``group_tau_a`` (τ_a of the terminal p̂ against the outcome inside each group; without a
  model, of the episode return) and ``group_tau_a_return`` (of the episode return, what GRPO ranks),
  ``group_tau_a_groups`` (groups with both outcomes), ``groups``;
* with groups and the env's closeness in every episode (:func:`evta.rl.grpo.closeness_of`; ``closeness``
  picks the measure: ``closest``, how close the episode came, the default, or ``end``): among each
  group's failures, Spearman of the terminal p̂ (``group_closeness_spearman``; without a model, of the
  return) and of the return (``group_closeness_spearman_return``) with the closeness. Episodes recorded
  before rollouts kept their closest approach have only the end value: asked for ``closest``, those
  metrics are left out and ``closeness_missing`` counts the episodes that lack it (ask for ``end``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Hashable, Iterable
from typing import Any

import numpy as np

from evta.data.episode import Episode
from evta.eval.metrics import (
    brier,
    kendall_tau_a,
    temporal_consistency_residual,
    terminal_mse,
    within_group_closeness_spearman,
    within_group_tau_a,
)
from evta.rl.grpo import CLOSENESS, CLOSEST_KEY, closeness_of
from evta.rl.reward import dense_reward, success_step_of

_MISSING = object()


def _closeness(episode: Episode, measure: str) -> Any:
    """:func:`closeness_of`, or ``_MISSING`` for an episode recorded before its closest approach was kept."""
    meta = episode.meta
    if measure == "closest" and "obj_to_target" in meta and CLOSEST_KEY not in meta:
        return _MISSING
    return closeness_of(episode, measure)


def layout_group(episode: Episode) -> Hashable | None:
    """An episode's group: its ``meta["group"]`` (RLER's stored rollouts: the layout), else None."""
    return episode.meta.get("group")


def reward_quality(episodes: Iterable[Episode], model: Any = None,
                   episode_return: Callable[[Episode], float] | None = None,
                   group_of: Callable[[Episode], Hashable | None] = layout_group,
                   closeness: str = CLOSENESS) -> dict[str, Any]:
    """The metrics of the module docstring for ``episodes`` under ``model`` (a success model: its reward is
    ``p̂ − 1``) and/or ``episode_return`` (an episode's return under any reward; default: the model's dense
    return). Groups come from ``group_of``; within-group metrics need every episode to have one.

    Streams: one episode in memory at a time (only its predictions are kept)."""
    if model is None and episode_return is None:
        raise ValueError("reward_quality needs a model or an episode_return")
    measure = closeness
    preds, tasks, successes, targets, groups, returns, closeness = [], [], [], [], [], [], []
    for ep in episodes:
        p = model.predict(ep) if model is not None else None
        if p is not None:
            preds.append(p)
        tasks.append(ep.task)
        successes.append(bool(ep.success))
        targets.append(float(ep.target))
        groups.append(group_of(ep))
        if episode_return is not None:
            returns.append(float(episode_return(ep)))
        else:
            returns.append(float(dense_reward(p[1:], success_step_of(ep)).sum()) if len(p) > 1 else math.nan)
        closeness.append(_closeness(ep, measure))
    if not successes:
        return {"n": 0}
    out: dict[str, Any] = {"n": len(successes), "n_success": int(sum(successes))}
    terminal = [float(p[-1]) for p in preds] if model is not None else None
    if terminal is not None:
        outcomes = np.concatenate([np.full(len(p), float(ok)) for p, ok in zip(preds, successes)])
        out.update(mse=terminal_mse(terminal, targets), tau_a=kendall_tau_a(tasks, successes, terminal),
                   brier=brier(np.concatenate(preds), outcomes),
                   residual=temporal_consistency_residual(preds, step=int(model.stride)),
                   mean_p=float(np.mean(np.concatenate(preds))))
    if all(g is not None for g in groups):
        scores = terminal if terminal is not None else returns
        tau = within_group_tau_a(groups, scores, successes)
        tau_return = within_group_tau_a(groups, returns, successes)
        out.update(group_tau_a=tau.value if tau.groups else None,
                   group_tau_a_return=tau_return.value if tau_return.groups else None,
                   group_tau_a_groups=tau.groups, groups=len(set(groups)))
        missing = sum(c is _MISSING for c in closeness)
        if missing:
            out["closeness_missing"] = missing
        elif all(c is not None for c in closeness):
            rho = within_group_closeness_spearman(groups, scores, successes, closeness)
            rho_return = within_group_closeness_spearman(groups, returns, successes, closeness)
            out.update(group_closeness_spearman=rho.value if rho.groups else None,
                       group_closeness_spearman_return=rho_return.value if rho_return.groups else None,
                       group_closeness_groups=rho.groups)
    return out
