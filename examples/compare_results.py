"""
The headline figures of two runs of the reproduction side by side (for example lone SB3 learners
against batched ones), each with its 95% interval over seeds.

    python examples/compare_results.py docs/benchmark/lone-vs-batched/sb3 docs/benchmark/lone-vs-batched/batched \
        --out docs/benchmark/lone-vs-batched/comparison.md

Reads the figure CSVs that ``reproduce_paper.py`` wrote into both folders: the return of every arm
after the short adaptation budget (``aoi_power.csv``), its paired difference to the multi-task DQN
and to random init, the return after 200 episodes on λ = 300 (``convergence.csv``) and the mean AoI
and power. Two runs agree where each figure's intervals overlap. Below that, run by run: every
evaluation of both runs (``adaptation.csv``, ``convergence.csv``, ``meta_train_reward.csv``,
``aoi_power.csv``), paired by arm, seed, task and episode, with how many returns are identical and
the largest difference, per figure and arm.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import pandas as pd

from sb3_maml.experiments import read_csv
from sb3_maml.experiments.arguments import writable_file
from sb3_maml.experiments.tables import split_constant
from sb3_maml.results import format_ci, paired_difference, summarize

SETUP = ["devices", "noise_dbm"]


def _row(figure: str, summary: pd.Series, value: str) -> dict:
    return dict(figure=figure, method=summary["method"], **{k: summary[k] for k in SETUP}, value=value)


def figures(folder: Path) -> pd.DataFrame:
    """The headline figures of one run: one row per (figure, method, set-up), with the formatted estimate."""
    rows = []
    short = read_csv(folder / "aoi_power.csv")
    learned = short[~short["method"].isin(["max-age-first", "round-robin"])]
    measures = [("return after the short budget", "return", 0, 1.0), ("mean AoI (slots)", "aoi", 2, 1.0),
                ("mean power (mW)", "power", 2, 1e3)]  # fmt: skip
    for name, value, digits, scale in measures:
        summary = summarize(learned.assign(**{value: learned[value] * scale}), ["method", *SETUP], value)
        rows += [
            dict(figure=name, method=r["method"], **{k: r[k] for k in SETUP}, value=format_ci(r, digits))
            for _, r in summary.iterrows()
        ]
    for reference in ("multi-task DQN", "random init"):
        paired = paired_difference(learned, reference, SETUP)
        rows += [_row(f"minus {reference}, paired", r, format_ci(r, 0, signed=True)) for _, r in paired.iterrows()]
    convergence = read_csv(folder / "convergence.csv")
    last = convergence[convergence["episode"] == convergence["episode"].max()]
    summary = summarize(last, ["method", *SETUP], "return", strata=None)
    name = f"return after {int(convergence['episode'].max())} episodes (λ = 300)"
    rows += [_row(name, r, format_ci(r, 0)) for _, r in summary.iterrows()]
    return pd.DataFrame(rows)


RUN_FIGURES = ("adaptation", "convergence", "meta_train_reward", "aoi_power")
VALUES = ("return", "aoi", "power", "timesteps")


def agreement(first: Path, second: Path) -> pd.DataFrame:
    """Per figure and arm: evaluations paired across the two runs, how many returns are identical, the largest difference."""
    rows = []
    for name in RUN_FIGURES:
        if not ((first / f"{name}.csv").exists() and (second / f"{name}.csv").exists()):
            continue
        a, b = read_csv(first / f"{name}.csv"), read_csv(second / f"{name}.csv")
        keys = [column for column in a.columns if column not in VALUES]
        both = a.merge(b, on=keys, suffixes=("_first", "_second"), how="inner", validate="one_to_one")
        for method, group in both.groupby("method", sort=True):
            gap = (group["return_first"] - group["return_second"]).abs()
            rows.append(dict(figure=f"{name}.csv", method=method, paired=len(group), identical=int((gap == 0).sum()),
                             largest=float(gap.max())))  # fmt: skip
    return pd.DataFrame(rows)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("first", type=Path, help="the output folder of one run of reproduce_paper.py")
    parser.add_argument("second", type=Path, help="the output folder of another run")
    parser.add_argument("--out", type=writable_file, required=True, help="the markdown file to write")
    args = parser.parse_args()
    for name in ("first", "second"):
        if not getattr(args, name).is_dir():
            parser.error(f"argument {name}: must be an output folder of reproduce_paper.py, got {str(getattr(args, name))!r}")
    keys = ["figure", "method", *SETUP]
    table = figures(args.first).merge(figures(args.second), on=keys, suffixes=("_first", "_second"), how="outer")
    table["noise_dbm"] = table["noise_dbm"].map(lambda value: f"{value:g}")
    shown, note = split_constant(table, SETUP)
    names = {"devices": "devices", "noise_dbm": "noise (dBm)"}
    lines = [f"<!-- written by examples/compare_results.py {args.first} {args.second} -->", ""]
    lines += [note, ""] if note else []
    lines += [
        "| " + " | ".join(["figure", "method", *(names[c] for c in shown), f"`{args.first}`", f"`{args.second}`"]) + " |",
        "| " + " | ".join(["---", "---", *("---:" for _ in shown), "---", "---"]) + " |",
    ]
    for _, row in table.iterrows():
        cells = [row["figure"], row["method"], *(row[column] for column in shown), row["value_first"], row["value_second"]]
        lines.append("| " + " | ".join(str(cell) for cell in cells) + " |")
    runs = agreement(args.first, args.second)
    if not runs.empty:
        lines += [
            "",
            "Run by run: every greedy evaluation of the two runs, paired by arm, seed, task and episode.",
            "",
            "| figure | method | evaluations paired | identical returns | largest difference |",
            "| --- | --- | ---: | ---: | ---: |",
        ]
        for _, row in runs.iterrows():
            lines.append(
                f"| {row['figure']} | {row['method']} | {row['paired']} | {row['identical']} | {row['largest']:.2f} |"
            )
        total, same = int(runs["paired"].sum()), int(runs["identical"].sum())
        lines += ["", f"All: {same} of {total} evaluations identical ({100 * same / total:.0f}%)."]
    args.out.write_text("\n".join(lines) + "\n")
    print(args.out.read_text())


if __name__ == "__main__":
    main()
