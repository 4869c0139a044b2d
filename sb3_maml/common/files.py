"""
Durable, atomic file writes: a file is either absent, or whole with the bytes its writer gave.

``write_atomic(path, write)`` lets ``write`` fill a temporary file whose name is unique to the writer
(host, process, a random token) in the folder of ``path``, flushes and fsyncs it, renames it over
``path`` and fsyncs the folder, so that the new directory entry survives a crash too. Two writers of
one path never share a temporary file: the last rename wins, and a reader sees one writer's whole
file or the old one, never a mix. A writer killed midway leaves only its temporary file, named
``.<name>.<host>.<pid>.<token>.tmp``, which no reader takes for the file.
"""

from __future__ import annotations

import os
import secrets
import socket
from collections.abc import Callable
from pathlib import Path
from typing import IO

TEMPORARY_SUFFIX = ".tmp"


def temporary_path(path: str | os.PathLike[str]) -> Path:
    """A temporary file name for ``path`` that no other writer (process, thread or host) uses."""
    path = Path(path)
    host = socket.gethostname().split(".")[0] or "host"
    return path.with_name(f".{path.name}.{host}.{os.getpid()}.{secrets.token_hex(4)}{TEMPORARY_SUFFIX}")


def is_temporary(path: str | os.PathLike[str]) -> bool:
    """Whether ``path`` is the name of a temporary file of ``write_atomic`` (a writer's leftover if it lingers)."""
    name = Path(path).name
    return name.startswith(".") and name.endswith(TEMPORARY_SUFFIX)


def fsync_directory(folder: str | os.PathLike[str]) -> None:
    """Make the entries of ``folder`` (a rename into it) durable; a no-op where folders cannot be opened (Windows)."""
    try:
        descriptor = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(descriptor)
    except OSError:
        pass  # some filesystems do not fsync folders; the rename itself is still atomic
    finally:
        os.close(descriptor)


def write_atomic(path: str | os.PathLike[str], write: Callable[[IO[bytes]], None]) -> Path:
    """
    Write ``path`` atomically and durably (see the module docstring).

    :param path: the file to write (its folder must exist)
    :param write: called with the temporary file, opened for binary writing, to fill it
    :return: ``path``
    """
    path = Path(path)
    tmp = temporary_path(path)
    try:
        with open(tmp, "xb") as file:
            write(file)
            file.flush()
            os.fsync(file.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    fsync_directory(path.parent)
    return path


def write_bytes_atomic(path: str | os.PathLike[str], data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically and durably (``write_atomic``)."""

    def write(file: IO[bytes]) -> None:
        file.write(data)

    return write_atomic(path, write)
