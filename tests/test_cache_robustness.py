"""
The run cache survives what a long study meets: killed drivers and workers, corrupt or half-written
entries, two drivers on one folder, and specs or files that point outside the cache.
"""

from __future__ import annotations

import collections
import errno
import os
import random
import re
import signal
import subprocess
import sys
import threading
from collections.abc import Callable
from pathlib import Path

import pandas as pd
import pytest
import torch as th

from sb3_maml import MetaDQN, load_resume_checkpoint, save_resume_checkpoint
from sb3_maml.common.files import is_temporary, temporary_path
from sb3_maml.common.resume import FORMAT, MAGIC
from sb3_maml.experiments import CacheWarning, JobGraph, RunCache, run_key
from sb3_maml.experiments import cache as cache_module
from sb3_maml.experiments.cache import record_path, write_csv_atomic
from tests.toy_envs import ChainGoalEnv
from tests.waiting import wait_until

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "OMP_NUM_THREADS": "1"}
SPEC = dict(kind="adapt", arm="random", devices=5, seed=0, task=1, init=None, episodes=3, eval_every=1)
CURVE = pd.DataFrame({"episode": [0, 1, 2, 3], "timesteps": [0, 100, 200, 300], "return": [-1.5, -1.25, -1.0, -0.75]})


# --- cache entries: atomic writes, completeness, corruption ---------------------------------------------------


def test_concurrent_writers_of_one_entry_never_collide(tmp_path: Path) -> None:
    path = tmp_path / "entry.csv"
    frames = [CURVE, CURVE.assign(timesteps=CURVE["timesteps"] + 1)]
    errors: list[BaseException] = []

    def write(frame: pd.DataFrame) -> None:
        try:
            for _ in range(50):
                write_csv_atomic(frame, path)
        except BaseException as error:  # the shared temporary name of one writer vanished under the other
            errors.append(error)

    threads = [threading.Thread(target=write, args=(frame,)) for frame in frames]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert not errors
    written = path.read_bytes()
    assert written in [frame.to_csv(index=False).encode() for frame in frames]
    assert not [name for name in os.listdir(tmp_path) if is_temporary(name)]
    assert temporary_path(path) != temporary_path(path)  # every write has a name of its own


def _legacy(cache: RunCache, text: bytes) -> Path:
    """An entry as written before completeness records: the CSV alone."""
    path = cache.path(SPEC)
    path.write_bytes(text)
    return path


def _corrupt(kind: str, cache: RunCache) -> Path:
    path = cache.write(SPEC, CURVE)
    data = path.read_bytes()
    if kind == "truncated":
        path.write_bytes(data[: len(data) // 2])
    elif kind == "empty":
        path.write_bytes(b"")
    elif kind == "changed":
        path.write_bytes(data.replace(b"-0.75", b"-0.25"))
    elif kind == "bad record":
        record_path(path).write_text("{not json")
    elif kind == "legacy cut at a line end":
        record_path(path).unlink()
        path.write_bytes(b"".join(data.splitlines(keepends=True)[:-1]))
    elif kind == "legacy cut mid-line":
        record_path(path).unlink()
        path.write_bytes(data[:-3])
    elif kind == "legacy empty":
        record_path(path).unlink()
        path.write_bytes(b"")
    return path


REASONS = {
    "truncated": "cut short",
    "empty": "cut short",
    "changed": "SHA-256",
    "bad record": "record .* is unreadable",
    "legacy cut at a line end": r"episodes \[0, 1, 2\], where its spec implies \[0, 1, 2, 3\]",
    "legacy cut mid-line": "last line is cut short",
    "legacy empty": "it is empty",
}


@pytest.mark.parametrize("kind", list(REASONS))
def test_a_corrupt_csv_entry_is_redone_with_a_warning_and_never_loaded(tmp_path: Path, kind: str) -> None:
    cache = RunCache(tmp_path)
    path = _corrupt(kind, cache)
    with pytest.warns(CacheWarning, match=rf"{path.name} is incomplete or corrupt: .*{REASONS[kind]}.*; the run is redone"):
        assert not cache.done(SPEC)
    with pytest.raises(ValueError, match=rf"run cache entry .*{path.name} is incomplete or corrupt: .*{REASONS[kind]}"):
        cache.load([SPEC])
    # The redo replaces the entry, which is then complete.
    cache.write(SPEC, CURVE)
    assert cache.done(SPEC)
    pd.testing.assert_frame_equal(cache.load([SPEC]), CURVE)


class _Stopped(Exception):
    """A writer stopped at a chosen write (a crash, a kill) in a test."""


@pytest.mark.parametrize(
    "stops_at",
    [lambda path, data: path.suffix == ".csv", lambda path, data: path.suffix == ".done" and b"sha256" in data],
    ids=["before the new CSV is in place", "before its new record"],
)
def test_a_redo_stopped_midway_leaves_an_entry_that_is_not_done(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, stops_at
) -> None:
    # A corrupt entry that its record tells apart, though its CSV is a well-formed table of the right rows.
    cache = RunCache(tmp_path)
    path = _corrupt("changed", cache)
    with pytest.warns(CacheWarning, match="SHA-256"):
        assert not cache.done(SPEC)
    write = cache_module.write_bytes_atomic

    def write_until_stopped(target: Path, data: bytes) -> Path:
        if stops_at(Path(target), data):
            raise _Stopped
        return write(target, data)

    monkeypatch.setattr(cache_module, "write_bytes_atomic", write_until_stopped)
    with pytest.raises(_Stopped):
        cache.write(SPEC, CURVE)
    monkeypatch.undo()
    with pytest.warns(CacheWarning, match=rf"{path.name} is incomplete or corrupt: .*marks it as being rewritten"):
        assert not cache.done(SPEC)
    with pytest.raises(ValueError, match=rf"{path.name} is incomplete or corrupt: .*marks it as being rewritten"):
        cache.load([SPEC])
    cache.write(SPEC, CURVE)  # the redo, not stopped
    assert cache.done(SPEC)
    pd.testing.assert_frame_equal(cache.load([SPEC]), CURVE)


def test_an_entry_without_a_record_that_is_whole_is_read_silently(tmp_path: Path, recwarn: pytest.WarningsRecorder) -> None:
    # Committed studies (docs/*/runs) were written before completeness records existed.
    cache = RunCache(tmp_path)
    _legacy(cache, CURVE.to_csv(index=False).encode())
    assert cache.done(SPEC)
    pd.testing.assert_frame_equal(cache.load([SPEC]), CURVE)
    assert not [warning for warning in recwarn if issubclass(warning.category, CacheWarning)]


def test_a_leftover_temporary_file_is_never_read(tmp_path: Path) -> None:
    cache = RunCache(tmp_path)
    leftover = temporary_path(cache.path(SPEC))
    leftover.write_bytes(CURVE.to_csv(index=False).encode()[:20])  # a writer killed midway
    assert not cache.done(SPEC) and cache.load([SPEC]).empty
    cache.write(SPEC, CURVE)
    assert cache.done(SPEC)
    pd.testing.assert_frame_equal(cache.load([SPEC]), CURVE)


def test_truncated_weights_are_refused_by_name_and_their_training_run_is_redone(tmp_path: Path) -> None:
    cache = RunCache(tmp_path)
    train = dict(kind="train", arm="fomaml", devices=5, seed=0, meta_epochs=1)
    adapt = dict(SPEC, arm="fomaml", init=f"{run_key(train)}.pt")
    cache.write(train, pd.DataFrame({"timesteps": [400]}))
    weights = cache.save_weights(train, {"w": th.arange(1000, dtype=th.float32)})
    assert cache.has_weights(adapt["init"])
    weights.write_bytes(weights.read_bytes()[:300])  # a worker killed mid-save, by a writer that was not atomic
    with pytest.warns(CacheWarning, match=rf"weights .*{weights.name} are incomplete or corrupt"):
        assert not cache.has_weights(adapt["init"])
    with pytest.raises(ValueError, match=rf"init='{adapt['init']}': the weights .*{weights.name} cannot be used"):
        cache.load_weights(adapt["init"])
    graph = JobGraph([train], [adapt], cache, lambda spec: False, lambda spec: 1.0)
    with pytest.warns(CacheWarning):
        assert graph.pending_training() == {run_key(train)}


@pytest.mark.parametrize(
    ("field", "value"),
    [("kind", "../../escape"), ("arm", "a/b"), ("arm", "..\\up"), ("arm", ".hidden"), ("seed", "x" * 65), ("arm", "")],
)
def test_spec_fields_that_become_file_names_are_validated(field: str, value: str) -> None:
    with pytest.raises(ValueError, match=rf"spec field '{field}' becomes part of a file name.*got {re.escape(repr(value))}"):
        run_key(dict(SPEC, **{field: value}))


@pytest.mark.parametrize("init", ["../outside.pt", "/etc/passwd", "sub/dir.pt", ".hidden.pt", "..", 3])
def test_init_paths_outside_the_cache_are_refused_before_any_work(tmp_path: Path, init) -> None:
    with pytest.raises(
        ValueError, match=rf"init must be a file name inside the run cache folder.*got {re.escape(repr(init))}"
    ):
        JobGraph([], [dict(SPEC, init=init)], RunCache(tmp_path / "runs"), lambda spec: False, lambda spec: 1.0)


def test_a_symbolic_link_out_of_the_cache_is_refused(tmp_path: Path) -> None:
    cache = RunCache(tmp_path / "runs")
    (tmp_path / "secret.pt").write_bytes(b"")
    (cache.folder / "link.pt").symlink_to(tmp_path / "secret.pt")
    with pytest.raises(ValueError, match=r"init='link.pt' resolves to .*secret.pt, outside the run cache"):
        cache.load_weights("link.pt")


# --- resume checkpoints: header, version, truncation ------------------------------------------------------------


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    model = MetaDQN(
        "MlpPolicy", ChainGoalEnv(), meta_batch_size=2, support_episodes=1, query_episodes=1, learning_starts=4,
        batch_size=8, policy_kwargs=dict(net_arch=[8]), seed=0,
    )  # fmt: skip
    model.learn(30)
    path = tmp_path_factory.mktemp("checkpoint") / "run.resume.pt"
    save_resume_checkpoint(model, path, {"rows": [1, 2]})
    return path


def test_a_checkpoint_starts_with_its_header_and_round_trips(checkpoint: Path) -> None:
    assert checkpoint.read_bytes().startswith(MAGIC + b'{"algorithm": "MetaDQN", "format": "' + FORMAT.encode())
    model, extra = load_resume_checkpoint(checkpoint, ChainGoalEnv())
    assert isinstance(model, MetaDQN) and extra == {"rows": [1, 2]}


def _without_header(path: Path, original: Path) -> None:
    # The layout of earlier checkpoints: a bare torch.save of a dict, opened with weights_only=False.
    th.save({"format": "sb3-maml-resume/1", "algorithm": "MetaDQN"}, path)


def _other_version(path: Path, original: Path) -> None:
    path.write_bytes(original.read_bytes().replace(FORMAT.encode(), b"sb3-maml-resume/9", 1))


def _truncated(path: Path, original: Path) -> None:
    path.write_bytes(original.read_bytes()[: original.stat().st_size // 2])


def _damaged(path: Path, original: Path) -> None:
    data = original.read_bytes()
    path.write_bytes(data[:-1] + bytes([data[-1] ^ 0xFF]))


def _empty(path: Path, original: Path) -> None:
    path.write_bytes(b"")


@pytest.mark.parametrize(
    ("damage", "reason"),
    [
        (_without_header, "has no sb3-maml resume header"),
        (_other_version, "of format 'sb3-maml-resume/9'"),
        (_truncated, "cut short"),
        (_damaged, "SHA-256"),
        (_empty, "has no sb3-maml resume header"),
    ],
    ids=["no header", "other version", "truncated", "damaged", "empty"],
)
def test_a_checkpoint_without_a_valid_header_is_refused_by_name(tmp_path: Path, checkpoint: Path, damage, reason) -> None:
    path = tmp_path / "broken.resume.pt"
    damage(path, checkpoint)
    with pytest.raises(ValueError, match=rf"broken\.resume\.pt' is not a readable resume checkpoint .*{reason}"):
        load_resume_checkpoint(path, ChainGoalEnv())


# --- claims -------------------------------------------------------------------------------------------------------


@pytest.mark.skipif(sys.platform == "win32", reason="claims are flock locks, which Windows lacks")
def test_a_claim_waits_for_its_holder_and_is_released_when_the_holder_dies(tmp_path: Path) -> None:
    cache = RunCache(tmp_path)
    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys, time\nfrom sb3_maml.experiments import RunCache\n"
         f"with RunCache({str(tmp_path)!r}).claim([{SPEC!r}]):\n    print('held', flush=True)\n    time.sleep(600)"],
        stdout=subprocess.PIPE, text=True, cwd=ROOT, env=ENV,
    )  # fmt: skip
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == "held"
        acquired = threading.Event()

        def claim() -> None:
            with cache.claim([SPEC]):
                acquired.set()

        with pytest.warns(CacheWarning, match=rf"run {run_key(SPEC)} is claimed by .* pid {holder.pid}.*waiting") as caught:
            waiter = threading.Thread(target=claim)
            waiter.start()
            wait_until(lambda: len(caught), "the second claimant warns that it waits")  # then it waits on the lock
            assert not acquired.is_set()
            holder.send_signal(signal.SIGKILL)  # the holder dies without releasing: the OS releases its lock
            waiter.join(timeout=60)
        assert acquired.is_set()
    finally:
        holder.kill()
        holder.wait()
    assert not (tmp_path / f"{run_key(SPEC)}.lock").exists()


@pytest.mark.skipif(sys.platform == "win32", reason="claims are flock locks, which Windows lacks")
def test_without_file_locks_a_claim_warns_and_its_job_runs_unclaimed(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # An NFS mount without lockd: flock fails with ENOLCK.
    def flock(descriptor: int, operation: int) -> None:
        raise OSError(errno.ENOLCK, os.strerror(errno.ENOLCK))

    monkeypatch.setattr(cache_module.fcntl, "flock", flock)
    cache = RunCache(tmp_path)
    ran = []
    with pytest.warns(
        CacheWarning, match=r"without working file locks .*: two drivers on this folder may train one run twice"
    ):
        with cache.claim([SPEC, dict(SPEC, seed=1)]):
            ran.append(True)
    assert ran and not list(tmp_path.glob("*.lock"))


@pytest.mark.skipif(sys.platform == "win32", reason="claims are flock locks, which Windows lacks")
def test_a_claim_that_fails_otherwise_raises(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def flock(descriptor: int, operation: int) -> None:
        raise OSError(errno.EIO, os.strerror(errno.EIO))

    monkeypatch.setattr(cache_module.fcntl, "flock", flock)
    with pytest.raises(OSError, match=os.strerror(errno.EIO)):
        with RunCache(tmp_path).claim([SPEC]):
            pass


# --- whole studies: killed drivers and workers, two drivers at once ----------------------------------------------


def _driver(out: Path, workers: int = 1) -> list[str]:
    return [sys.executable, "-m", "tests.cache_driver", str(out), "--workers", str(workers)]


def _run(out: Path, workers: int = 1) -> subprocess.CompletedProcess:
    result = subprocess.run(_driver(out, workers), capture_output=True, text=True, cwd=ROOT, env=ENV, timeout=600)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    return result


def _csvs(out: Path) -> dict[str, bytes]:
    # SB3's logs (with their wall-clock columns) aside, every CSV of the cache.
    paths = (out / "runs").glob("*.csv")
    return {path.name: path.read_bytes() for path in sorted(paths) if not path.name.endswith("_log.csv")}


def _started(out: Path) -> collections.Counter:
    path = out / "started.txt"
    return collections.Counter(path.read_text().split() if path.exists() else ())


def _complete(out: Path) -> int:
    return len(list((out / "runs").glob("*.done")))


def _resume_checkpoint(out: Path) -> Path | None:
    return next((out / "runs").glob("train_fomaml_*.resume.pt"), None)


def _moment(runs: int, entries: int) -> Callable[[Path], bool]:
    return lambda out: len(_started(out)) >= runs and _complete(out) >= entries


# The moments of the study of tests/cache_driver.py (one worker), in the order it reaches them, each read
# from its folder: how many of its 6 runs have started training (the driver's journal), the resume
# checkpoint of its meta-training run, how many of its 7 entries (6 result CSVs and the meta-training
# run's log) are complete. Each holds from then on, killed or not; the last is before the last entry.
MOMENTS: list[tuple[str, Callable[[Path], bool]]] = [
    ("the meta-training run started", _moment(1, 0)),
    ("its first resume checkpoint", lambda out: _resume_checkpoint(out) is not None or _complete(out) >= 2),
    ("its log was complete", _moment(1, 1)),
    ("the meta-training run was complete", _moment(1, 2)),
    ("the multi-task DQN started", _moment(2, 2)),
    ("the training stage was complete", _moment(2, 3)),
]
for _n in range(1, 5):
    MOMENTS.append((f"adaptation run {_n} started", _moment(2 + _n, 2 + _n)))
    if _n < 4:
        MOMENTS.append((f"adaptation run {_n} was complete", _moment(2 + _n, 3 + _n)))


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> dict[str, bytes]:
    out = tmp_path_factory.mktemp("uninterrupted")
    _run(out)
    csvs = _csvs(out)
    assert len(csvs) == 6 and set(_started(out).values()) == {1}
    return csvs


def _start_and_wait_for_work(out: Path, workers: int = 1) -> subprocess.Popen:
    process = subprocess.Popen(_driver(out, workers), stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
                               cwd=ROOT, env=ENV)  # fmt: skip
    assert process.stdout is not None
    for line in process.stdout:  # the first stage's line: the imports are over, the jobs start
        if "to run" in line:
            break
    return process


def _kill_when(process: subprocess.Popen, reached: Callable[[], bool], what: str) -> None:
    """SIGKILL ``process`` as soon as ``reached()`` holds; it must not have ended before."""
    wait_until(lambda: reached() or process.poll() is not None, what)
    assert process.poll() is None, f"the study ended before {what}"
    process.send_signal(signal.SIGKILL)
    process.wait()


@pytest.mark.slow
@pytest.mark.timeout(1800)
def test_a_study_killed_at_random_moments_of_its_progress_then_rerun_writes_the_uninterrupted_csvs(
    tmp_path: Path, reference
) -> None:
    # Three moments of the study drawn at random (seeded), whatever the machine's speed: each kill comes mid-study.
    for index in sorted(random.Random(6).sample(range(len(MOMENTS)), 3)):
        what, reached = MOMENTS[index]
        process = _start_and_wait_for_work(tmp_path)
        _kill_when(process, lambda reached=reached: reached(tmp_path), what)
    final = _run(tmp_path)
    assert any(not line.endswith(" 0 to run") for line in final.stdout.splitlines() if "to run" in line), (
        "the kills came after the study had finished"
    )
    assert _csvs(tmp_path) == reference

    # Then every kind of damage at once: the rerun redoes exactly those runs, naming each file.
    runs = tmp_path / "runs"
    adapt = sorted(runs.glob("adapt_fomaml_*.csv"))[0]
    adapt.write_bytes(adapt.read_bytes()[: adapt.stat().st_size // 2])
    empty = sorted(runs.glob("adapt_random_*.csv"))[0]
    empty.write_bytes(b"")
    weights = sorted(runs.glob("train_fomaml_*.pt"))[0]
    weights.write_bytes(weights.read_bytes()[:100])
    temporary_path(runs / "stray.csv").write_text("episode\n0\n")
    redo = _run(tmp_path)
    for path, why in ((adapt, "cut short"), (empty, "cut short"), (weights, "not a readable torch file")):
        assert f"{path.name} " in redo.stderr and why in redo.stderr.split(path.name, 1)[1].split("\n", 1)[0]
    assert "meta-training and pre-training: 1 of 2 runs cached, 1 to run" in redo.stdout  # θ, to redo its adaptation
    assert "adaptation: 2 of 4 runs cached, 2 to run" in redo.stdout
    assert _csvs(tmp_path) == reference


@pytest.mark.slow
@pytest.mark.timeout(1800)
def test_a_worker_killed_mid_job_then_rerun_writes_the_uninterrupted_csvs(tmp_path: Path, reference) -> None:
    process = _start_and_wait_for_work(tmp_path, workers=2)
    # The worker of the meta-training run, once the run is past its first meta-epoch: its claim names it.
    checkpoint = wait_until(lambda: _resume_checkpoint(tmp_path) or process.poll() is not None, "a resume checkpoint")
    assert process.poll() is None, "the study ended before its meta-training run wrote a resume checkpoint"
    assert isinstance(checkpoint, Path)
    claim = checkpoint.with_name(checkpoint.name.removesuffix(".resume.pt") + ".lock").read_text()
    holder = re.search(r" pid (\d+) ", claim)
    assert holder is not None and int(holder.group(1)) != process.pid, claim
    worker = int(holder.group(1))
    os.kill(worker, signal.SIGKILL)
    process.wait()
    assert process.returncode != 0 and not list((tmp_path / "runs").glob("train_fomaml_*.csv"))  # killed mid-job
    _run(tmp_path)  # lone runs compute the same with any number of workers
    assert _csvs(tmp_path) == reference


@pytest.mark.slow
@pytest.mark.timeout(1800)
def test_two_drivers_on_one_cache_write_the_csvs_of_one_and_train_nothing_twice(tmp_path: Path, reference) -> None:
    processes = [
        subprocess.Popen(_driver(tmp_path), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT, env=ENV)
        for _ in range(2)
    ]
    outputs = [process.communicate(timeout=600) for process in processes]
    for process, (stdout, stderr) in zip(processes, outputs, strict=True):
        assert process.returncode == 0, stdout[-3000:] + stderr[-3000:]
    assert _csvs(tmp_path) == reference
    assert set(_started(tmp_path).values()) == {1}, _started(tmp_path)
    assert not list((tmp_path / "runs").glob("*.lock"))


# --- command lines: bad arguments are refused before any work ----------------------------------------------------


@pytest.mark.parametrize(
    ("script", "arguments", "message"),
    [
        ("reproduce_paper", ["--workers", "0"], "argument --workers: must be an integer >= 1, got '0'"),
        ("reproduce_paper", ["--seeds", "-2"], "argument --seeds: must be an integer >= 1, got '-2'"),
        ("reproduce_paper", ["--resume-every", "0"], "argument --resume-every: must be an integer >= 1, got '0'"),
        ("reproduce_paper", ["--budget-points", "0"], "argument --budget-points: must be an integer >= 1, got '0'"),
        ("reproduce_paper", ["--preset", "huge"], "argument --preset: invalid choice: 'huge'"),
        ("reproduce_paper", ["--figure", "nope"], "argument --figure: invalid choice: 'nope'"),
        ("reproduce_paper", ["--backend", "ray", "--address", "nowhere"], "argument --address: address must be 'HOST:PORT'"),
        ("reproduce_paper", ["--address", "127.0.0.1:6379"], "argument --address: address is for the ray backend only"),
        ("reproduce_paper", ["--max-retries", "-1"], "argument --max-retries: must be an integer >= 0, got '-1'"),
        ("measure_payoff", ["--seeds", "0"], "argument --seeds: must be an integer >= 1, got '0'"),
        ("search_meta", ["--workers", "-1"], "argument --workers: must be an integer >= 1, got '-1'"),
        ("search_hyperparams", ["--seeds", "0"], "argument --seeds: must be an integer >= 1, got '0'"),
    ],
)
def test_the_scripts_refuse_bad_arguments_before_any_work(
    tmp_path: Path, import_example, monkeypatch: pytest.MonkeyPatch, capsys, script: str, arguments: list[str], message: str
) -> None:
    main = import_example(script).main
    monkeypatch.setattr(sys, "argv", [f"{script}.py", "--out", str(tmp_path / "out"), *arguments])
    with pytest.raises(SystemExit) as caught:
        main()
    assert caught.value.code == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "out").exists()  # nothing was written


@pytest.mark.skipif(not Path("/proc/self").is_dir(), reason="/proc is the folder no one can write to")
def test_an_out_folder_that_cannot_be_written_is_refused(import_example, monkeypatch: pytest.MonkeyPatch, capsys) -> None:
    main = import_example("reproduce_paper").main
    monkeypatch.setattr(sys, "argv", ["reproduce_paper.py", "--out", "/proc/no/such/study"])
    with pytest.raises(SystemExit):
        main()
    assert "argument --out: must be a folder this user can write to, but '/proc/no/such/study' cannot be created" in (
        capsys.readouterr().err
    )
