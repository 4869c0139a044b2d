"""
Where does meta-learning pay off? A map over task diversity and shots, on point navigation.

    python examples/map_payoff.py --preset smoke --out runs/map-smoke
    python examples/map_payoff.py --preset docs --out docs/payoff/map --workers 2

At each goal range (the diversity of the task family) every arm trains on the training goals of that
range with the same environment steps and is adapted by the same plain SB3 ``DQN`` on its test goals
for k = 0 to 30 episodes; arms, settings search and presets are in ``meta_payoff/map.py``. The
command runs in three steps, each resumable from the run cache under ``OUT/runs/``: (1) every arm's
settings search on held-out training goals at the middle range, (2) the re-search at the extreme
ranges and the measurement at every range with the middle's settings, (3) the measurement of the
settings the re-search changed. Writes ``OUT/map.csv`` (every evaluation), ``OUT/cells.csv`` (the
heatmaps' cells), ``OUT/search.csv`` (every trial and its validation score), ``OUT/tables.md`` and
the figures ``OUT/map.png`` (the best MetaDQN arm minus the better start, and the task-aware headroom),
``OUT/map_parts.png`` (the same against each start alone) and ``OUT/map_curves.png`` (the curves per range).
"""

from __future__ import annotations

import argparse
import time

from meta_payoff.map import (
    PRESETS,
    MapStudy,
    all_specs,
    check_preset,
    choose,
    extremes,
    measurement_plan,
    search_plan,
    search_table,
)
from meta_payoff.map_report import build
from sb3_maml.experiments import RunCache, add_backend_arguments, backend_from_arguments, run_study
from sb3_maml.experiments.arguments import positive_int, writable_folder


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", choices=sorted(PRESETS), default="smoke")
    parser.add_argument(
        "--out", type=writable_folder, required=True, help="folder for the CSVs, tables, figures and run cache"
    )
    parser.add_argument("--seeds", type=positive_int, help="override the preset's number of seeds of the measurement")
    add_backend_arguments(parser)
    args = parser.parse_args()
    backend = backend_from_arguments(args, parser)  # a bad --address is refused before any work
    preset = dict(PRESETS[args.preset])
    if args.seeds is not None:
        preset["seeds"] = args.seeds
    check_preset(preset)
    study, run_dir = MapStudy(), args.out / "runs"
    cache = RunCache(run_dir)
    start = time.perf_counter()
    print(f"preset {args.preset}: {preset}")

    def step(name: str, train: list[dict], adapt: list[dict]) -> None:
        began = time.perf_counter()
        print(f"{name}: {len(train)} training and {len(adapt)} adaptation runs")
        run_study(study, train, adapt, run_dir, backend, workers=args.workers)
        print(f"{name}: done in {(time.perf_counter() - began) / 60:.1f} min", flush=True)

    middle = search_plan(preset, preset["middle"])
    step(f"1. settings search at goal range {preset['middle']:g}", *all_specs(middle))
    chosen, rows = choose(middle, cache)
    search = [dict(row, goal_range=preset["middle"]) for row in rows]
    ends = {r: search_plan(preset, r, chosen) for r in extremes(preset)}
    train, adapt = measurement_plan(preset, chosen, {})
    for plans in ends.values():
        more_train, more_adapt = all_specs(plans)
        train, adapt = train + more_train, adapt + more_adapt
    step("2. re-search at the extremes, and the measurement with the middle's settings", train, adapt)
    re_searched = {}
    for r, plans in ends.items():
        re_searched[r], rows = choose(plans, cache)
        search += [dict(row, goal_range=r) for row in rows]
    train, adapt = measurement_plan(preset, chosen, re_searched)
    step("3. the measurement with the re-searched settings", train, adapt)
    table = search_table(search)
    written = build(preset, adapt, table, run_dir, args.out)
    print(f"done in {(time.perf_counter() - start) / 60:.1f} min; wrote:")
    for path in written:
        print(f"  {path}")


if __name__ == "__main__":
    main()
