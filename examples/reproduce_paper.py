"""
Reproduce the experiments of Sarathchandra et al. (section IV) side by side with plain DQN.

    python examples/reproduce_paper.py --preset quick --out runs/quick
    python examples/reproduce_paper.py --preset docs --out docs/results
    python examples/reproduce_paper.py --preset paper --out runs/paper --figure convergence --resume-every 50
    python examples/reproduce_paper.py --preset budget --out docs/budget --resume-every 50 --budget-points 2
    python examples/reproduce_paper.py --preset smoke --out runs/smoke --backend ray --workers 2

The arms, presets and envs are in ``uav_study/study.py``, the figures and tables in
``uav_study/report.py``; the job graph, run cache and batched learners are ``sb3_maml.experiments``.

For each figure the script writes ``OUT/<figure>.csv`` (long form, a ``method`` column naming the
arm) and ``OUT/<figure>.png``; ``OUT/tables.md`` holds the per-claim tables. Finished runs are
cached under ``OUT/runs/`` and skipped on a rerun, so an interrupted run resumes where it stopped.

Figures: ``meta_loss`` (meta-loss vs meta-epoch), ``meta_train_reward`` (test return vs
meta-epoch for each device count and shot count), ``convergence`` (adaptation on the λ = 300 test
task), ``num_tasks`` (return after the short adaptation budget vs the number of training tasks),
``aoi_power`` (AoI and power across the 11 test λ), ``budget`` (the return after 30 adaptation
episodes, and θ's zero-shot return, against meta-training steps up to the paper's budget; the
``budget`` preset's figure, whose ``--budget-points N`` runs only the N cheapest points).

``--backend ray`` runs the same job graph as Ray tasks (``pip install -e ".[ray]"``): on a local Ray
with ``--workers`` CPUs, or on a running cluster with ``--address``; the output folder must then be
one folder that every node shares. ``--resume-every N`` checkpoints every training run each N
meta-epochs, so that a rerun of an interrupted command goes on where each run stopped.
"""

from __future__ import annotations

import argparse

from sb3_maml.experiments import add_backend_arguments, backend_from_arguments
from sb3_maml.experiments.arguments import positive_int, writable_folder
from uav_study.study import ARM_ALIASES, FIGURES, LEARNERS, META_ARMS, PRESETS, arm_keys, preset_figures, run


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", choices=sorted(PRESETS), default="quick")
    parser.add_argument("--out", type=writable_folder, required=True, help="folder for the CSVs, figures and the run cache")
    parser.add_argument("--figure", choices=FIGURES, nargs="+", help="figures to make (default: the preset's)")
    parser.add_argument("--devices", type=positive_int, nargs="+", help="override the preset's device counts")
    parser.add_argument("--noise-dbm", type=float, nargs="+", help="override the preset's noise levels (-100 paper, -90 code)")
    parser.add_argument("--seeds", type=positive_int, help="override the preset's number of seeds")
    aliases = ", ".join(f"{alias} for {arm}" for alias, arm in ARM_ALIASES.items())
    parser.add_argument("--arms", choices=[*META_ARMS, *ARM_ALIASES], nargs="+", help="override the preset's MetaDQN arms "
                        "(the first one is the arm of the meta-training-reward and task-count figures; aliases: "
                        f"{aliases})")  # fmt: skip
    parser.add_argument("--learners", choices=LEARNERS, default="batched", help="batched: the DQN runs of a stage in "
                        "lockstep (default); sb3: lone SB3 DQN runs one after another")  # fmt: skip
    parser.add_argument("--resume-every", type=positive_int, metavar="N", help="a resume checkpoint of every training run "
                        "each N meta-epochs, from which a rerun goes on (for the paper preset's hours-long runs)")  # fmt: skip
    parser.add_argument("--budget-points", type=positive_int, metavar="N", help="the budget figure's N cheapest points only")
    add_backend_arguments(parser)
    args = parser.parse_args()
    backend = backend_from_arguments(args, parser)  # a bad --address is refused before any work

    preset = dict(PRESETS[args.preset], learners=args.learners)
    for name in ("devices", "noise_dbm", "seeds"):
        if getattr(args, name) is not None:
            preset[name] = getattr(args, name)
    if args.arms is not None:
        preset["meta_arms"] = arm_keys(args.arms)
    if args.budget_points is not None:
        if "budget_steps" not in preset or not 1 <= args.budget_points <= len(preset["budget_steps"]):
            points = len(preset.get("budget_steps", []))
            parser.error(
                f"--budget-points must be between 1 and the {args.preset} preset's {points} points, got {args.budget_points}"
            )
        for name in ("budget_steps", "budget_seeds"):
            preset[name] = preset[name][: args.budget_points]
    run(
        preset,
        tuple(args.figure or preset_figures(preset)),
        args.out,
        backend,
        args.workers,
        args.preset,
        args.resume_every,
    )


if __name__ == "__main__":
    main()
