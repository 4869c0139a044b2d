"""
Backends: every job of a stage runs, failures are reported once after all, lost Ray workers are
retried, and the process backend's workers end with their driver.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from sb3_maml.experiments import Job, ProcessBackend, RayBackend, SerialBackend, StageFailed, make_backend, run_key
from tests.waiting import process_ended, process_start, wait_until

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "OMP_NUM_THREADS": "1"}


def _job(name: str, folder: Path, **extra) -> Job:
    return Job("test", (dict(kind="adapt", arm=name, folder=str(folder), **extra),))


def _work(job: Job) -> list[str]:
    """
    A test job: note the attempt, then die (``die_once``), raise (``fail``), train for an hour
    (``hold``, after writing its process id to ``<arm>.running``) or write its file after a pause.
    """
    spec = job.specs[0]
    folder = Path(spec["folder"])
    with open(folder / f"{spec['arm']}.attempts", "a") as attempts:
        attempts.write("attempt\n")
    if spec.get("hold"):
        running = folder / f"{spec['arm']}.running"
        running.with_suffix(".tmp").write_text(str(os.getpid()))
        running.with_suffix(".tmp").replace(running)  # whole, once it is there
        time.sleep(3600)
    if spec.get("die_once") and not (folder / f"{spec['arm']}.died").exists():
        (folder / f"{spec['arm']}.died").touch()
        os.kill(os.getpid(), signal.SIGKILL)  # as a pre-empted or out-of-memory worker
    if spec.get("fail"):
        raise ValueError(f"job {spec['arm']} cannot go on")
    time.sleep(spec.get("pause", 0.0))
    path = folder / f"{spec['arm']}.csv"
    path.write_text("done\n")
    return [str(path)]


def _attempts(folder: Path, name: str) -> int:
    return len((folder / f"{name}.attempts").read_text().splitlines())


def _mixed(folder: Path) -> list[Job]:
    # Failures first, so that a backend that stopped at the first one would leave the slow jobs undone.
    return [
        _job("bad_a", folder, fail=True),
        _job("good_a", folder, pause=1.0),
        _job("bad_b", folder, fail=True),
        _job("good_b", folder, pause=1.0),
    ]


def _assert_one_error_after_all_jobs(error: StageFailed, folder: Path, jobs: list[Job]) -> None:
    message = str(error)
    assert message.startswith("test: 2 of 4 jobs failed")
    for job in jobs:
        spec = job.specs[0]
        if spec.get("fail"):
            assert run_key(spec) in message and f"ValueError: job {spec['arm']} cannot go on" in message
        else:
            assert (folder / f"{spec['arm']}.csv").exists(), "the stage raised before its other jobs finished"
            assert run_key(spec) not in message
    failed = sorted(run_key(job.specs[0]) for job in jobs if job.specs[0].get("fail"))
    assert sorted(key for key, _ in error.failures) == failed


@pytest.mark.parametrize("backend", [SerialBackend(), ProcessBackend(2)], ids=["serial", "process"])
@pytest.mark.timeout(300)
def test_a_stage_runs_every_job_then_raises_once_naming_every_failed_run(tmp_path: Path, backend) -> None:
    jobs = _mixed(tmp_path)
    with pytest.raises(StageFailed) as caught:
        backend.run(_work, jobs, "test")
    _assert_one_error_after_all_jobs(caught.value, tmp_path, jobs)
    assert isinstance(caught.value.__cause__, ValueError)


def test_ray_max_retries_is_validated() -> None:
    pytest.importorskip("ray")
    with pytest.raises(ValueError, match="max_retries must be an integer >= 0, got -1"):
        make_backend("ray", 1, max_retries=-1)


@pytest.fixture(scope="module")
def ray_backend():
    ray = pytest.importorskip("ray")
    # Ray runs its workers at niceness 15; at 0 they are not starved on a busy test machine.
    saved = os.environ.get("RAY_worker_niceness")
    os.environ["RAY_worker_niceness"] = "0"
    started = not ray.is_initialized()
    try:
        yield RayBackend(2, max_retries=2)
    finally:
        if started:
            ray.shutdown()
        if saved is None:
            os.environ.pop("RAY_worker_niceness", None)
        else:
            os.environ["RAY_worker_niceness"] = saved


@pytest.mark.timeout(600)
def test_ray_retries_a_job_whose_worker_dies_and_finishes_the_stage(tmp_path: Path, ray_backend) -> None:
    jobs = [_job("killed", tmp_path, die_once=True), _job("fine", tmp_path)]
    ray_backend.run(_work, jobs, "test")
    assert (tmp_path / "killed.csv").exists() and (tmp_path / "fine.csv").exists()
    assert _attempts(tmp_path, "killed") == 2 and _attempts(tmp_path, "fine") == 1


@pytest.mark.timeout(600)
def test_ray_waits_for_every_job_then_raises_once_naming_every_failed_run(tmp_path: Path, ray_backend) -> None:
    jobs = _mixed(tmp_path)
    with pytest.raises(StageFailed) as caught:
        ray_backend.run(_work, jobs, "test")
    _assert_one_error_after_all_jobs(caught.value, tmp_path, jobs)
    # A job that raises is not retried (only lost workers are).
    assert _attempts(tmp_path, "bad_a") == 1 and _attempts(tmp_path, "bad_b") == 1


# A driver whose two workers run a job of an hour each.
DRIVER = """
import signal, sys
from pathlib import Path
from sb3_maml.experiments import ProcessBackend
from tests.test_backends import _job, _work
signal.signal(signal.SIGINT, signal.default_int_handler)  # Ctrl-C, even where this process was started with it ignored
ProcessBackend(2).run(_work, [_job(name, Path(sys.argv[1]), hold=True) for name in ("long_a", "long_b")], "test")
"""


@pytest.mark.slow  # a driver and two workers in subprocesses, each importing torch and SB3
@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="tells ended processes from running ones in /proc")
@pytest.mark.parametrize("stop", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
@pytest.mark.timeout(600)
def test_a_driver_told_to_stop_leaves_no_worker_training(tmp_path: Path, stop: signal.Signals) -> None:
    log = tmp_path / "driver.log"  # a file, not a pipe, which workers left training would hold open
    with open(log, "w") as output:
        driver = subprocess.Popen([sys.executable, "-c", DRIVER, str(tmp_path)], cwd=ROOT, env=ENV, stderr=output)
    workers: dict[int, str | None] = {}
    try:
        running = [tmp_path / f"{name}.running" for name in ("long_a", "long_b")]
        wait_until(lambda: all(path.exists() for path in running) or driver.poll() is not None, "both jobs run")
        assert driver.poll() is None, log.read_text()[-3000:]
        workers = {pid: process_start(pid) for pid in (int(path.read_text()) for path in running)}
        assert all(start is not None for start in workers.values()) and driver.pid not in workers
        driver.send_signal(stop)
        driver.wait(timeout=60)
        assert driver.returncode == -stop, log.read_text()[-3000:]
        wait_until(lambda: all(process_ended(pid, start) for pid, start in workers.items()), "the workers end", limit=30)
    finally:
        for pid, start in workers.items():
            if not process_ended(pid, start):
                os.kill(pid, signal.SIGKILL)
        driver.kill()
        driver.wait()
