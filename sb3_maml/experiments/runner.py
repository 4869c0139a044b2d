"""Run a study's job graph on a backend."""

from __future__ import annotations

import functools
import os
import time
from collections.abc import Sequence

from sb3_maml.experiments.backends import Backend
from sb3_maml.experiments.cache import RunCache, Spec
from sb3_maml.experiments.graph import JobGraph
from sb3_maml.experiments.jobs import Study, run_job


def run_study(
    study: Study,
    training: Sequence[Spec],
    adaptation: Sequence[Spec],
    folder: str | os.PathLike[str],
    backend: Backend,
    workers: int = 1,
    max_lanes: int = 64,
) -> JobGraph:
    """
    Run every training and adaptation run of a study that the cache in ``folder`` lacks, stage by stage
    on ``backend``, printing for each stage how many runs were cached, how many are to run, and the
    stage's wall-clock time.

    :param workers: how many jobs the backend runs at once (large batches are split to keep each busy)
    :param max_lanes: the most runs in one batched job
    :return: the job graph that was run
    """
    cache = RunCache(folder)
    graph = JobGraph(training, adaptation, cache, study.is_dqn, study.cost, workers=workers, max_lanes=max_lanes)
    run = functools.partial(run_job, study, folder=str(cache.folder))
    for stage in graph.stages():
        print(stage.summary(), flush=True)
        if stage.jobs:
            start = time.perf_counter()
            backend.run(run, list(stage.jobs), stage.label)
            print(f"{stage.label}: done in {(time.perf_counter() - start) / 60:.1f} min", flush=True)
    return graph
