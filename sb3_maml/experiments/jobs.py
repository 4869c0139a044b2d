"""
What a study's jobs do: meta-train or pre-train θ, and adapt from it, alone or batched.

A ``Study`` says what its specs mean (envs, learner arguments, evaluation tasks); the functions here
run a ``Job`` of the graph with it, in whichever process the backend picks. Every job writes its
results into the run cache itself, so a backend only has to call ``run_job``.

Training (``kind="train"``): a ``MetaDQN`` run (``meta_epochs`` meta-epochs, or ``total_timesteps``),
or, where ``study.is_dqn(spec)``, a plain SB3 ``DQN`` on the study's multi-task env. θ is saved as
``<key>.pt``; a copy of θ is taken every ``checkpoint_every`` meta-epochs (and at the start) and, unless
``probe=False``, each copy's greedy return on the study's probe envs becomes a row of ``<key>.csv``.
A MetaDQN run's per-meta-epoch log (SB3's CSV logger) is kept as ``<key>_log.csv``. Optional keys:
``checkpoint_every`` (without it only the start is probed),
``init`` (start from that run's θ), ``warm_start_steps`` (the steps of that earlier run, added to the
step counts), ``total_timesteps``. With ``study.resume_every`` set, a training run also writes a
resume checkpoint (``<key>.resume.pt``, ``sb3_maml.common.resume``) every that many meta-epochs,
goes on from it when it finds one, and removes it once its results are written.

Adaptation (``kind="adapt"``): a plain SB3 ``DQN`` built from ``study.dqn_kwargs(spec)`` starts from
``init`` (or its random initialisation), trains the layers ``study.adapt_layers(spec)`` names for
``episodes`` episodes and is evaluated greedily every ``eval_every`` episodes (or after the episode
counts ``eval_at``); its adaptation curve is ``<key>.csv``.

With ``learners="batched"`` the adaptation runs of a job, and the multi-task DQN runs of a job, train
in lockstep in one ``BatchedDQN``, and the checkpoint probes are evaluated in one batched forward
(``GreedyLanes``); each run computes what its lone SB3 run computes, up to the float rounding of
batched matrix products. Without it, every run is the lone SB3 run.
"""

from __future__ import annotations

import dataclasses
import io
import os
from abc import ABC, abstractmethod
from pathlib import Path
from typing import Any

import gymnasium as gym
import pandas as pd
import torch as th
from stable_baselines3 import DQN
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import configure
from stable_baselines3.dqn.policies import QNetwork

from sb3_maml.common.adaptation import freeze_body, make_dqn, without_log_folder
from sb3_maml.common.batched_dqn import BatchedDQN
from sb3_maml.common.resume import (
    ResumeCheckpointCallback,
    load_resume_checkpoint,
    resume_point_due,
    resume_progress,
    save_resume_checkpoint,
)
from sb3_maml.evaluation import (
    GreedyLanes,
    adaptation_curve,
    batched_adaptation_curves,
    evaluate_greedy,
    evaluate_greedy_batched,
)
from sb3_maml.experiments.cache import RunCache, Spec, read_csv, run_key, write_csv_atomic, write_csv_bytes
from sb3_maml.experiments.graph import Job
from sb3_maml.metadqn import MetaDQN

State = dict[str, th.Tensor]


class Study(ABC):
    """
    What the run specs of a study mean. Jobs call these methods in worker processes, so a study must
    be picklable: an instance of a class defined at the top level of an importable module.
    """

    #: reset seed of the first episode of every greedy evaluation (probes and adaptation curves)
    eval_seed: int = 10_000
    #: ``info`` keys whose per-step means are recorded beside the return
    info_keywords: tuple[str, ...] = ()
    #: meta-epochs between the resume checkpoints of a lone training run (None: none); a run that
    #: finds its checkpoint in the cache goes on from it and ends as it would have without the break
    resume_every: int | None = None

    @abstractmethod
    def is_dqn(self, spec: Spec) -> bool:
        """Whether training spec ``spec`` is a plain multi-task DQN run (otherwise MetaDQN)."""

    @abstractmethod
    def training_env(self, spec: Spec) -> gym.Env:
        """The env of a training run (a multi-task env that resamples its task for a DQN run)."""

    @abstractmethod
    def meta_kwargs(self, spec: Spec) -> dict[str, Any]:
        """``MetaDQN`` arguments of a meta-training run, ``env`` aside."""

    @abstractmethod
    def dqn_kwargs(self, spec: Spec) -> dict[str, Any]:
        """Plain ``DQN`` arguments (``policy`` and ``seed`` included) of an adaptation or multi-task run."""

    @abstractmethod
    def epoch_steps(self, spec: Spec) -> int:
        """Environment steps of one meta-epoch of a training run (the unit of ``checkpoint_every``)."""

    @abstractmethod
    def adaptation_envs(self, spec: Spec) -> tuple[gym.Env, gym.Env]:
        """The training env and the evaluation env of an adaptation run (the same task)."""

    def probe_envs(self, spec: Spec) -> list[tuple[dict[str, Any], gym.Env]]:
        """The envs θ's checkpoints are evaluated on, each with the columns that label its rows."""
        return []

    def labels(self, spec: Spec) -> dict[str, Any]:
        """Columns added to an adaptation curve (e.g. the task's parameters)."""
        return {}

    def adapt_layers(self, spec: Spec) -> str:
        """
        What an adaptation run trains: ``"all"`` (every layer) or ``"head"`` (the last linear layer,
        the body frozen at ``init``: ``sb3_maml.common.adaptation.freeze_body``); the spec's
        ``adapt_layers`` key, ``"all"`` without one.
        """
        return str(spec.get("adapt_layers", "all"))

    def training_steps(self, spec: Spec) -> int:
        """The environment-step budget of a training run: ``total_timesteps``, or ``meta_epochs`` meta-epochs."""
        if "total_timesteps" in spec:
            return int(spec["total_timesteps"])
        return int(spec["meta_epochs"] * self.epoch_steps(spec))

    def cost(self, spec: Spec) -> float:
        """A run's environment steps (to order the jobs of a stage longest first)."""
        if spec["kind"] == "train":
            return float(self.training_steps(spec))
        return float(spec["episodes"] * 100)


def run_job(study: Study, job: Job, folder: str | os.PathLike[str]) -> list[str]:
    """
    Run one job of a ``JobGraph`` (in this process) and return its runs' CSVs. The job's runs are
    claimed while it runs (``RunCache.claim``); those that another process finished meanwhile (a
    complete CSV, and the weights of a training run) are not run again.
    """
    th.set_num_threads(1)
    cache = RunCache(folder)
    with cache.claim(job.specs):
        finished = [spec for spec in job.specs if _finished(spec, cache)]
        todo = tuple(spec for spec in job.specs if spec not in finished)
        written = _run_claimed(study, dataclasses.replace(job, specs=todo), cache) if todo else []
    return [*written, *(str(cache.path(spec)) for spec in finished)]


def _finished(spec: Spec, cache: RunCache) -> bool:
    return cache.done(spec) and (spec["kind"] != "train" or cache.has_weights(f"{run_key(spec)}.pt"))


def _run_claimed(study: Study, job: Job, cache: RunCache) -> list[str]:
    kind = job.specs[0]["kind"]
    if kind == "adapt":
        return [str(path) for path in _adapt(study, list(job.specs), cache)]
    if kind != "train":
        raise ValueError(f"a job's specs must have kind 'train' or 'adapt', got {kind!r}")
    if study.is_dqn(job.specs[0]):
        return [str(path) for path in _train_dqn(study, list(job.specs), cache)]
    return [str(_train_meta(study, spec, cache)) for spec in job.specs]


def _load_init(spec: Spec, cache: RunCache) -> State | None:
    return None if spec.get("init") is None else cache.load_weights(spec["init"])


class _Checkpoints(BaseCallback):
    """
    Keeps a copy of θ at the start (not at the start of a resumed run, which goes on with the copies
    it was saved with) and after every ``every`` environment steps (never where ``every`` is None),
    each labelled with its step count n and taken once the updates of those n steps are applied: at
    the first callback after step n (the next step, the next rollout or meta-epoch, or the end of
    training). A DQN's copy so holds the gradient steps of the rollout that ended at n, and a
    MetaDQN's copy of meta-epoch e the meta-update of epoch e: after e meta-updates. During MetaDQN's
    built-in warm start θ is the warm-start learner's (``MetaDQN.current_q_net_state``). With
    ``every`` set, the last copy is the final θ, the one the run saves.
    """

    def __init__(self, every: int | None) -> None:
        super().__init__()
        self.every = every
        self.states: list[tuple[int, State]] = []
        self.resumed = False
        self._due: int | None = None  # the step count of a copy not taken yet

    def _snapshot(self, steps: int) -> None:
        model = self.model
        if isinstance(model, MetaDQN):
            state = model.current_q_net_state()
        else:
            assert isinstance(model, DQN)
            state = {name: value.detach().clone() for name, value in model.q_net.state_dict().items()}
        self.states.append((steps, state))

    def _take_due(self) -> None:
        if self._due is not None:
            self._snapshot(self._due)
            self._due = None

    def _on_training_start(self) -> None:
        if not self.resumed:
            self._snapshot(self.num_timesteps)

    def _on_rollout_start(self) -> None:
        self._take_due()

    def _on_step(self) -> bool:
        self._take_due()
        if self.every is not None and self.num_timesteps % self.every == 0:
            self._due = self.num_timesteps
        return True

    def _on_training_end(self) -> None:
        self._take_due()
        if self.every is not None and self.states[-1][0] != self.num_timesteps:
            self._snapshot(self.num_timesteps)


class _Resume:
    """
    The resume checkpoint of a lone training run, ``<key>.resume.pt`` in the cache, written every
    ``study.resume_every`` meta-epochs (a MetaDQN run) or ``resume_every`` meta-epochs' worth of
    environment steps, at the next episode end (a multi-task DQN run), and removed once the run's
    results are written. Beside the model it keeps the run's spec, θ's copies and the log rows so far.
    """

    def __init__(self, study: Study, spec: Spec, cache: RunCache) -> None:
        self.study, self.spec = study, spec
        self.path = cache.path(spec, ".resume.pt")
        self.resumed = False
        self.log: str | None = None
        self.states: list[tuple[int, State]] = []  # θ's copies saved with the checkpoint
        self.lane: dict[str, Any] | None = None  # the BatchedDQN lane state saved with it
        self.last = 0  # resume_progress at the last checkpoint (or the start)
        every = study.resume_every
        # Meta-epochs of a MetaDQN run; as many meta-epochs' worth of environment steps for a DQN run.
        self.save_freq = None if every is None else int(every) * (study.epoch_steps(spec) if study.is_dqn(spec) else 1)

    def load(self, model_class: type[DQN], checkpoints: _Checkpoints | None = None) -> DQN | None:
        """The model saved in the checkpoint (None without one), with ``checkpoints`` set to its copies."""
        if not self.path.exists():
            return None
        model, extra = load_resume_checkpoint(self.path, self.study.training_env(self.spec), model_class)
        if extra.get("spec") != self.spec:
            raise ValueError(
                f"resume checkpoint {str(self.path)!r} was written for another run (spec {extra.get('spec')!r}, not "
                f"{self.spec!r}); delete it to start the run afresh"
            )
        self.states, self.lane, self.log = extra["states"], extra.get("lane"), extra.get("log")
        if checkpoints is not None:
            checkpoints.states, checkpoints.resumed = self.states, True
        self.resumed, self.last = True, resume_progress(model)
        return model

    def callbacks(self, checkpoints: _Checkpoints, log: Path | None = None) -> list[BaseCallback]:
        """The callback that writes the checkpoint of a lone run (none where the study does not resume)."""
        if self.save_freq is None:
            return []

        def extra() -> dict[str, Any]:
            rows = None if log is None else self._log_so_far(log)
            text = None if rows is None else rows.to_csv(index=False) if not rows.empty else ""
            return dict(spec=self.spec, states=checkpoints.states, log=text)

        return [ResumeCheckpointCallback(self.save_freq, self.path, extra=extra)]

    def save_lane(self, batched: BatchedDQN, k: int, states: list[tuple[int, State]]) -> None:
        """Checkpoint learner ``k`` of a batched job where it is due (``batched`` stands between two steps)."""
        model = batched.models[k]
        if self.save_freq is None or not resume_point_due(model, self.last, self.save_freq):
            return
        batched.write_back(k)
        save_resume_checkpoint(model, self.path, dict(spec=self.spec, states=states, lane=batched.lane_state(k)))
        self.last = resume_progress(model)

    def _log_so_far(self, progress: Path) -> pd.DataFrame:
        """The run's log rows: those saved before a resume, then those of this process's ``progress.csv``."""
        frames = [read_csv(progress)] if progress.exists() and progress.stat().st_size else []
        if self.log:
            frames.insert(0, read_csv(io.StringIO(self.log)))
        return pd.concat(frames, ignore_index=True) if frames else pd.DataFrame()

    def write_log(self, progress: Path, destination: Path) -> None:
        """The run's SB3 log (``progress.csv``) as ``destination``, after the rows saved before a resume."""
        if self.log is None:
            write_csv_bytes(progress.read_bytes(), destination)
            progress.unlink(missing_ok=True)
            return
        write_csv_atomic(self._log_so_far(progress), destination)
        progress.unlink(missing_ok=True)

    def finish(self, result: Path) -> Path:
        self.path.unlink(missing_ok=True)
        return result


def _checkpoint_steps(study: Study, spec: Spec) -> int | None:
    """Steps between θ's checkpoints: ``checkpoint_every`` meta-epochs, or None without ``checkpoint_every``."""
    every = spec.get("checkpoint_every")
    return None if every is None else int(every) * study.epoch_steps(spec)


def _train_meta(study: Study, spec: Spec, cache: RunCache) -> Path:
    key = run_key(spec)
    total = study.training_steps(spec)
    resume = _Resume(study, spec, cache)
    checkpoints = _Checkpoints(_checkpoint_steps(study, spec))
    meta = resume.load(MetaDQN, checkpoints)
    if meta is None:
        meta = MetaDQN(env=study.training_env(spec), **study.meta_kwargs(spec))
        init = _load_init(spec, cache)
        if init is not None:
            meta.q_net.load_state_dict(init)
            meta.q_net_target.load_state_dict(init)
    assert isinstance(meta, MetaDQN)
    # SB3's own CSV logger keeps the per-meta-epoch meta-loss.
    log_dir = cache.folder / f"{key}_log"
    meta.set_logger(configure(str(log_dir), ["csv"]))
    callbacks: list[BaseCallback] = [checkpoints, *resume.callbacks(checkpoints, log_dir / "progress.csv")]
    meta.learn(total - meta.num_timesteps, callback=callbacks, log_interval=1, reset_num_timesteps=not resume.resumed)
    resume.write_log(log_dir / "progress.csv", cache.path(spec, "_log.csv"))
    return resume.finish(_finish_training(study, spec, cache, meta.q_net, checkpoints.states))


def _train_dqn(study: Study, specs: list[Spec], cache: RunCache) -> list[Path]:
    """Multi-task DQN runs: each a lone ``DQN.learn``, or all of them in one ``BatchedDQN``."""
    every = [_checkpoint_steps(study, spec) for spec in specs]
    if len(specs) == 1 and specs[0].get("learners") != "batched":
        spec = specs[0]
        resume = _Resume(study, spec, cache)
        checkpoints = _Checkpoints(every[0])
        model = resume.load(DQN, checkpoints)
        if model is None:
            model = DQN(env=study.training_env(spec), **study.dqn_kwargs(spec))
            _load_into(model, _load_init(spec, cache))
        with without_log_folder(model):
            model.learn(
                study.training_steps(spec) - model.num_timesteps,
                callback=[checkpoints, *resume.callbacks(checkpoints)],
                reset_num_timesteps=not resume.resumed,
            )
        return [resume.finish(_finish_training(study, spec, cache, model.q_net, checkpoints.states))]
    budgets = {study.training_steps(spec) for spec in specs}
    if len(budgets) != 1 or len(set(every)) != 1:
        raise ValueError(f"the multi-task runs of one batched job must share their budget and checkpoints, got {specs}")
    models: list[DQN] = []
    resumes = [_Resume(study, spec, cache) for spec in specs]
    for spec in specs:
        # Each DQN seeds the global streams as it is built, so its weights are its lone run's.
        model = DQN(env=study.training_env(spec), **study.dqn_kwargs(spec))
        _load_into(model, _load_init(spec, cache))
        models.append(model)
    batched = BatchedDQN(models)
    states: list[list[tuple[int, State]]] = []
    for k, resume in enumerate(resumes):
        restored = resume.load(DQN)  # a run with a resume checkpoint goes on from it
        if restored is not None:
            assert resume.lane is not None
            batched.restore_lane(k, restored, resume.lane)
            models[k] = restored
        states.append(resume.states if resume.resumed else [(0, batched.q_net_state(k))])

    def between_steps(_: BatchedDQN) -> None:
        # As ``_Checkpoints``: the copy of step n once its updates are applied (here, before step n + 1);
        # then the resume checkpoints, which keep the copies so far.
        for k, model in enumerate(models):
            steps = model.num_timesteps
            if every[0] is not None and steps % every[0] == 0 and states[k][-1][0] != steps:
                states[k].append((steps, batched.q_net_state(k)))
        for k, resume in enumerate(resumes):
            resume.save_lane(batched, k, states[k])

    total = budgets.pop()
    batched.learn(
        total_timesteps=total,
        between_steps=between_steps,
        reset_num_timesteps=[not resume.resumed for resume in resumes],
    )
    for k, model in enumerate(models):  # the final θ, where the budget is no multiple of ``every``
        if every[0] is not None and states[k][-1][0] != model.num_timesteps:
            states[k].append((model.num_timesteps, batched.q_net_state(k)))
    return [
        resume.finish(_finish_training(study, spec, cache, model.q_net, lane))
        for spec, model, lane, resume in zip(specs, models, states, resumes, strict=True)
    ]


def _load_into(model: DQN, state: State | None) -> None:
    if state is not None:
        model.q_net.load_state_dict(state)
        model.q_net_target.load_state_dict(state)


def _finish_training(study: Study, spec: Spec, cache: RunCache, q_net: QNetwork, states: list[tuple[int, State]]) -> Path:
    """Save θ, evaluate its checkpoints on the probe envs, and write the run's CSV."""
    cache.save_weights(spec, q_net.state_dict())
    offset = spec.get("warm_start_steps", 0)
    epoch_steps = study.epoch_steps(spec)
    rows: list[dict[str, Any]] = []
    if spec.get("probe", True):
        probes = study.probe_envs(spec)
        results = _probe(study, spec, q_net, states, probes)
        for (steps, _), per_probe in zip(states, results, strict=True):
            for (labels, _), result in zip(probes, per_probe, strict=True):
                steps_so_far = steps + offset
                rows.append({"timesteps": steps_so_far, "meta_epoch": steps_so_far / epoch_steps, **labels, **result})
    frame = pd.DataFrame(rows or [{"timesteps": study.training_steps(spec) + offset}])
    return cache.write(spec, frame)


def _probe(
    study: Study, spec: Spec, q_net: QNetwork, states: list[tuple[int, State]], probes: list[tuple[dict, gym.Env]]
) -> list[list[dict[str, float]]]:
    """The greedy results of every checkpoint on every probe env: ``results[checkpoint][probe]``."""
    if not probes:
        return [[] for _ in states]
    episodes = spec["eval_episodes"]
    if spec.get("learners") == "batched":
        # One lane per (checkpoint, probe env), all evaluated in one batched forward.
        lanes = GreedyLanes(q_net, [state for _, state in states for _ in probes])
        # Every lane steps its own env (a study's probe envs, built again for each checkpoint).
        envs = [*(env for _, env in probes), *(env for _ in states[1:] for _, env in study.probe_envs(spec))]
        flat = evaluate_greedy_batched(lanes, range(len(envs)), envs, episodes, study.eval_seed, study.info_keywords)
        return [flat[i * len(probes) : (i + 1) * len(probes)] for i in range(len(states))]
    results = []
    for _, state in states:
        # A lone DQN per checkpoint on an env of its own (``predict`` only), as the study always did.
        model = make_dqn(study.probe_envs(spec)[0][1], study.dqn_kwargs(spec), state)
        results.append([evaluate_greedy(model, env, episodes, study.eval_seed, study.info_keywords) for _, env in probes])
    return results


def _adapt(study: Study, specs: list[Spec], cache: RunCache) -> list[Path]:
    """Adaptation runs: each a lone ``DQN`` with an ``AdaptationCurveCallback``, or all in lockstep."""
    shared = {
        (spec["episodes"], spec.get("eval_every"), tuple(spec.get("eval_at") or ()), spec["eval_episodes"]) for spec in specs
    }
    if len(shared) != 1:
        raise ValueError(
            f"the adaptation runs of one job must share episodes, eval_every/eval_at and eval_episodes, got {shared}"
        )
    episodes, eval_every, eval_at_tuple, eval_episodes = shared.pop()
    eval_at = list(eval_at_tuple) or None
    models, eval_envs = [], []
    for spec in specs:  # each DQN seeds the global streams as it is built, so its start is its lone run's
        env, eval_env = study.adaptation_envs(spec)
        try:
            model = make_dqn(env, study.dqn_kwargs(spec), _load_init(spec, cache))
            models.append(freeze_body(model, study.adapt_layers(spec)))
        except ValueError as error:
            raise ValueError(f"adaptation run {run_key(spec)} (init={spec.get('init')!r}): {error}") from error
        eval_envs.append(eval_env)
    if len(specs) == 1 and specs[0].get("learners") != "batched":
        curves = [
            adaptation_curve(
                models[0], eval_envs[0], episodes, eval_every, eval_episodes, study.eval_seed, study.info_keywords, eval_at
            )
        ]
    else:
        curves = batched_adaptation_curves(
            models, eval_envs, episodes, eval_every, eval_episodes, study.eval_seed, study.info_keywords, eval_at
        )
    paths = []
    for spec, curve in zip(specs, curves, strict=True):
        for name, value in study.labels(spec).items():
            curve[name] = value
        paths.append(cache.write(spec, curve))
    return paths
