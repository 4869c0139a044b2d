"""
The interval methods of ``sb3_maml.results`` checked by simulation at the seed counts the studies use:
Student's t interval over seeds holds its level (within a point or two), the percentile bootstrap over
5 seeds does not; and the tests that the payoff map's cells need (the exact sign-flip test, Holm and
Benjamini-Hochberg, the minimum detectable effect), against values computed by hand.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from sb3_maml.results import (
    adjusted_p_values,
    format_ci,
    mean_interval,
    minimum_detectable_effect,
    paired_difference,
    sign_flip_p_value,
    summarize,
    t_interval,
)

N_TASKS = 10
# 95%, and the level of a Bonferroni interval for the best of three arms (1 - 0.05 / 3).
LEVELS = (0.95, 1 - 0.05 / 3)


def _coverage(method: str, n_seeds: int, confidence: float, n_sims: int, seed: int = 0) -> float:
    """
    How often the interval of the mean covers the true mean, on seed x task matrices with a seed effect
    (the tasks of one seed share its θ, so the rows are correlated) and normal noise; true mean 0.
    """
    rng = np.random.default_rng(seed)
    hits = 0
    for sim in range(n_sims):
        matrix = rng.normal(0, 2.0, (n_seeds, 1)) + rng.normal(0, 1.0, (n_seeds, N_TASKS))
        _, low, high = mean_interval(matrix, confidence, method=method, n_resamples=1_000, seed=sim)
        hits += low <= 0.0 <= high
    return hits / n_sims


@pytest.mark.parametrize("confidence", LEVELS, ids=["95%", "98.3%"])
@pytest.mark.parametrize("n_seeds", [5, 10, 20])
def test_the_t_interval_holds_its_level_at_the_seed_counts_used(n_seeds: int, confidence: float) -> None:
    coverage = _coverage("t", n_seeds, confidence, n_sims=4_000)
    # 4,000 draws: the binomial standard error is 0.34 points at 95%, 0.2 at 98.3%.
    assert abs(coverage - confidence) < 0.015, coverage


@pytest.mark.parametrize("confidence", LEVELS, ids=["95%", "98.3%"])
def test_the_percentile_bootstrap_over_5_seeds_covers_far_less_than_it_says(confidence: float) -> None:
    """The method the study tables used: at 5 seeds it misses its level by 7 to 10 points."""
    coverage = _coverage("percentile", 5, confidence, n_sims=1_000)
    assert coverage < confidence - 0.05, coverage


def test_t_interval_by_hand() -> None:
    values = [7.1, 2.3, 2.5, 1.7, 1.5]  # the per-seed leads of one cell of the payoff map
    mean, sd = float(np.mean(values)), float(np.std(values, ddof=1))
    half = stats.t.ppf(1 - (0.05 / 3) / 2, 4) * sd / math.sqrt(5)
    assert t_interval(values, 1 - 0.05 / 3) == pytest.approx((mean - half, mean + half))
    low, high = t_interval(values, 1 - 0.05 / 3)
    assert round(low, 1) == -1.1 and round(high, 1) == 7.1
    with pytest.raises(ValueError, match="at least 2 observations"):
        t_interval([1.0])
    # A seed x task matrix: the interval over the seeds' means.
    matrix = np.array([[1.0, 3.0], [2.0, 6.0], [0.0, 2.0]])
    assert mean_interval(matrix, method="t") == pytest.approx((float(matrix.mean()), *t_interval([2.0, 4.0, 1.0])))


def test_the_sign_flip_test_is_exact() -> None:
    # All five leads positive: only the all-plus and all-minus patterns are as extreme, 2 of 32.
    assert sign_flip_p_value([7.1, 2.3, 2.5, 1.7, 1.5]) == pytest.approx(2 / 32)
    # By enumeration for a mixed sample: |mean| >= 0.6 for the patterns counted by hand.
    differences = np.array([1.0, -0.5, 2.0, 0.5])
    patterns = np.array([[1 if (i >> b) & 1 else -1 for b in range(4)] for i in range(16)])
    expected = np.mean(np.abs(patterns @ differences) / 4 >= abs(differences.mean()) - 1e-12)
    assert sign_flip_p_value(differences) == pytest.approx(expected)
    assert sign_flip_p_value([0.0, 0.0, 0.0]) == 1.0


def test_holm_and_benjamini_hochberg_by_hand() -> None:
    p = [0.01, 0.04, 0.03, 0.005]
    # Holm: sorted 0.005, 0.01, 0.03, 0.04 times 4, 3, 2, 1 = 0.02, 0.03, 0.06, 0.04 -> running max.
    np.testing.assert_allclose(adjusted_p_values(p, "holm"), [0.03, 0.06, 0.06, 0.02])
    # BH: 0.005*4/1, 0.01*4/2, 0.03*4/3, 0.04*4/4 = 0.02, 0.02, 0.04, 0.04 -> running min from the top.
    np.testing.assert_allclose(adjusted_p_values(p, "bh"), [0.02, 0.04, 0.04, 0.02])
    with pytest.raises(ValueError, match="method must be 'holm' or 'bh'"):
        adjusted_p_values(p, "bonferroni")


@pytest.mark.parametrize("n", [2, 5])
def test_the_minimum_detectable_effect_has_its_power(n: int) -> None:
    # n = 2 at a Bonferroni level: the noncentral t's lower tail underflows where the effect is large.
    sd, alpha = 10.0, 0.05 / 2
    effect = minimum_detectable_effect(sd, n, alpha=alpha, power=0.8)
    rng = np.random.default_rng(1)
    samples = rng.normal(effect, sd, (20_000, n))
    t = samples.mean(axis=1) / (samples.std(axis=1, ddof=1) / math.sqrt(n))
    power = np.mean(np.abs(t) > stats.t.ppf(1 - alpha / 2, n - 1))
    assert abs(power - 0.8) < 0.015, power
    assert minimum_detectable_effect(sd, 20, alpha=alpha) < effect  # more seeds detect less


def _frame(n_seeds: int) -> pd.DataFrame:
    rng = np.random.default_rng(3)
    rows = []
    for seed in range(n_seeds):
        lift = rng.normal()
        for task in range(4):
            rows.append(dict(method="a", seed=seed, task=task, value=lift + rng.normal() + 1.0))
            rows.append(dict(method="b", seed=seed, task=task, value=lift + rng.normal()))
    return pd.DataFrame(rows)


def test_summarize_and_paired_difference_take_the_t_method() -> None:
    frame = _frame(5)
    row = summarize(frame, "method", "value", method="t").iloc[0]
    matrix = frame[frame["method"] == "a"].pivot(index="seed", columns="task", values="value").to_numpy()
    assert (row["ci_low"], row["ci_high"]) == pytest.approx(t_interval(matrix.mean(axis=1)))
    assert math.isnan(row["iqm_low"]) and format_ci(row, statistic="iqm") == f"{row['iqm']:.1f}"
    paired = paired_difference(frame, "b", value="value", method="t").iloc[0]
    other = frame[frame["method"] == "b"].pivot(index="seed", columns="task", values="value").to_numpy()
    differences = (matrix - other).mean(axis=1)
    assert (paired["ci_low"], paired["ci_high"]) == pytest.approx(t_interval(differences))
    assert paired["sign_flip_p"] == pytest.approx(sign_flip_p_value(differences))
    assert paired["p_value"] == pytest.approx(stats.ttest_1samp(differences, 0.0).pvalue)
    with pytest.raises(ValueError, match="method must be one of"):
        summarize(frame, "method", "value", method="bca")
