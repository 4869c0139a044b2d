"""
Argument types for the study scripts' command lines, so that a bad argument is refused by
``argparse`` before any work, with a message that names the argument, its value and what is allowed.

    parser.add_argument("--seeds", type=positive_int)
    parser.add_argument("--out", type=writable_folder, required=True)
"""

from __future__ import annotations

import argparse
import os
import tempfile
from pathlib import Path


def _integer_at_least(text: str, minimum: int) -> int:
    """``text`` as an integer >= ``minimum`` (``argparse`` names the argument in its error)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer >= {minimum}, got {text!r}") from None
    if value < minimum:
        raise argparse.ArgumentTypeError(f"must be an integer >= {minimum}, got {text!r}")
    return value


def positive_int(text: str) -> int:
    """An integer >= 1 (``argparse`` names the argument in its error)."""
    return _integer_at_least(text, 1)


def non_negative_int(text: str) -> int:
    """An integer >= 0."""
    return _integer_at_least(text, 0)


def _nearest_existing(path: Path) -> Path:
    for candidate in (path, *path.parents):
        if candidate.exists():
            return candidate
    return Path.cwd()


def writable_folder(text: str) -> Path:
    """A folder that exists and can be written to, or one that can be created (its nearest existing parent is writable)."""
    path = Path(text)
    existing = _nearest_existing(path.absolute())
    if not existing.is_dir():
        raise argparse.ArgumentTypeError(f"must be a folder, but {str(existing)!r} is a file, got {text!r}")
    try:  # a file made and removed at once: access bits alone say nothing for root, or on /proc and read-only mounts
        with tempfile.TemporaryFile(dir=existing):
            pass
    except OSError as error:
        where = "is not writable" if existing == path.absolute() else f"cannot be created in {str(existing)!r}"
        raise argparse.ArgumentTypeError(f"must be a folder this user can write to, but {text!r} {where} ({error})") from None
    return path


def writable_file(text: str) -> Path:
    """A file that can be written: not a folder, and in a folder that exists or can be created."""
    path = Path(text)
    if path.is_dir():
        raise argparse.ArgumentTypeError(f"must be a file name, but {text!r} is a folder")
    if path.exists() and not os.access(path, os.W_OK):
        raise argparse.ArgumentTypeError(f"must be a file this user can write, but {text!r} is not writable")
    try:
        writable_folder(str(path.absolute().parent))
    except argparse.ArgumentTypeError as error:
        raise argparse.ArgumentTypeError(
            f"must be a file in a folder this user can write to, got {text!r} ({error})"
        ) from None
    return path
