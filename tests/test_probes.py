"""
The copies of θ a study probes during training: copy n is θ after the updates of its n steps (a
MetaDQN's after that meta-epoch's meta-update), the last copy is the saved θ, and the warm start's
copies are the warm-start learner's. Each is checked against θ recorded independently, by spying on
the updates themselves.
"""

from __future__ import annotations

from pathlib import Path

import pandas as pd
import pytest
import torch as th
from stable_baselines3 import DQN

from sb3_maml import MetaDQN
from sb3_maml.common.batched_dqn import BatchedDQN
from sb3_maml.evaluation import evaluate_greedy
from sb3_maml.experiments import RunCache, run_job
from sb3_maml.experiments.graph import Job
from sb3_maml.experiments.jobs import _Checkpoints
from tests.test_any_env import SETTINGS
from tests.toy_envs import ChainGoalEnv

EPOCH_STEPS = 2 * (3 + 1) * 5  # meta_batch_size * (support + query) episodes of 5 steps


def _copy(q_net: th.nn.Module) -> dict[str, th.Tensor]:
    return {name: value.detach().clone() for name, value in q_net.state_dict().items()}


def _assert_same(a: dict[str, th.Tensor], b: dict[str, th.Tensor]) -> None:
    assert a.keys() == b.keys()
    for name, value in a.items():
        assert th.equal(value, b[name]), name


@pytest.mark.parametrize("inner_loop", ["adaptation", "paper"])
def test_copy_e_is_theta_after_e_meta_updates(monkeypatch: pytest.MonkeyPatch, inner_loop: str) -> None:
    meta = MetaDQN("MlpPolicy", ChainGoalEnv(), inner_loop=inner_loop, **SETTINGS)
    recorded = [_copy(meta.q_net)]
    original = MetaDQN._apply_meta_gradient

    def spy(self: MetaDQN, meta_gradient: list[th.Tensor]) -> None:
        original(self, meta_gradient)
        recorded.append(_copy(self.q_net))

    monkeypatch.setattr(MetaDQN, "_apply_meta_gradient", spy)
    checkpoints = _Checkpoints(every=EPOCH_STEPS)
    meta.learn(total_timesteps=3 * EPOCH_STEPS, callback=checkpoints)
    assert [steps for steps, _ in checkpoints.states] == [0, EPOCH_STEPS, 2 * EPOCH_STEPS, 3 * EPOCH_STEPS]
    assert len(recorded) == 4
    for (_, state), theta in zip(checkpoints.states, recorded, strict=True):
        _assert_same(state, theta)
    _assert_same(checkpoints.states[-1][1], _copy(meta.q_net))  # the last copy is the θ that is saved


def test_warm_start_copies_are_the_warm_start_weights(monkeypatch: pytest.MonkeyPatch) -> None:
    meta = MetaDQN("MlpPolicy", ChainGoalEnv(), warm_start_timesteps=EPOCH_STEPS, **SETTINGS)
    start = _copy(meta.q_net)
    after_step: dict[int, dict[str, th.Tensor]] = {}
    original = BatchedDQN._train

    def spy(self: BatchedDQN, gradient_steps) -> None:
        original(self, gradient_steps)
        if self.models[0].num_timesteps <= EPOCH_STEPS and len(self.models) == 1:  # the warm start's learner
            after_step[self.models[0].num_timesteps] = self.q_net_state(0)

    monkeypatch.setattr(BatchedDQN, "_train", spy)
    checkpoints = _Checkpoints(every=EPOCH_STEPS // 4)
    meta.learn(total_timesteps=2 * EPOCH_STEPS, callback=checkpoints)
    steps = [n for n, _ in checkpoints.states]
    assert steps == [0, 10, 20, 30, 40, 50, 60, 70, 80]
    _assert_same(checkpoints.states[0][1], start)
    for n, state in checkpoints.states[1:4]:  # inside the warm start: the learner's weights after step n
        _assert_same(state, after_step[n])
        assert any(not th.equal(state[name], start[name]) for name in start)
    _assert_same(checkpoints.states[4][1], after_step[EPOCH_STEPS])  # θ as the warm start leaves it


def test_dqn_copies_hold_the_training_of_their_rollout(monkeypatch: pytest.MonkeyPatch) -> None:
    model = DQN("MlpPolicy", ChainGoalEnv(), learning_starts=4, batch_size=8, train_freq=1, policy_kwargs=dict(net_arch=[16]))
    after_train: dict[int, dict[str, th.Tensor]] = {}
    original = DQN.train

    def spy(self: DQN, gradient_steps: int, batch_size: int = 100) -> None:
        original(self, gradient_steps, batch_size)
        after_train[self.num_timesteps] = _copy(self.q_net)

    monkeypatch.setattr(DQN, "train", spy)
    checkpoints = _Checkpoints(every=10)
    model.learn(30, callback=checkpoints)
    assert [n for n, _ in checkpoints.states] == [0, 10, 20, 30]
    for n, state in checkpoints.states[1:]:
        _assert_same(state, after_train[n])
    _assert_same(checkpoints.states[-1][1], _copy(model.q_net))


@pytest.mark.parametrize("learners", ["sb3", "batched"])
def test_both_arms_are_probed_after_the_same_steps_and_the_last_row_is_the_saved_theta(
    tmp_path: Path, import_example, learners: str
) -> None:
    study_module = import_example("uav_study.study")
    study = study_module.UavStudy()
    tiny = dict(devices=5, noise_dbm=-90.0, n_tasks=2, shots=1, query_episodes=1, checkpoint_every=1, eval_episodes=1)
    specs = [dict(kind="train", arm=arm, seed=0, meta_epochs=2, learners=learners, **tiny) for arm in ("fomaml", "multitask")]
    for spec in specs:
        run_job(study, Job("train", (spec,)), tmp_path)
    cache = RunCache(tmp_path)
    rows = [pd.read_csv(cache.path(spec)) for spec in specs]
    assert sorted(set(rows[0]["timesteps"])) == sorted(set(rows[1]["timesteps"]))
    assert sorted(set(rows[0]["meta_epoch"])) == [0.0, 1.0, 2.0]
    for spec, frame in zip(specs, rows, strict=True):
        # The last row: the saved θ's greedy return on a probe env, evaluated here afresh.
        labels, env = study.probe_envs(spec)[0]
        last = frame[(frame["meta_epoch"] == 2.0) & (frame["task"] == labels["task"])].iloc[0]
        model = DQN(env=env, **study.dqn_kwargs(spec))
        model.q_net.load_state_dict(th.load(cache.path(spec, ".pt"), weights_only=True))
        result = evaluate_greedy(model, env, spec["eval_episodes"], study.eval_seed, study.info_keywords)
        assert result["return"] == pytest.approx(last["return"])
