"""
One inner loop, two implementations: the general path (SB3's own code) and the lockstep lanes compute
the task's run that ``sb3_maml.metadqn.task_run`` defines, on every configuration both take. The
comparison looks at each task's query loss and the meta-loss of every meta-epoch as well as θ, with TD
errors in Huber's quadratic regime (rewards scaled down), so that it sees a changed loss, gamma, task
or reward; the mutation test shows that it does.
"""

from __future__ import annotations

import copy
import io
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3 import DQN
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize
from torch.nn import functional as F

import sb3_maml.metadqn.general_loop as general_module
from sb3_maml import MetaDQN
from sb3_maml.metadqn.task_run import frozen_normalization, learner_loss
from tests.toy_envs import ChainGoalEnv

th.set_num_threads(1)


class _Scaled(gym.RewardWrapper):
    """Rewards times ``scale``: small TD errors, in Huber's quadratic regime."""

    def __init__(self, env: gym.Env, scale: float) -> None:
        super().__init__(env)
        self.scale = scale

    def reward(self, reward: Any) -> float:
        return float(reward) * self.scale


def _point_nav(scale: float = 0.1) -> gym.Env:
    from point_nav_env import PointNavEnv

    return _Scaled(PointNavEnv(max_episode_steps=8), scale)


def _uav(scale: float = 0.01) -> gym.Env:
    from uav_aoi_env import UavAoIEnv

    return _Scaled(UavAoIEnv(num_devices=3, tasks="paper-train", max_episode_steps=8, noise_dbm=-90.0), scale)


def _chain(scale: float = 0.3) -> gym.Env:
    return _Scaled(ChainGoalEnv(n_cells=5, horizon=8, terminate_at_goal=True), scale)


ENVS: dict[str, Callable[..., gym.Env]] = {"point_nav": _point_nav, "uav": _uav, "chain": _chain}
SETTINGS: dict[str, Any] = dict(
    meta_batch_size=3,
    support_episodes=2,
    query_episodes=1,
    learning_starts=4,
    batch_size=8,
    train_freq=1,
    target_update_interval=5,
    exploration_fraction=0.5,
    learning_rate=3e-3,
    inner_learning_rate=3e-3,
    policy_kwargs=dict(net_arch=[16]),
    seed=4,
)
EPOCHS = 4


class Recorded(MetaDQN):
    """A MetaDQN that records, per meta-epoch, each task's query loss, the tasks and θ after the meta-update."""

    def _setup_model(self) -> None:
        super()._setup_model()
        self.record: list[dict[str, Any]] = []
        self.forced_tasks: list[Any] | None = None
        self.perturbation = 0.0
        self.tasks: list[str] | None = None

    def _draw_tasks(self) -> list[Any]:
        tasks = super()._draw_tasks()
        if self.forced_tasks is not None:
            tasks = list(self.forced_tasks)
        self.tasks = [repr(task) for task in tasks]
        return tasks

    def _meta_updates(self, query_losses: Any, adapted: Any, stats: Any, buffers_from: Any = None) -> None:
        if self.perturbation:
            query_losses = [_perturbed(loss, self.perturbation) for loss in query_losses]
        super()._meta_updates(query_losses, adapted, stats, buffers_from)
        theta = [p.detach().clone() for p in self.q_net.parameters()]
        self.record.append(dict(tasks=self.tasks, losses=list(stats.meta_losses), theta=theta))


def _perturbed(query_loss: Any, factor: float) -> Any:
    def perturbed(with_gradient: bool) -> Any:
        loss, gradients = query_loss(with_gradient=with_gradient)
        return loss * (1 + factor), None if gradients is None else [g * (1 + factor) for g in gradients]

    return perturbed


def _model(env: gym.Env | Any, general: bool, **overrides: Any) -> Recorded:
    model = Recorded("MlpPolicy", env, **{**SETTINGS, **overrides})
    if general:
        model._lane_blocker = "forced onto the general path by the test"
    else:
        assert model.lane_blocker() is None
    return model


def _run(model: Recorded, epochs: int = EPOCHS) -> Recorded:
    while model._meta_epochs < epochs:
        model.learn(1, reset_num_timesteps=False)
    return model


def _assert_same_runs(fast: Recorded, general: Recorded) -> None:
    """The same tasks, per-task query losses, meta-losses and θ at every meta-epoch, to float tolerance."""
    assert len(fast.record) == len(general.record)
    for a, b in zip(fast.record, general.record, strict=True):
        assert a["tasks"] == b["tasks"]
        np.testing.assert_allclose(a["losses"], b["losses"], rtol=1e-5, atol=1e-8)
        np.testing.assert_allclose(np.mean(a["losses"]), np.mean(b["losses"]), rtol=1e-5, atol=1e-8)
        for x, y in zip(a["theta"], b["theta"], strict=True):
            th.testing.assert_close(x, y, rtol=1e-5, atol=1e-6)
    assert fast.num_timesteps == general.num_timesteps and fast._n_updates == general._n_updates


@pytest.mark.parametrize("meta_algorithm", ["fomaml", "reptile"])
@pytest.mark.parametrize("family", sorted(ENVS))
def test_the_general_path_and_the_lanes_compute_one_inner_loop(family: str, meta_algorithm: str) -> None:
    fast = _run(_model(ENVS[family](), False, meta_algorithm=meta_algorithm))
    general = _run(_model(ENVS[family](), True, meta_algorithm=meta_algorithm))
    _assert_same_runs(fast, general)
    # The setting the comparison needs: TD errors mostly inside Huber's quadratic regime (a mean Huber loss
    # below 0.1 leaves at most a fifth of them beyond the kink), θ moving, and tasks that change.
    losses = [loss for epoch in fast.record for loss in epoch["losses"]]
    assert 0 < max(losses) < 0.1
    assert len({tuple(epoch["tasks"]) for epoch in fast.record}) > 1
    assert not all(th.equal(x, y) for x, y in zip(fast.record[0]["theta"], fast.record[-1]["theta"], strict=True))


@pytest.mark.parametrize(
    "overrides",
    [
        dict(query_batch_size=4, meta_gradient_steps=2),
        dict(warm_start_timesteps=30),
        dict(adapt_layers="head"),
        dict(inner_learning_rate=lambda progress: 3e-3 * progress),
        dict(optimize_memory_usage=True, buffer_size=200, replay_buffer_kwargs=dict(handle_timeout_termination=False)),
    ],
    ids=["query minibatches", "warm start", "head only", "inner schedule", "optimize_memory_usage"],
)
def test_the_paths_agree_on_every_configuration_both_take(overrides: dict) -> None:
    fast = _run(_model(_uav(), False, **overrides))
    general = _run(_model(_uav(), True, **overrides))
    _assert_same_runs(fast, general)


@pytest.mark.parametrize(
    "mutation",
    ["other tasks", "gamma", "rewards x3", "perturbed query loss"],
)
def test_the_comparison_fails_on_a_changed_run(mutation: str) -> None:
    """Each change to one path, however small its effect on θ, makes the comparison fail."""
    fast = _run(_model(_uav(), False))
    if mutation == "other tasks":
        general = _model(_uav(), True)
        general.forced_tasks = list(reversed(_uav().unwrapped.sample_tasks(3)))  # type: ignore[attr-defined]
    elif mutation == "gamma":
        general = _model(_uav(), True, adapt_kwargs=dict(gamma=0.98))
    elif mutation == "rewards x3":
        general = _model(_uav(scale=0.03), True)
    else:
        general = _model(_uav(), True)
        general.perturbation = 1e-4
    _run(general)
    if mutation == "other tasks":  # the tasks are compared by the losses, not by name
        for epoch in general.record:
            epoch["tasks"] = fast.record[general.record.index(epoch)]["tasks"]
    with pytest.raises(AssertionError):
        _assert_same_runs(fast, general)


@pytest.mark.parametrize(
    "adapt_kwargs",
    [dict(gamma=0.5), dict(policy_kwargs=dict(net_arch=[16], activation_fn=th.nn.Tanh))],
    ids=["gamma", "activation"],
)
def test_adapt_kwargs_that_change_the_loss_or_the_network_reach_the_query_on_both_paths(adapt_kwargs: dict) -> None:
    fast = _run(_model(_chain(), False, adapt_kwargs=adapt_kwargs), 2)
    general = _run(_model(_chain(), True, adapt_kwargs=adapt_kwargs), 2)
    _assert_same_runs(fast, general)
    plain = _run(_model(_chain(), False), 2)
    with pytest.raises(AssertionError):  # the adaptation's settings do change the run
        _assert_same_runs(fast, plain)


@pytest.mark.parametrize("family", sorted(ENVS))
def test_the_task_stream_is_the_models_own(family: str) -> None:
    """The tasks follow the model's seed: not how often its env is reset, checked (set_env) or sampled elsewhere."""
    reference = _run(_model(ENVS[family](), False))
    env = ENVS[family]()
    other = _model(env, True)
    for _ in range(EPOCHS):
        env.reset(seed=123)
        env.unwrapped.sample_tasks(2)  # type: ignore[attr-defined]
        other.set_env(env)
        _run(other, other._meta_epochs + 1)
    _assert_same_runs(reference, other)
    # Two models built on one env see the same stream as each would alone.
    shared = ENVS[family]()
    first, second = _model(shared, False), _model(shared, False)
    for _ in range(2):
        _run(first, first._meta_epochs + 1)
        _run(second, second._meta_epochs + 1)
    reference.record = reference.record[:2]
    for model in (first, second):
        for epoch, expected in zip(model.record, reference.record, strict=True):
            np.testing.assert_allclose(epoch["losses"], expected["losses"], rtol=1e-5, atol=1e-8)
    assert (
        [e["tasks"] for e in first.record] == [e["tasks"] for e in second.record] == [e["tasks"] for e in reference.record[:2]]
    )


@pytest.mark.parametrize("general", [False, True])
def test_learn_save_load_learn_gives_the_theta_of_one_learn(general: bool) -> None:
    steps = 3 * 3 * 8  # one meta-epoch of 3 tasks x 3 episodes of 8 steps (the UAV's episodes have a fixed length)
    uninterrupted = _model(_uav(), general)
    uninterrupted.learn(4 * steps)
    assert uninterrupted._meta_epochs == 4
    resumed = _model(_uav(), general)
    resumed.learn(2 * steps)
    buffer = io.BytesIO()
    resumed.save(buffer)
    buffer.seek(0)
    loaded = Recorded.load(buffer, env=_uav())
    if general:
        loaded._lane_blocker = "forced onto the general path by the test"
    loaded.learn(2 * steps, reset_num_timesteps=False)
    assert loaded._meta_epochs == 4 and loaded.num_timesteps == uninterrupted.num_timesteps
    for a, b in zip(uninterrupted.q_net.parameters(), loaded.q_net.parameters(), strict=True):
        assert th.equal(a, b)
    # A reloaded model that trains on draws of its own would not match: the check can fail.
    other = Recorded.load(io.BytesIO(buffer.getvalue()), env=_uav(), seed=99)
    other._meta_rng = np.random.default_rng(99)
    other.learn(2 * steps, reset_num_timesteps=False)
    assert not all(th.equal(a, b) for a, b in zip(uninterrupted.q_net.parameters(), other.q_net.parameters(), strict=True))


def _greedy_check(phase: str = "query") -> tuple[BaseCallback, list[bool]]:
    """A callback that tells, for every step of ``phase``, whether each env's action was the learner's greedy one."""
    greedy: list[bool] = []

    class Check(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.last: dict[int, Any] = {}

        def _on_step(self) -> bool:
            task = self.locals["task_index"]
            if self.locals["phase"] == phase and task in self.last:
                learner = self.locals["learner"]
                best, _ = learner.policy.predict(self.last[task], deterministic=True)
                greedy.extend(np.asarray(best).reshape(-1) == np.asarray(self.locals["actions"]).reshape(-1))
            self.last[task] = self.locals["new_obs"]
            return True

    return Check(), greedy


def test_the_query_acts_by_sb3s_rule_with_several_envs() -> None:
    """With 2 envs, ε = 0 and the learner past its learning_starts, every query action is greedy (SB3's rule)."""
    settings = dict(
        SETTINGS,
        meta_batch_size=2,
        support_episodes=2,
        learning_starts=15,
        exploration_initial_eps=0.0,
        exploration_final_eps=0.0,
    )
    model = MetaDQN("MlpPolicy", make_vec_env(lambda: ChainGoalEnv(n_cells=5, horizon=9), n_envs=2), **settings)
    callback, greedy = _greedy_check()
    model.learn(1, callback=callback)
    assert greedy and all(greedy)
    # The learner's own learning_starts rules, where adapt_kwargs set it: uniform actions throughout.
    model = MetaDQN(
        "MlpPolicy",
        make_vec_env(lambda: ChainGoalEnv(n_cells=5, horizon=9), n_envs=2),
        **{**settings, "learning_starts": 0, "adapt_kwargs": dict(learning_starts=1000)},
    )
    callback, greedy = _greedy_check()
    model.learn(1, callback=callback)
    assert greedy and not all(greedy)


class MseDQN(DQN):
    """A DQN subclass with another training loss (mean squared error)."""

    def train(self, gradient_steps: int, batch_size: int = 100) -> None:
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)
        losses = []
        for _ in range(gradient_steps):
            data = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)  # type: ignore[union-attr]
            with th.no_grad():
                next_q = self.q_net_target(data.next_observations).max(dim=1).values.reshape(-1, 1)
                target = data.rewards + (1 - data.dones) * self.gamma * next_q
            current = th.gather(self.q_net(data.observations), dim=1, index=data.actions.long())
            loss = F.mse_loss(current, target)
            losses.append(loss.item())
            self.policy.optimizer.zero_grad()
            loss.backward()
            th.nn.utils.clip_grad_norm_(self.policy.parameters(), self.max_grad_norm)
            self.policy.optimizer.step()
        self._n_updates += gradient_steps
        self.logger.record("train/loss", np.mean(losses))


class MseMetaDQN(Recorded):
    def make_adaptation_model(self, env: Any, initialization: str = "meta", **dqn_overrides: Any) -> DQN:
        kwargs = self.adaptation_kwargs(**dqn_overrides)
        model = MseDQN(env=env, **kwargs)
        if initialization == "meta":
            model.q_net.load_state_dict(self.q_net.state_dict())
            model.q_net_target.load_state_dict(self.q_net.state_dict())
        return model


def _capture_queries(monkeypatch: pytest.MonkeyPatch) -> list[tuple[DQN, Any, Any]]:
    """(learner, query, normalization statistics at the end of its query) of every task on the general path."""
    captured: list[tuple[DQN, Any, Any]] = []
    original = general_module.query_phase

    def spy(meta: Any, learners: Any, *args: Any) -> Any:
        queries = original(meta, learners, *args)
        if queries is not None:
            statistics = frozen_normalization(learners[0]._vec_normalize_env)
            captured.extend((learner, query, statistics) for learner, query in zip(learners, queries, strict=True))
        return queries

    monkeypatch.setattr(general_module, "query_phase", spy)
    return captured


def _reference_loss(learner: DQN, query: Any, statistics: Any, loss: Callable[..., th.Tensor]) -> float:
    buffer = query.buffer()
    samples = buffer._get_samples(np.arange(len(query)), env=statistics)
    with th.no_grad():
        next_q = learner.q_net_target(samples.next_observations).max(dim=1).values.reshape(-1, 1)
        target = samples.rewards + (1 - samples.dones) * learner.gamma * next_q
        current = th.gather(learner.q_net(samples.observations), dim=1, index=samples.actions.long())
        return float(loss(current, target))


def test_a_dqn_subclass_learner_is_scored_by_its_own_loss(monkeypatch: pytest.MonkeyPatch) -> None:
    captured = _capture_queries(monkeypatch)
    model = MseMetaDQN("MlpPolicy", _chain(scale=3.0), **SETTINGS)
    assert "MseDQN" in str(model.lane_blocker())  # the lanes compute DQN's loss only: the general path
    model.learn(1)
    losses = model.record[0]["losses"]
    mse = [_reference_loss(learner, query, None, F.mse_loss) for learner, query, _ in captured]
    huber = [_reference_loss(learner, query, None, F.smooth_l1_loss) for learner, query, _ in captured]
    np.testing.assert_allclose(losses, mse, rtol=1e-6)
    assert not np.allclose(losses, huber, rtol=1e-3)


def test_each_tasks_query_loss_normalises_with_its_own_statistics(monkeypatch: pytest.MonkeyPatch) -> None:
    captured = _capture_queries(monkeypatch)
    env = VecNormalize(DummyVecEnv([lambda: ChainGoalEnv(n_cells=5, horizon=8)]), norm_reward=False)
    model = Recorded("MlpPolicy", env, **SETTINGS)
    model.learn(1)
    losses = model.record[0]["losses"]
    own = [_reference_loss(learner, query, statistics, F.smooth_l1_loss) for learner, query, statistics in captured]
    np.testing.assert_allclose(losses, own, rtol=1e-6)
    final = frozen_normalization(env)
    first_learner, first_query, _ = captured[0]
    assert not np.isclose(losses[0], _reference_loss(first_learner, first_query, final, F.smooth_l1_loss), rtol=1e-4)


def test_learner_loss_equals_dqn_train_and_leaves_the_learner_as_it_was() -> None:
    model = MetaDQN("MlpPolicy", _chain(), **SETTINGS)
    learner = model.adapt(_chain(), n_episodes=2, seed=1)
    before = copy.deepcopy(learner.q_net.state_dict())
    samples = learner.replay_buffer.sample(16)  # type: ignore[union-attr]
    loss, gradients = learner_loss(learner, samples, with_gradient=True)
    params = [p for p in learner.q_net.parameters()]
    with th.no_grad():
        next_q = learner.q_net_target(samples.next_observations).max(dim=1).values.reshape(-1, 1)
        target = samples.rewards + (1 - samples.dones) * learner.gamma * next_q
    expected = F.smooth_l1_loss(th.gather(learner.q_net(samples.observations), 1, samples.actions.long()), target)
    assert loss == pytest.approx(expected.item(), rel=1e-7)
    for got, want in zip(gradients or [], th.autograd.grad(expected, params), strict=True):
        th.testing.assert_close(got, want)
    assert all(th.equal(v, learner.q_net.state_dict()[k]) for k, v in before.items())
    assert type(learner.replay_buffer).__name__ == "ReplayBuffer" and learner.policy.optimizer.__class__ is th.optim.Adam
    assert all(p.grad is None for p in params)


def test_a_small_buffer_holds_the_support_only_and_both_paths_agree() -> None:
    """buffer_size below a query episode's length: the query keeps its transitions apart, as SB3's DQN takes any size."""
    fast = _run(_model(_chain(), False, buffer_size=6), 2)
    general = _run(_model(_chain(), True, buffer_size=6), 2)
    _assert_same_runs(fast, general)


def test_the_paper_loop_with_memory_optimised_buffers() -> None:
    model = MetaDQN(
        "MlpPolicy",
        ChainGoalEnv(),
        inner_loop="paper",
        optimize_memory_usage=True,
        replay_buffer_kwargs=dict(handle_timeout_termination=False),
        **{**SETTINGS, "learning_starts": 2},
    )
    model.learn(1)
    model.learn(1, reset_num_timesteps=True)  # SB3's _setup_learn would truncate a shared buffer here
    assert model._meta_epochs == 2 and all(buffer.optimize_memory_usage for buffer in model.task_buffers.values())


def test_a_warm_start_is_whole_whatever_the_budget_of_learn() -> None:
    cut = MetaDQN("MlpPolicy", ChainGoalEnv(), warm_start_timesteps=30, **SETTINGS)
    cut.learn(20)
    whole = MetaDQN("MlpPolicy", ChainGoalEnv(), warm_start_timesteps=30, **SETTINGS)
    whole.learn(30)
    assert cut.num_timesteps == whole.num_timesteps == 30 and cut._meta_epochs == whole._meta_epochs == 0
    for a, b in zip(cut.q_net.parameters(), whole.q_net.parameters(), strict=True):
        assert th.equal(a, b)
    cut.learn(60, reset_num_timesteps=False)  # meta-training goes on, with no second warm start
    whole.learn(60, reset_num_timesteps=False)
    assert cut._meta_epochs == whole._meta_epochs >= 1
    for a, b in zip(cut.q_net.parameters(), whole.q_net.parameters(), strict=True):
        assert th.equal(a, b)


def test_callbacks_see_the_same_locals_on_every_path() -> None:
    keys: dict[str, set[tuple[str, frozenset[str]]]] = {}

    class Keys(BaseCallback):
        def __init__(self, name: str) -> None:
            super().__init__()
            self.name = name

        def _on_step(self) -> bool:
            keys.setdefault(self.name, set()).add((self.locals["phase"], frozenset(self.locals)))
            return True

    for name, general, inner_loop in (
        ("lanes", False, "adaptation"),
        ("general", True, "adaptation"),
        ("paper", False, "paper"),
    ):
        model = MetaDQN("MlpPolicy", ChainGoalEnv(), inner_loop=inner_loop, warm_start_timesteps=10, **SETTINGS)
        if general:
            model._lane_blocker = "forced onto the general path by the test"
        model.learn(11, callback=Keys(name))
    assert keys["lanes"] == keys["general"] == keys["paper"]
    assert {phase for phase, _ in keys["lanes"]} == {"warm_start", "support", "query"}


def test_the_progress_bar_ends_at_the_steps_taken(monkeypatch: pytest.MonkeyPatch) -> None:
    pytest.importorskip("tqdm")
    pytest.importorskip("rich")
    import sb3_maml.metadqn.metadqn as metadqn_module

    bars = []
    bar_class = metadqn_module._WholeEpochsProgressBar
    original = bar_class._on_training_end

    def record(self: Any) -> None:
        bars.append((self.pbar.n, self.pbar.total))
        original(self)

    monkeypatch.setattr(bar_class, "_on_training_end", record)
    model = MetaDQN("MlpPolicy", ChainGoalEnv(), **SETTINGS)
    model.learn(50, progress_bar=True)
    assert model.num_timesteps > 50  # whole meta-epochs
    assert bars == [(model.num_timesteps, model.num_timesteps)]


@pytest.mark.parametrize(
    ("kwargs", "accepted"),
    [
        (dict(learning_rate=0.0), True),
        (dict(inner_learning_rate=lambda progress: 1e-3 * progress), True),
        (dict(inner_learning_rate=lambda progress: 1e-3, inner_loop="paper"), "inner_loop='paper' takes a constant"),
        (dict(buffer_size=0), "buffer_size must be an integer >= 1, got 0"),
    ],
    ids=["learning_rate=0", "inner schedule", "paper schedule", "buffer_size=0"],
)
def test_learning_rates_and_buffer_sizes(kwargs: dict, accepted: bool | str) -> None:
    if accepted is True:
        model = MetaDQN("MlpPolicy", ChainGoalEnv(), **{**SETTINGS, **kwargs})
        before = [p.detach().clone() for p in model.q_net.parameters()]
        model.learn(1)
        moved = not all(th.equal(a, b) for a, b in zip(before, model.q_net.parameters(), strict=True))
        assert moved == ("learning_rate" not in kwargs)  # a meta learning rate of 0 leaves θ where it is
        if "inner_learning_rate" in kwargs:
            assert model.make_adaptation_model(ChainGoalEnv()).lr_schedule(0.5) == pytest.approx(5e-4)
    else:
        with pytest.raises(ValueError, match=str(accepted)):
            MetaDQN("MlpPolicy", ChainGoalEnv(), **{**SETTINGS, **kwargs})


def test_the_protocol_error_states_the_contract() -> None:
    class NoTasks(gym.Env):
        observation_space = gym.spaces.Box(0, 1, (2,))
        action_space = gym.spaces.Discrete(2)

    with pytest.raises(ValueError, match=r"NoTasks lacks .*takes effect at the next reset and persists across resets"):
        MetaDQN("MlpPolicy", NoTasks(), **SETTINGS)
