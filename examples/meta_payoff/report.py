"""The payoff study's CSV, tables and figure, from the run cache."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pandas as pd

from meta_payoff.study import ARMS, arm_label
from sb3_maml.experiments import MarkdownTables, RunCache
from sb3_maml.results import LINE_STYLES, plot_lines

SPEC_COLUMNS = ("family", "arm", "trial", "devices", "noise_dbm", "seed", "task")
SETUP = ["family", "setup"]


def _setup_name(row: pd.Series) -> str:
    if row["family"] == "uav":
        return f"UAV, {int(row['devices'])} devices, {row['noise_dbm']:g} dBm"
    return "point navigation"


def curves(adapt: list[dict], run_dir: Path) -> pd.DataFrame:
    """Every evaluation of every adaptation run, one row each, with ``method`` and ``setup`` columns."""
    frame = RunCache(run_dir).load(adapt, columns=SPEC_COLUMNS)
    if frame.empty:
        return frame
    trials = frame["trial"] if "trial" in frame.columns else pd.Series(None, index=frame.index)
    frame["method"] = [arm_label(arm, trial) for arm, trial in zip(frame["arm"], trials, strict=True)]
    frame = frame[(frame["arm"] != "specialist") | (frame["episode"] == 0)].copy()  # a specialist is read, not adapted
    frame["setup"] = frame.apply(_setup_name, axis=1)
    keep = ["method", *SETUP, "seed", "task", "episode", "timesteps", "return"]
    extra = [name for name in ("lam", "goal_x", "goal_y", "aoi", "power", "distance") if name in frame.columns]
    return frame[keep + extra]


def _witnesses(frame: pd.DataFrame, preset: dict[str, Any]) -> list[str]:
    """
    The headroom's two witnesses against the multi-task DQN, on the specialists' seeds and tasks: the
    task-aware DQN after k episodes, and the specialists (trained on the test task alone, read without
    adaptation, so the same value at every k), each paired by seed and task.
    """
    specialists = frame[frame["method"] == ARMS["specialist"]]
    if specialists.empty:
        return []
    pairs = set(zip(specialists["setup"], specialists["seed"], specialists["task"], strict=True))
    on_pairs = frame[[key in pairs for key in zip(frame["setup"], frame["seed"], frame["task"], strict=True)]]
    references = on_pairs[on_pairs["method"] == ARMS["multitask"]]
    aware = on_pairs[on_pairs["method"] == ARMS["taskaware"]]
    # A specialist's one greedy return stands at every k.
    keys = ["setup", "seed", "task"]
    every_k = specialists.drop(columns="episode").merge(references[[*keys, "episode"]], on=keys)
    spread = pd.concat([every_k, aware, references], ignore_index=True)
    tables = MarkdownTables()
    seeds = preset["specialists"]["seeds"]
    tables.paired(
        spread, ARMS["multitask"], [*SETUP, "episode"],
        f"The headroom's two witnesses minus {ARMS['multitask']} after k episodes, on the specialists' {seeds} "
        f"seed{'s' if seeds != 1 else ''} and tasks (the specialists trained on the test task alone with the same "
        f"{preset['budget']:,} steps, read without adaptation), paired by seed and task",
    )  # fmt: skip
    return tables.lines


def build(preset: dict[str, Any], adapt: list[dict], run_dir: Path, out: Path) -> list[Path]:
    """Write ``payoff.csv``, ``payoff.md`` (tables) and ``payoff.png`` (return against k) into ``out``."""
    frame = curves(adapt, run_dir)
    written = []
    path = out / "payoff.csv"
    frame.to_csv(path, index=False)
    written.append(path)
    lines = [
        f"<!-- written by examples/measure_payoff.py from payoff.csv; preset: {preset} -->",
        "",
        "Intervals: 95%, Student's t interval over seeds, a seed's value being its mean over its test tasks "
        "(`sb3_maml.results`); paired differences pair runs by seed and task. IQM and P(better) are points.",
        "",
    ]
    tables = MarkdownTables(lines)
    tables.table(frame, ["method", *SETUP, "episode"], "return", "Greedy return after k adaptation episodes, test tasks")
    reference = ARMS["multitask"]
    for arm in ("paper", "searched", "taskaware", "random"):
        pair = frame[frame["method"].isin([ARMS[arm], reference])]
        if ARMS[arm] in set(pair["method"]):
            tables.paired(
                pair, reference, [*SETUP, "episode"],
                f"{ARMS[arm]} minus {reference} after k episodes, paired by seed and task",
            )  # fmt: skip
    lines += _witnesses(frame, preset)
    random = frame[frame["method"].isin([ARMS["random"], *(ARMS[a] for a in ("paper", "searched"))])]
    tables.paired(
        random, ARMS["random"], [*SETUP, "episode"], "MetaDQN minus random init after k episodes, paired by seed and task"
    )
    variants = sorted(set(frame["method"]) - set(ARMS.values()))
    if variants:
        # The Optuna search's other variants, in the set-ups the search ran, against the same references.
        tried = frame[frame["method"].isin(variants)]
        for reference in (ARMS["multitask"], ARMS["random"], ARMS["searched"]):
            pair = pd.concat([tried, frame[(frame["method"] == reference) & frame["setup"].isin(set(tried["setup"]))]])
            tables.paired(
                pair, reference, [*SETUP, "episode"],
                f"The Optuna search's variants minus {reference} after k episodes, paired by seed and task",
            )  # fmt: skip
        frame = frame[~frame["method"].isin(variants)]  # the figure shows the five arms only
    specialists = frame[frame["method"] == ARMS["specialist"]]
    frame = frame[frame["method"] != ARMS["specialist"]]  # the figure draws their mean as a line
    path = out / "payoff.md"
    path.write_text("\n".join(lines))
    written.append(path)
    styles = dict(zip(ARMS.values(), LINE_STYLES, strict=False))
    written.append(
        plot_lines(
            frame,
            "episode",
            "return",
            out / "payoff.png",
            col="setup",
            facet_title=lambda keys: str(keys["setup"]),
            styles=styles,
            title="Greedy return on the test tasks after k adaptation episodes",
            xlabel="adaptation episodes k",
            ylabel="greedy return per episode",
            references=specialists,
        )
    )
    return written
