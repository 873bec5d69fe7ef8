"""Reward-quality metrics, as the paper's authors released them (see DESIGN.md, "Metrics").

Temporal consistency on expert demonstrations:

* :func:`voc` — tie-aware Spearman correlation of the predictions at anchors ``range(k, T, k)`` with
  ``[0 … n−1]``; a constant sequence scores 0; fewer than two anchors give NaN (skipped in averages).
* :func:`vroc` — the same on the demonstration presented reversed, against ``[n−1 … 0]``.

Outcome distinction on mixed rollouts:

* :func:`terminal_mse` — ``mean((p̂(x_T) − z)²)``; :func:`terminal_mse_parts` splits it by outcome and
  by the side of 0.5 the prediction falls on (wrong-side mistakes against under-confident right calls).
* :func:`kendall_tau_a` — per task, over every (success, failure) pair of terminal predictions,
  ``(concordant − discordant) / (n_s · n_f)`` (ties stay in the denominator), macro-averaged over the
  tasks that have both outcomes.

Within a group of rollouts from the same initial layout (what GRPO ranks), :class:`GroupScore` results:

* :func:`within_group_tau_a` — τ_a between each rollout's episode return under the reward and its outcome,
  averaged over the groups with both outcomes;
* :func:`within_group_closeness_spearman` — among a group's failures, Spearman of the return with the
  environment's own closeness signal (e.g. MetaWorld's ``obj_to_target`` at its closest over the episode,
  negated: :func:`evta.rl.grpo.closeness_of`), averaged over
  the groups with at least two failures.

Beyond the paper: :func:`brier`, :func:`expected_calibration_error` (+ :func:`reliability_curve` for the
plot) and :func:`temporal_consistency_residual` ``mean(p̂_{t+s} − p̂_t)``, whose expectation is 0 for a
model calibrated to the rollout policy (Theorem 1).

Every function takes plain sequences / numpy arrays and rejects NaN predictions loudly: a model that
emits NaN is broken, and silently dropping its outputs would flatter it.
"""

from __future__ import annotations

import math
from collections.abc import Hashable, Iterable, Sequence
from typing import Any, NamedTuple

import numpy as np

try:  # scipy ships with scikit-learn; the fallback keeps the metrics importable without it
    from scipy.stats import rankdata as _rankdata
except ImportError:  # pragma: no cover - exercised only where scipy is missing
    _rankdata = None

__all__ = [
    "spearman", "voc", "vroc", "terminal_mse", "terminal_mse_parts", "kendall_tau_a", "kendall_tau_a_per_task",
    "GroupScore", "within_group_tau_a", "within_group_closeness_spearman", "resolution_levels", "brier",
    "expected_calibration_error", "reliability_curve", "temporal_consistency_residual", "nanmean",
]


def _as_1d(values: Iterable[float] | np.ndarray, name: str) -> np.ndarray:
    array = np.asarray(list(values) if not isinstance(values, np.ndarray) else values, dtype=np.float64)
    if array.ndim != 1:
        array = array.reshape(-1)
    if np.isnan(array).any():
        raise ValueError(f"{name}: contains NaN at position {int(np.argwhere(np.isnan(array))[0][0])}")
    return array


def _average_ranks(values: np.ndarray) -> np.ndarray:
    """Ranks 1..n with ties given their average rank (what makes Spearman tie-aware)."""
    if _rankdata is not None:
        return np.asarray(_rankdata(values, method="average"), dtype=np.float64)
    order = np.argsort(values, kind="mergesort")
    sorted_values = values[order]
    ranks = np.empty(len(values), dtype=np.float64)
    start = 0
    while start < len(values):
        stop = start
        while stop + 1 < len(values) and sorted_values[stop + 1] == sorted_values[start]:
            stop += 1
        ranks[order[start:stop + 1]] = (start + stop) / 2.0 + 1.0
        start = stop + 1
    return ranks


def spearman(x: Sequence[float] | np.ndarray, y: Sequence[float] | np.ndarray) -> float:
    """Tie-aware Spearman correlation (Pearson on average ranks).

    Fewer than two points: NaN. Either side constant: 0.0 (scipy gives NaN there; the protocol scores
    a flat reward as uninformative, not as missing).
    """
    a, b = _as_1d(x, "x"), _as_1d(y, "y")
    if len(a) != len(b):
        raise ValueError(f"spearman: x has {len(a)} values but y has {len(b)}")
    if len(a) < 2:
        return math.nan
    ra, rb = _average_ranks(a), _average_ranks(b)
    ra -= ra.mean()
    rb -= rb.mean()
    denom = math.sqrt(float(ra @ ra) * float(rb @ rb))
    if denom == 0.0:
        return 0.0
    return float(np.clip(float(ra @ rb) / denom, -1.0, 1.0))


def voc(preds: Sequence[float] | np.ndarray) -> float:
    """Value-order correlation: Spearman(predictions in time order, ``[0 … n−1]``)."""
    p = _as_1d(preds, "voc preds")
    return spearman(p, np.arange(len(p), dtype=np.float64))


def vroc(reverse_preds: Sequence[float] | np.ndarray) -> float:
    """Reverse value-order correlation: predictions on the reversed demonstration, listed in
    presentation order, against ``[n−1 … 0]`` (a good model falls as the demo is played backwards)."""
    p = _as_1d(reverse_preds, "vroc preds")
    return spearman(p, np.arange(len(p) - 1, -1, -1, dtype=np.float64))


def terminal_mse(preds: Sequence[float] | np.ndarray, targets: Sequence[float] | np.ndarray) -> float:
    """``mean((p̂(x_T) − z)²)``; NaN for no episodes."""
    p, z = _as_1d(preds, "terminal preds"), _as_1d(targets, "terminal targets")
    if len(p) != len(z):
        raise ValueError(f"terminal_mse: {len(p)} predictions but {len(z)} targets")
    if len(p) == 0:
        return math.nan
    return float(np.mean((p - z) ** 2))


#: The cells of :func:`terminal_mse_parts`: (MSE key, count key, outcome, prediction side of the threshold).
MSE_PARTS: tuple[tuple[str, str, bool, str], ...] = (
    ("mse_success_high", "n_success_high", True, "high"),   # successes called successes: shortfall from 1
    ("mse_success_low", "n_success_low", True, "low"),      # successes called failures
    ("mse_failure_low", "n_failure_low", False, "low"),     # failures called failures: excess over 0
    ("mse_failure_high", "n_failure_high", False, "high"),  # failures called successes
)


def terminal_mse_parts(preds: Sequence[float] | np.ndarray, outcomes: Sequence[bool] | np.ndarray,
                       threshold: float = 0.5) -> dict[str, float]:
    """Terminal MSE against the hard outcome, split into the four cells of :data:`MSE_PARTS`.

    Each ``mse_*`` value is that cell's squared errors summed and divided by the number of *all*
    episodes, so the four add up to ``terminal_mse(preds, outcomes)`` (and stay additive under the
    macro average over tasks). ``n_*`` counts the episodes per cell. A prediction equal to the threshold
    counts as ``high``. NaN (and zero counts) for no episodes.
    """
    p = _as_1d(preds, "terminal preds")
    s = np.asarray([bool(v) for v in outcomes], dtype=bool)
    if len(p) != len(s):
        raise ValueError(f"terminal_mse_parts: {len(p)} predictions but {len(s)} outcomes")
    high = p >= threshold
    err = (p - s.astype(np.float64)) ** 2
    out: dict[str, float] = {}
    for key, count_key, outcome, side in MSE_PARTS:
        sel = (s == outcome) & (high if side == "high" else ~high)
        out[key] = float(err[sel].sum() / len(p)) if len(p) else math.nan
        out[count_key] = int(sel.sum())
    return out


def _tau_a_one_task(success_preds: np.ndarray, failure_preds: np.ndarray) -> float:
    """(concordant − discordant) / (n_s·n_f) with a sort instead of the O(n_s·n_f) pair loop."""
    failures = np.sort(failure_preds)
    below = np.searchsorted(failures, success_preds, side="left")  # failures strictly below each success
    not_above = np.searchsorted(failures, success_preds, side="right")
    concordant = float(below.sum())
    discordant = float((len(failures) - not_above).sum())
    return (concordant - discordant) / (len(success_preds) * len(failures))


def kendall_tau_a_per_task(tasks: Sequence[str], successes: Sequence[bool],
                           preds: Sequence[float] | np.ndarray) -> dict[str, float]:
    """τ_a for every task: NaN for a task that lacks successes or failures."""
    p = _as_1d(preds, "tau_a preds")
    s = np.asarray([bool(v) for v in successes], dtype=bool)
    t = list(tasks)
    if not len(t) == len(s) == len(p):
        raise ValueError(f"kendall_tau_a: {len(t)} tasks, {len(s)} outcomes and {len(p)} predictions "
                         "must have the same length")
    out: dict[str, float] = {}
    task_array = np.asarray(t, dtype=object)
    for task in dict.fromkeys(t):  # first-seen order
        sel = task_array == task
        ps, pf = p[sel & s], p[sel & ~s]
        out[task] = _tau_a_one_task(ps, pf) if len(ps) and len(pf) else math.nan
    return out


def kendall_tau_a(tasks: Sequence[str], successes: Sequence[bool], preds: Sequence[float] | np.ndarray) -> float:
    """Macro-average of per-task τ_a over the tasks that have both outcomes; NaN if none has."""
    return nanmean(kendall_tau_a_per_task(tasks, successes, preds).values())


class GroupScore(NamedTuple):
    """A metric averaged over groups of rollouts: its mean over the groups that counted (NaN if none) and
    how many groups that was."""

    value: float
    groups: int


def _groups(group_ids: Sequence[Hashable], *columns: np.ndarray) -> dict[Hashable, np.ndarray]:
    ids = list(group_ids)
    if any(len(c) != len(ids) for c in columns):
        raise ValueError(f"within-group metrics: {len(ids)} group ids but columns of lengths "
                         f"{[len(c) for c in columns]}")
    index: dict[Hashable, list[int]] = {}
    for i, g in enumerate(ids):  # first-seen order
        index.setdefault(g, []).append(i)
    return {g: np.asarray(rows) for g, rows in index.items()}


def within_group_tau_a(group_ids: Sequence[Hashable], returns: Sequence[float] | np.ndarray,
                       successes: Sequence[bool]) -> GroupScore:
    """Per group (rollouts sharing ``group_ids[i]``, e.g. the layout seed): τ_a between the episode returns
    under a reward and the outcomes, ``(concordant − discordant) / (n_s · n_f)`` over every (success,
    failure) pair (a tie counts in the denominator), averaged over the groups with both outcomes.

    A group whose outcomes are all equal gives GRPO nothing to rank by outcome and is skipped. 1 means
    that within every such group the reward ranks each success above each failure.
    """
    r = _as_1d(returns, "within-group returns")
    s = np.asarray([bool(v) for v in successes], dtype=bool)
    scores = []
    for rows in _groups(group_ids, r, s).values():
        rs, rf = r[rows][s[rows]], r[rows][~s[rows]]
        if len(rs) and len(rf):
            scores.append(_tau_a_one_task(rs, rf))
    return GroupScore(nanmean(scores), len(scores))


def resolution_levels(values: Sequence[float] | np.ndarray, resolution: float) -> np.ndarray:
    """Rank levels of ``values`` at a resolution: sorted, a new level starts where the gap to the previous
    value is at least ``resolution``, so values linked by smaller gaps share a level (0, 1, …; in the input's
    order). ``resolution`` 0 gives every distinct value its own level."""
    v = _as_1d(values, "resolution values")
    if resolution < 0:
        raise ValueError(f"resolution_levels: resolution must be >= 0, got {resolution}")
    order = np.argsort(v, kind="stable")
    gaps = np.diff(v[order])
    steps = (gaps >= resolution) & (gaps > 0)
    levels = np.empty(len(v), dtype=np.int64)
    levels[order] = np.concatenate([[0], np.cumsum(steps)]) if len(v) else []
    return levels


def within_group_closeness_spearman(group_ids: Sequence[Hashable], returns: Sequence[float] | np.ndarray,
                                    successes: Sequence[bool], closeness: Sequence[float] | np.ndarray,
                                    min_spread: float = 0.0, tie_below: float = 0.0) -> GroupScore:
    """Among each group's failures, tie-aware Spearman of the episode return with the environment's own
    closeness signal (larger = closer to success: pass ``−obj_to_target`` for a distance, or MetaWorld's
    ``in_place_reward``), averaged over the groups that counted.

    A group counts when it has at least two failures whose closeness is not all equal (otherwise there
    is no order to match), and spreads over at least ``min_spread`` (closeness differences below the
    signal's resolution are noise to order). With ``tie_below`` > 0 the failures' closeness is ranked at
    that resolution (:func:`resolution_levels`): failures linked by smaller gaps tie, so the jitter among
    them is not ordered either. Returns that are all equal score 0 (a reward that cannot tell near misses
    from far ones), as :func:`spearman` scores a constant side.
    """
    r = _as_1d(returns, "within-group returns")
    c = _as_1d(closeness, "within-group closeness")
    s = np.asarray([bool(v) for v in successes], dtype=bool)
    scores = []
    for rows in _groups(group_ids, r, s, c).values():
        failed = rows[~s[rows]]
        if len(failed) >= 2 and np.ptp(c[failed]) > 0 and np.ptp(c[failed]) >= min_spread:
            near = resolution_levels(c[failed], tie_below) if tie_below > 0 else c[failed]
            scores.append(spearman(r[failed], near))
    return GroupScore(nanmean(scores), len(scores))


def brier(preds: Sequence[float] | np.ndarray, outcomes: Sequence[float] | np.ndarray) -> float:
    """``mean((p̂ − outcome)²)``; NaN for no predictions."""
    return terminal_mse(preds, outcomes)


def _bin_index(p: np.ndarray, bins: int) -> np.ndarray:
    if bins < 1:
        raise ValueError(f"bins must be >= 1, got {bins}")
    if len(p) and (p.min() < 0.0 or p.max() > 1.0):
        raise ValueError(f"calibration needs probabilities in [0, 1], got range [{p.min()}, {p.max()}]")
    # equal-width bins [0, 1/b), …, [(b−1)/b, 1]: 1.0 belongs to the last bin
    return np.minimum((p * bins).astype(np.int64), bins - 1)


def reliability_curve(preds: Sequence[float] | np.ndarray, outcomes: Sequence[float] | np.ndarray,
                      bins: int = 10) -> dict[str, list[Any]]:
    """Per equal-width bin: edges, count, mean prediction and observed success rate (None if empty)."""
    p, o = _as_1d(preds, "calibration preds"), _as_1d(outcomes, "calibration outcomes")
    if len(p) != len(o):
        raise ValueError(f"reliability_curve: {len(p)} predictions but {len(o)} outcomes")
    idx = _bin_index(p, bins)
    counts = np.bincount(idx, minlength=bins)
    sum_p = np.bincount(idx, weights=p, minlength=bins)
    sum_o = np.bincount(idx, weights=o, minlength=bins)
    mean_pred = [float(sp / c) if c else None for sp, c in zip(sum_p, counts)]
    frac_pos = [float(so / c) if c else None for so, c in zip(sum_o, counts)]
    return {"edges": np.linspace(0.0, 1.0, bins + 1).tolist(), "count": counts.astype(int).tolist(),
            "mean_pred": mean_pred, "frac_pos": frac_pos}


def expected_calibration_error(preds: Sequence[float] | np.ndarray, outcomes: Sequence[float] | np.ndarray,
                               bins: int = 10) -> float:
    """``Σ_b (n_b / N) · |mean p̂_b − mean outcome_b|`` over equal-width bins; NaN for no predictions."""
    curve = reliability_curve(preds, outcomes, bins)
    total = sum(curve["count"])
    if total == 0:
        return math.nan
    return float(sum(c / total * abs(mp - fp)
                     for c, mp, fp in zip(curve["count"], curve["mean_pred"], curve["frac_pos"]) if c))


def temporal_consistency_residual(pred_sequences: Iterable[Sequence[float] | np.ndarray], step: int) -> float:
    """``mean(p̂_{t+s} − p̂_t)`` pooled over every pair ``(t, t+s)`` inside every sequence.

    Each sequence is one held-out rollout's ``p̂`` at consecutive stored frames; ``step`` is the stride in
    stored frames. Sequences shorter than ``step + 1`` contribute nothing; NaN if none contributes.
    """
    if step < 1:
        raise ValueError(f"temporal_consistency_residual: step must be >= 1, got {step}")
    total, count = 0.0, 0
    for i, seq in enumerate(pred_sequences):
        p = _as_1d(seq, f"residual sequence {i}")
        if len(p) > step:
            diff = p[step:] - p[:-step]
            total += float(diff.sum())
            count += len(diff)
    return total / count if count else math.nan


def nanmean(values: Iterable[float | None]) -> float:
    """Mean of the finite values (None and NaN skipped); NaN when nothing is left."""
    kept = [float(v) for v in values if v is not None and not math.isnan(float(v))]
    return float(sum(kept) / len(kept)) if kept else math.nan
