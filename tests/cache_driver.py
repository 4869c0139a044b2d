"""
A tiny study driver for the robustness tests: ``python -m tests.cache_driver OUT [--workers N]``.

A meta-training run of two meta-epochs with a resume checkpoint after each, a multi-task DQN, and
four adaptation runs that start from them or from scratch, all lone SB3 runs on the UAV env (about
15 seconds of work on one core). Every run that starts training appends its key to
``OUT/started.txt``, so that a test can tell a run trained twice.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))

from sb3_maml.experiments import ProcessBackend, run_key, run_study
from uav_study.study import UavStudy

TINY = dict(devices=5, noise_dbm=-90.0, n_tasks=2, shots=1, query_episodes=1, eval_episodes=1)


class RecordingStudy(UavStudy):
    """The UAV study, noting the key of every run whose training starts in ``journal`` (one line each)."""

    def __init__(self, journal: str) -> None:
        super().__init__()
        self.journal = journal
        self.resume_every = 1

    def _note(self, spec: dict[str, Any]) -> None:
        descriptor = os.open(self.journal, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        try:
            os.write(descriptor, f"{run_key(spec)}\n".encode())
        finally:
            os.close(descriptor)

    def training_env(self, spec: dict[str, Any]) -> Any:
        self._note(spec)
        return super().training_env(spec)

    def adaptation_envs(self, spec: dict[str, Any]) -> Any:
        self._note(spec)
        return super().adaptation_envs(spec)


def specs() -> tuple[list[dict], list[dict]]:
    """The study's training and adaptation specs."""
    train = [
        dict(TINY, kind="train", arm="fomaml", seed=0, meta_epochs=2),
        dict(TINY, kind="train", arm="multitask", seed=0, meta_epochs=1, probe=False),
    ]
    fomaml, multitask = (f"{run_key(spec)}.pt" for spec in train)
    runs = (("fomaml", fomaml, 0), ("fomaml", fomaml, 10), ("multitask", multitask, 0), ("random", None, 0))
    adapt = [
        dict(TINY, kind="adapt", arm=arm, seed=0, task=task, init=init, episodes=2, eval_every=1) for arm, init, task in runs
    ]
    return train, adapt


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("out", type=Path)
    parser.add_argument("--workers", type=int, default=1)
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    train, adapt = specs()
    study = RecordingStudy(str(args.out / "started.txt"))
    run_study(study, train, adapt, args.out / "runs", ProcessBackend(args.workers), workers=args.workers)
    print("study finished", flush=True)


if __name__ == "__main__":
    main()
