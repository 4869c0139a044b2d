"""The payoff map (map_payoff.py): its family, fair search, measurement plan, verdicts and smoke preset."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch as th
from stable_baselines3 import DQN

from point_nav_env import PointNavEnv, goal_tasks
from sb3_maml.common.adaptation import freeze_body, head_parameter_names
from sb3_maml.experiments import Job, run_job, run_key
from sb3_maml.experiments import jobs as jobs_module

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "OMP_NUM_THREADS": "1"}


@pytest.fixture
def mapping(import_example):
    return import_example("meta_payoff.map")


def test_the_diversity_knob_scales_the_goals_and_keeps_the_arena(import_example) -> None:
    families = import_example("meta_payoff.families")
    goals = families.ALL_FAMILIES["goals"]
    assert "goals" not in families.FAMILIES  # not a family of measure_payoff.py / search_meta.py
    for split in ("train", "test"):
        near, far = goals.tasks(dict(goal_range=0.1), split), goals.tasks(dict(goal_range=2.0), split)
        assert np.allclose(np.array([t.goal for t in far]), 20 * np.array([t.goal for t in near]))
        assert max(abs(c) for t in far for c in t.goal) <= 2.0
    env = goals.make_env(dict(goal_range=2.0), goals.tasks(dict(goal_range=2.0), "test"), False, True)
    assert isinstance(env, PointNavEnv) and env.arena == 2.0 and env.observation_space.shape == (4,)
    # The nav family of the payoff study is unchanged: goals in [-0.5, 0.5]², arena 1.
    nav = families.FAMILIES["nav"]
    assert [t.goal for t in nav.tasks({}, "test")] == [t.goal for t in goal_tasks("test")]
    assert nav.make_env({}, nav.tasks({}, "test"), False, False).arena == 1.0
    # Adaptation trains from one minibatch on, so that one shot of 100 steps trains at all.
    assert goals.dqn_settings["learning_starts"] == 64 < families.NavFamily.episode_steps


def test_every_searched_arm_gets_the_same_trials_on_held_out_training_goals(mapping) -> None:
    preset = mapping.PRESETS["docs"]
    plans = mapping.search_plan(preset, preset["middle"])
    assert set(plans) == set(mapping.SEARCHED) == {"fomaml", "reptile", "multitask", "taskaware"}
    assert {len(trials) for trials in plans.values()} == {preset["trials"]}
    for arm, trials in plans.items():
        assert (trials[0]["config"], trials[0]["shots"]) == mapping.DEFAULTS[arm]
        assert len({str(trial["config"]) + str(trial["shots"]) for trial in trials}) == len(trials)
        for trial in trials:
            assert {spec["split"] for spec in trial["train"]} == {"fit"}
            assert {spec["split"] for spec in trial["adapt"]} == {"validation"}
            assert len(trial["train"]) == preset["search_seeds"]
            assert len(trial["adapt"]) == preset["search_seeds"] * 8  # every validation goal
            assert {spec["total_timesteps"] for spec in trial["train"]} == {preset["budget"]}
    # The draws: reproducible, inside their spaces, a query minibatch wherever there are several meta-steps.
    for arm in mapping.SEARCHED:
        for index in range(1, 20):
            config, shots = mapping.draw(arm, index, 0, preset)
            assert (config, shots) == mapping.draw(arm, index, 0, preset)
            for name, kind, values in mapping.SPACES[arm]:
                if name == "shots":
                    assert shots in preset["shots"]
                elif kind == "log":
                    assert values[0] * 0.95 <= config[name] <= values[1] * 1.05
                else:
                    assert config[name] in values
            assert ("query_batch_size" in config) == (config.get("meta_gradient_steps", 1) > 1)
            if arm in mapping.DQN_ARMS:
                assert set(config) == {"learning_rate", "learning_starts"}


def test_the_re_search_starts_from_the_middles_choice(mapping) -> None:
    preset = mapping.PRESETS["docs"]
    assert mapping.extremes(preset) == [0.1, 2.0]
    chosen = {arm: mapping.draw(arm, 3, 0, preset) for arm in mapping.SEARCHED}
    for r in (0.1, 2.0):
        plans = mapping.search_plan(preset, r, chosen)
        for arm, trials in plans.items():
            assert len(trials) == 1 + preset["re_trials"]
            assert (trials[0]["config"], trials[0]["shots"]) == chosen[arm]
            assert {spec["goal_range"] for trial in trials for spec in trial["train"]} == {r}
    # The two extremes draw different fresh settings.
    low, high = (mapping.search_plan(preset, r, chosen)["fomaml"][1]["config"] for r in (0.1, 2.0))
    assert low != high
    with pytest.raises(ValueError, match="middle must be one of"):
        mapping.check_preset(dict(preset, middle=0.7))


def test_the_measurement_gives_every_arm_the_same_steps_and_the_head_arm_reptiles_theta(mapping) -> None:
    preset = mapping.PRESETS["docs"]
    chosen = {arm: mapping.draw(arm, 0, 0, preset) for arm in mapping.SEARCHED}
    train, adapt = mapping.measurement_plan(preset, chosen, {})
    assert {spec["total_timesteps"] for spec in train} == {preset["budget"]}
    assert {spec["split"] for spec in train} == {"train"} and {spec["split"] for spec in adapt} == {"test"}
    assert len(train) == 4 * preset["seeds"] * len(preset["diversities"])
    assert len(adapt) == 6 * preset["seeds"] * len(preset["diversities"]) * 10
    keys = {run_key(spec): spec for spec in train}
    for spec in adapt:
        if spec["arm"] == "random":
            assert spec["init"] is None
            continue
        source = keys[spec["init"].removesuffix(".pt")]
        assert source["arm"] == mapping.TRAINED_BY[spec["arm"]]
        assert (source["seed"], source["goal_range"]) == (spec["seed"], spec["goal_range"])
        assert spec.get("adapt_layers", "all") == ("head" if spec["arm"] == "head" else "all")
    # A re-search that changed reptile's settings at 2.0 adds reptile and head runs there, nothing else.
    re_searched = {0.1: dict(chosen), 2.0: dict(chosen, reptile=mapping.draw("reptile", 1, 2, preset))}
    more_train, more_adapt = mapping.measurement_plan(preset, chosen, re_searched)
    added = [spec for spec in more_adapt if run_key(spec) not in {run_key(s) for s in adapt}]
    assert {(spec["arm"], spec["goal_range"], spec["choice"]) for spec in added} == {
        ("reptile", 2.0, "re-searched"),
        ("head", 2.0, "re-searched"),
    }
    assert len(more_train) == len(train) + preset["seeds"]


def test_a_multitask_dqn_pre_trains_with_its_searched_settings_and_adapts_with_the_familys(mapping) -> None:
    preset = mapping.PRESETS["docs"]
    config = dict(learning_rate=3e-3, learning_starts=5_000)
    train, adapt = mapping.measurement_plan(preset, {**{a: mapping.DEFAULTS[a] for a in mapping.SEARCHED},
                                                     "multitask": (config, 5)}, {})  # fmt: skip
    study = mapping.MapStudy()
    spec = next(s for s in train if s["arm"] == "multitask")
    assert study.dqn_kwargs(spec)["learning_rate"] == 3e-3 and study.dqn_kwargs(spec)["learning_starts"] == 5_000
    spec = next(s for s in adapt if s["arm"] == "multitask")
    assert study.dqn_kwargs(spec)["learning_rate"] == 1e-3 and study.dqn_kwargs(spec)["learning_starts"] == 64
    meta = study.meta_kwargs(next(s for s in train if s["arm"] == "reptile"))
    assert meta["learning_starts"] == 64 and meta["meta_algorithm"] == "reptile"
    assert meta["warm_start_timesteps"] == preset["budget"] // 2


def test_freeze_body_trains_the_head_only() -> None:
    th.manual_seed(0)
    model = DQN("MlpPolicy", PointNavEnv(), learning_starts=10, policy_kwargs=dict(net_arch=[16, 16]), seed=0)
    head = head_parameter_names(model.q_net)
    assert head == {"q_net.4.weight", "q_net.4.bias"}
    before = {name: p.detach().clone() for name, p in model.q_net.named_parameters()}
    freeze_body(model)
    model.learn(200)
    for name, p in model.q_net.named_parameters():
        assert th.equal(p, before[name]) != (name in head), name
    with pytest.raises(ValueError, match="adapt_layers must be one of"):
        freeze_body(model, "body")
    assert freeze_body(model, "all") is model


def test_an_adaptation_job_freezes_what_its_spec_says(mapping, tmp_path, monkeypatch) -> None:
    seen = []

    def record(models, eval_envs, *args, **kwargs):
        seen.append([[p.requires_grad for p in model.q_net.parameters()] for model in models])
        return [pd.DataFrame(dict(episode=[0], timesteps=[0], **{"return": [0.0]})) for _ in models]

    monkeypatch.setattr(jobs_module, "batched_adaptation_curves", record)
    preset = mapping.PRESETS["smoke"]
    specs = [mapping._adapt_spec(preset, 0.5, 0, arm, "test", 0, None) for arm in ("head", "random")]
    run_job(mapping.MapStudy(), Job("adapt", (specs[0],)), tmp_path)
    run_job(mapping.MapStudy(), Job("adapt", (specs[1],)), tmp_path)
    assert seen == [[[False, False, False, False, True, True]], [[True] * 6]]


def test_cells_pick_the_best_arm_and_mark_intervals(import_example) -> None:
    report = import_example("meta_payoff.map_report")
    rows = []
    rng = np.random.default_rng(0)
    gaps = {"fomaml": -5.0, "reptile": 2.0, "head": 0.0, "taskaware": 10.0, "multitask": 0.0}
    for seed in range(5):
        for task in range(4):
            for arm in report.ARMS:
                for k in (0, 5):
                    # reptile's lead over the multi-task DQN holds at k = 0 and vanishes in noise at k = 5;
                    # random init is the worse start at k = 0 and the better one at k = 5
                    gap = gaps.get(arm, -20.0 if k == 0 else 3.0)
                    noise = rng.normal(0, 0.1 if k == 0 else 50.0) if arm == "reptile" else 0.0
                    rows.append(dict(arm=arm, choice="middle", goal_range=0.5, seed=seed, task=task, episode=k,
                                     **{"return": -50.0 + gap + noise}))  # fmt: skip
    frame = pd.DataFrame(rows)
    preset = dict(diversities=[0.5], middle=0.5)
    table = report.cells(frame, preset).set_index(["comparison", "episode"])
    assert table.loc[(report.VS_MULTITASK, 0), "arm"] == "reptile" and table.loc[(report.VS_MULTITASK, 0), "verdict"] == "+"
    assert table.loc[(report.VS_MULTITASK, 5), "verdict"] == "0"
    assert table.loc[(report.HEADROOM_MULTITASK, 0), "mean"] == pytest.approx(10.0)
    assert table.loc[(report.HEADROOM_MULTITASK, 0), "verdict"] == "+"
    assert table.loc[(report.VS_RANDOM, 0), "mean"] == pytest.approx(22.0, abs=0.1)
    # The better start: the multi-task DQN at k = 0, random init at k = 5.
    assert list(table.loc[report.VERDICT, "reference"]) == ["multitask", "random"]
    assert table.loc[(report.VERDICT, 0), "mean"] == table.loc[(report.VS_MULTITASK, 0), "mean"]
    assert table.loc[(report.HEADROOM, 5), "mean"] == pytest.approx(7.0)
    assert table.loc[(report.VERDICT, 5), "mean"] == table.loc[(report.VS_RANDOM, 5), "mean"]
    share = report.headroom_share(report.cells(frame, preset)).set_index("episode")["share"]
    assert share[0] == pytest.approx(0.2, abs=0.01)
    # One seed has no interval, and so no verdict.
    one = report.cells(frame[frame["seed"] == 0], preset)
    assert set(one["verdict"]) == {""}


def test_the_best_arm_of_several_gets_bonferroni_intervals(import_example) -> None:
    # The best MetaDQN arm is picked on the data it is tested on: its interval covers 1 - 0.05/3, the
    # headroom's (one arm) 95%.
    from sb3_maml.results import paired_difference

    report = import_example("meta_payoff.map_report")
    rng = np.random.default_rng(1)
    rows = [dict(arm=arm, choice="middle", goal_range=0.5, seed=seed, task=task, episode=0,
                 **{"return": rng.normal(0.0, 1.0)})
            for seed in range(6) for task in range(3) for arm in report.ARMS]  # fmt: skip
    frame = pd.DataFrame(rows)
    table = report.cells(frame, dict(diversities=[0.5], middle=0.5)).set_index("comparison")
    best = table.loc[report.VS_MULTITASK]
    for confidence, row in ((1 - 0.05 / 3, best), (0.95, table.loc[report.HEADROOM_MULTITASK])):
        arm = row["arm"]
        pair = frame[frame["arm"].isin([arm, "multitask"])].assign(method=lambda f: f["arm"])
        want = paired_difference(pair, "multitask", ["episode"], unit="seed", strata="task", confidence=confidence)
        assert (row["ci_low"], row["ci_high"]) == pytest.approx((want["ci_low"].iloc[0], want["ci_high"].iloc[0]))
        assert row["confidence"] == pytest.approx(confidence, abs=1e-4)
    pair = frame[frame["arm"].isin([best["arm"], "multitask"])].assign(method=lambda f: f["arm"])
    usual = paired_difference(pair, "multitask", ["episode"], unit="seed", strata="task").iloc[0]
    assert best["ci_high"] - best["ci_low"] > usual["ci_high"] - usual["ci_low"]


def test_the_smoke_preset_writes_the_map_and_resumes(tmp_path) -> None:
    command = [sys.executable, "examples/map_payoff.py", "--preset", "smoke", "--out", str(tmp_path), "--workers", "1"]
    first = subprocess.run(command, capture_output=True, text=True, cwd=ROOT, env=ENV, timeout=600, check=False)
    assert first.returncode == 0, first.stdout[-3000:] + first.stderr[-3000:]
    for name in ("map.csv", "cells.csv", "search.csv", "tables.md", "map.png", "map_parts.png", "map_curves.png"):
        assert (tmp_path / name).stat().st_size > 0, name
    frame = pd.read_csv(tmp_path / "map.csv")
    assert set(frame["goal_range"]) == {0.5, 1.0} and set(frame["episode"]) == {0, 1, 2}
    assert {"random init", "multi-task DQN", "task-aware multi-task DQN (sees the goal)"} <= set(frame["method"])
    search = pd.read_csv(tmp_path / "search.csv")
    assert set(search["goal_range"]) == {0.5, 1.0}
    assert search.groupby(["goal_range", "arm"])["chosen"].sum().eq(1).all()
    snapshot = {path.name: path.read_bytes() for path in tmp_path.iterdir() if path.is_file()}
    second = subprocess.run(command, capture_output=True, text=True, cwd=ROOT, env=ENV, timeout=600, check=False)
    assert second.returncode == 0, second.stderr[-3000:]
    assert "to run" in second.stdout and " 0 to run" in second.stdout
    assert all(line.endswith(" 0 to run") for line in second.stdout.splitlines() if line.endswith(" to run"))
    assert snapshot == {path.name: path.read_bytes() for path in tmp_path.iterdir() if path.is_file()}
