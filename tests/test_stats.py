"""Paired statistics of the RL tables: sign-flip test, Holm, intervals."""

import numpy as np
import pytest
from scipy.stats import ttest_1samp

from evta.eval.stats import binomial_se, compare_arms, holm, mean_ci, paired_comparison, sign_flip_test


def test_sign_flip_exact_values():
    # 4 positive differences: only the all-plus and all-minus sign vectors reach |mean| = 1 -> 2/16
    assert sign_flip_test([1, 1, 1, 1]) == pytest.approx(2 / 16)
    assert sign_flip_test([0, 0, 0]) == 1.0
    # one of the four differences against the others: |mean| >= 0.5 for 8 of the 16 sign vectors
    assert sign_flip_test([1, 1, 1, -1]) == pytest.approx(sum(
        abs(a + b + c - d) / 4 >= 0.5 - 1e-12 for a in (1, -1) for b in (1, -1) for c in (1, -1) for d in (1, -1)) / 16)


def test_sign_flip_monte_carlo_branch_and_null_rate():
    p = sign_flip_test(np.ones(25), samples=20_000)
    assert p == pytest.approx(1 / 20_001, rel=0.01)  # the exact value is 2 / 2**25; the +1 rule bounds it
    rng = np.random.default_rng(0)
    ps = np.array([sign_flip_test(rng.normal(size=10)) for _ in range(300)])
    assert 0.02 < np.mean(ps < 0.05) < 0.09  # a valid test rejects about 5 % under the null
    assert sign_flip_test(rng.normal(1.0, 1.0, size=12)) < 0.01  # and detects a real shift


def test_holm_matches_the_step_down_rule():
    assert holm([0.01, 0.04, 0.03]) == pytest.approx([0.03, 0.06, 0.06])
    assert holm({"a": 0.5, "b": 0.001}) == {"a": 0.5, "b": 0.002}
    assert holm([0.9, 0.8]) == pytest.approx([1.0, 1.0])  # 2 x 0.8 capped at 1, monotone
    assert holm([0.04, 0.3]) == pytest.approx([0.08, 0.3])
    with pytest.raises(ValueError, match="p-values"):
        holm([1.5])


def test_mean_ci_is_the_student_t_interval():
    d = np.array([0.1, 0.3, -0.05, 0.2, 0.15, 0.0])
    low, high = mean_ci(d)
    ref = ttest_1samp(d, 0.0).confidence_interval(0.95)
    assert (low, high) == pytest.approx((ref.low, ref.high))
    assert mean_ci([0.2]) == (-np.inf, np.inf)


def test_paired_comparison_and_family():
    a = {("push", s): 0.5 + 0.1 * s for s in range(6)}
    b = {("push", s): 0.3 + 0.1 * s for s in range(6)}
    c = {("push", s): 0.5 + 0.1 * s + (0.01 if s % 2 else -0.01) for s in range(6)}
    out = compare_arms({"evta": a, "sparse": b, "recap": c, "empty": {}}, "evta", ["sparse", "recap", "empty"])
    assert set(out) == {"sparse", "recap"}
    assert out["sparse"]["mean"] == pytest.approx(0.2) and out["sparse"]["wins"] == 6
    assert out["sparse"]["p"] == pytest.approx(2 / 64)
    assert out["sparse"]["p_holm"] == pytest.approx(min(1.0, 2 * 2 / 64))
    assert out["recap"]["mean"] == pytest.approx(0.0, abs=1e-12) and not out["recap"]["significant"]
    with pytest.raises(ValueError, match="pair up"):
        paired_comparison([1, 2], [1])
    with pytest.raises(ValueError, match="NaN"):
        paired_comparison([np.nan], [1])


def test_binomial_se():
    assert binomial_se(0.5, 100) == pytest.approx(0.05)
    with pytest.raises(ValueError):
        binomial_se(0.5, 0)
