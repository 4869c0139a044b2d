"""
The search of MetaDQN's meta-training settings on held-out training tasks (``search_hyperparams.py``).

Three of the ten training tasks (λ = 300, 600, 900) are held out for validation; every
configuration is meta-trained on the other seven, then adapted with the paper's DQN settings for
the short adaptation budget on each validation task, and scored by its greedy return there. The
test tasks are never touched: no configuration is evaluated on them, so choosing the best one uses
the training tasks only. The grid crosses

- the inner optimizer (SGD, as the paper, or Adam, as every adaptation uses), at α = 1e-4;
- the meta learning rate β of the Adam meta optimizer (1e-4 as the paper, 1e-3, 1e-2);
- where meta-training starts: θ's random initialisation, or θ pre-trained as a multi-task DQN for
  half of the environment-step budget (meta-training then gets the other half).

Every configuration uses the same number of environment steps as one ``docs`` meta-training run.
The multi-task DQN with that whole budget and the random initialisation are scored on the same
validation tasks for reference.
"""

from __future__ import annotations

import itertools
import json
import time
from pathlib import Path
from typing import Any

import pandas as pd

from sb3_maml.experiments import Backend, RunCache, run_key, run_study
from sb3_maml.results import format_ci, summarize
from uav_aoi_env import paper_tasks
from uav_study.report import SPEC_COLUMNS
from uav_study.study import UavStudy, learners_field, with_warm_start

VALIDATION_TASKS = (2, 5, 8)  # indices into the training split: λ = 300, 600, 900
GRID: dict[str, tuple[Any, ...]] = dict(
    inner_optimizer=("sgd", "adam"),
    beta=(1e-4, 1e-3, 1e-2),
    warm_start=(0.0, 0.5),
)
# ``learners`` as in ``uav_study.study.PRESETS``.
PRESETS: dict[str, dict[str, Any]] = {
    # The docs preset's budgets: 20 meta-epochs of 6 tasks x (5 support + 1 query) episodes = 72,000 steps.
    "docs": dict(devices=5, noise_dbm=-90.0, seeds=3, meta_epochs=20, shots=5, query_episodes=1, adapt_episodes=30,
                 eval_every=10, eval_episodes=5),
    # CI's smoke test of the same code.
    "smoke": dict(devices=5, noise_dbm=-90.0, seeds=1, meta_epochs=2, shots=1, query_episodes=1, adapt_episodes=2,
                  eval_every=1, eval_episodes=1, grid=dict(inner_optimizer=("sgd",), beta=(1e-4, 1e-2),
                  warm_start=(0.0, 0.5))),
}  # fmt: skip


def configurations(grid: dict[str, tuple[Any, ...]] | None = None) -> list[dict[str, Any]]:
    """Every point of ``grid`` (default ``GRID``) as a named configuration."""
    grid = GRID if grid is None else grid
    points = []
    for inner, beta, warm in itertools.product(grid["inner_optimizer"], grid["beta"], grid["warm_start"]):
        start = "multi-task θ" if warm else "random θ"
        name = f"FOMAML, {inner} inner, β={beta:g}, from {start}"
        meta = dict(meta_algorithm="fomaml", inner_optimizer=inner, learning_rate=beta)
        points.append(dict(name=name, meta=meta, warm_start=warm))
    return points


def plan(preset: dict[str, Any]) -> tuple[list[dict], list[dict], dict[str, str]]:
    """The training and validation-adaptation specs, and the configuration name of each adaptation spec."""
    fit_tasks = [index for index in range(10) if index not in VALIDATION_TASKS]
    train: dict[str, dict] = {}
    adapt: dict[str, dict] = {}
    names: dict[str, str] = {}
    for seed in range(preset["seeds"]):
        common = dict(
            kind="train", devices=preset["devices"], noise_dbm=preset["noise_dbm"], seed=seed, shots=preset["shots"],
            n_tasks=len(fit_tasks), train_tasks=fit_tasks, meta_epochs=preset["meta_epochs"],
            query_episodes=preset["query_episodes"], checkpoint_every=preset["meta_epochs"],
            eval_episodes=preset["eval_episodes"], probe=False, **learners_field(preset),
        )  # fmt: skip
        inits: dict[str, dict | None] = {"multi-task DQN": dict(common, arm="multitask"), "random init": None}
        for config in configurations(preset.get("grid")):
            spec = dict(common, arm="search", config={k: config[k] for k in ("meta", "warm_start")})
            if config["warm_start"]:
                pre, spec = with_warm_start(spec, config["warm_start"])
                train[run_key(pre)] = pre
            inits[config["name"]] = spec
        for name, init in inits.items():
            if init is not None:
                train[run_key(init)] = init
            for task in VALIDATION_TASKS:
                spec = dict(
                    kind="adapt", arm="search", devices=preset["devices"], noise_dbm=preset["noise_dbm"], seed=seed,
                    **learners_field(preset),
                    split="train", task=task, n_tasks=len(fit_tasks), init=None if init is None else f"{run_key(init)}.pt",
                    episodes=preset["adapt_episodes"], eval_every=preset["eval_every"],
                    eval_episodes=preset["eval_episodes"],
                )  # fmt: skip
                adapt[run_key(spec)] = spec
                names[run_key(spec)] = name
    return list(train.values()), list(adapt.values()), names


def report(preset: dict[str, Any], adapt: list[dict], names: dict[str, str], run_dir: Path, out: Path) -> dict[str, Any]:
    """Write search.csv, search.md and best.json; return the best configuration."""
    frames = []
    for spec in adapt:
        frame = RunCache(run_dir).load([spec], columns=SPEC_COLUMNS)
        frame["config"] = names[run_key(spec)]
        frames.append(frame)
    curves = pd.concat(frames, ignore_index=True)
    curves = curves[["config", "devices", "noise_dbm", "seed", "task", "lam", "episode", "return", "aoi", "power"]]
    curves.to_csv(out / "search.csv", index=False)
    # Seeds are the resampling unit (one θ per seed serves its 3 validation tasks), tasks the strata.
    at = {episode: summarize(curves[curves["episode"] == episode], ["config"], "return").set_index("config")
          for episode in sorted({0, preset["eval_every"], preset["adapt_episodes"]})}  # fmt: skip
    final = at[preset["adapt_episodes"]].sort_values("mean", ascending=False).reset_index()
    candidates = {config["name"]: config for config in configurations(preset.get("grid"))}
    best_name = next(name for name in final["config"] if name in candidates)
    episodes = preset["adapt_episodes"]
    earlier = [episode for episode in at if episode != episodes]
    lines = [
        f"<!-- written by examples/search_hyperparams.py; preset: {preset} -->",
        "",
        f"Validation: held-out training tasks {[paper_tasks(preset['devices'], 'train')[i].lam for i in VALIDATION_TASKS]}"
        f" (λ), {preset['seeds']} seeds; the test tasks are not used. Ranked by the mean return after {episodes} "
        "episodes (the rule fixed before the run). Intervals: 95%, Student's t interval over seeds, a seed's value "
        f"being its mean over its validation tasks (`sb3_maml.results.summarize`); with {preset['seeds']} seeds they "
        "are wide. IQM: rliable's interquartile mean of the seed × task values (a point).",
        "",
        f"| rank | configuration | return after {episodes} episodes (mean [95% CI]) | IQM after {episodes} | "
        + " | ".join(f"return after {episode} episodes" for episode in earlier)
        + " | seeds | n |",
        "| ---: | --- | ---: | ---: | " + "---: | " * len(earlier) + "---: | ---: |",
    ]
    for rank, row in final.iterrows():
        marker = " **(chosen)**" if row["config"] == best_name else ""
        cells = [format_ci(row, 0), format_ci(row, 0, "iqm")]
        cells += [format_ci(at[episode].loc[row["config"]], 0) for episode in earlier]
        lines.append(f"| {rank + 1} | {row['config']}{marker} | " + " | ".join(cells) + f" | {row['n_units']} | {row['n']} |")
    (out / "search.md").write_text("\n".join(lines) + "\n")
    best = {k: candidates[best_name][k] for k in ("name", "meta", "warm_start")}
    (out / "best.json").write_text(json.dumps(best, indent=2) + "\n")
    return best


def run(preset: dict[str, Any], out: Path, backend: Backend, workers: int, name: str = "") -> dict[str, Any]:
    """Run the search (skipping cached runs) and write search.csv, search.md and best.json into ``out``."""
    run_dir = out / "runs"
    run_dir.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    print(f"preset {name}: {preset}")
    train, adapt, names = plan(preset)
    run_study(UavStudy(), train, adapt, run_dir, backend, workers=workers)
    best = report(preset, adapt, names, run_dir, out)
    print(f"done in {(time.perf_counter() - start) / 60:.1f} min; best on the validation tasks: {best['name']}")
    for file in ("search.csv", "search.md", "best.json"):
        print(f"  {out / file}")
    return best
