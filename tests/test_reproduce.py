"""CI's smoke test of the paper reproduction: the same code as the presets, on tiny budgets."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest

from sb3_maml.experiments import run_key

ROOT = Path(__file__).resolve().parents[1]
FIGURES = ("meta_loss", "meta_train_reward", "convergence", "num_tasks", "aoi_power", "budget")


# Three runs of the smoke preset, about 3 minutes on one core: past the suite's 300 s on a busy machine.
@pytest.mark.slow
@pytest.mark.timeout(900)
def test_smoke_preset_writes_every_figure_and_resumes(tmp_path: Path) -> None:
    command = [sys.executable, "examples/reproduce_paper.py", "--preset", "smoke", "--out", str(tmp_path), "--workers", "1"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    first = subprocess.run(command, capture_output=True, text=True, cwd=ROOT, env=env, timeout=600, check=False)
    assert first.returncode == 0, first.stdout[-3000:] + first.stderr[-3000:]
    for name in FIGURES:
        frame = pd.read_csv(tmp_path / f"{name}.csv")
        assert not frame.empty and "method" in frame.columns, name
        assert (tmp_path / f"{name}.png").read_bytes()[:4] == b"\x89PNG", name
        assert str(tmp_path / f"{name}.png") in first.stdout
    methods = set(pd.read_csv(tmp_path / "aoi_power.csv")["method"])
    assert {"MetaDQN (paper's FOMAML)", "multi-task DQN", "random init", "max-age-first", "round-robin"} <= methods
    assert set(pd.read_csv(tmp_path / "aoi_power.csv")["lam"]) == {float(lam) for lam in range(0, 1001, 100)}
    assert "Claim 2" in (tmp_path / "tables.md").read_text()
    budget = pd.read_csv(tmp_path / "budget.csv")
    assert set(budget.loc[budget["method"] == "random init", "steps"]) == {0} and set(budget["steps"]) == {0, 1_200, 2_400}
    assert "Budget: return minus the multi-task DQN's with the same steps" in (tmp_path / "tables.md").read_text()
    # One wall-clock row per MetaDQN training run of the budget figure (from its log), none for the multi-task DQN.
    times = pd.read_csv(tmp_path / "budget_times.csv")
    assert set(times["steps"]) == {1_200, 2_400} and (times["seconds"] >= 0).all()
    assert "multi-task DQN" not in set(times["method"]) and "MetaDQN (paper's FOMAML)" in set(times["method"])
    assert "Budget: wall clock of one MetaDQN training run" in (tmp_path / "tables.md").read_text()

    # A rerun finds every run in the cache and redoes none.
    second = subprocess.run(command, capture_output=True, text=True, cwd=ROOT, env=env, timeout=600, check=False)
    assert second.returncode == 0, second.stderr[-3000:]
    assert "0 to run" in second.stdout and "to run" in second.stdout
    assert all(line.endswith("0 to run") for line in second.stdout.splitlines() if "to run" in line)

    # The docs keep no weights: without them nothing is redone until a run that needs them is missing,
    # and then only the training run it starts from.
    for path in (tmp_path / "runs").glob("*.pt"):
        path.unlink()
    missing = next((tmp_path / "runs").glob("adapt_fomaml_*.csv"))
    missing.unlink()
    third = subprocess.run(command, capture_output=True, text=True, cwd=ROOT, env=env, timeout=600, check=False)
    assert third.returncode == 0, third.stderr[-3000:]
    lines = [line for line in third.stdout.splitlines() if line.endswith("to run")]
    counts = {line.split(":")[0]: int(line.split()[-3]) for line in lines if not line.endswith(" 0 to run")}
    assert counts == {"meta-training and pre-training": 1, "adaptation": 1}, third.stdout
    assert missing.exists() and len(list((tmp_path / "runs").glob("*.pt"))) == 1


def test_warm_start_splits_the_budget_and_shares_the_pre_training(import_example) -> None:
    reproduce = import_example("uav_study.study")
    base = dict(
        kind="train", arm="search", devices=5, noise_dbm=-90.0, seed=0, shots=5, n_tasks=10, meta_epochs=20,
        query_episodes=1, checkpoint_every=2, eval_episodes=5,
    )  # fmt: skip
    first = dict(base, config=dict(meta=dict(learning_rate=1e-3), warm_start=0.5))
    second = dict(base, config=dict(meta=dict(learning_rate=1e-2), warm_start=0.5))
    pre, meta = reproduce.with_warm_start(first, 0.5)
    other_pre, other_meta = reproduce.with_warm_start(second, 0.5)
    epoch_steps = 6 * (5 + 1) * 100
    assert pre["arm"] == "multitask" and "config" not in pre and pre["probe"] is False
    assert pre["total_timesteps"] == 10 * epoch_steps == meta["warm_start_steps"]
    assert meta["meta_epochs"] == 10 and meta["config"] == first["config"]
    assert pre["total_timesteps"] + meta["meta_epochs"] * epoch_steps == 20 * epoch_steps
    assert meta["init"] == f"{run_key(pre)}.pt"
    # Every configuration with the same seed and tasks starts from the same pre-trained θ.
    assert run_key(pre) == run_key(other_pre) and run_key(meta) != run_key(other_meta)
    with pytest.raises(ValueError, match="fraction"):
        reproduce.with_warm_start(first, 1.0)


def test_searched_arm_is_the_documented_winner(import_example) -> None:
    reproduce = import_example("uav_study.study")
    best = json.loads((ROOT / "docs" / "search" / "best.json").read_text())
    searched = reproduce.ARMS["searched"]
    assert searched["meta"] == best["meta"]
    assert searched.get("warm_start", 0.0) == best["warm_start"]
    assert "searched" in reproduce.PRESETS["docs"]["meta_arms"]


def test_arm_labels_tell_the_arms_apart_and_describe_their_configurations(import_example) -> None:
    """The labels (the ``method`` column, legends, tables) name which search chose an arm, and what it chose."""
    reproduce = import_example("uav_study.study")
    labels = reproduce.ARM_LABELS
    assert len(set(labels.values())) == len(labels)
    assert not any(label.startswith("MetaDQN (searched") for label in labels.values())
    grid = json.loads((ROOT / "docs" / "search" / "best.json").read_text())
    assert labels["searched"] == "MetaDQN (grid search: multi-task θ, then FOMAML β=1e-3)"
    assert grid["warm_start"] > 0 and grid["meta"]["meta_algorithm"] == "fomaml" and grid["meta"]["learning_rate"] == 1e-3
    optuna = json.loads(reproduce.PAYOFF_SEARCH.read_text())["config"]
    assert labels["payoff_searched"] == "MetaDQN (Optuna search: multi-task θ, then Reptile)"
    assert optuna["warm_start"] > 0 and optuna["meta_algorithm"] == "reptile"
    # The paper's MetaDQN: the paper's inner loop (the study's default), SGD inner steps, α and β of table II.
    assert labels["fomaml"] == "MetaDQN (paper's FOMAML)"
    spec = dict(kind="train", arm="fomaml", devices=5, noise_dbm=-90.0, seed=0, shots=5, n_tasks=10, meta_epochs=2,
                query_episodes=1, checkpoint_every=1, eval_episodes=1)  # fmt: skip
    kwargs = reproduce.UavStudy().meta_kwargs(spec)
    assert (kwargs["inner_loop"], kwargs["meta_algorithm"], kwargs["learning_rate"]) == ("paper", "fomaml", 1e-4)
    assert kwargs.get("inner_optimizer", "sgd") == "sgd" and kwargs["inner_learning_rate"] == 1e-4


def test_arm_aliases_map_to_the_arm_keys(import_example) -> None:
    """``--arms`` takes the arm keys (part of every cached run's key) and aliases that say which arm is meant."""
    reproduce = import_example("uav_study.study")
    assert reproduce.arm_keys(["paper_fomaml", "reptile", "grid_search"]) == ["fomaml", "reptile", "searched"]
    assert reproduce.arm_keys(["searched", "grid_search"]) == ["searched"]
    with pytest.raises(ValueError, match=r"arms must be among .*'grid_search'\], got 'payoff_searched'"):
        reproduce.arm_keys(["payoff_searched"])
    command = [sys.executable, "examples/reproduce_paper.py", "--arms", "grid_searched", "--out", "unused"]
    refused = subprocess.run(command, capture_output=True, text=True, cwd=ROOT, timeout=300, check=False)
    assert refused.returncode == 2 and "'grid_search'" in refused.stderr and "'paper_fomaml'" in refused.stderr


@pytest.mark.slow
def test_search_smoke_validates_on_held_out_training_tasks_only(tmp_path: Path, import_example) -> None:
    command = [sys.executable, "examples/search_hyperparams.py", "--preset", "smoke", "--out", str(tmp_path), "--workers", "1"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    first = subprocess.run(command, capture_output=True, text=True, cwd=ROOT, env=env, timeout=600, check=False)
    assert first.returncode == 0, first.stdout[-3000:] + first.stderr[-3000:]
    search = import_example("uav_study.search")
    frame = pd.read_csv(tmp_path / "search.csv")
    grid = search.PRESETS["smoke"]["grid"]
    names = {config["name"] for config in search.configurations(grid)}
    assert set(frame["config"]) == names | {"multi-task DQN", "random init"}
    assert set(frame["lam"]) == {300.0, 600.0, 900.0}
    assert set(frame["task"]) == set(search.VALIDATION_TASKS)
    best = json.loads((tmp_path / "best.json").read_text())
    assert best["name"] in names and best["name"] in (tmp_path / "search.md").read_text()
    # No run evaluated anything on the test tasks: every adaptation spec names the training split.
    _, adapt, _ = search.plan(search.PRESETS["smoke"])
    assert {spec["split"] for spec in adapt} == {"train"}
    second = subprocess.run(command, capture_output=True, text=True, cwd=ROOT, env=env, timeout=600, check=False)
    assert second.returncode == 0, second.stderr[-3000:]
    assert all(line.endswith("0 to run") for line in second.stdout.splitlines() if "to run" in line)


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_the_ray_backend_writes_the_csvs_of_the_process_backend(tmp_path: Path) -> None:
    pytest.importorskip("ray")
    # Ray runs its workers at niceness 15; at 0 they are not starved on a busy test machine.
    env = {**os.environ, "OMP_NUM_THREADS": "1", "RAY_worker_niceness": "0"}
    outputs = {}
    for backend in ("process", "ray"):
        out = tmp_path / backend
        command = [sys.executable, "examples/reproduce_paper.py", "--preset", "smoke", "--out", str(out), "--workers", "2",
                   "--backend", backend, "--figure", "convergence"]  # fmt: skip
        result = subprocess.run(command, capture_output=True, text=True, cwd=ROOT, env=env, timeout=600, check=False)
        assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
        outputs[backend] = out
    # Every result CSV is byte-identical; only SB3's logs (with their wall-clock columns) are left out.
    names = sorted(
        path.relative_to(outputs["process"]).as_posix()
        for path in outputs["process"].rglob("*.csv")
        if not path.name.endswith("_log.csv")
    )
    assert len(names) > 5 and "convergence.csv" in names
    for name in names:
        assert (outputs["ray"] / name).read_bytes() == (outputs["process"] / name).read_bytes(), name
