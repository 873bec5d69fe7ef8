"""Metrics against hand-computed values, ties, constants and NaN handling."""

import itertools
import math

import numpy as np
import pytest

from evta.eval import metrics
from evta.eval.metrics import (
    brier,
    expected_calibration_error,
    kendall_tau_a,
    kendall_tau_a_per_task,
    nanmean,
    reliability_curve,
    spearman,
    temporal_consistency_residual,
    terminal_mse,
    voc,
    vroc,
    within_group_closeness_spearman,
    within_group_tau_a,
)


def test_voc_monotone_and_reversed():
    assert voc([0.1, 0.2, 0.3, 0.9]) == pytest.approx(1.0)
    assert voc([0.9, 0.3, 0.2, 0.1]) == pytest.approx(-1.0)
    assert vroc([0.9, 0.3, 0.2, 0.1]) == pytest.approx(1.0)
    assert vroc([0.1, 0.2, 0.3]) == pytest.approx(-1.0)


def test_voc_hand_computed_one_swap():
    # ranks [1, 3, 2] vs [1, 2, 3]: sum d^2 = 2, rho = 1 - 6*2 / (3*(9-1)) = 0.5
    assert voc([0.1, 0.3, 0.2]) == pytest.approx(0.5)


def test_voc_ties_use_average_ranks():
    # ranks [1.5, 1.5, 3]; centred [-.5, -.5, 1] . [-1, 0, 1] = 1.5; norms 1.5 and 2 -> 1.5 / sqrt(3)
    assert voc([0.1, 0.1, 0.2]) == pytest.approx(1.5 / math.sqrt(3.0))
    assert vroc([0.2, 0.1, 0.1]) == pytest.approx(1.5 / math.sqrt(3.0))


def test_constant_scores_zero_and_short_is_nan():
    assert voc([0.4, 0.4, 0.4]) == 0.0
    assert vroc([0.7] * 5) == 0.0
    assert math.isnan(voc([0.3]))
    assert math.isnan(voc([]))
    assert math.isnan(vroc(np.array([0.2])))


def test_nan_prediction_is_an_error():
    with pytest.raises(ValueError, match="NaN at position 1"):
        voc([0.1, float("nan"), 0.3])
    with pytest.raises(ValueError, match="NaN"):
        terminal_mse([0.1, float("nan")], [0, 1])


def test_spearman_matches_scipy_with_ties():
    scipy_stats = pytest.importorskip("scipy.stats")
    rng = np.random.default_rng(0)
    for _ in range(20):
        x = rng.integers(0, 4, size=12).astype(float)
        y = rng.normal(size=12)
        expected = scipy_stats.spearmanr(x, y).statistic
        if np.isnan(expected):  # constant x: scipy says NaN, the protocol says 0
            assert spearman(x, y) == 0.0
        else:
            assert spearman(x, y) == pytest.approx(expected)


def test_rank_fallback_without_scipy(monkeypatch):
    monkeypatch.setattr(metrics, "_rankdata", None)
    assert voc([0.1, 0.1, 0.2]) == pytest.approx(1.5 / math.sqrt(3.0))
    np.testing.assert_allclose(metrics._average_ranks(np.array([3.0, 1.0, 3.0, 2.0])), [3.5, 1, 3.5, 2])


def test_terminal_mse_and_brier():
    assert terminal_mse([0.9, 0.2], [1.0, 0.0]) == pytest.approx((0.01 + 0.04) / 2)
    assert brier([0.5, 0.5, 1.0], [1, 0, 1]) == pytest.approx((0.25 + 0.25 + 0) / 3)
    assert math.isnan(terminal_mse([], []))
    with pytest.raises(ValueError, match="2 predictions but 1 targets"):
        terminal_mse([0.1, 0.2], [1.0])


def test_terminal_mse_parts_split_by_outcome_and_side():
    # successes 0.9 (high, err .01) and 0.3 (low, err .49); failures 0.2 (low, .04), 0.5 (high: ties go
    # high, .25) and 0.7 (high, .49)
    preds, outcomes = [0.9, 0.3, 0.2, 0.5, 0.7], [True, True, False, False, False]
    parts = metrics.terminal_mse_parts(preds, outcomes)
    assert parts["mse_success_high"] == pytest.approx(0.01 / 5)
    assert parts["mse_success_low"] == pytest.approx(0.49 / 5)
    assert parts["mse_failure_low"] == pytest.approx(0.04 / 5)
    assert parts["mse_failure_high"] == pytest.approx((0.25 + 0.49) / 5)
    assert (parts["n_success_high"], parts["n_success_low"], parts["n_failure_low"], parts["n_failure_high"]) \
        == (1, 1, 1, 2)
    total = sum(parts[k] for k, *_ in metrics.MSE_PARTS)
    assert total == pytest.approx(terminal_mse(preds, [float(o) for o in outcomes]))
    assert metrics.terminal_mse_parts([0.6], [True], threshold=0.7)["n_success_low"] == 1
    assert math.isnan(metrics.terminal_mse_parts([], [])["mse_failure_high"])
    with pytest.raises(ValueError, match="2 predictions but 1 outcomes"):
        metrics.terminal_mse_parts([0.1, 0.2], [True])


def _tau_a_brute(success_preds, failure_preds):
    c = d = 0
    for ps, pf in itertools.product(success_preds, failure_preds):
        c += ps > pf
        d += ps < pf
    return (c - d) / (len(success_preds) * len(failure_preds))


def test_kendall_tau_a_hand_computed_with_ties():
    # task A: successes [0.9, 0.5], failures [0.5, 0.1, 0.7]
    #   0.9 beats all three (3 concordant); 0.5 ties 0.5, beats 0.1, loses to 0.7 (1 c, 1 d)
    #   -> (4 - 1) / 6 = 0.5 (the tie stays in the denominator)
    # task B: one success 0.2 below one failure 0.8 -> -1
    # task C: successes only -> not counted
    tasks = ["A", "A", "A", "A", "A", "B", "B", "C"]
    successes = [True, True, False, False, False, True, False, True]
    preds = [0.9, 0.5, 0.5, 0.1, 0.7, 0.2, 0.8, 0.3]
    per_task = kendall_tau_a_per_task(tasks, successes, preds)
    assert per_task["A"] == pytest.approx(0.5)
    assert per_task["B"] == pytest.approx(-1.0)
    assert math.isnan(per_task["C"])
    assert kendall_tau_a(tasks, successes, preds) == pytest.approx((0.5 - 1.0) / 2)


def test_kendall_tau_a_matches_brute_force():
    rng = np.random.default_rng(1)
    preds = np.round(rng.uniform(size=40), 1)  # rounding makes plenty of ties
    successes = rng.uniform(size=40) < 0.4
    tasks = ["t"] * 40
    expected = _tau_a_brute(preds[successes], preds[~successes])
    assert kendall_tau_a(tasks, successes, preds) == pytest.approx(expected)


def test_kendall_tau_a_none_with_both_outcomes_is_nan():
    assert math.isnan(kendall_tau_a(["a", "b"], [True, False], [0.9, 0.1]))
    assert math.isnan(kendall_tau_a([], [], []))
    with pytest.raises(ValueError, match="same length"):
        kendall_tau_a(["a"], [True, False], [0.1, 0.2])


def test_expected_calibration_error_hand_computed():
    # bin 0: p .05 vs 0 -> .05 (w .25); bin 1: p .15 vs 1 -> .85 (w .25); bin 9: p .95 vs .5 -> .45 (w .5)
    ece = expected_calibration_error([0.05, 0.15, 0.95, 0.95], [0, 1, 1, 0], bins=10)
    assert ece == pytest.approx(0.25 * 0.05 + 0.25 * 0.85 + 0.5 * 0.45)
    assert expected_calibration_error([0.3, 0.3], [0, 1], bins=1) == pytest.approx(0.2)
    # 0.05 and 0.2 share the bin [0, 0.25): |0.125 - 0.5|; apart they would give 0.575
    assert expected_calibration_error([0.05, 0.2], [1, 0], bins=4) == pytest.approx(0.375)
    assert math.isnan(expected_calibration_error([], []))


def test_reliability_curve_bins_and_edges():
    curve = reliability_curve([0.0, 0.25, 0.5, 1.0, 1.0], [0, 0, 1, 1, 0], bins=4)
    assert curve["edges"] == [0.0, 0.25, 0.5, 0.75, 1.0]
    assert curve["count"] == [1, 1, 1, 2]  # 0.25 opens bin 1; 1.0 closes the last bin
    assert curve["mean_pred"] == [0.0, 0.25, 0.5, 1.0]
    assert curve["frac_pos"] == [0.0, 0.0, 1.0, 0.5]
    assert reliability_curve([0.05, 0.24, 0.26, 0.74], [0, 0, 1, 1], bins=4)["count"] == [2, 1, 1, 0]
    empty = reliability_curve([0.1], [1], bins=2)
    assert empty["mean_pred"][1] is None and empty["frac_pos"][1] is None
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        reliability_curve([1.2], [1])


def test_temporal_consistency_residual_pooled():
    # seq 1 step 2: (.3 - 0) + (.6 - .1); seq 2: (.9 - 1.0); seq 3 too short
    value = temporal_consistency_residual([[0.0, 0.1, 0.3, 0.6], np.array([1.0, 0.8, 0.9]), [0.5, 0.5]], step=2)
    assert value == pytest.approx((0.3 + 0.5 - 0.1) / 3)
    assert temporal_consistency_residual([[0.2, 0.2, 0.2]], step=1) == 0.0
    assert math.isnan(temporal_consistency_residual([[0.2]], step=1))
    with pytest.raises(ValueError, match="step"):
        temporal_consistency_residual([[0.1, 0.2]], step=0)


def test_nanmean_skips_nan_and_none():
    assert nanmean([1.0, float("nan"), None, 3.0]) == 2.0
    assert math.isnan(nanmean([float("nan")]))
    assert math.isnan(nanmean([]))


# ---------------------------------------------------------------------- within-group metrics
def test_within_group_tau_a_hand_computed():
    # group A: successes [-1, -3], failures [-2, -5]: -1 beats both, -3 loses to -2 and beats -5 -> (3 - 1) / 4
    # group B: successes only -> skipped; group C: one tie -> 0 (the tie stays in the denominator)
    groups = ["A", "A", "A", "A", "B", "B", "C", "C"]
    returns = [-1.0, -3.0, -2.0, -5.0, -4.0, -9.0, 0.0, 0.0]
    successes = [True, True, False, False, True, True, True, False]
    score = within_group_tau_a(groups, returns, successes)
    assert score == (pytest.approx(0.25), 2)
    assert score.value == pytest.approx((0.5 + 0.0) / 2) and score.groups == 2


def test_within_group_tau_a_properties():
    rng = np.random.default_rng(0)
    groups = np.repeat(np.arange(12), 8)
    successes = rng.uniform(size=96) < 0.4
    successes[:8] = True  # group 0: one outcome only, never counted
    returns = rng.normal(size=96) + 1.5 * successes
    score = within_group_tau_a(groups, returns, successes)
    mixed = [g for g in range(12) if 0 < successes[groups == g].sum() < 8]
    assert score.groups == len(mixed) and 0 not in mixed
    # the brute-force pair count per group, averaged
    expected = np.mean([_tau_a_brute(returns[(groups == g) & successes], returns[(groups == g) & ~successes])
                        for g in mixed])
    assert score.value == pytest.approx(expected)
    # within-group: an offset per group (one layout easier than another) changes nothing, unlike pooled τ_a
    offsets = rng.normal(scale=50.0, size=12)[groups]
    assert within_group_tau_a(groups, returns + offsets, successes).value == pytest.approx(score.value)
    # invariant to any increasing transform of the returns; reversing them flips the sign
    assert within_group_tau_a(groups, np.exp(returns) * 40, successes).value == pytest.approx(score.value)
    assert within_group_tau_a(groups, -returns, successes).value == pytest.approx(-score.value)
    # a reward that separates outcomes inside every group scores 1
    assert within_group_tau_a(groups, successes.astype(float) + offsets, successes) == (1.0, len(mixed))


def test_within_group_tau_a_nothing_to_rank():
    score = within_group_tau_a([0, 0, 1], [1.0, 2.0, 3.0], [True, True, False])
    assert math.isnan(score.value) and score.groups == 0
    assert within_group_tau_a([], [], []).groups == 0
    with pytest.raises(ValueError, match="group ids"):
        within_group_tau_a([0, 0], [1.0], [True, False])
    with pytest.raises(ValueError, match="NaN"):
        within_group_tau_a([0, 0], [1.0, float("nan")], [True, False])


def test_within_group_closeness_spearman_hand_computed():
    # closeness: larger = closer (a negated distance). Group A: failures' returns [-3, -2, -1] against
    # closeness [-0.3, -0.2, -0.1] -> 1; its success (any return) is ignored. Group B: one swap among three
    # -> 0.5. Group C: one failure -> skipped. Group D: all failures at the same closeness -> skipped.
    # Group E: the reward gives every failure the same return -> 0 (counted: it cannot tell them apart).
    groups = ["A"] * 4 + ["B"] * 3 + ["C"] * 2 + ["D"] * 2 + ["E"] * 2
    returns = [-3, -2, -1, 99, -1, -3, -2, -1, 5, -1, -2, -4, -4]
    successes = [False] * 3 + [True] + [False] * 3 + [False, True] + [False] * 4
    closeness = [-0.3, -0.2, -0.1, 0.0, -0.1, -0.2, -0.3, -0.5, 0.0, -0.2, -0.2, -0.1, -0.7]
    score = within_group_closeness_spearman(groups, returns, successes, closeness)
    # group B: returns [-1, -3, -2] ranks [3, 1, 2]; closeness [-.1, -.2, -.3] ranks [3, 2, 1] -> 0.5
    assert score.groups == 3
    assert score.value == pytest.approx((1.0 + 0.5 + 0.0) / 3)
    # a least spread: group E's failures are 0.6 apart, A's and B's 0.2: at 0.3 only E counts
    wide = within_group_closeness_spearman(groups, returns, successes, closeness, min_spread=0.3)
    assert wide.groups == 1 and wide.value == 0.0
    assert within_group_closeness_spearman(groups, returns, successes, closeness, min_spread=0.15) == score


def test_within_group_closeness_spearman_properties():
    scipy_stats = pytest.importorskip("scipy.stats")
    rng = np.random.default_rng(3)
    groups = np.repeat(np.arange(10), 6)
    successes = rng.uniform(size=60) < 0.3
    closeness = -rng.uniform(0.0, 0.3, size=60)  # −obj_to_target
    returns = 10 * closeness + rng.normal(scale=0.5, size=60)
    score = within_group_closeness_spearman(groups, returns, successes, closeness)
    counted = [g for g in range(10) if (~successes[groups == g]).sum() >= 2]
    expected = np.mean([scipy_stats.spearmanr(returns[(groups == g) & ~successes],
                                              closeness[(groups == g) & ~successes]).statistic for g in counted])
    assert score.groups == len(counted) and score.value == pytest.approx(expected)
    assert score.value > 0.5
    # the successes' returns and closeness do not enter; per-group offsets and increasing transforms neither
    other = np.where(successes, rng.normal(size=60) * 100, returns)
    assert within_group_closeness_spearman(groups, other, successes, closeness).value == pytest.approx(score.value)
    shifted = returns + rng.normal(scale=30.0, size=10)[groups]
    assert within_group_closeness_spearman(groups, shifted, successes, closeness).value == pytest.approx(score.value)
    assert within_group_closeness_spearman(groups, -returns, successes, closeness).value == pytest.approx(-score.value)
    # no group with two failures: nothing counted
    none = within_group_closeness_spearman([0, 0, 1, 1], [1.0, 2.0, 3.0, 4.0], [True, False, True, True],
                                           [0.1, 0.2, 0.3, 0.4])
    assert math.isnan(none.value) and none.groups == 0
    with pytest.raises(ValueError, match="group ids"):
        within_group_closeness_spearman([0, 0], [1.0, 2.0], [False, False], [0.1])
