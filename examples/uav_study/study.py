"""
The paper's study (Sarathchandra et al., section IV): its arms, presets, run specs and envs.

``plan(preset, figures)`` lists the training and adaptation specs the selected figures need;
``UavStudy`` says what they mean (``sb3_maml.experiments.Study``); ``run`` runs them with the
library's job graph and writes the figures and tables (``uav_study.report``).

Arms: MetaDQN (the paper's MetaDQN, FOMAML at the paper's settings; FOMAML with Adam inner steps;
Reptile; the setting that the grid search of ``search_hyperparams.py`` chose on held-out training
tasks, arm ``searched``; and, for the budget figure, the one that the Optuna search of
``search_meta.py`` chose, arm ``payoff_searched``), a multi-task pre-trained DQN with the same number
of environment steps as one meta-training run, and a random initialisation; every learned arm is
then adapted on each test task with the same plain SB3 ``DQN`` arguments, so only the initial
weights differ. The max-age-first and round-robin policies are reference lines. The arm keys are
part of every cached run's key; the labels (``ARM_LABELS``) name the arms in the CSVs, figures and
tables.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import pandas as pd
import torch as th

from paper_settings import ALPHA, BETA, DQN_SETTINGS, META_BATCH_SIZE
from sb3_maml.evaluation import evaluate_greedy
from sb3_maml.experiments import Backend, Study, run_key, run_study
from sb3_maml.experiments import with_warm_start as split_budget
from sb3_maml.results import LINE_STYLES
from uav_aoi_env import MaxAgeFirstPolicy, RoundRobinPolicy, UavAoIEnv, paper_tasks

FIGURES = ("meta_loss", "meta_train_reward", "convergence", "num_tasks", "aoi_power", "budget")
# The paper's meta-training budget in environment steps: 500 meta-epochs of 6 tasks × (50 + 5) episodes of 100 steps.
PAPER_STEPS = 500 * 6 * (50 + 5) * 100
# Where search_meta.py (the payoff study's Optuna search) writes the UAV family's winner: the budget figure's
# payoff_searched arm.
PAYOFF_SEARCH = Path(__file__).resolve().parents[2] / "docs" / "payoff" / "search" / "uav_best.json"
CONVERGENCE_LAMBDA = 300.0
# The learned arms. The MetaDQN arms override the meta-training arguments only; every arm is adapted
# with the same DQN arguments (DQN_SETTINGS, learning rate α).
ARMS: dict[str, dict[str, Any]] = {
    # The paper's MetaDQN: its algorithm 3 as given, the paper's inner loop with SGD inner steps at α and
    # an Adam meta optimizer at β (table II).
    "fomaml": dict(label="MetaDQN (paper's FOMAML)", meta=dict(meta_algorithm="fomaml")),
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
    # What the grid search of examples/search_hyperparams.py chose on held-out training tasks
    # (docs/search/best.json; the tests check that the two agree): θ pre-trained as a multi-task DQN for
    # half of the environment steps, then FOMAML with SGD inner steps and β = 1e-3 for the other half.
    "searched": dict(
        label="MetaDQN (grid search: multi-task θ, then FOMAML β=1e-3)",
        meta=dict(meta_algorithm="fomaml", inner_optimizer="sgd", learning_rate=1e-3),
        warm_start=0.5,
    ),
    "multitask": dict(label="multi-task DQN"),
    "random": dict(label="random init"),
    # The budget figure's MetaDQN from the Optuna search of examples/search_meta.py (PAYOFF_SEARCH, which
    # its specs carry as ``config``; the tests check that the label describes it): θ pre-trained as a
    # multi-task DQN for half of the steps, then Reptile in MetaDQN's adaptation inner loop.
    "payoff_searched": dict(label="MetaDQN (Optuna search: multi-task θ, then Reptile)"),
}
ARM_LABELS = {arm: spec["label"] for arm, spec in ARMS.items()}
# Names that ``reproduce_paper.py --arms`` also takes for a MetaDQN arm, each mapped to the arm's key.
ARM_ALIASES = {"paper_fomaml": "fomaml", "grid_search": "searched"}
META_ARMS = tuple(arm for arm in ARMS if arm not in ("multitask", "random", "payoff_searched"))


def arm_keys(names: list[str]) -> list[str]:
    """The arm keys of MetaDQN arm names or their aliases (``ARM_ALIASES``), in order, each once."""
    keys: list[str] = []
    for name in names:
        key = ARM_ALIASES.get(name, name)
        if key not in META_ARMS:
            raise ValueError(f"arms must be among {[*META_ARMS, *ARM_ALIASES]}, got {name!r}")
        if key not in keys:
            keys.append(key)
    return keys


PALETTE = {
    **dict(
        zip(ARM_LABELS.values(), ["#1f77b4", "#17becf", "#ff7f0e", "#9467bd", "#2ca02c", "#d62728", "#e377c2"], strict=True)
    ),
    "max-age-first": "#7f7f7f",
    "round-robin": "#bcbd22",
}
# Dashes and markers as well as colours, so that lines lying on each other can be told apart.
STYLES: dict[str, dict[str, Any]] = dict(
    zip([*ARM_LABELS.values(), "max-age-first", "round-robin"], LINE_STYLES * 2, strict=False)
)

# ``learners``: "batched" (every DQN run of a stage in lockstep, the default) or "sb3" (lone SB3 runs one
# after another, how the studies were run before the batched learners; their cache keys are unchanged).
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
    # The budget figure (``--figure budget``): the return after 30 adaptation episodes against the
    # meta-training steps, at about 1/230, 1/23, 1/5 and 1/1 of the paper's (PAPER_STEPS), with the
    # seeds of each point; the docs preset's meta-epoch (6 tasks × (5 + 1) episodes) at every budget.
    "budget": dict(
        devices=[5], noise_dbm=[-90.0], seeds=3, meta_epochs=20, shots=[5], query_episodes=1,
        adapt_episodes=30, adapt_eval_every=10, convergence_episodes=30, convergence_eval_every=10,
        eval_episodes=5, num_tasks=[10], checkpoint_every=None, meta_arms=["fomaml"],
        budget_steps=[72_000, 720_000, 3_300_000, PAPER_STEPS], budget_seeds=[3, 3, 3, 2],
        budget_arms=["fomaml", "payoff_searched", "multitask"], figures=["budget"],
    ),
    # CI's smoke test of the same code: one seed, tiny budgets.
    "smoke": dict(
        devices=[5], noise_dbm=[-90.0], seeds=1, meta_epochs=2, shots=[1, 2], query_episodes=1,
        adapt_episodes=2, adapt_eval_every=1, convergence_episodes=2, convergence_eval_every=1,
        eval_episodes=1, num_tasks=[2, 10],
        checkpoint_every=1, meta_arms=["fomaml", "reptile", "searched"],
        budget_steps=[1_200, 2_400], budget_seeds=[1, 1], budget_arms=["fomaml", "payoff_searched", "multitask"],
    ),
}  # fmt: skip


LEARNERS = ("batched", "sb3")


def preset_figures(preset: dict[str, Any]) -> list[str]:
    """The figures a preset makes by default: its ``figures``, or every figure it has the settings of."""
    return list(preset.get("figures") or [name for name in FIGURES if name != "budget" or "budget_steps" in preset])


def learners_field(preset: dict[str, Any]) -> dict[str, str]:
    """The spec field of the preset's learners: ``{"learners": "batched"}``, or none for lone SB3 runs (old keys)."""
    learners = preset.get("learners", "batched")
    if learners not in LEARNERS:
        raise ValueError(f"learners must be one of {list(LEARNERS)}, got {learners!r}")
    return {"learners": "batched"} if learners == "batched" else {}


def arm_config(spec: dict[str, Any]) -> dict[str, Any]:
    """An arm's settings: a named arm of ``ARMS``, or the ``config`` a hyperparameter search put in the spec."""
    return spec["config"] if "config" in spec else ARMS[spec["arm"]]


def train_tasks(spec: dict[str, Any]) -> list:
    """The training tasks of a run: ``train_tasks`` (indices into the training split) or the first ``n_tasks``."""
    tasks = paper_tasks(spec["devices"], "train")
    return [tasks[index] for index in spec.get("train_tasks", range(spec["n_tasks"]))]


def epoch_steps(spec: dict[str, Any]) -> int:
    """Environment steps of one meta-epoch: a meta-batch of tasks × (support + query) episodes of 100 steps."""
    meta_batch = min(META_BATCH_SIZE, len(train_tasks(spec)))
    return meta_batch * (spec["shots"] + spec["query_episodes"]) * 100


def with_warm_start(spec: dict[str, Any], fraction: float) -> tuple[dict[str, Any], dict[str, Any]]:
    """``sb3_maml.experiments.with_warm_start`` with this study's meta-epoch length."""
    return split_budget(spec, fraction, epoch_steps(spec))


def _meta_settings(study: Study, spec: dict[str, Any]) -> dict[str, Any]:
    """An arm's MetaDQN settings; a searched ``warm_start`` fraction becomes ``warm_start_timesteps``."""
    meta = dict(arm_config(spec)["meta"])
    fraction = meta.pop("warm_start", 0.0)
    if fraction:
        meta["warm_start_timesteps"] = round(fraction * study.training_steps(spec))
    return meta


def payoff_searched() -> dict[str, Any] | None:
    """What the payoff study's search chose for the UAV family (``{"config", "shots"}``), or None before it ran."""
    if not PAYOFF_SEARCH.exists():
        return None
    return json.loads(PAYOFF_SEARCH.read_text())


class UavStudy(Study):
    """
    What this study's specs mean. Optional spec keys besides the library's: ``train_tasks`` (indices
    into the training split, else the first ``n_tasks``), ``split`` (the task split an adaptation run
    draws its ``task`` from: ``"test"``, or ``"train"`` for a search's held-out training tasks),
    ``config`` (a search's arm settings in place of a named arm of ``ARMS``).
    """

    info_keywords = ("aoi", "power")

    def is_dqn(self, spec: dict[str, Any]) -> bool:
        return spec["arm"] == "multitask"

    def training_env(self, spec: dict[str, Any]) -> gym.Env:
        return UavAoIEnv(
            num_devices=spec["devices"], tasks=train_tasks(spec), noise_dbm=spec["noise_dbm"], resample_tasks=self.is_dqn(spec)
        )

    def meta_kwargs(self, spec: dict[str, Any]) -> dict[str, Any]:
        return dict(
            meta_batch_size=min(META_BATCH_SIZE, len(train_tasks(spec))),
            support_episodes=spec["shots"],
            query_episodes=spec["query_episodes"],
            seed=spec["seed"],
            # The reproduction's arms are algorithm 3 (the paper's inner loop) unless an arm says otherwise.
            **{
                **DQN_SETTINGS,
                "learning_rate": BETA,
                "inner_learning_rate": ALPHA,
                "inner_loop": "paper",
                **_meta_settings(self, spec),
            },
        )

    def dqn_kwargs(self, spec: dict[str, Any]) -> dict[str, Any]:
        """The DQN arguments of every adaptation and of the multi-task baseline (learning rate α)."""
        return dict(DQN_SETTINGS, seed=spec["seed"])

    def epoch_steps(self, spec: dict[str, Any]) -> int:
        return epoch_steps(spec)

    def _task(self, spec: dict[str, Any]) -> Any:
        # A hyperparameter search adapts on held-out training tasks (``split="train"``), never on test tasks.
        return paper_tasks(spec["devices"], spec.get("split", "test"))[spec["task"]]

    def adaptation_envs(self, spec: dict[str, Any]) -> tuple[gym.Env, gym.Env]:
        task = self._task(spec)
        return tuple(UavAoIEnv(num_devices=spec["devices"], tasks=[task], noise_dbm=spec["noise_dbm"]) for _ in range(2))  # type: ignore[return-value]

    def labels(self, spec: dict[str, Any]) -> dict[str, Any]:
        return {"lam": self._task(spec).lam}

    def probe_envs(self, spec: dict[str, Any]) -> list[tuple[dict[str, Any], gym.Env]]:
        """θ's checkpoints are evaluated on every test task."""
        devices, noise = spec["devices"], spec["noise_dbm"]
        return [
            ({"task": index, "lam": task.lam}, UavAoIEnv(num_devices=devices, tasks=[task], noise_dbm=noise))
            for index, task in enumerate(paper_tasks(devices, "test"))
        ]


def plan(preset: dict[str, Any], figures: tuple[str, ...]) -> tuple[list[dict], list[dict]]:
    """The training runs and adaptation runs the selected figures need (deduplicated)."""
    train: dict[str, dict] = {}
    adapt: dict[str, dict] = {}
    seeds = (
        max(preset["seeds"], *preset["budget_seeds"]) if "budget" in figures and "budget_seeds" in preset else preset["seeds"]
    )
    for devices in preset["devices"]:
        for noise in preset["noise_dbm"]:
            for seed in range(seeds):
                _plan_seed(preset, figures if seed < preset["seeds"] else ("budget",), devices, noise, seed, train, adapt)
    return list(train.values()), list(adapt.values())


class _Plan:
    """Collects the (deduplicated) run specs of one device count, noise level and seed."""

    def __init__(self, preset: dict, devices: int, noise: float, seed: int, train: dict, adapt: dict) -> None:
        self.preset, self.train, self.adapt = preset, train, adapt
        self.common = dict(devices=devices, noise_dbm=noise, seed=seed, **learners_field(preset))

    def training(self, arm: str, shots: int | None = None, n_tasks: int = 10) -> dict:
        preset = self.preset
        spec = dict(
            kind="train", arm=arm, **self.common, shots=preset["shots"][0] if shots is None else shots, n_tasks=n_tasks,
            meta_epochs=preset["meta_epochs"], query_episodes=preset["query_episodes"],
            checkpoint_every=preset["checkpoint_every"], eval_episodes=preset["eval_episodes"],
        )  # fmt: skip
        if ARMS[arm].get("warm_start"):
            pre, spec = with_warm_start(spec, ARMS[arm]["warm_start"])
            self.train[run_key(pre)] = pre
        self.train[run_key(spec)] = spec
        return spec

    def adaptation(self, arm: str, init: dict | None, tasks: list[int], long: bool = False, n_tasks: int = 10) -> None:
        prefix = "convergence" if long else "adapt"
        for task in tasks:
            spec = dict(
                kind="adapt", arm=arm, **self.common, task=task, n_tasks=n_tasks,
                init=None if init is None else f"{run_key(init)}.pt", episodes=self.preset[f"{prefix}_episodes"],
                eval_every=self.preset[f"{prefix}_eval_every"], eval_episodes=self.preset["eval_episodes"],
            )  # fmt: skip
            self.adapt[run_key(spec)] = spec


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
    if "budget" in figures:
        _plan_budget(plan, all_tasks)


def _plan_budget(plan: _Plan, tasks: list[int]) -> None:
    """The budget figure's runs of one seed: every arm at every budget that has this seed, then random init."""
    preset, seed = plan.preset, plan.common["seed"]
    if "budget_steps" not in preset:
        raise ValueError("figure 'budget' needs a preset with budget_steps (the 'budget' or 'smoke' preset)")
    searched = payoff_searched()
    for steps, seeds in zip(preset["budget_steps"], preset["budget_seeds"], strict=True):
        if seed >= seeds:
            continue
        for arm in preset["budget_arms"]:
            if arm == "payoff_searched" and searched is None:
                continue  # ``run`` says so
            spec = dict(
                kind="train", arm=arm, **plan.common, shots=preset["shots"][0], n_tasks=10, total_timesteps=int(steps),
                query_episodes=preset["query_episodes"], eval_episodes=preset["eval_episodes"], probe=False, figure="budget",
            )  # fmt: skip
            if arm == "payoff_searched":
                assert searched is not None
                spec.update(config={"meta": searched["config"]}, shots=int(searched["shots"]))
            plan.train[run_key(spec)] = spec
            plan.adaptation(arm, spec, tasks)
    plan.adaptation("random", None, tasks)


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


def run(
    preset: dict[str, Any],
    figures: tuple[str, ...],
    out: Path,
    backend: Backend,
    workers: int,
    name: str = "",
    resume_every: int | None = None,
) -> list[Path]:
    """
    Run what the figures need (skipping cached runs), then write the figures and tables into ``out``.
    ``resume_every``: meta-epochs between the resume checkpoints of the training runs (None: none).
    """
    from uav_study.report import build_figures

    run_dir = out / "runs"
    run_dir.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    train, adapt = plan(preset, figures)
    print(f"preset {name}: {preset}")
    if "budget" in figures and "payoff_searched" in preset.get("budget_arms", ()) and payoff_searched() is None:
        print(f"budget: no searched configuration at {PAYOFF_SEARCH} (examples/search_meta.py writes it); without that arm")
    study = UavStudy()
    study.resume_every = resume_every
    run_study(study, train, adapt, run_dir, backend, workers=workers)
    written = build_figures(preset, figures, train, adapt, run_dir, out)
    minutes = (time.perf_counter() - start) / 60
    print(f"done in {minutes:.1f} min; wrote:")
    for path in written:
        print(f"  {path}")
    return written
