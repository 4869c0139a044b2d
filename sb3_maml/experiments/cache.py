"""
The run cache of a study: one CSV per finished run, named by a hash of the run's spec.

A *spec* is a JSON-able dict that says everything a run depends on (its settings, seed, task and
the spec of the run its weights start from). ``run_key`` names a run by it, so that a changed
setting is a new run and an unchanged one is found again. A run counts as done when its CSV
exists; its weights (``<key>.pt``) are kept only while a run that starts from them is still to do.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import IO, Any

import pandas as pd

Spec = dict[str, Any]

# The spec fields that name a run in its key, before the hash, so that a cache folder is readable.
_NAME_FIELDS = ("kind", "arm", "devices", "noise_dbm", "seed")


def run_key(spec: Mapping[str, Any]) -> str:
    """
    A run's file name stem: its readable fields (``kind``, ``arm``, ... where present) and the first
    ten hex digits of the SHA-1 of its JSON (sorted keys), e.g. ``adapt_random_5_-90.0_0_1a2b3c4d5e``.
    """
    try:
        text = json.dumps(spec, sort_keys=True)
    except TypeError as error:
        raise ValueError(f"a run spec must be JSON-serialisable (str, numbers, lists, dicts), got {spec!r}: {error}") from None
    name = "_".join(str(spec[field]) for field in _NAME_FIELDS if field in spec)
    return f"{name}_{hashlib.sha1(text.encode()).hexdigest()[:10]}"


def read_csv(path: str | os.PathLike[str] | IO[str]) -> pd.DataFrame:
    """Read a CSV with exact floats, so that a frame read and written again gives the same bytes."""
    return pd.read_csv(path, float_precision="round_trip")


def write_csv_atomic(frame: pd.DataFrame, path: Path) -> None:
    """Write ``frame`` to ``path`` through a temporary file, so that an interrupted write leaves no half CSV."""
    tmp = path.with_suffix(".tmp")
    frame.to_csv(tmp, index=False)
    os.replace(tmp, path)


class RunCache:
    """
    The folder of a study's finished runs.

    :param folder: where the runs' CSVs (and, while needed, weights) live; created if missing
    """

    def __init__(self, folder: str | os.PathLike[str]) -> None:
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)

    def path(self, spec: Mapping[str, Any], suffix: str = ".csv") -> Path:
        """The file of run ``spec`` with ``suffix`` (``.csv`` results, ``.pt`` weights, ``_log.csv`` logs)."""
        return self.folder / f"{run_key(spec)}{suffix}"

    def done(self, spec: Mapping[str, Any]) -> bool:
        """Whether run ``spec`` has finished (its CSV exists)."""
        return self.path(spec).exists()

    def write(self, spec: Mapping[str, Any], frame: pd.DataFrame, suffix: str = ".csv") -> Path:
        """Store a run's result frame atomically and return its path."""
        path = self.path(spec, suffix)
        write_csv_atomic(frame, path)
        return path

    def load(self, specs: Iterable[Mapping[str, Any]], suffix: str = ".csv", columns: Sequence[str] = ()) -> pd.DataFrame:
        """
        The finished runs' frames of ``specs`` in one frame (runs not finished are left out), each with
        the spec values of ``columns`` added where the frame lacks them.
        """
        frames = []
        for spec in specs:
            path = self.path(spec, suffix)
            if path.exists():
                frame = read_csv(path)
                for name in columns:
                    if name in spec and name not in frame.columns:
                        frame[name] = spec[name]
                frames.append(frame)
        return pd.concat(frames, ignore_index=True) if frames else pd.DataFrame()
