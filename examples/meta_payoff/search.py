"""
The search for MetaDQN's meta-training settings, on held-out training tasks only (``search_meta.py``).

Every trial meta-trains θ on a family's ``fit`` tasks with the measurement's budget, then adapts it
with the family's plain DQN settings on every ``validation`` task, and scores it by the mean greedy
return after ``k_score`` adaptation episodes (over seeds and validation tasks). The test tasks are
never touched. Optuna's TPE sampler proposes the settings and its median pruner stops a trial whose
adaptation curve, at an evaluated k, falls below the median of earlier trials at that k, the way
RL Zoo tunes. Trials live in a journal file, so that a study resumes where it stopped and several
worker processes (or machines sharing the file) can work on it at once.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import optuna
import pandas as pd
import torch as th

from meta_payoff.study import PayoffStudy, setups
from sb3_maml import make_dqn
from sb3_maml.evaluation import batched_adaptation_curves
from sb3_maml.experiments import Job, RunCache, run_job, run_key
from sb3_maml.results import format_ci, paired_difference

PRESETS: dict[str, dict[str, Any]] = {
    # CI's smoke test: two trials of tiny budgets.
    "smoke": dict(seeds=1, budget=1_200, eval_at=[0, 1, 2], k_score=2, eval_episodes=1, trials=2, startup_trials=1,
                  uav=dict(devices=[5], noise_dbm=[-90.0])),
    # The docs search: the measurement's budget, 2 seeds per trial, 20 finished trials (10 random, then TPE).
    "docs": dict(seeds=2, budget=72_000, eval_at=[0, 1, 3, 5, 10], k_score=10, eval_episodes=5, trials=20,
                 startup_trials=10, uav=dict(devices=[5], noise_dbm=[-90.0])),
}  # fmt: skip


def sample_config(trial: optuna.Trial) -> tuple[dict[str, Any], int]:
    """A trial's MetaDQN settings (on top of the family's DQN settings) and its shot count."""
    inner_loop = trial.suggest_categorical("inner_loop", ["paper", "adaptation"])
    config: dict[str, Any] = dict(
        inner_loop=inner_loop,
        meta_algorithm=trial.suggest_categorical("meta_algorithm", ["fomaml", "reptile"]),
        learning_rate=trial.suggest_float("beta", 1e-5, 1e-2, log=True),
        meta_gradient_steps=trial.suggest_categorical("meta_gradient_steps", [1, 4, 16]),
        warm_start=trial.suggest_categorical("warm_start", [0.0, 0.25, 0.5, 0.75]),
    )
    if config["meta_gradient_steps"] > 1:
        config["query_batch_size"] = 64  # each meta-step on its own minibatch of query transitions
    if inner_loop == "paper":
        config["inner_optimizer"] = trial.suggest_categorical("inner_optimizer", ["sgd", "adam"])
    shots = trial.suggest_categorical("shots", [1, 2, 5])
    return config, int(shots)


def trial_specs(preset: dict[str, Any], family: str, config: dict[str, Any], shots: int) -> tuple[list[dict], list[dict]]:
    """The training runs of a trial (one per seed and set-up) and its validation adaptations."""
    study = PayoffStudy()
    train, adapt = [], []
    for setup in setups(preset, family):
        for seed in range(preset["seeds"]):
            common = dict(family=family, **setup, seed=seed, learners="batched")
            spec = dict(common, kind="train", arm="searched", config=config, split="fit", total_timesteps=preset["budget"],
                        shots=shots, query_episodes=1, eval_episodes=preset["eval_episodes"], probe=False)  # fmt: skip
            train.append(spec)
            for task in range(len(study._tasks(dict(common, split="validation")))):
                adapt.append(dict(common, kind="adapt", arm="searched", split="validation", task=task,
                                  init=f"{run_key(spec)}.pt", episodes=preset["k_score"], eval_at=preset["eval_at"],
                                  eval_episodes=preset["eval_episodes"]))  # fmt: skip
    return train, adapt


# The references' meta-epoch (5 + 1 episodes), as the measurement's multi-task DQN: the unit of its log.
REFERENCE_SHOTS = 5


def reference_specs(preset: dict[str, Any], family: str) -> tuple[list[dict], list[dict]]:
    """
    The references every trial is screened against, on the same validation tasks and seeds: the
    multi-task DQN trained on the ``fit`` tasks with the trials' budget, and random init, each
    adapted on every validation task as the trials are.
    """
    study = PayoffStudy()
    train, adapt = [], []
    for setup in setups(preset, family):
        for seed in range(preset["seeds"]):
            common = dict(family=family, **setup, seed=seed, learners="batched")
            spec = dict(common, kind="train", arm="multitask", split="fit", total_timesteps=preset["budget"],
                        shots=REFERENCE_SHOTS, query_episodes=1, eval_episodes=preset["eval_episodes"],
                        probe=False)  # fmt: skip
            train.append(spec)
            for arm, init in (("multitask", f"{run_key(spec)}.pt"), ("random", None)):
                for task in range(len(study._tasks(dict(common, split="validation")))):
                    adapt.append(dict(common, kind="adapt", arm=arm, split="validation", task=task, init=init,
                                      episodes=preset["k_score"], eval_at=preset["eval_at"],
                                      eval_episodes=preset["eval_episodes"]))  # fmt: skip
    return train, adapt


def objective(trial: optuna.Trial, preset: dict[str, Any], family: str, run_dir: Path) -> float:
    """Meta-train a trial's settings, adapt on the validation tasks, report each k to the pruner."""
    th.set_num_threads(1)
    config, shots = sample_config(trial)
    study, cache = PayoffStudy(), RunCache(run_dir)
    train, adapt = trial_specs(preset, family, config, shots)
    for spec in train:
        if not cache.path(spec, ".pt").exists():
            run_job(study, Job("train", (spec,)), run_dir)
    models, eval_envs = [], []
    for spec in adapt:
        env, eval_env = study.adaptation_envs(spec)
        models.append(make_dqn(env, study.dqn_kwargs(spec), th.load(run_dir / spec["init"], weights_only=True)))
        eval_envs.append(eval_env)
    reported: set[int] = set()

    def report(rows: list[list[dict[str, float]]]) -> bool:
        # The k that every learner has been evaluated at, each reported once.
        common = set.intersection(*({int(row["episode"]) for row in learner} for learner in rows)) - reported
        for k in sorted(common):
            reported.add(k)
            trial.report(float(np.mean([row["return"] for learner in rows for row in learner if row["episode"] == k])), k)
            if trial.should_prune():
                return False
        return True

    curves = batched_adaptation_curves(
        models, eval_envs, preset["k_score"], eval_at=preset["eval_at"], eval_episodes=preset["eval_episodes"],
        eval_seed=study.eval_seed, info_keywords=study.info_keywords, on_evaluation=report,
    )  # fmt: skip
    last = [curve["episode"].iloc[-1] for curve in curves]
    if min(last) < preset["k_score"]:
        raise optuna.TrialPruned()
    for spec, curve in zip(adapt, curves, strict=True):
        cache.write(spec, curve.assign(**study.labels(spec)))
    return float(np.mean([curve["return"].iloc[-1] for curve in curves]))


def make_study(family: str, storage: Path, startup_trials: int, seed: int = 0) -> optuna.Study:
    """The Optuna study of a family in a journal file (created, or resumed)."""
    journal = optuna.storages.JournalStorage(optuna.storages.journal.JournalFileBackend(str(storage)))
    name = f"meta_payoff_{family}"
    sampler = optuna.samplers.TPESampler(seed=seed, n_startup_trials=startup_trials)
    pruner = optuna.pruners.MedianPruner(n_startup_trials=startup_trials, n_warmup_steps=0)
    if name in {summary.study_name for summary in optuna.get_all_study_summaries(journal)}:
        # Loaded, not created again: create_study(load_if_exists=True) would add a line to the journal.
        return optuna.load_study(study_name=name, storage=journal, sampler=sampler, pruner=pruner)
    try:
        return optuna.create_study(study_name=name, storage=journal, direction="maximize", sampler=sampler, pruner=pruner)
    except optuna.exceptions.DuplicatedStudyError:  # another worker created it a moment ago
        return optuna.load_study(study_name=name, storage=journal, sampler=sampler, pruner=pruner)


def work(family: str, preset: dict[str, Any], out: str, worker: int) -> None:
    """One worker process: run trials of the shared study until it holds ``trials`` finished ones."""
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    folder = Path(out)
    study = make_study(family, folder / f"{family}_study.log", preset["startup_trials"], seed=worker)
    done = (optuna.trial.TrialState.COMPLETE, optuna.trial.TrialState.PRUNED)
    if len(study.get_trials(deepcopy=False, states=done)) >= preset["trials"]:
        return  # a finished study: a rerun only rebuilds the reports
    study.optimize(
        lambda trial: objective(trial, preset, family, folder / "runs"),
        callbacks=[optuna.study.MaxTrialsCallback(preset["trials"], states=done)],
    )


def report(family: str, preset: dict[str, Any], out: Path) -> dict[str, Any]:
    """Write ``<family>_trials.csv``, ``<family>_search.md`` and ``<family>_best.json``; return the best."""
    study = make_study(family, out / f"{family}_study.log", preset["startup_trials"])
    trials = study.trials_dataframe()
    trials.to_csv(out / f"{family}_trials.csv", index=False)
    best = study.best_trial
    config, shots = _replay(best.params)
    result = {"config": config, "shots": shots, "value": best.value, "trial": best.number}
    (out / f"{family}_best.json").write_text(json.dumps(result, indent=2) + "\n")
    (out / f"{family}_variants.json").write_text(json.dumps(variants(study, preset, family), indent=2) + "\n")
    complete = trials[trials["state"] == "COMPLETE"].sort_values("value", ascending=False)
    params = [column for column in trials.columns if column.startswith("params_")]
    lines = [
        f"<!-- written by examples/search_meta.py; preset: {preset} -->",
        "",
        f"Family `{family}`: {len(trials)} trials ({len(complete)} complete, {int((trials['state'] == 'PRUNED').sum())} "
        f"pruned), scored by the mean greedy return after {preset['k_score']} adaptation episodes on the validation "
        f"tasks over {preset['seeds']} seeds; the test tasks are not used.",
        "",
        "| rank | trial | return | " + " | ".join(name.removeprefix("params_") for name in params) + " |",
        "| ---: | ---: | ---: | " + "--- | " * len(params),
    ]
    for rank, (_, row) in enumerate(complete.head(10).iterrows(), start=1):
        cells = [_cell(row[name]) for name in params]
        lines.append(f"| {rank} | {row['number']} | {row['value']:.1f} | " + " | ".join(cells) + " |")
    lines += ["", *screen(study, preset, family, out / "runs")]
    (out / f"{family}_search.md").write_text("\n".join(lines) + "\n")
    return result


def screen(study: optuna.Study, preset: dict[str, Any], family: str, run_dir: Path) -> list[str]:
    """
    Every trial of the search against the references of ``reference_specs`` on the validation tasks:
    a finished trial's return after ``k_score`` episodes minus the multi-task DQN's and random
    init's, paired by seed and task, with intervals that resample whole seeds (each with every
    validation task of every set-up: the tasks of a seed share one θ), stratified by set-up and task
    as ``paired_difference`` does; a pruned trial's last reported mean and where the pruner stopped
    it. Empty where the references have not run (``search_meta.py`` runs them after the trials).
    """
    cache = RunCache(run_dir)
    _, reference_adapt = reference_specs(preset, family)
    k = preset["k_score"]
    setup_keys = sorted({key for setup in setups(preset, family) for key in setup})
    columns = ("arm", "seed", "task", *setup_keys)
    references = cache.load(reference_adapt, columns=columns)
    if len(references) == 0 or len({(row["arm"], row["seed"], row["task"]) for row in reference_adapt}) != len(
        references[references["episode"] == k]
    ):
        return []
    frames = [references.assign(method=references["arm"].map({"multitask": "multi-task DQN", "random": "random init"}))]
    trials_all = study.get_trials(deepcopy=False)
    for trial in trials_all:
        if trial.state == optuna.trial.TrialState.COMPLETE:
            _, adapt = trial_specs(preset, family, *_replay(trial.params))
            curves = cache.load(adapt, columns=columns)
            if len(curves[curves["episode"] == k]) == len(adapt):
                frames.append(curves.assign(method=f"trial {trial.number}"))
    frame = pd.concat(frames, ignore_index=True)
    # A stratum is one validation task of one set-up; the seed is the unit resampled.
    frame = frame[frame["episode"] == k].assign(stratum=lambda f: f[[*setup_keys, "task"]].astype(str).agg("/".join, axis=1))
    trials = frame["method"].str.startswith("trial")
    gaps = {
        name: paired_difference(frame[trials | (frame["method"] == name)], name, unit="seed", strata="stratum").set_index(
            "method"
        )
        for name in ("multi-task DQN", "random init")
    }
    means = {name: references[(references["arm"] == arm) & (references["episode"] == k)]["return"].mean()
             for arm, name in (("multitask", "multi-task DQN"), ("random", "random init"))}  # fmt: skip
    lines = [
        f"Every trial against the references on the same validation tasks and seeds: the multi-task DQN trained "
        f"on the fit tasks with the same {preset['budget']:,} steps ({means['multi-task DQN']:.1f} after {k} "
        f"episodes) and random init ({means['random init']:.1f}). Differences paired by seed and task, with "
        f"Student's t intervals over the {preset['seeds']} seeds (a seed's value is its mean over all "
        f"{frame['stratum'].nunique()} validation tasks, since the tasks of a seed share one θ). "
        + _few_seeds(preset["seeds"])
        + " A screening, not a verdict: the measurement's 5 seeds on the test tasks are in payoff.md.",
        "",
        "| trial | state | return after k | minus multi-task DQN | minus random init | settings |",
        "| ---: | --- | ---: | ---: | ---: | --- |",
    ]
    for trial in sorted(trials_all, key=_rank_key):
        settings = ", ".join(f"{name} {_cell(value)}" for name, value in sorted(trial.params.items()))
        name = f"trial {trial.number}"
        if trial.state == optuna.trial.TrialState.COMPLETE and name in gaps["multi-task DQN"].index:
            cells = [f"{trial.value:.1f}"] + [
                format_ci(gaps[ref].loc[name], 1, signed=True) for ref in ("multi-task DQN", "random init")
            ]
        elif trial.state == optuna.trial.TrialState.PRUNED and trial.intermediate_values:
            step = max(trial.intermediate_values)
            cells = [f"{trial.intermediate_values[step]:.1f} at k = {step}", "", ""]
        else:
            cells = ["", "", ""]
        lines.append(f"| {trial.number} | {trial.state.name.lower()} | " + " | ".join(cells) + f" | {settings} |")
    return lines


def _few_seeds(seeds: int) -> str:
    """What a t interval over so few seeds can say."""
    if seeds == 1:
        return "With 1 seed there is no interval."
    if seeds == 2:
        return "The intervals are 95%; with 2 seeds they are wide (the t quantile of 1 degree of freedom is 12.7)."
    return f"The intervals are 95%; with {seeds} seeds they are wide."


def _cell(value: Any) -> str:
    """A setting in a table: 3 significant digits for a float, "—" where the trial has no such setting."""
    if value is None or (isinstance(value, float) and np.isnan(value)):
        return "—"
    return f"{value:.3g}" if isinstance(value, float) else str(value)


def _rank_key(trial: optuna.trial.FrozenTrial) -> tuple[bool, float]:
    """Finished trials first, each group by value, best first; a trial without a value (pruned, failed) last."""
    return (trial.state != optuna.trial.TrialState.COMPLETE, -trial.value if trial.value is not None else np.inf)


# The structural choices of the search space: a variant is the best finished trial of each
# combination of these, and the best one without a multi-task warm start.
VARIANT_KEYS = ("inner_loop", "meta_algorithm")


def variants(study: optuna.Study, preset: dict[str, Any], family: str) -> dict[str, Any]:
    """
    The search's variants that ``measure_payoff.py`` measures on the test tasks beside the winner:
    the best finished trial of each inner loop and meta-algorithm, and the best one without a
    warm start, each with its configuration, shots, validation score and trial number; the winner
    itself is not among them. ``setups`` names where the search ran (the measurement runs the
    variants there only).
    """
    complete = sorted(
        study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.COMPLETE,)),
        key=_rank_key,
    )
    chosen: dict[int, str] = {}
    for trial in complete:
        group = ", ".join(f"{key} {trial.params[key]}" for key in VARIANT_KEYS)
        if group not in chosen.values():
            chosen.setdefault(trial.number, group)
    cold = [trial for trial in complete if trial.params["warm_start"] == 0.0]
    if cold:
        chosen.setdefault(cold[0].number, "no warm start")
    best = study.best_trial.number
    rows = []
    for trial in complete:
        if trial.number in chosen and trial.number != best:
            config, shots = _replay(trial.params)
            rows.append(dict(trial=trial.number, group=chosen[trial.number], config=config, shots=shots, value=trial.value))
    return {"setups": setups(preset, family), "variants": rows}


def _replay(params: dict[str, Any]) -> tuple[dict[str, Any], int]:
    """The configuration a trial with ``params`` ran (``sample_config`` on fixed answers)."""
    return sample_config(optuna.trial.FixedTrial(params))
