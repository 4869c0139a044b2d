"""
Evaluate the non-learning baselines (max-age-first, round-robin, random) on the paper's 11 test tasks.

For 5 and 10 devices and noise powers of -100 dBm (the paper's table) and -90 dBm (the authors' code),
every baseline runs ``--episodes`` episodes on every test task with the same fixed reset seeds. Writes:

- ``DIR/baselines.csv``: one row per (method, devices, noise_dbm, task, episode);
- ``DIR/baselines_summary.csv``: per (method, devices, noise_dbm), the mean episode return with a 95%
  bootstrap confidence interval over tasks x episodes, the mean AoI and the mean power;
- ``DIR/baselines.md``: the summary as a markdown table.

Usage::

    python examples/evaluate_baselines.py --out docs/baselines
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from sb3_maml.experiments.arguments import positive_int, writable_folder
from uav_aoi_env import BASELINES, UavAoIEnv

DEVICES = (5, 10)
NOISE_DBM = (-100.0, -90.0)


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument(
        "--out", type=writable_folder, default=Path("runs/baselines"), help="folder the CSV and markdown files go to"
    )
    parser.add_argument("--episodes", type=positive_int, default=10, help="evaluation episodes per test task")
    parser.add_argument("--seed", type=int, default=0, help="first reset seed; episode k uses seed + k")
    parser.add_argument(
        "--bootstrap", type=positive_int, default=10_000, help="bootstrap resamples of the confidence intervals"
    )
    args = parser.parse_args()
    return args


def run_episode(env: UavAoIEnv, policy: Any, seed: int) -> dict[str, float]:
    """One episode with ``policy``; returns its return and the env's episode means of AoI and power."""
    obs, _ = env.reset(seed=seed)
    episode_start = np.array([True])
    episode_return, truncated, terminated = 0.0, False, False
    while not (terminated or truncated):
        action, _ = policy.predict(obs, episode_start=episode_start, deterministic=True)
        obs, reward, terminated, truncated, info = env.step(action)
        episode_return += float(reward)
        episode_start = np.array([False])
    return {"return": episode_return, "mean_aoi": info["episode_mean_aoi"], "mean_power_w": info["episode_mean_power"]}


def bootstrap_ci(
    values: np.ndarray, rng: np.random.Generator, n_resamples: int, confidence: float = 0.95
) -> tuple[float, float]:
    """Percentile bootstrap confidence interval of the mean."""
    resamples = rng.choice(values, size=(n_resamples, len(values)), replace=True)
    tail = 100.0 * (1.0 - confidence) / 2.0
    low, high = np.percentile(resamples.mean(axis=1), [tail, 100.0 - tail])
    return float(low), float(high)


def evaluate(episodes: int, seed: int) -> pd.DataFrame:
    rows = []
    for devices in DEVICES:
        for noise_dbm in NOISE_DBM:
            env = UavAoIEnv(num_devices=devices, tasks="paper-test", noise_dbm=noise_dbm)
            for method, policy_class in BASELINES.items():
                for task_index, task in enumerate(env.tasks):
                    env.set_task(task)
                    # A fresh policy per task, so that a task's numbers do not depend on the order of tasks.
                    policy = policy_class(env, seed=seed)
                    for episode in range(episodes):
                        result = run_episode(env, policy, seed=seed + episode)
                        rows.append(
                            {
                                "method": method,
                                "devices": devices,
                                "noise_dbm": noise_dbm,
                                "task": task_index,
                                "lam": task.lam,
                                "seed": seed + episode,
                                "episode": episode,
                                **result,
                            }
                        )
    return pd.DataFrame(rows)


def summarize(results: pd.DataFrame, n_resamples: int, seed: int) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    rows = []
    for (method, devices, noise_dbm), group in results.groupby(["method", "devices", "noise_dbm"], sort=False):
        low, high = bootstrap_ci(group["return"].to_numpy(), rng, n_resamples)
        rows.append(
            {
                "method": method,
                "devices": devices,
                "noise_dbm": noise_dbm,
                "return_mean": group["return"].mean(),
                "return_ci_low": low,
                "return_ci_high": high,
                "mean_aoi": group["mean_aoi"].mean(),
                "mean_power_mw": 1e3 * group["mean_power_w"].mean(),
                "episodes": len(group),
            }
        )
    # Stable sort: within a (devices, noise) block the methods keep the order of BASELINES.
    return pd.DataFrame(rows).sort_values(["devices", "noise_dbm"], kind="stable", ignore_index=True)


def to_markdown(summary: pd.DataFrame) -> str:
    lines = [
        "| method | devices | noise (dBm) | return (mean [95% CI]) | mean AoI | mean power (mW) |",
        "| --- | ---: | ---: | ---: | ---: | ---: |",
    ]
    for row in summary.itertuples(index=False):
        lines.append(
            f"| {row.method} | {row.devices} | {row.noise_dbm:g} | "
            f"{row.return_mean:.1f} [{row.return_ci_low:.1f}, {row.return_ci_high:.1f}] | "
            f"{row.mean_aoi:.3f} | {row.mean_power_mw:.3f} |"
        )
    return "\n".join(lines) + "\n"


def main() -> None:
    args = parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()

    results = evaluate(args.episodes, args.seed)
    results_path = args.out / "baselines.csv"
    results.to_csv(results_path, index=False)

    summary = summarize(results, args.bootstrap, args.seed)
    summary_path = args.out / "baselines_summary.csv"
    summary.to_csv(summary_path, index=False)
    markdown_path = args.out / "baselines.md"
    markdown_path.write_text(to_markdown(summary))

    print(to_markdown(summary))
    print(f"{len(results)} episodes in {time.perf_counter() - start:.1f} s")
    print(f"per-episode results: {results_path}")
    print(f"summary:             {summary_path}")
    print(f"markdown table:      {markdown_path}")


if __name__ == "__main__":
    main()
