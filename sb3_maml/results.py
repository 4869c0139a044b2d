"""
Long-form results: interval estimates with the seed as the unit, tests over many cells, and line figures.

Rows are observations (one per method, seed, task, episode, ...). Every learned arm of a study
trains one set of weights θ per seed and evaluates it on every task, so the tasks of one seed are
not independent observations: a good or bad θ lifts or lowers all of them together. The seed is
therefore the unit (``unit``) and the tasks are held fixed (``strata``): a seed's value is its mean
over the tasks, and the interval of a mean is Student's t interval of the seeds' values
(``method="t"``, the default). It holds its level at any number of seeds from 2 for normal data,
where a percentile bootstrap over seeds does not: at 5 seeds a bootstrap "95%" interval covers the
mean about 85% of the time (``tests/test_interval_coverage.py`` checks both by simulation). Paired
differences (arm A minus arm B on the same seed and task) take the t interval of the seeds' mean
differences, with the paired t-test's p-value and the exact sign-flip test's; ``adjusted_p_values``
corrects p-values over many cells (Holm, Benjamini-Hochberg), and ``minimum_detectable_effect``
says how large a lead a number of seeds can see.

Beside the mean, ``rliable``'s statistics (Agarwal et al., 2021, "Deep Reinforcement Learning at the
Edge of the Statistical Precipice"): the interquartile mean (``rliable.metrics.aggregate_iqm``) and
the probability of improvement (``rliable.metrics.probability_of_improvement``), given as points
under ``method="t"``: no interval of theirs holds its level at a few seeds. ``method="percentile"``
gives the percentile bootstrap instead, for all three statistics: a resample draws whole seeds with
replacement and keeps every task of each drawn seed (``arch.bootstrap.IIDBootstrap``'s indices, the
class that ``rliable.library.StratifiedBootstrap`` extends; ``StratifiedBootstrap`` itself draws a
run for every (run, task) cell independently, so the tasks of one resampled "run" come from
different seeds, which narrows the interval on a seed × task matrix whose rows are correlated).
The tests check that the vectorised statistics equal ``rliable``'s.
"""

from __future__ import annotations

import math
import textwrap
from collections.abc import Callable, Mapping, Sequence
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from arch.bootstrap import IIDBootstrap
from rliable import metrics as rly_metrics
from scipy import stats

_IQM_CUT = 0.25  # rliable's aggregate_iqm: the 25% trimmed mean of every score


# ---------------------------------------------------------------------------- checks
def _check_confidence(confidence: float) -> None:
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")


def _check_resamples(n_resamples: int) -> None:
    if not isinstance(n_resamples, (int, np.integer)) or n_resamples < 1:
        raise ValueError(f"n_resamples must be a positive integer, got {n_resamples!r}")


INTERVAL_METHODS = ("percentile", "t")


def _check_method(method: str) -> None:
    if method not in INTERVAL_METHODS:
        raise ValueError(f"method must be one of {INTERVAL_METHODS}, got {method!r}")


def _columns(by: Sequence[str] | str, name: str = "by") -> list[str]:
    if isinstance(by, str):
        return [by]
    columns = list(by)
    if not all(isinstance(column, str) for column in columns):
        raise ValueError(f"{name} must be column names, got {columns!r}")
    return columns


def _check_columns(frame: pd.DataFrame, names: Sequence[str | None]) -> None:
    if not isinstance(frame, pd.DataFrame):
        raise ValueError(f"frame must be a pandas DataFrame, got {type(frame).__name__}")
    missing = [name for name in names if name is not None and name not in frame.columns]
    if missing:
        raise ValueError(f"frame lacks the columns {missing}; it has {list(frame.columns)}")


# ---------------------------------------------------------------------------- resampling
@lru_cache(maxsize=64)
def _indices(n_units: int, n_resamples: int, seed: int) -> np.ndarray:
    """``(n_resamples, n_units)`` unit indices drawn with replacement by ``arch``'s ``IIDBootstrap``."""
    bootstrap = IIDBootstrap(np.arange(n_units), seed=np.random.default_rng(seed))
    indices = np.empty((n_resamples, n_units), dtype=np.intp)
    for draw, _ in enumerate(bootstrap.bootstrap(n_resamples)):
        indices[draw] = np.asarray(bootstrap.index)
    indices.setflags(write=False)
    return indices


def _percentiles(values: np.ndarray, confidence: float) -> tuple[float, float]:
    tail = (1 - confidence) / 2 * 100
    low, high = np.percentile(values, [tail, 100 - tail])
    return float(low), float(high)


def _resampled_means(matrix: np.ndarray, indices: np.ndarray) -> np.ndarray:
    return matrix[indices].mean(axis=(1, 2))


def _resampled_iqms(matrix: np.ndarray, indices: np.ndarray) -> np.ndarray:
    return np.asarray(stats.trim_mean(matrix[indices].reshape(len(indices), -1), _IQM_CUT, axis=1))


def _resampled_improvement(x: np.ndarray, y: np.ndarray, indices: np.ndarray) -> np.ndarray:
    """``rliable``'s probability of improvement (Mann-Whitney U / (n_x n_y), ties count 1/2, mean over tasks)."""
    xs, ys = x[indices][:, :, None, :], y[indices][:, None, :, :]
    return ((xs > ys) + 0.5 * (xs == ys)).mean(axis=(1, 2, 3))


def t_interval(values: Sequence[float] | np.ndarray, confidence: float = 0.95) -> tuple[float, float]:
    """
    Student's t interval of the mean of **independent** values (one per seed): the mean plus and minus
    ``t(n - 1)`` quantile times the standard error. It holds its level at any number of values from 2 on
    for normal data, where the percentile bootstrap does not: with 5 values a percentile bootstrap
    "95%" interval covers the mean about 85% of the time (``tests/test_interval_coverage.py``).

    :param values: the observations, at least two (one value has no interval)
    :param confidence: coverage of the interval, in (0, 1)
    :return: ``(low, high)``
    """
    data = np.asarray(values, dtype=np.float64).reshape(-1)
    _check_confidence(confidence)
    if data.size < 2:
        raise ValueError(f"values must hold at least 2 observations for an interval, got {data.size}")
    mean = float(data.mean())
    half = float(stats.t.ppf(1 - (1 - confidence) / 2, data.size - 1) * data.std(ddof=1) / math.sqrt(data.size))
    return mean - half, mean + half


def mean_interval(
    matrix: np.ndarray, confidence: float = 0.95, method: str = "t", n_resamples: int = 10_000, seed: int = 0
) -> tuple[float, float, float]:
    """
    The mean of a ``(units, strata)`` matrix (seeds by tasks) and its interval with whole units as the
    unit: ``"t"``, Student's t interval of the units' means over the strata (each unit is one
    independent draw: the tasks of one seed share its θ); ``"percentile"``, the percentile bootstrap
    that resamples whole units.

    :param matrix: the ``(units, strata)`` values, a complete design
    :param confidence: coverage of the interval, in (0, 1)
    :param method: ``"t"`` (the default) or ``"percentile"``
    :param n_resamples: bootstrap resamples (``"percentile"`` only)
    :param seed: seed of the resampling generator (``"percentile"`` only)
    :return: ``(mean, low, high)``; with one unit the interval has zero width
    """
    matrix = np.asarray(matrix, dtype=np.float64)
    if matrix.ndim != 2 or matrix.size == 0:
        raise ValueError(f"matrix must be a non-empty (units, strata) matrix, got shape {matrix.shape}")
    _check_method(method)
    mean = float(matrix.mean())
    if matrix.shape[0] == 1:
        return mean, mean, mean
    if method == "t":
        low, high = t_interval(matrix.mean(axis=1), confidence)
        return mean, low, high
    low, high = _percentiles(_resampled_means(matrix, _indices(matrix.shape[0], n_resamples, seed)), confidence)
    return mean, low, high


def paired_t_p_value(differences: Sequence[float] | np.ndarray) -> float:
    """
    Two-sided p-value of the paired t-test that the differences (one per seed) have mean zero: the test
    whose confidence interval is ``t_interval``. 1 where every difference is the same (no spread to test).

    :param differences: the paired differences, at least two
    :return: the p-value, in [0, 1]
    """
    data = np.asarray(differences, dtype=np.float64).reshape(-1)
    if data.size < 2:
        return math.nan
    spread = float(data.std(ddof=1))
    if spread == 0.0:
        return 1.0 if float(data.mean()) == 0.0 else 0.0
    t = float(data.mean()) / (spread / math.sqrt(data.size))
    return float(2 * stats.t.sf(abs(t), data.size - 1))


def sign_flip_p_value(differences: Sequence[float] | np.ndarray) -> float:
    """
    Two-sided p-value of the exact sign-flip (paired permutation) test that paired differences (one per
    seed) have mean zero: the share of the 2^n sign patterns whose mean is at least as far from zero as
    the observed one. With n pairs the smallest p-value is 2 / 2^n (0.0625 for 5 seeds), so a Bonferroni
    level below that needs more seeds. Up to 20 pairs exactly; beyond, from 2^20 random patterns.

    :param differences: the paired differences, at least one
    :return: the p-value, in (0, 1]
    """
    data = np.asarray(differences, dtype=np.float64).reshape(-1)
    if data.size == 0:
        raise ValueError("differences must hold at least one value, got none")
    n = data.size
    if n <= 16:
        patterns = ((np.arange(2**n)[:, None] >> np.arange(n)) & 1) * 2 - 1
    else:
        patterns = np.random.default_rng(0).choice([-1, 1], size=(200_000, n))
    observed = abs(float(data.mean()))
    means = np.abs(patterns @ data) / n
    return float(np.mean(means >= observed - 1e-12 * max(1.0, observed)))


def adjusted_p_values(p_values: Sequence[float] | np.ndarray, method: str = "holm") -> np.ndarray:
    """
    p-values adjusted for testing many cells at once: ``"holm"`` (Holm's step-down, which controls the
    family-wise error rate, the chance of any false claim) or ``"bh"`` (Benjamini-Hochberg, which controls
    the expected share of false claims among the claims). A cell is a claim at level α where its adjusted
    p-value is at most α.

    :param p_values: one p-value per cell
    :param method: ``"holm"`` or ``"bh"``
    :return: the adjusted p-values, in the order given
    """
    p = np.asarray(p_values, dtype=np.float64).reshape(-1)
    if np.any((p < 0) | (p > 1)) or not np.all(np.isfinite(p)):
        raise ValueError(f"p_values must lie in [0, 1], got {p.tolist()}")
    if method not in ("holm", "bh"):
        raise ValueError(f"method must be 'holm' or 'bh', got {method!r}")
    m = p.size
    order = np.argsort(p, kind="stable")
    ranked = p[order]
    if method == "holm":
        adjusted = np.maximum.accumulate(np.minimum((m - np.arange(m)) * ranked, 1.0))
    else:
        adjusted = np.minimum.accumulate(m / np.arange(m, 0, -1) * ranked[::-1])[::-1]
        adjusted = np.minimum(adjusted, 1.0)
    out = np.empty(m)
    out[order] = adjusted
    return out


def minimum_detectable_effect(sd: float, n: int, alpha: float = 0.05, power: float = 0.8) -> float:
    """
    The smallest mean paired difference that a two-sided paired t-test at level ``alpha`` detects with
    probability ``power``, for ``n`` pairs whose differences have standard deviation ``sd`` (the
    noncentral t distribution, exactly).

    :param sd: the standard deviation of the paired differences (one per seed)
    :param n: the number of pairs, at least 2
    :param alpha: the test's level (a Bonferroni level for several comparisons)
    :param power: the chance of detecting the effect, in (0, 1)
    :return: the effect, in the units of the differences
    """
    from scipy.optimize import brentq

    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 2:
        raise ValueError(f"n must be an integer >= 2, got {n!r}")
    if not (0 < alpha < 1 and 0 < power < 1) or not sd >= 0:
        raise ValueError(f"alpha and power must be in (0, 1) and sd >= 0, got alpha={alpha}, power={power}, sd={sd}")
    critical = stats.t.ppf(1 - alpha / 2, n - 1)

    def shortfall(effect: float) -> float:
        noncentrality = effect * math.sqrt(n)
        upper = float(stats.nct.sf(critical, n - 1, noncentrality))
        # The chance of rejecting on the wrong side; scipy's noncentral t returns NaN where it underflows.
        lower = float(stats.nct.cdf(-critical, n - 1, noncentrality))
        return upper + (lower if math.isfinite(lower) else 0.0) - power

    high = 1.0
    while shortfall(high) < 0:  # the standardised effect lies below the first high enough bound
        high *= 2
    return float(brentq(shortfall, 0.0, high)) * sd


def _matrix(group: pd.DataFrame, value: str, unit: str | None, strata: str | None, label: str) -> np.ndarray:
    """The ``(units, strata)`` matrix of ``value``; a complete design with one row per cell."""
    values = group[value].to_numpy(dtype=np.float64)
    if not np.all(np.isfinite(values)):
        raise ValueError(f"column {value!r} holds NaN or infinite values in {label}")
    rows = group[unit].to_numpy() if unit is not None else np.arange(len(group))
    cols = group[strata].to_numpy() if strata is not None else np.zeros(len(group), dtype=int)
    cells = pd.DataFrame({"unit": rows, "stratum": cols, "value": values})
    if cells.duplicated(["unit", "stratum"]).any():
        raise ValueError(
            f"{label} has more than one row per ({unit}, {strata}) cell; put the column that tells them "
            "apart into by, or aggregate first"
        )
    table = cells.pivot(index="unit", columns="stratum", values="value")
    if table.isna().any().any():
        missing = int(table.isna().sum().sum())
        raise ValueError(
            f"{label} lacks {missing} of the {table.size} ({unit}, {strata}) cells; every {unit} must have a "
            f"value for every {strata} (a complete design) so that whole {unit}s can be resampled"
        )
    return table.to_numpy()


def _row_interval(
    group: pd.DataFrame,
    value: str,
    strata: str | None,
    confidence: float,
    n_resamples: int,
    seed: int,
    label: str,
    method: str = "t",
) -> dict[str, Any]:
    """
    ``_interval_row`` where every row is its own unit: with ``method="t"`` the t interval of the rows'
    mean; with ``"percentile"`` a resample draws, within each stratum, as
    many rows as it has, with replacement (``rliable``'s ``StratifiedBootstrap``), so the number of
    rows of every stratum is held fixed. The strata take their draws in sorted order, one after the
    other from one generator; with a single stratum the draws are ``bootstrap_ci``'s.
    """
    values = group[value].to_numpy(dtype=np.float64)
    if not np.all(np.isfinite(values)):
        raise ValueError(f"column {value!r} holds NaN or infinite values in {label}")
    labels = group[strata].to_numpy() if strata is not None else np.zeros(len(values), dtype=int)
    mean, iqm = float(values.mean()), float(stats.trim_mean(values, _IQM_CUT))
    if len(values) == 1:
        mean_ci, iqm_ci = (mean, mean), (iqm, iqm)
    elif method == "t":  # every row an independent draw: the t interval of the rows' mean
        mean_ci, iqm_ci = t_interval(values, confidence), (math.nan, math.nan)
    else:
        generator = np.random.default_rng(seed)
        resampled = []
        for stratum in sorted(pd.unique(labels)):
            rows = values[labels == stratum]
            bootstrap = IIDBootstrap(np.arange(len(rows)), seed=generator)
            resampled.append(np.stack([rows[np.asarray(bootstrap.index)] for _ in bootstrap.bootstrap(n_resamples)]))
        draws = np.concatenate(resampled, axis=1)  # (n_resamples, rows), each stratum's rows resampled within it
        mean_ci = _percentiles(draws.mean(axis=1), confidence)
        iqm_ci = _percentiles(np.asarray(stats.trim_mean(draws, _IQM_CUT, axis=1)), confidence)
    return _summary_row(mean, mean_ci, iqm, iqm_ci, n_units=len(values), n=len(values))


def _groups(frame: pd.DataFrame, by: list[str]) -> list[tuple[dict[str, Any], pd.DataFrame]]:
    if not by:
        return [({}, frame)]
    out = []
    for key, group in frame.groupby(by, sort=True, dropna=False):
        keys = key if isinstance(key, tuple) else (key,)
        out.append((dict(zip(by, keys, strict=True)), group))
    return out


def _label(keys: Mapping[str, Any]) -> str:
    return "the group " + ", ".join(f"{k}={v!r}" for k, v in keys.items()) if keys else "the frame"


def _interval_row(matrix: np.ndarray, confidence: float, n_resamples: int, seed: int, method: str = "t") -> dict[str, Any]:
    mean, iqm = float(rly_metrics.aggregate_mean(matrix)), float(rly_metrics.aggregate_iqm(matrix))
    if matrix.shape[0] == 1:
        mean_ci, iqm_ci = (mean, mean), (iqm, iqm)
    elif method == "t":  # the IQM has no interval that holds its level at a few seeds: its point alone
        mean_ci, iqm_ci = t_interval(matrix.mean(axis=1), confidence), (math.nan, math.nan)
    else:
        indices = _indices(matrix.shape[0], n_resamples, seed)
        mean_ci = _percentiles(_resampled_means(matrix, indices), confidence)
        iqm_ci = _percentiles(_resampled_iqms(matrix, indices), confidence)
    return _summary_row(mean, mean_ci, iqm, iqm_ci, n_units=matrix.shape[0], n=matrix.size)


def _summary_row(
    mean: float, mean_ci: tuple[float, float], iqm: float, iqm_ci: tuple[float, float], n_units: int, n: int
) -> dict[str, Any]:
    """One row of ``summarize``'s and ``bootstrap_ci``'s results."""
    return {
        "mean": mean,
        "ci_low": mean_ci[0],
        "ci_high": mean_ci[1],
        "iqm": iqm,
        "iqm_low": iqm_ci[0],
        "iqm_high": iqm_ci[1],
        "n_units": n_units,
        "n": n,
    }


# ---------------------------------------------------------------------------- public API
def bootstrap_ci(
    values: Sequence[float] | np.ndarray,
    confidence: float = 0.95,
    n_resamples: int = 10_000,
    seed: int = 0,
) -> tuple[float, float]:
    """
    Percentile bootstrap confidence interval of the mean of **independent** observations.

    Use it only where every value is its own unit (one value per seed, or the returns of episodes
    with independent reset seeds); for seed × task rows use ``summarize``, which resamples seeds.

    :param values: the observations (at least one)
    :param confidence: coverage of the interval, in (0, 1)
    :param n_resamples: number of bootstrap resamples
    :param seed: seed of the resampling generator
    :return: ``(low, high)``; ``(x, x)`` for a single observation
    """
    data = np.asarray(values, dtype=np.float64).reshape(-1)
    if data.size == 0:
        raise ValueError("values must hold at least one observation, got none")
    _check_confidence(confidence)
    _check_resamples(n_resamples)
    if data.size == 1:
        return float(data[0]), float(data[0])
    return _percentiles(_resampled_means(data[:, None], _indices(data.size, n_resamples, seed)), confidence)


def summarize(
    frame: pd.DataFrame,
    by: Sequence[str] | str,
    value: str,
    unit: str | None = "seed",
    strata: str | None = "task",
    confidence: float = 0.95,
    n_resamples: int = 10_000,
    seed: int = 0,
    method: str = "t",
) -> pd.DataFrame:
    """
    Mean and interquartile mean of ``value`` per group of ``by``, with bootstrap intervals that
    resample whole ``unit``\\ s (stratified by ``strata``), or (``method="t"``) Student's t interval of
    the units' means (``mean_interval``), which holds its level at a few seeds.

    Within a group every ``unit`` must have exactly one row for every ``strata`` value (a complete
    design), so that resampling whole units keeps every stratum. With ``unit=None`` every row is an
    independent unit: a resample draws rows with replacement within each stratum, as many as the
    stratum has (``rliable``'s stratified bootstrap), and the strata may hold any number of rows.

    :param frame: long-form results, one row per observation
    :param by: the grouping columns (one summary row per group)
    :param value: the column to summarise
    :param unit: the column of the resampling unit (the seed, which fixes one θ for all of its tasks);
        ``None`` treats every row as an independent unit (only right where the rows are independent:
        episodes with their own reset seeds, or one row per seed)
    :param strata: the column of the strata held fixed (the task); ``None`` for a single stratum
    :param confidence: coverage of the intervals, in (0, 1)
    :param n_resamples: number of bootstrap resamples
    :param seed: seed of the resampling generator (the same seed draws the same units in every group)
    :param method: ``"t"`` (the default: the mean's t interval over units, or over rows with ``unit=None``;
        the IQM then gets no interval, ``iqm_low`` and ``iqm_high`` are NaN) or ``"percentile"`` (the
        bootstrap, whose intervals over 5 seeds cover far less than they say)
    :return: one row per group: the ``by`` columns, ``mean``, ``ci_low``, ``ci_high``, ``iqm``
        (``rliable``'s 25% trimmed mean of all the group's values), ``iqm_low``, ``iqm_high``,
        ``n_units`` (units in the group; rows with ``unit=None``) and ``n`` (rows); a group with one
        unit gets a zero-width interval
    """
    by = _columns(by)
    _check_columns(frame, [*by, value, unit, strata])
    _check_confidence(confidence)
    _check_resamples(n_resamples)
    _check_method(method)
    rows = []
    for keys, group in _groups(frame, by):
        if unit is None:
            row = _row_interval(group, value, strata, confidence, n_resamples, seed, _label(keys), method)
            rows.append({**keys, **row})
            continue
        matrix = _matrix(group, value, unit, strata, _label(keys))
        rows.append({**keys, **_interval_row(matrix, confidence, n_resamples, seed, method)})
    return pd.DataFrame(rows, columns=[*by, "mean", "ci_low", "ci_high", "iqm", "iqm_low", "iqm_high", "n_units", "n"])


def probability_of_improvement(
    x: np.ndarray,
    y: np.ndarray,
    confidence: float = 0.95,
    n_resamples: int = 10_000,
    seed: int = 0,
) -> tuple[float, float, float]:
    """
    ``rliable``'s probability of improvement P(X > Y) with a bootstrap interval over paired units.

    Per task (column) it is the chance that a random run of X scores above a random run of Y (ties
    count one half), averaged over tasks. Row ``i`` of ``x`` and of ``y`` must be the same unit (the
    same seed), so a resample draws the same rows from both.

    :param x: ``(units, tasks)`` scores of X
    :param y: ``(units, tasks)`` scores of Y, the same shape
    :param confidence: coverage of the interval, in (0, 1)
    :param n_resamples: number of bootstrap resamples
    :param seed: seed of the resampling generator
    :return: ``(probability, low, high)``
    """
    x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
    if x.ndim != 2 or x.size == 0:
        raise ValueError(f"x must be a non-empty (units, tasks) matrix, got shape {x.shape}")
    if y.shape != x.shape:
        raise ValueError(f"y must have the shape of x {x.shape} (paired units and tasks), got {y.shape}")
    _check_confidence(confidence)
    _check_resamples(n_resamples)
    point = float(rly_metrics.probability_of_improvement(x, y))
    if x.shape[0] == 1:
        return point, point, point
    low, high = _percentiles(_resampled_improvement(x, y, _indices(x.shape[0], n_resamples, seed)), confidence)
    return point, low, high


def paired_difference(
    frame: pd.DataFrame,
    reference: str,
    by: Sequence[str] | str = (),
    value: str = "return",
    arm: str = "method",
    unit: str | None = "seed",
    strata: str | None = "task",
    confidence: float = 0.95,
    n_resamples: int = 10_000,
    seed: int = 0,
    method: str = "t",
) -> pd.DataFrame:
    """
    Every arm minus ``reference``, paired by ``unit`` and ``strata`` (seed and task), with whole
    units as the unit: Student's t interval of the units' mean differences (``method="t"``, the default) or
    the percentile bootstrap; the tests' p-values; and the probability that the arm improves on the reference.

    :param frame: long-form results with the column ``arm`` naming the arm of each row
    :param reference: the arm subtracted (a value of the ``arm`` column)
    :param by: the grouping columns besides ``arm`` (one row per arm and group)
    :param value: the column compared
    :param arm: the column naming the arms
    :param unit: the column of the resampling unit (the seed); ``None`` is not allowed, the pairs need it
    :param strata: the column of the strata (the task); ``None`` for a single stratum
    :param confidence: coverage of the intervals, in (0, 1)
    :param n_resamples: number of bootstrap resamples
    :param seed: seed of the resampling generator
    :param method: ``"percentile"`` or ``"t"`` (see ``summarize``; the probability of improvement then gets
        its point alone)
    :return: one row per arm (other than ``reference``) and group: the ``by`` columns, ``arm``, the
        ``summarize`` columns of the paired differences (``mean``, ``ci_low``, ``ci_high``, ``iqm``
        of the differences, ``iqm_low``, ``iqm_high``, ``n_units``, ``n``) and ``poi``, ``poi_low``,
        ``poi_high``: the probability of improvement of the arm over ``reference`` (on ``value``, higher is better),
        ``p_value``: the paired t-test of the units' mean differences (two-sided; the test of the t interval),
        and ``sign_flip_p``: the exact sign-flip test of the same differences
    """
    by = _columns(by)
    if unit is None:
        raise ValueError("unit must name the column that pairs the arms (the seed), got None")
    if arm in by:
        raise ValueError(f"by must not hold the arm column {arm!r}, got {by}")
    _check_columns(frame, [*by, arm, value, unit, strata])
    _check_confidence(confidence)
    _check_resamples(n_resamples)
    _check_method(method)
    if reference not in set(frame[arm]):
        raise ValueError(
            f"reference must be one of the arms in column {arm!r}, got {reference!r}; arms: {sorted(set(frame[arm]))}"
        )
    keys = [unit] + ([strata] if strata is not None else [])
    rows = []
    for group_keys, group in _groups(frame, by):
        base = group[group[arm] == reference]
        for name, other in _groups(group[group[arm] != reference], [arm]):
            label = _label({**group_keys, **name})
            pairs = set(map(tuple, other[keys].to_numpy().tolist())), set(map(tuple, base[keys].to_numpy().tolist()))
            if pairs[0] != pairs[1]:
                raise ValueError(
                    f"{label} and the reference {reference!r} must have the same ({', '.join(keys)}) pairs to be "
                    f"compared; they differ in {len(pairs[0] ^ pairs[1])}"
                )
            x = _matrix(other, value, unit, strata, label)
            y = _matrix(base, value, unit, strata, f"{_label(group_keys)} of the reference {reference!r}")
            row = _interval_row(x - y, confidence, n_resamples, seed, method)
            if method == "t":
                poi, poi_low, poi_high = float(rly_metrics.probability_of_improvement(x, y)), math.nan, math.nan
            else:
                poi, poi_low, poi_high = probability_of_improvement(x, y, confidence, n_resamples, seed)
            unit_differences = (x - y).mean(axis=1)
            tests = dict(p_value=paired_t_p_value(unit_differences), sign_flip_p=sign_flip_p_value(unit_differences))
            rows.append({**group_keys, **name, **row, "poi": poi, "poi_low": poi_low, "poi_high": poi_high, **tests})
    columns = [
        *by,
        arm,
        "mean",
        "ci_low",
        "ci_high",
        "iqm",
        "iqm_low",
        "iqm_high",
        "n_units",
        "n",
        "poi",
        "poi_low",
        "poi_high",
        "p_value",
        "sign_flip_p",
    ]
    return pd.DataFrame(rows, columns=columns)


def format_ci(row: Mapping[str, Any], digits: int = 1, statistic: str = "mean", signed: bool = False) -> str:
    """
    ``estimate [low, high]`` of a ``summarize`` or ``paired_difference`` row; the estimate alone where the
    statistic has no interval (the IQM and the probability of improvement under ``method="t"``), and
    ``estimate (1 seed)`` for a single unit, which has none, and ``estimate (the same in all n seeds)``
    where every unit gave the same value (an interval of no width says nothing of the spread to expect).

    :param row: the row
    :param digits: decimals
    :param statistic: ``"mean"``, ``"iqm"`` or ``"poi"`` (probability of improvement)
    :param signed: write a ``+`` before positive numbers (for differences)
    :return: the text
    """
    bounds = {"mean": ("ci_low", "ci_high"), "iqm": ("iqm_low", "iqm_high"), "poi": ("poi_low", "poi_high")}
    if statistic not in bounds:
        raise ValueError(f"statistic must be one of {sorted(bounds)}, got {statistic!r}")
    sign = "+" if signed else ""

    def number(name: str) -> str:
        return f"{row[name]:{sign}.{digits}f}"

    low, high = bounds[statistic]
    units = row.get("n_units", 2)
    if units == 1:
        return f"{number(statistic)} (1 seed)"
    if any(isinstance(row[name], float) and math.isnan(row[name]) for name in (low, high)):
        return number(statistic)
    if row[low] == row[high] == row[statistic]:  # no spread: every seed gave this value, no interval to show
        return f"{number(statistic)} (the same in all {int(units)} seeds)"
    return f"{number(statistic)} [{number(low)}, {number(high)}]"


def format_p(p_value: float) -> str:
    """A p-value for a table: two significant digits, ``< 0.001`` below that, ``n/a`` where there is none."""
    if not math.isfinite(p_value):
        return "n/a"
    return "< 0.001" if p_value < 0.001 else f"{p_value:.2g}"


# ---------------------------------------------------------------------------- figures
# The figures are read at the width of a documentation page's text (about 700 px in the Read the
# Docs theme): one column of panels, FIGURE_WIDTH inches wide at FIGURE_DPI (1200 px), so that the
# 11.5-point ticks and legend are about 14 px high there; the legend sits below the panels, outside
# every plot.
FIGURE_WIDTH = 8.0
PANEL_HEIGHT = 3.3
LINE_HEIGHT = 0.28  # a line of legend or title text, inches
FIGURE_DPI = 150
FIGURE_FONTS: dict[str, float] = {
    "font.size": 12.0,
    "axes.titlesize": 12.5,
    "axes.labelsize": 12.0,
    "xtick.labelsize": 11.5,
    "ytick.labelsize": 11.5,
    "legend.fontsize": 11.5,
    "legend.title_fontsize": 12.0,
    "figure.titlesize": 13.0,
    "figure.constrained_layout.hspace": 0.05,  # room between stacked panels
}
# Characters per line of a figure title and of a y label (broken at spaces), and the longest legend
# label that still leaves room for two legend columns.
TITLE_WIDTH = 72
YLABEL_WIDTH = 26
LEGEND_COLUMN_WIDTH = 40
# Distinct dashes and markers for lines without a style of their own (cycled).
LINE_STYLES: tuple[dict[str, Any], ...] = (
    dict(linestyle="-", marker="o"),
    dict(linestyle="--", marker="s"),
    dict(linestyle=":", marker="^"),
    dict(linestyle="-.", marker="D"),
    dict(linestyle=(0, (5, 1.5, 1, 1.5, 1, 1.5)), marker="v"),
    dict(linestyle=(0, (1, 1)), marker="P"),
    dict(linestyle=(0, (8, 2)), marker="X"),
    dict(linestyle=(0, (3, 1, 1, 1)), marker="*"),
)


def plot_lines(
    frame: pd.DataFrame,
    x: str,
    y: str,
    path: str | Path,
    hue: str = "method",
    col: str | None = None,
    row: str | None = None,
    references: pd.DataFrame | None = None,
    title: str | None = None,
    xlabel: str | None = None,
    ylabel: str | Callable[[Mapping[str, Any]], str] | None = None,
    seed: int = 0,
    logy: bool = False,
    logx: bool = False,
    symlogx: bool = False,
    palette: Mapping[str, Any] | None = None,
    styles: Mapping[str, Mapping[str, Any]] | None = None,
    facet_title: Callable[[Mapping[str, Any]], str] | None = None,
    integer_x: bool = False,
    unit: str | None = "seed",
    strata: str | None = "task",
    n_resamples: int = 2000,
    dodge: float = 0.0,
) -> Path:
    """
    Mean of ``y`` against ``x`` per ``hue``, with a 95% band that resamples whole ``unit``\\ s
    (``summarize``), optionally in facets, and horizontal reference lines. Writes a PNG.

    The facets (every ``row`` value with every ``col`` value, row by row) are stacked in one column,
    each panel as wide as the figure, and the legend lies below them, outside every plot: the figure
    stays readable where it is shown at the width of a page's text. The PNG is the same, byte for
    byte, for the same data and library versions (no software or time stamp in its metadata).

    :param frame: long-form results
    :param x: the column on the x axis
    :param y: the column on the y axis
    :param path: where to write the PNG
    :param hue: the column naming the lines (one line per value)
    :param col: the column of the facet columns, or ``None``
    :param row: the column of the facet rows, or ``None``
    :param references: horizontal lines at the mean of ``y`` per ``hue`` (and facet) of this frame
    :param title: the figure's title
    :param xlabel: the x label (default: ``x``)
    :param ylabel: the y label, or a function of the facet's ``{row: ..., col: ...}`` (per facet column)
    :param seed: seed of the bootstrap
    :param logy: logarithmic y axis
    :param logx: logarithmic x axis (budgets spanning decades)
    :param symlogx: an x axis linear from 0 to 1 and logarithmic beyond, ticked at the data's x values
        (adaptation episodes 0, 1, 2, 5, 10, 30: the few-shot end gets its share of the width)
    :param palette: the colour of each hue value; its keys also order the legend
    :param styles: Matplotlib line arguments (``linestyle``, ``marker``, ...) of each hue value;
        values without one take ``LINE_STYLES`` in turn, so no two lines look alike
    :param facet_title: the title of a facet from its ``{row: ..., col: ...}`` (default ``"col = value"``)
    :param integer_x: whole-number ticks on the x axis (epochs, episodes, task counts)
    :param unit: the resampling unit of the band (``summarize``)
    :param strata: the strata of the band (``summarize``)
    :param n_resamples: bootstrap resamples per point of a band
    :param dodge: shift the ``i``-th line by ``(i - (k - 1) / 2) * dodge`` along x (in x's units), so
        that lines with equal values show side by side
    :return: the path of the PNG

    Facet rows and columns follow the categories of a categorical column, and sorted values otherwise.
    """
    _check_columns(frame, [x, y, hue, col, row])
    if references is not None and references.empty:
        references = None
    if references is not None:
        _check_columns(references, [y, hue])
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    extra = [] if references is None else list(pd.unique(references[hue]))
    look = _line_looks([*pd.unique(frame[hue]), *extra], palette or {}, styles or {})
    facets = [
        {name: value for name, value in ((row, row_value), (col, col_value)) if name}
        for row_value in _facet_values(frame, row)
        for col_value in _facet_values(frame, col)
    ]
    names = [str(name) for name in look]
    columns = 2 if max(map(len, names), default=0) <= LEGEND_COLUMN_WIDTH else 1
    title = _wrap(title, TITLE_WIDTH) if title else None
    # The panels' height, and below and above them the legend's rows (and its title) and the title's lines.
    height = PANEL_HEIGHT * len(facets) + LINE_HEIGHT * (math.ceil(len(names) / columns) + 1)
    height += LINE_HEIGHT * (title.count("\n") + 1.5) if title else 0.0
    with plt.style.context(FIGURE_FONTS):
        figure, axes = plt.subplots(len(facets), 1, figsize=(FIGURE_WIDTH, height), squeeze=False, layout="constrained")
        for index, keys in enumerate(facets):
            ax = axes[index, 0]
            subset, refs = _facet(frame, keys), None if references is None else _facet(references, keys)
            summary = summarize(subset, [hue, x], y, unit=unit, strata=strata, n_resamples=n_resamples, seed=seed)
            _draw_lines(ax, summary, hue, x, look, dodge)
            if refs is not None:
                for name, level in refs.groupby(hue, sort=False)[y].mean().items():
                    style = {k: v for k, v in look[name].items() if k != "marker"}
                    ax.axhline(level, linewidth=2.0, label=str(name), **style)
            _format_axes(ax, logy, integer_x, logx, sorted(frame[x].unique()) if symlogx else None)
            if keys:
                ax.set_title(facet_title(keys) if facet_title else ", ".join(f"{k} = {v}" for k, v in keys.items()))
            if index == len(facets) - 1:
                ax.set_xlabel(xlabel or x)
            ax.set_ylabel(_wrap((ylabel(keys) if callable(ylabel) else ylabel) or y, YLABEL_WIDTH))
        handles: dict[str, Any] = {}
        for ax in axes.flat:
            for handle, label in zip(*ax.get_legend_handles_labels(), strict=True):
                handles.setdefault(label, handle)
        labels = [name for name in names if name in handles]
        figure.legend(
            [handles[label] for label in labels], labels, title=hue, loc="outside lower center", ncols=columns,
            frameon=False,
        )  # fmt: skip
        if title:
            figure.suptitle(title)
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        figure.savefig(path, dpi=FIGURE_DPI, metadata={"Software": None})
    plt.close(figure)
    return path


def _wrap(text: str, width: int) -> str:
    """``text`` broken into lines of at most ``width`` characters (its own line breaks kept)."""
    return "\n".join(textwrap.fill(line, width) for line in text.split("\n"))


def _line_looks(
    names: Sequence[Any], palette: Mapping[str, Any], styles: Mapping[str, Mapping[str, Any]]
) -> dict[Any, dict[str, Any]]:
    """Colour, dashes and marker of every line, in legend order (``palette``'s keys first)."""
    present = list(dict.fromkeys(names))
    order = [name for name in palette if name in present] + sorted(set(present) - set(palette), key=str)
    free = iter(LINE_STYLES * (1 + len(order) // len(LINE_STYLES)))
    look: dict[Any, dict[str, Any]] = {}
    for index, name in enumerate(order):
        style = dict(styles[name]) if name in styles else dict(next(free))
        style.setdefault("color", palette.get(name, f"C{index % 10}"))
        look[name] = style
    return look


def _facet(frame: pd.DataFrame, keys: Mapping[str, Any]) -> pd.DataFrame:
    """The rows of one facet (a frame without a facet's column, such as reference lines, spans every facet of it)."""
    for name, value in keys.items():
        if name in frame.columns:
            frame = frame[frame[name] == value]
    return frame


def _draw_lines(ax: Any, summary: pd.DataFrame, hue: str, x: str, look: Mapping[Any, dict[str, Any]], dodge: float) -> None:
    drawn = [name for name in look if name in set(summary[hue])]
    for index, name in enumerate(drawn):
        line = summary[summary[hue] == name].sort_values(x)
        shift = (index - (len(drawn) - 1) / 2) * dodge
        style = look[name]
        ax.plot(
            line[x] + shift, line["mean"], label=str(name), linewidth=1.6, markersize=6.5,
            markerfacecolor="none", markeredgewidth=1.4, **style,
        )  # fmt: skip
        if (line["n_units"] > 1).any():
            ax.fill_between(line[x] + shift, line["ci_low"], line["ci_high"], color=style["color"], alpha=0.15, linewidth=0)


def _format_axes(ax: Any, logy: bool, integer_x: bool, logx: bool = False, symlog_ticks: list[Any] | None = None) -> None:
    from matplotlib.ticker import FuncFormatter, LogLocator, MaxNLocator, NullLocator

    if logx:
        ax.set_xscale("log")
    if symlog_ticks is not None:
        ax.set_xscale("symlog", linthresh=1.0, linscale=0.6)
        ax.set_xticks(symlog_ticks, [f"{value:g}" for value in symlog_ticks])
        ax.xaxis.set_minor_locator(NullLocator())
    if logy:
        ax.set_yscale("log")
        ax.yaxis.set_major_formatter(FuncFormatter(lambda value, _: f"{value:g}"))
        ax.yaxis.set_minor_locator(LogLocator(subs=(2.0, 3.0, 4.0, 6.0)))
        ax.yaxis.set_minor_formatter(FuncFormatter(lambda value, _: f"{value:g}"))
    if integer_x and symlog_ticks is None:
        ax.xaxis.set_major_locator(MaxNLocator(integer=True, steps=[1, 2, 5, 10]))
    ax.grid(True, alpha=0.35)


def _facet_values(frame: pd.DataFrame, name: str | None) -> list[Any]:
    """The facets of column ``name``: its categories if categorical (in order), else its sorted values."""
    if name is None:
        return [None]
    column = frame[name]
    if isinstance(column.dtype, pd.CategoricalDtype):
        present = set(column.dropna())
        return [value for value in column.cat.categories if value in present]
    return sorted(pd.unique(column))


__all__ = [
    "LINE_STYLES",
    "bootstrap_ci",
    "format_ci",
    "paired_difference",
    "plot_lines",
    "probability_of_improvement",
    "summarize",
]
