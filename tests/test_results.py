"""Interval estimates with the seed as the resampling unit (sb3_maml.results) and the line figures."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from rliable import metrics as rly_metrics

from sb3_maml import results
from sb3_maml.results import (
    LINE_STYLES,
    bootstrap_ci,
    format_ci,
    paired_difference,
    plot_lines,
    probability_of_improvement,
    summarize,
)


def seed_task_frame(values: np.ndarray, method: str = "a") -> pd.DataFrame:
    """Long form of a ``(seeds, tasks)`` matrix."""
    seeds, tasks = np.meshgrid(range(values.shape[0]), range(values.shape[1]), indexing="ij")
    return pd.DataFrame({"method": method, "seed": seeds.ravel(), "task": tasks.ravel(), "return": values.ravel()})


def test_correlated_tasks_give_the_interval_of_the_seed_means() -> None:
    # Every task of a seed moves with that seed's θ: value = seed effect + task offset.
    rng = np.random.default_rng(0)
    effects, offsets = rng.normal(0, 10, size=6), rng.normal(0, 1, size=11)
    values = effects[:, None] + offsets[None, :]
    row = summarize(seed_task_frame(values), ["method"], "return").iloc[0]
    seed_means = values.mean(axis=1)
    low, high = results.t_interval(seed_means)  # the default: Student's t over the seeds' means
    assert row["ci_low"] == pytest.approx(low) and row["ci_high"] == pytest.approx(high)
    bootstrapped = summarize(seed_task_frame(values), ["method"], "return", method="percentile").iloc[0]
    assert (bootstrapped["ci_low"], bootstrapped["ci_high"]) == pytest.approx(bootstrap_ci(seed_means))
    assert row["mean"] == pytest.approx(seed_means.mean())
    assert (row["n_units"], row["n"]) == (6, 66)
    # Treating the 66 rows as independent units gives a far narrower interval, as if there were 66 θs.
    independent = summarize(seed_task_frame(values), ["method"], "return", unit=None, strata=None).iloc[0]
    assert independent["ci_high"] - independent["ci_low"] < (high - low) / 2


def test_unit_none_makes_every_row_a_unit_resampled_within_its_task() -> None:
    # Task 0: 7 independent episodes; task 1: 5 that all return the same. Rows per task need not match.
    spread = np.random.default_rng(5).normal(-100, 20, size=7)
    frame = pd.DataFrame(
        {"method": "a", "task": [0] * 7 + [1] * 5, "seed": 0, "return": np.concatenate([spread, np.full(5, 40.0)])}
    )
    row = summarize(frame, ["method"], "return", unit=None, n_resamples=2000, method="percentile").iloc[0]
    # By hand: task 0 takes the first draws of the generator (bootstrap_ci's), task 1 adds a constant,
    # so the interval of the mean is bootstrap_ci's over task 0, mapped by x -> (7 x + 5 * 40) / 12.
    low, high = bootstrap_ci(spread, n_resamples=2000)
    assert row["mean"] == pytest.approx((spread.sum() + 200) / 12)
    assert (row["ci_low"], row["ci_high"]) == pytest.approx(((7 * low + 200) / 12, (7 * high + 200) / 12))
    assert row["iqm"] == pytest.approx(rly_metrics.aggregate_iqm(frame["return"].to_numpy()[:, None]))
    assert row["iqm_low"] <= row["iqm"] <= row["iqm_high"]
    assert (row["n_units"], row["n"]) == (12, 12)
    # Without strata every row is drawn from all of them: bootstrap_ci of the 12 values.
    pooled = summarize(frame, ["method"], "return", unit=None, strata=None, n_resamples=2000, method="percentile").iloc[0]
    assert (pooled["ci_low"], pooled["ci_high"]) == pytest.approx(bootstrap_ci(frame["return"].to_numpy(), n_resamples=2000))
    # Tasks that differ only by a constant per task add no width once they are strata.
    flat = frame.assign(**{"return": np.where(frame["task"] == 0, -100.0, 40.0)})
    row = summarize(flat, ["method"], "return", unit=None, n_resamples=2000, method="percentile").iloc[0]
    assert row["ci_low"] == pytest.approx(row["ci_high"]) and row["mean"] == pytest.approx((-700 + 200) / 12)


def test_tasks_are_strata_held_fixed() -> None:
    # Seeds that differ only by a constant: the task offsets, however spread, add no width.
    values = np.arange(4.0)[:, None] + np.array([0.0, 1000.0, -500.0])[None, :]
    row = summarize(seed_task_frame(values), ["method"], "return").iloc[0]
    low, high = results.t_interval(values.mean(axis=1))
    assert (row["ci_low"], row["ci_high"]) == pytest.approx((low, high))
    assert high - low < 6


def test_mean_and_iqm_match_hand_computation() -> None:
    values = np.array([[1.0, 10.0], [2.0, 20.0], [3.0, 30.0], [4.0, 400.0]])
    frame = pd.concat([seed_task_frame(values, "a"), seed_task_frame(values * 0 + 7.0, "b")])
    table = summarize(frame, ["method"], "return", method="percentile")
    assert list(table["method"]) == ["a", "b"]
    a, b = table.iloc[0], table.iloc[1]
    assert a["mean"] == pytest.approx(470 / 8)
    # IQM: drop the lowest and highest quarter of the 8 values (1, 2 and 30, 400), average the rest.
    assert a["iqm"] == pytest.approx((3 + 4 + 10 + 20) / 4)
    assert a["iqm"] == pytest.approx(rly_metrics.aggregate_iqm(values))
    assert a["ci_low"] <= a["mean"] <= a["ci_high"] and a["iqm_low"] <= a["iqm"] <= a["iqm_high"]
    assert (b["mean"], b["ci_low"], b["ci_high"], b["iqm"]) == (7.0, 7.0, 7.0, 7.0)
    # b's 4 seeds gave the same value: no interval of no width, the cell says so.
    assert format_ci(b) == "7.0 (the same in all 4 seeds)" and format_ci(a, 0, "iqm").startswith("9 [")
    # The same seed draws the same resamples: the table is reproducible.
    pd.testing.assert_frame_equal(table, summarize(frame, ["method"], "return", method="percentile"))


def test_vectorised_statistics_equal_rliables() -> None:
    rng = np.random.default_rng(1)
    x, y = rng.normal(size=(5, 4)), rng.normal(size=(5, 4))
    x[0, 0] = y[2, 0]  # a tie
    indices = results._indices(5, 50, 3)
    iqms = results._resampled_iqms(x, indices)
    improvements = results._resampled_improvement(x, y, indices)
    for draw, index in enumerate(indices):
        assert iqms[draw] == pytest.approx(rly_metrics.aggregate_iqm(x[index]))
        assert improvements[draw] == pytest.approx(rly_metrics.probability_of_improvement(x[index], y[index]))


def test_paired_difference_of_identical_arms_is_zero() -> None:
    values = np.random.default_rng(2).normal(-500, 100, size=(5, 11))
    frame = pd.concat([seed_task_frame(values, "a"), seed_task_frame(values, "b")])
    row = paired_difference(frame, "b", method="percentile").iloc[0]
    assert row["method"] == "a"
    assert (row["mean"], row["ci_low"], row["ci_high"], row["iqm"], row["iqm_low"], row["iqm_high"]) == (0, 0, 0, 0, 0, 0)
    assert (row["poi"], row["poi_low"], row["poi_high"]) == (0.5, 0.5, 0.5)
    assert format_ci(row, signed=True) == "+0.0 (the same in all 5 seeds)"


def test_paired_difference_resamples_seeds_and_a_dominating_arm_improves_surely() -> None:
    rng = np.random.default_rng(3)
    base = rng.normal(-500, 100, size=(5, 11))
    shift = rng.normal(20, 30, size=(5, 1)) + np.zeros((1, 11))  # one shift per seed, shared by its tasks
    frame = pd.concat(
        [seed_task_frame(base, "ref"), seed_task_frame(base + shift, "pair"), seed_task_frame(base + 1000, "far")]
    )
    table = paired_difference(frame, "ref", method="percentile").set_index("method")
    low, high = bootstrap_ci(shift[:, 0])
    assert table.loc["pair", "mean"] == pytest.approx(shift.mean())
    assert (table.loc["pair", "ci_low"], table.loc["pair", "ci_high"]) == pytest.approx((low, high))
    assert (table.loc["far", "poi"], table.loc["far", "poi_low"], table.loc["far", "poi_high"]) == (1.0, 1.0, 1.0)
    assert table.loc["far", "mean"] == pytest.approx(1000)
    poi = probability_of_improvement(base, base + 1000)
    assert poi == (0.0, 0.0, 0.0)


def test_groups_and_single_units() -> None:
    frame = pd.DataFrame(
        {"method": ["x"] * 3 + ["ref"] * 3, "seed": 0, "task": [0, 1, 2] * 2, "return": [1.0, 2.0, 6.0, 0.0, 0.0, 0.0]}
    )
    row = summarize(frame, "method", "return", method="percentile").set_index("method").loc["x"]
    assert (row["mean"], row["ci_low"], row["ci_high"], row["n_units"]) == (3.0, 3.0, 3.0, 1)
    assert format_ci(row) == "3.0 (1 seed)"  # one deterministic run: no interval, and the cell says so
    per_task = summarize(frame, ["method", "task"], "return", method="percentile")
    assert len(per_task) == 6 and set(per_task["n"]) == {1}


def test_bad_inputs_raise() -> None:
    values = np.random.default_rng(4).normal(size=(3, 2))
    frame = pd.concat([seed_task_frame(values, "a"), seed_task_frame(values, "b")])
    with pytest.raises(ValueError, match="lacks the columns"):
        summarize(frame, ["episode"], "return")
    with pytest.raises(ValueError, match="confidence must be in"):
        summarize(frame, ["method"], "return", confidence=1.5)
    with pytest.raises(ValueError, match="n_resamples must be a positive integer"):
        summarize(frame, ["method"], "return", n_resamples=0)
    with pytest.raises(ValueError, match="more than one row per"):
        summarize(frame, [], "return")
    with pytest.raises(ValueError, match="complete design"):
        summarize(frame.iloc[1:], ["method"], "return")
    with pytest.raises(ValueError, match="NaN"):
        summarize(frame.assign(**{"return": np.nan}), ["method"], "return")
    with pytest.raises(ValueError, match="reference must be one of"):
        paired_difference(frame, "c")
    with pytest.raises(ValueError, match="unit must name"):
        paired_difference(frame, "b", unit=None)
    with pytest.raises(ValueError, match="same"):
        paired_difference(frame[~((frame["method"] == "a") & (frame["seed"] == 0))], "b")
    with pytest.raises(ValueError, match="by must not hold"):
        paired_difference(frame, "b", by=["method"])
    with pytest.raises(ValueError, match="y must have the shape"):
        probability_of_improvement(values, values[:2])
    with pytest.raises(ValueError, match="statistic must be one of"):
        format_ci(summarize(frame, ["method"], "return").iloc[0], statistic="median")
    with pytest.raises(ValueError, match="values must hold"):
        bootstrap_ci([])


def test_plot_lines_gives_every_line_its_own_style(tmp_path: Path) -> None:
    assert len({(repr(style["linestyle"]), style["marker"]) for style in LINE_STYLES}) == len(LINE_STYLES)
    rng = np.random.default_rng(0)
    frame = pd.DataFrame(
        [
            {"method": m, "episode": e, "return": -e * (1 if m == "a" else 2) + rng.normal(), "seed": s, "task": t, "panel": p}
            for m in ("a", "b", "c")
            for e in (0, 10, 20)
            for s in range(3)
            for t in range(2)
            for p in ("Return", "AoI")
        ]
    )
    frame["panel"] = pd.Categorical(frame["panel"], categories=["Return", "AoI"])
    references = pd.DataFrame([{"method": "ref", "return": -15.0, "panel": "Return"}])
    path = plot_lines(
        frame,
        "episode",
        "return",
        tmp_path / "curves.png",
        col="panel",
        references=references,
        styles={"a": dict(linestyle="--", marker="x")},
        ylabel=lambda keys: f"{keys['panel']} (units)",
        facet_title=lambda keys: str(keys["panel"]),
        integer_x=True,
        dodge=0.5,
    )
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert results._facet_values(frame, "panel") == ["Return", "AoI"]
    assert results._facet_values(frame, "method") == ["a", "b", "c"]
