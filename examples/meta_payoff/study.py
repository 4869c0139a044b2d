"""
The payoff study: does meta-training beat a multi-task DQN as the start of adaptation, and when?

Arms (every one adapted on each test task by the same plain SB3 ``DQN``, the family's settings,
so that only the initial weights differ):

- ``paper``: the paper's MetaDQN, its algorithm 3 (FOMAML in the paper's inner loop,
  ``inner_loop="paper"``: SGD inner steps, persistent task buffers, one meta-step per meta-epoch,
  β = α);
- ``searched``: MetaDQN with the configuration the Optuna search of ``search_meta.py`` chose on
  held-out training tasks (for both families: a multi-task warm start, then Reptile; the tests
  check that the label describes the committed winners);
- ``variant``: each of the Optuna search's variants (``search.variants``: the best trial of every
  inner loop and meta-algorithm, and the best one without a warm start), labelled by its trial
  number, in the set-ups the search ran;
- ``multitask``: a DQN trained on all training tasks at once, with the same environment steps;
- ``taskaware``: the same multi-task DQN on the task-aware env, which sees the task (the upper
  reference: what knowing the task is worth), adapted on the task-aware env;
- ``random``: the DQN's own random initialisation;
- ``specialist``: a DQN trained on one test task alone with the same environment steps and the
  family's settings, on the preset's ``specialists`` seeds and tasks: a second witness of what knowing
  the task is worth, read greedily without adaptation.

Every arm but the specialists is evaluated after k ∈ ``eval_at`` adaptation episodes on the test tasks.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym

from meta_payoff.families import FAMILIES, family_of
from sb3_maml.experiments import Study, run_key

# The arm keys are part of every cached run's key; the labels name the arms in the CSV, tables and figure.
ARMS: dict[str, str] = {
    "paper": "MetaDQN (paper's FOMAML)",
    "searched": "MetaDQN (Optuna search: multi-task θ, then Reptile)",
    "variant": "MetaDQN (Optuna search trial {trial})",
    "multitask": "multi-task DQN",
    "taskaware": "task-aware multi-task DQN (sees the task)",
    "random": "random init",
    "specialist": "specialist DQN (trained on the test task alone)",
}
TRAINED_DQN_ARMS = ("multitask", "taskaware", "specialist")

PRESETS: dict[str, dict[str, Any]] = {
    # CI's smoke test: one seed, two test tasks, tiny budgets.
    "smoke": dict(seeds=1, budget=2_400, shots=1, eval_at=[0, 1, 2], eval_episodes=1, test_tasks=2,
                  uav=dict(devices=[5], noise_dbm=[-90.0]), specialists=dict(seeds=1, tasks=dict(uav=[0], nav=[0]))),
    # docs/payoff.md: 5 seeds, the docs preset's meta-training budget (72,000 environment steps).
    # The specialists: 3 seeds on λ = 0, 500 and 1000 and on 3 of the navigation goals.
    "docs": dict(seeds=5, budget=72_000, shots=5, eval_at=[0, 1, 3, 5, 10, 30], eval_episodes=5, test_tasks=None,
                 uav=dict(devices=[5], noise_dbm=[-90.0, -100.0]),
                 specialists=dict(seeds=3, tasks=dict(uav=[0, 5, 10], nav=[0, 1, 2]))),
}  # fmt: skip
META_BATCH_SIZE = 6


def fits_searched_label(config: dict[str, Any]) -> bool:
    """Whether a search's winner is what the ``searched`` arm's label says: a multi-task warm start, then Reptile."""
    return bool(config.get("warm_start")) and config.get("meta_algorithm") == "reptile"


def arm_label(arm: str, trial: Any = None) -> str:
    """An arm's name in the tables and figure (a variant's names its search trial)."""
    return ARMS[arm].format(trial=int(trial)) if arm == "variant" else ARMS[arm]


def meta_config(arm: str, spec: dict[str, Any]) -> dict[str, Any]:
    """The MetaDQN arguments an arm adds to the family's DQN settings (the searched arm's come from its spec)."""
    if arm == "paper":
        return dict(inner_loop="paper", meta_algorithm="fomaml", inner_optimizer="sgd")
    return dict(spec["config"])


class PayoffStudy(Study):
    """What the payoff study's specs mean (see the module docstring; ``meta_payoff.families`` for the envs)."""

    def is_dqn(self, spec: dict[str, Any]) -> bool:
        return spec["arm"] in TRAINED_DQN_ARMS

    def _tasks(self, spec: dict[str, Any]) -> list[Any]:
        return family_of(spec).tasks(spec, spec["split"])

    def training_env(self, spec: dict[str, Any]) -> gym.Env:
        if spec["arm"] == "specialist":  # one test task alone
            return family_of(spec).make_env(spec, [self._tasks(spec)[spec["task"]]], False, False)
        return family_of(spec).make_env(spec, self._tasks(spec), self.is_dqn(spec), spec["arm"] == "taskaware")

    def meta_kwargs(self, spec: dict[str, Any]) -> dict[str, Any]:
        family = family_of(spec)
        settings = dict(family.dqn_settings)
        alpha = settings["learning_rate"]
        config = meta_config(spec["arm"], spec)
        warm_fraction = config.pop("warm_start", 0.0)
        kwargs = {
            **settings,
            "learning_rate": alpha,  # β = α unless the configuration says otherwise
            "inner_learning_rate": alpha,
            "meta_batch_size": min(META_BATCH_SIZE, len(self._tasks(spec))),
            "support_episodes": spec["shots"],
            "query_episodes": spec["query_episodes"],
            "seed": spec["seed"],
            "info_keywords": tuple(family.info_keywords),
            **config,
        }
        if warm_fraction:
            kwargs["warm_start_timesteps"] = round(warm_fraction * spec["total_timesteps"])
        return kwargs

    def dqn_kwargs(self, spec: dict[str, Any]) -> dict[str, Any]:
        return dict(family_of(spec).dqn_settings, seed=spec["seed"])

    def epoch_steps(self, spec: dict[str, Any]) -> int:
        family = family_of(spec)
        meta_batch = min(META_BATCH_SIZE, len(self._tasks(spec)))
        return meta_batch * (spec["shots"] + spec["query_episodes"]) * family.episode_steps

    def adaptation_envs(self, spec: dict[str, Any]) -> tuple[gym.Env, gym.Env]:
        family = family_of(spec)
        task = self._tasks(spec)[spec["task"]]
        aware = spec["arm"] == "taskaware"
        return family.make_env(spec, [task], False, aware), family.make_env(spec, [task], False, aware)

    def labels(self, spec: dict[str, Any]) -> dict[str, Any]:
        return family_of(spec).labels(self._tasks(spec)[spec["task"]])

    # Every family's info keys; each curve records those its env reports.
    info_keywords = ("aoi", "power", "distance")


def setups(preset: dict[str, Any], family: str) -> list[dict[str, Any]]:
    """The set-ups of a family in a preset (device counts and noise levels for the UAV family)."""
    if family == "uav":
        uav = preset["uav"]
        return [dict(devices=devices, noise_dbm=noise) for devices in uav["devices"] for noise in uav["noise_dbm"]]
    return [{}]


def plan(
    preset: dict[str, Any],
    families: list[str],
    searched: dict[str, dict[str, Any]] | None = None,
    variants: dict[str, dict[str, Any]] | None = None,
) -> tuple[list[dict], list[dict]]:
    """
    The training and adaptation specs of the measurement. ``searched`` maps a family to what its
    search chose (``{"config": MetaDQN settings, "shots": support episodes}``); a family without one
    has no ``searched`` arm. ``variants`` maps a family to its search's variants
    (``{"setups": [...], "variants": [{"trial", "config", "shots", ...}, ...]}``), measured in
    those set-ups only.
    """
    train: dict[str, dict] = {}
    adapt: dict[str, dict] = {}
    study = PayoffStudy()
    for family in families:
        if family not in FAMILIES:
            raise ValueError(f"families must be among {list(FAMILIES)}, got {family!r}")
        own = ("variant", "specialist")  # the variants come from the search, the specialists below
        arms = [arm for arm in ARMS if arm not in own and (arm != "searched" or (searched or {}).get(family))]
        found = (variants or {}).get(family) or {"setups": [], "variants": []}
        for setup in setups(preset, family):
            tried = found["variants"] if setup in found["setups"] else []
            for seed in range(preset["seeds"]):
                common = dict(family=family, **setup, seed=seed, learners="batched")
                for arm, variant in [(arm, None) for arm in arms] + [("variant", v) for v in tried]:
                    init = None
                    extra = {} if variant is None else {"trial": variant["trial"]}
                    if arm != "random":
                        spec = dict(common, kind="train", arm=arm, **extra, split="train", total_timesteps=preset["budget"],
                                    shots=preset["shots"], query_episodes=1, eval_episodes=preset["eval_episodes"],
                                    probe=False)  # fmt: skip
                        chosen = variant if variant is not None else (searched or {}).get(family)
                        if arm in ("searched", "variant") and chosen is not None:  # the settings the search tried
                            spec["config"] = chosen["config"]
                            spec["shots"] = chosen["shots"]
                        train[run_key(spec)] = spec
                        init = f"{run_key(spec)}.pt"
                    n_test = len(study._tasks(dict(common, split="test")))
                    for task in range(min(n_test, preset["test_tasks"] or n_test)):
                        spec = dict(common, kind="adapt", arm=arm, **extra, split="test", task=task, init=init,
                                    episodes=max(preset["eval_at"]), eval_at=list(preset["eval_at"]),
                                    eval_episodes=preset["eval_episodes"])  # fmt: skip
                        adapt[run_key(spec)] = spec
            for spec in specialist_specs(preset, family, setup):
                (train if spec["kind"] == "train" else adapt)[run_key(spec)] = spec
    return list(train.values()), list(adapt.values())


def specialist_specs(preset: dict[str, Any], family: str, setup: dict[str, Any]) -> list[dict[str, Any]]:
    """
    The specialists of a set-up: for each of the preset's ``specialists`` seeds and test tasks, a DQN
    trained on that task alone with the measurement's budget, and its greedy evaluation (``eval_at=[0]``).
    """
    chosen = preset["specialists"]
    specs = []
    for seed in range(chosen["seeds"]):
        for task in chosen["tasks"][family]:
            common = dict(family=family, **setup, seed=seed, learners="batched", split="test", task=task)
            spec = dict(common, kind="train", arm="specialist", total_timesteps=preset["budget"], shots=preset["shots"],
                        query_episodes=1, eval_episodes=preset["eval_episodes"], probe=False)  # fmt: skip
            specs += [spec, dict(common, kind="adapt", arm="specialist", init=f"{run_key(spec)}.pt", episodes=1,
                                 eval_at=[0], eval_episodes=preset["eval_episodes"])]  # fmt: skip
    return specs
