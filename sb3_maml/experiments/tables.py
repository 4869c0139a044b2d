"""Markdown tables of a study's results: summaries and paired differences with seed-clustered intervals."""

from __future__ import annotations

from typing import Any

import pandas as pd

from sb3_maml.results import format_ci, paired_difference, summarize


class MarkdownTables:
    """
    Collects markdown tables, one per call, into ``lines`` (``"\\n".join(tables.lines)`` is the file).

    Every interval comes from ``sb3_maml.results``: a percentile bootstrap that resamples whole seeds.
    """

    def __init__(self, lines: list[str] | None = None) -> None:
        self.lines = [] if lines is None else lines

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
        name = label or value
        head = [*by, f"{name} (mean [95% CI])"] + ([f"{name} (IQM [95% CI])"] if iqm else []) + ["seeds", "n"]
        self.lines.extend([f"### {title}", "", "| " + " | ".join(head) + " |", "|" + " --- |" * len(head)])
        for _, row in summary.iterrows():
            cells = [str(row[column]) for column in by] + [format_ci(row, digits)]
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
        better = "<" if lower_is_better else ">"
        head = [arm, *by, "difference (mean [95% CI])", "difference (IQM [95% CI])"]
        head += [f"P({arm} {better} reference) [95% CI]", "seeds", "n"]
        self.lines.extend([f"### {title}", "", "| " + " | ".join(head) + " |", "|" + " --- |" * len(head)])
        for _, row in summary.iterrows():
            cells = [str(row[column]) for column in [arm, *by]]
            cells += [
                format_ci(row, digits, signed=True),
                format_ci(row, digits, "iqm", signed=True),
                format_ci(row, 2, "poi"),
            ]
            self.lines.append("| " + " | ".join([*cells, str(row["n_units"]), str(row["n"])]) + " |")
        self.lines.append("")
