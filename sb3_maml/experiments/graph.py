"""
The job graph of a study: train θ, then every run that starts from it.

A study is two lists of run specs (see ``sb3_maml.experiments.cache``): *training* runs
(meta-training, or a multi-task DQN) that write weights, and *adaptation* runs that start from the
weights of a training run (``init``: its ``.pt`` file name, or ``None`` for a random start). A
training run may itself start from another's weights (a meta-training run warm-started from a
multi-task DQN, ``with_warm_start``). ``JobGraph`` turns them into stages of jobs, skipping what the
run cache already holds:

1. training runs that start from scratch;
2. training runs that start from the weights of stage 1;
3. adaptation runs.

Specs with ``learners="batched"`` are grouped: the adaptation runs that differ only in their lane
fields (seed, task, initial weights, ...) become one job of up to ``max_lanes`` runs trained in
lockstep (``sb3_maml.common.BatchedDQN``), and so do the multi-task DQN runs that differ only in
seed. Other specs are one job each (one lone SB3 run). The graph says nothing about where its jobs
run: a ``Backend`` executes each stage.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sb3_maml.experiments.cache import RunCache, Spec, run_key

# Fields in which the adaptation runs of one batched job may differ (everything else is shared).
# Arms are batched apart, since an arm may adapt on envs of its own (a task-aware observation, say).
ADAPTATION_LANE_FIELDS = ("seed", "task", "init", "n_tasks", "split", "noise_dbm", "train_tasks")
# A batch is split into at least ``workers`` jobs where each would still hold this many runs.
MIN_LANES = 8


@dataclass(frozen=True)
class Job:
    """One unit of work for a backend: a single run, or several runs trained in lockstep."""

    stage: str
    specs: tuple[Spec, ...]
    cost: float = field(default=0.0, compare=False)  # environment steps, to start the longest jobs first

    def keys(self) -> tuple[str, ...]:
        """The run keys of the job's runs (what a backend's error names)."""
        return tuple(run_key(spec) for spec in self.specs)


@dataclass(frozen=True)
class Stage:
    """The jobs of one stage, and how many of its runs were found in the cache."""

    label: str
    n_runs: int
    n_cached: int
    jobs: tuple[Job, ...]

    def summary(self) -> str:
        """``"<label>: <cached> of <runs> runs cached, <todo> to run"``, plus the jobs where runs are batched."""
        line = f"{self.label}: {self.n_cached} of {self.n_runs} runs cached, {self.n_runs - self.n_cached} to run"
        batched = [len(job.specs) for job in self.jobs if len(job.specs) > 1]
        if batched:
            lanes = f"{min(batched)} to {max(batched)} runs in lockstep"
            line += f"\n  as {len(self.jobs)} jobs, {len(batched)} of them batched ({lanes})"
        return line


class JobGraph:
    """
    The stages that run a study's training and adaptation specs, skipping cached runs.

    :param training: the training specs (``kind="train"``)
    :param adaptation: the adaptation specs (``kind="adapt"``), whose ``init`` names a training run's weights
    :param cache: the run cache
    :param is_dqn: whether a training spec is a plain multi-task DQN run (those batch by seed)
    :param cost: a run's environment steps, to order the jobs of a stage longest first
    :param workers: how many jobs can run at once; a large batch is split so that each worker gets one
    :param max_lanes: the most runs in one batched job
    """

    def __init__(
        self,
        training: Sequence[Spec],
        adaptation: Sequence[Spec],
        cache: RunCache,
        is_dqn: Callable[[Spec], bool],
        cost: Callable[[Spec], float],
        workers: int = 1,
        max_lanes: int = 64,
    ) -> None:
        if max_lanes < 1:
            raise ValueError(f"max_lanes must be >= 1, got {max_lanes}")
        for spec in [*training, *adaptation]:  # bad names are refused before any work
            run_key(spec)
            if spec.get("init") is not None:
                cache.file(spec["init"], "init")
        self.training, self.adaptation = list(training), list(adaptation)
        self.cache, self.is_dqn, self.cost = cache, is_dqn, cost
        self.workers, self.max_lanes = max(workers, 1), max_lanes

    def pending_training(self) -> set[str]:
        """
        The keys of the training runs to (re)do: those without a complete CSV, and those whose weights
        are gone or do not load (a study's docs keep no weights) while a run that starts from them, an
        adaptation or a warm-started training run, is still to do. Training is seeded, so a redone run
        gives the same weights.
        """
        keys = {run_key(spec) for spec in self.training}
        runs = [(run_key(spec), spec) for spec in [*self.training, *self.adaptation]]
        todo = {key for key, spec in runs if not self.cache.done(spec)}
        changed = True
        while changed:
            changed = False
            for key, spec in runs:
                source = (spec.get("init") or "").removesuffix(".pt")
                if key in todo and source in keys and source not in todo and not self.cache.has_weights(spec["init"]):
                    todo.add(source)
                    changed = True
        return todo & keys

    def stages(self) -> list[Stage]:
        """The three stages (see the module docstring), each with its jobs longest first."""
        pending = self.pending_training()
        first = [spec for spec in self.training if "init" not in spec]
        second = [spec for spec in self.training if "init" in spec]
        stages = [self._training_stage("meta-training and pre-training", first, pending)]
        if second:
            stages.append(self._training_stage("meta-training from pre-trained θ", second, pending))
        todo = [spec for spec in self.adaptation if not self.cache.done(spec)]
        jobs = [Job("adaptation", (spec,), self.cost(spec)) for spec in todo if spec.get("learners") != "batched"]
        batched = [spec for spec in todo if spec.get("learners") == "batched"]
        jobs += self._batches("adaptation", batched, ADAPTATION_LANE_FIELDS)
        stages.append(_stage("adaptation", len(self.adaptation), len(self.adaptation) - len(todo), jobs))
        return stages

    def _training_stage(self, label: str, specs: list[Spec], pending: set[str]) -> Stage:
        todo = [spec for spec in specs if run_key(spec) in pending]
        grouped = [spec.get("learners") == "batched" and self.is_dqn(spec) for spec in todo]
        jobs = [Job(label, (spec,), self.cost(spec)) for spec, group in zip(todo, grouped, strict=True) if not group]
        jobs += self._batches(label, [spec for spec, group in zip(todo, grouped, strict=True) if group], ("seed",))
        return _stage(label, len(specs), len(specs) - len(todo), jobs)

    def _batches(self, label: str, specs: list[Spec], lane_fields: Sequence[str]) -> list[Job]:
        """Group specs that agree outside ``lane_fields``, and split each group into jobs of at most ``max_lanes``."""
        groups: dict[str, list[Spec]] = {}
        for spec in specs:
            shared = {name: value for name, value in spec.items() if name not in lane_fields}
            groups.setdefault(run_key(shared), []).append(spec)
        jobs = []
        for group in groups.values():
            n_jobs = max(math.ceil(len(group) / self.max_lanes), min(self.workers, len(group) // MIN_LANES), 1)
            for part in np.array_split(np.arange(len(group)), n_jobs):
                members = tuple(group[i] for i in part)
                jobs.append(Job(label, members, float(sum(self.cost(spec) for spec in members))))
        return jobs


def _stage(label: str, n_runs: int, n_cached: int, jobs: list[Job]) -> Stage:
    return Stage(label, n_runs, n_cached, tuple(sorted(jobs, key=lambda job: -job.cost)))


def with_warm_start(spec: Spec, fraction: float, epoch_steps: int) -> tuple[Spec, Spec]:
    """
    Split a meta-training run's environment-step budget: a multi-task DQN pre-trains θ for ``fraction``
    of it (rounded to whole meta-epochs of ``epoch_steps`` steps), then meta-training starts from that
    θ for the rest. Returns the pre-training spec (shared by every configuration with the same seed and
    tasks) and the new meta-training spec; the two together use the budget of ``spec``.
    """
    if not 0.0 < fraction < 1.0:
        raise ValueError(f"fraction must be in (0, 1), got {fraction}")
    if spec["meta_epochs"] < 2:
        raise ValueError(f"a warm start needs meta_epochs >= 2 to split, got {spec['meta_epochs']}")
    # At least one meta-epoch on each side of the split.
    warm_epochs = min(max(round(spec["meta_epochs"] * fraction), 1), spec["meta_epochs"] - 1)
    steps = warm_epochs * epoch_steps
    pre: dict[str, Any] = {name: value for name, value in spec.items() if name != "config"}
    pre.update(arm="multitask", total_timesteps=steps, probe=False)
    meta = dict(spec, init=f"{run_key(pre)}.pt", warm_start_steps=steps, meta_epochs=spec["meta_epochs"] - warm_epochs)
    return pre, meta
