"""
Reproduce the experiments of Sarathchandra et al. (section IV) side by side with plain DQN.

    python examples/reproduce_paper.py --preset quick --out runs/quick
    python examples/reproduce_paper.py --preset docs --out docs/results
    python examples/reproduce_paper.py --preset paper --out runs/paper --figure convergence

Arms: MetaDQN (FOMAML at the paper's settings, FOMAML with Adam inner steps, Reptile, and the
``searched`` setting that ``search_hyperparams.py`` chose on held-out training tasks), a multi-task
pre-trained DQN with the same number of environment steps as one meta-training run, and a random
initialisation; every learned arm is then
adapted on each test task with the same plain SB3 ``DQN`` arguments, so only the initial weights
differ. The max-age-first and round-robin policies are reference lines.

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
import hashlib
import json
import os
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch as th
from stable_baselines3 import DQN
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import configure
from tqdm import tqdm

from paper_settings import ALPHA, BETA, DQN_SETTINGS, META_BATCH_SIZE
from sb3_maml import MetaDQN, make_dqn
from sb3_maml.evaluation import adaptation_curve, evaluate_greedy
from sb3_maml.results import LINE_STYLES, format_ci, paired_difference, plot_lines, summarize
from uav_aoi_env import MaxAgeFirstPolicy, RoundRobinPolicy, UavAoIEnv, paper_tasks

FIGURES = ("meta_loss", "meta_train_reward", "convergence", "num_tasks", "aoi_power")
CONVERGENCE_LAMBDA = 300.0
# The learned arms. The MetaDQN arms override the meta-training arguments only; every arm is adapted
# with the same DQN arguments (DQN_SETTINGS, learning rate α).
ARMS: dict[str, dict[str, Any]] = {
    # The paper's algorithm as given: SGD inner steps with α, Adam meta optimizer with β (table II).
    "fomaml": dict(label="MetaDQN (FOMAML)", meta=dict(meta_algorithm="fomaml")),
    # A second setting, not the result of a search: inner steps with Adam, as adaptation uses, and a
    # ten times larger β, since one meta-update per meta-epoch moves θ very little at β = 1e-4.
    "fomaml_adam": dict(
        label="MetaDQN (FOMAML, Adam inner, β=1e-3)",
        meta=dict(meta_algorithm="fomaml", inner_optimizer="adam", learning_rate=1e-3),
    ),
    # Reptile in its original form: θ <- θ + ε (mean θ' - θ) with an SGD meta optimizer, ε = 0.5.
    "reptile": dict(
        label="MetaDQN (Reptile, ε=0.5)",
        meta=dict(
            meta_algorithm="reptile", learning_rate=0.5, policy_kwargs=dict(net_arch=[256, 256], optimizer_class=th.optim.SGD)
        ),
    ),
    # What examples/search_hyperparams.py chose on held-out training tasks (docs/search/best.json; the
    # tests check that the two agree): θ pre-trained as a multi-task DQN for half of the environment
    # steps, then FOMAML with SGD inner steps and β = 1e-3 for the other half.
    "searched": dict(
        label="MetaDQN (searched: multi-task θ, then FOMAML β=1e-3)",
        meta=dict(meta_algorithm="fomaml", inner_optimizer="sgd", learning_rate=1e-3),
        warm_start=0.5,
    ),
    "multitask": dict(label="multi-task DQN"),
    "random": dict(label="random init"),
}
ARM_LABELS = {arm: spec["label"] for arm, spec in ARMS.items()}
PALETTE = {
    **dict(zip(ARM_LABELS.values(), ["#1f77b4", "#17becf", "#ff7f0e", "#9467bd", "#2ca02c", "#d62728"], strict=True)),
    "max-age-first": "#7f7f7f",
    "round-robin": "#bcbd22",
}
# Dashes and markers as well as colours, so that lines lying on each other can be told apart.
STYLES: dict[str, dict[str, Any]] = dict(zip([*ARM_LABELS.values(), "max-age-first", "round-robin"], LINE_STYLES, strict=True))

PRESETS: dict[str, dict[str, Any]] = {
    # Minutes on 2 cores: the README's main job and, smaller still, CI's smoke test.
    "quick": dict(
        devices=[5], noise_dbm=[-90.0], seeds=2, meta_epochs=3, shots=[2, 4], query_episodes=1,
        adapt_episodes=10, adapt_eval_every=5, convergence_episodes=30, convergence_eval_every=10,
        eval_episodes=3, num_tasks=[2, 6, 10],
        checkpoint_every=1, meta_arms=["fomaml", "fomaml_adam", "reptile", "searched"],
    ),
    # What docs/results.md comes from (about an hour on 2 cores): 5 seeds, budgets far below the paper's.
    "docs": dict(
        devices=[5], noise_dbm=[-90.0], seeds=5, meta_epochs=20, shots=[5, 10], query_episodes=1,
        adapt_episodes=30, adapt_eval_every=10, convergence_episodes=200, convergence_eval_every=20,
        eval_episodes=5, num_tasks=[2, 4, 6, 10],
        checkpoint_every=2, meta_arms=["fomaml", "fomaml_adam", "reptile", "searched"],
    ),
    # The paper's budgets: 500 meta-epochs of 6 of 10 tasks, 50/100 shots, 500 adaptation episodes.
    "paper": dict(
        devices=[5, 10], noise_dbm=[-100.0, -90.0], seeds=5, meta_epochs=500, shots=[50, 100], query_episodes=5,
        adapt_episodes=30, adapt_eval_every=10, convergence_episodes=500, convergence_eval_every=25,
        eval_episodes=10, num_tasks=[2, 4, 6, 8, 10],
        checkpoint_every=25, meta_arms=["fomaml", "fomaml_adam", "reptile", "searched"],
    ),
    # CI's smoke test of the same code: one seed, tiny budgets.
    "smoke": dict(
        devices=[5], noise_dbm=[-90.0], seeds=1, meta_epochs=2, shots=[1, 2], query_episodes=1,
        adapt_episodes=2, adapt_eval_every=1, convergence_episodes=2, convergence_eval_every=1,
        eval_episodes=1, num_tasks=[2, 10],
        checkpoint_every=1, meta_arms=["fomaml", "reptile", "searched"],
    ),
}  # fmt: skip


# ---------------------------------------------------------------------------- jobs (run in workers)
def _key(spec: dict[str, Any]) -> str:
    text = json.dumps(spec, sort_keys=True)
    name = "_".join(str(spec[k]) for k in ("kind", "arm", "devices", "noise_dbm", "seed") if k in spec)
    return f"{name}_{hashlib.sha1(text.encode()).hexdigest()[:10]}"


def _write_atomic(frame: pd.DataFrame, path: Path) -> None:
    tmp = path.with_suffix(".tmp")
    frame.to_csv(tmp, index=False)
    os.replace(tmp, path)


class _Checkpoints(BaseCallback):
    """Keeps a copy of θ every ``every`` environment steps (and at the start)."""

    def __init__(self, every: int) -> None:
        super().__init__()
        self.every = every
        self.states: list[tuple[int, dict[str, th.Tensor]]] = []

    def _snapshot(self) -> None:
        self.states.append((self.num_timesteps, {k: v.clone() for k, v in self.model.q_net.state_dict().items()}))

    def _on_training_start(self) -> None:
        self._snapshot()

    def _on_step(self) -> bool:
        if self.num_timesteps % self.every == 0:
            self._snapshot()
        return True


def _arm_config(spec: dict[str, Any]) -> dict[str, Any]:
    """An arm's settings: a named arm of ``ARMS``, or the ``config`` a hyperparameter search put in the spec."""
    return spec["config"] if "config" in spec else ARMS[spec["arm"]]


def _train_tasks(spec: dict[str, Any]) -> list:
    """The training tasks of a run: ``train_tasks`` (indices into the training split) or the first ``n_tasks``."""
    tasks = paper_tasks(spec["devices"], "train")
    return [tasks[index] for index in spec.get("train_tasks", range(spec["n_tasks"]))]


def _epoch_steps(spec: dict[str, Any]) -> int:
    """Environment steps of one meta-epoch: a meta-batch of tasks × (support + query) episodes of 100 steps."""
    meta_batch = min(META_BATCH_SIZE, len(_train_tasks(spec)))
    return meta_batch * (spec["shots"] + spec["query_episodes"]) * 100


def train_job(spec: dict[str, Any], run_dir: str) -> str:
    """
    Meta-train (FOMAML/Reptile) or multi-task pre-train; save θ and the zero-shot test returns of checkpoints.

    Optional spec keys (absent from the named arms' specs, so their cache keys do not change):
    ``train_tasks`` (indices into the training split), ``total_timesteps`` (a multi-task run's budget),
    ``init`` and ``warm_start_steps`` (meta-training starts from the θ of that earlier run, which used
    that many environment steps), ``probe=False`` (skip the evaluation of checkpoints on the test tasks,
    as a hyperparameter search must).
    """
    th.set_num_threads(1)
    devices, noise, seed, shots = spec["devices"], spec["noise_dbm"], spec["seed"], spec["shots"]
    train_tasks = _train_tasks(spec)
    meta_batch = min(META_BATCH_SIZE, len(train_tasks))
    epoch_steps = _epoch_steps(spec)
    total = spec.get("total_timesteps", spec["meta_epochs"] * epoch_steps)
    offset = spec.get("warm_start_steps", 0)
    checkpoints = _Checkpoints(spec["checkpoint_every"] * epoch_steps)
    key, folder = _key(spec), Path(run_dir)
    if spec["arm"] == "multitask":
        env = UavAoIEnv(num_devices=devices, tasks=train_tasks, noise_dbm=noise, resample_tasks=True)
        model: DQN = DQN(env=env, **_adapt_kwargs(seed))
        model.learn(total_timesteps=total, callback=checkpoints)
    else:
        env = UavAoIEnv(num_devices=devices, tasks=train_tasks, noise_dbm=noise)
        meta_kwargs = {**DQN_SETTINGS, "learning_rate": BETA, "inner_learning_rate": ALPHA, **_arm_config(spec)["meta"]}
        meta = MetaDQN(
            env=env,
            meta_batch_size=meta_batch,
            support_episodes=shots,
            query_episodes=spec["query_episodes"],
            seed=seed,
            **meta_kwargs,
        )
        if "init" in spec:
            state = th.load(folder / spec["init"], weights_only=True)
            meta.q_net.load_state_dict(state)
            meta.q_net_target.load_state_dict(state)
        # SB3's own CSV logger keeps the per-meta-epoch meta-loss.
        log_dir = folder / f"{key}_log"
        meta.set_logger(configure(str(log_dir), ["csv"]))
        meta.learn(total_timesteps=total, callback=checkpoints, log_interval=1)
        os.replace(log_dir / "progress.csv", folder / f"{key}_log.csv")
        model = meta
    th.save(model.q_net.state_dict(), folder / f"{key}.pt")
    rows: list[dict[str, Any]] = []
    test_tasks = paper_tasks(devices, "test")
    for steps, state in checkpoints.states if spec.get("probe", True) else []:
        probe = make_dqn(UavAoIEnv(num_devices=devices, tasks=test_tasks[:1], noise_dbm=noise), _adapt_kwargs(seed), state)
        for index, task in enumerate(test_tasks):
            eval_env = UavAoIEnv(num_devices=devices, tasks=[task], noise_dbm=noise)
            result = evaluate_greedy(probe, eval_env, spec["eval_episodes"], seed=10_000)
            steps_so_far = steps + offset
            rows.append(
                {"timesteps": steps_so_far, "meta_epoch": steps_so_far / epoch_steps, "task": index, "lam": task.lam, **result}
            )
    out = folder / f"{key}.csv"
    _write_atomic(pd.DataFrame(rows or [{"timesteps": total + offset}]), out)
    return str(out)


def _adapt_kwargs(seed: int) -> dict[str, Any]:
    """The DQN arguments of every adaptation and of the multi-task baseline (learning rate α)."""
    return dict(DQN_SETTINGS, seed=seed)


def adapt_job(spec: dict[str, Any], run_dir: str) -> str:
    """Adapt an initialisation on one test task (or a held-out training task) and record its adaptation curve."""
    th.set_num_threads(1)
    devices, noise, seed = spec["devices"], spec["noise_dbm"], spec["seed"]
    # A hyperparameter search adapts on held-out training tasks (``split="train"``), never on test tasks.
    task = paper_tasks(devices, spec.get("split", "test"))[spec["task"]]
    weights = None if spec["init"] is None else th.load(Path(run_dir) / spec["init"], weights_only=True)
    env = UavAoIEnv(num_devices=devices, tasks=[task], noise_dbm=noise)
    eval_env = UavAoIEnv(num_devices=devices, tasks=[task], noise_dbm=noise)
    model = make_dqn(env, _adapt_kwargs(seed), weights)
    curve = adaptation_curve(model, eval_env, spec["episodes"], spec["eval_every"], spec["eval_episodes"], eval_seed=10_000)
    curve["lam"] = task.lam
    out = Path(run_dir) / f"{_key(spec)}.csv"
    _write_atomic(curve, out)
    return str(out)


def _done(spec: dict, run_dir: Path) -> bool:
    """A run is cached when its CSV exists (a training run's weights are only needed by pending runs)."""
    return (run_dir / f"{_key(spec)}.csv").exists()


def _pending_training(train: list[dict], dependents: list[dict], run_dir: Path) -> set[str]:
    """
    The keys of the training runs to (re)do: those without a CSV, and those whose weights are gone
    (docs keep no weights) while a run that starts from them, an adaptation or a warm-started
    meta-training, is still to do. Training is seeded, so a redone run gives the same weights.
    """
    keys = {_key(spec) for spec in train}
    runs = [(_key(spec), spec) for spec in [*train, *dependents]]
    todo = {key for key, spec in runs if not _done(spec, run_dir)}
    changed = True
    while changed:
        changed = False
        for key, spec in runs:
            source = (spec.get("init") or "").removesuffix(".pt")
            if key in todo and source in keys and source not in todo and not (run_dir / spec["init"]).exists():
                todo.add(source)
                changed = True
    return todo & keys


def _run_jobs(
    function: Callable[[dict, str], str],
    specs: list[dict],
    run_dir: Path,
    workers: int,
    label: str,
    pending: set[str] | None = None,
) -> None:
    """Run the specs not cached (or, where given, those whose key is in ``pending``) in a process pool."""
    todo = [spec for spec in specs if (_key(spec) in pending if pending is not None else not _done(spec, run_dir))]
    print(f"{label}: {len(specs) - len(todo)} of {len(specs)} runs cached, {len(todo)} to run")
    if not todo:
        return
    if workers <= 1:
        for spec in tqdm(todo, desc=label):
            function(spec, str(run_dir))
        return
    with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn")) as pool:
        futures = [pool.submit(function, spec, str(run_dir)) for spec in todo]
        for future in tqdm(as_completed(futures), total=len(futures), desc=label):
            future.result()


def with_warm_start(spec: dict[str, Any], fraction: float) -> tuple[dict[str, Any], dict[str, Any]]:
    """
    Split a meta-training run's environment-step budget: a multi-task DQN pre-trains θ for ``fraction``
    of it (rounded to whole meta-epochs), then meta-training starts from that θ for the rest. Returns
    the pre-training spec (shared by every configuration with the same seed and tasks) and the new
    meta-training spec; the two together use the budget of ``spec``.
    """
    if not 0.0 < fraction < 1.0:
        raise ValueError(f"fraction must be in (0, 1), got {fraction}")
    if spec["meta_epochs"] < 2:
        raise ValueError(f"a warm start needs meta_epochs >= 2 to split, got {spec['meta_epochs']}")
    # At least one meta-epoch on each side of the split.
    warm_epochs = min(max(round(spec["meta_epochs"] * fraction), 1), spec["meta_epochs"] - 1)
    steps = warm_epochs * _epoch_steps(spec)
    pre = {name: value for name, value in spec.items() if name != "config"}
    pre.update(arm="multitask", total_timesteps=steps, probe=False)
    meta = dict(spec, init=f"{_key(pre)}.pt", warm_start_steps=steps, meta_epochs=spec["meta_epochs"] - warm_epochs)
    return pre, meta


def run_training(specs: list[dict], run_dir: Path, workers: int, dependents: list[dict]) -> None:
    """Run the training specs that are needed, those that start from another run's θ (``init``) last."""
    pending = _pending_training(specs, dependents, run_dir)
    first = [spec for spec in specs if "init" not in spec]
    _run_jobs(train_job, first, run_dir, workers, "meta-training and pre-training", pending)
    second = [spec for spec in specs if "init" in spec]
    if second:
        _run_jobs(train_job, second, run_dir, workers, "meta-training from pre-trained θ", pending)


# ---------------------------------------------------------------------------- the experiment plan
def plan(preset: dict[str, Any], figures: tuple[str, ...]) -> tuple[list[dict], list[dict]]:
    """The training runs and adaptation runs the selected figures need (deduplicated)."""
    train: dict[str, dict] = {}
    adapt: dict[str, dict] = {}
    for devices in preset["devices"]:
        for noise in preset["noise_dbm"]:
            for seed in range(preset["seeds"]):
                _plan_seed(preset, figures, devices, noise, seed, train, adapt)
    return list(train.values()), list(adapt.values())


class _Plan:
    """Collects the (deduplicated) run specs of one device count, noise level and seed."""

    def __init__(self, preset: dict, devices: int, noise: float, seed: int, train: dict, adapt: dict) -> None:
        self.preset, self.train, self.adapt = preset, train, adapt
        self.common = dict(devices=devices, noise_dbm=noise, seed=seed)

    def training(self, arm: str, shots: int | None = None, n_tasks: int = 10) -> dict:
        preset = self.preset
        spec = dict(
            kind="train", arm=arm, **self.common, shots=preset["shots"][0] if shots is None else shots, n_tasks=n_tasks,
            meta_epochs=preset["meta_epochs"], query_episodes=preset["query_episodes"],
            checkpoint_every=preset["checkpoint_every"], eval_episodes=preset["eval_episodes"],
        )  # fmt: skip
        if ARMS[arm].get("warm_start"):
            pre, spec = with_warm_start(spec, ARMS[arm]["warm_start"])
            self.train[_key(pre)] = pre
        self.train[_key(spec)] = spec
        return spec

    def adaptation(self, arm: str, init: dict | None, tasks: list[int], long: bool = False, n_tasks: int = 10) -> None:
        prefix = "convergence" if long else "adapt"
        for task in tasks:
            spec = dict(
                kind="adapt", arm=arm, **self.common, task=task, n_tasks=n_tasks,
                init=None if init is None else f"{_key(init)}.pt", episodes=self.preset[f"{prefix}_episodes"],
                eval_every=self.preset[f"{prefix}_eval_every"], eval_episodes=self.preset["eval_episodes"],
            )  # fmt: skip
            self.adapt[_key(spec)] = spec


def _plan_seed(
    preset: dict, figures: tuple[str, ...], devices: int, noise: float, seed: int, train: dict, adapt: dict
) -> None:
    plan = _Plan(preset, devices, noise, seed, train, adapt)
    all_tasks = list(range(11))
    lam300 = [[task.lam for task in paper_tasks(devices, "test")].index(CONVERGENCE_LAMBDA)]
    meta_arms = preset["meta_arms"]
    if "meta_loss" in figures:
        for arm in meta_arms:
            plan.training(arm)
    if "meta_train_reward" in figures:
        for shots in preset["shots"]:
            plan.training(meta_arms[0], shots=shots)
        plan.training("multitask")
    if {"meta_train_reward", "aoi_power", "num_tasks"} & set(figures):
        plan.adaptation("random", None, all_tasks)
    if {"convergence", "aoi_power"} & set(figures):
        arms: dict[str, dict | None] = {arm: plan.training(arm) for arm in [*meta_arms, "multitask"]}
        arms["random"] = None
        for arm, spec in arms.items():
            if "convergence" in figures:
                plan.adaptation(arm, spec, lam300, long=True)
            if "aoi_power" in figures:
                plan.adaptation(arm, spec, all_tasks)
    if "num_tasks" in figures:
        for n_tasks in preset["num_tasks"]:
            plan.adaptation(meta_arms[0], plan.training(meta_arms[0], n_tasks=n_tasks), all_tasks, n_tasks=n_tasks)


def _read_csv(path: Path) -> pd.DataFrame:
    """Read a CSV of this script's with exact floats (so that a rebuild writes the same bytes)."""
    return pd.read_csv(path, float_precision="round_trip")


def _load(specs: list[dict], run_dir: Path, suffix: str = ".csv") -> pd.DataFrame:
    frames = []
    for spec in specs:
        path = run_dir / f"{_key(spec)}{suffix}"
        if path.exists():
            frame = _read_csv(path)
            for name in ("arm", "devices", "noise_dbm", "seed", "shots", "n_tasks", "task", "episodes"):
                if name in spec and name not in frame.columns:
                    frame[name] = spec[name]
            frames.append(frame)
    return pd.concat(frames, ignore_index=True) if frames else pd.DataFrame()


def baselines(preset: dict[str, Any]) -> pd.DataFrame:
    """Max-age-first and round-robin on the 11 test tasks: the reference lines."""
    rows = []
    for devices in preset["devices"]:
        for noise in preset["noise_dbm"]:
            for index, task in enumerate(paper_tasks(devices, "test")):
                env = UavAoIEnv(num_devices=devices, tasks=[task], noise_dbm=noise)
                for name, policy in (
                    ("max-age-first", MaxAgeFirstPolicy(env, seed=0)),
                    ("round-robin", RoundRobinPolicy(env)),
                ):
                    result = evaluate_greedy(policy, env, preset["eval_episodes"], seed=10_000)
                    rows.append(
                        {"method": name, "devices": devices, "noise_dbm": noise, "task": index, "lam": task.lam, **result}
                    )
    return pd.DataFrame(rows)


# ---------------------------------------------------------------------------- figures and tables
RETURN_LABEL = "greedy return per episode (100 steps)"


def _facet_title(keys: dict[str, Any]) -> str:
    """A readable facet title: ``5 devices``, ``noise −90 dBm``, or a panel's own name."""
    names = {"devices": lambda v: f"{v} devices", "noise_dbm": lambda v: f"noise {v:g} dBm"}
    return ", ".join(names.get(key, str)(value) for key, value in keys.items())


def build_figures(
    preset: dict, figures: tuple[str, ...], train: list[dict], adapt: list[dict], run_dir: Path, out: Path
) -> list[Path]:
    written: list[Path] = []
    reference = baselines(preset)
    reference.to_csv(out / "baselines.csv", index=False)
    written.append(out / "baselines.csv")
    facets = dict(
        col="devices",
        row="noise_dbm" if len(preset["noise_dbm"]) > 1 else None,
        facet_title=_facet_title,
        palette=PALETTE,
        styles=STYLES,
        integer_x=True,
    )
    curves = _load(adapt, run_dir)
    if not curves.empty:
        curves["method"] = curves["arm"].map(ARM_LABELS)
    main_shots = preset["shots"][0]

    def save(name: str, frame: pd.DataFrame) -> None:
        frame.to_csv(out / f"{name}.csv", index=False)
        written.append(out / f"{name}.csv")

    if "meta_loss" in figures:
        logs = _load(
            [s for s in train if s["arm"] != "multitask" and s["shots"] == main_shots and s["n_tasks"] == 10],
            run_dir,
            "_log.csv",
        )
        frame = logs.rename(
            columns={"train/meta_epochs": "meta_epoch", "train/meta_loss": "meta_loss", "train/support_loss": "support_loss"}
        )
        frame["method"] = frame["arm"].map(ARM_LABELS)
        frame = frame.reindex(columns=["method", "devices", "noise_dbm", "seed", "meta_epoch", "meta_loss", "support_loss"])
        save("meta_loss", frame)
        written.append(
            plot_lines(
                frame,
                "meta_epoch",
                "meta_loss",
                out / "meta_loss.png",
                **facets,
                strata=None,
                logy=True,
                title="Meta-loss: query TD loss at the adapted weights, mean over the meta-batch",
                xlabel="meta-epoch",
                ylabel="meta-loss (Huber TD loss, log scale)",
            )
        )
    if "meta_train_reward" in figures:
        zero_shot = _load([s for s in train if s["n_tasks"] == 10 and s.get("probe", True)], run_dir)
        # The first MetaDQN arm for every shot count; the multi-task DQN and the searched arm (if run) at the main one.
        first = preset["meta_arms"][0]
        others = zero_shot["arm"].isin(["multitask", "searched"]) & (zero_shot["shots"] == main_shots)
        zero_shot = zero_shot[(zero_shot["arm"] == first) | others]
        labels = zero_shot["arm"].map(ARM_LABELS)
        zero_shot["method"] = np.where(
            zero_shot["arm"] == first, labels + ", " + zero_shot["shots"].astype(str) + " shots", labels
        )
        shots_looks = [
            ("#1f77b4", dict(linestyle="-", marker="o")),
            ("#08306b", dict(linestyle=(0, (2, 1)), marker="x")),
            ("#6baed6", dict(linestyle=(0, (6, 2)), marker="p")),
            ("#9ecae1", dict(linestyle=(0, (1, 2)), marker="8")),
        ]
        shot_names = [f"{ARM_LABELS[first]}, {shots} shots" for shots in preset["shots"]]
        shades = {name: shots_looks[i % 4][0] for i, name in enumerate(shot_names)}
        shot_styles = {name: shots_looks[i % 4][1] for i, name in enumerate(shot_names)}
        frame = zero_shot[
            ["method", "devices", "noise_dbm", "shots", "seed", "task", "lam", "meta_epoch", "timesteps", "return"]
        ]
        save("meta_train_reward", frame)
        random0 = curves[
            (curves["arm"] == "random") & (curves["episode"] == 0) & (curves["episodes"] == preset["adapt_episodes"])
        ]
        refs = pd.concat([reference, random0.assign(method="random init")], ignore_index=True)
        # A second row of panels: the first arm's θ minus the random θ it started from (its meta-epoch 0),
        # paired by seed and task, where the lines that lie on the random-init line above come apart.
        keys = ["method", "devices", "noise_dbm", "seed", "task"]
        start = frame[frame["meta_epoch"] == 0].set_index(keys)["return"].rename("start")
        drift = frame[frame["method"].isin(shot_names)].join(start, on=keys)
        drift = drift.assign(**{"return": drift["return"] - drift["start"]})
        short_name = ARM_LABELS[first].removeprefix("MetaDQN ").strip("()")
        measures = ["Greedy return of θ", f"{short_name}: θ minus its random start"]
        several = len(preset["noise_dbm"]) > 1

        def panel(noise: pd.Series, measure: str) -> pd.Series:
            return noise.map(lambda value: f"noise {value:g} dBm: {measure}") if several else pd.Series(measure, noise.index)

        order = [f"noise {n:g} dBm: {m}" if several else m for n in sorted(preset["noise_dbm"]) for m in measures]
        both = pd.concat(
            [
                frame.assign(panel=panel(frame["noise_dbm"], measures[0])),
                drift.assign(panel=panel(drift["noise_dbm"], measures[1])),
            ],
            ignore_index=True,
        )
        both["panel"] = pd.Categorical(both["panel"], categories=order)
        refs = refs.assign(panel=panel(refs["noise_dbm"], measures[0]))
        written.append(
            plot_lines(
                both,
                "meta_epoch",
                "return",
                out / "meta_train_reward.png",
                **{**facets, "row": "panel", "palette": {**shades, **PALETTE}, "styles": {**shot_styles, **STYLES}},
                references=refs,
                title="θ on the 11 test tasks before adaptation, during meta-training\n"
                "(random init: the θ every MetaDQN arm starts from)",
                xlabel="meta-epoch (multi-task DQN: the same environment steps)",
                ylabel=lambda keys: (
                    RETURN_LABEL if str(keys["panel"]).endswith(measures[0]) else "difference in return\n(same seed and task)"
                ),
            )
        )
    if "convergence" in figures:
        frame = curves[curves["episodes"] == preset["convergence_episodes"]]
        # Only the arms meta-trained on all 10 tasks (the task-count runs share these settings where the budgets agree).
        frame = frame[(frame["lam"] == CONVERGENCE_LAMBDA) & (frame["n_tasks"] == 10)]
        frame = frame[
            ["method", "devices", "noise_dbm", "seed", "task", "lam", "episode", "timesteps", "return", "aoi", "power"]
        ]
        save("convergence", frame)
        refs = reference[reference["lam"] == CONVERGENCE_LAMBDA]
        written.append(
            plot_lines(
                frame,
                "episode",
                "return",
                out / "convergence.png",
                **facets,
                references=refs,
                title=f"Adaptation on the λ = 300 test task (evaluated every {preset['convergence_eval_every']} episodes)",
                xlabel="adaptation episodes",
                ylabel=RETURN_LABEL,
            )
        )
    short = (
        curves[(curves["episodes"] == preset["adapt_episodes"]) & (curves["episode"] == preset["adapt_episodes"])]
        if not curves.empty
        else curves
    )
    if "num_tasks" in figures:
        frame = short[short["arm"] == preset["meta_arms"][0]][
            ["method", "devices", "noise_dbm", "seed", "task", "lam", "n_tasks", "return"]
        ]
        save("num_tasks", frame)
        refs = pd.concat([reference, short[short["arm"] == "random"]], ignore_index=True)
        written.append(
            plot_lines(
                frame,
                "n_tasks",
                "return",
                out / "num_tasks.png",
                **facets,
                references=refs,
                title=f"Return after {preset['adapt_episodes']} adaptation episodes, mean over the 11 test tasks",
                xlabel="number of meta-training tasks",
                ylabel=RETURN_LABEL,
            )
        )
    if "aoi_power" in figures:
        # Every evaluation of the short adaptations, for the paired comparison along the way.
        steps = curves[(curves["episodes"] == preset["adapt_episodes"]) & (curves["n_tasks"] == 10)]
        save("adaptation", steps[["method", "devices", "noise_dbm", "seed", "task", "lam", "episode", "return"]])
        learned = short[short["n_tasks"] == 10]
        frame = pd.concat([learned, reference.assign(seed=0)], ignore_index=True)
        frame = frame[["method", "devices", "noise_dbm", "seed", "task", "lam", "return", "aoi", "power"]]
        save("aoi_power", frame)
        panels = {"aoi": "Mean AoI (slots)", "power": "Mean transmit power (mW)"}
        long = frame.assign(power=frame["power"] * 1e3).melt(
            id_vars=["method", "devices", "noise_dbm", "seed", "task", "lam"], value_vars=list(panels), var_name="metric"
        )
        long["panel"] = long["metric"].map(panels) + ", " + long["devices"].astype(str) + " devices"
        order = [f"{name}, {devices} devices" for devices in sorted(preset["devices"]) for name in panels.values()]
        long["panel"] = pd.Categorical(long["panel"], categories=order)
        written.append(
            plot_lines(
                long,
                "lam",
                "value",
                out / "aoi_power.png",
                **{**facets, "col": "panel", "integer_x": False},
                ylabel=lambda keys: str(keys["panel"]).split(",")[0],
                dodge=8.0,
                title=f"After {preset['adapt_episodes']} adaptation episodes on each test task "
                "(points shifted sideways by up to ±28 so that equal values show)",
                xlabel="λ (weight of power in the reward)",
            )
        )
    written.append(write_tables(preset, out))
    return written


def _episodes_to_final(curve: pd.DataFrame, tolerance: float = 0.05) -> float:
    """First evaluated episode whose greedy return is within ``tolerance`` of the curve's final return."""
    final = curve["return"].iloc[-1]
    close = curve[curve["return"] >= final - tolerance * abs(final)]
    return float(close["episode"].iloc[0])


INTERVALS = (
    "Intervals: 95% percentile bootstrap (10,000 resamples) that resamples whole seeds, each with all of its tasks "
    "(one θ per seed serves every task), so the tasks are held fixed (`sb3_maml.results`). IQM: rliable's "
    "interquartile mean of the seed × task values. P(A > B): rliable's probability of improvement, the chance that a "
    "random seed of A beats a random seed of B on a task, averaged over tasks. A value without an interval comes "
    "from one deterministic run."
)


class _Tables:
    """The markdown of tables.md: summaries and paired differences, one table each."""

    def __init__(self, lines: list[str]) -> None:
        self.lines = lines

    def table(
        self,
        frame: pd.DataFrame,
        by: list[str],
        value: str,
        title: str,
        digits: int = 1,
        strata: str | None = "task",
        iqm: bool = False,
        label: str | None = None,
    ) -> None:
        summary = summarize(frame, by, value, strata=strata)
        name = label or value
        head = [*by, f"{name} (mean [95% CI])"] + ([f"{name} (IQM [95% CI])"] if iqm else []) + ["seeds", "n"]
        self.lines.extend([f"### {title}", "", "| " + " | ".join(head) + " |", "|" + " --- |" * len(head)])
        for _, row in summary.iterrows():
            cells = [str(row[column]) for column in by] + [format_ci(row, digits)]
            cells += [format_ci(row, digits, "iqm")] if iqm else []
            self.lines.append("| " + " | ".join([*cells, str(row["n_units"]), str(row["n"])]) + " |")
        self.lines.append("")

    def paired(
        self,
        frame: pd.DataFrame,
        reference: str,
        by: list[str],
        title: str,
        digits: int = 1,
        value: str = "return",
        lower_is_better: bool = False,
        arm: str = "method",
    ) -> None:
        summary = paired_difference(frame, reference, by, value, arm)
        if lower_is_better:  # the probability of improvement of a lower value: P(-x > -y)
            negated = paired_difference(frame.assign(**{value: -frame[value]}), reference, by, value, arm)
            summary[["poi", "poi_low", "poi_high"]] = negated[["poi", "poi_low", "poi_high"]]
        better = "<" if lower_is_better else ">"
        head = [arm, *by, "difference (mean [95% CI])", "difference (IQM [95% CI])"]
        head += [f"P({arm} {better} reference) [95% CI]", "seeds", "n"]
        self.lines.extend([f"### {title}", "", "| " + " | ".join(head) + " |", "|" + " --- |" * len(head)])
        for _, row in summary.iterrows():
            cells = [str(row[column]) for column in [arm, *by]]
            cells += [
                format_ci(row, digits, signed=True),
                format_ci(row, digits, "iqm", signed=True),
                format_ci(row, 2, "poi"),
            ]
            self.lines.append("| " + " | ".join([*cells, str(row["n_units"]), str(row["n"])]) + " |")
        self.lines.append("")


def write_tables(preset: dict, out: Path) -> Path:
    """The per-claim tables of docs/results.md from the figure CSVs, with intervals that resample seeds."""
    lines = [
        f"<!-- written by examples/reproduce_paper.py from the CSVs in this folder; preset: {preset} -->",
        "",
        INTERVALS,
        "",
    ]
    tables = _Tables(lines)
    setup = ["method", "devices", "noise_dbm"]
    if (out / "convergence.csv").exists():
        frame = _read_csv(out / "convergence.csv")
        speed = [
            {"method": method, "devices": devices, "noise_dbm": noise, "seed": seed, "episodes": _episodes_to_final(group)}
            for (method, devices, noise, seed), group in frame.groupby(["method", "devices", "noise_dbm", "seed"])
        ]
        every = preset["convergence_eval_every"]
        tables.table(
            pd.DataFrame(speed),
            setup,
            "episodes",
            "Claim 1: adaptation episodes until the greedy return is within 5% of its final value (λ = 300); "
            f"evaluated every {every} episodes, so each seed's value is a multiple of {every}",
            strata=None,
        )
        last = frame[frame["episode"] == frame["episode"].max()]
        tables.table(last, setup, "return", f"Claim 1: return after {int(frame['episode'].max())} episodes (λ = 300)")
        for episode in sorted({0, preset["adapt_episodes"], 100} & set(frame["episode"])):
            tables.table(frame[frame["episode"] == episode], setup, "return", f"Return after {episode} episodes (λ = 300)")
    if (out / "aoi_power.csv").exists():
        frame = _read_csv(out / "aoi_power.csv")
        episodes = preset["adapt_episodes"]
        tables.table(frame, setup, "return", f"Claim 2: return after {episodes} adaptation episodes, 11 test tasks", iqm=True)
        learned = frame[frame["method"].isin(ARM_LABELS.values())]
        for reference in (ARM_LABELS["multitask"], ARM_LABELS["random"]):
            tables.paired(
                learned,
                reference,
                ["devices", "noise_dbm"],
                f"Return after {episodes} episodes minus {reference}'s, paired by seed and task (reference: {reference})",
            )
        frame = frame.assign(power=frame["power"] * 1e3)
        tables.table(frame, setup, "aoi", f"Claim 4: mean AoI (slots) after {episodes} episodes, 11 test tasks", 2, iqm=True)
        tables.table(frame, setup, "power", f"Claim 4: mean power (mW) after {episodes} episodes, 11 test tasks", 2, iqm=True)
        for metric, label in (("aoi", "AoI (slots)"), ("power", "power (mW)")):
            tables.paired(
                frame[frame["method"].isin(ARM_LABELS.values())],
                ARM_LABELS["random"],
                ["devices", "noise_dbm"],
                f"Claim 4: {label} after {episodes} episodes minus {ARM_LABELS['random']}'s, 11 test tasks, paired by seed "
                "and task (lower is better)",
                2,
                value=metric,
                lower_is_better=True,
            )
        for metric, digits, label in (("return", 0, "return"), ("aoi", 2, "AoI (slots)"), ("power", 2, "power (mW)")):
            tables.table(frame, [*setup, "lam"], metric, f"Claim 4: {label} per λ", digits, label=label)
        tables.paired(
            learned,
            ARM_LABELS["multitask"],
            ["devices", "noise_dbm", "lam"],
            f"Return after {episodes} episodes minus multi-task DQN's per λ, paired by seed (5 pairs each)",
            0,
        )
    if (out / "adaptation.csv").exists():
        frame = _read_csv(out / "adaptation.csv")
        reference = ARM_LABELS["multitask"]
        tables.paired(
            frame,
            reference,
            ["devices", "noise_dbm", "episode"],
            f"Return minus {reference}'s after each number of adaptation episodes, 11 test tasks, paired by seed and task",
        )
    if (out / "meta_train_reward.csv").exists():
        frame = _read_csv(out / "meta_train_reward.csv")
        epochs = sorted({0, preset["meta_epochs"] // 2, preset["meta_epochs"]} & set(frame["meta_epoch"]))
        tables.table(
            frame[frame["meta_epoch"].isin(epochs)],
            [*setup, "meta_epoch"],
            "return",
            "Greedy return of θ on the 11 test tasks before adaptation, during meta-training "
            "(at meta-epoch 0 every MetaDQN arm is the random initialisation)",
        )
        # θ against its own start (the random initialisation), for the arms that start at meta-epoch 0.
        starts = set(frame.loc[frame["meta_epoch"] == 0, "method"])
        moved = frame[frame["method"].isin(starts) & frame["meta_epoch"].isin(epochs)]
        tables.paired(
            moved,
            0,
            ["method", "devices", "noise_dbm"],
            "Greedy return of θ on the 11 test tasks before adaptation minus that at meta-epoch 0 (the random "
            "initialisation), paired by seed and task",
            arm="meta_epoch",
        )
    if (out / "num_tasks.csv").exists():
        frame = _read_csv(out / "num_tasks.csv")
        tables.table(
            frame,
            [*setup, "n_tasks"],
            "return",
            f"Claim 3: return after {preset['adapt_episodes']} adaptation episodes vs the number of training tasks",
        )
        # The same arm with n tasks, paired by seed and task with the fewest tasks and with random init.
        counts = frame.assign(method=frame["method"] + ", " + frame["n_tasks"].astype(str) + " tasks")
        fewest = f"{frame['method'].iloc[0]}, {frame['n_tasks'].min()} tasks"
        tables.paired(
            counts, fewest, ["devices", "noise_dbm"], f"Claim 3: return minus that with {frame['n_tasks'].min()} tasks"
        )
        if (out / "aoi_power.csv").exists():
            random = _read_csv(out / "aoi_power.csv")
            random = random[random["method"] == ARM_LABELS["random"]]
            tables.paired(
                pd.concat([counts, random], ignore_index=True),
                ARM_LABELS["random"],
                ["devices", "noise_dbm"],
                f"Claim 3: return minus {ARM_LABELS['random']}'s, paired by seed and task",
            )
    path = out / "tables.md"
    path.write_text("\n".join(lines))
    return path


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
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="parallel worker processes")
    args = parser.parse_args()

    preset = dict(PRESETS[args.preset])
    for name in ("devices", "noise_dbm", "seeds"):
        if getattr(args, name) is not None:
            preset[name] = getattr(args, name)
    if args.arms is not None:
        preset["meta_arms"] = args.arms
    figures = tuple(args.figure)
    out: Path = args.out
    run_dir = out / "runs"
    run_dir.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    train, adapt = plan(preset, figures)
    print(f"preset {args.preset}: {preset}")
    run_training(train, run_dir, args.workers, adapt)
    _run_jobs(adapt_job, adapt, run_dir, args.workers, "adaptation")
    written = build_figures(preset, figures, train, adapt, run_dir, out)
    minutes = (time.perf_counter() - start) / 60
    print(f"done in {minutes:.1f} min; wrote:")
    for path in written:
        print(f"  {path}")


if __name__ == "__main__":
    main()
