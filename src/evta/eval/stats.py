"""Paired comparisons of RL results: sign-flip tests, Holm correction, confidence intervals.

A comparison of two rewards is made on *paired* results: the same (task, seed) runs both arms with the
same start policy, the same training layouts and the same evaluation episodes, so the difference
``d_i = a_i − b_i`` of each pair removes what the pair shares (task difficulty, the seed's layouts).

* :func:`sign_flip_test` — two-sided permutation test of ``mean(d) = 0`` under the null that each
  difference is as likely positive as negative: exact over all ``2ⁿ`` sign vectors up to ``n = 20``,
  Monte-Carlo (seeded, with the ``+1`` correction) above.
* :func:`holm` — Holm's step-down adjustment of a family of p-values (controls the family-wise error).
* :func:`mean_ci` — Student-t interval of the mean difference.
* :func:`paired_comparison` — all three for one pair of arms; :func:`compare_arms` for a family of
  comparisons against one reference arm, Holm-adjusted together.
* :func:`binomial_se` — the evaluation noise of one success rate measured on ``n`` episodes.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Hashable, Mapping, Sequence
from typing import Any

import numpy as np

EXACT_UP_TO = 20

__all__ = ["sign_flip_test", "holm", "mean_ci", "paired_comparison", "compare_arms", "binomial_se"]


def _differences(diffs: Sequence[float] | np.ndarray) -> np.ndarray:
    d = np.asarray(diffs, dtype=np.float64).reshape(-1)
    if not d.size:
        raise ValueError("paired statistics need at least one paired difference")
    if not np.isfinite(d).all():
        raise ValueError("paired statistics: a difference is NaN or infinite")
    return d


def sign_flip_test(diffs: Sequence[float] | np.ndarray, samples: int = 100_000, seed: int = 0) -> float:
    """Two-sided p-value of ``mean(diffs) = 0`` by flipping the signs of the differences.

    Exact (every sign vector) for up to 20 differences; otherwise ``samples`` random sign vectors,
    ``p = (1 + #{|mean*| ≥ |mean|}) / (1 + samples)``. All-zero differences give 1.
    """
    d = _differences(diffs)
    observed = abs(d.mean())
    if observed == 0.0:
        return 1.0
    tol = 1e-12 * max(1.0, float(np.abs(d).max()))
    if d.size <= EXACT_UP_TO:
        signs = np.array(list(itertools.product((1.0, -1.0), repeat=d.size)))
        means = np.abs(signs @ d) / d.size
        return float(np.mean(means >= observed - tol))
    rng = np.random.default_rng(seed)
    hits = 0
    for start in range(0, samples, 10_000):
        n = min(10_000, samples - start)
        signs = rng.choice((-1.0, 1.0), size=(n, d.size))
        hits += int(np.sum(np.abs(signs @ d) / d.size >= observed - tol))
    return (1 + hits) / (1 + samples)


def holm(pvalues: Sequence[float] | Mapping[Hashable, float]) -> Any:
    """Holm-adjusted p-values, in the input's order (a mapping gives a dict with the same keys)."""
    keys = list(pvalues) if isinstance(pvalues, Mapping) else None
    p = np.asarray([pvalues[k] for k in keys] if keys is not None else pvalues, dtype=np.float64)
    if p.size and (not np.isfinite(p).all() or p.min() < 0 or p.max() > 1):
        raise ValueError("holm: p-values must lie in [0, 1]")
    order = np.argsort(p, kind="stable")
    m = p.size
    adjusted = np.empty(m)
    running = 0.0
    for rank, i in enumerate(order):
        running = max(running, min(1.0, (m - rank) * p[i]))
        adjusted[i] = running
    if keys is not None:
        return {k: float(a) for k, a in zip(keys, adjusted)}
    return adjusted.tolist()


def mean_ci(diffs: Sequence[float] | np.ndarray, level: float = 0.95) -> tuple[float, float]:
    """Student-t confidence interval of the mean (a single difference gives an unbounded interval)."""
    from scipy.stats import t as student_t

    d = _differences(diffs)
    if not 0 < level < 1:
        raise ValueError(f"mean_ci: level must be in (0, 1), got {level}")
    if d.size < 2:
        return (-math.inf, math.inf)
    half = float(student_t.ppf(0.5 + level / 2, d.size - 1) * d.std(ddof=1) / math.sqrt(d.size))
    return (float(d.mean() - half), float(d.mean() + half))


def paired_comparison(a: Sequence[float], b: Sequence[float], level: float = 0.95) -> dict[str, Any]:
    """``a − b`` over pairs: mean, CI, sign-flip p-value, and how many pairs favour each side."""
    a_arr, b_arr = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a_arr.shape != b_arr.shape:
        raise ValueError(f"paired_comparison: {a_arr.size} and {b_arr.size} results do not pair up")
    d = _differences(a_arr - b_arr)
    low, high = mean_ci(d, level)
    return {"n": int(d.size), "mean": float(d.mean()), "ci_low": low, "ci_high": high, "level": level,
            "p": sign_flip_test(d), "wins": int(np.sum(d > 0)), "losses": int(np.sum(d < 0)),
            "ties": int(np.sum(d == 0))}


def compare_arms(results: Mapping[str, Mapping[Hashable, float]], reference: str, others: Sequence[str],
                 level: float = 0.95, alpha: float = 0.05) -> dict[str, dict[str, Any]]:
    """``reference − other`` for each other arm over the pairs both have, Holm-adjusted as one family.

    ``results[arm][pair] = value`` (a pair is e.g. ``(task, seed)``). Each entry gains ``p_holm`` and
    ``significant`` (``p_holm < alpha``); arms sharing fewer than one pair with the reference are left out.
    """
    if reference not in results:
        raise ValueError(f"compare_arms: no results for the reference arm {reference!r}")
    out: dict[str, dict[str, Any]] = {}
    for other in others:
        shared = sorted(set(results[reference]) & set(results.get(other, {})), key=repr)
        if shared:
            out[other] = paired_comparison([results[reference][k] for k in shared],
                                           [results[other][k] for k in shared], level)
    adjusted = holm({k: v["p"] for k, v in out.items()})
    for k, v in out.items():
        v["p_holm"] = adjusted[k]
        v["significant"] = bool(adjusted[k] < alpha)
    return out


def binomial_se(rate: float, n: int) -> float:
    """Standard error of a success rate measured on ``n`` independent episodes."""
    if n < 1:
        raise ValueError("binomial_se: n must be >= 1")
    return math.sqrt(max(rate * (1 - rate), 0.0) / n)
