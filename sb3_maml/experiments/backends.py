"""
How the jobs of a study run: one after another, in a pool of worker processes, or on a Ray cluster.

A backend runs one stage of a ``JobGraph`` at a time: ``backend.run(function, jobs, label)`` calls
``function(job)`` for every job of the stage, in any order and in parallel where it can, and returns
when all have finished. Where jobs fail, the others still run to their end, and then one
``StageFailed`` is raised that lists every failed job (its run keys) with its cause. The job graph
itself knows nothing of how its jobs are executed, so that another engine (a cluster) can run the
same graph.

What survives what: a job's results are written by the job itself into the run cache, atomically,
so a rerun of the study after any failure (a raised error, a killed worker, a killed driver) redoes
only the runs that have no complete entry. The Ray backend also retries a job whose worker was
lost (``max_retries`` times); no backend retries a job that raised an error of its own. The process
backend's workers end with their driver: when it is stopped (``SIGTERM``, ``SIGINT``, killed), no
worker trains on.
"""

from __future__ import annotations

import argparse
import multiprocessing
import multiprocessing.connection
import os
import socket
import sys
import threading
from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from multiprocessing import get_context
from pathlib import Path
from typing import Any, TypeVar

from tqdm import tqdm

from sb3_maml.experiments.arguments import non_negative_int, positive_int

JobT = TypeVar("JobT")


class StageFailed(RuntimeError):
    """
    Jobs of a stage failed; raised once all its jobs have finished.

    :param label: the stage
    :param n_jobs: the stage's number of jobs
    :param failures: each failed job's description (its run keys) and the exception it ended with
    """

    def __init__(self, label: str, n_jobs: int, failures: Sequence[tuple[str, BaseException]]) -> None:
        self.label = label
        self.failures = list(failures)
        lines = [f"{label}: {len(self.failures)} of {n_jobs} jobs failed (the other jobs finished and are cached):"]
        lines += [f"  - {job}: {type(error).__name__}: {error}" for job, error in self.failures]
        super().__init__("\n".join(lines))


def describe(job: Any) -> str:
    """A job as an error names it: the run keys of a ``Job`` (``job.keys()``), else its ``repr``."""
    keys = getattr(job, "keys", None)
    if callable(keys):
        try:
            return ", ".join(str(key) for key in keys())
        except Exception:  # a job whose keys cannot be formed is named by its repr
            pass
    return repr(job)


class Backend(ABC):
    """Runs a stage's jobs; see the module docstring."""

    @abstractmethod
    def run(self, function: Callable[[JobT], Any], jobs: Sequence[JobT], label: str) -> None:
        """
        Call ``function(job)`` for every job (a picklable object), with a progress bar named ``label``;
        raise ``StageFailed`` after the last one where any failed.
        """


class SerialBackend(Backend):
    """Every job in this process, one after another."""

    def run(self, function: Callable[[JobT], Any], jobs: Sequence[JobT], label: str) -> None:
        failures: list[tuple[str, BaseException]] = []
        for job in tqdm(jobs, desc=label):
            try:
                function(job)
            except Exception as error:
                failures.append((describe(job), error))
        _raise_failures(label, len(jobs), failures)


class ProcessBackend(Backend):
    """
    A pool of ``workers`` spawned worker processes (``concurrent.futures.ProcessPoolExecutor``). A
    worker that dies (killed, out of memory) breaks the pool: its job and those not yet finished fail
    with ``BrokenProcessPool``, and a rerun of the study redoes them. The workers end with the driver:
    where ``run`` is left by an exception (``KeyboardInterrupt`` at ``SIGINT``, ``SystemExit``) it
    terminates them, and a worker whose driver process has ended (``SIGTERM``, ``SIGKILL``, a crash)
    exits at once, in the middle of its job, which leaves no entry for its unfinished runs.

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
        failures: list[tuple[str, BaseException]] = []
        pool = ProcessPoolExecutor(
            max_workers=min(self.workers, len(jobs)), mp_context=get_context("spawn"), initializer=_end_with_driver
        )
        try:
            futures = {pool.submit(function, job): job for job in jobs}
            for future in tqdm(as_completed(futures), total=len(futures), desc=label):
                error = future.exception()
                if error is not None:
                    failures.append((describe(futures[future]), error))
        except BaseException:
            _end_workers(pool)  # the driver stops: its workers do not train on
            raise
        finally:
            pool.shutdown(wait=True, cancel_futures=True)
        _raise_failures(label, len(jobs), failures)


def _end_with_driver() -> None:
    """
    A pool worker's initializer: a thread that ends this worker as soon as the process that started it
    has ended (its sentinel, a pipe that the operating system closes when that process exits or is killed).
    """
    parent = multiprocessing.parent_process()
    if parent is None or parent.sentinel is None:
        return
    sentinel = parent.sentinel

    def watch() -> None:
        multiprocessing.connection.wait([sentinel])
        os._exit(1)

    threading.Thread(target=watch, name="end-with-driver", daemon=True).start()


def _end_workers(pool: ProcessPoolExecutor, grace: float = 10.0) -> None:
    """Cancel the jobs of ``pool`` not started yet and terminate its workers (killed after ``grace`` seconds)."""
    # ``terminate_workers`` comes with Python 3.14; before it, the pool's processes are ``_processes``.
    processes = list((getattr(pool, "_processes", None) or {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for process in processes:
        process.terminate()
    for process in processes:
        process.join(grace)
        if process.is_alive():
            process.kill()
            process.join()


def _raise_failures(label: str, n_jobs: int, failures: list[tuple[str, BaseException]]) -> None:
    if failures:
        raise StageFailed(label, n_jobs, failures) from failures[0][1]


class RayBackend(Backend):
    """
    The jobs as Ray tasks of one CPU each (``pip install -e ".[ray]"``): on a local Ray started here
    with ``workers`` CPUs, or on the running cluster at ``address`` (``ray start --head`` prints it).

    Every job reads and writes the run cache itself, so the cache folder must be the same folder on
    every node (a local Ray, or a filesystem the cluster's nodes share, such as NFS), and every node
    needs the same Python environment with the study's code at the same paths: the workers get this
    process's ``sys.path`` as their ``PYTHONPATH``. A job whose files this machine then does not see
    is an error that says so.

    A job whose worker is lost (the process killed, out of memory, its node gone or pre-empted) is
    retried up to ``max_retries`` times, which is safe since a job writes each of its runs atomically
    and a retry skips those already done; a job that raises an error of its own is not retried. A
    failed job does not stop the others: the stage waits for all of them, then raises one
    ``StageFailed`` that names every failed job's runs and cause.

    :param workers: CPUs of the local Ray (ignored with ``address``: the cluster's CPUs are used)
    :param address: the address of a running Ray cluster (``"HOST:PORT"``, ``"ray://HOST:PORT"`` or
        ``"auto"``); None starts a local Ray
    :param max_retries: how many times a job whose worker was lost is run again (Ray's task
        ``max_retries``), at least 0; 3 by default, Ray's own default for tasks
    """

    def __init__(self, workers: int, address: str | None = None, max_retries: int = 3) -> None:
        if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
            raise ValueError(f"workers must be an integer >= 1, got {workers!r}")
        if isinstance(max_retries, bool) or not isinstance(max_retries, int) or max_retries < 0:
            raise ValueError(f"max_retries must be an integer >= 0, got {max_retries!r}")
        self.max_retries = max_retries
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
        # Lost workers are retried; an exception raised by the job itself is not (retry_exceptions=False).
        task = ray.remote(num_cpus=1, max_retries=self.max_retries, retry_exceptions=False)(_call)
        shared = ray.put(function)  # one copy of the function (and the study it holds) for every task
        pending = {task.remote(shared, job): job for job in jobs}
        failures: list[tuple[str, BaseException]] = []
        with tqdm(total=len(pending), desc=label) as bar:
            while pending:
                done, _ = ray.wait(list(pending), num_returns=1)
                for ref in done:
                    job = pending.pop(ref)
                    try:
                        _check_visible(ray.get(ref))
                    except Exception as error:
                        # A job's own error comes as a RayTaskError whose ``cause`` is the original exception.
                        failures.append((describe(job), getattr(error, "cause", None) or error))
                bar.update(len(done))
        _raise_failures(label, len(jobs), failures)


def parse_address(address: str) -> tuple[str, int] | None:
    """
    The host and port of a Ray address ``HOST:PORT`` or ``ray://HOST:PORT`` (None for ``"auto"``); a
    ``ValueError`` for anything else.
    """
    if address == "auto":
        return None
    host, _, port = address.removeprefix("ray://").rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) < 65536 or any(c.isspace() or c in "/@" for c in host):
        raise ValueError(f"address must be 'HOST:PORT', 'ray://HOST:PORT' or 'auto', got {address!r} (PORT in 1..65535)")
    return host.removeprefix("[").removesuffix("]"), int(port)


def _check_reachable(address: str, timeout: float = 10.0) -> None:
    """Refuse at once an address ``HOST:PORT`` (or ``ray://HOST:PORT``) where nothing listens: Ray would wait for minutes."""
    parsed = parse_address(address)
    if parsed is None:
        return  # "auto": Ray looks the cluster up on this machine
    host, port = parsed
    try:
        socket.create_connection((host, port), timeout=timeout).close()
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


def make_backend(name: str, workers: int, address: str | None = None, max_retries: int = 3) -> Backend:
    """
    The backend called ``name``: ``"process"``, a pool of ``workers`` processes, or ``"ray"``, Ray
    tasks on a local Ray of ``workers`` CPUs or on the cluster at ``address``, each job retried up to
    ``max_retries`` times where its worker is lost.
    """
    if name == "process":
        if address is not None:
            raise ValueError(f"address is for the ray backend only, got address={address!r} with backend {name!r}")
        return ProcessBackend(workers)
    if name == "ray":
        return RayBackend(workers, address, max_retries)
    raise ValueError(f"backend must be one of {list(BACKENDS)}, got {name!r}")


def _address(text: str) -> str:
    """``--address``: refused by ``argparse`` where it is not a Ray address (``parse_address``)."""
    try:
        parse_address(text)
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error)) from None
    return text


def add_backend_arguments(parser: argparse.ArgumentParser) -> None:
    """Add a study script's ``--backend``, ``--address``, ``--workers`` and ``--max-retries`` options to ``parser``."""
    parser.add_argument("--backend", choices=BACKENDS, default="process", help="process: a pool of worker processes "
                        "here (default); ray: Ray tasks, on a local Ray or on the cluster at --address")  # fmt: skip
    parser.add_argument("--address", type=_address, help="with --backend ray: the address of a running Ray cluster "
                        "(ray start --head prints it); without it a local Ray starts with --workers CPUs")  # fmt: skip
    parser.add_argument("--workers", type=positive_int, default=os.cpu_count() or 1, help="parallel workers (processes, "
                        "or the local Ray's CPUs)")  # fmt: skip
    parser.add_argument("--max-retries", type=non_negative_int, default=3, help="with --backend ray: how many times a "
                        "job whose worker was lost (killed, out of memory, node gone) is run again (default 3)")  # fmt: skip


def backend_from_arguments(args: argparse.Namespace, parser: argparse.ArgumentParser | None = None) -> Backend:
    """
    The backend that ``add_backend_arguments``'s options name. With ``parser``, an option it cannot
    use (``--address`` without ``--backend ray``, or where no cluster listens) is ``parser.error``,
    which names it; call this before any work.
    """
    try:
        return make_backend(args.backend, args.workers, args.address, getattr(args, "max_retries", 3))
    except ValueError as error:
        if parser is None:
            raise
        parser.error(f"argument --address: {error}" if args.address is not None else str(error))
