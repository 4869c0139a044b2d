"""
The grid search of MetaDQN's meta-training settings on held-out training tasks.

    python examples/search_hyperparams.py --preset docs --out docs/search

The grid, the held-out tasks and the ranking are in ``uav_study/search.py``. Writes
``OUT/search.csv`` (one row per configuration, seed, validation task and evaluation),
``OUT/search.md`` (the ranking, with 95% t intervals over seeds) and
``OUT/best.json`` (the winner, which ``reproduce_paper.py``'s grid-search arm, ``searched``, must match; the tests
check it). Runs are cached under ``OUT/runs/`` like ``reproduce_paper.py``'s.
"""

from __future__ import annotations

import argparse
import os

from sb3_maml.experiments import make_backend
from sb3_maml.experiments.arguments import positive_int, writable_folder
from uav_study.search import PRESETS, run
from uav_study.study import LEARNERS


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", choices=sorted(PRESETS), default="docs")
    parser.add_argument("--out", type=writable_folder, required=True, help="folder for the CSV, the ranking and the run cache")
    parser.add_argument("--seeds", type=positive_int, help="override the preset's number of seeds")
    parser.add_argument("--learners", choices=LEARNERS, default="batched", help="batched: the DQN runs of a stage in "
                        "lockstep (default); sb3: lone SB3 DQN runs one after another")  # fmt: skip
    parser.add_argument("--workers", type=positive_int, default=os.cpu_count() or 1, help="parallel worker processes")
    args = parser.parse_args()
    preset = dict(PRESETS[args.preset], learners=args.learners)
    if args.seeds is not None:
        preset["seeds"] = args.seeds
    run(preset, args.out, make_backend("process", args.workers), args.workers, args.preset)


if __name__ == "__main__":
    main()
