"""Markdown tables of a study's results: summaries and paired differences with seed-clustered intervals."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import pandas as pd

from sb3_maml.results import format_ci, format_p, paired_difference, summarize


def split_constant(summary: pd.DataFrame, columns: Sequence[str]) -> tuple[list[str], str]:
    """
    The ``columns`` that vary between the rows of ``summary``, and a sentence that states the others.

    A key column with one value in every row of a table of several rows (the device count and
    noise level of a study with one set-up, say) is said once above the table instead of in every
    row: ``"Every row: devices 5, noise_dbm -90.0."``. A table of one row keeps its columns.

    :param summary: the table's rows
    :param columns: its key columns, in order
    :return: the columns to show, and the sentence ("" where every column varies)
    """
    if len(summary) < 2:
        return list(columns), ""
    constant = [column for column in columns if summary[column].nunique(dropna=False) == 1]
    if not constant:
        return list(columns), ""
    said = ", ".join(f"{column} {summary[column].iloc[0]}" for column in constant)
    return [column for column in columns if column not in constant], f"Every row: {said}."


class MarkdownTables:
    """
    Collects markdown tables, one per call, into ``lines`` (``"\\n".join(tables.lines)`` is the file).

    Every interval comes from ``sb3_maml.results``: Student's t interval over seeds (a seed's value is its
    mean over the tasks), which holds its level at a few seeds; the IQM and the probability of improvement
    are given as points. A value of one seed is marked as such: it has no interval.
    A key column that holds one value in every row is stated once above its table (``split_constant``).
    """

    def __init__(self, lines: list[str] | None = None) -> None:
        self.lines = [] if lines is None else lines

    def _start(self, title: str, note: str, head: list[str]) -> None:
        self.lines.extend([f"### {title}", ""])
        if note:
            self.lines.extend([note, ""])
        self.lines.extend(["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)])

    def table(
        self,
        frame: pd.DataFrame,
        by: list[str],
        value: str,
        title: str,
        digits: int = 1,
        strata: str | None = "task",
        iqm: bool = False,
        label: str | None = None,
    ) -> None:
        """A table of ``value``'s mean (and optionally IQM) with its interval, per group of ``by``."""
        summary = summarize(frame, by, value, strata=strata)
        shown, note = split_constant(summary, by)
        name = label or value
        head = [*shown, f"{name} (mean [95% CI])"] + ([f"{name} (IQM)"] if iqm else []) + ["seeds", "n"]
        self._start(title, note, head)
        for _, row in summary.iterrows():
            cells = [str(row[column]) for column in shown] + [format_ci(row, digits)]
            cells += [format_ci(row, digits, "iqm")] if iqm else []
            self.lines.append("| " + " | ".join([*cells, str(row["n_units"]), str(row["n"])]) + " |")
        self.lines.append("")

    def paired(
        self,
        frame: pd.DataFrame,
        reference: Any,
        by: list[str],
        title: str,
        digits: int = 1,
        value: str = "return",
        lower_is_better: bool = False,
        arm: str = "method",
    ) -> None:
        """A table of each ``arm``'s difference to ``reference`` in ``value``, paired by seed and task."""
        summary = paired_difference(frame, reference, by, value, arm)
        if lower_is_better:  # the probability of improvement of a lower value: P(-x > -y)
            negated = paired_difference(frame.assign(**{value: -frame[value]}), reference, by, value, arm)
            summary[["poi", "poi_low", "poi_high"]] = negated[["poi", "poi_low", "poi_high"]]
        shown, note = split_constant(summary, [arm, *by])
        better = "<" if lower_is_better else ">"
        head = [*shown, "difference (mean [95% CI])", "difference (IQM)"]
        head += [f"P({arm} {better} reference)", "p (paired t)", "seeds", "n"]
        self._start(title, note, head)
        for _, row in summary.iterrows():
            cells = [str(row[column]) for column in shown]
            cells += [
                format_ci(row, digits, signed=True),
                format_ci(row, digits, "iqm", signed=True),
                format_ci(row, 2, "poi"),
                format_p(row["p_value"]),
            ]
            self.lines.append("| " + " | ".join([*cells, str(row["n_units"]), str(row["n"])]) + " |")
        self.lines.append("")
