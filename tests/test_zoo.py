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
    arguments = set(inspect.signature(algo).parameters)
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


def test_zoo_usage(capsys: pytest.CaptureFixture[str]) -> None:
    from sb3_maml.zoo import main

    main(["--help"])
    assert "usage: python -m sb3_maml.zoo {train,enjoy}" in capsys.readouterr().out
    for argv in ([], ["plot"]):
        with pytest.raises(SystemExit, match="usage"):
            main(argv)


TINY = ["policy_kwargs:dict(net_arch=[16])", "learning_starts:10"]
TINY_META = [*TINY, "meta_batch_size:2", "support_episodes:1", "query_episodes:1"]


def run(*arguments: str, timeout: float = 300) -> subprocess.CompletedProcess:
    """``python ARGUMENTS`` from the repository root, one torch thread, no display; fails on a non-zero exit."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MPLBACKEND": "Agg"}
    result = subprocess.run(
        [sys.executable, *arguments], capture_output=True, text=True, cwd=ROOT, env=env, timeout=timeout, check=False
    )
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-2000:]
    return result


def zoo_train(algo: str, log_folder: Path, *options: str) -> subprocess.CompletedProcess:
    """A tiny ``python -m sb3_maml.zoo train`` run (400 steps, a 16-unit network) into ``log_folder``."""
    return run(
        "-m", "sb3_maml.zoo", "train",
        "--algo", algo, "--env", "UavAoI-v0", "--gym-packages", "uav_aoi_env",
        "-conf", str(HYPERPARAMS / f"{algo}.yml"),
        "-n", "400", "--seed", "0", "-f", str(log_folder), *options,
        "--hyperparams", *(TINY_META if algo == "metadqn" else TINY),
    )  # fmt: skip


@pytest.mark.parametrize("algo", ["metadqn", "dqn"])
def test_zoo_train(algo: str, tmp_path: Path) -> None:
    zoo_train(algo, tmp_path, "--eval-freq", "-1")
    model_path = tmp_path / algo / "UavAoI-v0_1" / "UavAoI-v0.zip"
    assert model_path.is_file()
    model = (MetaDQN if algo == "metadqn" else DQN).load(model_path)
    assert model.num_timesteps >= 400


@pytest.fixture(scope="module")
def metadqn_logs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """RL Zoo's log folder of a tiny MetaDQN run, evaluated twice (two episodes each) on the way."""
    log_folder = tmp_path_factory.mktemp("zoo_logs")
    zoo_train("metadqn", log_folder, "--eval-freq", "200", "--eval-episodes", "2")
    return log_folder


def test_zoo_enjoy(metadqn_logs: Path) -> None:
    result = run(
        "-m", "sb3_maml.zoo", "enjoy",
        "--algo", "metadqn", "--env", "UavAoI-v0", "--gym-packages", "uav_aoi_env",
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
