"""``inner_loop="adaptation"``: the support phase of a meta-epoch is ``MetaDQN.adapt``, step for step."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.callbacks import BaseCallback

import sb3_maml.metadqn.metadqn as metadqn_module
from sb3_maml import MetaDQN
from tests.test_metadqn import _td_loss, epoch_steps, state_of
from tests.toy_envs import ChainGoalEnv

SETTINGS = dict(
    meta_batch_size=2,
    support_episodes=3,
    query_episodes=1,
    learning_starts=4,
    batch_size=8,
    train_freq=1,
    target_update_interval=4,
    exploration_fraction=0.5,
    max_grad_norm=0.5,
    learning_rate=1e-2,
    inner_learning_rate=1e-2,
    inner_loop="adaptation",
    policy_kwargs=dict(net_arch=[16]),
    seed=3,
)


def _capture(monkeypatch: pytest.MonkeyPatch) -> list[dict]:
    """Record θ, the tasks, the seeds, the learners and the query transitions of every meta-epoch on the lanes."""
    import sb3_maml.metadqn.adaptation_loop as lanes_module

    captured: list[dict] = []
    original_epoch, original_query = metadqn_module.lane_meta_epoch, lanes_module.query_phase

    def spy_epoch(meta, tasks, seeds, callback, stats):
        captured.append(dict(theta=state_of(meta.q_net), tasks=list(tasks), seeds=list(seeds)))
        return original_epoch(meta, tasks, seeds, callback, stats)

    def spy_query(meta, learners, *args):
        queries = original_query(meta, learners, *args)
        captured[-1].update(learners=list(learners), queries=queries)
        return queries

    monkeypatch.setattr(metadqn_module, "lane_meta_epoch", spy_epoch)
    monkeypatch.setattr(lanes_module, "query_phase", spy_query)
    return captured


@pytest.mark.parametrize("batch_tasks", [True, False])
def test_the_support_phase_takes_the_steps_of_adapt(monkeypatch: pytest.MonkeyPatch, batch_tasks: bool) -> None:
    captured = _capture(monkeypatch)
    meta = MetaDQN("MlpPolicy", ChainGoalEnv(terminate_at_goal=True), batch_tasks=batch_tasks, **SETTINGS)
    meta.learn(total_timesteps=1)
    learners = [
        (task, seed, learner)
        for call in captured
        for task, seed, learner in zip(call["tasks"], call["seeds"], call["learners"], strict=True)
    ]
    assert len(learners) == 2
    # adapt() from the θ the meta-epoch started from, on each task with the task's seed.
    meta.q_net.load_state_dict(captured[0]["theta"])
    for task, seed, learner in learners:
        env = ChainGoalEnv(terminate_at_goal=True)
        env.set_task(task)
        lone = meta.adapt(env, n_episodes=SETTINGS["support_episodes"], seed=seed)
        assert lone.num_timesteps == learner.num_timesteps and lone._n_updates == learner._n_updates > 0
        # As StopTrainingOnMaxEpisodes stops DQN.learn, the step that ends the last episode is not stored.
        steps = lone.replay_buffer.pos
        assert steps == lone.num_timesteps - 1
        for name in ("observations", "actions", "rewards", "dones"):
            np.testing.assert_array_equal(
                getattr(lone.replay_buffer, name)[:steps], getattr(learner.replay_buffer, name)[:steps]
            )
        for a, b in zip(lone.q_net.parameters(), learner.q_net.parameters(), strict=True):
            th.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
        for a, b in zip(lone.q_net_target.parameters(), learner.q_net_target.parameters(), strict=True):
            th.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
        assert lone.exploration_rate == learner.exploration_rate == SETTINGS.get("exploration_final_eps", 0.05)


def test_the_meta_update_follows_the_query_loss_at_the_adapted_weights(monkeypatch: pytest.MonkeyPatch) -> None:
    captured = _capture(monkeypatch)
    meta = MetaDQN("MlpPolicy", ChainGoalEnv(terminate_at_goal=True), meta_gradient_steps=2, **SETTINGS)
    meta.learn(total_timesteps=1)
    call = captured[0]
    # The reference: each task's query transitions, kept apart from the support's; the query loss takes
    # TD targets from the adapted learner's target network; two Adam steps of the clipped mean.
    gradients = []
    for learner, query in zip(call["learners"], call["queries"], strict=True):
        buffer = query.buffer()
        end = buffer.pos
        assert end == len(query) > 0  # the query episode, alone in its buffer
        terminated = buffer.dones[:, 0] * (1 - buffer.timeouts[:, 0])
        transitions = [
            (buffer.observations[i, 0], int(buffer.actions[i, 0, 0]), float(buffer.rewards[i, 0]),
             buffer.next_observations[i, 0], bool(terminated[i]))
            for i in range(end)
        ]  # fmt: skip
        adapted = [p.detach().clone().requires_grad_(True) for p in learner.q_net.parameters()]
        target = [p.detach().clone() for p in learner.q_net_target.parameters()]
        loss = _td_loss(adapted, target, transitions, 0.99)
        gradients.append(th.autograd.grad(loss, adapted))
    theta = [call["theta"][name].clone().requires_grad_(True) for name in call["theta"]]
    optimizer = th.optim.Adam(theta, lr=SETTINGS["learning_rate"])
    for _ in range(2):  # a full query batch: both meta-steps see the same gradient
        optimizer.zero_grad()
        for param, *task_grads in zip(theta, *gradients, strict=True):
            param.grad = th.stack(task_grads).mean(dim=0)
        th.nn.utils.clip_grad_norm_(theta, SETTINGS["max_grad_norm"])
        optimizer.step()
    for expected, actual in zip(theta, meta.q_net.parameters(), strict=True):
        th.testing.assert_close(actual, expected.detach(), rtol=1e-5, atol=1e-6)
    assert meta._n_updates == sum(learner._n_updates for learner in call["learners"]) + 2
    assert 0 < meta.num_timesteps <= epoch_steps(meta, 5)  # terminating episodes can end early


def test_reptile_and_callbacks_on_the_adaptation_loop() -> None:
    class Count(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.steps = 0

        def _on_step(self) -> bool:
            assert self.locals["new_obs"].shape == (1, 4) and self.locals["dones"].shape == (1,)
            self.steps += 1
            return self.steps < 7

    settings = {**SETTINGS, "meta_algorithm": "reptile", "learning_rate": 0.5, "query_episodes": 0}
    meta = MetaDQN("MlpPolicy", ChainGoalEnv(), **settings)
    before = state_of(meta.q_net)
    meta.learn(total_timesteps=2 * epoch_steps(meta, 5))
    assert meta._meta_epochs == 2 and meta.num_timesteps == 2 * epoch_steps(meta, 5)
    assert any(not th.equal(before[k], v) for k, v in state_of(meta.q_net).items())
    assert not meta.task_buffers  # no persistent buffers: every adaptation starts empty
    stopped = MetaDQN("MlpPolicy", ChainGoalEnv(), **settings)
    counter = Count()
    stopped.learn(total_timesteps=10 * epoch_steps(meta, 5), callback=counter)
    assert counter.steps == 7 and stopped._meta_epochs == 0 and stopped.num_timesteps == 7


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        (dict(inner_loop="maml"), "inner_loop must be one of"),
        (dict(meta_gradient_steps=0), "meta_gradient_steps must be an integer >= 1, got 0"),
    ],
)
def test_bad_loop_arguments(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        MetaDQN("MlpPolicy", ChainGoalEnv(), **{**SETTINGS, **kwargs})


@pytest.mark.parametrize("inner_loop", ["paper", "adaptation"])
def test_warm_start_trains_theta_as_a_multitask_dqn_first(inner_loop: str) -> None:
    import copy

    from sb3_maml.metadqn.adaptation_loop import ResampleTask

    settings = {**SETTINGS, "inner_loop": inner_loop, "warm_start_timesteps": 40}
    meta = MetaDQN("MlpPolicy", ChainGoalEnv(), **settings)
    # The reference: the adaptation DQN from θ on a copy of the env that draws a task at every reset.
    reference_env = copy.deepcopy(meta.env.envs[0])
    drawn = len(reference_env.unwrapped.sampled)
    reference = meta.make_adaptation_model(ResampleTask(reference_env), initialization="meta")
    reference.learn(total_timesteps=40)
    steps = []

    class Count(BaseCallback):
        def _on_step(self) -> bool:
            steps.append(self.num_timesteps)
            return True

    meta.learn(total_timesteps=40, callback=Count())
    assert meta.num_timesteps == 40 and meta._meta_epochs == 0 and len(steps) == 40
    for a, b in zip(meta.q_net.parameters(), reference.q_net.parameters(), strict=True):
        th.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
    assert all(th.equal(a, b) for a, b in zip(meta.q_net.parameters(), meta.q_net_target.parameters(), strict=True))
    # Each of the 8 episodes ran on a task drawn at its reset.
    goals = reference_env.unwrapped.sampled[drawn:]
    assert len(goals) == 9 and len(set(goals)) > 1
    # Then meta-training runs on top, the warm start counted in total_timesteps.
    meta.learn(total_timesteps=40 + epoch_steps(meta, 5))
    assert meta._meta_epochs >= 1 and meta.num_timesteps >= 40 + epoch_steps(meta, 5)


def _body_and_head(module: th.nn.Module) -> tuple[list[th.Tensor], list[th.Tensor]]:
    params = [p.detach().clone() for p in module.parameters()]
    return params[:-2], params[-2:]  # net_arch=[16]: the body is the first linear layer, the head the last


def test_head_only_adaptation_keeps_the_body_at_theta() -> None:
    meta = MetaDQN("MlpPolicy", ChainGoalEnv(), **{**SETTINGS, "adapt_layers": "head"})
    theta_body, theta_head = _body_and_head(meta.q_net)
    model = meta.make_adaptation_model(ChainGoalEnv())
    assert [p.requires_grad for p in model.q_net.parameters()] == [False, False, True, True]
    lone = meta.adapt(ChainGoalEnv(), n_episodes=3, seed=5)
    body, head = _body_and_head(lone.q_net)
    assert all(th.equal(a, b) for a, b in zip(body, theta_body, strict=True))
    assert not all(th.equal(a, b) for a, b in zip(head, theta_head, strict=True))
    # The batched learners freeze the same layers and compute the same steps.
    (batched,) = meta.adapt_batched([ChainGoalEnv()], n_episodes=3, seeds=[5])
    for a, b in zip(lone.q_net.parameters(), batched.q_net.parameters(), strict=True):
        th.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
    assert set(batched.policy.optimizer.state) == set(list(batched.q_net.parameters())[2:])
    # A frozen learner cannot share a batch with one that trains every layer.
    from sb3_maml.common.batched_dqn import BatchedDQN

    full = MetaDQN("MlpPolicy", ChainGoalEnv(), **SETTINGS).make_adaptation_model(ChainGoalEnv())
    with pytest.raises(ValueError, match=r"models\[1\] differs from models\[0\] in \['frozen parameters"):
        BatchedDQN([meta.make_adaptation_model(ChainGoalEnv()), full])


@pytest.mark.parametrize("inner_loop", ["paper", "adaptation"])
def test_head_only_inner_loops_leave_the_body_of_every_task_network_at_theta(inner_loop: str) -> None:
    checked = []

    class CheckBody(BaseCallback):
        def _on_step(self) -> bool:
            meta = self.model
            # The query phase acts with the adapted networks; their body must still be θ's.
            if self.locals["phase"] == "query":
                theta_body, _ = _body_and_head(meta.q_net)
                learner = self.locals["learner"]
                if learner is None:  # the paper's loop: the task networks are stacked lanes
                    bodies = [[p[lane] for p in meta.task_q_nets.params[:-2]] for lane in range(meta.meta_batch_size)]
                else:
                    bodies = [_body_and_head(learner.q_net)[0]]
                for body in bodies:
                    assert all(th.equal(a, b) for a, b in zip(body, theta_body, strict=True))
                checked.append(True)
            return True

    settings = {**SETTINGS, "adapt_layers": "head", "inner_loop": inner_loop}
    if inner_loop == "paper":
        settings["learning_starts"] = 0
    meta = MetaDQN("MlpPolicy", ChainGoalEnv(), **settings)
    before = state_of(meta.q_net)
    meta.learn(total_timesteps=1, callback=CheckBody())
    assert checked
    assert any(not th.equal(before[k], v) for k, v in state_of(meta.q_net).items())  # the meta-update moves all of θ
    with pytest.raises(ValueError, match="adapt_layers must be one of"):
        MetaDQN("MlpPolicy", ChainGoalEnv(), **{**SETTINGS, "adapt_layers": "body"})


def test_new_settings_round_trip_and_old_zips_load_as_the_paper_loop(tmp_path) -> None:
    import json
    import zipfile

    meta = MetaDQN("MlpPolicy", ChainGoalEnv(), **{**SETTINGS, "meta_gradient_steps": 3, "adapt_layers": "head"})
    meta.save(tmp_path / "new.zip")
    loaded = MetaDQN.load(tmp_path / "new.zip")
    assert (loaded.inner_loop, loaded.meta_gradient_steps, loaded.adapt_layers) == ("adaptation", 3, "head")
    # A zip written before these settings existed was meta-trained with the paper's loop.
    with zipfile.ZipFile(tmp_path / "new.zip") as source, zipfile.ZipFile(tmp_path / "old.zip", "w") as target:
        for item in source.infolist():
            content = source.read(item.filename)
            if item.filename == "data":
                data = json.loads(content)
                for name in ("inner_loop", "meta_gradient_steps", "warm_start_timesteps", "adapt_layers"):
                    data.pop(name)
                content = json.dumps(data).encode()
            target.writestr(item, content)
    old = MetaDQN.load(tmp_path / "old.zip")
    assert (old.inner_loop, old.meta_gradient_steps, old.warm_start_timesteps, old.adapt_layers) == ("paper", 1, 0, "all")


def test_adapt_kwargs_set_the_adaptation_apart_from_the_meta_optimizer() -> None:
    settings = {
        **SETTINGS,
        "meta_algorithm": "reptile",
        "learning_rate": 0.5,
        "policy_kwargs": dict(net_arch=[16], optimizer_class=th.optim.SGD),
        "adapt_kwargs": dict(policy_kwargs=dict(net_arch=[16], optimizer_class=th.optim.Adam)),
    }
    meta = MetaDQN("MlpPolicy", ChainGoalEnv(), **settings)
    assert isinstance(meta.policy.optimizer, th.optim.SGD)
    assert isinstance(meta.make_adaptation_model(ChainGoalEnv()).policy.optimizer, th.optim.Adam)
    assert meta.adaptation_kwargs(learning_starts=7)["learning_starts"] == 7  # explicit overrides still win
    before = state_of(meta.q_net)
    meta.learn(total_timesteps=1)  # the inner loop adapts with Adam, Reptile steps with SGD
    assert any(not th.equal(before[k], v) for k, v in state_of(meta.q_net).items())
    with pytest.raises(ValueError, match=r"adapt_kwargs must hold DQN constructor arguments, got unknown \['shots'\]"):
        MetaDQN("MlpPolicy", ChainGoalEnv(), **{**SETTINGS, "adapt_kwargs": {"shots": 3}})
