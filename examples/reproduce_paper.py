"""
Reproduce the experiments of Sarathchandra et al. (section IV) side by side with plain DQN.

    python examples/reproduce_paper.py --preset quick --out runs/quick
    python examples/reproduce_paper.py --preset docs --out docs/results
    python examples/reproduce_paper.py --preset paper --out runs/paper --figure convergence

The arms, presets and envs are in ``uav_study/study.py``, the figures and tables in
``uav_study/report.py``; the job graph, run cache and batched learners are ``sb3_maml.experiments``.

For each figure the script writes ``OUT/<figure>.csv`` (long form, a ``method`` column naming the
arm) and ``OUT/<figure>.png``; ``OUT/tables.md`` holds the per-claim tables. Finished runs are
cached under ``OUT/runs/`` and skipped on a rerun, so an interrupted run resumes where it stopped.

Figures: ``meta_loss`` (meta-loss vs meta-epoch), ``meta_train_reward`` (test return vs
meta-epoch for each device count and shot count), ``convergence`` (adaptation on the λ = 300 test
task), ``num_tasks`` (return after the short adaptation budget vs the number of training tasks),
``aoi_power`` (AoI and power across the 11 test λ).
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from sb3_maml.experiments import make_backend
from uav_study.study import ARMS, FIGURES, LEARNERS, PRESETS, run


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", choices=sorted(PRESETS), default="quick")
    parser.add_argument("--out", type=Path, required=True, help="folder for the CSVs, figures and the run cache")
    parser.add_argument("--figure", choices=FIGURES, nargs="+", default=list(FIGURES), help="figures to make (default: all)")
    parser.add_argument("--devices", type=int, nargs="+", help="override the preset's device counts")
    parser.add_argument("--noise-dbm", type=float, nargs="+", help="override the preset's noise levels (-100 paper, -90 code)")
    parser.add_argument("--seeds", type=int, help="override the preset's number of seeds")
    meta_arms = [arm for arm in ARMS if arm not in ("multitask", "random")]
    parser.add_argument("--arms", choices=meta_arms, nargs="+", help="override the preset's MetaDQN arms (the first one is "
                        "the arm of the meta-training-reward and task-count figures)")  # fmt: skip
    parser.add_argument("--learners", choices=LEARNERS, default="batched", help="batched: the DQN runs of a stage in "
                        "lockstep (default); sb3: lone SB3 DQN runs one after another")  # fmt: skip
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="parallel worker processes")
    args = parser.parse_args()

    preset = dict(PRESETS[args.preset], learners=args.learners)
    for name in ("devices", "noise_dbm", "seeds"):
        if getattr(args, name) is not None:
            preset[name] = getattr(args, name)
    if args.arms is not None:
        preset["meta_arms"] = args.arms
    run(preset, tuple(args.figure), args.out, make_backend("process", args.workers), args.workers, args.preset)


if __name__ == "__main__":
    main()
