"""
Waiting in tests on what has happened (a file written, a line printed, a process gone), never on the
clock: a condition is polled until it holds, and the time limit only bounds how long a test that
fails takes to say so.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

T = TypeVar("T")

# How long a condition may take before the test fails: far beyond what any of them needs on a loaded machine.
LIMIT = 300.0


def wait_until(condition: Callable[[], T], what: str, limit: float = LIMIT) -> T:
    """Poll ``condition`` until it returns a true value, and return it; after ``limit`` s, fail naming ``what``."""
    deadline = time.monotonic() + limit
    while True:
        value = condition()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"{what}: still not so after {limit:.0f} s")
        time.sleep(0.01)


def process_start(pid: int) -> str | None:
    """The start time of process ``pid`` (``/proc/PID/stat``), None where it has ended (gone, or a zombie)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    return None if fields[0] in ("Z", "X") else fields[19]


def process_ended(pid: int, start: str | None) -> bool:
    """Whether process ``pid``, started at ``start`` (``process_start``), has ended; a later process of that pid is not it."""
    return start is None or process_start(pid) != start
