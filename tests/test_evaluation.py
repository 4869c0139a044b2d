"""The evaluation protocol: adaptation curves, greedy evaluation, bootstrap intervals and figures (more in test_results.py)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch as th

from sb3_maml import MetaDQN, make_dqn
from sb3_maml.evaluation import AdaptationCurveCallback, adaptation_curve, evaluate_greedy
from sb3_maml.results import bootstrap_ci, plot_lines
from tests.toy_envs import ChainGoalEnv
from uav_aoi_env import MaxAgeFirstPolicy, UavAoIEnv, paper_tasks

DQN_KWARGS = dict(policy="MlpPolicy", learning_starts=0, batch_size=8, train_freq=1, policy_kwargs=dict(net_arch=[16]), seed=0)


def test_evaluate_greedy_on_a_baseline() -> None:
    env = UavAoIEnv(num_devices=5, tasks=paper_tasks(5, "test"))
    result = evaluate_greedy(MaxAgeFirstPolicy(env, seed=0), env, n_episodes=3, seed=0)
    assert set(result) == {"return", "aoi", "power"}
    assert 2.5 < result["aoi"] < 3.0  # (D + 1) / 2 after the warm-up steps
    again = evaluate_greedy(MaxAgeFirstPolicy(env, seed=0), env, n_episodes=3, seed=0)
    assert again == result


def test_adaptation_curve_rows_and_budget() -> None:
    model = make_dqn(ChainGoalEnv(), DQN_KWARGS)
    curve = adaptation_curve(model, ChainGoalEnv(), n_episodes=7, eval_every=3, eval_episodes=2)
    assert list(curve["episode"]) == [0, 3, 6, 7]  # before training, every 3 episodes, and at the end
    assert list(curve["timesteps"]) == [0, 15, 30, 35]
    assert model.num_timesteps == 35  # evaluation episodes are not counted as shots
    assert {"return", "episode", "timesteps"} <= set(curve.columns)


def test_make_dqn_initial_weights() -> None:
    meta = MetaDQN("MlpPolicy", ChainGoalEnv(), meta_batch_size=2, policy_kwargs=dict(net_arch=[16]))
    weights = meta.q_net.state_dict()
    model = make_dqn(ChainGoalEnv(), meta.adaptation_kwargs(), weights)
    for key, value in weights.items():
        assert th.equal(model.q_net.state_dict()[key], value)
        assert th.equal(model.q_net_target.state_dict()[key], value)
    with pytest.raises(ValueError, match="policy"):
        make_dqn(ChainGoalEnv(), {"learning_rate": 1e-3})
    with pytest.raises(ValueError, match="initial_weights"):
        make_dqn(ChainGoalEnv(), {**DQN_KWARGS, "policy_kwargs": dict(net_arch=[4])}, weights)
    with pytest.raises(ValueError, match="eval_every"):
        AdaptationCurveCallback(ChainGoalEnv(), eval_every=0)


def test_bootstrap_ci_of_independent_values() -> None:
    values = np.random.default_rng(0).normal(10.0, 2.0, size=400)
    low, high = bootstrap_ci(values, seed=1)
    assert low < values.mean() < high
    # The width of a 95% interval of the mean is about 2 * 1.96 * sigma / sqrt(n).
    assert high - low == pytest.approx(2 * 1.96 * values.std() / np.sqrt(values.size), rel=0.1)
    assert bootstrap_ci([3.0]) == (3.0, 3.0)
    assert bootstrap_ci(values, seed=1) == (low, high)
    with pytest.raises(ValueError, match="values"):
        bootstrap_ci([])
    with pytest.raises(ValueError, match="confidence"):
        bootstrap_ci(values, confidence=1.5)


def test_plot_lines_writes_a_png(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    frame = pd.DataFrame(
        [
            {"method": m, "episode": e, "return": -e * (1 if m == "a" else 2) + rng.normal(), "seed": s, "devices": d}
            for m in ("a", "b")
            for e in (0, 10, 20)
            for s in range(3)
            for d in (5, 10)
        ]
    )
    references = pd.DataFrame([{"method": "ref", "return": -15.0, "devices": d} for d in (5, 10)])
    path = plot_lines(frame, "episode", "return", tmp_path / "curves.png", col="devices", references=references, strata=None)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_curves_evaluated_at_chosen_episodes_alone_and_batched() -> None:
    from sb3_maml.evaluation import batched_adaptation_curves

    def learner(seed: int):
        return make_dqn(
            ChainGoalEnv(), dict(policy="MlpPolicy", learning_starts=0, seed=seed, policy_kwargs=dict(net_arch=[8]))
        )

    lone = adaptation_curve(learner(0), ChainGoalEnv(), 5, eval_at=[1, 3], eval_episodes=1, info_keywords=())
    assert lone["episode"].tolist() == [1, 3, 5]  # the chosen counts, then the end
    curves = batched_adaptation_curves([learner(0), learner(1)], [ChainGoalEnv(), ChainGoalEnv()], 5, eval_at=[0, 1, 3, 5],
                                       eval_episodes=1, info_keywords=())  # fmt: skip
    assert [curve["episode"].tolist() for curve in curves] == [[0, 1, 3, 5]] * 2
    pd.testing.assert_frame_equal(curves[0][curves[0]["episode"] > 0].reset_index(drop=True), lone, check_exact=False)
    # A pruner stops every learner after the evaluation it rejects.
    seen = []

    def prune(rows) -> bool:
        seen.append([len(r) for r in rows])
        return len(rows[0]) < 2

    pruned = batched_adaptation_curves([learner(0), learner(1)], [ChainGoalEnv(), ChainGoalEnv()], 5, eval_at=[0, 1, 3, 5],
                                       eval_episodes=1, info_keywords=(), on_evaluation=prune)  # fmt: skip
    assert [curve["episode"].tolist() for curve in pruned] == [[0, 1]] * 2 and seen == [[2, 2]]
    with pytest.raises(ValueError, match="give exactly one of eval_every and eval_at"):
        adaptation_curve(learner(0), ChainGoalEnv(), 2)
    with pytest.raises(ValueError, match="eval_at must be increasing"):
        adaptation_curve(learner(0), ChainGoalEnv(), 2, eval_at=[3, 1])
