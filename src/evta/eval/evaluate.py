"""Reward-quality evaluation of a success-probability model: ``evta eval``.

Two kinds of held-out data, each streamed one episode at a time (a list or an
:class:`~evta.data.store.EpisodeStore` works):

* **expert demonstrations** → temporal consistency. VOC: ``p̂`` at the anchors
  ``windows.eval_anchors(T+1, k)`` with forward windows ``[a−8, …, a]``. VROC: the same demonstration
  presented reversed (``episode.reversed()``) at ``windows.reversed_anchors(T+1, k)`` — a forward
  window at reversed anchor ``T−a`` covers original frames ``[a+8, …, a]``, zero-padded beyond the end,
  exactly the protocol's reversed window — with predictions listed in presentation order. Failed
  demonstrations are skipped (and counted): they do not show progress to completion.
* **mixed rollouts** → outcome distinction and calibration. ``p̂`` at every stored frame; the terminal
  prediction is ``p̂`` at the last stored frame. Terminal MSE and Kendall τ_a compare it with the **hard
  outcome** ``float(success)``, not with ``episode.target``: a held-out rollout's soft target is a
  training-time construct, and evaluation asks whether the model knows what actually happened.
  Brier and ECE use ``p̂`` at the VOC anchors plus the terminal frame against the outcome; the temporal
  residual ``mean(p̂_{t+s} − p̂_t)`` pools every pair of stored frames one model stride apart.

A task is ``episode.meta["env_name"]`` when present, else ``episode.task``. Per-task metrics are
averaged per suite (``suites`` maps task → suite; else ``episode.meta["suite"]``) and overall as the
mean over tasks (macro), NaN-skipping. τ_a overall is the macro average over tasks that have both
outcomes, as in :func:`evta.eval.metrics.kendall_tau_a`.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

from evta.config import opt, required, same_as
from evta.data.episode import Episode
from evta.data.layouts import episode_layout
from evta.data.windows import eval_anchors, index_stride, reversed_anchors
from evta.eval import metrics
from evta.eval.score import ScoreConfig
from evta.models.factory import load_model  # either backbone's directory; imports torch only when it loads

__all__ = ["evaluate", "task_key", "EvalConfig", "load_model"]


def task_key(episode: Episode) -> str:
    """The name a task is reported under: ``meta["env_name"]`` (e.g. ``push-v3``) or the instruction."""
    return str(episode.meta.get("env_name") or episode.task)


@dataclasses.dataclass
class _TaskAccumulator:
    suite: str | None = None
    voc: list[float] = dataclasses.field(default_factory=list)
    vroc: list[float] = dataclasses.field(default_factory=list)
    failed_demos_skipped: int = 0
    terminal_preds: list[float] = dataclasses.field(default_factory=list)
    outcomes: list[bool] = dataclasses.field(default_factory=list)
    rollout_names: list[str | None] = dataclasses.field(default_factory=list)
    anchor_preds: list[np.ndarray] = dataclasses.field(default_factory=list)
    anchor_outcomes: list[np.ndarray] = dataclasses.field(default_factory=list)
    residual_sum: float = 0.0
    residual_count: int = 0
    demo_curves: list[dict[str, list[float]]] = dataclasses.field(default_factory=list)
    success_curves: list[list[float]] = dataclasses.field(default_factory=list)
    failure_curves: list[list[float]] = dataclasses.field(default_factory=list)
    layouts: dict[str, set | None] = dataclasses.field(default_factory=lambda: {"demo": set(), "rollout": set()})
    """Per kind (``demo``, ``rollout``), the distinct layouts scored (:func:`evta.data.layouts.episode_layout`);
    ``None`` once an episode's layout cannot be read (no ``meta["layout"]`` and no MetaWorld state)."""

    def add_layout(self, episode: Episode, kind: str) -> None:
        if self.layouts[kind] is None:
            return
        try:
            self.layouts[kind].add(episode_layout(episode)[1])
        except ValueError:
            self.layouts[kind] = None

    def _layout_count(self, kind: str, scored: int) -> int | None:
        return len(self.layouts[kind]) if self.layouts[kind] is not None and scored else None

    def summary(self, bins: int) -> dict[str, Any]:
        outcomes = np.asarray(self.outcomes, dtype=bool)
        preds = np.asarray(self.terminal_preds, dtype=np.float64)
        anchor_p = np.concatenate(self.anchor_preds) if self.anchor_preds else np.zeros(0)
        anchor_o = np.concatenate(self.anchor_outcomes) if self.anchor_outcomes else np.zeros(0)
        n_s, n_f = int(outcomes.sum()), int((~outcomes).sum())
        tau = (metrics.kendall_tau_a(["t"] * len(preds), outcomes, preds) if n_s and n_f else math.nan)
        return {
            "voc": metrics.nanmean(self.voc),
            "vroc": metrics.nanmean(self.vroc),
            "mse": metrics.terminal_mse(preds, outcomes.astype(np.float64)),
            "tau_a": tau,
            "brier": metrics.brier(anchor_p, anchor_o),
            "ece": metrics.expected_calibration_error(anchor_p, anchor_o, bins),
            "residual": self.residual_sum / self.residual_count if self.residual_count else math.nan,
            "n_demos": len(self.voc),
            "n_demos_failed_skipped": self.failed_demos_skipped,
            "n_rollouts": len(preds),
            "n_success": n_s,
            "n_failure": n_f,
            "n_anchors": len(anchor_p),
            "n_demo_layouts": self._layout_count("demo", len(self.voc)),
            "n_rollout_layouts": self._layout_count("rollout", len(preds)),
            "suite": self.suite,
            **metrics.terminal_mse_parts(preds, outcomes),
        }

    def terminal_rows(self) -> list[dict[str, Any]]:
        return [{"episode": n, "success": o, "p": p}
                for n, o, p in zip(self.rollout_names, self.outcomes, self.terminal_preds)]


def _check_prediction(p: np.ndarray, expected: int, episode: Episode, what: str) -> np.ndarray:
    p = np.asarray(p, dtype=np.float64).reshape(-1)
    name = episode.name or episode.meta.get("episode_id")
    if len(p) != expected:
        raise RuntimeError(f"episode {name!r}: model.predict returned {len(p)} values for {expected} {what}")
    if not np.isfinite(p).all() or (len(p) and (p.min() < 0.0 or p.max() > 1.0)):
        raise RuntimeError(f"episode {name!r}: model.predict returned values outside [0, 1] or NaN for {what}")
    return p


def _score_demo(model: Any, demo: Episode, acc: _TaskAccumulator, every: int, max_curves: int) -> None:
    """VOC on a demonstration's forward anchors and VROC on its reversed frames."""
    n = demo.num_frames
    forward_anchors = eval_anchors(n, every)
    backward_anchors = reversed_anchors(n, every)
    forward = _check_prediction(model.predict(demo, forward_anchors), len(forward_anchors), demo, "anchors")
    backward = _check_prediction(model.predict(demo.reversed(), backward_anchors), len(backward_anchors),
                                 demo, "reversed anchors")
    acc.voc.append(metrics.voc(forward))
    acc.vroc.append(metrics.vroc(backward))
    if len(acc.demo_curves) < max_curves:
        acc.demo_curves.append({"forward": forward.tolist(), "reversed": backward.tolist()})


def _score_rollout(model: Any, rollout: Episode, acc: _TaskAccumulator, every: int, max_curves: int) -> None:
    """A rollout's terminal prediction, its anchors' predictions for calibration and its TD residual."""
    n = rollout.num_frames
    p = _check_prediction(model.predict(rollout), n, rollout, "stored frames")
    outcome = bool(rollout.success)
    acc.terminal_preds.append(float(p[-1]))
    acc.outcomes.append(outcome)
    acc.rollout_names.append(rollout.name or rollout.meta.get("episode_id"))
    anchors = np.unique(np.append(eval_anchors(n, every), n - 1))
    acc.anchor_preds.append(p[anchors])
    acc.anchor_outcomes.append(np.full(len(anchors), float(outcome)))
    step = index_stride(int(model.stride), rollout.frame_skip)
    if n > step:
        diff = p[step:] - p[:-step]
        acc.residual_sum += float(diff.sum())
        acc.residual_count += len(diff)
    curves = acc.success_curves if outcome else acc.failure_curves
    if len(curves) < max_curves:
        curves.append(p.tolist())


def _averages(tasks: dict[str, dict[str, Any]]) -> tuple[dict[str, Any], dict[str, dict[str, Any]]]:
    """The mean over every task, and over the tasks of each suite."""
    metric_keys = ("voc", "vroc", "mse", "tau_a", "brier", "ece", "residual",
                   *(key for key, *_ in metrics.MSE_PARTS))
    count_keys = ("n_demos", "n_rollouts", "n_success", "n_failure",
                  *(count_key for _, count_key, *_ in metrics.MSE_PARTS))

    def average(names: list[str]) -> dict[str, Any]:
        out: dict[str, Any] = {k: metrics.nanmean(tasks[n][k] for n in names) for k in metric_keys}
        out.update({k: int(sum(tasks[n][k] for n in names)) for k in count_keys})
        for k in ("n_demo_layouts", "n_rollout_layouts"):  # tasks' layouts are their own: the sum is distinct
            values = [tasks[n][k] for n in names]
            out[k] = int(sum(values)) if all(v is not None for v in values) else None
        out["n_tasks"] = len(names)
        return out

    suite_names: dict[str, list[str]] = {}
    for name, summary in tasks.items():
        if summary["suite"]:
            suite_names.setdefault(summary["suite"], []).append(name)
    return average(list(tasks)), {s: {**average(names), "tasks": names} for s, names in suite_names.items()}


def evaluate(model: Any, demos: Iterable[Episode], rollouts: Iterable[Episode], every: int = 5,
             suites: Mapping[str, str] | None = None, max_curves: int = 3, bins: int = 10,
             skip_failed_demos: bool = True) -> dict[str, Any]:
    """Evaluate ``model`` (a :class:`~evta.models.base.SuccessModel`: ``predict(episode, anchors)``).

    Returns ``{"average", "tasks", "suites", "reliability", "curves", "terminal", "config"}`` (see
    :mod:`evta.eval.report`); ``terminal`` lists every rollout's terminal ``p̂`` per task (episode name,
    outcome, ``p``), for finding the episodes behind the MSE. ``max_curves`` bounds the kept
    per-episode curves per task and kind (successful rollouts, failed rollouts, demonstrations), so
    memory stays flat on large stores.
    """
    if every < 1:
        raise ValueError(f"every must be >= 1, got {every}")
    per_task: dict[str, _TaskAccumulator] = {}

    def acc_for(episode: Episode) -> _TaskAccumulator:
        key = task_key(episode)
        if key not in per_task:
            suite = (suites or {}).get(key) or episode.meta.get("suite")
            per_task[key] = _TaskAccumulator(suite=str(suite) if suite else None)
        return per_task[key]

    for demo in demos:
        acc = acc_for(demo)
        if skip_failed_demos and not demo.success:
            acc.failed_demos_skipped += 1
            continue
        _score_demo(model, demo, acc, every, max_curves)
        acc.add_layout(demo, "demo")
    for rollout in rollouts:
        acc = acc_for(rollout)
        _score_rollout(model, rollout, acc, every, max_curves)
        acc.add_layout(rollout, "rollout")
    if not per_task:
        raise ValueError("evaluate: no demonstrations and no rollouts were given")

    tasks = {name: acc.summary(bins) for name, acc in per_task.items()}
    average, suite_averages = _averages(tasks)
    all_anchor_p = [p for acc in per_task.values() for p in acc.anchor_preds]
    all_anchor_o = [o for acc in per_task.values() for o in acc.anchor_outcomes]
    reliability = (metrics.reliability_curve(np.concatenate(all_anchor_p), np.concatenate(all_anchor_o), bins)
                   if all_anchor_p else None)
    return {
        "average": average,
        "tasks": tasks,
        "suites": suite_averages,
        "reliability": reliability,
        "curves": {
            "rollouts": {n: {"success": a.success_curves, "failure": a.failure_curves}
                         for n, a in per_task.items() if a.success_curves or a.failure_curves},
            "demos": {n: a.demo_curves for n, a in per_task.items() if a.demo_curves},
        },
        "terminal": {n: a.terminal_rows() for n, a in per_task.items() if a.terminal_preds},
        "config": {"every": every, "bins": bins, "window": getattr(model, "window", None), "stride": model.stride,
                   "terminal_target": "hard outcome float(success)", "skip_failed_demos": skip_failed_demos},
    }


# ---------------------------------------------------------------------------------------------- CLI
@dataclasses.dataclass
class EvalConfig:
    """Every option of ``evta eval``."""

    model: str = same_as(ScoreConfig, "model")
    demos: str = required("episode store of held-out expert demonstrations")
    rollouts: str = required("episode store of held-out mixed-quality rollouts")
    out: str = required("output directory (results.json/.md/.csv, PNG plots)")
    every: int = opt(5, "anchor spacing k in stored frames")
    name: str | None = opt(None, "method name in the tables (default: model dir name)")
    suites: str | None = opt(None, "JSON file mapping task -> suite (default: episode meta 'suite', if any)")
    bins: int = opt(10, "equal-width bins for ECE")
    max_curves: int = opt(3, "curves per task and kind kept for plots")
    threads: int | None = opt(None, "torch CPU threads (default: torch's)")
