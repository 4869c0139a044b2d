"""The figures and tables of the paper's study, from the run cache (``uav_study.study.run`` calls ``build_figures``)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from sb3_maml.experiments import MarkdownTables, RunCache, read_csv, run_key
from sb3_maml.results import plot_lines
from uav_study.study import ARM_LABELS, CONVERGENCE_LAMBDA, PALETTE, PAPER_STEPS, STYLES, baselines

# The spec values that every run CSV gets as columns where it lacks them.
SPEC_COLUMNS = ("arm", "devices", "noise_dbm", "seed", "shots", "n_tasks", "task", "episodes")


def _load(specs: list[dict], run_dir: Path, suffix: str = ".csv") -> pd.DataFrame:
    return RunCache(run_dir).load(specs, suffix, SPEC_COLUMNS)


RETURN_LABEL = "greedy return per episode (100 steps)"


def _facet_title(keys: dict[str, Any]) -> str:
    """A readable facet title: ``5 devices``, ``noise −90 dBm``, or a panel's own name."""
    names = {"devices": lambda v: f"{v} devices", "noise_dbm": lambda v: f"noise {v:g} dBm"}
    return ", ".join(names.get(key, str)(value) for key, value in keys.items())


def build_figures(
    preset: dict, figures: tuple[str, ...], train: list[dict], adapt: list[dict], run_dir: Path, out: Path
) -> list[Path]:
    written: list[Path] = []
    # The budget figure's runs stand apart: its MetaDQN arms share names with the other figures' arms.
    budget_train = [spec for spec in train if spec.get("figure") == "budget"]
    budget_steps = {f"{run_key(spec)}.pt": spec["total_timesteps"] for spec in budget_train}
    budget_inits = set(budget_steps)
    budget_adapt = [
        spec for spec in adapt if spec.get("init") in budget_inits or (spec["arm"] == "random" and "budget" in figures)
    ]
    train = [spec for spec in train if spec.get("figure") != "budget"]
    adapt = [spec for spec in adapt if spec.get("init") not in budget_inits]
    reference = baselines(preset)
    reference.to_csv(out / "baselines.csv", index=False)
    written.append(out / "baselines.csv")
    facets = dict(
        col="devices",
        row="noise_dbm" if len(preset["noise_dbm"]) > 1 else None,
        facet_title=_facet_title,
        palette=PALETTE,
        styles=STYLES,
        integer_x=True,
    )
    curves = _load(adapt, run_dir)
    if not curves.empty:
        curves["method"] = curves["arm"].map(ARM_LABELS)
    main_shots = preset["shots"][0]

    def save(name: str, frame: pd.DataFrame) -> None:
        frame.to_csv(out / f"{name}.csv", index=False)
        written.append(out / f"{name}.csv")

    if "meta_loss" in figures:
        logs = _load(
            [s for s in train if s["arm"] != "multitask" and s["shots"] == main_shots and s["n_tasks"] == 10],
            run_dir,
            "_log.csv",
        )
        frame = logs.rename(
            columns={"train/meta_epochs": "meta_epoch", "train/meta_loss": "meta_loss", "train/support_loss": "support_loss"}
        )
        frame["method"] = frame["arm"].map(ARM_LABELS)
        frame = frame.reindex(columns=["method", "devices", "noise_dbm", "seed", "meta_epoch", "meta_loss", "support_loss"])
        save("meta_loss", frame)
        written.append(
            plot_lines(
                frame,
                "meta_epoch",
                "meta_loss",
                out / "meta_loss.png",
                **facets,
                strata=None,
                logy=True,
                title="Meta-loss: query TD loss at the adapted weights, mean over the meta-batch",
                xlabel="meta-epoch",
                ylabel="meta-loss (Huber TD loss, log scale)",
            )
        )
    if "meta_train_reward" in figures:
        zero_shot = _load([s for s in train if s["n_tasks"] == 10 and s.get("probe", True)], run_dir)
        # The first MetaDQN arm for every shot count; the multi-task DQN and the grid search's arm (if run) at the main one.
        first = preset["meta_arms"][0]
        others = zero_shot["arm"].isin(["multitask", "searched"]) & (zero_shot["shots"] == main_shots)
        zero_shot = zero_shot[(zero_shot["arm"] == first) | others]
        labels = zero_shot["arm"].map(ARM_LABELS)
        zero_shot["method"] = np.where(
            zero_shot["arm"] == first, labels + ", " + zero_shot["shots"].astype(str) + " shots", labels
        )
        shots_looks = [
            ("#1f77b4", dict(linestyle="-", marker="o")),
            ("#08306b", dict(linestyle=(0, (2, 1)), marker="x")),
            ("#6baed6", dict(linestyle=(0, (6, 2)), marker="p")),
            ("#9ecae1", dict(linestyle=(0, (1, 2)), marker="8")),
        ]
        shot_names = [f"{ARM_LABELS[first]}, {shots} shots" for shots in preset["shots"]]
        shades = {name: shots_looks[i % 4][0] for i, name in enumerate(shot_names)}
        shot_styles = {name: shots_looks[i % 4][1] for i, name in enumerate(shot_names)}
        frame = zero_shot[
            ["method", "devices", "noise_dbm", "shots", "seed", "task", "lam", "meta_epoch", "timesteps", "return"]
        ]
        save("meta_train_reward", frame)
        random0 = curves[
            (curves["arm"] == "random") & (curves["episode"] == 0) & (curves["episodes"] == preset["adapt_episodes"])
        ]
        refs = pd.concat([reference, random0.assign(method="random init")], ignore_index=True)
        # A second row of panels: the first arm's θ minus the random θ it started from (its meta-epoch 0),
        # paired by seed and task, where the lines that lie on the random-init line above come apart.
        keys = ["method", "devices", "noise_dbm", "seed", "task"]
        start = frame[frame["meta_epoch"] == 0].set_index(keys)["return"].rename("start")
        drift = frame[frame["method"].isin(shot_names)].join(start, on=keys)
        drift = drift.assign(**{"return": drift["return"] - drift["start"]})
        short_name = ARM_LABELS[first].removeprefix("MetaDQN ").strip("()")
        measures = ["Greedy return of θ", f"{short_name}: θ minus its random start"]
        several = len(preset["noise_dbm"]) > 1

        def panel(noise: pd.Series, measure: str) -> pd.Series:
            return noise.map(lambda value: f"noise {value:g} dBm: {measure}") if several else pd.Series(measure, noise.index)

        order = [f"noise {n:g} dBm: {m}" if several else m for n in sorted(preset["noise_dbm"]) for m in measures]
        both = pd.concat(
            [
                frame.assign(panel=panel(frame["noise_dbm"], measures[0])),
                drift.assign(panel=panel(drift["noise_dbm"], measures[1])),
            ],
            ignore_index=True,
        )
        both["panel"] = pd.Categorical(both["panel"], categories=order)
        refs = refs.assign(panel=panel(refs["noise_dbm"], measures[0]))
        written.append(
            plot_lines(
                both,
                "meta_epoch",
                "return",
                out / "meta_train_reward.png",
                **{**facets, "row": "panel", "palette": {**shades, **PALETTE}, "styles": {**shot_styles, **STYLES}},
                references=refs,
                title="θ on the 11 test tasks before adaptation, during meta-training\n"
                "(random init: the θ every MetaDQN arm starts from)",
                xlabel="meta-epoch (multi-task DQN: the same environment steps)",
                ylabel=lambda keys: (
                    RETURN_LABEL if str(keys["panel"]).endswith(measures[0]) else "difference in return\n(same seed and task)"
                ),
            )
        )
    if "convergence" in figures:
        frame = curves[curves["episodes"] == preset["convergence_episodes"]]
        # Only the arms meta-trained on all 10 tasks (the task-count runs share these settings where the budgets agree).
        frame = frame[(frame["lam"] == CONVERGENCE_LAMBDA) & (frame["n_tasks"] == 10)]
        frame = frame[
            ["method", "devices", "noise_dbm", "seed", "task", "lam", "episode", "timesteps", "return", "aoi", "power"]
        ]
        save("convergence", frame)
        refs = reference[reference["lam"] == CONVERGENCE_LAMBDA]
        written.append(
            plot_lines(
                frame,
                "episode",
                "return",
                out / "convergence.png",
                **facets,
                references=refs,
                title=f"Adaptation on the λ = 300 test task (evaluated every {preset['convergence_eval_every']} episodes)",
                xlabel="adaptation episodes",
                ylabel=RETURN_LABEL,
            )
        )
    short = (
        curves[(curves["episodes"] == preset["adapt_episodes"]) & (curves["episode"] == preset["adapt_episodes"])]
        if not curves.empty
        else curves
    )
    if "num_tasks" in figures:
        frame = short[short["arm"] == preset["meta_arms"][0]][
            ["method", "devices", "noise_dbm", "seed", "task", "lam", "n_tasks", "return"]
        ]
        save("num_tasks", frame)
        refs = pd.concat([reference, short[short["arm"] == "random"]], ignore_index=True)
        written.append(
            plot_lines(
                frame,
                "n_tasks",
                "return",
                out / "num_tasks.png",
                **facets,
                references=refs,
                title=f"Return after {preset['adapt_episodes']} adaptation episodes, mean over the 11 test tasks",
                xlabel="number of meta-training tasks",
                ylabel=RETURN_LABEL,
            )
        )
    if "aoi_power" in figures:
        # Every evaluation of the short adaptations, for the paired comparison along the way.
        steps = curves[(curves["episodes"] == preset["adapt_episodes"]) & (curves["n_tasks"] == 10)]
        save("adaptation", steps[["method", "devices", "noise_dbm", "seed", "task", "lam", "episode", "return"]])
        learned = short[short["n_tasks"] == 10]
        frame = pd.concat([learned, reference.assign(seed=0)], ignore_index=True)
        frame = frame[["method", "devices", "noise_dbm", "seed", "task", "lam", "return", "aoi", "power"]]
        save("aoi_power", frame)
        panels = {"aoi": "Mean AoI (slots)", "power": "Mean transmit power (mW)"}
        long = frame.assign(power=frame["power"] * 1e3).melt(
            id_vars=["method", "devices", "noise_dbm", "seed", "task", "lam"], value_vars=list(panels), var_name="metric"
        )
        long["panel"] = long["metric"].map(panels) + ", " + long["devices"].astype(str) + " devices"
        order = [f"{name}, {devices} devices" for devices in sorted(preset["devices"]) for name in panels.values()]
        long["panel"] = pd.Categorical(long["panel"], categories=order)
        written.append(
            plot_lines(
                long,
                "lam",
                "value",
                out / "aoi_power.png",
                **{**facets, "col": "panel", "integer_x": False},
                ylabel=lambda keys: str(keys["panel"]).split(",")[0],
                dodge=8.0,
                title=f"After {preset['adapt_episodes']} adaptation episodes on each test task "
                "(points shifted sideways by up to ±28 so that equal values show)",
                xlabel="λ (weight of power in the reward)",
            )
        )
    if "budget" in figures:
        written += _budget_figure(preset, budget_adapt, budget_steps, reference, run_dir, out)
        written += _budget_times(budget_train, run_dir, out)
    written.append(write_tables(preset, out))
    return written


def _budget_figure(
    preset: dict, adapt: list[dict], steps: dict[str, int], reference: pd.DataFrame, run_dir: Path, out: Path
) -> list[Path]:
    """``budget.csv`` and ``budget.png``: return after the adaptation budget, and zero-shot, against meta-training steps."""
    frame = RunCache(run_dir).load(adapt, columns=(*SPEC_COLUMNS, "init"))
    if frame.empty:
        return []
    frame["method"] = frame["arm"].map(ARM_LABELS)
    episodes = preset["adapt_episodes"]
    random = frame[(frame["arm"] == "random") & (frame["episode"] == episodes)]
    learned = frame[frame["arm"] != "random"].copy()
    learned["steps"] = learned["init"].map(steps)
    learned = learned[learned["episode"].isin([0, episodes])]
    learned["measure"] = np.where(learned["episode"] == 0, "zero-shot: θ itself", f"after {episodes} adaptation episodes")
    columns = ["method", "measure", "devices", "noise_dbm", "steps", "seed", "task", "lam", "episode", "return"]
    table = learned[columns].sort_values(["method", "steps", "seed", "task", "episode"])
    # Random init's runs (no meta-training: steps 0) close the CSV, for the tables' pairs; the figure draws them as a line.
    after = f"after {episodes} adaptation episodes"
    unlearned = random.assign(steps=0, measure=after)[columns].sort_values(["seed", "task"])
    pd.concat([table, unlearned], ignore_index=True).to_csv(out / "budget.csv", index=False)
    refs = pd.concat([reference[reference["method"] == "max-age-first"], random], ignore_index=True)
    png = plot_lines(
        table,
        "steps",
        "return",
        out / "budget.png",
        col="measure",
        facet_title=lambda keys: str(keys["measure"]),
        references=refs,
        palette=PALETTE,
        styles=STYLES,
        logx=True,
        title=f"Return on the 11 test tasks against meta-training steps (paper: {PAPER_STEPS:,}); lines: random init after "
        f"{episodes} episodes, max-age-first",
        xlabel="meta-training environment steps (log scale)",
        ylabel=RETURN_LABEL,
    )
    return [out / "budget.csv", png]


def _budget_times(train: list[dict], run_dir: Path, out: Path) -> list[Path]:
    """
    ``budget_times.csv``: the wall-clock seconds of each MetaDQN training run of the budget figure, from
    the last ``time/time_elapsed`` of its log (SB3's logger, on the worker that ran it). The multi-task
    DQN's runs keep no log (their batched job trains several in lockstep), so they are not in it; a run
    that was resumed from a checkpoint has the time since its resume only.
    """
    meta = [spec for spec in train if spec["arm"] != "multitask"]
    logs = RunCache(run_dir).load(meta, "_log.csv", columns=("arm", "seed", "total_timesteps"))
    if logs.empty:
        return []
    runs = logs.groupby(["arm", "total_timesteps", "seed"], as_index=False)["time/time_elapsed"].last()
    frame = pd.DataFrame(
        {"method": runs["arm"].map(ARM_LABELS), "steps": runs["total_timesteps"], "seed": runs["seed"],
         "seconds": runs["time/time_elapsed"].astype(float)}
    ).sort_values(["method", "steps", "seed"])  # fmt: skip
    frame.to_csv(out / "budget_times.csv", index=False)
    return [out / "budget_times.csv"]


def _episodes_to_final(curve: pd.DataFrame, tolerance: float = 0.05) -> float:
    """First evaluated episode whose greedy return is within ``tolerance`` of the curve's final return."""
    final = curve["return"].iloc[-1]
    close = curve[curve["return"] >= final - tolerance * abs(final)]
    return float(close["episode"].iloc[0])


INTERVALS = (
    "Intervals: 95%, Student's t interval over seeds, a seed's value being its mean over all of its tasks "
    "(one θ per seed serves every task, so the seeds are the independent draws and the tasks are held fixed; "
    "`sb3_maml.results`); p: the paired t-test of the same seed means. IQM: rliable's interquartile mean of the "
    "seed × task values. P(A > B): rliable's probability of improvement, the chance that a random seed of A beats "
    "a random seed of B on a task, averaged over tasks. IQM and P(A > B) are points: no interval of theirs holds "
    "its level at a few seeds. A value marked (1 seed) comes from one deterministic run and has no interval."
)


def write_tables(preset: dict, out: Path) -> Path:
    """The per-claim tables of docs/results.md from the figure CSVs, with intervals that resample seeds."""
    lines = [
        f"<!-- written by examples/reproduce_paper.py from the CSVs in this folder; preset: {preset} -->",
        "",
        INTERVALS,
        "",
    ]
    tables = MarkdownTables(lines)
    setup = ["method", "devices", "noise_dbm"]
    if (out / "convergence.csv").exists():
        frame = read_csv(out / "convergence.csv")
        speed = [
            {"method": method, "devices": devices, "noise_dbm": noise, "seed": seed, "episodes": _episodes_to_final(group)}
            for (method, devices, noise, seed), group in frame.groupby(["method", "devices", "noise_dbm", "seed"])
        ]
        every = preset["convergence_eval_every"]
        tables.table(
            pd.DataFrame(speed),
            setup,
            "episodes",
            "Claim 1: adaptation episodes until the greedy return is within 5% of its final value (λ = 300); "
            f"evaluated every {every} episodes, so each seed's value is a multiple of {every}",
            strata=None,
        )
        last = frame[frame["episode"] == frame["episode"].max()]
        tables.table(last, setup, "return", f"Claim 1: return after {int(frame['episode'].max())} episodes (λ = 300)")
        for episode in sorted({0, preset["adapt_episodes"], 100} & set(frame["episode"])):
            tables.table(frame[frame["episode"] == episode], setup, "return", f"Return after {episode} episodes (λ = 300)")
    if (out / "aoi_power.csv").exists():
        frame = read_csv(out / "aoi_power.csv")
        episodes = preset["adapt_episodes"]
        tables.table(frame, setup, "return", f"Claim 2: return after {episodes} adaptation episodes, 11 test tasks", iqm=True)
        learned = frame[frame["method"].isin(ARM_LABELS.values())]
        for reference in (ARM_LABELS["multitask"], ARM_LABELS["random"]):
            tables.paired(
                learned,
                reference,
                ["devices", "noise_dbm"],
                f"Return after {episodes} episodes minus {reference}'s, paired by seed and task (reference: {reference})",
            )
        frame = frame.assign(power=frame["power"] * 1e3)
        tables.table(frame, setup, "aoi", f"Claim 4: mean AoI (slots) after {episodes} episodes, 11 test tasks", 2, iqm=True)
        tables.table(frame, setup, "power", f"Claim 4: mean power (mW) after {episodes} episodes, 11 test tasks", 2, iqm=True)
        for metric, label in (("aoi", "AoI (slots)"), ("power", "power (mW)")):
            tables.paired(
                frame[frame["method"].isin(ARM_LABELS.values())],
                ARM_LABELS["random"],
                ["devices", "noise_dbm"],
                f"Claim 4: {label} after {episodes} episodes minus {ARM_LABELS['random']}'s, 11 test tasks, paired by seed "
                "and task (lower is better)",
                2,
                value=metric,
                lower_is_better=True,
            )
        for metric, digits, label in (("return", 0, "return"), ("aoi", 2, "AoI (slots)"), ("power", 2, "power (mW)")):
            tables.table(frame, [*setup, "lam"], metric, f"Claim 4: {label} per λ", digits, label=label)
        per_lam = ["devices", "noise_dbm", "lam"]
        tables.paired(
            learned,
            ARM_LABELS["multitask"],
            per_lam,
            f"Return after {episodes} episodes minus multi-task DQN's per λ, paired by seed "
            f"({_count(learned.groupby(['method', *per_lam])['seed'].nunique(), 'pair')} each)",
            0,
        )
    if (out / "adaptation.csv").exists():
        frame = read_csv(out / "adaptation.csv")
        reference = ARM_LABELS["multitask"]
        tables.paired(
            frame,
            reference,
            ["devices", "noise_dbm", "episode"],
            f"Return minus {reference}'s after each number of adaptation episodes, 11 test tasks, paired by seed and task",
        )
    if (out / "meta_train_reward.csv").exists():
        frame = read_csv(out / "meta_train_reward.csv")
        epochs = sorted({0, preset["meta_epochs"] // 2, preset["meta_epochs"]} & set(frame["meta_epoch"]))
        tables.table(
            frame[frame["meta_epoch"].isin(epochs)],
            [*setup, "meta_epoch"],
            "return",
            "Greedy return of θ on the 11 test tasks before adaptation, during meta-training "
            "(at meta-epoch 0 every MetaDQN arm is the random initialisation)",
        )
        # θ against its own start (the random initialisation), for the arms that start at meta-epoch 0.
        starts = set(frame.loc[frame["meta_epoch"] == 0, "method"])
        moved = frame[frame["method"].isin(starts) & frame["meta_epoch"].isin(epochs)]
        tables.paired(
            moved,
            0,
            ["method", "devices", "noise_dbm"],
            "Greedy return of θ on the 11 test tasks before adaptation minus that at meta-epoch 0 (the random "
            "initialisation), paired by seed and task",
            arm="meta_epoch",
        )
    if (out / "num_tasks.csv").exists():
        frame = read_csv(out / "num_tasks.csv")
        tables.table(
            frame,
            [*setup, "n_tasks"],
            "return",
            f"Claim 3: return after {preset['adapt_episodes']} adaptation episodes vs the number of training tasks",
        )
        # The same arm with n tasks, paired by seed and task with the fewest tasks and with random init.
        counts = frame.assign(method=frame["method"] + ", " + frame["n_tasks"].astype(str) + " tasks")
        fewest = f"{frame['method'].iloc[0]}, {frame['n_tasks'].min()} tasks"
        tables.paired(
            counts, fewest, ["devices", "noise_dbm"], f"Claim 3: return minus that with {frame['n_tasks'].min()} tasks"
        )
        if (out / "aoi_power.csv").exists():
            random = read_csv(out / "aoi_power.csv")
            random = random[random["method"] == ARM_LABELS["random"]]
            tables.paired(
                pd.concat([counts, random], ignore_index=True),
                ARM_LABELS["random"],
                ["devices", "noise_dbm"],
                f"Claim 3: return minus {ARM_LABELS['random']}'s, paired by seed and task",
            )
    if (out / "budget.csv").exists():
        _budget_tables(tables, read_csv(out / "budget.csv"), preset)
    if (out / "budget_times.csv").exists():
        _budget_times_table(tables, read_csv(out / "budget_times.csv"))
    path = out / "tables.md"
    path.write_text("\n".join(lines))
    return path


def _count(counts: pd.Series, noun: str) -> str:
    """``"5 pairs"``, or ``"2 to 5 pairs"`` where the groups differ."""
    low, high = int(counts.min()), int(counts.max())
    number = f"{low}" if low == high else f"{low} to {high}"
    return f"{number} {noun}" + ("" if high == 1 else "s")


def _budget_tables(tables: MarkdownTables, frame: pd.DataFrame, preset: dict) -> None:
    """The budget figure's tables: each arm's return per budget, and its paired differences to the references."""
    random_label = ARM_LABELS["random"]
    learned, random = frame[frame["method"] != random_label], frame[frame["method"] == random_label]
    tables.table(
        learned, ["method", "measure", "steps"], "return",
        "Budget: return on the 11 test tasks by meta-training steps (zero-shot, and after "
        f"{preset['adapt_episodes']} adaptation episodes)", iqm=True,
    )  # fmt: skip
    tables.table(random, ["method", "measure"], "return", "Budget: random init on the same tasks", iqm=True)
    tables.paired(
        learned, ARM_LABELS["multitask"], ["measure", "steps"],
        "Budget: return minus the multi-task DQN's with the same steps, paired by seed and task",
    )  # fmt: skip
    # Against random init: each budget's runs beside random init's runs of the same seeds.
    after = learned[learned["measure"] == random["measure"].iloc[0]] if len(random) else learned.iloc[:0]
    pairs = [
        pd.concat([group, random[random["seed"].isin(set(group["seed"]))].assign(steps=steps)])
        for steps, group in after.groupby("steps")
    ]
    if pairs:
        tables.paired(
            pd.concat(pairs, ignore_index=True), random_label, ["measure", "steps"],
            f"Budget: return minus {random_label}'s after the same adaptation, paired by seed and task",
        )  # fmt: skip


def _budget_times_table(tables: MarkdownTables, frame: pd.DataFrame) -> None:
    """Minutes of one MetaDQN training run per budget, on the one worker that ran it (``budget_times.csv``)."""
    title = "Budget: wall clock of one MetaDQN training run on its worker (minutes, from its log's time/time_elapsed)"
    lines = [f"### {title}", "", "| method | steps | runs | mean | min | max |", "| --- | ---: | ---: | ---: | ---: | ---: |"]
    for (method, steps), group in frame.groupby(["method", "steps"], sort=True):
        minutes = group["seconds"] / 60
        lines.append(
            f"| {method} | {int(steps):,} | {len(group)} | {minutes.mean():.1f} | {minutes.min():.1f} | {minutes.max():.1f} |"
        )
    tables.lines.extend([*lines, ""])
