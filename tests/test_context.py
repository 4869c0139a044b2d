"""sb3_maml.context: the context wrapper, its encoders, and a DQN that infers its task from them."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3 import DQN
from stable_baselines3.common.env_util import make_vec_env

from point_nav_env import NavTask, PointNavEnv
from sb3_maml import MetaDQN
from sb3_maml.context import ContextExtractor, ContextWrapper, TaskFeatures, context_wrappers, copy_context
from uav_aoi_env import UavAoIEnv, paper_tasks

GOALS = [NavTask(goal=(0.6, 0.6)), NavTask(goal=(-0.6, -0.6))]


def _run(env: ContextWrapper, actions: list[int]) -> list[dict]:
    return [env.step(action)[0] for action in actions]


def test_the_context_holds_the_tasks_transitions_across_episodes_and_clears_on_a_new_task() -> None:
    env = ContextWrapper(PointNavEnv(tasks=GOALS, max_episode_steps=3), horizon=4)
    obs, _ = env.reset(seed=0)
    assert set(obs) == {"observation", "context", "mask"} and obs["mask"].sum() == 0 and not obs["context"].any()
    first, _, _, _, _ = env.step(0)
    # One transition: (observation, one-hot action, reward, next observation, terminated), newest last.
    row = first["context"][-1]
    n_actions = env.action_space.n
    assert first["mask"].tolist() == [0, 0, 0, 1]
    assert np.allclose(row[:2], obs["observation"]) and row[2 : 2 + n_actions].tolist() == [1] + [0] * (n_actions - 1)
    distance = np.hypot(*(first["observation"] - np.array(GOALS[0].goal)))
    assert row[2 + n_actions] == pytest.approx(-distance, abs=1e-6)
    assert np.allclose(row[3 + n_actions : 5 + n_actions], first["observation"]) and row[-1] == 0.0
    _run(env, [1, 2])  # the episode ends (3 steps)
    obs, _ = env.reset()
    assert obs["mask"].sum() == 3  # kept across the episodes of one task
    last = _run(env, [3, 3])[-1]
    assert last["mask"].sum() == 4 and np.allclose(last["context"][-1][3 + n_actions : 5 + n_actions], last["observation"])
    env.set_task(GOALS[1])
    assert env.reset()[0]["mask"].sum() == 0 and env.get_task() == GOALS[1]
    # set_task of the same task starts a new adaptation too: nothing seen yet.
    _run(env, [0])
    env.set_task(GOALS[1])
    assert env.reset()[0]["mask"].sum() == 0


def test_a_window_over_the_episode_clears_at_every_reset() -> None:
    env = ContextWrapper(PointNavEnv(tasks=GOALS, max_episode_steps=3), horizon=2, across_episodes=False)
    env.reset(seed=0)
    assert _run(env, [0, 1, 2])[-1]["mask"].tolist() == [1, 1]
    assert env.reset()[0]["mask"].sum() == 0
    with pytest.raises(ValueError, match="across_episodes must be a bool"):
        ContextWrapper(PointNavEnv(tasks=GOALS), across_episodes="no")


def test_a_resampling_env_clears_the_context_when_its_task_changes_at_a_reset() -> None:
    env = ContextWrapper(PointNavEnv(tasks=GOALS, max_episode_steps=2, resample_tasks=True), horizon=8)
    env.reset(seed=3)
    seen = []
    for _ in range(12):
        task = env.get_task()
        _run(env, [0, 1])
        obs, _ = env.reset()
        seen.append((task == env.get_task(), int(obs["mask"].sum())))
    assert {same for same, _ in seen} == {True, False}
    for (same, n), previous in zip(seen, [(False, 0), *seen], strict=False):
        assert n == (min(previous[1] + 2, 8) if same else 0)


def test_copy_context_gives_an_evaluation_env_what_the_learner_has_seen() -> None:
    source = make_vec_env(lambda: ContextWrapper(PointNavEnv(tasks=GOALS), horizon=4), n_envs=1)
    target = ContextWrapper(PointNavEnv(tasks=GOALS), horizon=4)
    source.reset()
    source.step(np.array([2]))
    source.step(np.array([1]))
    assert copy_context(source, target)
    assert len(context_wrappers(source)) == 1
    assert np.array_equal(np.stack(target.get_context()), np.stack(context_wrappers(source)[0].get_context()))
    assert target.reset()[0]["mask"].sum() == 2  # the same task: the copied context stays
    assert not copy_context(PointNavEnv(tasks=GOALS), target)
    with pytest.raises(ValueError, match="transitions must have shape"):
        target.set_context([np.zeros(3)])


@pytest.mark.parametrize("encoder", ["mean", "gru"])
def test_the_encoders_ignore_the_padding_and_the_mean_ignores_the_order(encoder: str) -> None:
    th.manual_seed(0)
    space = ContextWrapper(PointNavEnv(tasks=GOALS), horizon=6).observation_space
    extractor = ContextExtractor(space, encoder=encoder, latent_dim=8)
    context = th.randn(1, 6, space["context"].shape[1])
    mask = th.tensor([[0.0, 0.0, 1.0, 1.0, 1.0, 1.0]])
    noise = context.clone()
    noise[:, :2] = th.randn(1, 2, context.shape[2])  # padding holds anything
    assert th.allclose(extractor.encode(context, mask), extractor.encode(noise, mask), atol=1e-6)
    permuted = context.clone()
    permuted[:, 2:] = context[:, [5, 3, 2, 4]]
    same = th.allclose(extractor.encode(context, mask), extractor.encode(permuted, mask), atol=1e-6)
    assert same == (encoder == "mean")  # the set encoder is invariant to the order; the GRU is not
    empty = extractor.encode(context, th.zeros_like(mask))
    assert not empty.any() and extractor.features_dim == 2 + 8
    # tanh bounds the encoding however large the context's rewards; without it the mean's pass through (a
    # GRU's state is bounded by its own gates).
    loud = context * 1e4
    assert extractor.encode(loud, mask).abs().max() <= 1.0
    raw = ContextExtractor(space, encoder=encoder, latent_dim=8, squash=False)
    raw.load_state_dict(extractor.state_dict())
    assert (raw.encode(loud, mask).abs().max() > 1.0) == (encoder == "mean")


def test_a_copied_context_survives_the_reset_of_an_equal_task_that_holds_arrays() -> None:
    # UAV tasks hold their device layout as arrays; an evaluation env built from another copy of the
    # task list has equal tasks that are other objects.
    source = ContextWrapper(UavAoIEnv(num_devices=5, tasks=paper_tasks(5, "test")[:1]), horizon=4)
    target = ContextWrapper(UavAoIEnv(num_devices=5, tasks=paper_tasks(5, "test")[:1]), horizon=4)
    assert source.get_task() is not target.get_task()
    source.reset(seed=0)
    source.step(0)
    copy_context(source, target)
    assert target.reset(seed=0)[0]["mask"].sum() == 1
    other = ContextWrapper(UavAoIEnv(num_devices=5, tasks=paper_tasks(5, "test")[1:2]), horizon=4)
    copy_context(source, other)
    assert other.reset(seed=0)[0]["mask"].sum() == 0  # another task: cleared


def test_bad_arguments_are_refused_by_name() -> None:
    with pytest.raises(ValueError, match="horizon must be an integer >= 1, got 0"):
        ContextWrapper(PointNavEnv(tasks=GOALS), horizon=0)
    with pytest.raises(ValueError, match="observation_space must be a Box"):
        ContextWrapper(ContextWrapper(PointNavEnv(tasks=GOALS)))
    space = ContextWrapper(PointNavEnv(tasks=GOALS)).observation_space
    with pytest.raises(ValueError, match="encoder must be one of"):
        ContextExtractor(space, encoder="attention")
    with pytest.raises(ValueError, match="latent_dim must be an integer >= 1"):
        ContextExtractor(space, latent_dim=0)
    with pytest.raises(ValueError, match="observation_space must be a ContextWrapper's Dict space"):
        ContextExtractor(spaces.Dict({"observation": spaces.Box(0, 1, (2,))}))


def _context_dqn(env, **kwargs) -> DQN:
    policy_kwargs = dict(features_extractor_class=ContextExtractor, features_extractor_kwargs=dict(latent_dim=16),
                         net_arch=[64, 64])  # fmt: skip
    settings = dict(learning_starts=64, batch_size=64, gamma=0.95, target_update_interval=500, exploration_fraction=0.3,
                    learning_rate=1e-3, buffer_size=20_000, seed=0)  # fmt: skip
    return DQN("MultiInputPolicy", env, policy_kwargs=policy_kwargs, **{**settings, **kwargs})


def test_a_context_dqn_saves_and_loads(tmp_path) -> None:
    env = ContextWrapper(PointNavEnv(tasks=GOALS), horizon=4)
    model = _context_dqn(env, learning_starts=10)
    model.learn(200)
    model.save(tmp_path / "context_dqn")
    loaded = DQN.load(tmp_path / "context_dqn", env=env)
    obs, _ = env.reset(seed=1)
    for _ in range(5):
        action, _ = model.predict(obs, deterministic=True)
        assert np.array_equal(action, loaded.predict(obs, deterministic=True)[0])
        obs, *_ = env.step(action)
    assert isinstance(loaded.policy.q_net.features_extractor, ContextExtractor)


FIRST_RESETS: list[float] = []  # the mask's sum at each first reset after set_task (lane copies share it)


class _Recording(ContextWrapper):
    def set_task(self, task) -> None:
        super().set_task(task)
        self._fresh = True

    def reset(self, **kwargs):
        obs, info = super().reset(**kwargs)
        if getattr(self, "_fresh", False):
            FIRST_RESETS.append(float(obs["mask"].sum()))
            self._fresh = False
        return obs, info


def test_metadqn_meta_trains_on_a_context_env_and_each_task_starts_with_nothing_seen() -> None:
    FIRST_RESETS.clear()
    env = _Recording(PointNavEnv(tasks=GOALS, max_episode_steps=20), horizon=4)
    kwargs = dict(meta_batch_size=2, support_episodes=2, query_episodes=1, learning_starts=10, seed=0,
                  policy_kwargs=dict(features_extractor_class=ContextExtractor))  # fmt: skip
    model = MetaDQN("MultiInputPolicy", env, **kwargs)
    model.learn(400)
    assert model.num_timesteps >= 400
    assert len(FIRST_RESETS) >= 4 and set(FIRST_RESETS) == {0.0}
    # The paper's loop runs on the lanes, which take Box observations only: refused by name.
    with pytest.raises(ValueError, match=r"inner_loop='paper' runs on the lockstep lanes only.*not a Box"):
        MetaDQN("MultiInputPolicy", env, inner_loop="paper", **kwargs).learn(100)
    adapted = model.make_adaptation_model(ContextWrapper(PointNavEnv(tasks=GOALS[1:]), horizon=4))
    assert isinstance(adapted.q_net.features_extractor, ContextExtractor)


def test_a_uav_env_takes_the_context_too() -> None:
    env = ContextWrapper(UavAoIEnv(num_devices=2, tasks="train", n_cells=4), horizon=3)
    obs, _ = env.reset(seed=0)
    env.step(env.action_space.sample())
    assert obs["context"].shape == (3, env.transition_dim) and env.transition_dim == 2 * (2 + 2) + env.action_space.n + 2


@pytest.mark.slow
def test_a_context_dqn_infers_a_training_goal_nearly_as_well_as_one_that_sees_it() -> None:
    # Two goals far apart and one DQN for both, scored zero-shot from an empty context: the first reward
    # is the same for both goals, so the policy must move, read the rewards and head for the goal they
    # point to. It comes within a margin of the task-aware DQN's return; the same DQN without the
    # context (which can serve one goal at best) falls short of it, so the margin can fail.
    th.set_num_threads(1)
    scores = {}
    for name, observe, wrap in (("context", False, True), ("aware", True, False), ("blind", False, False)):
        env = PointNavEnv(tasks=GOALS, resample_tasks=True, max_episode_steps=50, observe_goal=observe)
        env = ContextWrapper(env, horizon=8) if wrap else env
        plain = dict(learning_starts=64, gamma=0.95, seed=0, policy_kwargs=dict(net_arch=[64, 64]), exploration_fraction=0.3)
        model = _context_dqn(env) if wrap else DQN("MlpPolicy", env, **plain)
        model.learn(20_000)
        returns = []
        for goal in GOALS:
            test = PointNavEnv(tasks=[goal], max_episode_steps=50, observe_goal=observe)
            test = ContextWrapper(test, horizon=8) if wrap else test
            obs, _ = test.reset(seed=0)
            total, done = 0.0, False
            while not done:
                action, _ = model.predict(obs, deterministic=True)
                obs, reward, terminated, truncated, _ = test.step(action)
                total, done = total + float(reward), terminated or truncated
            returns.append(total)
        scores[name] = float(np.mean(returns))
    assert scores["context"] >= scores["aware"] - 6.0 > scores["blind"], scores


def test_the_context_pages_example_runs(tmp_path) -> None:
    import re
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    page = (root / "docs" / "modules" / "context.md").read_text()
    code = re.search(r"## Example\n.*?```python\n(.*?)```", page, re.DOTALL).group(1)
    small = code.replace("total_timesteps=36_000", "total_timesteps=300")
    assert small != code
    script = tmp_path / "example.py"
    script.write_text(small)
    env = {"OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin"}
    done = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, cwd=tmp_path, env=env, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    lines = done.stdout.splitlines()
    assert [line.split(":")[0] for line in lines] == ["zero-shot", "after one episode"]


def _evaluation_starts() -> list[float]:
    """The context each evaluation episode of a 2-episode adaptation curve starts from (its mask's sum)."""
    from sb3_maml.evaluation import adaptation_curve

    env = ContextWrapper(PointNavEnv(tasks=GOALS[:1], max_episode_steps=20), horizon=8)
    eval_env = ContextWrapper(PointNavEnv(tasks=GOALS[:1], max_episode_steps=20), horizon=8)
    model = _context_dqn(env, learning_starts=10**6)  # acts at random, never trains: every predict is evaluation's
    starts: list[float] = []
    first = {"step": True}
    predict, reset = model.predict, eval_env.reset

    def spy(obs, *args, **kwargs):
        if first["step"]:
            starts.append(float(np.asarray(obs["mask"]).sum()))
            first["step"] = False
        return predict(obs, *args, **kwargs)

    def new_episode(**kwargs):
        first["step"] = True
        return reset(**kwargs)

    model.predict = spy  # type: ignore[method-assign]
    eval_env.reset = new_episode  # type: ignore[method-assign]
    curve = adaptation_curve(model, eval_env, n_episodes=2, eval_every=1, eval_episodes=2)
    assert list(curve["episode"]) == [0, 1, 2]
    return starts


def test_an_adaptation_curve_evaluates_a_context_learner_on_what_its_adaptation_has_seen(monkeypatch) -> None:
    # Each evaluation's two episodes start from the learner's context: empty, then its last 8 transitions.
    assert _evaluation_starts() == [0.0, 0.0, 8.0, 8.0, 8.0, 8.0]
    # Without the copy the evaluation env's own episodes would be the context: the check can fail.
    from sb3_maml import evaluation

    monkeypatch.setattr(evaluation, "copy_context", lambda source, target: False)
    assert _evaluation_starts() == [0.0, 8.0, 8.0, 8.0, 8.0, 8.0]


@pytest.mark.parametrize("family", ["nav", "uav"])
def test_task_features_give_the_envs_own_task_aware_observation(family: str) -> None:
    if family == "nav":
        tasks = GOALS
        make = lambda aware: PointNavEnv(tasks=tasks, max_episode_steps=5, observe_goal=aware)  # noqa: E731
    else:
        tasks = paper_tasks(3, "test")[:2]
        make = lambda aware: UavAoIEnv(num_devices=3, tasks=tasks, observe_task=aware)  # noqa: E731
    wrapped, aware = TaskFeatures(make(False)), make(True)
    assert wrapped.observation_space.shape == aware.observation_space.shape
    rng = np.random.default_rng(0)
    for episode, task in enumerate([tasks[0], tasks[1], tasks[1]]):
        for env in (wrapped, aware):
            env.get_wrapper_attr("set_task")(task)
        pair = [env.reset(seed=episode)[0] for env in (wrapped, aware)]
        for _ in range(5):
            assert np.array_equal(*pair)
            action = int(rng.integers(aware.action_space.n))
            pair = [env.step(action)[0] for env in (wrapped, aware)]


def test_task_features_refuse_an_env_without_them_or_of_the_wrong_shape() -> None:
    import gymnasium as gym

    with pytest.raises(ValueError, match=r"env must have get_task\(\)"):
        TaskFeatures(gym.make("CartPole-v1"))

    class Unnamed(PointNavEnv):
        task_features = None  # type: ignore[assignment]

    with pytest.raises(ValueError, match=r"env must have task_features\(\)"):
        TaskFeatures(Unnamed(tasks=GOALS))

    class Ragged(PointNavEnv):
        def task_features(self, task):
            return np.zeros(3 if task == GOALS[1] else 2)

    env = TaskFeatures(Ragged(tasks=GOALS))
    env.env.set_task(GOALS[1])
    with pytest.raises(ValueError, match=r"task_features\(task\) must return a flat array of finite numbers of size 2"):
        env.reset()
