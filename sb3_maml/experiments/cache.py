"""
The run cache of a study: one CSV per finished run, named by a hash of the run's spec.

A *spec* is a JSON-able dict that says everything a run depends on (its settings, seed, task and
the spec of the run its weights start from). ``run_key`` names a run by it, so that a changed
setting is a new run and an unchanged one is found again. Its weights (``<key>.pt``) are kept only
while a run that starts from them is still to do.

A run counts as done when its CSV is a complete entry. Every file is written atomically and durably
(``sb3_maml.common.files``: a temporary name unique to the writer, fsync, rename, fsync of the
folder), and a CSV gets a record written after it, ``<name>.done``, with its row count, size and
SHA-256. An entry that is written again (a redo) first has its record replaced by one that marks it
as being rewritten, so that a writer stopped at any point leaves an entry that is not done, never a
CSV without a record. On read, a CSV whose bytes do not match its record, or whose record marks it
as being rewritten, is incomplete or corrupt. A CSV without a record (written before records
existed) must parse as a table whose every line has the header's fields and, for an adaptation run,
whose rows are the evaluations its spec implies. An incomplete entry is never read as data: ``done``
says False with a ``CacheWarning`` that names the file and why (the run is redone), ``load`` raises
a ``ValueError`` that names it.

Two processes, on one machine or on machines sharing the folder, never run one run at once:
``claim`` holds an exclusive lock (``flock``) on ``<key>.lock`` while a job runs, which the
operating system releases if its holder dies; a second claimant waits, then finds the run done.
Where the folder's filesystem has no working locks, ``claim`` warns and claims nothing.

Every path the cache opens stays inside its folder: the spec fields that become file names
(``kind``, ``arm``, ... see ``run_key``) and the file names a spec holds (``init``) are checked.
"""

from __future__ import annotations

import contextlib
import csv
import errno
import hashlib
import io
import json
import os
import re
import socket
import time
import warnings
from collections.abc import Iterable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import IO, Any

import pandas as pd
import torch as th

from sb3_maml.common.files import write_atomic, write_bytes_atomic
from sb3_maml.evaluation import EvaluationSchedule

try:
    import fcntl
except ImportError:  # Windows: no claims (see ``RunCache.claim``)
    fcntl = None  # type: ignore[assignment]

Spec = dict[str, Any]

# The spec fields that name a run in its key, before the hash, so that a cache folder is readable.
_NAME_FIELDS = ("kind", "arm", "devices", "noise_dbm", "seed")
# What a name field's value may be: no separators, no "..", nothing hidden, at most this long.
_NAME_VALUE = re.compile(r"[A-Za-z0-9_+=-][A-Za-z0-9_.+=-]*")
MAX_NAME_FIELD_LENGTH = 64
MAX_FILE_NAME_LENGTH = 200
RECORD_SUFFIX = ".done"
RECORD_FORMAT = "sb3-maml-cache-record/1"
LOCK_SUFFIX = ".lock"
# The key of a record that marks its entry as being rewritten (see ``write_csv_bytes``).
REWRITING = "rewriting"
# What ``flock`` raises on a filesystem without working locks (an NFS mount without ``lockd``, some FUSE filesystems).
NO_LOCKS = frozenset({errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOTSUP, errno.ENOSYS})


class CacheWarning(UserWarning):
    """An incomplete or corrupt run cache entry was found; the run is redone."""


def run_key(spec: Mapping[str, Any]) -> str:
    """
    A run's file name stem: its readable fields (``kind``, ``arm``, ... where present) and the first
    ten hex digits of the SHA-1 of its JSON (sorted keys), e.g. ``adapt_random_5_-90.0_0_1a2b3c4d5e``.
    The readable fields must be short names (letters, digits, ``_.+=-``; no path separator, no ``..``).
    """
    try:
        text = json.dumps(spec, sort_keys=True)
    except TypeError as error:
        raise ValueError(f"a run spec must be JSON-serialisable (str, numbers, lists, dicts), got {spec!r}: {error}") from None
    values = []
    for field in _NAME_FIELDS:
        if field in spec:
            value = str(spec[field])
            if len(value) > MAX_NAME_FIELD_LENGTH or not _NAME_VALUE.fullmatch(value) or ".." in value:
                raise ValueError(
                    f"spec field {field!r} becomes part of a file name, so it must be 1 to {MAX_NAME_FIELD_LENGTH} "
                    f"letters, digits or '_.+=-' (no path separator, no '..', not starting with '.'), got {spec[field]!r}"
                )
            values.append(value)
    return "_".join([*values, hashlib.sha1(text.encode()).hexdigest()[:10]])


def check_file_name(name: Any, field: str) -> str:
    """
    ``name`` if it is a plain file name (one path component, not hidden, no ``..``), else a
    ``ValueError`` naming ``field``: what a spec may name inside a run cache folder.
    """
    if (
        not isinstance(name, str)
        or not 0 < len(name) <= MAX_FILE_NAME_LENGTH
        or not _NAME_VALUE.fullmatch(name)
        or ".." in name
    ):
        raise ValueError(
            f"{field} must be a file name inside the run cache folder (1 to {MAX_FILE_NAME_LENGTH} letters, digits or "
            f"'_.+=-', no path separator, no '..', not starting with '.'), got {name!r}"
        )
    return name


def read_csv(path: str | os.PathLike[str] | IO[str] | IO[bytes]) -> pd.DataFrame:
    """Read a CSV with exact floats, so that a frame read and written again gives the same bytes."""
    return pd.read_csv(path, float_precision="round_trip")


def record_path(path: str | os.PathLike[str]) -> Path:
    """The completeness record of the cache file ``path``: ``<name>.done``."""
    path = Path(path)
    return path.with_name(path.name + RECORD_SUFFIX)


def _write_record(path: Path, summary: Mapping[str, Any]) -> None:
    write_bytes_atomic(path, (json.dumps(dict(format=RECORD_FORMAT, **summary), sort_keys=True) + "\n").encode())


def write_csv_bytes(data: bytes, path: str | os.PathLike[str]) -> Path:
    """
    Store CSV text as ``path`` atomically and durably, then its completeness record (row count, size,
    SHA-256). Where the entry exists (a redo), its record is first replaced by one that marks it as
    being rewritten: a reader never checks new bytes against the old record, and a writer stopped
    before the new record is in place leaves an entry that is not done (never a CSV without a record,
    which the checks of entries written before records existed might take for a whole one).
    """
    path = Path(path)
    record = record_path(path)
    if path.exists() or record.exists():
        _write_record(record, {REWRITING: True})
    write_bytes_atomic(path, data)
    rows = max(data.count(b"\n") - 1, 0)  # the header line aside; pandas quotes no line ends in our tables
    _write_record(record, dict(rows=rows, bytes=len(data), sha256=hashlib.sha256(data).hexdigest()))
    return path


def write_csv_atomic(frame: pd.DataFrame, path: str | os.PathLike[str]) -> Path:
    """Write ``frame`` (without its index) to ``path`` with ``write_csv_bytes``: whole or not at all."""
    return write_csv_bytes(frame.to_csv(index=False).encode(), path)


def csv_problem(data: bytes, path: str | os.PathLike[str], expected_episodes: Sequence[int] | None = None) -> str | None:
    """
    Why the bytes ``data`` of cache CSV ``path`` are not a complete entry, or None where they are:
    checked against the file's record where it has one, else by their structure and, where given,
    the ``episode`` column an adaptation run's spec implies.
    """
    record = record_path(path)
    if record.exists():
        return _record_problem(data, record)
    if not data:
        return "it is empty"
    if not data.endswith(b"\n"):
        return "its last line is cut short (the file does not end with a line end)"
    try:
        rows = list(csv.reader(io.StringIO(data.decode())))
    except (UnicodeDecodeError, csv.Error) as error:
        return f"it is not a CSV table ({type(error).__name__}: {error})"
    header = rows[0]
    if len(rows) < 2:
        return "it has a header but no rows"
    for line, row in enumerate(rows[1:], start=2):
        if len(row) != len(header):
            return f"line {line} has {len(row)} fields where the header has {len(header)}"
    if expected_episodes is not None and "episode" in header:
        column = header.index("episode")
        try:
            episodes = [int(float(row[column])) for row in rows[1:]]
        except ValueError:
            return "its episode column is not numeric"
        if episodes != list(expected_episodes):
            return f"its rows are the evaluations after episodes {episodes}, where its spec implies {list(expected_episodes)}"
    return None


def _record_problem(data: bytes, record: Path) -> str | None:
    """Why the bytes ``data`` of a cache CSV are not those its completeness record ``record`` describes, or None."""
    try:
        summary = json.loads(record.read_bytes())
        if summary.get("format") != RECORD_FORMAT:
            return f"its record {record.name} is of format {summary.get('format')!r}, not {RECORD_FORMAT!r}"
        if summary.get(REWRITING):
            return f"its record {record.name} marks it as being rewritten, by a writer that has not finished (or was stopped)"
        size, digest = int(summary["bytes"]), str(summary["sha256"])
    except (ValueError, KeyError, TypeError, AttributeError) as error:
        return f"its record {record.name} is unreadable ({type(error).__name__}: {error})"
    if len(data) != size:
        return f"it holds {len(data)} bytes where its record says {size} (cut short or overwritten)"
    if hashlib.sha256(data).hexdigest() != digest:
        return "its SHA-256 is not its record's (the file was changed or damaged)"
    return None


def expected_episodes(spec: Mapping[str, Any]) -> list[int] | None:
    """
    The ``episode`` column of an adaptation run's curve (``kind="adapt"``, ``episodes`` and
    ``eval_every`` or ``eval_at``), as ``sb3_maml.evaluation.AdaptationCurveCallback`` evaluates it;
    None for other specs.
    """
    if spec.get("kind") != "adapt" or not isinstance(spec.get("episodes"), int):
        return None
    try:
        schedule = EvaluationSchedule(spec.get("eval_every"), spec.get("eval_at") or None)
    except ValueError:
        return None
    episodes = [0] if schedule.at_start() else []
    episodes += [k for k in range(1, spec["episodes"] + 1) if schedule.due(k)]
    if not episodes or episodes[-1] != spec["episodes"]:
        episodes.append(spec["episodes"])
    return episodes


def weights_problem(path: str | os.PathLike[str]) -> tuple[dict[str, th.Tensor] | None, str | None]:
    """
    Load the weights file ``path`` (a state dict saved with ``torch.save``) with ``weights_only=True``:
    ``(state, None)``, or ``(None, why)`` where it cannot be read as one.
    """
    try:
        state = th.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        return None, "it does not exist"
    except Exception as error:
        return None, f"it is not a readable torch file ({type(error).__name__}: {error})"
    if not isinstance(state, dict) or not all(isinstance(value, th.Tensor) for value in state.values()):
        return None, f"it holds a {type(state).__name__}, not a state dict of tensors"
    return state, None


class RunCache:
    """
    The folder of a study's finished runs.

    :param folder: where the runs' CSVs (and, while needed, weights) live; created if missing
    """

    def __init__(self, folder: str | os.PathLike[str]) -> None:
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)

    def file(self, name: Any, field: str = "init") -> Path:
        """The file ``name`` of this folder; a ``ValueError`` naming ``field`` where it would lie elsewhere."""
        path = self.folder / check_file_name(name, field)
        if path.resolve().parent != self.folder.resolve():  # a symbolic link out of the folder
            raise ValueError(f"{field}={name!r} resolves to {path.resolve()}, outside the run cache {self.folder}")
        return path

    def path(self, spec: Mapping[str, Any], suffix: str = ".csv") -> Path:
        """The file of run ``spec`` with ``suffix`` (``.csv`` results, ``.pt`` weights, ``_log.csv`` logs)."""
        return self.file(f"{run_key(spec)}{suffix}", "the file of a run")

    def problem(self, spec: Mapping[str, Any], suffix: str = ".csv") -> str | None:
        """Why run ``spec``'s existing CSV with ``suffix`` is not a complete entry (``csv_problem``), or None."""
        path = self.path(spec, suffix)
        return csv_problem(path.read_bytes(), path, expected_episodes(spec) if suffix == ".csv" else None)

    def done(self, spec: Mapping[str, Any]) -> bool:
        """
        Whether run ``spec`` has finished: its CSV is a complete entry. One that exists but is not warns
        (``CacheWarning``, naming the file and why) and counts as not done, so that the run is redone.
        """
        path = self.path(spec)
        if not path.exists():
            return False
        problem = self.problem(spec)
        if problem is not None:
            warnings.warn(f"run cache entry {path} is incomplete or corrupt: {problem}; the run is redone", CacheWarning)
            return False
        return True

    def write(self, spec: Mapping[str, Any], frame: pd.DataFrame, suffix: str = ".csv") -> Path:
        """Store a run's result frame atomically, with its completeness record, and return its path."""
        return write_csv_atomic(frame, self.path(spec, suffix))

    def load(self, specs: Iterable[Mapping[str, Any]], suffix: str = ".csv", columns: Sequence[str] = ()) -> pd.DataFrame:
        """
        The finished runs' frames of ``specs`` in one frame (runs not finished are left out), each with
        the spec values of ``columns`` added where the frame lacks them. An incomplete or corrupt entry
        raises a ``ValueError`` that names it.
        """
        frames = []
        for spec in specs:
            path = self.path(spec, suffix)
            if not path.exists():
                continue
            data = path.read_bytes()
            problem = csv_problem(data, path, expected_episodes(spec) if suffix == ".csv" else None)
            if problem is not None:
                raise ValueError(
                    f"run cache entry {path} is incomplete or corrupt: {problem}; rerun the study's command to redo the "
                    f"run, or delete the file"
                )
            frame = read_csv(io.BytesIO(data))
            for name in columns:
                if name in spec and name not in frame.columns:
                    frame[name] = spec[name]
            frames.append(frame)
        return pd.concat(frames, ignore_index=True) if frames else pd.DataFrame()

    def save_weights(self, spec: Mapping[str, Any], state: Mapping[str, th.Tensor]) -> Path:
        """Store run ``spec``'s weights (a state dict) as ``<key>.pt``, atomically and durably."""
        return write_atomic(self.path(spec, ".pt"), lambda file: th.save(dict(state), file))

    def has_weights(self, name: Any) -> bool:
        """
        Whether the weights file ``name`` (a spec's ``init``) exists and loads; one that exists but does not
        warns (``CacheWarning``) and counts as missing, so that the run that writes it is redone.
        """
        path = self.file(name)
        if not path.exists():
            return False
        _, problem = weights_problem(path)
        if problem is not None:
            warnings.warn(f"weights {path} are incomplete or corrupt: {problem}; the run is redone", CacheWarning)
            return False
        return True

    def load_weights(self, name: Any) -> dict[str, th.Tensor]:
        """The weights file ``name`` (a spec's ``init``), loaded with ``weights_only=True``; a ``ValueError`` naming it."""
        path = self.file(name)
        state, problem = weights_problem(path)
        if state is None:
            raise ValueError(f"init={name!r}: the weights {path} cannot be used: {problem}")
        return state

    @contextlib.contextmanager
    def claim(self, specs: Iterable[Mapping[str, Any]]) -> Iterator[None]:
        """
        Hold the runs ``specs`` for this process: an exclusive ``flock`` on each ``<key>.lock``, taken in
        key order (so that claimants of overlapping sets cannot deadlock). Where another process holds
        one, this warns once (``CacheWarning``, naming the holder) and waits until it is released: at the
        holder's end, or its death. The lock files are removed on release. Without ``fcntl`` (Windows)
        nothing is claimed, and where the folder's filesystem has no working locks (``flock`` fails with
        ``ENOLCK``, ``EOPNOTSUPP`` or ``ENOSYS``) this warns (``CacheWarning``) and claims nothing more:
        two processes may then run one run twice, each writing it atomically.
        """
        held: list[tuple[Path, int]] = []
        try:
            for key in sorted({run_key(spec) for spec in specs}) if fcntl is not None else ():
                lock = self._lock(self.file(f"{key}{LOCK_SUFFIX}", "the lock of a run"))
                if lock is None:
                    break
                held.append(lock)
            yield
        finally:
            for path, descriptor in reversed(held):
                path.unlink(missing_ok=True)  # while still held, so that no one locks a file about to go
                os.close(descriptor)

    def _lock(self, path: Path) -> tuple[Path, int] | None:
        """The lock ``path``, held by this process; None (with a warning) where the filesystem has no locks."""
        warned = False
        while True:
            descriptor = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                try:
                    fcntl.flock(descriptor, fcntl.LOCK_EX | fcntl.LOCK_NB)
                except BlockingIOError:
                    if not warned:
                        holder = path.read_text(errors="replace").strip() or "another process"
                        warnings.warn(f"run {path.stem} is claimed by {holder}; waiting until it is released", CacheWarning)
                        warned = True
                    fcntl.flock(descriptor, fcntl.LOCK_EX)
                # The holder may have released (and removed) the file while this process waited on it.
                if os.path.samestat(os.fstat(descriptor), os.stat(path)):
                    os.ftruncate(descriptor, 0)
                    os.write(descriptor, f"{socket.gethostname()} pid {os.getpid()} since {time.ctime()}\n".encode())
                    return path, descriptor
            except FileNotFoundError:
                pass
            except OSError as error:
                os.close(descriptor)
                if error.errno not in NO_LOCKS:
                    raise
                path.unlink(missing_ok=True)
                warnings.warn(
                    f"the run cache {self.folder} is on a filesystem without working file locks (flock: {error}), so its "
                    f"runs are not claimed: two drivers on this folder may train one run twice (each writes it atomically)",
                    CacheWarning,
                )
                return None
            except BaseException:
                os.close(descriptor)
                raise
            os.close(descriptor)
