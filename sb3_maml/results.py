"""
Long-form results: means with 95% bootstrap confidence intervals, and seaborn figures.

Rows are observations (one per method, task, seed, episode, ...); a summary groups them and
resamples the rows of each group with replacement, so an interval over ``seeds x tasks`` rows
reflects both sources of variation.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd


def bootstrap_ci(
    values: Sequence[float] | np.ndarray,
    confidence: float = 0.95,
    n_resamples: int = 10_000,
    seed: int = 0,
) -> tuple[float, float]:
    """
    Percentile bootstrap confidence interval of the mean.

    :param values: the observations (at least one)
    :param confidence: coverage of the interval, in (0, 1)
    :param n_resamples: number of bootstrap resamples
    :param seed: seed of the resampling generator
    :return: ``(low, high)``; ``(x, x)`` for a single observation
    """
    data = np.asarray(values, dtype=np.float64)
    if data.size == 0:
        raise ValueError("values must hold at least one observation, got none")
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    if data.size == 1:
        return float(data[0]), float(data[0])
    rng = np.random.default_rng(seed)
    means = data[rng.integers(0, data.size, size=(n_resamples, data.size))].mean(axis=1)
    tail = (1 - confidence) / 2 * 100
    low, high = np.percentile(means, [tail, 100 - tail])
    return float(low), float(high)


def summarize(
    frame: pd.DataFrame,
    by: Sequence[str],
    value: str,
    confidence: float = 0.95,
    n_resamples: int = 10_000,
    seed: int = 0,
) -> pd.DataFrame:
    """Mean, bootstrap CI and count of ``value`` per group of ``by``: columns ``by + [mean, ci_low, ci_high, n]``."""
    missing = [name for name in [*by, value] if name not in frame.columns]
    if missing:
        raise ValueError(f"frame lacks the columns {missing}; it has {list(frame.columns)}")
    rows = []
    for key, group in frame.groupby(list(by), sort=True, dropna=False):
        values = group[value].to_numpy(dtype=np.float64)
        low, high = bootstrap_ci(values, confidence, n_resamples, seed)
        keys = key if isinstance(key, tuple) else (key,)
        rows.append(
            {**dict(zip(by, keys, strict=True)), "mean": values.mean(), "ci_low": low, "ci_high": high, "n": len(values)}
        )
    return pd.DataFrame(rows)


def format_ci(row: Mapping[str, Any], digits: int = 1) -> str:
    """``mean [low, high]`` of a ``summarize`` row."""
    return f"{row['mean']:.{digits}f} [{row['ci_low']:.{digits}f}, {row['ci_high']:.{digits}f}]"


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
    ylabel: str | None = None,
    seed: int = 0,
    logy: bool = False,
    palette: Mapping[str, Any] | None = None,
) -> Path:
    """
    Mean of ``y`` against ``x`` per ``hue`` with a 95% bootstrap band (seaborn), optionally in facets,
    with horizontal reference lines from ``references`` (columns ``hue``, ``y`` and the facet columns).
    ``palette`` maps hue values to colours (the same method keeps its colour across figures; its keys
    also order the legend). Needs matplotlib (a seaborn dependency). Writes a PNG and returns its path.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import seaborn as sns

    sns.set_theme(style="whitegrid", context="notebook")
    colors = dict(palette or {})
    hue_order = None
    if colors:
        present = set(frame[hue])
        hue_order = [name for name in colors if name in present] + sorted(present - set(colors))
    grid = sns.relplot(
        data=frame,
        x=x,
        y=y,
        hue=hue,
        hue_order=hue_order,
        palette={name: colors.get(name, "black") for name in hue_order} if hue_order else None,
        col=col,
        row=row,
        kind="line",
        errorbar=("ci", 95),
        n_boot=2000,
        seed=seed,
        marker="o",
        markersize=4,
        height=3.6,
        aspect=1.3,
        facet_kws={"sharey": False},
    )
    if references is not None and not references.empty:
        for keys, ax in grid.axes_dict.items() if (col or row) else [((), grid.ax)]:
            subset = references
            facet_keys = keys if isinstance(keys, tuple) else (keys,)
            for name, key in zip([c for c in (row, col) if c], facet_keys, strict=False):
                subset = subset[subset[name] == key]
            for line, (label, value) in enumerate(subset.groupby(hue)[y].mean().items()):
                color = colors.get(str(label), f"C{7 + line % 3}")
                ax.axhline(value, linestyle="--", linewidth=1.2, color=color, label=f"{label}")
        handles, labels = grid.axes.flat[0].get_legend_handles_labels()
        if grid.legend is not None:
            grid.legend.remove()
        grid.add_legend(legend_data=dict(zip(labels, handles, strict=True)), title=hue)
    if logy:
        for ax in grid.axes.flat:
            ax.set_yscale("log")
    grid.set_axis_labels(xlabel or x, ylabel or y)
    if title:
        grid.figure.suptitle(title, y=1.03)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    grid.figure.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(grid.figure)
    return path


__all__ = ["bootstrap_ci", "format_ci", "plot_lines", "summarize"]
