"""Learning leaves no empty SB3-<date> folder per inner learner, lane or adaptation in the temporary directory."""

from __future__ import annotations

import tempfile
from pathlib import Path

import pytest
import torch as th
from stable_baselines3 import DQN

from point_nav_env import PointNavEnv, goal_tasks
from sb3_maml import MetaDQN, learn_episodes
from sb3_maml.evaluation import adaptation_curve, batched_adaptation_curves

SMALL = dict(learning_starts=10, batch_size=8, buffer_size=1_000, policy_kwargs=dict(net_arch=[8]))


@pytest.fixture
def temp(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    th.set_num_threads(1)
    monkeypatch.delenv("SB3_LOGDIR", raising=False)
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    return tmp_path


def folders(temp: Path) -> list[Path]:
    return sorted(temp.glob("SB3-*"))


def env() -> PointNavEnv:
    return PointNavEnv(tasks=goal_tasks("train", n=4), max_episode_steps=10)


@pytest.mark.parametrize("optimizer", ["adam", "adamw"])
def test_meta_training_makes_one_log_folder_per_learn_call(temp: Path, optimizer: str) -> None:
    # Adam: the lanes (fast path); AdamW: a lone SB3 DQN per task (general path). SB3 configures one
    # logger per learn of MetaDQN itself, as for any algorithm; its inner learners log nowhere.
    kwargs = {} if optimizer == "adam" else dict(policy_kwargs=dict(net_arch=[8], optimizer_class=th.optim.AdamW))
    model = MetaDQN("MlpPolicy", env(), meta_batch_size=2, support_episodes=1, query_episodes=1, seed=0, **{**SMALL, **kwargs})
    assert (model.lane_blocker() is None) == (optimizer == "adam")
    model.learn(80)
    assert len(folders(temp)) == 1
    model.adapt(env(), n_episodes=2)
    model.adapt_batched([env(), env()], n_episodes=2)
    assert len(folders(temp)) == 1


def test_adaptation_curves_and_episode_budgets_make_no_log_folder(temp: Path) -> None:
    models = [DQN("MlpPolicy", env(), seed=seed, **SMALL) for seed in range(3)]
    batched_adaptation_curves(models[:2], [env(), env()], n_episodes=2, eval_every=1, eval_episodes=1)
    adaptation_curve(models[2], env(), n_episodes=2, eval_every=1, eval_episodes=1)
    learn_episodes(DQN("MlpPolicy", env(), seed=0, **SMALL), n_episodes=2)
    learn_episodes(DQN("MlpPolicy", env(), seed=0, **SMALL), total_timesteps=20)
    assert folders(temp) == []
    # A later learn is SB3's own: its logger is configured afresh (here: a folder, as SB3 makes one).
    models[0].learn(10)
    assert len(folders(temp)) == 1


def test_a_model_that_logs_keeps_its_sb3_logger(temp: Path, capsys: pytest.CaptureFixture[str]) -> None:
    model = DQN("MlpPolicy", env(), seed=0, verbose=1, **SMALL)
    learn_episodes(model, n_episodes=6)  # SB3 prints at the 4th episode (log_interval=4)
    assert "total_timesteps" in capsys.readouterr().out  # SB3's stdout table
    assert len(folders(temp)) == 1
    logged = DQN("MlpPolicy", env(), seed=0, tensorboard_log=None, **SMALL)
    from stable_baselines3.common.logger import configure

    own = configure(str(temp / "mine"), ["csv"])
    logged.set_logger(own)
    learn_episodes(logged, n_episodes=2)
    assert logged.logger is own and (temp / "mine" / "progress.csv").exists()
