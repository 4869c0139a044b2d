"""
The payoff map: where, over task diversity and shots, does meta-learning pay off for DQN?

The family is point navigation with a diversity knob (``families.GoalFamily``): goals uniform in
``[-r, r]²`` for a goal range ``r`` from "every goal near the start" to "goals far apart". At every
diversity each arm trains on the 40 training goals of that range with the same environment steps,
and a plain SB3 ``DQN`` with the family's settings adapts it on each of the 10 test goals; its
greedy return is measured after k = 0, 1, 2, 5, 10 and 30 adaptation episodes.

Arms (``ARMS``):

- ``fomaml``: MetaDQN with FOMAML from random weights;
- ``reptile``: MetaDQN from a multi-task warm start, then Reptile (the shape of the Optuna search's
  winner on navigation, ``search_meta.py``);
- ``head``: the ``reptile`` arm's θ, adapted with its body frozen (``adapt_layers="head"``);
- ``multitask``: a DQN trained on all training goals at once;
- ``taskaware``: the same on the task-aware env, which sees the goal: the headroom, what knowing the
  task is worth;
- ``random``: the DQN's own random initialisation.

Fair settings (``search_plan``, ``choose``): every arm that trains (``SEARCHED``) gets the same number
of settings, trial 0 its defaults (``DEFAULTS``) and the others drawn at random from its space
(``SPACES``) by a fixed stream, each trained on the ``fit`` goals of the middle diversity with
``search_seeds`` seeds and scored by its mean greedy return over every k on the held-out
``validation`` goals; the test goals are never used. The best settings are then fixed across
diversities. At the extreme diversities a small re-search (the middle's choice and ``re_trials``
fresh draws) picks again; where it picks other settings, the arm is measured with those too
(``choice="re-searched"``), so that the report can say whether a verdict hinges on the choice.
The ``head`` arm is the ``reptile`` arm's θ and has no settings of its own; ``random`` has none.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pandas as pd

from meta_payoff.study import PayoffStudy
from sb3_maml.experiments import RunCache, run_key

FAMILY = "goals"

# Arm key -> label; the keys are part of every cached run's key.
ARMS: dict[str, str] = {
    "fomaml": "MetaDQN (FOMAML from random weights)",
    "reptile": "MetaDQN (multi-task θ, then Reptile)",
    "head": "MetaDQN (multi-task θ, then Reptile), head-only adaptation",
    "multitask": "multi-task DQN",
    "taskaware": "task-aware multi-task DQN (sees the goal)",
    "random": "random init",
}
META_ARMS = ("fomaml", "reptile", "head")
SEARCHED = ("fomaml", "reptile", "multitask", "taskaware")
DQN_ARMS = ("multitask", "taskaware")
# The arms a re-searched choice adds, and the choice that made an arm's θ (the head arm uses reptile's).
TRAINED_BY = {"fomaml": "fomaml", "reptile": "reptile", "head": "reptile", "multitask": "multitask", "taskaware": "taskaware"}

# The epoch unit of a multi-task DQN run's log (it has no meta-epochs): 6 tasks x (5 + 1) episodes.
DQN_LOG_SHOTS = 5

PRESETS: dict[str, dict[str, Any]] = {
    # CI's smoke test: two diversities (the middle, and one extreme), one seed, one trial per arm and one
    # fresh draw at the extreme, tiny budgets.
    "smoke": dict(diversities=[0.5, 1.0], middle=0.5, seeds=1, search_seeds=1, budget=1_200, trials=1, re_trials=1,
                  eval_at=[0, 1, 2], eval_episodes=1, test_tasks=2, validation_tasks=2, shots=[1]),
    # docs/payoff/map: 5 diversities, 5 seeds, 36,000 environment steps per arm, 6 settings per arm
    # at the middle diversity (2 seeds each) and 3 at each extreme.
    "docs": dict(diversities=[0.1, 0.25, 0.5, 1.0, 2.0], middle=0.5, seeds=5, search_seeds=2, budget=36_000, trials=6,
                 re_trials=2, eval_at=[0, 1, 2, 5, 10, 30], eval_episodes=1, test_tasks=None, validation_tasks=None,
                 shots=[1, 2, 5]),
}  # fmt: skip

# Trial 0 of each arm: the family's DQN settings, and for MetaDQN the search_meta.py winner's shape.
DEFAULTS: dict[str, tuple[dict[str, Any], int]] = {
    "fomaml": (dict(meta_algorithm="fomaml", learning_rate=1e-3, meta_gradient_steps=1), 1),
    "reptile": (dict(meta_algorithm="reptile", learning_rate=7e-4, meta_gradient_steps=4, query_batch_size=64,
                     warm_start=0.5), 2),
    "multitask": (dict(learning_rate=1e-3, learning_starts=64), DQN_LOG_SHOTS),
    "taskaware": (dict(learning_rate=1e-3, learning_starts=64), DQN_LOG_SHOTS),
}  # fmt: skip

# What a draw picks from, per arm: (name, kind, values): "log" draws log-uniformly in [low, high]
# (rounded to 2 significant digits), "choice" one of the values.
SPACES: dict[str, list[tuple[str, str, tuple[Any, ...]]]] = {
    "fomaml": [("learning_rate", "log", (1e-5, 1e-2)), ("meta_gradient_steps", "choice", (1, 4, 16)),
               ("shots", "choice", None)],
    "reptile": [("learning_rate", "log", (1e-5, 1e-2)), ("meta_gradient_steps", "choice", (1, 4, 16)),
                ("warm_start", "choice", (0.25, 0.5, 0.75)), ("shots", "choice", None)],
    "multitask": [("learning_rate", "log", (1e-4, 1e-2)), ("learning_starts", "choice", (64, 1_000, 5_000))],
    "taskaware": [("learning_rate", "log", (1e-4, 1e-2)), ("learning_starts", "choice", (64, 1_000, 5_000))],
}  # fmt: skip
SEARCH_SEED = 2017


def check_preset(preset: dict[str, Any]) -> None:
    """Refuse a preset whose middle diversity is not one of its diversities."""
    if preset["middle"] not in preset["diversities"]:
        raise ValueError(f"middle must be one of diversities {preset['diversities']}, got {preset['middle']!r}")


def extremes(preset: dict[str, Any]) -> list[float]:
    """The diversities of the re-search: the smallest and the largest, where they are not the middle."""
    ends = sorted({min(preset["diversities"]), max(preset["diversities"])})
    return [r for r in ends if r != preset["middle"]]


def draw(arm: str, index: int, stream: int, preset: dict[str, Any]) -> tuple[dict[str, Any], int]:
    """Trial ``index`` of an arm's search in stream ``stream`` (0: the middle; 1, 2: the extremes)."""
    if index == 0 and stream == 0:
        config, shots = DEFAULTS[arm]
        return dict(config), int(shots if arm in DQN_ARMS else min(shots, max(preset["shots"])))
    rng = np.random.default_rng([SEARCH_SEED, SEARCHED.index(arm), stream, index])
    config: dict[str, Any] = {} if arm in DQN_ARMS else {"meta_algorithm": "fomaml" if arm == "fomaml" else "reptile"}
    shots = DQN_LOG_SHOTS
    for name, kind, values in SPACES[arm]:
        if name == "shots":
            shots = int(rng.choice(preset["shots"]))
        elif kind == "log":
            low, high = values
            value = float(math.exp(rng.uniform(math.log(low), math.log(high))))
            config[name] = float(f"{value:.2g}")
        else:
            picked = values[int(rng.integers(len(values)))]
            config[name] = picked.item() if isinstance(picked, np.generic) else picked
    if config.get("meta_gradient_steps", 1) > 1:
        config["query_batch_size"] = 64  # each meta-step on its own minibatch of query transitions
    return config, shots


class MapStudy(PayoffStudy):
    """The payoff study's specs on the ``goals`` family; a multi-task DQN run trains with its ``config``."""

    def dqn_kwargs(self, spec: dict[str, Any]) -> dict[str, Any]:
        settings = super().dqn_kwargs(spec)
        if spec["kind"] == "train":  # the multi-task DQN's pre-training, with its searched settings
            settings.update(spec.get("config") or {})
        return settings


def _train_spec(preset: dict[str, Any], r: float, seed: int, arm: str, config: dict[str, Any], shots: int,
                split: str, **extra: Any) -> dict[str, Any]:  # fmt: skip
    return dict(family=FAMILY, goal_range=r, seed=seed, learners="batched", kind="train", arm=arm, **extra, config=config,
                split=split, total_timesteps=preset["budget"], shots=shots, query_episodes=1,
                eval_episodes=preset["eval_episodes"], probe=False)  # fmt: skip


def _adapt_spec(preset: dict[str, Any], r: float, seed: int, arm: str, split: str, task: int, init: str | None,
                **extra: Any) -> dict[str, Any]:  # fmt: skip
    spec = dict(family=FAMILY, goal_range=r, seed=seed, learners="batched", kind="adapt", arm=arm, **extra, split=split,
                task=task, init=init, episodes=max(preset["eval_at"]), eval_at=list(preset["eval_at"]),
                eval_episodes=preset["eval_episodes"])  # fmt: skip
    if arm == "head":
        spec["adapt_layers"] = "head"
    return spec


def _n_tasks(preset: dict[str, Any], r: float, split: str) -> int:
    n = len(MapStudy()._tasks(dict(family=FAMILY, goal_range=r, split=split)))
    limit = preset["test_tasks"] if split == "test" else preset["validation_tasks"]
    return min(n, limit or n)


def trial_specs(
    preset: dict[str, Any], arm: str, r: float, config: dict[str, Any], shots: int
) -> tuple[list[dict], list[dict]]:
    """A search trial: its training runs on the ``fit`` goals (one per search seed) and their validation adaptations."""
    train, adapt = [], []
    for seed in range(preset["search_seeds"]):
        spec = _train_spec(preset, r, seed, arm, config, shots, "fit")
        train.append(spec)
        for task in range(_n_tasks(preset, r, "validation")):
            adapt.append(_adapt_spec(preset, r, seed, arm, "validation", task, f"{run_key(spec)}.pt"))
    return train, adapt


def search_plan(
    preset: dict[str, Any], r: float, chosen: dict[str, tuple[dict[str, Any], int]] | None = None
) -> dict[str, list[dict[str, Any]]]:
    """
    Every arm's trials at diversity ``r``: at the middle (``chosen`` None) ``trials`` of them, trial 0
    the arm's defaults; at an extreme the middle's choice (``chosen``) and ``re_trials`` fresh draws.
    Each trial is ``{"arm", "trial", "config", "shots", "train", "adapt"}``.
    """
    stream = 0 if chosen is None else 1 + extremes(preset).index(r)
    plans: dict[str, list[dict[str, Any]]] = {}
    for arm in SEARCHED:
        if chosen is None:
            settings = [draw(arm, index, 0, preset) for index in range(preset["trials"])]
        else:
            settings = [chosen[arm], *(draw(arm, index, stream, preset) for index in range(1, 1 + preset["re_trials"]))]
        trials = []
        for index, (config, shots) in enumerate(settings):
            train, adapt = trial_specs(preset, arm, r, config, shots)
            trials.append(dict(arm=arm, trial=index, config=config, shots=shots, train=train, adapt=adapt))
        plans[arm] = trials
    return plans


def score(trial: dict[str, Any], cache: RunCache) -> float:
    """A trial's validation score: its mean greedy return over every k, validation goal and seed."""
    curves = cache.load(trial["adapt"], columns=("seed", "task"))
    if len(curves) == 0 or curves.groupby(["seed", "task"]).ngroups < len(trial["adapt"]):
        raise ValueError(f"{trial['arm']} trial {trial['trial']}: not every validation run is in the cache")
    return float(curves["return"].mean())


def choose(plans: dict[str, list[dict[str, Any]]], cache: RunCache) -> tuple[dict[str, tuple[dict, int]], list[dict]]:
    """The best trial's settings per arm (ties: the lower trial number), and one row per trial for the report."""
    chosen, rows = {}, []
    for arm, trials in plans.items():
        scores = [score(trial, cache) for trial in trials]
        best = int(np.argmax(scores))
        chosen[arm] = (trials[best]["config"], trials[best]["shots"])
        for trial, value in zip(trials, scores, strict=True):
            rows.append(dict(arm=arm, trial=trial["trial"], shots=trial["shots"], score=value, chosen=trial is trials[best],
                             **{f"config_{k}": v for k, v in sorted(trial["config"].items())}))  # fmt: skip
    return chosen, rows


def measurement_plan(
    preset: dict[str, Any], chosen: dict[str, tuple[dict, int]], re_searched: dict[float, dict[str, tuple[dict, int]]]
) -> tuple[list[dict], list[dict]]:
    """
    The measurement: at every diversity every arm with the middle's choice (``chosen``), and at an
    extreme also the arms whose re-search (``re_searched[r]``) chose other settings, as
    ``choice="re-searched"`` (the head arm with the ``reptile`` arm's re-searched θ).
    """
    train: dict[str, dict] = {}
    adapt: dict[str, dict] = {}
    for r in preset["diversities"]:
        variants: list[tuple[dict[str, tuple[dict, int]], dict[str, Any], tuple[str, ...]]] = [(chosen, {}, tuple(ARMS))]
        if r in re_searched:
            changed = tuple(
                arm for arm in ARMS if arm in TRAINED_BY and re_searched[r][TRAINED_BY[arm]] != chosen[TRAINED_BY[arm]]
            )
            if changed:
                variants.append((re_searched[r], {"choice": "re-searched"}, changed))
        for settings, extra, arms in variants:
            for seed in range(preset["seeds"]):
                inits: dict[str, str] = {}
                for arm in sorted({TRAINED_BY[arm] for arm in arms if arm in TRAINED_BY}):
                    config, shots = settings[arm]
                    spec = _train_spec(preset, r, seed, arm, config, shots, "train", **extra)
                    train[run_key(spec)] = spec
                    inits[arm] = f"{run_key(spec)}.pt"
                for arm in arms:
                    init = inits[TRAINED_BY[arm]] if arm in TRAINED_BY else None
                    for task in range(_n_tasks(preset, r, "test")):
                        spec = _adapt_spec(preset, r, seed, arm, "test", task, init, **extra)
                        adapt[run_key(spec)] = spec
    return list(train.values()), list(adapt.values())


def all_specs(plans: dict[str, list[dict[str, Any]]]) -> tuple[list[dict], list[dict]]:
    """The training and adaptation specs of a search plan, each once."""
    train = {run_key(spec): spec for trials in plans.values() for trial in trials for spec in trial["train"]}
    adapt = {run_key(spec): spec for trials in plans.values() for trial in trials for spec in trial["adapt"]}
    return list(train.values()), list(adapt.values())


def search_table(rows: list[dict[str, Any]]) -> pd.DataFrame:
    """Every trial as a row (``choose``'s rows with their ``goal_range``), whole-number settings kept whole."""
    columns = ["goal_range", "arm", "trial", "shots", "score", "chosen"]
    table = pd.DataFrame(rows)
    table = table[columns + sorted(set(table.columns) - set(columns))]
    for name in table.columns:  # a setting one arm lacks is NaN there, which would make the others floats
        values = table[name].dropna()
        if name.startswith("config_") and all(isinstance(v, (int, float)) and float(v).is_integer() for v in values):
            table[name] = table[name].astype("Int64")
    return table
