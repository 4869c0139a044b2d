"""RL Zoo integration: the hyperparameter files and tiny runs of RL Zoo's commands through ``python -m sb3_maml.zoo``."""

from __future__ import annotations

import inspect
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from stable_baselines3 import DQN

from sb3_maml import MetaDQN

ROOT = Path(__file__).resolve().parents[1]
# The package's hyperparameter files (package data), and their copies for the example scripts.
HYPERPARAMS = ROOT / "sb3_maml" / "hyperparams"
EXAMPLE_HYPERPARAMS = {"metadqn.yml": "metadqn.yml", "multitask_dqn.yml": "dqn.yml"}
# Keys RL Zoo consumes itself instead of passing them to the constructor.
ZOO_KEYS = {"n_timesteps", "env_kwargs", "n_envs", "normalize", "env_wrapper", "callback", "frame_stack", "vec_env_wrapper"}


UAV_ENV_IDS = ("UavAoI-v0", "UavAoI10-v0")


@pytest.mark.parametrize(("file_name", "algo"), [("metadqn.yml", MetaDQN), ("multitask_dqn.yml", DQN)])
def test_every_yaml_key_is_a_constructor_argument(file_name: str, algo: type) -> None:
    config = yaml.safe_load((HYPERPARAMS / file_name).read_text())
    assert set(config) == {*UAV_ENV_IDS, "PointNav-v0"}
    arguments = set(inspect.signature(algo).parameters)
    for env_id, hyperparams in config.items():
        unknown = set(hyperparams) - ZOO_KEYS - arguments
        assert not unknown, f"{file_name}[{env_id}]: {unknown}"
        if env_id == "PointNav-v0":
            assert hyperparams["env_kwargs"]["tasks"] == "train"
            continue
        assert hyperparams["env_kwargs"]["num_devices"] == (10 if env_id == "UavAoI10-v0" else 5)
        # The paper's settings.
        assert hyperparams["learning_rate"] == 1e-4
        assert hyperparams["buffer_size"] == 100_000
        assert hyperparams["gamma"] == 0.99
        assert "net_arch=[256, 256]" in hyperparams["policy_kwargs"]
        if algo is MetaDQN:
            assert hyperparams["inner_learning_rate"] == 1e-4
            assert hyperparams["meta_batch_size"] == 6


@pytest.mark.parametrize(("file_name", "algo"), [("metadqn.yml", MetaDQN), ("multitask_dqn.yml", DQN)])
def test_point_nav_entry_builds_a_model(file_name: str, algo: type) -> None:
    import gymnasium as gym
    import torch as th
    from torch import nn

    import point_nav_env  # noqa: F401

    hyperparams = dict(yaml.safe_load((HYPERPARAMS / file_name).read_text())["PointNav-v0"])
    env = gym.make("PointNav-v0", **hyperparams.pop("env_kwargs"))
    hyperparams.pop("n_timesteps")
    hyperparams["policy_kwargs"] = eval(hyperparams["policy_kwargs"], {"th": th, "nn": nn})
    model = algo(env=env, **hyperparams)
    assert model.policy.q_net.q_net[0].out_features == 64
    # The multi-task baseline draws a new goal at every reset; MetaDQN draws its tasks itself.
    assert env.unwrapped.resample_tasks is (algo is DQN)


@pytest.mark.parametrize("file_name", ["metadqn.yml", "multitask_dqn.yml"])
def test_yaml_files_agree_with_the_example_settings(file_name: str, import_example) -> None:
    paper_settings = import_example("paper_settings")
    import torch as th
    from torch import nn

    settings = dict(paper_settings.DQN_SETTINGS)
    config = yaml.safe_load((HYPERPARAMS / file_name).read_text())
    for env_id in UAV_ENV_IDS:
        hyperparams = config[env_id]
        for name, value in settings.items():
            if name == "policy_kwargs":
                # RL Zoo evaluates the string with torch as th and torch.nn as nn in scope.
                zoo_value = eval(hyperparams[name], {"th": th, "nn": nn})
                assert zoo_value["net_arch"] == value["net_arch"], env_id
                assert zoo_value["activation_fn"] is nn.ReLU and zoo_value["optimizer_class"] is th.optim.Adam
            else:
                assert hyperparams[name] == value, (env_id, name)
        if file_name == "metadqn.yml":
            assert hyperparams["inner_learning_rate"] == paper_settings.ALPHA
            assert hyperparams["learning_rate"] == paper_settings.BETA
            assert hyperparams["meta_batch_size"] == paper_settings.META_BATCH_SIZE


def test_the_example_hyperparameter_files_are_the_package_files() -> None:
    for name, example in EXAMPLE_HYPERPARAMS.items():
        assert (ROOT / "examples" / "hyperparams" / example).read_bytes() == (HYPERPARAMS / name).read_bytes(), example
    assert sorted(path.name for path in HYPERPARAMS.iterdir()) == sorted(EXAMPLE_HYPERPARAMS)
    assert sorted(path.name for path in (ROOT / "examples" / "hyperparams").iterdir()) == sorted(EXAMPLE_HYPERPARAMS.values())


def test_the_package_files_are_trains_default_conf() -> None:
    from rl_zoo3.exp_manager import ExperimentManager

    from sb3_maml import zoo

    assert zoo.METADQN_HYPERPARAMS == HYPERPARAMS / "metadqn.yml"
    assert zoo.MULTITASK_DQN_HYPERPARAMS == HYPERPARAMS / "multitask_dqn.yml"
    for env_id in ("PointNav-v0", *UAV_ENV_IDS, "CartPole-v1"):
        assert zoo.default_config("metadqn", env_id) == zoo.METADQN_HYPERPARAMS
    for env_id in ("PointNav-v0", *UAV_ENV_IDS):
        assert zoo.default_config("dqn", env_id) == zoo.MULTITASK_DQN_HYPERPARAMS
    # RL Zoo's own files stay the default of its algorithms on its envs.
    assert zoo.default_config("dqn", "CartPole-v1") is None
    assert zoo.default_config("ppo", "PointNav-v0") is None
    import argparse

    rl_zoo_dqn = ExperimentManager(argparse.Namespace(), "dqn", "CartPole-v1", "unused").config
    assert rl_zoo_dqn.endswith(os.path.join("rl_zoo3", "hyperparams", "dqn.yml"))
    for algo, env_id, config, expected in [
        ("metadqn", "PointNav-v0", None, str(zoo.METADQN_HYPERPARAMS)),
        ("dqn", "UavAoI-v0", None, str(zoo.MULTITASK_DQN_HYPERPARAMS)),
        ("dqn", "CartPole-v1", None, rl_zoo_dqn),
        ("metadqn", "PointNav-v0", "mine.yml", "mine.yml"),  # -conf wins
    ]:
        manager = zoo.ZooExperimentManager(argparse.Namespace(), algo, env_id, "unused", config=config)
        assert manager.config == expected, (algo, env_id, config)


def test_import_registers_metadqn_and_the_env_ids() -> None:
    import gymnasium as gym
    from rl_zoo3.utils import ALGOS

    import sb3_maml.zoo  # noqa: F401

    assert ALGOS["metadqn"] is MetaDQN
    assert {"PointNav-v0", *UAV_ENV_IDS} <= set(gym.registry)


def test_env_ids_without_an_import_from_a_fresh_interpreter(tmp_path: Path) -> None:
    """``gym.make("package:EnvId")`` imports the package first, which registers the id (Gymnasium 1.x loads no plugins)."""
    code = (
        "import sys\n"
        "import gymnasium as gym\n"
        "for env_id in ('point_nav_env:PointNav-v0', 'uav_aoi_env:UavAoI-v0', 'uav_aoi_env:UavAoI10-v0'):\n"
        "    env = gym.make(env_id)\n"
        "    env.reset(seed=0)\n"
        "    print(env_id, env.unwrapped.__class__.__name__, env.spec.max_episode_steps)\n"
        "assert 'sb3_maml' not in sys.modules\n"
    )
    result = run("-c", code, cwd=tmp_path)
    assert result.stdout.splitlines() == [
        "point_nav_env:PointNav-v0 PointNavEnv None",
        "uav_aoi_env:UavAoI-v0 UavAoIEnv None",
        "uav_aoi_env:UavAoI10-v0 UavAoIEnv None",
    ]


def test_record_video_command_runs_this_module_under_any_interpreter() -> None:
    from sb3_maml.zoo import record_video_command

    this = [sys.executable, "-m", "sb3_maml.zoo", "record_video"]
    assert record_video_command(["python", "-m", "rl_zoo3.record_video", "-f", "logs"]) == [*this, "-f", "logs"]
    assert record_video_command((sys.executable, "-m", "rl_zoo3.record_video")) == this
    assert record_video_command(["/usr/bin/python3", "-u", "-m", "rl_zoo3.record_video", "-n", "5"], ["my_envs"]) == [
        sys.executable, "-u", "-m", "sb3_maml.zoo", "record_video", "--gym-packages", "my_envs", "-n", "5",
    ]  # fmt: skip
    assert record_video_command("python -m rl_zoo3.record_video --algo metadqn") == " ".join(
        [*this, "--algo", "metadqn"]
    ).replace(sys.executable, __import__("shlex").quote(sys.executable))
    for other in (["ffmpeg", "-i", "a.mp4"], ["python", "-m", "rl_zoo3.enjoy"], "echo rl_zoo3.record_video", None):
        assert record_video_command(other) == other


def test_record_training_redirects_every_subprocess_of_record_video() -> None:
    """A ``-m rl_zoo3.record_video`` run through ``subprocess.run`` with this interpreter still gets metadqn."""
    from sb3_maml.zoo import _record_video_through_this_module

    original = subprocess.Popen
    with _record_video_through_this_module([]):
        result = subprocess.run(
            [sys.executable, "-m", "rl_zoo3.record_video", "--help"], capture_output=True, text=True, check=True, timeout=300
        )
    assert subprocess.Popen is original
    assert "usage: python -m sb3_maml.zoo record_video" in result.stdout
    assert "metadqn" in result.stdout


def test_main_gives_back_what_it_replaces() -> None:
    import rl_zoo3.train
    from rl_zoo3.exp_manager import ExperimentManager

    from sb3_maml.zoo import ZooExperimentManager, main

    argv = list(sys.argv)
    with pytest.raises(ValueError, match="NoSuchEnv-v0 not found in gym registry"):
        main(["train", "--algo", "metadqn", "--env", "NoSuchEnv-v0", "-optimize", "--adapt-episodes", "2"])
    assert rl_zoo3.train.ExperimentManager is ExperimentManager
    assert sys.argv == argv
    assert (ZooExperimentManager.adapt_episodes, ZooExperimentManager.adapt_tasks) == (None, 1)


def test_zoo_usage(capsys: pytest.CaptureFixture[str]) -> None:
    from sb3_maml.zoo import main

    main(["--help"])
    usage = capsys.readouterr().out
    assert "usage: python -m sb3_maml.zoo COMMAND" in usage
    for command in (
        "train", "enjoy", "record_video", "record_training", "plot_train", "all_plots", "plot_from_file", "push_to_hub",
    ):  # fmt: skip
        assert f"  {command} " in usage, command
    for argv in ([], ["plot"]):
        with pytest.raises(SystemExit, match="usage"):
            main(argv)
    with pytest.raises(SystemExit, match="pass -optimize too"):
        main(["train", "--algo", "metadqn", "--adapt-episodes", "2"])
    with pytest.raises(SystemExit, match="--adapt-tasks must be an integer >= 1, got '0'"):
        main(["train", "--algo", "metadqn", "-optimize", "--adapt-episodes", "2", "--adapt-tasks", "0"])


def test_import_registers_the_sampler_and_converter() -> None:
    from rl_zoo3.hyperparams_opt import HYPERPARAMS_CONVERTER, HYPERPARAMS_SAMPLER

    from sb3_maml import zoo

    assert HYPERPARAMS_SAMPLER["metadqn"] is zoo.sample_metadqn_params
    assert HYPERPARAMS_CONVERTER["metadqn"] is zoo.convert_metadqn_params


def sampled_trials(n: int, n_timesteps: int = 1000) -> list:
    """``n`` trials of an in-memory study (random sampler, seed 0), each sampled by ``sample_metadqn_params``."""
    import optuna

    from sb3_maml.zoo import sample_metadqn_params

    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=0))
    trials = []
    for _ in range(n):
        trial = study.ask()
        trial.set_user_attr("n_timesteps", n_timesteps)
        trials.append((trial, sample_metadqn_params(trial, 0, 1, {"using_her_replay_buffer": False})))
    return trials


def test_sampler_gives_metadqn_arguments_and_the_converter_agrees() -> None:
    from sb3_maml.zoo import WARM_START_FRACTIONS, convert_metadqn_params

    arguments = set(inspect.signature(MetaDQN).parameters)
    seen: dict[str, set] = {"inner_loop": set(), "meta_algorithm": set(), "meta_gradient_steps": set()}
    for trial, hyperparams in sampled_trials(30):
        assert set(hyperparams) <= arguments, set(hyperparams) - arguments
        assert hyperparams["gamma"] == 1 - trial.params["one_minus_gamma"]
        assert hyperparams["batch_size"] == 2 ** trial.params["batch_size_pow"]
        assert ("inner_optimizer" in hyperparams) == (hyperparams["inner_loop"] == "paper")
        assert ("query_batch_size" in hyperparams) == (hyperparams["meta_gradient_steps"] > 1)
        fraction = trial.params["warm_start_fraction"]
        assert fraction in WARM_START_FRACTIONS
        assert hyperparams.get("warm_start_timesteps", 0) == round(fraction * 1000)
        assert trial.user_attrs["warm_start_timesteps"] == round(fraction * 1000)
        # RL Zoo's --trial-id loads a trial through the converter: the same arguments, the warm start as a fraction.
        converted = convert_metadqn_params(trial.params)
        assert converted.pop("warm_start_fraction") == fraction
        hyperparams.pop("warm_start_timesteps", None)
        assert converted == hyperparams
        for name, values in seen.items():
            values.add(hyperparams[name])
    assert seen == {"inner_loop": {"adaptation", "paper"}, "meta_algorithm": {"fomaml", "reptile"},
                    "meta_gradient_steps": {1, 4, 16}}  # fmt: skip


def test_sampled_arguments_build_a_metadqn() -> None:
    import uav_aoi_env

    for _, hyperparams in sampled_trials(3):
        model = MetaDQN("MlpPolicy", uav_aoi_env.UavAoIEnv(), **{**hyperparams, "buffer_size": 1000})
        assert model.inner_loop == hyperparams["inner_loop"]


def test_sampler_needs_the_budget_for_a_warm_start() -> None:
    import optuna

    from sb3_maml.zoo import sample_metadqn_params

    trial = optuna.trial.FixedTrial(
        {"train_freq": 1, "one_minus_gamma": 0.01, "batch_size_pow": 5, "learning_rate": 1e-4, "subsample_steps": 1,
         "exploration_fraction": 0.1, "exploration_final_eps": 0.05, "target_update_interval": 100, "net_arch": "small",
         "inner_learning_rate": 1e-4, "support_episodes": 1, "query_episodes": 1, "inner_loop": "adaptation",
         "meta_algorithm": "fomaml", "meta_gradient_steps": 1, "warm_start_fraction": 0.5}
    )  # fmt: skip
    with pytest.raises(ValueError, match="warm_start_fraction needs the trial's user attribute n_timesteps"):
        sample_metadqn_params(trial, 0, 1, {"using_her_replay_buffer": False})
    with pytest.raises(ValueError, match="replay_buffer_class must be None or ReplayBuffer"):
        sample_metadqn_params(trial, 0, 1, {"using_her_replay_buffer": True})


def zoo_manager(**kwargs):
    import argparse

    import uav_aoi_env  # noqa: F401
    from sb3_maml.zoo import ZooExperimentManager

    return ZooExperimentManager(argparse.Namespace(), "metadqn", "UavAoI-v0", "unused", **kwargs)


@pytest.mark.parametrize(("fraction", "expected"), [(0.25, 250), (0.0, 0)])
def test_warm_start_fraction_becomes_timesteps(fraction: float, expected: int) -> None:
    manager = zoo_manager(n_timesteps=1000)
    hyperparams, *_ = manager._preprocess_hyperparams(
        {"n_timesteps": 5000, "policy": "MlpPolicy", "warm_start_fraction": fraction}
    )
    assert hyperparams == {"policy": "MlpPolicy", "warm_start_timesteps": expected}


def test_warm_start_fraction_must_be_a_fraction() -> None:
    with pytest.raises(ValueError, match=r"warm_start_fraction must be a number in \[0, 1\), got 1.5"):
        zoo_manager()._preprocess_hyperparams({"n_timesteps": 100, "policy": "MlpPolicy", "warm_start_fraction": 1.5})


def test_best_hyperparams_yaml_round_trips() -> None:
    import torch as th
    from torch import nn

    from sb3_maml.zoo import best_hyperparams_yaml

    text = best_hyperparams_yaml(
        "UavAoI-v0",
        {"n_timesteps": 1000.0, "policy": "MlpPolicy", "env_kwargs": {"tasks": [object()]}, "gamma": 0.99},
        {"gamma": 0.9, "policy_kwargs": {"net_arch": [64, 64], "activation_fn": nn.ReLU}, "info_keywords": ("aoi",)},
    )
    assert text.startswith("# left out (not YAML; pass them on the command line again): env_kwargs\n")
    entry = yaml.safe_load(text)["UavAoI-v0"]
    assert entry == {"gamma": 0.9, "info_keywords": ["aoi"], "n_timesteps": 1000.0, "policy": "MlpPolicy",
                     "policy_kwargs": "dict(net_arch=[64, 64], activation_fn=nn.ReLU)"}  # fmt: skip
    assert eval(entry["policy_kwargs"], {"nn": nn, "th": th})["activation_fn"] is nn.ReLU


def test_adapting_evaluation_scores_adapted_models(monkeypatch: pytest.MonkeyPatch) -> None:
    import optuna
    from stable_baselines3.common.env_util import make_vec_env

    import uav_aoi_env
    from sb3_maml.zoo import AdaptingTrialEvalCallback

    pool = uav_aoi_env.paper_tasks(5, "train")[7:]
    eval_env = make_vec_env(uav_aoi_env.UavAoIEnv, env_kwargs={"tasks": pool}, seed=3)
    model = MetaDQN("MlpPolicy", uav_aoi_env.UavAoIEnv(), policy_kwargs={"net_arch": [16]}, meta_batch_size=2, seed=0)
    adapted_on = []
    adapt = MetaDQN.adapt

    def spy(self, env, **kwargs):
        adapted_on.append((env.env_method("get_task")[0], kwargs["n_episodes"]))
        return adapt(self, env, **kwargs)

    monkeypatch.setattr(MetaDQN, "adapt", spy)
    trial = optuna.create_study().ask()
    callback = AdaptingTrialEvalCallback(eval_env, trial, adapt_episodes=1, adapt_tasks=2, n_eval_episodes=1, eval_freq=1)
    callback.init_callback(model)
    assert len(callback.tasks) == 2 and all(task in pool for task in callback.tasks)
    returns = callback.adapted_returns()
    # Each task set before its adaptation, one adaptation episode each (set_task acts at the adaptation's reset).
    assert adapted_on == [(task, 1) for task in callback.tasks]
    assert len(returns) == 2 and all(-3000 < value < 0 for value in returns)
    assert callback.on_step()
    assert trial.user_attrs["score"] == "mean return after 1 adaptation episodes on 2 tasks"
    # The same seed gives the same tasks: every trial of a study scores the same ones.
    again = AdaptingTrialEvalCallback(make_vec_env(uav_aoi_env.UavAoIEnv, env_kwargs={"tasks": pool}, seed=3),
                                      trial, adapt_episodes=1, adapt_tasks=2)  # fmt: skip
    again.init_callback(model)
    assert again.tasks == callback.tasks
    with pytest.raises(ValueError, match="adapt_episodes must be an integer >= 1, got 0"):
        AdaptingTrialEvalCallback(eval_env, trial, adapt_episodes=0, adapt_tasks=1)


TINY = ["policy_kwargs:dict(net_arch=[16])", "learning_starts:10"]
TINY_META = [*TINY, "meta_batch_size:2", "support_episodes:1", "query_episodes:1"]


def run(*arguments: str, timeout: float = 300, cwd: Path = ROOT, **env: str) -> subprocess.CompletedProcess:
    """``python ARGUMENTS`` in ``cwd``, one torch thread, no display, ``env`` added; fails on a non-zero exit."""
    result = subprocess.run(
        [sys.executable, *arguments], capture_output=True, text=True, cwd=cwd, timeout=timeout, check=False,
        env={**os.environ, "OMP_NUM_THREADS": "1", "MPLBACKEND": "Agg", **env},
    )  # fmt: skip
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-2000:]
    return result


def zoo_train(algo: str, log_folder: Path, *options: str) -> subprocess.CompletedProcess:
    """
    A tiny ``python -m sb3_maml.zoo train`` run (400 steps, a 16-unit network) into ``log_folder``, with
    neither ``-conf`` nor ``--gym-packages``: the package's hyperparameter file and env ids.
    """
    return run(
        "-m", "sb3_maml.zoo", "train", "--algo", algo, "--env", "UavAoI-v0",
        "-n", "400", "--seed", "0", "-f", str(log_folder), *options,
        "--hyperparams", *(TINY_META if algo == "metadqn" else TINY),
    )  # fmt: skip


@pytest.mark.parametrize("algo", ["metadqn", "dqn"])
def test_zoo_train(algo: str, tmp_path: Path) -> None:
    result = zoo_train(algo, tmp_path, "--eval-freq", "-1")
    assert f"Loading hyperparameters from: {HYPERPARAMS / ('metadqn.yml' if algo == 'metadqn' else 'multitask_dqn.yml')}" in (
        result.stdout
    )
    model_path = tmp_path / algo / "UavAoI-v0_1" / "UavAoI-v0.zip"
    assert model_path.is_file()
    model = (MetaDQN if algo == "metadqn" else DQN).load(model_path)
    assert model.num_timesteps >= 400
    # The file's settings, less the --hyperparams overrides.
    assert model.gamma == 0.99 and model.buffer_size == 100_000
    resample = ", 'resample_tasks': True" if algo == "dqn" else ""
    assert f"env_kwargs={{'num_devices': 5, 'tasks': 'paper-train'{resample}}}" in result.stdout


def test_zoo_train_refuses_save_replay_buffer_before_training(tmp_path: Path) -> None:
    """MetaDQN's adaptation loop keeps no replay buffer: --save-replay-buffer is refused before any step, not after."""
    arguments = [
        "-m", "sb3_maml.zoo", "train", "--algo", "metadqn", "--env", "UavAoI-v0", "-n", "400", "--seed", "0",
        "-f", str(tmp_path), "--eval-freq", "-1", "--save-replay-buffer",
        "--hyperparams", *TINY_META, "inner_loop:'adaptation'",
    ]  # fmt: skip
    result = subprocess.run(
        [sys.executable, *arguments], capture_output=True, text=True, cwd=ROOT, timeout=300, check=False,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )  # fmt: skip
    assert result.returncode != 0
    assert "--save-replay-buffer saves the model's replay buffer, but MetaDQN with inner_loop='adaptation'" in result.stderr
    assert not list(tmp_path.rglob("*.zip"))  # no model: it stopped before training


# A package of someone else's, registering an env id of its own: --gym-packages and -conf as in RL Zoo.
OTHER_PACKAGE = """
from gymnasium.envs.registration import register

register(id="OtherNav-v0", entry_point="point_nav_env.env:PointNavEnv", kwargs={"step_size": 0.2})
"""
OTHER_CONF = """
OtherNav-v0:
  n_timesteps: 300
  policy: MlpPolicy
  policy_kwargs: "dict(net_arch=[8])"
  meta_batch_size: 2
  support_episodes: 1
  query_episodes: 1
  learning_starts: 10
"""


def test_zoo_train_with_another_package_and_conf(tmp_path: Path) -> None:
    (tmp_path / "other_envs.py").write_text(OTHER_PACKAGE)
    (tmp_path / "other.yml").write_text(OTHER_CONF)
    result = run(
        "-m", "sb3_maml.zoo", "train", "--algo", "metadqn", "--env", "OtherNav-v0", "--gym-packages", "other_envs",
        "-conf", "other.yml", "--seed", "0", "-f", "logs", "--eval-freq", "-1", cwd=tmp_path, PYTHONPATH=str(tmp_path),
    )  # fmt: skip
    assert "Loading hyperparameters from: other.yml" in result.stdout
    model = MetaDQN.load(tmp_path / "logs" / "metadqn" / "OtherNav-v0_1" / "OtherNav-v0.zip")
    assert model.meta_batch_size == 2 and model.policy.q_net.q_net[0].out_features == 8
    assert model.num_timesteps >= 300


@pytest.mark.timeout(600)
def test_zoo_optimize_fails_a_trial_on_a_configuration_error(tmp_path: Path) -> None:
    """RL Zoo prunes a trial whose training raises a ValueError; one of this project's fails the trial with its message."""
    import optuna

    from sb3_maml.zoo import main

    pool = "tasks:__import__('point_nav_env').goal_tasks('train')"
    storage = str(tmp_path / "study.log")
    with pytest.raises(ValueError, match=r"n must be an integer in \[1, 2\] \(the pool size\), got 3"):
        main([
            "train", "--algo", "metadqn", "--env", "PointNav-v0", "-n", "200", "--seed", "0", "-f", str(tmp_path),
            "-optimize", "--n-trials", "2", "--sampler", "random", "--pruner", "none", "--n-evaluations", "1",
            "--eval-episodes", "1", "--no-optim-plots", "--storage", storage, "--study-name", "too-few-tasks",
            # 3 adaptation tasks from an evaluation pool of 2: a configuration error, found at the first evaluation.
            "--adapt-episodes", "1", "--adapt-tasks", "3", "--env-kwargs", f"{pool}[:38]", "--eval-env-kwargs", f"{pool}[38:]",
            "--hyperparams", *TINY_META,
        ])  # fmt: skip
    study = optuna.load_study(
        study_name="too-few-tasks", storage=optuna.storages.JournalStorage(optuna.storages.journal.JournalFileBackend(storage))
    )
    assert [trial.state for trial in study.trials] == [optuna.trial.TrialState.FAIL]


@pytest.fixture(scope="module")
def metadqn_logs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """RL Zoo's log folder of a tiny MetaDQN run, evaluated twice (two episodes each) on the way."""
    log_folder = tmp_path_factory.mktemp("zoo_logs")
    zoo_train("metadqn", log_folder, "--eval-freq", "200", "--eval-episodes", "2")
    return log_folder


def test_zoo_enjoy(metadqn_logs: Path) -> None:
    result = run(
        "-m", "sb3_maml.zoo", "enjoy", "--algo", "metadqn", "--env", "UavAoI-v0",
        "-f", str(metadqn_logs), "-n", "150", "--no-render", "--seed", "0",
    )  # fmt: skip
    assert f"Loading {metadqn_logs / 'metadqn' / 'UavAoI-v0_1' / 'UavAoI-v0.zip'}" in result.stdout
    # 150 steps hold one whole 100-step episode.
    assert "Episode Length 100" in result.stdout, result.stdout[-2000:]
    assert "1 Episodes" in result.stdout


# plot_train ends in plt.show(), which draws nothing under Agg: save the figure there instead.
SAVE_ON_SHOW = """
import runpy, sys
import matplotlib.pyplot as plt
out = sys.argv.pop(1)
def show(*args, **kwargs):
    plt.savefig(out)
    print("lines:", len(plt.gca().get_lines()))
plt.show = show
runpy.run_module("rl_zoo3.plots.plot_train", run_name="__main__", alter_sys=True)
"""


def test_zoo_plot_train(metadqn_logs: Path, tmp_path: Path) -> None:
    figure = tmp_path / "train.png"
    result = run("-c", SAVE_ON_SHOW, str(figure), "-a", "metadqn", "-e", "UavAoI-v0", "-f", str(metadqn_logs), "-w", "1")
    assert figure.stat().st_size > 0
    # One curve for the run, drawn from the episodes of its Monitor file (past a JSON line and a CSV header).
    monitor = (metadqn_logs / "metadqn" / "UavAoI-v0_1" / "0.monitor.csv").read_text().splitlines()
    assert len(monitor) > 2, monitor
    assert "lines: 1" in result.stdout, result.stdout[-2000:]


def test_zoo_all_plots(metadqn_logs: Path, tmp_path: Path) -> None:
    out = tmp_path / "results"
    result = run(
        "-m", "rl_zoo3.plots.all_plots", "-a", "metadqn", "-e", "UavAoI-v0",
        "-f", str(metadqn_logs), "--no-display", "-o", str(out),
    )  # fmt: skip
    # The table's row holds the last evaluation's mean return: a number, not the 0.0 of a run without evaluations.
    row = next(line for line in result.stdout.splitlines() if line.startswith("|UavAoI-v0"))
    assert "0.0 +/- 0.0" not in row, result.stdout
    assert out.with_suffix(".pkl").is_file()


def video_frames(path: Path) -> int:
    import imageio_ffmpeg

    frames, _ = imageio_ffmpeg.count_frames_and_secs(str(path))
    return frames


ZOO_ENV = ("--algo", "metadqn", "--env", "UavAoI-v0")


@pytest.mark.timeout(600)
def test_zoo_record_video(metadqn_logs: Path, tmp_path: Path) -> None:
    # --gym-packages is still taken (the package registers its ids once).
    run("-m", "sb3_maml.zoo", "record_video", *ZOO_ENV, "--gym-packages", "uav_aoi_env", "-f", str(metadqn_logs), "-n", "30",
        "-o", str(tmp_path))  # fmt: skip
    (video,) = tmp_path.glob("*.mp4")
    assert video.name == "final-model-metadqn-UavAoI-v0-step-0-to-step-30.mp4"
    # The recorder keeps the frame of the reset and one per step.
    assert video_frames(video) == 31


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_zoo_record_training(metadqn_logs: Path, tmp_path: Path) -> None:
    result = run("-m", "sb3_maml.zoo", "record_training", *ZOO_ENV, "-f", str(metadqn_logs), "-n", "20", "-o", str(tmp_path))
    # One video per saved model (the last and the best of the evaluations), joined with their names drawn on.
    names = sorted(path.name for path in tmp_path.glob("*.mp4"))
    assert names == [
        "best-model-metadqn-UavAoI-v0-step-0-to-step-20.mp4",
        "final-model-metadqn-UavAoI-v0-step-0-to-step-20.mp4",
        "training.mp4",
    ], result.stdout[-2000:]
    assert video_frames(tmp_path / "training.mp4") == 2 * 21


def test_zoo_plot_from_file(metadqn_logs: Path, tmp_path: Path) -> None:
    import shutil

    # plot_from_file aggregates over runs and needs two at least (all_plots reduces a lone run's last
    # evaluation to a number, which plot_from_file skips): the run, twice.
    logs = tmp_path / "logs"
    for exp_id in (1, 2):
        shutil.copytree(metadqn_logs / "metadqn" / "UavAoI-v0_1", logs / "metadqn" / f"UavAoI-v0_{exp_id}")
    results = tmp_path / "results"
    run("-m", "sb3_maml.zoo", "all_plots", "-a", "metadqn", "-e", "UavAoI-v0", "-f", str(logs),
        "--no-display", "-o", str(results))  # fmt: skip
    figure = tmp_path / "from_file.png"
    result = run("-m", "sb3_maml.zoo", "plot_from_file", "-i", str(results), "-o", str(figure), "--format", "png")
    assert figure.stat().st_size > 0
    # The table of the file: one row for the run, its last evaluation's return.
    row = next(line for line in result.stdout.splitlines() if line.startswith("|UavAoI-v0"))
    assert "0.0 +/- 0.0" not in row, result.stdout


# Runs RL Zoo's push_to_hub with the Hub's client replaced by one that records, so that everything but
# the network runs: loading the model, the local repository, the evaluation and the model card.
PUSH_WITHOUT_NETWORK = """
import json, os, sys
import huggingface_hub
calls = []
class LocalApi:
    def __init__(self, *args, **kwargs):
        pass
    def create_repo(self, repo_id, **kwargs):
        calls.append(["create_repo", repo_id])
        return f"https://huggingface.co/{repo_id}"
    def snapshot_download(self, repo_id, local_dir, **kwargs):  # a new, empty repository
        calls.append(["snapshot_download", repo_id])
        os.makedirs(local_dir, exist_ok=True)
    def upload_folder(self, repo_id, folder_path, **kwargs):
        calls.append(["upload_folder", repo_id, str(folder_path)])
huggingface_hub.HfApi = LocalApi
from sb3_maml.zoo import main
main(["push_to_hub", *sys.argv[1:]])
print("CALLS", json.dumps(calls))
"""


@pytest.mark.timeout(600)
def test_zoo_push_to_hub_without_uploading(metadqn_logs: Path, tmp_path: Path) -> None:
    result = run("-c", PUSH_WITHOUT_NETWORK, *ZOO_ENV, "-f", str(metadqn_logs), "-orga", "someone", "--no-render",
                 cwd=tmp_path, HF_HUB_OFFLINE="1")  # fmt: skip
    calls = json.loads(result.stdout.split("CALLS ", 1)[1])
    repo = tmp_path / "hub" / "metadqn-UavAoI-v0"
    assert calls == [
        ["create_repo", "someone/metadqn-UavAoI-v0"],
        ["snapshot_download", "someone/metadqn-UavAoI-v0"],
        ["upload_folder", "someone/metadqn-UavAoI-v0", "hub/metadqn-UavAoI-v0"],
    ]
    assert MetaDQN.load(repo / "metadqn-UavAoI-v0.zip").num_timesteps >= 400
    card = (repo / "README.md").read_text()
    assert "# **MetaDQN** Agent playing **UavAoI-v0**" in card and "mean_reward" in card
    assert json.loads((repo / "results.json").read_text())["n_eval_episodes"] == 10


@pytest.mark.timeout(900)
def test_zoo_optimize_metadqn(tmp_path: Path) -> None:
    validation = "__import__('uav_aoi_env').paper_tasks(5, 'train')"
    result = run(
        "-m", "sb3_maml.zoo", "train", *ZOO_ENV,
        "-n", "200", "--seed", "0", "-f", str(tmp_path), "-optimize", "--n-trials", "2", "--sampler", "random",
        "--pruner", "median", "--n-evaluations", "1", "--eval-episodes", "1", "--no-optim-plots",
        "--storage", str(tmp_path / "study.log"), "--study-name", "metadqn-uav",
        "--adapt-episodes", "1", "--adapt-tasks", "2",
        "--env-kwargs", "num_devices:5", f"tasks:{validation}[:7]",
        "--eval-env-kwargs", "num_devices:5", f"tasks:{validation}[7:]",
        "--hyperparams", *TINY, "meta_batch_size:2",
    )  # fmt: skip
    (report,) = (tmp_path / "metadqn").glob("report_UavAoI-v0_2-trials-200-random-median_*.csv")
    import pandas as pd

    trials = pd.read_csv(report)
    assert list(trials["state"]) == ["COMPLETE", "COMPLETE"], trials
    assert set(trials["user_attrs_score"]) == {"mean return after 1 adaptation episodes on 2 tasks"}
    for name in ("learning_rate", "inner_learning_rate", "support_episodes", "query_episodes", "inner_loop",
                 "meta_algorithm", "meta_gradient_steps", "warm_start_fraction", "one_minus_gamma", "net_arch"):  # fmt: skip
        assert f"params_{name}" in trials.columns, name
    # The best trial as a hyperparameter file: printed and saved beside the report.
    best = report.with_suffix(".yml")
    assert "Best hyperparameters (-conf " + str(best) in result.stdout
    saved = best.read_text()
    assert saved.startswith("# best trial ")
    # The --env-kwargs tasks are Python objects, which a YAML file cannot hold: named, not written.
    assert "# left out (not YAML; pass them on the command line again): env_kwargs" in saved
    assert saved.split("\n", 1)[1] in result.stdout
    entry = yaml.safe_load(saved)["UavAoI-v0"]
    best_row = trials.loc[trials["value"].idxmax()]
    assert entry["inner_loop"] == best_row["params_inner_loop"]
    assert entry["learning_rate"] == pytest.approx(best_row["params_learning_rate"])
    assert entry["warm_start_fraction"] == best_row["params_warm_start_fraction"]
    assert set(entry) - ZOO_KEYS - {"warm_start_fraction"} <= set(inspect.signature(MetaDQN).parameters)
    # The study lives in the journal file, under its name.
    import optuna

    storage = optuna.storages.JournalStorage(optuna.storages.journal.JournalFileBackend(str(tmp_path / "study.log")))
    assert len(optuna.load_study(study_name="metadqn-uav", storage=storage).trials) == 2
