"""
Environment steps per second of ``MetaDQN.learn`` against plain SB3 ``DQN.learn``, side by side in one run.

Both run the same settings: one gradient step per environment step (``train_freq=1``), minibatches of
64, a Q-network with two hidden layers of 256, the 5-device UAV env, and MetaDQN with meta-batches of
6 tasks. Each repeat times both learners on warm replay buffers (a first, untimed ``learn`` fills
them), in alternating order; the ratio is the median over the paired repeats.

    python examples/benchmark.py                 # both thread counts, 5 repeats
    python examples/benchmark.py --threads 1 --repeats 3 --out runs/benchmark.csv
    python examples/benchmark.py --paper-epoch   # also time one paper-budget meta-epoch and its peak RSS
"""

from __future__ import annotations

import argparse
import resource
import sys
import time
from pathlib import Path

import pandas as pd
import torch as th
from stable_baselines3 import DQN

import uav_aoi_env
from paper_settings import DQN_SETTINGS
from sb3_maml import MetaDQN

# The paper's settings, except that learning starts once a minibatch is there.
COMMON = {**DQN_SETTINGS, "learning_starts": 64, "seed": 0}
# One paper meta-epoch: 6 tasks x (50 support + 5 query) episodes x 100 steps.
PAPER_META = dict(meta_batch_size=6, support_episodes=50, query_episodes=5)


def make_env(num_devices: int, **kwargs) -> uav_aoi_env.UavAoIEnv:
    return uav_aoi_env.UavAoIEnv(num_devices=num_devices, tasks="paper-train", **kwargs)


def timed_learn(model: DQN, steps: int) -> float:
    """Steps per second of one ``learn`` call that continues the model's run."""
    start_steps = model.num_timesteps
    start = time.perf_counter()
    model.learn(total_timesteps=steps, reset_num_timesteps=False)
    return (model.num_timesteps - start_steps) / (time.perf_counter() - start)


def run_pair(num_devices: int, meta_kwargs: dict, steps: int, repeats: int) -> list[dict]:
    dqn = DQN(env=make_env(num_devices, resample_tasks=True), **COMMON)
    meta = MetaDQN(env=make_env(num_devices), **COMMON, **meta_kwargs)
    epoch = meta_kwargs["meta_batch_size"] * (meta_kwargs["support_episodes"] + meta_kwargs["query_episodes"]) * 100
    steps = max(steps, epoch)
    # Warm-up: fill the replay buffers (and every task buffer) so that each timed step trains.
    dqn.learn(total_timesteps=steps)
    meta.learn(total_timesteps=steps)
    rows = []
    for repeat in range(repeats):
        order = [("dqn", dqn), ("metadqn", meta)] if repeat % 2 == 0 else [("metadqn", meta), ("dqn", dqn)]
        rates = {name: timed_learn(model, steps) for name, model in order}
        rows.append({"repeat": repeat, "dqn_steps_per_s": rates["dqn"], "metadqn_steps_per_s": rates["metadqn"]})
    return rows


def paper_epoch(num_devices: int) -> dict:
    """Wall-clock time and peak RSS of one paper-budget meta-epoch with all 10 task buffers allocated."""
    meta = MetaDQN(env=make_env(num_devices), **COMMON, **PAPER_META)
    env = meta.get_env()
    assert env is not None
    for task in env.get_attr("tasks")[0]:  # all 10 training tasks get their 100 000-transition buffer
        meta._task_buffer(task)
    start = time.perf_counter()
    meta.learn(total_timesteps=1)
    seconds = time.perf_counter() - start
    peak_rss_mib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return {"paper_epoch_steps": meta.num_timesteps, "paper_epoch_s": seconds, "peak_rss_mib": peak_rss_mib}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2], help="torch thread counts to measure")
    parser.add_argument("--repeats", type=int, default=5, help="paired repeats per thread count")
    parser.add_argument("--steps", type=int, default=3600, help="environment steps per timed learn call")
    parser.add_argument("--num-devices", type=int, default=5)
    parser.add_argument("--support-episodes", type=int, default=2, help="support episodes per task (timing only)")
    parser.add_argument("--query-episodes", type=int, default=1, help="query episodes per task (timing only)")
    parser.add_argument("--paper-epoch", action="store_true", help="also time one paper-budget meta-epoch")
    parser.add_argument("--out", type=Path, default=None, help="CSV file for the per-repeat measurements")
    args = parser.parse_args()

    meta_kwargs = dict(meta_batch_size=6, support_episodes=args.support_episodes, query_episodes=args.query_episodes)
    rows = []
    for threads in args.threads:
        th.set_num_threads(threads)
        for row in run_pair(args.num_devices, meta_kwargs, args.steps, args.repeats):
            rows.append({"threads": threads, **row, "ratio": row["metadqn_steps_per_s"] / row["dqn_steps_per_s"]})
    table = pd.DataFrame(rows)
    summary = table.groupby("threads")[["dqn_steps_per_s", "metadqn_steps_per_s", "ratio"]].median()
    print(f"torch {th.__version__}, {args.num_devices} devices, train_freq=1, batch_size=64, net_arch=[256, 256]")
    print(f"medians over {args.repeats} paired repeats of {args.steps} steps:")
    print(summary.to_string(float_format=lambda x: f"{x:,.2f}"))
    best = summary["metadqn_steps_per_s"].idxmax()
    print(f"fastest MetaDQN: {best} torch thread(s), ratio {summary.loc[best, 'ratio']:.2f}")
    if args.paper_epoch:
        th.set_num_threads(int(best))
        epoch = paper_epoch(args.num_devices)
        print(
            f"one paper meta-epoch ({epoch['paper_epoch_steps']:,} steps, 10 task buffers of 100 000): "
            f"{epoch['paper_epoch_s']:.1f} s, peak RSS {epoch['peak_rss_mib']:.0f} MiB"
        )
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        table.to_csv(args.out, index=False)
        print(f"wrote {args.out}")
    sys.stdout.flush()


if __name__ == "__main__":
    main()
