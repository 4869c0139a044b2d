"""
Resumable training: a checkpoint of everything a ``DQN`` or ``MetaDQN`` run needs to go on exactly
where it stopped, so that a run of hours survives the end of a session or a lost machine.

``ResumeCheckpointCallback(save_freq, path)`` writes the checkpoint during ``learn``: every
``save_freq`` meta-epochs of a ``MetaDQN`` (at the start of the next one), or, for a plain SB3
``DQN``, at the first episode end after every ``save_freq`` environment steps. It holds:

- the model as ``model.save`` writes it (weights, target weights, optimizer state, counters and
  exploration, the meta random stream of a ``MetaDQN``);
- the replay buffer (a ``DQN``) or the per-task buffers (a ``MetaDQN`` with the paper's loop);
- the random states of Python, numpy and torch and of the model's action space;
- the state of the env (and of a ``MetaDQN``'s task lanes): its base env's attributes, pickled, so
  that its task generator goes on as it would have;
- ``extra``: anything the caller adds (a study keeps its checkpoints of θ and its log rows there).

``load_resume_checkpoint(path, env)`` rebuilds the model on a freshly made ``env`` (built as the
first run built it), and ``model.learn(total_timesteps - model.num_timesteps,
reset_num_timesteps=False)`` then takes the same steps the uninterrupted run would have taken: the
resumed run ends with the same weights. The file is written atomically (a half-written checkpoint
never replaces a good one); an unreadable file, or one written for another run, raises a
``ValueError`` that names it.
"""

from __future__ import annotations

import io
import os
import pickle
import random
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from stable_baselines3 import DQN
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import VecEnv

from sb3_maml.metadqn import MetaDQN

FORMAT = "sb3-maml-resume/1"


def save_resume_checkpoint(model: DQN, path: str | os.PathLike[str], extra: dict[str, Any] | None = None) -> None:
    """
    Write a resume checkpoint of ``model`` (a ``DQN`` or ``MetaDQN`` between two rollouts) to ``path``.

    :param model: the model, at a point where ``learn`` may stop and go on (see the module docstring)
    :param path: the checkpoint file; replaced atomically
    :param extra: picklable data stored beside the model and given back by ``load_resume_checkpoint``
    """
    zip_file = io.BytesIO()
    model.save(zip_file)
    buffers = model.task_buffers if isinstance(model, MetaDQN) else model.replay_buffer
    assert model.env is not None, "a model without an env has nothing to resume"
    envs = [_base_env_state(model.env.envs[0] if hasattr(model.env, "envs") else None, "env")]
    if isinstance(model, MetaDQN):
        envs += [_base_env_state(lane, f"task lane {slot}") for slot, lane in enumerate(model._lane_envs)]
    state = dict(
        format=FORMAT,
        algorithm=type(model).__name__,
        num_timesteps=model.num_timesteps,
        model=zip_file.getvalue(),
        buffers=pickle.dumps(buffers),
        random=dict(
            python=random.getstate(),
            numpy=np.random.get_state(),
            torch=th.get_rng_state(),
            action_space=model.action_space.np_random.bit_generator.state,
        ),
        envs=envs,
        extra=pickle.dumps(extra or {}),
    )
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    th.save(state, tmp)
    os.replace(tmp, path)


def load_resume_checkpoint(
    path: str | os.PathLike[str], env: Any, model_class: type[DQN] | None = None
) -> tuple[DQN, dict[str, Any]]:
    """
    Rebuild a model from a resume checkpoint written by ``save_resume_checkpoint``.

    :param path: the checkpoint file
    :param env: a fresh env, built as the interrupted run's env was built (its state is overwritten
        with the saved one)
    :param model_class: the algorithm the checkpoint must hold (``DQN`` or ``MetaDQN``); None: the
        one it names
    :return: the model, ready for ``learn(remaining_steps, reset_num_timesteps=False)``, and ``extra``
    """
    classes: dict[str, type[DQN]] = {"DQN": DQN, "MetaDQN": MetaDQN}
    try:
        state = th.load(path, weights_only=False)
        if not isinstance(state, dict) or state.get("format") != FORMAT:
            raise ValueError(f"not a {FORMAT} checkpoint")
        cls = classes[state["algorithm"]]
    except Exception as error:
        raise ValueError(
            f"path={str(path)!r} is not a readable resume checkpoint ({type(error).__name__}: {error}); delete it to "
            f"start the run afresh"
        ) from error
    if model_class is not None and cls is not model_class:
        raise ValueError(
            f"path={str(path)!r} holds a {cls.__name__} checkpoint, but a {model_class.__name__} run is to be resumed; "
            f"delete it to start the run afresh"
        )
    model = cls.load(io.BytesIO(state["model"]), env=env, force_reset=False)
    buffers = pickle.loads(state["buffers"])
    if isinstance(model, MetaDQN):
        for buffer in buffers.values():
            buffer.device = model.device
        model.task_buffers = buffers
    else:
        buffers.device = model.device
        model.replay_buffer = buffers
    assert isinstance(model.env, VecEnv)
    # Wrappers (time limits, Monitor) start a fresh episode; the base env then takes its saved state.
    model.env.reset()
    _restore_base_env(model.env.envs[0], state["envs"][0], path)  # type: ignore[attr-defined]
    if isinstance(model, MetaDQN):
        for slot, lane_state in enumerate(state["envs"][1:]):
            _restore_base_env(model._lane_env(slot), lane_state, path)
    rngs = state["random"]
    random.setstate(rngs["python"])
    np.random.set_state(rngs["numpy"])
    th.set_rng_state(rngs["torch"])
    model.action_space.np_random.bit_generator.state = rngs["action_space"]
    return model, pickle.loads(state["extra"])


def _base_env_state(env: Any, name: str) -> bytes:
    if env is None:
        raise ValueError("a resume checkpoint needs a DummyVecEnv (SB3's wrapping of a gym.Env)")
    try:
        return pickle.dumps(env.unwrapped.__dict__)
    except Exception as error:
        raise ValueError(
            f"the {name}'s base env ({type(env.unwrapped).__name__}) must be picklable for a resume checkpoint: {error}"
        ) from error


def _restore_base_env(env: Any, saved: bytes, path: str | os.PathLike[str]) -> None:
    attributes = pickle.loads(saved)
    base = env.unwrapped
    if set(attributes) != set(base.__dict__):
        raise ValueError(
            f"path={str(path)!r} was written for another env ({type(base).__name__} has other attributes); delete it "
            f"to start the run afresh"
        )
    base.__dict__.update(attributes)


def resume_progress(model: DQN) -> int:
    """What ``save_freq`` counts: a ``MetaDQN``'s meta-epochs, a ``DQN``'s environment steps."""
    return model._meta_epochs if isinstance(model, MetaDQN) else model.num_timesteps


def resume_point_due(model: DQN, last: int, save_freq: int) -> bool:
    """
    Whether ``model``, between two rollouts (or meta-epochs), is due for a resume checkpoint: ``save_freq``
    past ``last`` (a ``resume_progress`` value) and, for a plain ``DQN``, at an episode end.
    """
    if resume_progress(model) - last < save_freq:
        return False
    return isinstance(model, MetaDQN) or bool(np.all(model._last_episode_starts))


class ResumeCheckpointCallback(BaseCallback):
    """
    Write a resume checkpoint (``save_resume_checkpoint``) during ``learn``: every ``save_freq``
    meta-epochs of a ``MetaDQN``, at the start of the next meta-epoch; for a plain ``DQN``, at the
    first episode end after every ``save_freq`` environment steps (between two rollouts).

    :param save_freq: meta-epochs (``MetaDQN``) or environment steps (``DQN``) between checkpoints, >= 1
    :param path: the checkpoint file (replaced at every save)
    :param extra: called at every save; what it returns is stored as the checkpoint's ``extra``
    :param verbose: 1 prints a line per checkpoint
    """

    def __init__(
        self,
        save_freq: int,
        path: str | os.PathLike[str],
        extra: Callable[[], dict[str, Any]] | None = None,
        verbose: int = 0,
    ) -> None:
        super().__init__(verbose)
        if isinstance(save_freq, bool) or not isinstance(save_freq, int) or save_freq < 1:
            raise ValueError(f"save_freq must be an integer >= 1, got {save_freq!r}")
        self.save_freq = save_freq
        self.path = Path(path)
        self.extra = extra
        self._last: int | None = None  # the meta-epoch or step count of the last checkpoint

    def _on_training_start(self) -> None:
        if not isinstance(self.model, DQN):
            raise ValueError(f"ResumeCheckpointCallback is for DQN and MetaDQN, got {type(self.model).__name__}")
        self._last = resume_progress(self.model)

    def _on_rollout_start(self) -> None:
        assert self._last is not None and isinstance(self.model, DQN)
        if not resume_point_due(self.model, self._last, self.save_freq):
            return
        save_resume_checkpoint(self.model, self.path, None if self.extra is None else self.extra())
        self._last = resume_progress(self.model)
        if self.verbose >= 1:
            print(f"Saved a resume checkpoint to {self.path} at {self.model.num_timesteps} steps")

    def _on_step(self) -> bool:
        return True
