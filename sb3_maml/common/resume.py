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
resumed run ends with the same weights.

The file is a header, then a payload. The header is a line ``sb3-maml resume checkpoint`` and a
JSON line with the checkpoint format (``FORMAT``), the package version that wrote it, the algorithm,
and the payload's size and SHA-256. The payload is a ``torch.save`` of a dict of tensors, numbers,
strings and bytes, loaded with ``weights_only=True``. The file is written atomically and durably (a
half-written checkpoint never replaces a good one). A file without the header, of another format,
cut short or damaged (its size or SHA-256 not the header's), or written for another run or env,
raises a ``ValueError`` that names it, before anything in it is unpickled.

Trust boundary: the buffers, the env state, ``extra`` and the SB3 model zip inside the payload are
pickles, and unpickling runs whatever code the file's writer put there. Load only checkpoints that
you (or a process you trust) wrote, from a folder that only trusted users can write to.
"""

from __future__ import annotations

import hashlib
import importlib
import io
import json
import os
import pickle
import random
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

import numpy as np
import torch as th
from stable_baselines3 import DQN
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import VecEnv

from sb3_maml.common.files import write_atomic
from sb3_maml.version import __version__

MAGIC = b"sb3-maml resume checkpoint\n"
FORMAT = "sb3-maml-resume/2"
_HEADER_LIMIT = 4096  # bytes of the JSON header line


def _is_meta(model: Any) -> bool:
    """Whether ``model`` is a ``MetaDQN`` (told by its meta-training state, so that this module needs no import of it)."""
    return hasattr(model, "task_buffers") and hasattr(model, "_meta_epochs")


def _algorithm(name: str) -> type[DQN]:
    """The ``DQN`` class (or the imported subclass of it, such as ``MetaDQN``) called ``name``."""
    pending: list[type[DQN]] = [DQN]
    while pending:
        cls = pending.pop()
        if cls.__name__ == name:
            return cls
        pending += cls.__subclasses__()
    if name in _PACKAGE_ALGORITHMS:  # this package's own algorithm, imported on first use
        return getattr(importlib.import_module(_PACKAGE_ALGORITHMS[name]), name)  # type: ignore[no-any-return]
    raise ValueError(f"it holds a {name!r} model, which is not DQN or an imported subclass of it")


# This package's algorithms, by name: ``sb3_maml.common`` imports none of them up front.
_PACKAGE_ALGORITHMS = {"MetaDQN": "sb3_maml.metadqn"}


def save_resume_checkpoint(model: DQN, path: str | os.PathLike[str], extra: dict[str, Any] | None = None) -> None:
    """
    Write a resume checkpoint of ``model`` (a ``DQN`` or ``MetaDQN`` between two rollouts) to ``path``.

    :param model: the model, at a point where ``learn`` may stop and go on (see the module docstring)
    :param path: the checkpoint file; replaced atomically
    :param extra: picklable data stored beside the model and given back by ``load_resume_checkpoint``
    """
    zip_file = io.BytesIO()
    model.save(zip_file)
    meta = _is_meta(model)
    buffers = model.task_buffers if meta else model.replay_buffer  # type: ignore[attr-defined]
    assert model.env is not None, "a model without an env has nothing to resume"
    envs = [_base_env_state(model.env.envs[0] if hasattr(model.env, "envs") else None, "env")]
    if meta:
        envs += [_base_env_state(lane, f"task lane {slot}") for slot, lane in enumerate(model._lane_envs)]  # type: ignore[attr-defined]
    state = dict(
        format=FORMAT,
        algorithm=type(model).__name__,
        num_timesteps=model.num_timesteps,
        model=zip_file.getvalue(),
        buffers=pickle.dumps(buffers),
        random=dict(
            python=random.getstate(),
            numpy=pickle.dumps(np.random.get_state()),
            torch=th.get_rng_state(),
            action_space=model.action_space.np_random.bit_generator.state,
        ),
        envs=envs,
        extra=pickle.dumps(extra or {}),
    )
    payload = io.BytesIO()
    th.save(state, payload)
    data = payload.getvalue()
    header = dict(
        format=FORMAT,
        sb3_maml=__version__,
        algorithm=type(model).__name__,
        payload_bytes=len(data),
        payload_sha256=hashlib.sha256(data).hexdigest(),
    )

    def write(file: IO[bytes]) -> None:
        file.write(MAGIC)
        file.write((json.dumps(header, sort_keys=True) + "\n").encode())
        file.write(data)

    write_atomic(path, write)


def _read_checkpoint(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The payload of a checkpoint file, after its header and its size and SHA-256 have been checked."""
    with open(path, "rb") as file:
        if file.read(len(MAGIC)) != MAGIC:
            raise ValueError("it has no sb3-maml resume header (not a checkpoint, or one from an older sb3-maml)")
        line = file.readline(_HEADER_LIMIT)
        try:
            header = json.loads(line)
        except ValueError as error:
            raise ValueError(f"its header is unreadable ({error})") from None
        if not isinstance(header, dict):
            raise ValueError(f"its header is not a JSON object, got {header!r}")
        if header.get("format") != FORMAT:
            raise ValueError(
                f"it is of format {header.get('format')!r} (written by sb3-maml {header.get('sb3_maml', '?')}), but "
                f"sb3-maml {__version__} reads {FORMAT!r} only"
            )
        data = file.read()
    if len(data) != header.get("payload_bytes"):
        raise ValueError(
            f"it is cut short or overwritten: {len(data)} payload bytes where its header says {header.get('payload_bytes')}"
        )
    if hashlib.sha256(data).hexdigest() != header.get("payload_sha256"):
        raise ValueError("its payload's SHA-256 is not its header's (the file was changed or damaged)")
    state = th.load(io.BytesIO(data), weights_only=True)
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise ValueError(f"its payload is not a {FORMAT} checkpoint")
    return state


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
    try:
        state = _read_checkpoint(path)
        name = state["algorithm"]
        cls = model_class if model_class is not None and model_class.__name__ == name else _algorithm(name)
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
    if _is_meta(model):
        for buffer in buffers.values():
            buffer.device = model.device
        model.task_buffers = buffers  # type: ignore[attr-defined]
    else:
        buffers.device = model.device
        model.replay_buffer = buffers
    assert isinstance(model.env, VecEnv)
    # Wrappers (time limits, Monitor) start a fresh episode; the base env then takes its saved state.
    model.env.reset()
    _restore_base_env(model.env.envs[0], state["envs"][0], path)  # type: ignore[attr-defined]
    if _is_meta(model):
        for slot, lane_state in enumerate(state["envs"][1:]):
            _restore_base_env(model._lane_env(slot), lane_state, path)  # type: ignore[attr-defined]
    rngs = state["random"]
    random.setstate(rngs["python"])
    np.random.set_state(pickle.loads(rngs["numpy"]))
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
    return model._meta_epochs if _is_meta(model) else model.num_timesteps  # type: ignore[attr-defined]


def resume_point_due(model: DQN, last: int, save_freq: int) -> bool:
    """
    Whether ``model``, between two rollouts (or meta-epochs), is due for a resume checkpoint: ``save_freq``
    past ``last`` (a ``resume_progress`` value) and, for a plain ``DQN``, at an episode end.
    """
    if resume_progress(model) - last < save_freq:
        return False
    return _is_meta(model) or bool(np.all(model._last_episode_starts))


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
