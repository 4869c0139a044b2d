"""
How the jobs of a study run: one after another, in a pool of worker processes, or on a Ray cluster.

A backend runs one stage of a ``JobGraph`` at a time: ``backend.run(function, jobs, label)`` calls
``function(job)`` for every job of the stage, in any order and in parallel where it can, and returns
when all have finished (raising the first job's error). The job graph itself knows nothing of how
its jobs are executed, so that another engine (a cluster) can run the same graph.
"""

from __future__ import annotations

import argparse
import os
import socket
import sys
from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from multiprocessing import get_context
from pathlib import Path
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


class RayBackend(Backend):
    """
    The jobs as Ray tasks of one CPU each (``pip install -e ".[ray]"``): on a local Ray started here
    with ``workers`` CPUs, or on the running cluster at ``address`` (``ray start --head`` prints it).

    Every job reads and writes the run cache itself, so the cache folder must be the same folder on
    every node (a local Ray, or a filesystem the cluster's nodes share, such as NFS), and every node
    needs the same Python environment with the study's code at the same paths: the workers get this
    process's ``sys.path`` as their ``PYTHONPATH``. A job whose files this machine then does not see
    is an error that says so.

    :param workers: CPUs of the local Ray (ignored with ``address``: the cluster's CPUs are used)
    :param address: the address of a running Ray cluster (``"HOST:PORT"``, ``"ray://HOST:PORT"`` or
        ``"auto"``); None starts a local Ray
    """

    def __init__(self, workers: int, address: str | None = None) -> None:
        if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
            raise ValueError(f"workers must be an integer >= 1, got {workers!r}")
        try:
            import ray
        except ImportError as error:
            raise ImportError(
                'backend "ray" needs Ray, which is an optional extra: pip install -e ".[ray]" (or pip install "ray>=2.40")'
            ) from error
        self.ray = ray
        self.workers = workers
        self.address = address
        if ray.is_initialized():
            return
        env = {"PYTHONPATH": os.pathsep.join(path for path in sys.path if path), "OMP_NUM_THREADS": "1"}
        if address is None:
            ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False, runtime_env={"env_vars": env})
            return
        _check_reachable(address)
        try:
            ray.init(address=address, log_to_driver=False, runtime_env={"env_vars": env})
        except (ConnectionError, RuntimeError, ValueError) as error:
            raise ValueError(
                f"address={address!r}: no Ray cluster could be reached there ({type(error).__name__}: {error}); start one "
                f"with `ray start --head` and pass the address it prints, or leave --address out for a local Ray"
            ) from error

    def run(self, function: Callable[[JobT], Any], jobs: Sequence[JobT], label: str) -> None:
        ray = self.ray
        task = ray.remote(num_cpus=1, max_retries=0)(_call)
        shared = ray.put(function)  # one copy of the function (and the study it holds) for every task
        pending = [task.remote(shared, job) for job in jobs]
        with tqdm(total=len(pending), desc=label) as bar:
            while pending:
                done, pending = ray.wait(pending, num_returns=1)
                for written in ray.get(done):
                    _check_visible(written)
                bar.update(len(done))


def _check_reachable(address: str, timeout: float = 10.0) -> None:
    """Refuse at once an address ``HOST:PORT`` (or ``ray://HOST:PORT``) where nothing listens: Ray would wait for minutes."""
    if address == "auto":
        return  # Ray looks the cluster up on this machine
    host, _, port = address.removeprefix("ray://").rpartition(":")
    if not host or not port.isdigit():
        raise ValueError(f"address must be 'HOST:PORT', 'ray://HOST:PORT' or 'auto', got {address!r}")
    try:
        socket.create_connection((host, int(port)), timeout=timeout).close()
    except OSError as error:
        raise ValueError(
            f"address={address!r}: no Ray cluster could be reached there ({error}); start one with `ray start --head` "
            f"and pass the address it prints, or leave --address out for a local Ray"
        ) from error


def _call(function: Callable[[JobT], Any], job: JobT) -> Any:
    """A Ray task: ``function(job)``."""
    return function(job)


def _check_visible(written: Any) -> None:
    """The files a job reports must exist here: the run cache must be one folder for every node."""
    for path in written if isinstance(written, list | tuple) else ():
        if isinstance(path, str | os.PathLike) and not Path(path).exists():
            raise ValueError(
                f"a Ray worker wrote {path!s}, which this machine does not see: the run cache (--out) must be a folder "
                f"that every node of the cluster shares, at the same path"
            )


BACKENDS = ("process", "ray")


def make_backend(name: str, workers: int, address: str | None = None) -> Backend:
    """
    The backend called ``name``: ``"process"``, a pool of ``workers`` processes, or ``"ray"``, Ray
    tasks on a local Ray of ``workers`` CPUs or on the cluster at ``address``.
    """
    if name == "process":
        if address is not None:
            raise ValueError(f"address is for the ray backend only, got address={address!r} with backend {name!r}")
        return ProcessBackend(workers)
    if name == "ray":
        return RayBackend(workers, address)
    raise ValueError(f"backend must be one of {list(BACKENDS)}, got {name!r}")


def add_backend_arguments(parser: argparse.ArgumentParser) -> None:
    """Add a study script's ``--backend``, ``--address`` and ``--workers`` options to ``parser``."""
    parser.add_argument("--backend", choices=BACKENDS, default="process", help="process: a pool of worker processes "
                        "here (default); ray: Ray tasks, on a local Ray or on the cluster at --address")  # fmt: skip
    parser.add_argument("--address", help="with --backend ray: the address of a running Ray cluster (ray start --head "
                        "prints it); without it a local Ray starts with --workers CPUs")  # fmt: skip
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="parallel workers (processes, or the "
                        "local Ray's CPUs)")  # fmt: skip


def backend_from_arguments(args: argparse.Namespace) -> Backend:
    """The backend that ``add_backend_arguments``'s options name."""
    return make_backend(args.backend, args.workers, args.address)
