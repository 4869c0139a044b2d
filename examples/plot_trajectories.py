"""
Draw what the UAV does on a test task: max-age-first, a DQN from random weights and (with ``--model``) an adapted MetaDQN.

For every ``--lams`` value, the script takes the paper test task with that λ (``paper_tasks(D, "test")``,
each with its own device layout), trains or adapts the learned policies on it for ``--episodes``
episodes, plays one greedy evaluation episode per policy (reset seed ``--seed``) and draws the
trajectories side by side, one row per λ. Writes:

- ``OUT`` (PNG): the figure;
- ``OUT`` with suffix ``.csv``: per (λ, policy), the evaluation episode's mean AoI, mean power and
  return, the numbers in the figure's titles.

Without ``--model`` the DQN is a plain SB3 ``DQN`` with the settings of ``examples/hyperparams/dqn.yml``
(``net_arch=[256, 256]``, learning rate 1e-4, ...); with ``--model`` it is ``MetaDQN.make_baseline``
(the same DQN arguments as the model's adaptation, random initial weights) and the MetaDQN column is
``model.adapt(env, n_episodes=N)``. Needs matplotlib (``pip install "sb3-maml[plots]"``).

Usage::

    python examples/plot_trajectories.py --out docs/figures/trajectories.png
    python examples/plot_trajectories.py --model runs/metadqn.zip --episodes 20 --out runs/trajectories.png
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")

import pandas as pd
import torch as th
from stable_baselines3 import DQN

from paper_settings import DQN_SETTINGS
from sb3_maml import MetaDQN
from sb3_maml.experiments.arguments import positive_int, writable_file
from uav_aoi_env import MaxAgeFirstPolicy, UavAoIEnv, paper_tasks
from uav_aoi_env.plotting import Episode, play_episode, plot_trajectory_grid


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", type=Path, default=None, help="a trained MetaDQN zip; adds the adapted MetaDQN column")
    parser.add_argument(
        "--episodes", type=positive_int, default=20, help="training / adaptation episodes of the learned policies"
    )
    parser.add_argument("--num-devices", type=positive_int, default=5, help="devices per task (5 or 10 in the paper)")
    parser.add_argument(
        "--noise-dbm", type=float, default=-90.0, help="noise power in dBm (-90: the authors' code, where λ matters)"
    )
    parser.add_argument("--lams", type=float, nargs="+", default=[100.0, 1000.0], help="λ of the test tasks to draw")
    parser.add_argument("--seed", type=int, default=0, help="seed of training and of the evaluation episode's reset")
    parser.add_argument("--out", type=writable_file, default=Path("runs/trajectories.png"), help="the figure (PNG)")
    args = parser.parse_args()
    test_lams = [task.lam for task in paper_tasks(args.num_devices, "test")]
    unknown = [lam for lam in args.lams if lam not in test_lams]
    if unknown:
        parser.error(f"--lams must be λ values of the test tasks {test_lams}, got {unknown}")
    return args


def trained_policies(env: UavAoIEnv, args: argparse.Namespace, model: MetaDQN | None) -> dict[str, Any]:
    """The policies of one row of the figure, trained or adapted on ``env``'s task."""
    steps = args.episodes * env.max_episode_steps
    label = f"{args.episodes} episodes"
    policies: dict[str, Any] = {"max-age-first": MaxAgeFirstPolicy(env, seed=args.seed)}
    if model is None:
        baseline = DQN(env=env, seed=args.seed, **DQN_SETTINGS)
    else:
        baseline = model.make_baseline(env, seed=args.seed)
    policies[f"DQN, random init ({label})"] = baseline.learn(total_timesteps=steps)
    if model is not None:
        policies[f"MetaDQN, adapted ({label})"] = model.adapt(env, n_episodes=args.episodes, seed=args.seed)
    return policies


def main() -> None:
    args = parse_args()
    # One thread is fastest for a 256x256 MLP at batch size 64, and several threads slow to a crawl on a busy machine.
    th.set_num_threads(1)
    start = time.perf_counter()
    model = None if args.model is None else MetaDQN.load(args.model, device="cpu")
    tasks = {task.lam: task for task in paper_tasks(args.num_devices, "test")}
    episodes: dict[str, dict[str, Episode]] = {}
    rows = []
    for lam in args.lams:
        env = UavAoIEnv(num_devices=args.num_devices, tasks=[tasks[lam]], noise_dbm=args.noise_dbm)
        row = episodes[f"λ = {lam:g}"] = {}
        for name, policy in trained_policies(env, args, model).items():
            episode = row[name] = play_episode(env, policy, seed=args.seed, deterministic=True)
            rows.append(
                {
                    "lam": lam,
                    "policy": name,
                    "mean_aoi": episode["aoi"].mean(),
                    "mean_power_mw": episode["power"].mean() * 1e3,
                    "return": episode["reward"].sum(),
                }
            )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    title = (
        f"{args.num_devices} devices, noise {args.noise_dbm:g} dBm, paper test tasks; one greedy episode (seed {args.seed})"
    )
    plot_trajectory_grid(episodes, args.out, title=title)
    table = pd.DataFrame(rows)
    table.to_csv(args.out.with_suffix(".csv"), index=False)
    print(table.to_string(index=False))
    print(f"wrote {args.out} and {args.out.with_suffix('.csv')} in {time.perf_counter() - start:.0f} s")


if __name__ == "__main__":
    main()
