"""
RL Baselines3 Zoo integration.

Importing this module adds ``MetaDQN`` to ``rl_zoo3.ALGOS`` under ``"metadqn"``, its Optuna sampler
(``sample_metadqn_params``) and converter (``convert_metadqn_params``) to RL Zoo's
``HYPERPARAMS_SAMPLER`` and ``HYPERPARAMS_CONVERTER``, and the project's env ids (``UavAoI-v0``,
``UavAoI10-v0``, ``PointNav-v0``) to Gymnasium's registry. Running it hands the command line to RL Zoo's
own entry points, every one of them with ``metadqn`` and the env ids registered:

.. code-block:: bash

    python -m sb3_maml.zoo train --algo metadqn --env UavAoI-v0
    python -m sb3_maml.zoo enjoy --algo metadqn --env UavAoI-v0 -f logs/
    python -m sb3_maml.zoo record_video --algo metadqn --env UavAoI-v0 -f logs/

``python -m sb3_maml.zoo --help`` lists the commands; ``python -m sb3_maml.zoo COMMAND --help`` prints
RL Zoo's help of one. Beyond RL Zoo's own options:

- ``train`` reads its hyperparameters, without ``-conf``, from the package's files
  (``sb3_maml/hyperparams``, ``HYPERPARAMS_FOLDER``): ``metadqn.yml`` for ``--algo metadqn``, and
  ``multitask_dqn.yml`` (the multi-task baseline) for ``--algo dqn`` on the project's env ids; ``--algo dqn``
  on any other env keeps RL Zoo's own ``dqn.yml``, and ``-conf`` overrides them all;
- ``record_video``, ``record_training`` and ``push_to_hub`` take ``--gym-packages`` (as ``train`` and
  ``enjoy`` do), so that another package registers its env ids first;
- ``record_training`` records each model with ``python -m sb3_maml.zoo record_video`` (RL Zoo runs
  ``python -m rl_zoo3.record_video``, which knows no ``metadqn``) and, where no ``ffmpeg`` is on the
  ``PATH``, joins the videos with the ``ffmpeg`` binary of the ``imageio-ffmpeg`` wheel;
- ``train -optimize`` with ``--adapt-episodes K`` scores each trial by the mean return after ``K``
  adaptation episodes (``MetaDQN.adapt``) on ``--adapt-tasks`` tasks of the evaluation env's pool
  (``--eval-env-kwargs`` names it), instead of RL Zoo's default, the return of the meta-trained weights
  θ themselves; after the study it prints the best trial's hyperparameters as a YAML entry for
  ``-conf`` and saves them beside RL Zoo's report (``report_....yml``);
- in ``train -optimize``, a ``ValueError`` that this project's code raises during a trial (a
  configuration it refuses) fails the trial, and the study, with its message; RL Zoo prunes a trial on
  any ``ValueError`` of its training, which would hide the error behind pruned trials;
- ``warm_start_fraction`` in a hyperparameter file (or from the sampler) sets MetaDQN's
  ``warm_start_timesteps`` to that fraction of the run's ``n_timesteps``.

Needs the ``zoo`` extra: ``pip install "SOURCE[zoo]"``, where ``SOURCE`` is the wheel, the sdist or a clone.
"""

from __future__ import annotations

import contextlib
import importlib
import inspect
import io
import os
import pickle
import runpy
import shlex
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Iterator, Sequence
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np
import optuna
import yaml
from rl_zoo3 import exp_manager as zoo_exp_manager
from rl_zoo3.callbacks import TrialEvalCallback
from rl_zoo3.exp_manager import ExperimentManager
from rl_zoo3.hyperparams_opt import HYPERPARAMS_CONVERTER, HYPERPARAMS_SAMPLER, convert_offpolicy_params
from rl_zoo3.utils import ALGOS
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.vec_env import VecEnv

from sb3_maml.metadqn import MetaDQN

ALGO_NAME = "metadqn"

# The hyperparameter files of the package (package data), train's -conf where the command line gives none.
HYPERPARAMS_FOLDER = Path(__file__).resolve().parent / "hyperparams"
METADQN_HYPERPARAMS = HYPERPARAMS_FOLDER / "metadqn.yml"
# The multi-task DQN baseline on the project's env ids; named so as not to stand in for RL Zoo's dqn.yml.
MULTITASK_DQN_HYPERPARAMS = HYPERPARAMS_FOLDER / "multitask_dqn.yml"
# The packages that register the project's env ids, which importing this module imports.
ENV_PACKAGES = ("uav_aoi_env", "point_nav_env")
# The top-level packages of this project: a ValueError raised in their code is a configuration error.
PROJECT_PACKAGES = ("sb3_maml", *ENV_PACKAGES)

# The search space of sample_metadqn_params beyond RL Zoo's DQN sampler (the docs list it whole).
SUPPORT_EPISODES = (1, 2, 5, 10)
QUERY_EPISODES = (1, 2, 5)
INNER_LOOPS = ("adaptation", "paper")
INNER_OPTIMIZERS = ("sgd", "adam")
META_ALGORITHMS = ("fomaml", "reptile")
META_GRADIENT_STEPS = (1, 4, 16)
WARM_START_FRACTIONS = (0.0, 0.25, 0.5, 0.75)
NET_ARCHS = ("small", "medium", "big")

# RL Zoo's commands: name -> (module, function, what it does). A function of None runs the module as a script.
COMMANDS: dict[str, tuple[str, str | None, str]] = {
    "train": ("rl_zoo3.train", "train", "train an agent, or tune its hyperparameters with -optimize"),
    "enjoy": ("rl_zoo3.enjoy", "enjoy", "run a trained agent"),
    "record_video": ("rl_zoo3.record_video", None, "record a video of a trained agent"),
    "record_training": ("rl_zoo3.record_training", None, "record a video of every checkpoint of a run, joined"),
    "plot_train": ("rl_zoo3.plots.plot_train", "plot_train", "plot the training returns of the Monitor files"),
    "all_plots": ("rl_zoo3.plots.all_plots", "all_plots", "plot the evaluations of runs and save them to a file"),
    "plot_from_file": ("rl_zoo3.plots.plot_from_file", "plot_from_file", "plot and tabulate a file of all_plots"),
    "push_to_hub": ("rl_zoo3.push_to_hub", None, "evaluate a trained agent and upload it to the Hugging Face Hub"),
}
# The commands that build the env from its id and have no --gym-packages of their own.
_GYM_PACKAGES_ADDED = ("record_video", "record_training", "push_to_hub")


def convert_metadqn_params(sampled_params: dict[str, Any]) -> dict[str, Any]:
    """
    The MetaDQN hyperparameters of a trial's sampled values (``trial.params`` of ``sample_metadqn_params``).

    The DQN part is converted as RL Zoo converts DQN's (``gamma`` from ``one_minus_gamma``, ``batch_size``
    from ``batch_size_pow``, ``gradient_steps`` from ``train_freq`` and ``subsample_steps``, ``net_arch``
    by name); more than one meta-gradient step takes each on a fresh minibatch of ``batch_size`` query
    transitions. ``warm_start_fraction`` stays a fraction: ``sb3_maml.zoo``'s experiment manager turns it
    into ``warm_start_timesteps`` once the run's ``n_timesteps`` is known.
    """
    hyperparams = convert_offpolicy_params(dict(sampled_params))
    if hyperparams.get("meta_gradient_steps", 1) > 1:
        hyperparams["query_batch_size"] = hyperparams["batch_size"]
    return hyperparams


def sample_metadqn_params(trial: optuna.Trial, n_actions: int, n_envs: int, additional_args: dict) -> dict[str, Any]:
    """
    Sampler for MetaDQN hyperparameters, with RL Zoo's sampler signature: DQN's (as RL Zoo's DQN sampler
    draws them, the learning rate being the meta learning rate β) and MetaDQN's own.

    The warm start is sampled as a fraction of the trial's ``n_timesteps``, which ``sb3_maml.zoo``'s
    experiment manager stores in the trial's user attribute ``n_timesteps``.

    :param trial: the Optuna trial
    :param n_actions: unused (continuous action noise)
    :param n_envs: unused (MetaDQN trains on one env)
    :param additional_args: RL Zoo's extra arguments (HER replay buffers, which MetaDQN does not support)
    :return: the constructor arguments of the trial
    """
    if additional_args.get("using_her_replay_buffer"):
        raise ValueError("replay_buffer_class must be None or ReplayBuffer for MetaDQN, got HerReplayBuffer")
    train_freq = trial.suggest_int("train_freq", 1, 8)
    params: dict[str, Any] = {
        "one_minus_gamma": trial.suggest_float("one_minus_gamma", 1e-4, 0.03, log=True),
        "batch_size_pow": trial.suggest_int("batch_size_pow", 5, 8),
        "learning_rate": trial.suggest_float("learning_rate", 1e-5, 1e-2, log=True),
        "train_freq": train_freq,
        "subsample_steps": trial.suggest_int("subsample_steps", 1, train_freq),
        "exploration_fraction": trial.suggest_float("exploration_fraction", 0.0, 0.5),
        "exploration_final_eps": trial.suggest_float("exploration_final_eps", 0.0, 0.2),
        "target_update_interval": trial.suggest_int("target_update_interval", 1, 20_000, log=True),
        "net_arch": trial.suggest_categorical("net_arch", list(NET_ARCHS)),
        "inner_learning_rate": trial.suggest_float("inner_learning_rate", 1e-5, 1e-2, log=True),
        "support_episodes": trial.suggest_categorical("support_episodes", list(SUPPORT_EPISODES)),
        "query_episodes": trial.suggest_categorical("query_episodes", list(QUERY_EPISODES)),
        "inner_loop": trial.suggest_categorical("inner_loop", list(INNER_LOOPS)),
        "meta_algorithm": trial.suggest_categorical("meta_algorithm", list(META_ALGORITHMS)),
        "meta_gradient_steps": trial.suggest_categorical("meta_gradient_steps", list(META_GRADIENT_STEPS)),
        "warm_start_fraction": trial.suggest_categorical("warm_start_fraction", list(WARM_START_FRACTIONS)),
    }
    if params["inner_loop"] == "paper":
        # The adaptation loop steps with the adaptation's optimizer: inner_optimizer is the paper loop's.
        params["inner_optimizer"] = trial.suggest_categorical("inner_optimizer", list(INNER_OPTIMIZERS))
    hyperparams = convert_metadqn_params(params)
    fraction = hyperparams.pop("warm_start_fraction")
    if fraction > 0:
        budget = trial.user_attrs.get("n_timesteps")
        if budget is None:
            raise ValueError(
                "warm_start_fraction needs the trial's user attribute n_timesteps, got none: "
                "run the optimization through python -m sb3_maml.zoo train"
            )
        hyperparams["warm_start_timesteps"] = round(fraction * budget)
    trial.set_user_attr("gamma", hyperparams["gamma"])
    trial.set_user_attr("batch_size", hyperparams["batch_size"])
    trial.set_user_attr("warm_start_timesteps", hyperparams.get("warm_start_timesteps", 0))
    return hyperparams


class AdaptingTrialEvalCallback(TrialEvalCallback):
    """
    RL Zoo's trial evaluation, scored after adaptation: every evaluation adapts a copy of the model's
    current weights θ (``MetaDQN.adapt``, a plain ``DQN``) for ``adapt_episodes`` episodes on each of
    ``adapt_tasks`` tasks of the evaluation env's pool, evaluates each adapted ``DQN`` for
    ``n_eval_episodes`` episodes on its task, and reports the mean return over the tasks to the trial
    (``last_mean_reward``). The tasks are drawn once, with the evaluation env's ``sample_tasks``, so
    that every evaluation of a trial scores the same ones.

    :param eval_env: the evaluation env, whose base env implements the task protocol
    :param trial: the Optuna trial
    :param adapt_episodes: adaptation episodes per task (``MetaDQN.adapt``'s ``n_episodes``)
    :param adapt_tasks: how many tasks of the evaluation env's pool to adapt on
    :param n_eval_episodes: evaluation episodes of each adapted model
    :param eval_freq: evaluate every ``eval_freq`` calls of the callback
    :param deterministic: greedy evaluation actions
    :param verbose: verbosity
    :param best_model_save_path: unused (an adapted model is not the trial's model); kept for RL Zoo's call
    :param log_path: unused, as ``best_model_save_path``
    """

    def __init__(
        self,
        eval_env: VecEnv,
        trial: optuna.Trial,
        adapt_episodes: int,
        adapt_tasks: int,
        n_eval_episodes: int = 5,
        eval_freq: int = 10000,
        deterministic: bool = True,
        verbose: int = 0,
        best_model_save_path: str | None = None,
        log_path: str | None = None,
    ) -> None:
        for name, value in (("adapt_episodes", adapt_episodes), ("adapt_tasks", adapt_tasks)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
        super().__init__(eval_env, trial, n_eval_episodes, eval_freq, deterministic, verbose)
        self.adapt_episodes = adapt_episodes
        self.adapt_tasks = adapt_tasks
        self.tasks: list[Any] = []
        trial.set_user_attr("score", f"mean return after {adapt_episodes} adaptation episodes on {adapt_tasks} tasks")

    def _init_callback(self) -> None:
        super()._init_callback()
        if not isinstance(self.model, MetaDQN):
            raise ValueError(f"--adapt-episodes needs --algo {ALGO_NAME}, got a {type(self.model).__name__} model")
        # reset() applies the evaluation env's seed (RL Zoo seeds it with --seed) to its task generator,
        # so that every trial of a study adapts on the same tasks.
        self.eval_env.reset()
        self.tasks = list(self.eval_env.env_method("sample_tasks", self.adapt_tasks, indices=0)[0])

    def adapted_returns(self) -> list[float]:
        """The mean return of each task's adapted model, in the order of ``tasks``."""
        assert isinstance(self.model, MetaDQN)
        returns = []
        for task in self.tasks:
            self.eval_env.env_method("set_task", task)  # takes effect at the next reset, which learn() does
            adapted = self.model.adapt(self.eval_env, n_episodes=self.adapt_episodes, verbose=0, tensorboard_log=None)
            mean_return, _ = evaluate_policy(
                adapted, self.eval_env, n_eval_episodes=self.n_eval_episodes, deterministic=self.deterministic
            )
            returns.append(float(mean_return))  # type: ignore[arg-type]
        return returns

    def _on_step(self) -> bool:
        if self.eval_freq > 0 and self.n_calls % self.eval_freq == 0:
            self.last_mean_reward = float(np.mean(self.adapted_returns()))
            self.eval_idx += 1
            self.trial.report(self.last_mean_reward, self.eval_idx)
            if self.trial.should_prune():
                self.is_pruned = True
                return False
        return True


def _python_literal(value: Any) -> str:
    """``value`` as the Python source RL Zoo evaluates (``nn`` and ``th`` in scope) for ``policy_kwargs``."""
    if isinstance(value, type):
        module = value.__module__
        if module.startswith("torch.nn"):
            return f"nn.{value.__name__}"
        if module.startswith("torch.optim"):
            return f"th.optim.{value.__name__}"
        return f"{module}.{value.__qualname__}"
    if isinstance(value, dict):
        return "dict(" + ", ".join(f"{key}={_python_literal(item)}" for key, item in value.items()) + ")"
    return repr(value)


def best_hyperparams_yaml(env_id: str, defaults: dict[str, Any], best: dict[str, Any]) -> str:
    """
    A hyperparameter file's entry for ``env_id``: ``defaults`` (the file's entry as RL Zoo read it)
    updated with ``best`` (a converted trial), ``policy_kwargs`` written as the string RL Zoo evaluates.
    A value YAML cannot hold (an ``env_kwargs`` of Python objects from ``--env-kwargs``) is left out
    and named in a comment.
    """
    merged = {**defaults, **best}
    if isinstance(merged.get("policy_kwargs"), dict):
        merged["policy_kwargs"] = _python_literal(merged["policy_kwargs"])
    entry, left_out = {}, []
    for key, value in sorted(merged.items()):
        try:
            yaml.safe_dump(_yaml_value(value))
        except yaml.YAMLError:
            left_out.append(key)
        else:
            entry[key] = _yaml_value(value)
    comment = f"# left out (not YAML; pass them on the command line again): {', '.join(left_out)}\n" if left_out else ""
    return comment + yaml.safe_dump({env_id: entry}, sort_keys=False)


def _yaml_value(value: Any) -> Any:
    """YAML-safe form of a hyperparameter value (tuples as lists, numpy scalars as Python numbers)."""
    if isinstance(value, tuple | list):
        return [_yaml_value(item) for item in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


def default_config(algo: str, env_id: str) -> Path | None:
    """
    The package's hyperparameter file for ``--algo algo --env env_id`` without ``-conf``:
    ``METADQN_HYPERPARAMS`` for ``metadqn``, ``MULTITASK_DQN_HYPERPARAMS`` for ``dqn`` on an env id it
    has an entry for; None (RL Zoo's own file of the algorithm) otherwise.
    """
    if algo == ALGO_NAME:
        return METADQN_HYPERPARAMS
    if algo == "dqn" and env_id in yaml.safe_load(MULTITASK_DQN_HYPERPARAMS.read_text()):
        return MULTITASK_DQN_HYPERPARAMS
    return None


def _raised_by_this_project(error: BaseException) -> bool:
    """Whether ``error`` was raised in the code of this project's packages (``PROJECT_PACKAGES``)."""
    traceback: TracebackType | None = error.__traceback__
    if traceback is None:
        return False
    while traceback.tb_next is not None:
        traceback = traceback.tb_next
    module = str(traceback.tb_frame.f_globals.get("__name__", ""))
    return module.split(".")[0] in PROJECT_PACKAGES


class ZooExperimentManager(ExperimentManager):
    """
    RL Zoo's ``ExperimentManager`` with what MetaDQN needs: the package's hyperparameter file where
    ``config`` is None (``default_config``), ``warm_start_fraction``, the trial's ``n_timesteps`` for the
    sampler, the adapted evaluation of ``--adapt-episodes``, configuration errors that fail a trial
    instead of pruning it, and the best trial's YAML after a study. ``adapt_episodes`` and
    ``adapt_tasks`` are class attributes that ``main`` sets from the command line for the duration of
    one command (RL Zoo's ``train`` builds the manager itself).
    """

    adapt_episodes: int | None = None
    adapt_tasks: int = 1

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        config = inspect.signature(ExperimentManager).bind(*args, **kwargs).arguments.get("config")
        default = default_config(self.algo, self.env_name.gym_id) if config is None else None
        if default is not None:
            self.config = str(default)

    def learn(self, model: Any) -> None:
        """
        RL Zoo's ``learn``, after refusing ``--save-replay-buffer`` for a MetaDQN that keeps no replay buffer
        (``inner_loop="adaptation"``): before the training, not after it, where saving would fail.
        """
        if self.save_replay_buffer and isinstance(model, MetaDQN) and model.inner_loop != "paper":
            raise ValueError(
                f"--save-replay-buffer saves the model's replay buffer, but MetaDQN with inner_loop={model.inner_loop!r} "
                f"keeps none between meta-epochs (each task's learner starts with an empty one), so a resumed "
                f"meta-training needs none: drop --save-replay-buffer (the saved model holds all it needs), or use "
                f"inner_loop='paper', whose per-task buffers it saves"
            )
        super().learn(model)

    def _preprocess_hyperparams(self, hyperparams: dict[str, Any]) -> tuple[dict[str, Any], Any, Any, Any]:
        processed, *rest = super()._preprocess_hyperparams(hyperparams)
        fraction = processed.pop("warm_start_fraction", None)
        if fraction is not None:
            if not (isinstance(fraction, int | float) and 0 <= fraction < 1):
                raise ValueError(f"warm_start_fraction must be a number in [0, 1), got {fraction!r}")
            processed["warm_start_timesteps"] = round(fraction * self.n_timesteps)
        return (processed, *rest)  # type: ignore[return-value]

    def objective(self, trial: optuna.Trial) -> float:
        trial.set_user_attr("n_timesteps", self.n_timesteps)
        try:
            return super().objective(trial)
        except optuna.TrialPruned as pruned:
            # RL Zoo prunes a trial whose training raises a ValueError (meant for NaNs); one that this
            # project's code raises is a configuration it refuses, which fails the trial with its message.
            error = pruned.__cause__
            if isinstance(error, ValueError) and _raised_by_this_project(error):
                raise error from None
            raise

    def _adapting_eval_callback(self, eval_env: VecEnv, trial: optuna.Trial, **kwargs: Any) -> AdaptingTrialEvalCallback:
        assert self.adapt_episodes is not None
        return AdaptingTrialEvalCallback(
            eval_env, trial, adapt_episodes=self.adapt_episodes, adapt_tasks=self.adapt_tasks, **kwargs
        )

    def hyperparameters_optimization(self) -> None:
        report_folder = Path(self.log_folder) / self.algo
        if self.adapt_episodes is not None and not issubclass(ALGOS[self.algo], MetaDQN):
            raise ValueError(f"--adapt-episodes needs --algo {ALGO_NAME} (MetaDQN.adapt), got --algo {self.algo}")
        before = set(report_folder.glob("report_*.pkl"))
        original = zoo_exp_manager.TrialEvalCallback
        if self.adapt_episodes is not None:
            # RL Zoo's objective builds its evaluation callback by this name; replaced for the whole
            # study (not per trial), so that the trials of --n-jobs threads all see the same one.
            zoo_exp_manager.TrialEvalCallback = self._adapting_eval_callback  # type: ignore[misc, assignment]
        try:
            super().hyperparameters_optimization()
        finally:
            zoo_exp_manager.TrialEvalCallback = original  # type: ignore[misc]
        reports = sorted(set(report_folder.glob("report_*.pkl")) - before)
        if not reports:
            return
        with reports[-1].open("rb") as file:
            study = pickle.load(file)  # RL Zoo's own report of the study
        try:
            best = study.best_trial
        except ValueError:  # no trial completed
            return
        with contextlib.redirect_stdout(io.StringIO()):
            defaults, _ = self.read_hyperparameters()
        text = best_hyperparams_yaml(self.env_name.gym_id, defaults, HYPERPARAMS_CONVERTER[self.algo](best.params))
        path = reports[-1].with_suffix(".yml")
        path.write_text(f"# best trial {best.number} of {len(study.trials)}, value {best.value}\n{text}")
        print(f"Best hyperparameters (-conf {path}):\n{text}")


def register() -> None:
    """
    Add MetaDQN, its sampler and its converter to RL Zoo's registries, and the project's env ids to
    Gymnasium's (importing ``ENV_PACKAGES`` registers them); idempotent, and importing this module does it.
    """
    ALGOS[ALGO_NAME] = MetaDQN
    HYPERPARAMS_SAMPLER[ALGO_NAME] = sample_metadqn_params
    HYPERPARAMS_CONVERTER[ALGO_NAME] = convert_metadqn_params
    for package in ENV_PACKAGES:
        importlib.import_module(package)


register()


def _usage() -> str:
    lines = [
        "usage: python -m sb3_maml.zoo COMMAND [RL Zoo arguments]",
        "",
        f"RL Zoo's commands, with {ALGO_NAME} (MetaDQN) registered (COMMAND --help: RL Zoo's help of one):",
    ]
    lines += [f"  {name:<16}{description}" for name, (_, _, description) in COMMANDS.items()]
    lines += [
        "",
        f"The env ids {', '.join(sorted(_project_env_ids()))} are registered; {', '.join(_GYM_PACKAGES_ADDED)}",
        "also take --gym-packages (another package's env ids). train reads -conf, where none is given, from",
        f"{HYPERPARAMS_FOLDER} ({METADQN_HYPERPARAMS.name} for --algo {ALGO_NAME}, {MULTITASK_DQN_HYPERPARAMS.name} for",
        "--algo dqn on these env ids), and also takes --adapt-episodes K and --adapt-tasks N (score -optimize",
        "trials after K adaptation episodes on N tasks of the evaluation env).",
    ]
    return "\n".join(lines)


def _project_env_ids() -> list[str]:
    """The env ids that ``ENV_PACKAGES`` register."""
    import gymnasium as gym

    return [env_id for env_id, spec in gym.registry.items() if str(spec.entry_point).split(".")[0] in ENV_PACKAGES]


def _pop_option(args: list[str], name: str, nargs: str = "1") -> list[str] | None:
    """Remove ``name`` and its values from ``args``; its values, or None when absent."""
    if name not in args:
        return None
    start = args.index(name)
    end = start + 2
    if nargs == "+":
        while end < len(args) and not args[end].startswith("-"):
            end += 1
    values = args[start + 1 : end]
    if not values:
        raise SystemExit(f"{name} needs a value")
    del args[start:end]
    return values


def _positive_int(name: str, values: list[str] | None, default: int | None) -> int | None:
    if values is None:
        return default
    try:
        value = int(values[0])
    except ValueError:
        value = 0
    if value < 1:
        raise SystemExit(f"{name} must be an integer >= 1, got {values[0]!r}")
    return value


@contextlib.contextmanager
def _ffmpeg_on_path() -> Iterator[None]:
    """Put an ``ffmpeg`` (the one of the imageio-ffmpeg wheel) on the ``PATH`` when there is none."""
    if shutil.which("ffmpeg") is not None:
        yield
        return
    import imageio_ffmpeg

    with tempfile.TemporaryDirectory() as folder:
        os.symlink(imageio_ffmpeg.get_ffmpeg_exe(), os.path.join(folder, "ffmpeg"))
        path = os.environ.get("PATH", "")
        os.environ["PATH"] = folder + os.pathsep + path
        try:
            yield
        finally:
            os.environ["PATH"] = path


RECORD_VIDEO_MODULE = COMMANDS["record_video"][0]


def record_video_command(command: Any, gym_packages: Sequence[str] = ()) -> Any:
    """
    ``command`` (a subprocess's ``args``) with a run of ``-m rl_zoo3.record_video``, under whichever
    interpreter and interpreter options, made a run of ``sys.executable -m sb3_maml.zoo record_video``
    (with ``--gym-packages gym_packages``), the interpreter's options and the arguments kept; any other
    command unchanged. A string (a shell command) stays a string.
    """
    as_string = isinstance(command, str)
    if as_string:
        parts = shlex.split(command)
    elif isinstance(command, list | tuple):
        parts = [os.fsdecode(part) if isinstance(part, bytes | os.PathLike) else part for part in command]
    else:
        return command
    for index in range(1, len(parts) - 1):
        if parts[index] == "-m" and parts[index + 1] == RECORD_VIDEO_MODULE:
            packages = ["--gym-packages", *gym_packages] if gym_packages else []
            this_module = ["-m", "sb3_maml.zoo", "record_video", *packages]
            parts = [sys.executable, *parts[1:index], *this_module, *parts[index + 2 :]]
            return shlex.join(parts) if as_string else parts
    return command


@contextlib.contextmanager
def _record_video_through_this_module(gym_packages: list[str]) -> Iterator[None]:
    """
    Make RL Zoo's ``record_training`` run ``python -m sb3_maml.zoo record_video`` for each model: every
    process started through ``subprocess`` meanwhile (``call``, ``run``, ``Popen``, ...) runs
    ``record_video_command`` of its command.
    """
    original = subprocess.Popen

    class Popen(original):  # type: ignore[valid-type, misc]
        def __init__(self, args: Any, *rest: Any, **kwargs: Any) -> None:
            super().__init__(record_video_command(args, gym_packages), *rest, **kwargs)

    subprocess.Popen = Popen  # type: ignore[misc]
    try:
        yield
    finally:
        subprocess.Popen = original  # type: ignore[misc]


@contextlib.contextmanager
def _attribute(owner: Any, name: str, value: Any) -> Iterator[None]:
    """``owner.name`` set to ``value`` inside the block and given back its own value after it."""
    before = getattr(owner, name)
    setattr(owner, name, value)
    try:
        yield
    finally:
        setattr(owner, name, before)


def _hub_compatibility() -> None:
    """
    RL Zoo's ``push_to_hub`` imports ``generate_metadata`` from ``huggingface_sb3.push_to_hub``, which
    sb3-team-hf-integration 3.2 renamed ``_generate_metadata`` (returning a ``ModelCardData``, not the
    dict RL Zoo passes to ``metadata_save``): provide the old name where only the new one exists.
    """
    # The package's ``push_to_hub`` attribute is its function of that name, which hides the module.
    hub = importlib.import_module("huggingface_sb3.push_to_hub")
    if hasattr(hub, "generate_metadata") or not hasattr(hub, "_generate_metadata"):
        return

    def generate_metadata(model_name: str, env_id: str, mean_reward: float, std_reward: float) -> dict[str, Any]:
        return hub._generate_metadata(model_name, env_id, mean_reward, std_reward).to_dict()

    hub.generate_metadata = generate_metadata  # type: ignore[attr-defined]


def main(argv: Sequence[str] | None = None) -> None:
    """
    Run one of RL Zoo's commands (``COMMANDS``) with ``metadqn`` registered. What it replaces for the
    command (``sys.argv``, ``rl_zoo3.train.ExperimentManager``, ``subprocess.Popen`` in ``record_training``)
    gets its own value back afterwards.
    """
    args = list(sys.argv[1:] if argv is None else argv)
    if args[:1] in (["-h"], ["--help"]):
        print(_usage())
        return
    if not args or args[0] not in COMMANDS:
        raise SystemExit(_usage())
    command, rest = args[0], args[1:]
    module_name, function_name, _ = COMMANDS[command]
    gym_packages: list[str] = []
    if command in _GYM_PACKAGES_ADDED:
        gym_packages = _pop_option(rest, "--gym-packages", nargs="+") or []
        for package in gym_packages:
            __import__(package)
    with contextlib.ExitStack() as context:
        if command == "train":
            adapt_episodes = _positive_int("--adapt-episodes", _pop_option(rest, "--adapt-episodes"), None)
            adapt_tasks = _positive_int("--adapt-tasks", _pop_option(rest, "--adapt-tasks"), 1) or 1
            if adapt_episodes is not None and not {"-optimize", "--optimize-hyperparameters"} & set(rest):
                raise SystemExit("--adapt-episodes scores the trials of -optimize: pass -optimize too")
            context.enter_context(_attribute(ZooExperimentManager, "adapt_episodes", adapt_episodes))
            context.enter_context(_attribute(ZooExperimentManager, "adapt_tasks", adapt_tasks))
        # RL Zoo's entry points parse sys.argv themselves.
        context.enter_context(_attribute(sys, "argv", [f"python -m sb3_maml.zoo {command}", *rest]))
        if function_name is None:
            if command == "record_training":
                context.enter_context(_ffmpeg_on_path())
                context.enter_context(_record_video_through_this_module(gym_packages))
            if command == "push_to_hub":
                _hub_compatibility()
            runpy.run_module(module_name, run_name="__main__", alter_sys=False)
            return
        module = importlib.import_module(module_name)
        if command == "train":
            context.enter_context(_attribute(module, "ExperimentManager", ZooExperimentManager))
        getattr(module, function_name)()


if __name__ == "__main__":
    main()
