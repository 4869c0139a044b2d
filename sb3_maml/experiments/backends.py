"""
How the jobs of a study run: one after another, or in a pool of worker processes.

A backend runs one stage of a ``JobGraph`` at a time: ``backend.run(function, jobs, label)`` calls
``function(job)`` for every job of the stage, in any order and in parallel where it can, and returns
when all have finished (raising the first job's error). The job graph itself knows nothing of how
its jobs are executed, so that another engine (a cluster) can run the same graph.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from multiprocessing import get_context
from typing import Any, TypeVar

from tqdm import tqdm

JobT = TypeVar("JobT")


class Backend(ABC):
    """Runs a stage's jobs; see the module docstring."""

    @abstractmethod
    def run(self, function: Callable[[JobT], Any], jobs: Sequence[JobT], label: str) -> None:
        """Call ``function(job)`` for every job (a picklable object), with a progress bar named ``label``."""


class SerialBackend(Backend):
    """Every job in this process, one after another."""

    def run(self, function: Callable[[JobT], Any], jobs: Sequence[JobT], label: str) -> None:
        for job in tqdm(jobs, desc=label):
            function(job)


class ProcessBackend(Backend):
    """
    A pool of ``workers`` spawned worker processes (``concurrent.futures.ProcessPoolExecutor``).

    :param workers: the number of worker processes, at least 1 (1 runs the jobs in this process)
    """

    def __init__(self, workers: int) -> None:
        if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
            raise ValueError(f"workers must be an integer >= 1, got {workers!r}")
        self.workers = workers

    def run(self, function: Callable[[JobT], Any], jobs: Sequence[JobT], label: str) -> None:
        if self.workers == 1 or len(jobs) <= 1:
            SerialBackend().run(function, jobs, label)
            return
        with ProcessPoolExecutor(max_workers=min(self.workers, len(jobs)), mp_context=get_context("spawn")) as pool:
            futures = [pool.submit(function, job) for job in jobs]
            for future in tqdm(as_completed(futures), total=len(futures), desc=label):
                future.result()


BACKENDS = ("process",)


def make_backend(name: str, workers: int) -> Backend:
    """The backend called ``name`` (``"process"``: a pool of ``workers`` processes)."""
    if name == "process":
        return ProcessBackend(workers)
    raise ValueError(f"backend must be one of {list(BACKENDS)}, got {name!r}")
