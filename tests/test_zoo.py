"""RL Zoo integration: the hyperparameter files and a tiny training run through RL Zoo's own entry."""

from __future__ import annotations

import inspect
import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from stable_baselines3 import DQN

from sb3_maml import MetaDQN

ROOT = Path(__file__).resolve().parents[1]
HYPERPARAMS = ROOT / "examples" / "hyperparams"
# Keys RL Zoo consumes itself instead of passing them to the constructor.
ZOO_KEYS = {"n_timesteps", "env_kwargs", "n_envs", "normalize", "env_wrapper", "callback", "frame_stack", "vec_env_wrapper"}


@pytest.mark.parametrize(("file_name", "algo"), [("metadqn.yml", MetaDQN), ("dqn.yml", DQN)])
def test_every_yaml_key_is_a_constructor_argument(file_name: str, algo: type) -> None:
    config = yaml.safe_load((HYPERPARAMS / file_name).read_text())
    assert set(config) == {"UavAoI-v0", "UavAoI10-v0"}
    arguments = set(inspect.signature(algo.__init__).parameters)
    for env_id, hyperparams in config.items():
        unknown = set(hyperparams) - ZOO_KEYS - arguments
        assert not unknown, f"{file_name}[{env_id}]: {unknown}"
        assert hyperparams["env_kwargs"]["num_devices"] == (10 if env_id == "UavAoI10-v0" else 5)
        # The paper's settings.
        assert hyperparams["learning_rate"] == 1e-4
        assert hyperparams["buffer_size"] == 100_000
        assert hyperparams["gamma"] == 0.99
        assert "net_arch=[256, 256]" in hyperparams["policy_kwargs"]
        if algo is MetaDQN:
            assert hyperparams["inner_learning_rate"] == 1e-4
            assert hyperparams["meta_batch_size"] == 6


@pytest.mark.parametrize("file_name", ["metadqn.yml", "dqn.yml"])
def test_yaml_files_agree_with_the_example_settings(file_name: str, import_example) -> None:
    paper_settings = import_example("paper_settings")
    import torch as th
    from torch import nn

    settings = dict(paper_settings.DQN_SETTINGS)
    for env_id, hyperparams in yaml.safe_load((HYPERPARAMS / file_name).read_text()).items():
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


def test_import_registers_metadqn() -> None:
    from rl_zoo3.utils import ALGOS

    import sb3_maml.zoo  # noqa: F401

    assert ALGOS["metadqn"] is MetaDQN


@pytest.mark.parametrize("algo", ["metadqn", "dqn"])
def test_zoo_train(algo: str, tmp_path: Path) -> None:
    overrides = ["policy_kwargs:dict(net_arch=[16])", "learning_starts:10"]
    if algo == "metadqn":
        overrides += ["meta_batch_size:2", "support_episodes:1", "query_episodes:1"]
    command = [
        sys.executable, "-m", "sb3_maml.zoo", "train",
        "--algo", algo, "--env", "UavAoI-v0", "--gym-packages", "uav_aoi_env",
        "-conf", str(HYPERPARAMS / f"{algo}.yml"),
        "-n", "400", "--eval-freq", "-1", "--seed", "0", "-f", str(tmp_path),
        "--hyperparams", *overrides,
    ]  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    result = subprocess.run(command, capture_output=True, text=True, cwd=ROOT, env=env, timeout=300, check=False)
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-2000:]
    model_path = tmp_path / algo / "UavAoI-v0_1" / "UavAoI-v0.zip"
    assert model_path.is_file()
    model = (MetaDQN if algo == "metadqn" else DQN).load(model_path)
    assert model.num_timesteps >= 400
