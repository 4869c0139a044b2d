"""
Many independent SB3 ``DQN`` learners in lockstep.

``BatchedDQN`` takes N ordinary SB3 ``DQN`` models (each with its own env, seed, replay buffer and
initial weights, the same settings otherwise) and trains them side by side: one batched forward
picks the greedy actions of all N, and each gradient step is one batched TD update of all N
Q-networks (``sb3_maml.common.lanes``). Each learner keeps what makes it independent: its own env,
replay buffer, Adam state, exploration schedule, target network, step and episode counts, and
random streams that are the ones a lone ``DQN.learn`` would use (its action space's generator for
uniform actions, and a ``numpy.random.RandomState`` seeded like SB3 seeds numpy's global one, for
the ε draws and the minibatch indices). So each learner computes what ``DQN.learn`` computes, step
by step in SB3's order, up to the float rounding of batched matrix products.

When a learner finishes, its weights, target weights and optimizer state are written back into its
``DQN``, which is then an ordinary SB3 model again: ``predict``, ``save``, or ``learn`` on. The
learners' ``Monitor`` files record every episode as usual; SB3's logger is not dumped during the
batched run and SB3 callbacks are not called (``BatchedDQN.learn`` takes an episode hook instead).
Since one float rounding difference can flip a greedy action, long runs can part ways from their lone
counterparts while agreeing in distribution.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import DQN
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.torch_layers import FlattenExtractor, NatureCNN
from stable_baselines3.common.type_aliases import TrainFreq, TrainFrequencyUnit
from stable_baselines3.common.vec_env import DummyVecEnv
from stable_baselines3.dqn.policies import CnnPolicy, DQNPolicy, MlpPolicy, QNetwork
from torch import nn

from sb3_maml.common.adaptation import (
    EpisodeBudget,
    declared_episode_length,
    episode_budget,
    finish_episode_budget,
    without_log_folder,
)
from sb3_maml.common.lanes import _ELEMENTWISE, StackedInnerOptimizer, StackedQNetworks, gather_batch, td_losses

# Settings every learner of a batch must share (they run in one stacked network and one update).
SHARED_SETTINGS = (
    "batch_size",
    "buffer_size",
    "learning_starts",
    "tau",
    "gamma",
    "gradient_steps",
    "target_update_interval",
    "exploration_fraction",
    "exploration_initial_eps",
    "exploration_final_eps",
    "max_grad_norm",
    "optimize_memory_usage",
)
_OPTIMIZERS = {th.optim.Adam: "adam", th.optim.SGD: "sgd"}
# The policies and features extractors whose forward pass the lanes replay exactly.
_LANE_POLICIES = (DQNPolicy, MlpPolicy, CnnPolicy)
_LANE_EXTRACTORS = (FlattenExtractor, NatureCNN)

# ``episode_callback(batched, learners)``: called after an env step in which ``learners`` (indices)
# finished an episode, before that step's transition is stored and trained on (where SB3 calls a
# callback's ``on_step``). Returning False stops those learners, as a callback's False stops ``learn``.
EpisodeCallback = Callable[["BatchedDQN", np.ndarray], "np.ndarray | bool | None"]
# ``step_callback(batched, k, actions, new_obs, rewards, dones, infos)``: called after each env step of
# learner ``k`` with that step's SB3 rollout values (arrays of one env, as ``DQN.collect_rollouts``
# has them), where SB3 calls a callback's ``on_step``; returning False stops every learner at once,
# before the step is stored, as a callback's False stops ``learn``.
StepCallback = Callable[["BatchedDQN", int, np.ndarray, np.ndarray, np.ndarray, np.ndarray, list], "bool | None"]


class BatchedDQN:
    """
    N independent SB3 ``DQN`` learners trained in lockstep, each as ``DQN.learn`` would train it.

    :param models: the learners: plain ``stable_baselines3.DQN`` models, freshly built, each on an env
        object of its own, that the lanes compute exactly (``lane_incompatibility``, an allowlist: one
        env in a bare ``DummyVecEnv``, Box observations, SB3's ``ReplayBuffer`` with 1-step returns
        and ``optimize_memory_usage`` on or off, SB3's ``DQNPolicy`` and ``QNetwork`` with flatten or
        NatureCNN features and linear layers with elementwise activations, Adam or SGD with torch's
        default arguments holding exactly the Q-network's parameters). They may differ in env (task),
        seed and initial weights, and in nothing else that shapes the forward pass or the update: the
        observation and action spaces, the policy class and its resolved ``policy_kwargs``
        (``net_arch``, ``activation_fn``, ``normalize_images``, ``features_extractor_class`` and its
        kwargs, ``optimizer_class`` and its kwargs), the Q-network's modules, the device,
        ``SHARED_SETTINGS``, ``train_freq``, the replay buffer's ``handle_timeout_termination``, the
        frozen parameters, and the learning-rate and exploration schedules (compared at 101 evenly
        spaced points of the progress) must be the same. Anything else is refused with a ``ValueError``
        that names the learner, the setting and both values; ``lanes_can_train`` tells beforehand.
    """

    def __init__(self, models: Sequence[DQN]) -> None:
        models = list(models)
        if not models:
            raise ValueError("models must hold at least one DQN, got none")
        _check_batch(models)
        first = models[0]
        self.models = models
        self.n_learners = len(models)
        self.device = first.device
        self.online = StackedQNetworks(first.q_net, self.n_learners, requires_grad=True)
        self.target = StackedQNetworks(first.q_net, self.n_learners, requires_grad=False)
        optimizer = first.policy.optimizer
        # The parameters the learners train: all, or those left with requires_grad (a frozen body, ANIL).
        self.trainable = [i for i, param in enumerate(first.q_net.parameters()) if param.requires_grad]
        if not self.trainable:
            raise ValueError("models[0] has no parameter with requires_grad=True: there is nothing to train")
        self.optimizer = StackedInnerOptimizer(
            [self.online.params[i] for i in self.trainable],
            _OPTIMIZERS[type(optimizer)],
            _learning_rate(first, 1.0),
            first.max_grad_norm,
        )
        for k, model in enumerate(models):
            self._load_lane(k, model)
        # The numpy stream of each learner, seeded as ``set_random_seed`` seeds numpy's global one.
        self.rngs = [np.random.RandomState(model.seed) for model in models]
        self.episodes = np.zeros(self.n_learners, dtype=np.int64)
        self.active = np.zeros(self.n_learners, dtype=bool)
        # The rollout each learner is in (``collect_rollouts``): its steps and episodes so far.
        self.rollout_steps = np.zeros(self.n_learners, dtype=np.int64)
        self.rollout_episodes = np.zeros(self.n_learners, dtype=np.int64)

    @property
    def observation_space(self) -> Any:
        """The learners' (shared) observation space."""
        return self.models[0].observation_space

    # ------------------------------------------------------------------ state in and out
    def _load_lane(self, k: int, model: DQN) -> None:
        """Learner ``k``'s weights, target weights and optimizer state, from ``model``."""
        self.online.load_(model.q_net, slice(k, k + 1))
        self.target.load_(model.q_net_target, slice(k, k + 1))
        self._load_optimizer_state(k, model)

    def _load_optimizer_state(self, k: int, model: DQN) -> None:
        optimizer = model.policy.optimizer
        states = [optimizer.state.get(param, {}) for param in self._trained(model)]
        if self.optimizer.kind != "adam" or not states[0]:
            return
        self.optimizer.set_steps(k, float(states[0]["step"]))
        with th.no_grad():
            for exp_avg, exp_avg_sq, state in zip(self.optimizer.exp_avg, self.optimizer.exp_avg_sq, states, strict=True):
                exp_avg[k].copy_(state["exp_avg"])
                exp_avg_sq[k].copy_(state["exp_avg_sq"])

    def _trained(self, model: DQN) -> list[th.nn.Parameter]:
        params = list(model.q_net.parameters())
        return [params[i] for i in self.trainable]

    def q_net_state(self, k: int) -> dict[str, th.Tensor]:
        """A copy of learner ``k``'s current Q-network weights, as ``model.q_net.state_dict()`` keys them."""
        return {name: param[k].detach().clone() for name, param in zip(self.online.names, self.online.params, strict=True)}

    def write_back(self, k: int) -> DQN:
        """Write learner ``k``'s weights, target weights and optimizer state into its ``DQN`` and return it."""
        model = self.models[k]
        with th.no_grad():
            for param, stacked in zip(model.q_net.parameters(), self.online.params, strict=True):
                param.copy_(stacked[k])
            for param, stacked in zip(model.q_net_target.parameters(), self.target.params, strict=True):
                param.copy_(stacked[k])
        if self.optimizer.kind == "adam" and self.optimizer.steps[k] > 0:
            optimizer = model.policy.optimizer
            for param, exp_avg, exp_avg_sq in zip(
                self._trained(model), self.optimizer.exp_avg, self.optimizer.exp_avg_sq, strict=True
            ):
                optimizer.state[param] = {
                    "step": th.tensor(float(self.optimizer.steps[k])),
                    "exp_avg": exp_avg[k].detach().clone(),
                    "exp_avg_sq": exp_avg_sq[k].detach().clone(),
                }
        return model

    def lane_state(self, k: int) -> dict[str, Any]:
        """
        What learner ``k``'s run needs beyond its ``DQN`` (after ``write_back(k)``) to go on where it
        is: its random stream, episode count and rollout counters (see ``restore_lane``).
        """
        return dict(
            rng=self.rngs[k].get_state(),
            episodes=int(self.episodes[k]),
            rollout_steps=int(self.rollout_steps[k]),
            rollout_episodes=int(self.rollout_episodes[k]),
        )

    def restore_lane(self, k: int, model: DQN, state: dict[str, Any]) -> None:
        """
        Put learner ``k`` back where a resume checkpoint left it: ``model`` takes its place (a ``DQN``
        from ``load_resume_checkpoint``, with its weights, target weights, optimizer state, replay
        buffer and counters) and ``state`` is what ``lane_state(k)`` gave then. ``learn`` with
        ``reset_num_timesteps`` False for ``k`` then goes on as the interrupted run would have.
        """
        _check_learner(k, model, self.models[0], fresh=False)
        self.models[k] = model
        self._load_lane(k, model)
        self.rngs[k].set_state(state["rng"])
        self.episodes[k] = state["episodes"]
        self.rollout_steps[k] = state["rollout_steps"]
        self.rollout_episodes[k] = state["rollout_episodes"]

    # ------------------------------------------------------------------ training
    def learn(
        self,
        total_timesteps: int | None = None,
        n_episodes: int | None = None,
        episode_callback: EpisodeCallback | None = None,
        step_callback: StepCallback | None = None,
        between_steps: Callable[[BatchedDQN], None] | None = None,
        reset_num_timesteps: bool | Sequence[bool] = True,
    ) -> list[DQN]:
        """
        Train every learner for ``total_timesteps`` environment steps, or for ``n_episodes`` episodes
        (the budget of ``sb3_maml.learn_episodes``: a stop after ``n_episodes`` episodes, however they
        end, and an exploration schedule that follows the episodes of each learner, see
        ``sb3_maml.common.adaptation.EpisodeBudget``), and return the trained ``DQN`` models.

        :param total_timesteps: the budget in environment steps of each learner ...
        :param n_episodes: ... or in episodes; give exactly one of the two
        :param episode_callback: called as ``episode_callback(self, learners)`` after each env step in
            which the ``learners`` (an index array) finished an episode; see ``EpisodeCallback``
        :param step_callback: called after every env step of every learner; see ``StepCallback``
        :param between_steps: called as ``between_steps(self)`` before every lockstep env step, where
            every learner stands between two of ``DQN.learn``'s steps (the place for a resume checkpoint)
        :param reset_num_timesteps: per learner (or for all): False goes on with a learner restored
            from a resume checkpoint (``restore_lane``), as ``DQN.learn(reset_num_timesteps=False)``
            does, until its ``num_timesteps`` reaches the budget
        :return: the N models, in the order given, as ordinary SB3 ``DQN`` models
        """
        budget, episodes = episode_budget(self.models[0], n_episodes, total_timesteps)
        max_episodes = None if episodes is None else episodes.n_episodes
        schedules = self._episode_schedules(episodes, reset_num_timesteps)
        if schedules is not None:
            budget = max(schedule.steps for schedule in schedules)
        self._setup_learners(budget, reset_num_timesteps)
        first = self.models[0]
        train_freq = first.train_freq
        assert isinstance(train_freq, TrainFreq)
        rollout_steps, rollout_episodes = self.rollout_steps, self.rollout_episodes
        while True:
            if between_steps is not None:
                between_steps(self)
            # ``learn``'s loop: a learner whose budget is spent stops between two rollouts.
            between_rollouts = (rollout_steps == 0) & (rollout_episodes == 0)
            self.active &= ~(between_rollouts & np.array([model.num_timesteps >= budget for model in self.models]))
            stepping = self.active.copy()
            if not stepping.any():
                break
            actions = self._actions(stepping)
            finished = np.zeros(self.n_learners, dtype=bool)
            halted = False
            steps: list[tuple[int, np.ndarray, np.ndarray, np.ndarray, list[dict[str, Any]]]] = []
            for k in np.flatnonzero(stepping):
                model = self.models[k]
                assert model.env is not None
                new_obs, rewards, dones, infos = model.env.step(actions[k : k + 1])
                model.num_timesteps += 1
                rollout_steps[k] += 1
                if dones[0]:
                    self.episodes[k] += 1
                    finished[k] = True
                steps.append((k, new_obs, rewards, dones, infos))
                if (
                    step_callback is not None
                    and step_callback(self, int(k), actions[k : k + 1], new_obs, rewards, dones, infos) is False
                ):
                    halted = True
                    break
            if halted:
                self.active[:] = False
                break
            stopped = self._stopped(finished, max_episodes, episode_callback)
            target_due = np.zeros(self.n_learners, dtype=bool)
            for k, new_obs, rewards, dones, infos in steps:
                if stopped[k]:  # SB3 returns from the rollout before storing the transition
                    self.active[k] = False
                    if schedules is not None:  # the budget's callback has counted the step all the same
                        schedules[k].step(bool(dones[0]))
                    continue
                model = self.models[k]
                model._update_info_buffer(infos, dones)
                assert model.replay_buffer is not None
                model._store_transition(model.replay_buffer, actions[k : k + 1], new_obs, rewards, dones, infos)
                _update_progress(model, None if schedules is None else schedules[k], bool(dones[0]))
                # DQN._on_step: the target update and the exploration schedule.
                model._n_calls += 1
                target_due[k] = model._n_calls % max(model.target_update_interval, 1) == 0
                model.exploration_rate = model.exploration_schedule(model._current_progress_remaining)
                if dones[0]:
                    rollout_episodes[k] += 1
                    model._episode_num += 1
            if target_due.any():
                self.target.copy_from_(self.online, th.as_tensor(target_due), tau=first.tau)
            if train_freq.unit == TrainFrequencyUnit.STEP:
                rollout_done = rollout_steps >= train_freq.frequency
            else:
                rollout_done = rollout_episodes >= train_freq.frequency
            rollout_done &= self.active
            gradient_steps = np.where(first.gradient_steps >= 0, first.gradient_steps, rollout_steps)
            trainable = rollout_done & np.array([model.num_timesteps > model.learning_starts for model in self.models])
            self._train(np.where(trainable, gradient_steps, 0))
            rollout_steps[rollout_done] = 0
            rollout_episodes[rollout_done] = 0
        return self._finish(schedules)

    def _finish(self, schedules: list[EpisodeBudget] | None) -> list[DQN]:
        """Every learner's ε at the end of its spent episode budget, and its state written back into its ``DQN``."""
        for k in range(self.n_learners):
            if schedules is not None and schedules[k].done:
                finish_episode_budget(self.models[k], schedules[k])
            self.write_back(k)
        return self.models

    def _episode_schedules(
        self, episodes: EpisodeBudget | None, reset_num_timesteps: bool | Sequence[bool]
    ) -> list[EpisodeBudget] | None:
        """For a budget in episodes, one ``EpisodeBudget`` per learner, on its own env's declared episode length."""
        if episodes is None:
            return None
        if reset_num_timesteps is not True:
            raise ValueError(
                f"a budget of n_episodes={episodes.n_episodes} starts every learner afresh: reset_num_timesteps must be "
                f"True, got {reset_num_timesteps!r}"
            )
        return [EpisodeBudget(episodes.n_episodes, declared_episode_length(model.env)) for model in self.models]  # type: ignore[arg-type]

    def _setup_learners(self, budget: int, reset_num_timesteps: bool | Sequence[bool]) -> None:
        """``_setup_learn`` of every learner: afresh, or (``reset_num_timesteps`` False) going on to ``budget``."""
        n = self.n_learners
        resets = [reset_num_timesteps] * n if isinstance(reset_num_timesteps, bool) else list(reset_num_timesteps)
        if len(resets) != n:
            raise ValueError(f"reset_num_timesteps must hold one flag per learner ({n}), got {len(resets)}")
        for k, (model, reset) in enumerate(zip(self.models, resets, strict=True)):
            steps = budget if reset else budget - model.num_timesteps
            with without_log_folder(model):
                model._setup_learn(steps, callback=None, reset_num_timesteps=reset, tb_log_name="DQN", progress_bar=False)
            if reset:
                self.episodes[k] = self.rollout_steps[k] = self.rollout_episodes[k] = 0
        self.active[:] = True

    def _stopped(self, finished: np.ndarray, max_episodes: int | None, episode_callback: EpisodeCallback | None) -> np.ndarray:
        """The learners that stop at this step: their episode budget is reached, or the callback says so."""
        stopped = np.zeros(self.n_learners, dtype=bool)
        if not finished.any():
            return stopped
        if max_episodes is not None:
            stopped |= finished & (self.episodes >= max_episodes)
        if episode_callback is not None:
            answer = episode_callback(self, np.flatnonzero(finished))
            if answer is False:
                stopped |= finished
            elif answer is not None and answer is not True:
                stopped[np.asarray(answer, dtype=np.int64)] = True
        return stopped

    def _actions(self, stepping: np.ndarray) -> np.ndarray:
        """``DQN._sample_action``: uniform before ``learning_starts``, then ε-greedy, per learner's own streams."""
        actions = np.full(self.n_learners, -1, dtype=np.int64)
        for k in np.flatnonzero(stepping):
            model = self.models[k]
            if model.num_timesteps < model.learning_starts or self.rngs[k].rand() < model.exploration_rate:
                actions[k] = model.action_space.sample()
        greedy = stepping & (actions < 0)
        if greedy.any():
            actions[greedy] = self.greedy_actions(np.stack([self._last_obs(k) for k in range(self.n_learners)]))[greedy]
        return actions

    def _last_obs(self, k: int) -> np.ndarray:
        obs = self.models[k]._last_obs
        assert isinstance(obs, np.ndarray)
        return obs[0]

    def greedy_actions(self, observations: np.ndarray) -> np.ndarray:
        """The greedy action of each learner for its observation (``observations[k]`` for learner k)."""
        with th.no_grad():
            obs = th.as_tensor(observations, device=self.device).unsqueeze(1)
            return self.online.forward(obs).argmax(dim=2).squeeze(1).cpu().numpy()

    def _train(self, gradient_steps: np.ndarray) -> None:
        """``DQN.train`` for every learner with ``gradient_steps[k] > 0``, as one batched TD update per gradient step."""
        if not gradient_steps.any():
            return
        rates = [_learning_rate(model, model._current_progress_remaining) for model in self.models]
        self.optimizer.learning_rate = rates
        buffers = [model.replay_buffer for model in self.models]
        assert all(isinstance(buffer, ReplayBuffer) for buffer in buffers)
        batch_size = self.models[0].batch_size
        for step in range(int(gradient_steps.max())):
            mask = gradient_steps > step
            indices = []
            for k, buffer in enumerate(buffers):
                assert buffer is not None
                if mask[k]:  # ReplayBuffer.sample's draw, from the learner's own stream
                    indices.append(_sample_indices(buffer, batch_size, self.rngs[k]))
                else:
                    indices.append(np.zeros(batch_size, dtype=np.int64))
            batch = gather_batch(buffers, indices, self.device)  # type: ignore[arg-type]
            mask_tensor = th.as_tensor(mask, device=self.device)
            losses = td_losses(self.online, self.target, batch, self.models[0].gamma)
            gradients = th.autograd.grad((losses * mask_tensor).sum(), [self.online.params[i] for i in self.trainable])
            self.optimizer.step(list(gradients), mask_tensor)
        for learner in np.flatnonzero(gradient_steps):
            self.models[learner]._n_updates += int(gradient_steps[learner])


def _update_progress(model: DQN, schedule: EpisodeBudget | None, done: bool) -> None:
    """A learner's progress remaining after a step: SB3's in steps, or its ``EpisodeBudget``'s."""
    if schedule is None:
        model._update_current_progress_remaining(model.num_timesteps, model._total_timesteps)
    else:
        schedule.step(done)
        model._current_progress_remaining = schedule.progress_remaining()


def _sample_indices(buffer: ReplayBuffer, batch_size: int, rng: np.random.RandomState) -> np.ndarray:
    """The minibatch indices ``ReplayBuffer.sample`` draws, from ``rng`` instead of numpy's global stream."""
    if buffer.optimize_memory_usage and buffer.full:
        # The slot at ``pos`` holds the next observation of the newest transition, not a transition of its own.
        return (rng.randint(1, buffer.buffer_size, size=batch_size) + buffer.pos) % buffer.buffer_size
    return rng.randint(0, buffer.buffer_size if buffer.full else buffer.pos, size=batch_size)


def _learning_rate(model: DQN, progress_remaining: float) -> float:
    return float(model.lr_schedule(progress_remaining))


def lane_incompatibility(model: DQN) -> str | None:
    """
    Why the lanes cannot compute ``model``'s training exactly as its own ``DQN.learn`` does, or None
    where they can. An allowlist: a plain ``stable_baselines3.DQN`` on one env (a bare ``DummyVecEnv``
    of one env, no ``VecEnv`` wrapper), Box observations, SB3's ``ReplayBuffer`` with 1-step returns,
    SB3's ``DQNPolicy`` (``MlpPolicy``, ``CnnPolicy``) with its own ``QNetwork`` (flatten or NatureCNN
    features, then linear layers and elementwise activations: no dropout, no batch norm, no buffers),
    and an Adam or SGD optimizer with torch's default arguments that holds exactly the Q-network's
    parameters. Anything else takes SB3's own code (``MetaDQN``, ``adapt_batched``,
    ``batched_adaptation_curves``) or is refused (``BatchedDQN``).
    """
    # ``DQN.train`` fixes the loss (smooth L1) and the TD target; only a subclass could change them.
    if type(model) is not DQN:
        return f"it is a {type(model).__name__}, not a plain stable_baselines3.DQN"
    env = model.env
    if type(env) is not DummyVecEnv or env.num_envs != 1:
        n_envs = getattr(env, "num_envs", None)
        return f"it trains on a {type(env).__name__} with num_envs={n_envs}, not on a bare DummyVecEnv of one env"
    if not isinstance(model.observation_space, spaces.Box):
        return f"its observation_space is {model.observation_space}, not a Box"
    n_steps = getattr(model, "n_steps", 1)
    if n_steps != 1:
        return f"it has n_steps={n_steps}, but the lanes compute 1-step TD targets only"
    if type(model.replay_buffer) is not ReplayBuffer:
        return f"its replay buffer is a {type(model.replay_buffer).__name__}, not SB3's ReplayBuffer"
    policy = model.policy
    if type(policy) not in _LANE_POLICIES:
        return f"its policy is a {type(policy).__name__}, not one of {sorted({cls.__name__ for cls in _LANE_POLICIES})}"
    for network in (model.q_net, model.q_net_target):
        reason = q_network_incompatibility(network)
        if reason is not None:
            return reason
    optimizer = policy.optimizer
    if type(optimizer) not in _OPTIMIZERS:
        return f"its optimizer is {type(optimizer).__name__}, not Adam or SGD"
    changed = _non_default_optimizer_settings(optimizer)
    if policy.optimizer_kwargs or changed:
        return (
            f"its optimizer {type(optimizer).__name__} has optimizer_kwargs={policy.optimizer_kwargs}"
            + (f" and the settings {changed} (default: {_default_optimizer_settings(type(optimizer))})" if changed else "")
            + ", not torch's defaults"
        )
    held = {id(param) for group in optimizer.param_groups for param in group["params"]}
    if held != {id(param) for param in model.q_net.parameters()}:
        return "its optimizer does not hold exactly the Q-network's parameters"
    return None


def q_network_incompatibility(q_net: nn.Module) -> str | None:
    """
    Why the lanes (``StackedQNetworks``) cannot replay ``q_net``'s forward pass exactly, or None where
    they can: SB3's own ``QNetwork`` on Box observations with a flatten or NatureCNN features extractor,
    then linear layers with bias and elementwise activations (no dropout, no batch norm, no buffers).
    """
    if type(q_net) is not QNetwork:
        return f"its Q-network is a {type(q_net).__name__}, not SB3's QNetwork (whose forward the lanes replay)"
    if not isinstance(q_net.observation_space, spaces.Box):
        return f"its observation_space is {q_net.observation_space}, not a Box"
    extractor = q_net.features_extractor
    if type(extractor) not in _LANE_EXTRACTORS:
        return (
            f"its features extractor is a {type(extractor).__name__}, not one of {[cls.__name__ for cls in _LANE_EXTRACTORS]}"
        )
    if type(q_net.q_net) is not nn.Sequential:
        return f"its Q-network head is a {type(q_net.q_net).__name__}, not an nn.Sequential"
    allowed = (nn.Linear, *_ELEMENTWISE)  # exact types: a subclass may change the forward pass
    offending = [(name, module) for name, module in q_net.q_net.named_modules() if name and type(module) not in allowed]
    if offending:
        leaves = [(name, module) for name, module in offending if not any(True for _ in module.children())]
        module_name, module = (leaves or offending)[0]
        return f"its Q-network has the module {module_name} ({type(module).__name__}), which the lanes do not replay"
    for module_name, module in q_net.q_net.named_children():
        if isinstance(module, nn.Linear) and module.bias is None:
            return f"its Q-network has the linear layer {module_name} without bias"
    if any(True for _ in q_net.buffers()):
        return "its Q-network has buffers (such as batch-norm running statistics), which the lanes do not stack"
    return None


def _check_batch(models: Sequence[DQN]) -> None:
    """Every check of ``BatchedDQN``'s constructor: each learner, their agreement, and an env object per learner."""
    for index, model in enumerate(models):
        _check_learner(index, model, models[0])
    _check_own_envs([model.env.envs[0] for model in models], "models")  # type: ignore[union-attr]


def lanes_can_train(models: Sequence[DQN]) -> bool:
    """Whether ``BatchedDQN(models)`` takes these learners (it computes exactly what their own ``learn`` would)."""
    try:
        _check_batch(models)
    except ValueError:
        return False
    return bool(models)


def _check_own_envs(envs: Sequence[Any], name: str) -> None:
    """Refuse two lockstep learners on one env object: they would step it in turn and corrupt each other's episodes."""
    seen: dict[int, int] = {}
    for index, env in enumerate(envs):
        base = id(getattr(env, "unwrapped", env))
        if base in seen:
            raise ValueError(
                f"{name}[{index}] runs on the same env object as {name}[{seen[base]}]: learners in lockstep step their "
                f"envs in turn, so each needs an env object of its own (build one env per learner)"
            )
        seen[base] = index


def _check_learner(index: int, model: DQN, first: DQN, fresh: bool = True) -> None:
    """
    Refuse, with the learner, the setting and the values named, what the batched update cannot
    compute as ``DQN.learn`` does: the lanes run in one stacked copy of ``models[0]``'s Q-network
    (its modules, activations and input preprocessing) with one optimizer, so everything that
    shapes the forward pass or the update must be the same in every learner.
    """
    name = f"models[{index}]"
    reason = lane_incompatibility(model)
    if reason is not None:
        raise ValueError(
            f"{name} cannot be trained in lanes: {reason}. Train it with its own learn (sb3_maml.learn_episodes), "
            f"as MetaDQN.adapt_batched and batched_adaptation_curves do for such learners"
        )
    if fresh and model.num_timesteps != 0:
        raise ValueError(f"{name} must be a freshly built DQN, but it has trained {model.num_timesteps} steps")
    if index == 0:
        return
    for attribute in ("observation_space", "action_space"):
        if getattr(model, attribute) != getattr(first, attribute):
            raise ValueError(
                f"{name} has {attribute}={getattr(model, attribute)}, but models[0] has {getattr(first, attribute)}: "
                f"every learner of a batch must have the same spaces"
            )
    shapes = [tuple(p.shape) for p in model.q_net.parameters()]
    first_shapes = [tuple(p.shape) for p in first.q_net.parameters()]
    if shapes != first_shapes or type(model.q_net.q_net) is not type(first.q_net.q_net):
        raise ValueError(
            f"{name} has a Q-network with parameter shapes {shapes}, but models[0] has {first_shapes}: every "
            f"learner of a batch must have the same network (policy_kwargs)"
        )
    differing = _differing_settings(model, first)
    if differing:
        values = "; ".join(f"{setting}: {mine!r} vs {theirs!r}" for setting, (mine, theirs) in differing.items())
        raise ValueError(
            f"{name} differs from models[0] in {list(differing)} ({name} vs models[0]: {values}): the learners of a "
            f"batch may differ only in env, seed and initial weights"
        )


# The progress points (``progress_remaining``) at which the learners' schedules must agree.
_PROGRESS_POINTS = tuple(np.linspace(1.0, 0.0, 101))
# Optimizer settings that are not hyperparameters of the update.
_NOT_HYPERPARAMETERS = ("params", "lr", "initial_lr")


def _default_optimizer_settings(optimizer_class: type[th.optim.Optimizer]) -> dict[str, Any]:
    reference = optimizer_class([th.zeros(1, requires_grad=True)], lr=1.0)  # type: ignore[call-arg]
    return {key: value for key, value in reference.param_groups[0].items() if key not in _NOT_HYPERPARAMETERS}


def _non_default_optimizer_settings(optimizer: th.optim.Optimizer) -> dict[str, Any]:
    """The hyperparameters of ``optimizer`` (Adam's betas and eps, SGD's momentum, ...) that are not torch's defaults."""
    if type(optimizer) not in _OPTIMIZERS:
        return {}
    if len(optimizer.param_groups) != 1:
        return {"param_groups": len(optimizer.param_groups)}
    defaults = _default_optimizer_settings(type(optimizer))
    group = optimizer.param_groups[0]
    return {key: value for key, value in group.items() if key not in _NOT_HYPERPARAMETERS and value != defaults.get(key)}


def _same(a: Any, b: Any) -> bool:
    """``a == b``, where values that do not compare to one truth value (arrays) count as the same only if identical."""
    try:
        return bool(a == b)
    except (TypeError, ValueError, RuntimeError):
        return a is b


def _settings(model: DQN) -> dict[str, Any]:
    """Everything besides the spaces and parameter shapes that shapes a learner's forward pass and update."""
    policy = model.policy
    buffer = model.replay_buffer
    settings: dict[str, Any] = {s: getattr(model, s) for s in SHARED_SETTINGS}
    settings.update(
        train_freq=model.train_freq,
        device=model.device,
        policy_class=type(policy),
        # policy_kwargs as the policy resolved them (defaults filled in).
        **{key: getattr(policy, key, None) for key in _POLICY_SETTINGS},
        # replay_buffer_kwargs as the buffer took them (buffer_size and optimize_memory_usage are above).
        handle_timeout_termination=getattr(buffer, "handle_timeout_termination", None),
    )
    settings["optimizer_class"] = type(policy.optimizer)  # the optimizer the policy holds
    settings["frozen parameters (requires_grad)"] = [p.requires_grad for p in model.q_net.parameters()]
    settings["learning_rate"] = [_learning_rate(model, progress) for progress in _PROGRESS_POINTS]
    settings["exploration_schedule"] = [float(model.exploration_schedule(progress)) for progress in _PROGRESS_POINTS]
    # The modules themselves (activations with their arguments, a custom head): what the stacked forward replays.
    settings["q_net modules"] = repr(model.q_net)
    return settings


# The policy's settings from ``policy_kwargs``.
_POLICY_SETTINGS = (
    "net_arch",
    "activation_fn",
    "normalize_images",
    "features_extractor_class",
    "features_extractor_kwargs",
    "optimizer_class",
    "optimizer_kwargs",
)


# Settings that follow from others (the exploration settings, policy_kwargs), named only when those agree.
_DERIVED_SETTINGS = ("exploration_schedule", "q_net modules")


def _differing_settings(model: DQN, first: DQN) -> dict[str, tuple[Any, Any]]:
    """The settings in which ``model`` differs from ``first`` that a batch must share, with both values."""
    mine, theirs = _settings(model), _settings(first)
    differing = {name: (mine[name], theirs[name]) for name in mine if not _same(mine[name], theirs[name])}
    if "learning_rate" in differing:  # the learning rate as given, not its 101 samples
        differing["learning_rate"] = (model.learning_rate, first.learning_rate)
    if set(differing) - set(_DERIVED_SETTINGS):  # a named setting already tells why
        for name in _DERIVED_SETTINGS:
            differing.pop(name, None)
    if "q_net modules" in differing:  # the first module that differs
        pairs = zip(mine["q_net modules"].splitlines(), theirs["q_net modules"].splitlines(), strict=False)
        lines = [(a.strip(), b.strip()) for a, b in pairs if a != b]
        if lines:
            differing["q_net modules"] = lines[0]
    return differing
