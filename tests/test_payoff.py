"""The payoff study (measure_payoff.py) and its Optuna search (search_meta.py) on tiny budgets."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "OMP_NUM_THREADS": "1"}


def _run(*args: str) -> subprocess.CompletedProcess:
    result = subprocess.run(
        [sys.executable, *args], capture_output=True, text=True, cwd=ROOT, env=ENV, timeout=600, check=False
    )
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    return result


def test_family_splits_keep_validation_and_test_apart(import_example) -> None:
    families = import_example("meta_payoff.families")
    for name, family in families.FAMILIES.items():
        spec = dict(family=name, devices=5, noise_dbm=-90.0)
        fit, validation = family.tasks(spec, "fit"), family.tasks(spec, "validation")
        train, test = family.tasks(spec, "train"), family.tasks(spec, "test")
        assert len(fit) + len(validation) == len(train) and validation and fit
        assert not {id(t) for t in fit} & {id(t) for t in validation}
        assert all(task in train for task in fit + validation)
        assert test and not any(task is other for task in test for other in train)
        with pytest.raises(ValueError, match="split must be one of"):
            family.tasks(spec, "holdout")
    nav = families.FAMILIES["nav"]
    assert not {t.goal for t in nav.tasks({}, "train")} & {t.goal for t in nav.tasks({}, "test")}


def test_the_searched_arm_needs_a_search_and_its_warm_start_is_a_fraction_of_the_budget(import_example) -> None:
    study = import_example("meta_payoff.study")
    preset = study.PRESETS["smoke"]
    train, adapt = study.plan(preset, ["nav"])
    assert {spec["arm"] for spec in adapt} == {"paper", "multitask", "taskaware", "random", "specialist"}
    assert {spec["split"] for spec in adapt} == {"test"}
    assert {spec["split"] for spec in train if spec["arm"] != "specialist"} == {"train"}
    searched = {"nav": {"config": {"inner_loop": "adaptation", "warm_start": 0.5, "learning_rate": 1e-3}, "shots": 2}}
    train, adapt = study.plan(preset, ["nav"], searched)
    (spec,) = [spec for spec in train if spec["arm"] == "searched"]
    kwargs = study.PayoffStudy().meta_kwargs(spec)
    assert kwargs["warm_start_timesteps"] == preset["budget"] // 2 and kwargs["support_episodes"] == 2
    assert kwargs["inner_loop"] == "adaptation" and kwargs["learning_rate"] == 1e-3
    with pytest.raises(ValueError, match="families must be among"):
        study.plan(preset, ["mujoco"])


def test_a_specialist_trains_on_its_test_task_alone_with_the_same_steps(import_example) -> None:
    study = import_example("meta_payoff.study")
    preset = study.PRESETS["docs"]
    train, adapt = study.plan(preset, ["uav", "nav"])
    specialists = [spec for spec in train if spec["arm"] == "specialist"]
    # 3 seeds on λ = 0, 500 and 1000 at both noise levels, and on 3 navigation goals.
    assert len(specialists) == 3 * 3 * 2 + 3 * 3
    assert {spec["total_timesteps"] for spec in specialists} == {preset["budget"]}
    payoff = study.PayoffStudy()
    for spec in specialists:
        env = payoff.training_env(spec)
        assert env.tasks == [payoff._tasks(spec)[spec["task"]]] and payoff.is_dqn(spec)
        assert not env.resample_tasks and not getattr(env, "observe_task", getattr(env, "observe_goal", False))
    lams = {payoff._tasks(spec)[spec["task"]].lam for spec in specialists if spec["family"] == "uav"}
    assert lams == {0.0, 500.0, 1000.0}
    assert payoff.dqn_kwargs(specialists[0]) == payoff.dqn_kwargs(next(s for s in train if s["arm"] == "multitask"))
    read = [spec for spec in adapt if spec["arm"] == "specialist"]
    assert len(read) == len(specialists) and {spec["eval_at"][0] for spec in read} == {0}
    # The other arms' specs (and so their cached runs) are what they were without the specialists.
    others = study.plan(dict(preset, specialists=dict(seeds=0, tasks={})), ["uav", "nav"])
    assert [spec for spec in train if spec["arm"] != "specialist"] == others[0]


def test_the_search_variants_are_measured_in_the_set_ups_the_search_ran(import_example) -> None:
    study = import_example("meta_payoff.study")
    preset = dict(study.PRESETS["smoke"], uav=dict(devices=[5], noise_dbm=[-90.0, -100.0]))
    searched = {family: {"config": {"inner_loop": "adaptation"}, "shots": 2} for family in ("uav", "nav")}
    variant = {"trial": 7, "config": {"inner_loop": "paper", "meta_algorithm": "reptile", "warm_start": 0.25}, "shots": 1}
    variants = {"uav": {"setups": [{"devices": 5, "noise_dbm": -90.0}], "variants": [variant]}}
    before_train, before_adapt = study.plan(preset, ["uav", "nav"], searched)
    train, adapt = study.plan(preset, ["uav", "nav"], searched, variants)
    # The other arms' specs (and so their cached runs) are unchanged.
    assert [spec for spec in train if spec["arm"] != "variant"] == before_train
    assert [spec for spec in adapt if spec["arm"] != "variant"] == before_adapt
    (spec,) = [spec for spec in train if spec["arm"] == "variant"]
    assert (spec["family"], spec["noise_dbm"], spec["trial"], spec["shots"]) == ("uav", -90.0, 7, 1)
    kwargs = study.PayoffStudy().meta_kwargs(spec)
    assert kwargs["inner_loop"] == "paper" and kwargs["warm_start_timesteps"] == preset["budget"] // 4
    tried = [spec for spec in adapt if spec["arm"] == "variant"]
    assert len(tried) == preset["test_tasks"] and {spec["noise_dbm"] for spec in tried} == {-90.0}
    assert (
        study.arm_label("variant", 7.0) == "MetaDQN (Optuna search trial 7)"
        and study.arm_label("paper") == study.ARMS["paper"]
    )


def test_the_arm_labels_match_the_budget_figures_and_describe_the_committed_winners(import_example) -> None:
    """One configuration, one label: the payoff study's arms and the budget figure's, and what they say is what ran."""
    study = import_example("meta_payoff.study")
    reproduce = import_example("uav_study.study")
    assert len(set(study.ARMS.values())) == len(study.ARMS)
    assert study.ARMS["searched"] == reproduce.ARM_LABELS["payoff_searched"]
    assert study.ARMS["paper"] == reproduce.ARM_LABELS["fomaml"]
    assert study.meta_config("paper", {}) == dict(inner_loop="paper", meta_algorithm="fomaml", inner_optimizer="sgd")
    for family in ("uav", "nav"):  # "multi-task θ, then Reptile"
        config = json.loads((ROOT / "docs" / "payoff" / "search" / f"{family}_best.json").read_text())["config"]
        assert config["warm_start"] > 0 and config["meta_algorithm"] == "reptile", family
        assert study.fits_searched_label(config)
    assert not study.fits_searched_label(dict(config, warm_start=0.0))
    assert not study.fits_searched_label(dict(config, meta_algorithm="fomaml"))


@pytest.mark.slow
@pytest.mark.timeout(900)  # two searches and two measurements in subprocesses
def test_search_then_measure_on_tiny_budgets(tmp_path: Path) -> None:
    search = tmp_path / "search"
    _run("examples/search_meta.py", "--preset", "smoke", "--families", "nav", "--out", str(search), "--workers", "1")
    best = json.loads((search / "nav_best.json").read_text())
    assert {"config", "shots", "value", "trial"} <= set(best) and (search / "nav_search.md").exists()
    trials = pd.read_csv(search / "nav_trials.csv")
    # Every trial is screened against a multi-task DQN and random init on the same validation tasks.
    ranking = (search / "nav_search.md").read_text()
    assert "minus multi-task DQN" in ranking and all(f"| {n} | complete | " in ranking for n in trials["number"])
    variants = json.loads((search / "nav_variants.json").read_text())
    assert variants["setups"] == [{}] and best["trial"] not in {row["trial"] for row in variants["variants"]}
    trials = pd.read_csv(search / "nav_trials.csv")
    assert len(trials) == 2
    # Every adaptation of the search ran on validation tasks (their CSVs carry the goals).
    curves = pd.concat([pd.read_csv(path) for path in (search / "runs").glob("adapt_*.csv")])
    validation = {(round(x, 9), round(y, 9)) for x, y in zip(curves["goal_x"], curves["goal_y"], strict=True)}
    from point_nav_env import goal_tasks

    assert validation <= {(round(t.goal[0], 9), round(t.goal[1], 9)) for t in goal_tasks("train")[32:]}
    # A rerun resumes the finished study: no new trial.
    _run("examples/search_meta.py", "--preset", "smoke", "--families", "nav", "--out", str(search), "--workers", "1")
    assert len(pd.read_csv(search / "nav_trials.csv")) == 2

    # A variant of the search (the smoke search's two trials are of one group, so it has none of its own).
    variant = dict(trial=0, group="a test variant", config=dict(best["config"], learning_rate=1e-3), shots=1)
    (search / "nav_variants.json").write_text(json.dumps({"setups": [{}], "variants": [variant]}))
    out = tmp_path / "payoff"
    args = (
        "examples/measure_payoff.py",
        "--preset",
        "smoke",
        "--search-dir",
        str(search),
        "--out",
        str(out),
        "--workers",
        "1",
    )
    first = _run(*args)
    assert "uav: no searched configuration" in first.stdout
    frame = pd.read_csv(out / "payoff.csv")
    methods = set(frame["method"])
    assert (
        "MetaDQN (Optuna search: multi-task θ, then Reptile)" in methods
        and "task-aware multi-task DQN (sees the task)" in methods
    )
    assert set(frame["episode"]) == {0, 1, 2} and set(frame["family"]) == {"uav", "nav"}
    assert (out / "payoff.png").read_bytes()[:4] == b"\x89PNG" and "minus multi-task DQN" in (out / "payoff.md").read_text()
    assert set(frame.loc[frame["method"] == "MetaDQN (Optuna search trial 0)", "family"]) == {"nav"}
    assert "| MetaDQN (Optuna search trial 0) | nav | point navigation | 2 |" in (out / "payoff.md").read_text()
    second = _run(*args)
    assert all(line.endswith(" 0 to run") for line in second.stdout.splitlines() if "to run" in line)


def test_the_variants_are_the_best_trial_of_each_loop_and_meta_algorithm_and_without_warm_start(import_example) -> None:
    import optuna

    search = import_example("meta_payoff.search")
    cat = optuna.distributions.CategoricalDistribution
    distributions = dict(
        inner_loop=cat(["paper", "adaptation"]), meta_algorithm=cat(["fomaml", "reptile"]),
        beta=optuna.distributions.FloatDistribution(1e-5, 1e-2, log=True), meta_gradient_steps=cat([1, 4, 16]),
        warm_start=cat([0.0, 0.25, 0.5, 0.75]), shots=cat([1, 2, 5]), inner_optimizer=cat(["sgd", "adam"]),
    )  # fmt: skip
    study = optuna.create_study(direction="maximize")
    for value, loop, algorithm, warm in [
        (-1.0, "adaptation", "reptile", 0.5),  # 0: the winner
        (-2.0, "adaptation", "reptile", 0.5),  # 1: second of its group: not a variant
        (-3.0, "paper", "fomaml", 0.25),  # 2: best of its group
        (-4.0, "adaptation", "reptile", 0.0),  # 3: the best without a warm start
        (-5.0, "paper", "fomaml", 0.0),  # 4: neither
    ]:
        params = dict(inner_loop=loop, meta_algorithm=algorithm, beta=1e-3, meta_gradient_steps=1, warm_start=warm, shots=2)
        if loop == "paper":
            params["inner_optimizer"] = "adam"
        used = {name: distributions[name] for name in params}
        study.add_trial(optuna.trial.create_trial(params=params, distributions=used, value=value))
    found = search.variants(study, search.PRESETS["smoke"], "nav")
    assert found["setups"] == [{}]
    assert [(row["trial"], row["group"]) for row in found["variants"]] == [
        (2, "inner_loop paper, meta_algorithm fomaml"),
        (3, "no warm start"),
    ]
    assert found["variants"][1]["config"]["warm_start"] == 0.0 and found["variants"][0]["shots"] == 2


def test_trials_rank_finished_first_by_value_and_a_value_of_zero_is_a_value(import_example) -> None:
    import optuna

    search = import_example("meta_payoff.search")
    dist = {"x": optuna.distributions.FloatDistribution(0.0, 1.0)}
    finished = [optuna.trial.create_trial(params={"x": 0.5}, distributions=dist, value=v) for v in (-1.0, 0.0, -2.0)]
    pruned = optuna.trial.create_trial(
        params={"x": 0.5}, distributions=dist, state=optuna.trial.TrialState.PRUNED, intermediate_values={3: 5.0}
    )
    ranked = sorted([pruned, *finished], key=search._rank_key)
    assert [trial.value for trial in ranked] == [0.0, -1.0, -2.0, None]
    assert search._cell(float("nan")) == "—" and search._cell(None) == "—"
    assert search._cell(6.2596e-05) == "6.26e-05" and search._cell(4) == "4" and search._cell("adam") == "adam"


@pytest.mark.parametrize("seeds", [2, 4])
def test_the_screening_intervals_resample_whole_seeds(import_example, tmp_path: Path, seeds: int) -> None:
    """A trial's lead over the multi-task DQN moves with its seed (one θ per seed): the interval is the seeds' t interval."""
    import numpy as np
    import optuna

    from sb3_maml.experiments import RunCache
    from sb3_maml.results import bootstrap_ci, t_interval

    search = import_example("meta_payoff.search")
    preset = dict(search.PRESETS["smoke"], seeds=seeds)
    params = dict(inner_loop="adaptation", meta_algorithm="reptile", beta=1e-3, meta_gradient_steps=1, warm_start=0.5, shots=2)
    cat = optuna.distributions.CategoricalDistribution
    distributions = dict(
        inner_loop=cat(["paper", "adaptation"]), meta_algorithm=cat(["fomaml", "reptile"]),
        meta_gradient_steps=cat([1, 4, 16]), beta=optuna.distributions.FloatDistribution(1e-5, 1e-2, log=True),
        warm_start=cat([0.0, 0.25, 0.5, 0.75]), shots=cat([1, 2, 5]),
    )  # fmt: skip
    study = optuna.create_study(direction="maximize")
    study.add_trial(optuna.trial.create_trial(params=params, distributions=distributions, value=-40.0))
    rng = np.random.default_rng(0)
    shift = rng.normal(10, 8, size=seeds)  # the trial's lead, one per seed, shared by that seed's tasks
    cache = RunCache(tmp_path)
    _, references = search.reference_specs(preset, "nav")
    _, adapt = search.trial_specs(preset, "nav", *search._replay(params))
    n_tasks = 1 + max(spec["task"] for spec in adapt)
    base, noise = rng.normal(-50, 5, size=(seeds, n_tasks)), rng.normal(0, 3, size=(seeds, n_tasks))

    def write(spec: dict, value: float) -> None:
        episodes = [0, 1, 2]
        cache.write(
            spec, pd.DataFrame({"episode": episodes, "timesteps": [0, 10, 20], "return": [value - 9, value - 3, value]})
        )

    for spec in references:
        write(spec, base[spec["seed"], spec["task"]] + (0.0 if spec["arm"] == "multitask" else -7.0))
    for spec in adapt:
        write(spec, base[spec["seed"], spec["task"]] + shift[spec["seed"]] + noise[spec["seed"], spec["task"]])
    lines = search.screen(study, preset, "nav", tmp_path)
    row = next(line for line in lines if line.startswith("| 0 | complete |"))
    mean, low, high = (float(x) for x in row.split(" | ")[3].replace("[", "").replace("]", "").replace(",", "").split())
    per_seed = shift + noise.mean(axis=1)  # each seed's mean lead over its tasks
    assert mean == pytest.approx(per_seed.mean(), abs=0.051)
    assert (low, high) == pytest.approx(t_interval(per_seed), abs=0.051)
    # Not the percentile bootstrap, whose bounds at 2 seeds are the two seeds' own leads.
    assert (low, high) != pytest.approx(bootstrap_ci(per_seed), abs=0.051)
