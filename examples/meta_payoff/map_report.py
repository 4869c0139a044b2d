"""The payoff map's CSVs, tables and figures, from the run cache (``map_payoff.py``)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from scipy import stats

from meta_payoff.map import ARMS, META_ARMS, extremes
from sb3_maml.experiments import MarkdownTables, RunCache
from sb3_maml.results import (
    FIGURE_DPI,
    FIGURE_FONTS,
    FIGURE_WIDTH,
    LINE_STYLES,
    adjusted_p_values,
    format_ci,
    minimum_detectable_effect,
    paired_difference,
    plot_lines,
)

SPEC_COLUMNS = ("arm", "choice", "goal_range", "seed", "task")
MIDDLE, RE_SEARCHED = "middle", "re-searched"
# The comparisons of the heatmaps: (name, arms compared, reference arms). Where a comparison names
# two references, each cell's reference is the one with the higher mean return there: the better of
# the two starts a user has without meta-learning.
STARTS = ("multitask", "random")
VERDICT = "best MetaDQN minus the better start (multi-task DQN or random init)"
HEADROOM = "task-aware minus the better start (the headroom)"
VS_MULTITASK = "best MetaDQN minus multi-task DQN"
VS_RANDOM = "best MetaDQN minus random init"
HEADROOM_MULTITASK = "task-aware minus multi-task DQN"
COMPARISONS: tuple[tuple[str, tuple[str, ...], tuple[str, ...]], ...] = (
    (VERDICT, META_ARMS, STARTS),
    (HEADROOM, ("taskaware",), STARTS),
    (VS_MULTITASK, META_ARMS, ("multitask",)),
    (VS_RANDOM, META_ARMS, ("random",)),
    (HEADROOM_MULTITASK, ("taskaware",), ("multitask",)),
)
# The figures: map.png, the verdict and the headroom; map_parts.png, the comparisons with each start.
FIGURES = {"map.png": (VERDICT, HEADROOM), "map_parts.png": (VS_MULTITASK, VS_RANDOM, HEADROOM_MULTITASK)}
# One letter per MetaDQN arm in a heatmap cell: which arm was best there.
LETTERS = {"fomaml": "F", "reptile": "R", "head": "H", "taskaware": ""}


def curves(adapt: list[dict], run_dir: Path) -> pd.DataFrame:
    """Every evaluation of every measurement run, one row each, with ``method`` and ``choice`` columns."""
    frame = RunCache(run_dir).load(adapt, columns=SPEC_COLUMNS)
    if frame.empty:
        return frame
    if "choice" not in frame.columns:
        frame["choice"] = MIDDLE
    frame["choice"] = frame["choice"].fillna(MIDDLE)
    frame["method"] = [
        ARMS[arm] + (" (re-searched)" if choice == RE_SEARCHED else "")
        for arm, choice in zip(frame["arm"], frame["choice"], strict=True)
    ]
    keep = ["method", "arm", "choice", "goal_range", "seed", "task", "episode", "timesteps", "return"]
    extra = [name for name in ("distance", "goal_x", "goal_y") if name in frame.columns]
    return frame[keep + extra]


def _arms_of(frame: pd.DataFrame, choice: str, r: float) -> pd.DataFrame:
    """The runs of each arm at diversity ``r`` under ``choice``: the re-searched one where it exists, else the middle's."""
    at = frame[frame["goal_range"] == r]
    if choice == MIDDLE:
        return at[at["choice"] == MIDDLE]
    own = at[at["choice"] == RE_SEARCHED]
    return pd.concat([own, at[(at["choice"] == MIDDLE) & ~at["arm"].isin(set(own["arm"]))]], ignore_index=True)


def _verdict(row: pd.Series) -> str:
    """
    ``"+"``/``"-"`` where the difference survives Holm's correction over the map's cells (its adjusted
    p-value below 0.05), ``"0"`` where it does not, ``""`` with one seed (no test).
    """
    if not np.isfinite(row["p_holm"]):
        return ""
    if row["p_holm"] >= 0.05:
        return "0"
    return "+" if row["mean"] > 0 else "-"


def _minimum_detectable(row: pd.Series, confidence: float) -> float:
    """
    The smallest mean difference the cell's paired t-test (at the cell's level, 1 - ``confidence``) finds
    with 80% power at its number of seeds, from the spread of its seeds' differences (its t interval's width).
    """
    n = int(row["n_units"])
    if n < 2:
        return float("nan")
    half = (float(row["ci_high"]) - float(row["ci_low"])) / 2
    sd = half * math.sqrt(n) / float(stats.t.ppf(1 - (1 - confidence) / 2, n - 1))
    return minimum_detectable_effect(sd, n, alpha=1 - confidence, power=0.8)


def cells(frame: pd.DataFrame, preset: dict[str, Any]) -> pd.DataFrame:
    """
    The heatmaps' cells: per comparison, diversity and k the paired difference (seed and goal pairs,
    Student's t over the seeds) of the best arm of the comparison (the one with the highest mean there)
    against its reference, with its interval and ``verdict`` (``_verdict``). ``choice`` is ``"middle"`` (settings chosen at the
    middle diversity) everywhere and, at the extremes, also ``"re-searched"``.

    A comparison with two references takes, per cell, the one with the higher mean return
    (``reference``): the better start, picked on the same data, which favours the reference. The best
    arm is picked on the same data too, so a comparison of several arms gets Bonferroni's intervals
    (``confidence``: 1 - 0.05 / the number of arms) and p-value (``p_cell``, the paired t-test's times the
    number of arms); ``p_holm`` is that p-value after Holm's correction over the comparison's cells, and
    ``verdict`` is a claim only where it is below 0.05. ``mde`` is the smallest mean difference the cell's
    test detects with 80% power at its seeds (before Holm's correction, which asks for more).
    """
    rows = []
    # The better-start comparisons repeat pairs of the single-start ones (same arm, reference and
    # confidence): each pair's comparison runs once.
    differences: dict[tuple[str, float, int, str, str, float], pd.DataFrame] = {}
    for choice in (MIDDLE, RE_SEARCHED):
        diversities = preset["diversities"] if choice == MIDDLE else extremes(preset)
        for name, arms, references in COMPARISONS:
            confidence = 1 - 0.05 / len(arms)
            for r in diversities:
                for k, at_k in _arms_of(frame, choice, r).groupby("episode", sort=True):
                    means = at_k.groupby("arm")["return"].mean()
                    reference = max(references, key=lambda arm: means[arm])
                    found = []
                    for arm in arms:
                        key = (choice, r, int(k), arm, reference, confidence)
                        if key not in differences:
                            pair = at_k[at_k["arm"].isin([arm, reference])].assign(method=lambda f: f["arm"])
                            differences[key] = paired_difference(pair, reference, ["episode"], unit="seed",
                                                                 strata="task", confidence=confidence)  # fmt: skip
                        found.append(differences[key])
                    table = pd.concat(found, ignore_index=True)
                    best = table.loc[table["mean"].idxmax()]
                    # The best of len(arms) arms, picked on the same data: Bonferroni's p-value within the cell.
                    p_cell = min(1.0, len(arms) * float(best["p_value"])) if best["n_units"] > 1 else np.nan
                    mde = _minimum_detectable(best, confidence)
                    rows.append(dict(comparison=name, choice=choice, goal_range=r, episode=int(k), arm=best["method"],
                                     reference=reference, mean=best["mean"], ci_low=best["ci_low"],
                                     ci_high=best["ci_high"], p_cell=p_cell, mde=mde, confidence=round(confidence, 4),
                                     seeds=int(best["n_units"])))  # fmt: skip
    table = pd.DataFrame(rows)
    # Holm's correction over the cells of each comparison and choice: a cell's verdict is a claim only where
    # its adjusted p-value is below 0.05, so that the chance of any false claim over the map is at most 5%.
    # The re-searched cells are corrected within the map they belong to: the middle's cells at the other
    # ranges with the re-searched ones at the extremes.
    table["p_holm"] = np.nan
    for (name, choice), group in table.groupby(["comparison", "choice"], sort=False):
        family = group
        if choice == RE_SEARCHED:
            middle = table[(table["comparison"] == name) & (table["choice"] == MIDDLE)]
            family = pd.concat([middle[~middle["goal_range"].isin(set(group["goal_range"]))], group])
        tested = family["p_cell"].notna()
        if tested.any():
            adjusted = pd.Series(adjusted_p_values(family.loc[tested, "p_cell"], "holm"), index=family.index[tested])
            own = adjusted.index.intersection(group.index)
            table.loc[own, "p_holm"] = adjusted[own]
    table["verdict"] = [_verdict(row) for _, row in table.iterrows()]
    return table[[*table.columns.drop(["verdict", "confidence", "seeds"]), "verdict", "confidence", "seeds"]]


def headroom_share(table: pd.DataFrame) -> pd.DataFrame:
    """
    Per diversity and k (the middle's settings): the best MetaDQN's mean lead over the better start
    divided by the mean headroom over it, where the headroom's interval lies above zero (NaN elsewhere).
    """
    middle = table[table["choice"] == MIDDLE].set_index(["goal_range", "episode", "comparison"])
    means, verdicts = middle["mean"].unstack(), middle["verdict"].unstack()
    share = (means[VERDICT] / means[HEADROOM]).where(verdicts[HEADROOM] == "+")
    return share.rename("share").reset_index()


def _detectable(table: pd.DataFrame) -> list[str]:
    """
    Per cell with headroom (the middle's settings): the headroom, the best MetaDQN lead, and the smallest
    lead over the better start the cell's seeds detect with 80% power (its level: Bonferroni over the
    MetaDQN arms, before Holm's correction), as a share of the headroom too.
    """
    middle = table[table["choice"] == MIDDLE].set_index(["goal_range", "episode", "comparison"])
    lines = ["### What the seeds can detect where knowing the task is worth something", "",
             "Per cell whose headroom survives Holm's correction: the smallest lead of the best MetaDQN arm over the "
             "better start that its paired t-test (at the cell's level, before Holm's correction) finds with 80% "
             "power at the cell's seeds, from the spread of its seeds' differences.", "",
             "| goal range | k | seeds | headroom | best MetaDQN lead | detectable lead | detectable share of the headroom |",
             "| ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]  # fmt: skip
    for (r, k), cell in middle.groupby(level=[0, 1], sort=True):
        room, lead = cell.xs(HEADROOM, level=2).iloc[0], cell.xs(VERDICT, level=2).iloc[0]
        if room["verdict"] != "+":
            continue
        lines.append(f"| {r:g} | {k} | {int(lead['seeds'])} | {room['mean']:+.1f} | {lead['mean']:+.1f} | "
                     f"{lead['mde']:.1f} | {lead['mde'] / room['mean']:.2f} |")  # fmt: skip
    return [*lines, ""]


def _grid(table: pd.DataFrame, name: str, digits: int) -> list[str]:
    """One comparison's cells as a markdown grid: a row per diversity, a column per k."""
    part = table[(table["comparison"] == name) & (table["choice"] == MIDDLE)]
    ks = sorted(part["episode"].unique())
    lines = ["| goal range | " + " | ".join(f"k = {k}" for k in ks) + " |", "| ---: |" + " ---: |" * len(ks)]
    for r, at in part.groupby("goal_range", sort=True):
        by_k = at.set_index("episode")
        cells = []
        for k in ks:
            row = by_k.loc[k]
            letter = LETTERS.get(str(row["arm"]), "")
            mark = "**" if row["verdict"] in ("+", "-") else ""
            cells.append(f"{mark}{format_ci(row, digits, signed=True)}{mark}" + (f" {letter}" if letter else ""))
        lines.append(f"| {r:g} | " + " | ".join(cells) + " |")
    return lines


# The comparisons whose cells are MetaDQN's leads, coloured by their share of the cell's headroom.
LEADS = (VERDICT, VS_MULTITASK, VS_RANDOM)


def heatmap(table: pd.DataFrame, path: Path, names: tuple[str, ...], digits: int = 1) -> Path:
    """
    The comparisons ``names`` with the middle's settings, stacked: diversity by k. A cell shows its mean
    (starred where it survives Holm's correction over the grid) and, for a MetaDQN comparison, the letter
    of its best arm and its share of the headroom. Only cells that survive the correction are coloured: a
    MetaDQN lead by its share of the cell's headroom (task-aware minus the better start), a headroom by
    its size; the others are grey.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    middle = table[table["choice"] == MIDDLE]
    rs = sorted(middle["goal_range"].unique())
    ks = sorted(middle["episode"].unique())
    headroom = middle[middle["comparison"] == HEADROOM].set_index(["goal_range", "episode"])
    with plt.style.context(FIGURE_FONTS):
        figure, axes = plt.subplots(
            len(names), 1, figsize=(FIGURE_WIDTH, 0.62 * len(rs) * len(names) + 1.3 * len(names)), layout="constrained"
        )
        for ax, name in zip(np.atleast_1d(axes), names, strict=True):
            part = middle[middle["comparison"] == name].set_index(["goal_range", "episode"])
            means = np.array([[part.loc[(r, k), "mean"] for k in ks] for r in rs])
            strong = np.array([[part.loc[(r, k), "verdict"] in ("+", "-") for k in ks] for r in rs])
            shares = np.array(
                [[part.loc[(r, k), "mean"] / headroom.loc[(r, k), "mean"] if headroom.loc[(r, k), "verdict"] == "+"
                  else np.nan for k in ks] for r in rs]
            )  # fmt: skip
            lead = name in LEADS
            values = np.clip(shares, -1, 1) if lead else means
            scale = 1.0 if lead else float(np.nanmax(np.abs(means))) or 1.0
            colours = matplotlib.colormaps["RdBu"].copy()
            colours.set_bad("#e4e4e4")  # grey: no claim (or, for a lead, no headroom to share)
            shown = np.ma.masked_where(~strong | ~np.isfinite(values), values)
            image = ax.imshow(shown, cmap=colours, vmin=-scale, vmax=scale, aspect="auto")
            for i, r in enumerate(rs):
                for j, k in enumerate(ks):
                    row = part.loc[(r, k)]
                    text = (
                        f"{row['mean']:+.{digits}f}"
                        + ("*" if strong[i, j] else "")
                        + (" " + LETTERS[row["arm"]] if LETTERS.get(row["arm"]) else "")
                    )
                    if lead and np.isfinite(shares[i, j]):
                        text += f"\n{shares[i, j]:+.2f}"
                    dark = bool(strong[i, j]) and np.isfinite(values[i, j]) and abs(values[i, j]) > 0.6 * scale
                    ax.text(j, i, text, ha="center", va="center", fontsize=8.5,
                            fontweight="bold" if strong[i, j] else "normal", color="white" if dark else "black")  # fmt: skip
            ax.set_xticks(range(len(ks)), [str(k) for k in ks])
            ax.set_yticks(range(len(rs)), [f"{r:g}" for r in rs])
            ax.set_xlabel("adaptation episodes k")
            ax.set_ylabel("goal range")
            ax.set_title(name)
            figure.colorbar(image, ax=ax, label="share of the headroom" if lead else "return difference")
        path.parent.mkdir(parents=True, exist_ok=True)
        figure.savefig(path, dpi=FIGURE_DPI, metadata={"Software": None})
    plt.close(figure)
    return path


def build(preset: dict[str, Any], adapt: list[dict], search: pd.DataFrame, run_dir: Path, out: Path) -> list[Path]:
    """
    Write ``map.csv``, ``cells.csv``, ``search.csv``, ``tables.md``, the heatmaps ``map.png`` and
    ``map_parts.png`` (``FIGURES``) and ``map_curves.png`` into ``out``.
    """
    frame = curves(adapt, run_dir)
    written = []
    for name, data in (("map.csv", frame), ("search.csv", search)):
        data.to_csv(out / name, index=False)
        written.append(out / name)
    table = cells(frame, preset)
    table.to_csv(out / "cells.csv", index=False)
    written.append(out / "cells.csv")
    lines = [
        f"<!-- written by examples/map_payoff.py from map.csv; preset: {preset} -->",
        "",
        "Intervals: Student's t interval over seeds, a seed's value being its mean over its test goals "
        "(`sb3_maml.results`); paired differences pair runs by seed and goal. The best MetaDQN arm of a cell is "
        f"picked on the same data, so its intervals are {100 - 5 / len(META_ARMS):.1f}% and its p-value is "
        f"multiplied by {len(META_ARMS)} (Bonferroni over the {len(META_ARMS)} MetaDQN arms). A cell is a claim "
        "(bold) where that p-value survives Holm's correction over the cells of its grid at 5%, so that the "
        "chance of any false claim in a grid is at most 5%. The better start of a cell is the multi-task DQN or "
        "random init, whichever has the higher mean return there (picked on the same data, which favours it).",
        "",
    ]
    for name, arms, _references in COMPARISONS:
        lines += [f"### {name}, settings chosen at goal range {preset['middle']:g}", ""]
        lines += ["Bold: the difference survives Holm's correction. The letter names the best MetaDQN arm of the "
                  "cell: F FOMAML from random weights, R multi-task θ then Reptile, H the same with head-only "
                  "adaptation." if len(arms) > 1 else "Bold: the difference survives Holm's correction.", ""]  # fmt: skip
        lines += [*_grid(table, name, 1), ""]
    starts = table[(table["comparison"] == VERDICT) & (table["choice"] == MIDDLE)]
    lines += ["### The better start of each cell", "",
              "| goal range | " + " | ".join(f"k = {k}" for k in sorted(starts["episode"].unique())) + " |",
              "| ---: |" + " ---: |" * starts["episode"].nunique()]  # fmt: skip
    for r, at in starts.groupby("goal_range", sort=True):
        lines.append(f"| {r:g} | " + " | ".join(ARMS[arm] for arm in at.sort_values("episode")["reference"]) + " |")
    lines.append("")
    share = headroom_share(table)
    lines += ["### The best MetaDQN's lead over the better start as a share of the headroom", "",
              "Mean lead divided by the mean headroom (task-aware minus the better start), settings chosen at the "
              "middle; — where the headroom's interval does not lie above zero.",
              "", "| goal range | " + " | ".join(f"k = {k}" for k in sorted(share["episode"].unique())) + " |",
              "| ---: |" + " ---: |" * share["episode"].nunique()]  # fmt: skip
    for r, at in share.groupby("goal_range", sort=True):
        shares = at.sort_values("episode")["share"]
        lines.append(f"| {r:g} | " + " | ".join("—" if np.isnan(v) else f"{v:+.2f}" for v in shares) + " |")
    lines.append("")
    lines += _detectable(table)
    ends = table[table["choice"] == RE_SEARCHED]
    if not ends.empty:
        keys = ["comparison", "goal_range", "episode"]
        both = ends.merge(table[table["choice"] == MIDDLE], on=keys, suffixes=("", "_middle"))
        changed = both[both["verdict"] != both["verdict_middle"]]
        lines += [
            f"### The extremes with their own re-searched settings: {len(changed)} of {len(both)} verdicts change",
            "",
            "| comparison | goal range | k | middle's settings | re-searched settings |",
            "| --- | ---: | ---: | ---: | ---: |",
        ]
        for _, row in both.iterrows():
            middle_cell = dict(mean=row["mean_middle"], ci_low=row["ci_low_middle"], ci_high=row["ci_high_middle"])
            lines.append(f"| {row['comparison']} | {row['goal_range']:g} | {row['episode']} | "
                         f"{format_ci(middle_cell, 1, signed=True)} | {format_ci(row, 1, signed=True)} |")  # fmt: skip
        lines.append("")
    tables = MarkdownTables(lines)
    tables.table(frame, ["method", "goal_range", "episode"], "return", "Greedy return after k adaptation episodes, test goals")
    middle = frame[frame["choice"] == MIDDLE]
    pair = middle[middle["arm"].isin([*META_ARMS, "taskaware", *STARTS])]
    for reference in STARTS:
        tables.paired(pair, ARMS[reference], ["goal_range", "episode"],
                      f"Every arm minus {ARMS[reference]} after k episodes, paired by seed and goal")  # fmt: skip
    (out / "tables.md").write_text("\n".join(lines))
    written.append(out / "tables.md")
    written += [heatmap(table, out / name, names) for name, names in FIGURES.items()]
    styles = dict(zip(ARMS.values(), LINE_STYLES, strict=False))
    figure = plot_lines(
        middle, "episode", "return", out / "map_curves.png", col="goal_range",
        facet_title=lambda keys: f"goal range {keys['goal_range']:g}", styles=styles,
        title="Greedy return on the test goals after k adaptation episodes", xlabel="adaptation episodes k",
        ylabel="greedy return per episode", strata="task", symlogx=True,
    )  # fmt: skip
    written.append(figure)
    return written
