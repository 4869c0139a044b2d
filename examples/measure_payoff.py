"""
When does meta-learning pay off? MetaDQN against a multi-task DQN as the start of adaptation.

    python examples/measure_payoff.py --preset smoke --out runs/payoff-smoke
    python examples/measure_payoff.py --preset docs --families uav nav --search-dir docs/payoff/search --out docs/payoff

Arms, families and presets are in ``meta_payoff/``; the ``searched`` arm of a family (the Optuna
search's MetaDQN) is the ``<family>_best.json`` that ``search_meta.py`` wrote into ``--search-dir`` (a family without one is
measured without it), and its ``<family>_variants.json`` adds the search's other variants (the best
trial of each inner loop and meta-algorithm, and the best without a warm start) in the set-ups the
search ran. Writes ``OUT/payoff.csv`` (every evaluation), ``OUT/payoff.md`` (return after
each k per arm, and paired differences against the multi-task DQN and random init, with intervals
that resample seeds) and ``OUT/payoff.png``; runs are cached under ``OUT/runs/``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from meta_payoff.families import FAMILIES
from meta_payoff.report import build
from meta_payoff.study import ARMS, PRESETS, PayoffStudy, fits_searched_label, plan
from sb3_maml.experiments import add_backend_arguments, backend_from_arguments, run_study
from sb3_maml.experiments.arguments import positive_int, writable_folder


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", choices=sorted(PRESETS), default="smoke")
    parser.add_argument("--out", type=writable_folder, required=True, help="folder for the CSV, tables, figure and run cache")
    parser.add_argument("--families", choices=sorted(FAMILIES), nargs="+", default=sorted(FAMILIES))
    parser.add_argument("--search-dir", type=Path, help="where search_meta.py wrote <family>_best.json")
    parser.add_argument("--seeds", type=positive_int, help="override the preset's number of seeds")
    parser.add_argument("--noise-dbm", type=float, nargs="+", help="override the preset's UAV noise levels")
    add_backend_arguments(parser)
    args = parser.parse_args()
    backend = backend_from_arguments(args, parser)  # a bad --address is refused before any work
    if args.search_dir is not None and not args.search_dir.is_dir():
        parser.error(f"argument --search-dir: must be a folder that search_meta.py wrote, got {str(args.search_dir)!r}")
    preset = dict(PRESETS[args.preset])
    if args.seeds is not None:
        preset["seeds"] = args.seeds
    if args.noise_dbm is not None:
        preset["uav"] = dict(preset["uav"], noise_dbm=args.noise_dbm)
    searched, variants = {}, {}
    for family in args.families:
        path = None if args.search_dir is None else args.search_dir / f"{family}_best.json"
        if path is not None and path.exists():
            searched[family] = json.loads(path.read_text())
            if not fits_searched_label(searched[family]["config"]):
                print(f"{family}: the searched arm's label {ARMS['searched']!r} describes the committed winners, not this "
                      f"search's choice: {searched[family]['config']}")  # fmt: skip
            tried = path.with_name(f"{family}_variants.json")
            if tried.exists():
                variants[family] = json.loads(tried.read_text())
        else:
            print(f"{family}: no searched configuration ({path}); measuring without the searched arm")
    start = time.perf_counter()
    print(f"preset {args.preset}: {preset}")
    train, adapt = plan(preset, args.families, searched, variants)
    run_dir = args.out / "runs"
    run_study(PayoffStudy(), train, adapt, run_dir, backend, workers=args.workers)
    written = build(preset, adapt, run_dir, args.out)
    print(f"done in {(time.perf_counter() - start) / 60:.1f} min; wrote:")
    for path in written:
        print(f"  {path}")


if __name__ == "__main__":
    main()
