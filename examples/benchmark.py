"""
Environment steps per second of ``MetaDQN.learn`` against plain SB3 ``DQN.learn``, side by side in one run.

Both run the same settings: one gradient step per environment step (``train_freq=1``), minibatches of
64, a Q-network with two hidden layers of 256, the 5-device UAV env, and MetaDQN with meta-batches of
6 tasks. Each repeat times both learners on warm replay buffers (a first, untimed ``learn`` fills
them), in alternating order; the ratio is the median over the paired repeats.

    python examples/benchmark.py                 # both thread counts, 5 repeats
    python examples/benchmark.py --threads 1 --repeats 3 --out runs/benchmark.csv
    python examples/benchmark.py --paper-epoch   # also time one paper-budget meta-epoch and its peak RSS
    python examples/benchmark.py --adaptation --threads 2   # 55 batched adaptation runs against 55 SB3 DQN runs
    python examples/benchmark.py --general --threads 1      # MetaDQN's general inner loop against SB3 DQN
    python examples/benchmark.py --context --threads 1      # a context DQN against SB3 DQN, per step

``--general`` times MetaDQN's default inner loop (``inner_loop="adaptation"``) on a configuration only its
general path takes (AdamW as the optimizer: the lanes implement Adam and SGD only, so each task is adapted
by a lone SB3 ``DQN``), against SB3's ``DQN`` with the same settings and optimizer on the same env, paired
repeats as above. Its ratio is MetaDQN's environment steps per second over DQN's: every meta-training step
is either a training step of a task's learner (support) or an acting step (query), so it should cost no
more per step than SB3 itself.

``--adaptation`` times the study's adaptation protocol (``adaptation_curve``: 30 episodes, a greedy
evaluation of 5 episodes every 10) for N runs (11 test tasks x 5 seeds) one after another with SB3's
``DQN`` and then all N at once with ``batched_adaptation_curves``, same settings, same run, and prints
as its last line ``adaptation speed-up: R``.

``--context`` times a plain SB3 ``DQN`` whose observation holds its context (``sb3_maml.context``: the
16-transition context with the mean-pooled set encoder, the same with the GRU, and the naive
4-transition window of the episode with SB3's own ``CombinedExtractor``) against the same ``DQN`` on the
bare env, on the UAV env (the study's settings) and on point navigation (the payoff map's), each on
an env that draws a new training task at every reset, paired repeats as above; its ratios are the
context DQN's seconds per environment step over the plain DQN's.

Progress goes to stderr: a line per warm-up, repeat and the paper epoch, with the time elapsed and an
estimate of the time left (from the step rates measured so far); the results go to stdout.
"""

from __future__ import annotations

import argparse
import resource
import sys
import time
from collections.abc import Iterator

import gymnasium as gym
import numpy as np
import pandas as pd
import torch as th
from stable_baselines3 import DQN

import uav_aoi_env
from paper_settings import DQN_SETTINGS
from point_nav_env import PointNavEnv
from sb3_maml import MetaDQN, make_dqn
from sb3_maml.context import ContextExtractor, ContextWrapper
from sb3_maml.evaluation import adaptation_curve, batched_adaptation_curves
from sb3_maml.experiments.arguments import positive_int, writable_file
from sb3_maml.results import bootstrap_ci

# The paper's settings, except that learning starts once a minibatch is there; both learners get them.
COMMON = {**DQN_SETTINGS, "learning_starts": 64, "seed": 0}
# MetaDQN's own: the paper's inner loop (algorithm 3), whose figures docs/benchmark holds (the
# adaptation loop runs as BatchedDQN).
META = {"inner_loop": "paper"}
# One paper meta-epoch: 6 tasks x (50 support + 5 query) episodes x 100 steps.
PAPER_META = dict(meta_batch_size=6, support_episodes=50, query_episodes=5)
EPISODE_STEPS = 100


def epoch_steps(meta_kwargs: dict) -> int:
    """Environment steps of one meta-epoch."""
    return meta_kwargs["meta_batch_size"] * (meta_kwargs["support_episodes"] + meta_kwargs["query_episodes"]) * EPISODE_STEPS


def clock(seconds: float) -> str:
    minutes, seconds = divmod(round(seconds), 60)
    return f"{minutes}:{seconds:02d}"


class Progress:
    """
    Progress lines on stderr: what was measured, the time elapsed and an estimate of the time left.

    A phase is one ``learn`` call (``learner``, ``threads``, ``steps``). The time left is the remaining
    phases' steps at the step rate measured for that learner: in a timed repeat at that thread count,
    else in timed repeats at other thread counts (their mean), else in a warm-up (which, filling empty
    buffers, runs at a different rate).
    """

    def __init__(self, phases: list[tuple[str, int | None, int]]) -> None:
        self.remaining = list(phases)
        self.rates: dict[tuple[str, int | None], float] = {}
        self.warm_up_rates: dict[tuple[str, int | None], float] = {}
        self.start = time.perf_counter()

    def rate(self, learner: str, threads: int | None) -> float | None:
        for rates in (self.rates, self.warm_up_rates):
            if (learner, threads) in rates:
                return rates[(learner, threads)]
            others = [rate for (name, _), rate in rates.items() if name == learner]
            if others:
                return sum(others) / len(others)
        return None

    def time_left(self) -> str:
        seconds = 0.0
        for learner, threads, steps in self.remaining:
            rate = self.rate(learner, threads)
            if rate is None:
                return "time left: not known yet"
            seconds += steps / rate
        return f"about {clock(seconds)} left"

    def record(self, learner: str, threads: int | None, steps: int, rate: float, warm_up: bool = False) -> None:
        """The phase (``learner``, ``threads``, ``steps``) is done and ran at ``rate`` steps/s."""
        self.remaining.remove((learner, threads, steps))
        (self.warm_up_rates if warm_up else self.rates)[(learner, threads)] = rate

    def log(self, message: str, time_left: bool = True) -> None:
        elapsed = clock(time.perf_counter() - self.start)
        print(f"[{elapsed}] {message}" + (f"; {self.time_left()}" if time_left else ""), file=sys.stderr, flush=True)


def make_env(num_devices: int, **kwargs) -> uav_aoi_env.UavAoIEnv:
    return uav_aoi_env.UavAoIEnv(num_devices=num_devices, tasks="paper-train", **kwargs)


def timed_learn(model: DQN, steps: int) -> float:
    """Steps per second of one ``learn`` call that continues the model's run."""
    start_steps = model.num_timesteps
    start = time.perf_counter()
    model.learn(total_timesteps=steps, reset_num_timesteps=False)
    return (model.num_timesteps - start_steps) / (time.perf_counter() - start)


def run_pair(num_devices: int, meta_kwargs: dict, steps: int, repeats: int, threads: int, progress: Progress) -> list[dict]:
    """``repeats`` paired timings of ``steps``-step ``learn`` calls (at least a meta-epoch's worth)."""
    dqn = DQN(env=make_env(num_devices, resample_tasks=True), **COMMON)
    meta = MetaDQN(env=make_env(num_devices), **COMMON, **META, **meta_kwargs)
    steps = max(steps, epoch_steps(meta_kwargs))
    # Warm-up: fill the replay buffers (and every task buffer) so that each timed step trains.
    for name, model in (("dqn", dqn), ("metadqn", meta)):
        rate = timed_learn(model, steps)
        progress.record(name, threads, steps, rate, warm_up=True)
        progress.log(f"{threads} thread(s), warm-up of {name}: {rate:,.0f} steps/s")
    rows = []
    for repeat in range(repeats):
        order = [("dqn", dqn), ("metadqn", meta)] if repeat % 2 == 0 else [("metadqn", meta), ("dqn", dqn)]
        rates = {}
        for name, model in order:
            rates[name] = timed_learn(model, steps)
            progress.record(name, threads, steps, rates[name])
        progress.log(
            f"{threads} thread(s), repeat {repeat + 1}/{repeats}: "
            f"DQN {rates['dqn']:,.0f} steps/s, MetaDQN {rates['metadqn']:,.0f} steps/s"
        )
        rows.append({"repeat": repeat, "dqn_steps_per_s": rates["dqn"], "metadqn_steps_per_s": rates["metadqn"]})
    return rows


def run_general_pair(
    num_devices: int, meta_kwargs: dict, steps: int, repeats: int, threads: int, progress: Progress
) -> list[dict]:
    """``run_pair`` for MetaDQN's general path: AdamW (a configuration the lanes refuse) for both learners."""
    adamw = {**COMMON, "policy_kwargs": {**COMMON["policy_kwargs"], "optimizer_class": th.optim.AdamW}}
    dqn = DQN(env=make_env(num_devices, resample_tasks=True), **adamw)
    meta = MetaDQN(env=make_env(num_devices), **adamw, **meta_kwargs)
    blocker = meta.lane_blocker()
    assert blocker is not None, "the general benchmark must run a configuration the lanes refuse"
    progress.log(f"MetaDQN on the general path: {blocker}", time_left=False)
    steps = max(steps, epoch_steps(meta_kwargs))
    for name, model in (("dqn", dqn), ("metadqn", meta)):
        rate = timed_learn(model, steps)
        progress.record(name, threads, steps, rate, warm_up=True)
        progress.log(f"{threads} thread(s), warm-up of {name}: {rate:,.0f} steps/s")
    rows = []
    for repeat in range(repeats):
        order = [("dqn", dqn), ("metadqn", meta)] if repeat % 2 == 0 else [("metadqn", meta), ("dqn", dqn)]
        rates = {}
        for name, model in order:
            rates[name] = timed_learn(model, steps)
            progress.record(name, threads, steps, rates[name])
        progress.log(
            f"{threads} thread(s), repeat {repeat + 1}/{repeats}: "
            f"DQN {rates['dqn']:,.0f} steps/s, MetaDQN (general path) {rates['metadqn']:,.0f} steps/s"
        )
        rows.append({"repeat": repeat, "dqn_steps_per_s": rates["dqn"], "metadqn_steps_per_s": rates["metadqn"]})
    return rows


def paper_epoch(num_devices: int) -> dict:
    """Wall-clock time and peak RSS of one paper-budget meta-epoch with all 10 task buffers allocated."""
    meta = MetaDQN(env=make_env(num_devices), **COMMON, **META, **PAPER_META)
    env = meta.get_env()
    assert env is not None
    for task in env.get_attr("tasks")[0]:  # all 10 training tasks get their 100 000-transition buffer
        meta._task_buffer(task)
    start = time.perf_counter()
    meta.learn(total_timesteps=1)
    seconds = time.perf_counter() - start
    peak_rss_mib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return {"paper_epoch_steps": meta.num_timesteps, "paper_epoch_s": seconds, "peak_rss_mib": peak_rss_mib}


def adaptation_runs(n_runs: int, num_devices: int, noise_dbm: float) -> Iterator[tuple[DQN, uav_aoi_env.UavAoIEnv]]:
    """
    ``n_runs`` fresh adaptation learners (test task ``k % 11``, seed ``k // 11``) and their evaluation envs,
    each built when it is asked for: a lone SB3 run must start right after its construction seeded numpy's
    global stream, as in the study.
    """
    tasks = uav_aoi_env.paper_tasks(num_devices, "test")
    for k in range(n_runs):
        task = tasks[k % len(tasks)]
        env = uav_aoi_env.UavAoIEnv(num_devices=num_devices, tasks=[task], noise_dbm=noise_dbm)
        eval_env = uav_aoi_env.UavAoIEnv(num_devices=num_devices, tasks=[task], noise_dbm=noise_dbm)
        yield make_dqn(env, {**DQN_SETTINGS, "seed": k // len(tasks)}), eval_env


def adaptation_benchmark(args: argparse.Namespace) -> None:
    """N adaptation runs (the study's protocol) one after another with SB3, then all N batched, at each thread count."""
    n, episodes, every, eval_episodes = args.runs, args.episodes, args.eval_every, args.eval_episodes
    print(
        f"torch {th.__version__}, {args.num_devices} devices, {args.noise_dbm} dBm, {n} adaptation runs of {episodes} "
        f"episodes (greedy evaluation of {eval_episodes} episodes every {every}), train_freq=1, batch_size=64, "
        f"net_arch=[256, 256]",
        flush=True,
    )
    start = time.perf_counter()

    def log(message: str) -> None:
        print(f"[{clock(time.perf_counter() - start)}] {message}", file=sys.stderr, flush=True)

    rows = []
    for threads in args.threads:
        th.set_num_threads(threads)
        sequential_start = time.perf_counter()
        lone = []
        for k, (model, eval_env) in enumerate(adaptation_runs(n, args.num_devices, args.noise_dbm)):
            lone.append(adaptation_curve(model, eval_env, episodes, every, eval_episodes))
            left = (time.perf_counter() - sequential_start) / (k + 1) * (n - k - 1)
            log(f"{threads} thread(s), SB3 DQN one after another: run {k + 1}/{n}, about {clock(left)} left")
        sequential = time.perf_counter() - sequential_start
        log(f"{threads} thread(s), {n} runs batched: started (one lockstep run; no progress inside it)")
        batched_start = time.perf_counter()
        runs = list(adaptation_runs(n, args.num_devices, args.noise_dbm))
        curves = batched_adaptation_curves([m for m, _ in runs], [e for _, e in runs], episodes, every, eval_episodes)
        batched = time.perf_counter() - batched_start
        log(f"{threads} thread(s), batched: done in {batched:.1f} s")
        # Same computation, up to float rounding: identical curves, or (once a rounding difference flips a
        # greedy action) runs that part ways but agree in distribution.
        identical = sum(a["return"].equals(b["return"]) for a, b in zip(lone, curves, strict=True))
        difference = np.array([b["return"].iloc[-1] - a["return"].iloc[-1] for a, b in zip(lone, curves, strict=True)])
        low, high = bootstrap_ci(difference)
        rows.append(
            {
                "threads": threads,
                "runs": n,
                "sequential_s": sequential,
                "batched_s": batched,
                "speed_up": sequential / batched,
                "identical_runs": identical,
                "final_return_difference": difference.mean(),
                "difference_ci_low": low,
                "difference_ci_high": high,
            }
        )
        print(
            f"{threads} thread(s): SB3 DQN one after another {sequential:.1f} s, batched {batched:.1f} s, "
            f"speed-up {sequential / batched:.2f}; identical curves in {identical} of {n} runs; final return, "
            f"batched minus SB3: {difference.mean():+.1f} [{low:+.1f}, {high:+.1f}] (95% bootstrap CI over runs)",
            flush=True,
        )
    table = pd.DataFrame(rows)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        table.to_csv(args.out, index=False)
        print(f"wrote {args.out}")
    best = table.loc[table["batched_s"].idxmin()]
    print(f"fastest batched: {int(best['threads'])} torch thread(s)")
    print(f"adaptation speed-up: {best['speed_up']:.2f}")
    sys.stdout.flush()


CONTEXT_ENCODERS = ("mean", "gru", "window")


def context_model(family: str, encoder: str | None) -> DQN:
    """A DQN on a resampling env of ``family`` (``"uav"`` or ``"nav"``), with the context of ``encoder`` (None: bare)."""
    if family == "uav":
        env: gym.Env = make_env(5, resample_tasks=True)
        settings = dict(COMMON)
    else:
        env = PointNavEnv(tasks="train", resample_tasks=True)
        settings = dict(policy="MlpPolicy", learning_starts=64, gamma=0.95, policy_kwargs=dict(net_arch=[64, 64]), seed=0)
    policy_kwargs = dict(settings.pop("policy_kwargs"))
    if encoder == "window":
        env = ContextWrapper(env, horizon=4, across_episodes=False)
    elif encoder is not None:
        env = ContextWrapper(env, horizon=16)
        policy_kwargs.update(features_extractor_class=ContextExtractor, features_extractor_kwargs=dict(encoder=encoder))
    settings["policy"] = settings["policy"] if encoder is None else "MultiInputPolicy"
    return DQN(env=env, policy_kwargs=policy_kwargs, **settings)


def context_benchmark(args: argparse.Namespace) -> None:
    """Seconds per step of a context DQN over a plain DQN's, paired repeats, per family and encoder."""
    rows = []
    for threads in args.threads:
        th.set_num_threads(threads)
        for family in ("nav", "uav"):
            models = {name: context_model(family, None if name == "dqn" else name) for name in ("dqn", *CONTEXT_ENCODERS)}
            for model in models.values():
                timed_learn(model, args.steps)  # untimed: fills the replay buffer
            for repeat in range(args.repeats):
                for name, model in models.items() if repeat % 2 == 0 else reversed(models.items()):
                    rate = timed_learn(model, args.steps)
                    rows.append(dict(threads=threads, family=family, learner=name, repeat=repeat, steps_per_s=rate))
                print(f"{threads} thread(s), {family}: repeat {repeat + 1}/{args.repeats}", file=sys.stderr, flush=True)
    table = pd.DataFrame(rows)
    print(f"torch {th.__version__}, {args.steps} steps per timed learn, medians over {args.repeats} paired repeats:")
    for (threads, family), part in table.groupby(["threads", "family"], sort=False):
        rates = part.pivot(index="repeat", columns="learner", values="steps_per_s")
        cells = [f"DQN {rates['dqn'].median():.0f} steps/s"]
        cells += [f"{name} {(rates['dqn'] / rates[name]).median():.2f}x" for name in CONTEXT_ENCODERS]
        print(f"{threads} thread(s), {family}: " + ", ".join(cells) + " the DQN's time per step")
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        table.to_csv(args.out, index=False)
        print(f"wrote {args.out}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--threads", type=positive_int, nargs="+", default=[1, 2], help="torch thread counts to measure")
    parser.add_argument("--repeats", type=positive_int, default=5, help="paired repeats per thread count")
    parser.add_argument("--steps", type=positive_int, default=3600, help="environment steps per timed learn call")
    parser.add_argument("--num-devices", type=positive_int, default=5)
    parser.add_argument("--support-episodes", type=positive_int, default=2, help="support episodes per task (timing only)")
    parser.add_argument("--query-episodes", type=positive_int, default=1, help="query episodes per task (timing only)")
    parser.add_argument("--paper-epoch", action="store_true", help="also time one paper-budget meta-epoch")
    parser.add_argument(
        "--general", action="store_true", help="time MetaDQN's general inner loop (AdamW) instead of the paper loop's lanes"
    )
    parser.add_argument("--out", type=writable_file, default=None, help="CSV file for the per-repeat measurements")
    adaptation = parser.add_argument_group("--adaptation: N batched adaptation runs against the same N SB3 DQN runs")
    adaptation.add_argument("--adaptation", action="store_true", help="measure adaptation instead of meta-training")
    adaptation.add_argument("--runs", type=positive_int, default=55, help="adaptation runs (11 test tasks x 5 seeds)")
    adaptation.add_argument("--episodes", type=positive_int, default=30, help="adaptation episodes per run")
    adaptation.add_argument("--eval-every", type=positive_int, default=10, help="evaluate every this many episodes")
    adaptation.add_argument("--eval-episodes", type=positive_int, default=5, help="greedy episodes per evaluation")
    adaptation.add_argument("--noise-dbm", type=float, default=-90.0)
    parser.add_argument("--context", action="store_true", help="time a context DQN (sb3_maml.context) against SB3 DQN")
    args = parser.parse_args()
    if args.context:
        context_benchmark(args)
        return
    if args.general and (args.paper_epoch or args.adaptation):
        parser.error("--general times the general inner loop alone: leave out --paper-epoch and --adaptation")
    if args.adaptation:
        adaptation_benchmark(args)
        return

    meta_kwargs = dict(meta_batch_size=6, support_episodes=args.support_episodes, query_episodes=args.query_episodes)
    steps = max(args.steps, epoch_steps(meta_kwargs))
    # Every learn call to come: per thread count, the two warm-ups, then the paired repeats; then the paper epoch
    # (its thread count, None here, is the fastest MetaDQN's, known only then).
    phases: list[tuple[str, int | None, int]] = []
    for threads in args.threads:
        phases += [("dqn", threads, steps), ("metadqn", threads, steps)] * (1 + args.repeats)
    if args.paper_epoch:
        phases.append(("metadqn", None, epoch_steps(PAPER_META)))
    progress = Progress(phases)
    progress.log(
        f"{len(args.threads)} thread count(s) x (warm-up + {args.repeats} paired repeats) of {steps:,} steps"
        + (f", then one paper meta-epoch of {epoch_steps(PAPER_META):,} steps" if args.paper_epoch else ""),
        time_left=False,
    )
    rows = []
    for threads in args.threads:
        th.set_num_threads(threads)
        pair = run_general_pair if args.general else run_pair
        for row in pair(args.num_devices, meta_kwargs, args.steps, args.repeats, threads, progress):
            rows.append({"threads": threads, **row, "ratio": row["metadqn_steps_per_s"] / row["dqn_steps_per_s"]})
    table = pd.DataFrame(rows)
    summary = table.groupby("threads")[["dqn_steps_per_s", "metadqn_steps_per_s", "ratio"]].median()
    setting = "MetaDQN's general path (inner_loop='adaptation', AdamW) against DQN with AdamW, " if args.general else ""
    print(f"torch {th.__version__}, {setting}{args.num_devices} devices, train_freq=1, batch_size=64, net_arch=[256, 256]")
    print(f"medians over {args.repeats} paired repeats of {steps} steps:")
    print(summary.to_string(float_format=lambda x: f"{x:,.2f}"))
    best = summary["metadqn_steps_per_s"].idxmax()
    print(f"fastest MetaDQN: {best} torch thread(s), ratio {summary.loc[best, 'ratio']:.2f}")
    if args.paper_epoch:
        th.set_num_threads(int(best))
        # Its estimate: the paper epoch's steps at the median MetaDQN rate on that thread count.
        progress.rates[("metadqn", None)] = summary.loc[best, "metadqn_steps_per_s"]
        progress.log(f"one paper meta-epoch on {best} thread(s): started")
        epoch = paper_epoch(args.num_devices)
        progress.record("metadqn", None, epoch_steps(PAPER_META), epoch["paper_epoch_steps"] / epoch["paper_epoch_s"])
        progress.log("one paper meta-epoch: done", time_left=False)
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
