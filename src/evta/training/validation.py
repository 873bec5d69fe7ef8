"""Validation and early stopping: the held-out split of the training episodes (:func:`split_validation`),
the scores an epoch is chosen by (:func:`validation_metrics`), and the step floor before which TD's targets
have not propagated (:func:`propagation_floor`)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from evta.eval.metrics import kendall_tau_a, terminal_mse
from evta.models.base import SuccessModel
from evta.training.config import VAL_SPLITS, TrainConfig
from evta.training.objectives import make_objective
from evta.training.source import EpisodeSource, _spec_and_where


def split_validation(source: EpisodeSource, fraction: float, seed: int,
                     by: str = "episode") -> tuple[list[int], list[int]]:
    """Hold out ``fraction`` of the episodes for early stopping; returns ``(train_ids, val_ids)``.

    ``by="episode"``: per (task, outcome), that fraction of the episodes (at least one where a group has
    >= 4). ``by="layout"``: per task, whole initial layouts (:func:`evta.data.layouts.episode_layout`) in a
    seeded random order until the fraction is reached (at least one layout where a task has >= 4 episodes
    and > 1 layout), so no validation layout occurs in training."""
    if by not in VAL_SPLITS:
        raise ValueError(f"split_validation: by must be one of {VAL_SPLITS}, got {by!r}")
    if fraction <= 0:
        return list(range(len(source))), []
    rng = np.random.default_rng([seed, 7919])
    val: list[int] = []
    if by == "episode":
        groups: dict[tuple[str, bool], list[int]] = {}
        for i, (_, task, _, success, _) in enumerate(source.meta):
            groups.setdefault((task, success), []).append(i)
        for key in sorted(groups):
            members = groups[key]
            k = int(round(fraction * len(members)))
            if len(members) >= 4:
                k = max(k, 1)
            val += [members[j] for j in rng.permutation(len(members))[:k]]
    else:
        from evta.data.layouts import episode_layout

        by_task: dict[str, dict[Any, list[int]]] = {}
        for i in range(len(source)):
            task, layout = episode_layout(source.layout_view(i), _spec_and_where(source, i)[1])
            by_task.setdefault(task, {}).setdefault(layout, []).append(i)
        for task in sorted(by_task):
            layouts = list(by_task[task].values())  # in order of first occurrence
            n = sum(len(members) for members in layouts)
            k = int(round(fraction * n))
            if n >= 4 and len(layouts) > 1:
                k = max(k, 1)
            taken = 0
            for j in rng.permutation(len(layouts)):
                if taken >= k or len(layouts[j]) > k - taken + len(layouts[j]) // 2:
                    continue  # skip a layout that would overshoot the fraction by more than half its size
                val += layouts[j]
                taken += len(layouts[j])
    val_set = set(val)
    return [i for i in range(len(source)) if i not in val_set], sorted(val)


@torch.no_grad()
def validation_metrics(model: SuccessModel, source: EpisodeSource, episodes: Sequence[int],
                       cfg: TrainConfig) -> dict[str, float]:
    """The validation split scored with the current weights. ``val_score`` (lower is better) chooses the
    epoch: for TD/MC the Brier score of p̂ at every anchor against the outcome (a proper scoring rule,
    minimised by the true success probability; with ``cfg.val_metric="terminal_mse"`` the terminal MSE
    instead, the Brier score then kept as ``val_brier``), for progress the MSE against normalised time on
    successes. TD/MC also report, for reading the curves only, the terminal MSE of ``p̂(x_T)`` against
    the outcome (``val_terminal_mse``) and Kendall's τ_a of ``p̂(x_T)`` per task (``val_tau_a``)."""
    objective = make_objective(cfg)
    errors, final, outcome, tasks = [], [], [], []
    for i in episodes:
        ep = source[i]
        p = model.predict(ep)
        y = objective.validation_target(ep)
        if y is None:
            continue
        if objective.reports_outcome:
            final.append(float(p[-1]))
            outcome.append(bool(ep.success))
            tasks.append(ep.task)
        errors.append(np.mean((p - y) ** 2))
    out = {"val_score": float(np.mean(errors)) if errors else math.nan}
    if final:
        out["val_terminal_mse"] = terminal_mse(final, outcome)
        tau = kendall_tau_a(tasks, outcome, final)
        if not math.isnan(tau):
            out["val_tau_a"] = tau
    if cfg.val_metric == "terminal_mse":  # TrainConfig allows it only where the outcome is predicted
        out["val_brier"], out["val_score"] = out["val_score"], out.get("val_terminal_mse", math.nan)
    return out


def propagation_floor(source: EpisodeSource, ids: Sequence[int], cfg: TrainConfig) -> dict[str, int]:
    """The optimizer steps TD's targets need to carry the terminal label back to an episode's first frame.

    Each TD tuple bootstraps ``x_t`` from ``x_t⁺``, which reaches ``s`` env steps further; the target network
    moves a fraction ``α`` of the way to the online one every ``K`` steps, so one hop of ``s`` env steps takes
    about ``K / α`` optimizer steps to settle (one time constant of the EMA). The longest training episode of
    ``T`` env steps needs ``ceil(T / s)`` hops: ``floor = ceil(T / s) · K / α``. This is the tabular bound; a
    network that generalises across states may propagate faster. MC and progress regress on labels that are
    there from the first step: no floor.
    """
    if cfg.min_steps >= 0:
        return {"steps": cfg.min_steps, "hops": 0, "steps_per_hop": 0, "longest_episode": 0}
    if not make_objective(cfg).uses_target_network or not ids:
        return {"steps": 0, "hops": 0, "steps_per_hop": 0, "longest_episode": 0}
    longest = max((source.meta[i][0] - 1) * source.meta[i][4] for i in ids)  # env steps
    hops = max(1, math.ceil(longest / cfg.stride))
    per_hop = math.ceil(cfg.ema_every / cfg.ema_alpha)
    return {"steps": hops * per_hop, "hops": hops, "steps_per_hop": per_hop, "longest_episode": int(longest)}
