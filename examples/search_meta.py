"""
Search MetaDQN's meta-training settings with Optuna, on held-out training tasks only.

    python examples/search_meta.py --preset smoke --families nav --out runs/search-smoke
    python examples/search_meta.py --preset docs --families uav nav --out docs/payoff/search --workers 2

The search space, objective and pruning are in ``meta_payoff/search.py``. For each family the trials
live in ``OUT/<family>_study.log`` (an Optuna journal file: rerunning the command resumes the study,
and several processes, or machines sharing the folder, can work on it at once); ``--workers`` starts
that many worker processes here. Writes ``OUT/<family>_trials.csv`` (every trial),
``OUT/<family>_search.md`` (the ranking, and every trial against a multi-task DQN and random init
on the same validation tasks, which the command runs after the trials), ``OUT/<family>_best.json``
(the winner) and ``OUT/<family>_variants.json`` (the best trial of each inner loop and
meta-algorithm, and the best without a warm start), which ``measure_payoff.py --search-dir OUT``
measures on the test tasks.
"""

from __future__ import annotations

import argparse
import os
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context

from meta_payoff.families import FAMILIES
from meta_payoff.search import PRESETS, reference_specs, report, work
from meta_payoff.study import PayoffStudy
from sb3_maml.experiments import ProcessBackend, SerialBackend, run_study
from sb3_maml.experiments.arguments import positive_int, writable_folder


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", choices=sorted(PRESETS), default="smoke")
    parser.add_argument(
        "--out", type=writable_folder, required=True, help="folder for the study journals, rankings and run cache"
    )
    parser.add_argument("--families", choices=sorted(FAMILIES), nargs="+", default=sorted(FAMILIES))
    parser.add_argument("--trials", type=positive_int, help="override the preset's number of finished trials per family")
    parser.add_argument("--workers", type=positive_int, default=os.cpu_count() or 1, help="worker processes per family")
    args = parser.parse_args()
    preset = dict(PRESETS[args.preset])
    if args.trials is not None:
        preset["trials"] = args.trials
    args.out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    for family in args.families:
        if args.workers <= 1:
            work(family, preset, str(args.out), 0)
        else:
            with ProcessPoolExecutor(max_workers=args.workers, mp_context=get_context("spawn")) as pool:
                for future in [pool.submit(work, family, preset, str(args.out), worker) for worker in range(args.workers)]:
                    future.result()
        train, adapt = reference_specs(preset, family)
        backend = SerialBackend() if args.workers <= 1 else ProcessBackend(args.workers)
        run_study(PayoffStudy(), train, adapt, args.out / "runs", backend, workers=args.workers)
        best = report(family, preset, args.out)
        print(f"{family}: best trial {best['trial']} ({best['value']:.1f} after {preset['k_score']} episodes): {best}")
    print(f"done in {(time.perf_counter() - start) / 60:.1f} min")


if __name__ == "__main__":
    main()
