from __future__ import annotations

import contextlib
import inspect
import io
import pathlib
import random
from collections.abc import Callable, Hashable, Iterator, Sequence
from typing import Any, ClassVar, TypeVar

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3 import DQN
from stable_baselines3.common.buffers import NStepReplayBuffer, ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, ProgressBarCallback
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.save_util import load_from_pkl, save_to_pkl
from stable_baselines3.common.type_aliases import (
    GymEnv,
    MaybeCallback,
    Schedule,
    TrainFreq,
)
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv
from stable_baselines3.dqn.policies import CnnPolicy, DQNPolicy, MlpPolicy, MultiInputPolicy

from sb3_maml.common.adaptation import freeze_body, learn_episodes, make_dqn
from sb3_maml.common.batched_dqn import BatchedDQN, lane_incompatibility, lanes_can_train, q_network_incompatibility
from sb3_maml.common.lanes import StackedInnerOptimizer, StackedQNetworks
from sb3_maml.common.meta_update import fomaml_meta_gradient, reptile_meta_gradient
from sb3_maml.metadqn.adaptation_loop import general_warm_start, lane_env, lane_meta_epoch, multitask_warm_start
from sb3_maml.metadqn.general_loop import base_dummy_vec_env, general_meta_epoch
from sb3_maml.metadqn.helpers import (
    _check_meta_arguments,
    _EpochStats,
    _saved_data_keys,
    _task_key,
)
from sb3_maml.metadqn.paper_loop import paper_meta_epoch

SelfMetaDQN = TypeVar("SelfMetaDQN", bound="MetaDQN")


@contextlib.contextmanager
def _global_random_state_kept() -> Iterator[None]:
    """Leave the global random streams (torch, numpy, random) as they were before the block."""
    numpy_state, python_state = np.random.get_state(), random.getstate()
    with th.random.fork_rng(devices=[]):
        yield
    np.random.set_state(numpy_state)
    random.setstate(python_state)


TASK_PROTOCOL = ("sample_tasks", "set_task", "get_task")
INITIALIZATIONS = ("meta", "random")

# DQN constructor arguments that adaptation copies from the meta-trained model.
_ADAPTATION_ARGUMENTS = (
    "buffer_size",
    "learning_starts",
    "batch_size",
    "tau",
    "gamma",
    "gradient_steps",
    "replay_buffer_class",
    "replay_buffer_kwargs",
    "optimize_memory_usage",
    "n_steps",
    "target_update_interval",
    "exploration_fraction",
    "exploration_initial_eps",
    "exploration_final_eps",
    "max_grad_norm",
    "tensorboard_log",
    "verbose",
    "seed",
    "device",
)
_DQN_ARGUMENTS = frozenset(inspect.signature(DQN.__init__).parameters) - {"self", "_init_setup_model"}


class _WholeEpochsProgressBar(ProgressBarCallback):
    """SB3's progress bar; ``learn`` ends after whole meta-epochs, so its total grows to the steps taken."""

    def _on_step(self) -> bool:
        steps = self.training_env.num_envs if self.training_env is not None else 1
        if self.pbar.total is not None and self.pbar.n + steps > self.pbar.total:
            self.pbar.total = self.pbar.n + steps
        return super()._on_step()


class MetaDQN(DQN):
    """
    Meta-trained Deep Q-Network: first-order MAML (or Reptile) over a distribution of tasks.

    Paper: Sarathchandra et al., "Age and Power Minimization via Meta-Deep Reinforcement Learning in
    UAV Networks" (algorithm 3), with the first-order approximation of Finn et al. (2017),
    https://arxiv.org/abs/1703.03400, and Reptile of Nichol et al. (2018), https://arxiv.org/abs/1803.02999.
    Defaults follow the paper where it gives a value (learning rates α = β = 1e-4, γ = 0.99, replay
    buffer of 100 000 transitions, meta-batch of 6 tasks, Adam as meta optimizer) and SB3's DQN
    elsewhere.

    One meta-epoch runs ``meta_batch_size * (support_episodes + query_episodes)`` episodes, that is
    ``meta_batch_size * (support_episodes + query_episodes) * T`` environment steps for episodes of
    length ``T``; every one of them counts in ``total_timesteps``. Episodes end as the env ends them
    (``terminated`` or ``truncated``, at any length): the env needs no spec and no declared episode
    length. A meta-epoch:

    1. draws ``meta_batch_size`` distinct tasks with ``sample_tasks`` of env 0, right after resetting it
       with a seed of the model's own random stream: the tasks follow ``seed`` and the state ``save``
       keeps, however often the env is reset, checked or reloaded elsewhere;
    2. for each task, copies the shared weights θ into the task network and its target network;
    3. support, with ``inner_loop="adaptation"`` (the default): adapts θ to each task for
       ``support_episodes`` episodes exactly as ``adapt`` would: a fresh plain ``DQN`` from θ with an
       empty buffer and its own exploration schedule, every setting from ``adaptation_kwargs``
       (``adapt_kwargs`` included), trained by its own ``learn`` on this model's env with the task set on
       every env of it (the general path, ``sb3_maml.metadqn.general_loop``), or, where the lockstep lanes
       compute exactly the same (``lane_blocker`` says None), all tasks at once in lanes
       (``sb3_maml.metadqn.adaptation_loop``); ``sb3_maml.metadqn.task_run`` defines the task's run that
       both compute. With ``inner_loop="paper"`` (algorithm 3 as written, on the lanes only):
       runs ``support_episodes`` ε-greedy episodes on the task with the task network,
       storing transitions in the task's own replay buffer (it persists across meta-epochs) and
       taking inner TD steps :math:`\\theta_i \\leftarrow \\theta_i - \\alpha \\nabla L_i(\\theta_i)`
       as ``train_freq``, ``gradient_steps``,
       ``learning_starts`` and ``batch_size`` say, with a target network updated every
       ``target_update_interval`` steps of the task;
    4. query: runs ``query_episodes`` fresh episodes with the adapted network θ_i'; the query loss
       ``L_i(θ_i')`` is the TD loss on those query transitions only. With ``"adaptation"`` the query acts
       as SB3's DQN acts (uniform while the learner's step count is below its ``learning_starts``, then
       ε-greedy at the adaptation's final ε), its transitions go to a buffer of their own (``buffer_size``
       bounds the support's buffer only), and the loss is the adapted learner's own training loss (TD
       targets from its target network, its ``gamma``, its ``train``'s loss for a ``DQN`` subclass); with
       ``"paper"`` the query acts at the meta-epoch's ε, its TD targets come from θ_i' itself (eq.
       ``loss_each_task``) and its transitions stay in the task's buffer like any other experience;
    5. meta-update, ``meta_gradient_steps`` times: :math:`g = \\frac{1}{B} \\sum_i \\nabla L_i(\\theta_i')` (FOMAML) or
       :math:`g = \\frac{1}{B} \\sum_i (\\theta - \\theta_i')` (Reptile), and
       :math:`\\theta \\leftarrow \\mathrm{MetaOptimizer}(\\theta, g)` with the policy optimizer
       (Adam by default) at ``learning_rate``.

    ``learn`` runs whole meta-epochs and stops after the first one that reaches ``total_timesteps``,
    or at once (without the meta-update of the unfinished epoch) when a callback returns False; the
    warm start (``warm_start_timesteps``) is whole too, and a callback that stops it ends it there.
    At every env step the callback's ``locals`` hold SB3's rollout names (``actions``, ``new_obs``,
    ``rewards``, ``dones``, ``infos``), the ``phase`` (``"warm_start"``, ``"support"`` or ``"query"``),
    the ``task_index`` in the meta-batch and the task's ``learner``, the same on every path.
    ``adapt`` fine-tunes the meta-learned weights on a new task and returns a plain SB3 ``DQN``.

    A ``VecNormalize`` env is one wrapper for every task: its statistics are updated by every task of
    every meta-epoch, and each task's query loss normalises with them as they stood at the end of that
    task's query.

    :param policy: The policy model to use (MlpPolicy, CnnPolicy, ...)
    :param env: The environment to learn from (if registered in Gym, can be str), or a ``VecEnv``, whose
        base envs implement the task protocol ``sample_tasks(n)``, ``set_task(task)``, ``get_task()``
        (tasks are drawn from env 0 and set on every env)
    :param learning_rate: The meta learning rate β of the meta optimizer (the policy optimizer); it can
        be a function of the current progress remaining (from 1 to 0)
    :param buffer_size: size of each per-task replay buffer (with ``inner_loop="adaptation"``, the support's
        buffer of each adaptation learner; the query's transitions are kept apart)
    :param learning_starts: how many transitions a task's buffer must hold before inner TD steps start
        on that task (before, the task network acts uniformly at random)
    :param batch_size: Minibatch size for each inner gradient update
    :param tau: the soft update coefficient of the task target network ("Polyak update", between 0 and 1),
        default 1 for hard update
    :param gamma: the discount factor
    :param train_freq: Take inner TD steps every ``train_freq`` steps of a task. Alternatively pass a tuple
        of frequency and unit like ``(5, "step")`` or ``(2, "episode")``.
    :param gradient_steps: How many inner gradient steps to take each time (see ``train_freq``);
        ``-1`` means as many as environment steps since the last time
    :param replay_buffer_class: Replay buffer class of the per-task buffers (for instance ``HerReplayBuffer``).
        If ``None``, SB3's choice for the observation space and ``n_steps``.
    :param replay_buffer_kwargs: Keyword arguments to pass to the per-task replay buffers on creation.
    :param optimize_memory_usage: Enable a memory efficient variant of the replay buffers
    :param n_steps: When n_step > 1, the adaptation learners use n-step returns (SB3's ``NStepReplayBuffer``),
        in their TD steps and in the query loss
    :param target_update_interval: update the task target network every ``target_update_interval``
        environment steps of the support phase of a task
    :param exploration_fraction: with ``inner_loop="adaptation"``, the fraction of each adaptation's
        episodes (the ``support_episodes`` of a task, the ``n_episodes`` of ``adapt``) over which ε falls
        from ``exploration_initial_eps`` to ``exploration_final_eps``, whole episodes counting alike
        however long they are (``sb3_maml.common.adaptation.EpisodeBudget``); with ``"paper"``, the
        fraction of the entire meta-training, one ε per meta-epoch
    :param exploration_initial_eps: initial value of random action probability
    :param exploration_final_eps: final value of random action probability
    :param max_grad_norm: The maximum value for the gradient clipping of inner steps and of the FOMAML
        meta-gradient (the Reptile meta-gradient is not clipped)
    :param meta_batch_size: number of distinct tasks per meta-epoch
    :param support_episodes: episodes per task in the support phase (the few-shot budget of the inner loop)
    :param query_episodes: fresh episodes per task in the query phase; at least 1 for FOMAML, 0 allowed
        for Reptile, which does not need a query loss
    :param inner_learning_rate: the adaptation learning rate α of the inner TD steps, also the default
        learning rate of ``adapt``; with ``inner_loop="adaptation"`` it can be a schedule, which each
        adaptation learner follows over its own progress
    :param inner_optimizer: ``"sgd"`` (eq. ``Task_update`` of the paper) or ``"adam"`` for the inner steps;
        its state starts fresh for each task of each meta-epoch
    :param meta_algorithm: ``"fomaml"`` (first-order MAML) or ``"reptile"``
    :param query_batch_size: size of the minibatch of query transitions the query loss is taken on;
        ``None`` uses all of them (a full batch)
    :param inner_loop: ``"adaptation"`` (the default): each task is adapted from θ exactly as ``adapt``
        adapts a new task (a fresh ``DQN`` from
        ``make_adaptation_model`` with an empty buffer, its own exploration schedule and warm-up, the
        policy optimizer at ``inner_learning_rate``; see ``sb3_maml.metadqn.task_run``), the query
        episodes then act as the adapted learner acts at that adaptation's final ε, and the query loss is
        the adapted learner's own training loss;
        ``"paper"``: the support phase of the paper's algorithm 3 as steps 3 and 4 above describe it
        (``inner_optimizer`` steps on task buffers that persist across meta-epochs, one global
        exploration schedule, the warm-up on a task's first visit, TD targets of the query loss from θ_i').
        ``inner_optimizer`` and ``batch_tasks=False``'s sequential order apply to the paper's loop
    :param meta_gradient_steps: meta-optimizer steps per meta-epoch, each on a fresh draw of
        ``query_batch_size`` query transitions per task (FOMAML) or towards the adapted weights (Reptile)
    :param warm_start_timesteps: environment steps, counted in ``total_timesteps``, for which ``learn``
        first trains θ as a multi-task DQN (the adaptation procedure's ``DQN`` on a copy of the env that
        draws a new task at every reset, with its own exploration schedule over these steps) before the
        first meta-epoch; 0 starts meta-training from θ's random initialisation
    :param adapt_layers: what adaptation trains, in the inner loop and in ``adapt``: ``"all"`` the whole
        Q-network, or ``"head"`` only its last linear layer, the body staying at θ (ANIL, Raghu et al.
        2020, https://arxiv.org/abs/1909.09157); the meta-update still moves all of θ
    :param adapt_kwargs: ``DQN`` constructor arguments of every adaptation (the inner loop's with
        ``inner_loop="adaptation"``, and ``adapt``'s) that replace the ones taken from this model, for
        example ``dict(policy_kwargs=dict(net_arch=[256, 256], optimizer_class=th.optim.Adam))`` to adapt
        with Adam under an SGD meta optimizer (``policy_kwargs`` of this model)
    :param info_keywords: keys of the env's ``info`` whose per-step mean over the support and the query
        phase of a meta-epoch is logged (as ``rollout/support_<key>`` and ``rollout/query_<key>``) when present
    :param batch_tasks: advance the ``meta_batch_size`` tasks of a meta-epoch in lockstep, each in its own copy
        of the env, with batched action selection and one batched TD update for all task networks (the
        fast default); ``False`` runs the tasks one after the other with the same code and the same results
        up to float rounding
    :param stats_window_size: Window size for the rollout logging, specifying the number of episodes to average
        the reported success rate, mean episode length, and mean reward over
    :param tensorboard_log: the log location for tensorboard (if None, no logging)
    :param policy_kwargs: additional arguments to be passed to the policy on creation
    :param verbose: Verbosity level: 0 for no output, 1 for info messages (such as device or wrappers used), 2 for
        debug messages
    :param seed: Seed for the pseudo random generators
    :param device: Device (cpu, cuda, ...) on which the code should be run.
        Setting it to auto, the code will be run on the GPU if possible.
    :param _init_setup_model: Whether or not to build the network at the creation of the instance
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {
        "MlpPolicy": MlpPolicy,
        "CnnPolicy": CnnPolicy,
        "MultiInputPolicy": MultiInputPolicy,
    }

    def __init__(
        self,
        policy: str | type[DQNPolicy],
        env: GymEnv | str,
        learning_rate: float | Schedule = 1e-4,
        buffer_size: int = 100_000,
        learning_starts: int = 100,
        batch_size: int = 32,
        tau: float = 1.0,
        gamma: float = 0.99,
        train_freq: int | tuple[int, str] = 4,
        gradient_steps: int = 1,
        replay_buffer_class: type[ReplayBuffer] | None = None,
        replay_buffer_kwargs: dict[str, Any] | None = None,
        optimize_memory_usage: bool = False,
        n_steps: int = 1,
        target_update_interval: int = 10_000,
        exploration_fraction: float = 0.1,
        exploration_initial_eps: float = 1.0,
        exploration_final_eps: float = 0.05,
        max_grad_norm: float = 10,
        meta_batch_size: int = 6,
        support_episodes: int = 50,
        query_episodes: int = 5,
        inner_learning_rate: float = 1e-4,
        inner_optimizer: str = "sgd",
        meta_algorithm: str = "fomaml",
        query_batch_size: int | None = None,
        inner_loop: str = "adaptation",
        meta_gradient_steps: int = 1,
        warm_start_timesteps: int = 0,
        adapt_layers: str = "all",
        adapt_kwargs: dict[str, Any] | None = None,
        info_keywords: tuple[str, ...] = ("aoi", "power"),
        batch_tasks: bool = True,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ) -> None:
        _check_meta_arguments(
            meta_batch_size=meta_batch_size,
            support_episodes=support_episodes,
            query_episodes=query_episodes,
            inner_learning_rate=inner_learning_rate,
            inner_optimizer=inner_optimizer,
            meta_algorithm=meta_algorithm,
            query_batch_size=query_batch_size,
            learning_rate=learning_rate,
            buffer_size=buffer_size,
            inner_loop=inner_loop,
            meta_gradient_steps=meta_gradient_steps,
            warm_start_timesteps=warm_start_timesteps,
            adapt_layers=adapt_layers,
        )
        super().__init__(
            policy,
            env,
            learning_rate=learning_rate,
            buffer_size=buffer_size,
            learning_starts=learning_starts,
            batch_size=batch_size,
            tau=tau,
            gamma=gamma,
            train_freq=train_freq,
            gradient_steps=gradient_steps,
            replay_buffer_class=replay_buffer_class,
            replay_buffer_kwargs=replay_buffer_kwargs,
            optimize_memory_usage=optimize_memory_usage,
            n_steps=n_steps,
            target_update_interval=target_update_interval,
            exploration_fraction=exploration_fraction,
            exploration_initial_eps=exploration_initial_eps,
            exploration_final_eps=exploration_final_eps,
            max_grad_norm=max_grad_norm,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            policy_kwargs=policy_kwargs,
            verbose=verbose,
            seed=seed,
            device=device,
            _init_setup_model=False,
        )
        self.meta_batch_size = meta_batch_size
        # Whether SB3 picks the buffer class (from the observation space and n_steps) or the user gave it.
        self._sb3_chose_buffer = replay_buffer_class is None
        self.support_episodes = support_episodes
        self.query_episodes = query_episodes
        self.inner_learning_rate = inner_learning_rate
        self.inner_optimizer = inner_optimizer
        self.meta_algorithm = meta_algorithm
        self.query_batch_size = query_batch_size
        self.inner_loop = inner_loop
        self.meta_gradient_steps = meta_gradient_steps
        self.warm_start_timesteps = warm_start_timesteps
        self.adapt_layers = adapt_layers
        self.adapt_kwargs = dict(adapt_kwargs or {})
        unknown = sorted(set(self.adapt_kwargs) - _DQN_ARGUMENTS - {"policy"})
        if unknown:
            raise ValueError(f"adapt_kwargs must hold DQN constructor arguments, got unknown {unknown}")
        self.info_keywords = tuple(info_keywords)
        self.batch_tasks = bool(batch_tasks)
        self._meta_epochs = 0
        self._meta_rng: np.random.Generator | None = None
        self._warm_start_learner: BatchedDQN | DQN | None = None  # the built-in warm start's, while it runs
        self._warm_start_steps = 0  # environment steps of the multi-task warm start so far
        self._lane_blocker: str | bool | None = False  # why the lanes cannot run this model (None: they can; False: unknown)
        if _init_setup_model:
            self._setup_model()

    # ------------------------------------------------------------------ set-up
    def _setup_model(self) -> None:
        super()._setup_model()
        # No shared replay buffer: every task's learner has its own (see ``replay_buffer``).
        self._lane_blocker = False
        if "inner_optimizer_name" in self.__dict__:  # a zip that keeps the inner optimizer's name under this key
            self.inner_optimizer = self.__dict__.pop("inner_optimizer_name")
        # The paper loop's task networks of one lane group: all tasks of a meta-batch at once, or one at a time
        # (the adaptation loop's task networks are its learners').
        if self.inner_loop == "paper":
            n_lanes = self.meta_batch_size if self.batch_tasks else 1
            self.task_q_nets = StackedQNetworks(self.q_net, n_lanes, requires_grad=True)
            self.task_q_nets_target = StackedQNetworks(self.q_net, n_lanes, requires_grad=False)
            self.lane_optimizer = StackedInnerOptimizer(
                self.task_q_nets.params, self.inner_optimizer, self.inner_learning_rate, self.max_grad_norm
            )
        self.task_buffers: dict[Hashable, ReplayBuffer] = {}
        self._lane_envs: list[gym.Env] = []
        if self._meta_rng is None:
            self._meta_rng = np.random.default_rng(self.seed)
        if self.env is not None:
            self._check_meta_env(self.env)

    def _check_paper_loop(self) -> None:
        """The paper's loop runs on the lockstep lanes only: refuse, by name, a model they cannot run exactly."""
        if self.inner_loop != "paper" or self.env is None:
            return
        reason = self.lane_blocker()
        if reason is not None:
            raise ValueError(
                f"inner_loop='paper' runs on the lockstep lanes only, and they cannot run this model exactly: {reason}. "
                f"Use inner_loop='adaptation' (the default), which runs any configuration SB3's DQN takes"
            )

    def set_env(self, env: GymEnv, force_reset: bool = True) -> None:
        """
        Checks the validity of the environment and, if it is coherent, sets it as the current environment
        (SB3's ``set_env``); it must also implement the task protocol, and the lanes then copy it afresh.
        The task stream does not depend on the env: it follows this model's own random stream.

        :param env: The environment for learning a policy, whose base envs implement the task protocol
        :param force_reset: Force call to ``reset()`` before training to avoid unexpected behavior.
            See https://github.com/DLR-RM/stable-baselines3/issues/597
        """
        super().set_env(env, force_reset=force_reset)
        assert self.env is not None
        self._lane_envs = []
        self._lane_blocker = False
        self._check_meta_env(self.env)

    @property  # type: ignore[override]
    def replay_buffer(self) -> Any:
        """
        MetaDQN keeps no replay buffer of its own: with ``inner_loop="adaptation"`` every task's learner starts
        with an empty buffer in every meta-epoch, so there is none (None); with ``"paper"`` it is the dict of
        per-task buffers that persist across meta-epochs (``task_buffers``), which ``save_replay_buffer`` saves.
        """
        if getattr(self, "_setting_up", False):
            return None
        return self.task_buffers if getattr(self, "inner_loop", None) == "paper" and hasattr(self, "task_buffers") else None

    @replay_buffer.setter
    def replay_buffer(self, value: Any) -> None:
        """SB3 builds (and loads) one shared buffer; MetaDQN's buffers are per task, so that one is dropped."""

    def save_replay_buffer(self, path: str | pathlib.Path | io.BufferedIOBase) -> None:
        """
        With ``inner_loop="paper"``: save the per-task replay buffers (what a resumed meta-training needs),
        as ``save_task_buffers``. With ``"adaptation"`` a resumed meta-training needs no buffer (each task's
        learner starts empty), and this raises a ``ValueError`` rather than write an empty file.
        """
        if self.inner_loop != "paper":
            raise ValueError(
                f"inner_loop={self.inner_loop!r} keeps no replay buffer between meta-epochs (each task's learner starts "
                f"with an empty one), so a resumed meta-training needs none and there is nothing to save; "
                f"MetaDQN.save keeps everything it needs"
            )
        save_to_pkl(path, self.task_buffers, self.verbose)

    def load_replay_buffer(self, path: str | pathlib.Path | io.BufferedIOBase, truncate_last_traj: bool = True) -> None:
        """Load per-task replay buffers written by ``save_replay_buffer`` (``inner_loop="paper"`` only)."""
        if self.inner_loop != "paper":
            raise ValueError(
                f"inner_loop={self.inner_loop!r} keeps no replay buffer between meta-epochs: there is none to load"
            )
        self._load_buffers(load_from_pkl(path, self.verbose))

    def _check_meta_env(self, env: VecEnv) -> None:
        if self.warm_start_timesteps > 0 and base_dummy_vec_env(env) is None:
            raise ValueError(
                f"warm_start_timesteps={self.warm_start_timesteps} draws a new task at every reset of the env's own "
                f"envs, which needs them in this process (a DummyVecEnv, wrapped or not), got {type(env).__name__}; "
                f"use a DummyVecEnv or warm_start_timesteps=0"
            )
        missing = [name for name in TASK_PROTOCOL if not env.has_attr(name)]
        if missing:
            base = type(env.get_attr("unwrapped", indices=[0])[0]).__name__
            raise ValueError(
                f"env must implement the task protocol {TASK_PROTOCOL} on its base env; {base} lacks {missing}. "
                f"The protocol: sample_tasks(n) returns n distinct tasks of the env's pool, drawn from a generator that "
                f"reset(seed=...) reseeds (as Gymnasium's np_random is); set_task(task) selects a task, takes effect at the "
                f"next reset and persists across resets until the next set_task; get_task() returns the selected task. "
                f"A task is any picklable value (tasks that are not hashable are told apart by their pickled bytes)"
            )
        try:
            tasks = env.env_method("sample_tasks", self.meta_batch_size, indices=[0])[0]
        except ValueError as error:
            raise ValueError(
                f"meta_batch_size={self.meta_batch_size} distinct tasks could not be sampled from the env's task pool: {error}"
            ) from error
        distinct = len({_task_key(task) for task in tasks})
        if len(tasks) != self.meta_batch_size or distinct != self.meta_batch_size:
            raise ValueError(
                f"meta_batch_size must be at most the number of distinct tasks in the env's pool; sample_tasks("
                f"{self.meta_batch_size}) returned {distinct} distinct tasks"
            )
        self._check_paper_loop()

    # ------------------------------------------------------------------ meta-training
    def learn(
        self: SelfMetaDQN,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 1,
        tb_log_name: str = "MetaDQN",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfMetaDQN:
        """
        Meta-train for at least ``total_timesteps`` environment steps (support and query), in whole
        meta-epochs.

        :param total_timesteps: The total number of environment steps to train on
        :param callback: callback(s) called at every environment step with state of the algorithm.
        :param log_interval: dump the logs every ``log_interval`` meta-epochs (None: never)
        :param tb_log_name: the name of the run for TensorBoard logging
        :param reset_num_timesteps: whether or not to reset the current timestep number (used in logging)
        :param progress_bar: Display a progress bar using tqdm and rich.
        :return: the trained model
        """
        total_timesteps, callback = self._setup_learn(
            total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar
        )
        callback.on_training_start(locals(), globals())
        assert self.env is not None, "You must set the environment before calling learn()"
        # The multi-task warm start comes before the first meta-epoch only, whole: one learner for all of
        # ``warm_start_timesteps``, whatever ``total_timesteps`` is (as a meta-epoch is whole).
        warm_start = self.warm_start_timesteps - self._warm_start_steps
        if self._meta_epochs == 0 and warm_start > 0:
            start = self.num_timesteps
            if self._lanes_can_run():
                finished = multitask_warm_start(self, warm_start, callback)
            else:
                finished = general_warm_start(self, warm_start, callback)
            # A warm start stopped by the callback is over all the same: θ keeps what it learnt, and the next
            # ``learn`` meta-trains from there rather than start a second, fresh learner.
            self._warm_start_steps = (
                self.warm_start_timesteps if not finished else self._warm_start_steps + self.num_timesteps - start
            )
            if not finished:
                callback.on_training_end()
                return self
        while self.num_timesteps < total_timesteps:
            if not self._meta_epoch(callback):
                break
            if log_interval is not None and self._meta_epochs % log_interval == 0:
                self.dump_logs()
        # What SB3's DQN leaves in the logger between two dumps (its last ``train`` call records it).
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        callback.on_training_end()
        return self

    def _setup_learn(
        self,
        total_timesteps: int,
        callback: MaybeCallback = None,
        reset_num_timesteps: bool = True,
        tb_log_name: str = "run",
        progress_bar: bool = False,
    ) -> tuple[int, BaseCallback]:
        """SB3's ``_setup_learn``; its truncation of a shared memory-optimised buffer has no buffer to act on here."""
        self._setting_up = True
        try:
            return super()._setup_learn(total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar)
        finally:
            self._setting_up = False

    def _init_callback(self, callback: MaybeCallback, progress_bar: bool = False) -> BaseCallback:
        """SB3's ``_init_callback``, whose progress bar grows to the steps of the last whole meta-epoch."""
        callback = super()._init_callback(callback, progress_bar=False)
        if progress_bar:
            callback = CallbackList([callback, _WholeEpochsProgressBar()])
            callback.init_callback(self)
        return callback

    def train(self, gradient_steps: int, batch_size: int = 100) -> None:
        """
        Not a MetaDQN operation: ``DQN.train`` takes TD steps on one shared replay buffer, which MetaDQN does
        not have. ``learn`` trains θ by meta-updates, and ``adapt`` returns a plain ``DQN`` whose ``train`` works.
        """
        raise ValueError(
            f"MetaDQN.train(gradient_steps={gradient_steps}) does not exist: θ is trained by the meta-updates of learn, "
            f"and there is no shared replay buffer to take TD steps on; adapt(env, ...) returns a plain DQN that has one"
        )

    def _meta_epoch(self, callback: BaseCallback) -> bool:
        """One meta-epoch (steps 1 to 5 of the class docstring); False when a callback stopped training."""
        assert self.env is not None and self._meta_rng is not None
        # Before any random draw of the epoch, so that a callback here (a resume checkpoint) sees the
        # state between two meta-epochs.
        callback.on_rollout_start()
        tasks = self._draw_tasks()
        # ε follows the schedule once per meta-epoch (the paper's loop), so that every task of the epoch explores alike.
        self._update_current_progress_remaining(self.num_timesteps, self._total_timesteps)
        self.exploration_rate = self.exploration_schedule(self._current_progress_remaining)
        # One random stream per task of the epoch (actions, minibatches, env seeds): the tasks then do
        # the same on every path, in lockstep or one after the other.
        seeds = [int(seed) for seed in self._meta_rng.integers(2**31 - 1, size=self.meta_batch_size)]
        stats = _EpochStats(self.info_keywords)
        if self.inner_loop == "paper":
            run = paper_meta_epoch(self, tasks, seeds, callback, stats)
        elif self._lanes_can_run():
            run = lane_meta_epoch(self, tasks, seeds, callback, stats)
        else:
            run = general_meta_epoch(self, tasks, seeds, callback, stats)
        if run is None:
            return False
        if run.exploration_rate is not None:
            self.exploration_rate = run.exploration_rate  # logged: the adaptations' final ε
        callback.on_rollout_end()
        self._meta_updates(run.query_losses, run.adapted, stats, run.buffers_from)
        self._end_meta_epoch(stats)
        return True

    def _draw_tasks(self) -> list[Any]:
        """
        Step 1: ``meta_batch_size`` distinct tasks from ``sample_tasks`` of env 0, right after a reset of it
        with a seed of this model's own stream, so that the tasks follow the model's seed (and its saved
        state) whatever else resets, checks or reloads the env.
        """
        assert self.env is not None and self._meta_rng is not None
        seed = int(self._meta_rng.integers(2**31 - 1))
        self.env.env_method("reset", seed=seed, indices=[0])
        return self.env.env_method("sample_tasks", self.meta_batch_size, indices=[0])[0]

    def _meta_updates(
        self,
        query_losses: Sequence[Callable[..., tuple[float, list[th.Tensor] | None]]],
        adapted: list[list[th.Tensor]],
        stats: _EpochStats,
        buffers_from: list[th.nn.Module] | None = None,
    ) -> None:
        """
        Step 5, ``meta_gradient_steps`` times, on either path: each FOMAML step on a fresh draw of query
        transitions (``query_losses[i](with_gradient=...)`` of task i), Reptile towards the ``adapted`` weights;
        θ's buffers first take the mean of ``buffers_from``'s, where given.
        """
        with_gradient = self.meta_algorithm == "fomaml"
        for meta_step in range(self.meta_gradient_steps):
            task_gradients: list[list[th.Tensor]] = []
            if self.query_episodes > 0:
                for task_query_loss in query_losses:
                    loss, gradients = task_query_loss(with_gradient=with_gradient)
                    if meta_step == 0:
                        stats.meta_losses.append(loss)
                    if gradients is not None:
                        task_gradients.append(gradients)
            if self.meta_algorithm == "fomaml":
                meta_gradient = fomaml_meta_gradient(task_gradients)
            else:
                meta_gradient = reptile_meta_gradient(list(self.q_net.parameters()), adapted)
            if meta_step == 0 and buffers_from is not None:
                self._average_buffers(buffers_from)
            self._apply_meta_gradient(meta_gradient)

    def _average_buffers(self, adapted: list[th.nn.Module]) -> None:
        """
        θ's buffers (batch-norm running statistics and the like) take the mean of the tasks' adapted ones
        (integer counters their rounded mean): the meta-gradient moves parameters only.
        """
        with th.no_grad():
            for name, buffer in self.q_net.named_buffers():
                values = th.stack([dict(net.named_buffers())[name].to(th.float64) for net in adapted]).mean(dim=0)
                buffer.copy_(values.round() if not buffer.is_floating_point() else values)

    def _end_meta_epoch(self, stats: _EpochStats) -> None:
        self._meta_epochs += 1
        stats.record(self.logger)
        self.logger.record("train/meta_epochs", self._meta_epochs)
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("rollout/exploration_rate", self.exploration_rate)

    def _lane_env(self, slot: int) -> gym.Env:
        """The env copy of lane ``slot`` (``sb3_maml.metadqn.adaptation_loop.lane_env``), for resume checkpoints."""
        return lane_env(self, slot)

    def _lanes_can_run(self) -> bool:
        """Whether the lockstep lanes compute this model's meta-epoch exactly (``lane_blocker``)."""
        return self.lane_blocker() is None

    def lane_blocker(self) -> str | None:
        """
        Why the lockstep lanes (the fast path) cannot run this model's inner loop exactly as lone SB3 learners
        would, or None where they can: the env must be one copyable env in a bare ``DummyVecEnv``, and θ's
        Q-network and the adaptation learner must pass ``sb3_maml.common.batched_dqn.lane_incompatibility``
        (an allowlist). Where they cannot, ``inner_loop="adaptation"`` runs the general path; the paper's loop
        runs on the lanes only and refuses the model.
        """
        if self._lane_blocker is not False:
            return self._lane_blocker  # type: ignore[return-value]
        assert self.env is not None
        reason: str | None
        if type(self.env) is not DummyVecEnv or self.env.num_envs != 1:
            reason = f"env is a {type(self.env).__name__} with num_envs={self.env.num_envs}, not a bare DummyVecEnv of one env"
        elif (reason := q_network_incompatibility(self.q_net)) is None:
            try:
                probe_env = lane_env(self, 0)
            except ValueError as error:
                reason = str(error)
            else:
                with _global_random_state_kept():  # the probe's construction draws initial weights
                    probe = self.make_adaptation_model(
                        probe_env, initialization="meta", seed=None, tensorboard_log=None, verbose=0
                    )
                reason = lane_incompatibility(probe)
                self._lane_envs = []  # the lanes copy the env when they first run, as it stands then
        self._lane_blocker = reason
        return reason

    def _apply_meta_gradient(self, meta_gradient: list[th.Tensor]) -> None:
        """Step 5: ``θ <- MetaOptimizer(θ, g)``, then the policy's target network follows θ."""
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)
        self.policy.optimizer.zero_grad()
        for param, grad in zip(self.q_net.parameters(), meta_gradient, strict=True):
            param.grad = grad.clone()
        if self.meta_algorithm == "fomaml":
            th.nn.utils.clip_grad_norm_(self.q_net.parameters(), self.max_grad_norm)
        self.policy.optimizer.step()
        self.policy.optimizer.zero_grad()
        self.q_net_target.load_state_dict(self.q_net.state_dict())
        self.policy.set_training_mode(False)
        self._n_updates += 1

    def current_q_net_state(self) -> dict[str, th.Tensor]:
        """
        A copy of θ's weights as they stand now: the Q-network's or, during the built-in multi-task
        warm start (``warm_start_timesteps``), the warm-start learner's, which θ takes when it ends.
        A callback that records θ during ``learn`` reads it here.
        """
        learner = self._warm_start_learner
        if isinstance(learner, BatchedDQN):
            return learner.q_net_state(0)
        if learner is not None:
            return {name: value.detach().clone() for name, value in learner.q_net.state_dict().items()}
        return {name: value.detach().clone() for name, value in self.q_net.state_dict().items()}

    # ------------------------------------------------------------------ adaptation
    def adaptation_kwargs(self, **dqn_overrides: Any) -> dict[str, Any]:
        """
        The ``DQN`` constructor arguments of adaptation: this model's DQN arguments, with
        ``learning_rate`` set to ``inner_learning_rate`` (α), updated with ``adapt_kwargs`` and then
        with ``dqn_overrides``.

        :param dqn_overrides: DQN constructor arguments that replace the adaptation defaults
        :return: the keyword arguments, ``policy`` among them, for ``sb3_maml.make_dqn``
        """
        unknown = sorted(set(dqn_overrides) - _DQN_ARGUMENTS - {"policy"})
        if unknown:
            raise ValueError(f"dqn_overrides must be DQN constructor arguments, got unknown {unknown}")
        dqn_overrides = {**getattr(self, "adapt_kwargs", {}), **dqn_overrides}
        kwargs: dict[str, Any] = {name: getattr(self, name) for name in _ADAPTATION_ARGUMENTS}
        kwargs["stats_window_size"] = self._stats_window_size
        train_freq = self.train_freq
        kwargs["train_freq"] = (
            (train_freq.frequency, train_freq.unit.value) if isinstance(train_freq, TrainFreq) else train_freq
        )
        kwargs["learning_rate"] = self.inner_learning_rate
        kwargs["policy_kwargs"] = dict(self.policy_kwargs)
        kwargs["replay_buffer_kwargs"] = dict(self.replay_buffer_kwargs)
        if self.n_steps > 1 and self._sb3_chose_buffer and self.replay_buffer_class is NStepReplayBuffer:
            # SB3 chose the n-step buffer itself from n_steps: so does the learner, from the same n_steps.
            kwargs["replay_buffer_class"] = None
            for name in ("n_steps", "gamma"):
                kwargs["replay_buffer_kwargs"].pop(name, None)
        kwargs["policy"] = self.policy_class
        kwargs.update(dqn_overrides)
        return kwargs

    def make_adaptation_model(self, env: GymEnv, initialization: str = "meta", **dqn_overrides: Any) -> DQN:
        """
        A plain, untrained SB3 ``DQN`` for fine-tuning on ``env``, with the arguments of
        ``adaptation_kwargs`` and a fresh replay buffer.

        :param env: the env of the new task
        :param initialization: ``"meta"`` starts from the meta-learned weights θ (target = θ);
            ``"random"`` keeps the DQN's own random initialisation: the baseline arm, which differs
            from the meta arm only in its initial weights
        :param dqn_overrides: DQN constructor arguments that replace the adaptation defaults

        With ``adapt_layers="head"`` every parameter of the Q-network but its last linear layer's has
        ``requires_grad=False``, so that SB3's ``DQN.train`` trains the head only (a saved and reloaded
        model trains every layer again).
        """
        if initialization not in INITIALIZATIONS:
            raise ValueError(f"initialization must be one of {INITIALIZATIONS}, got {initialization!r}")
        kwargs = self.adaptation_kwargs(**dqn_overrides)
        model = make_dqn(env, kwargs, self.q_net.state_dict() if initialization == "meta" else None)
        return freeze_body(model, self.adapt_layers)

    def make_baseline(self, env: GymEnv, **dqn_overrides: Any) -> DQN:
        """
        The random-initialisation baseline: ``make_adaptation_model(env, initialization="random", ...)``.

        :param env: the env of the new task
        :param dqn_overrides: DQN constructor arguments that replace the adaptation defaults
        :return: an untrained plain ``DQN`` with its own random initial weights
        """
        return self.make_adaptation_model(env, initialization="random", **dqn_overrides)

    def adapt(
        self,
        env: GymEnv,
        n_episodes: int | None = None,
        total_timesteps: int | None = None,
        callback: MaybeCallback = None,
        initialization: str = "meta",
        progress_bar: bool = False,
        **dqn_overrides: Any,
    ) -> DQN:
        """
        Fine-tune on a new task and return the plain SB3 ``DQN`` that did it.

        The DQN starts from θ (its target network too), gets a fresh replay buffer and uses this
        model's DQN arguments with ``learning_rate = inner_learning_rate`` (see ``adaptation_kwargs``).
        A ``VecNormalize`` env normalises with its own statistics, as SB3 uses it: a fresh one starts from
        zero statistics, not from those of the env MetaDQN meta-trained on; to adapt with those, load them
        into it first (``VecNormalize.load``, or copy ``obs_rms`` and ``ret_rms``) and set ``training`` as
        you want it.

        :param env: the env of the new task (the task protocol is not needed)
        :param n_episodes: the adaptation budget in episodes (the paper's shots)...
        :param total_timesteps: ... or in environment steps; give exactly one of the two
        :param callback: callback(s) for ``DQN.learn``
        :param initialization: ``"meta"`` (θ) or ``"random"`` (the baseline)
        :param progress_bar: show a progress bar
        :param dqn_overrides: DQN constructor arguments that replace the adaptation defaults
        """
        if (n_episodes is None) == (total_timesteps is None):
            raise ValueError(
                f"give exactly one of n_episodes and total_timesteps, got n_episodes={n_episodes!r}, "
                f"total_timesteps={total_timesteps!r}"
            )
        model = self.make_adaptation_model(env, initialization=initialization, **dqn_overrides)
        return learn_episodes(model, n_episodes, total_timesteps, callback=callback, progress_bar=progress_bar)

    def adapt_batched(
        self,
        envs: Sequence[GymEnv],
        n_episodes: int | None = None,
        total_timesteps: int | None = None,
        initialization: str = "meta",
        seeds: Sequence[int | None] | None = None,
        **dqn_overrides: Any,
    ) -> list[DQN]:
        """
        ``adapt`` on many envs at once: the DQN that ``adapt(envs[k], ..., seed=seeds[k])`` would build
        for each env, all fine-tuned in lockstep by ``BatchedDQN`` (one batched forward and one batched
        TD update for all of them), each as a lone ``DQN.learn`` would train it.

        :param envs: the envs of the new tasks, one learner each (same spaces)
        :param n_episodes: the adaptation budget of each learner in episodes...
        :param total_timesteps: ... or in environment steps; give exactly one of the two
        :param initialization: ``"meta"`` (θ) or ``"random"`` (the baseline), for every learner
        :param seeds: the seed of each learner (default: this model's ``seed`` for all)
        :param dqn_overrides: DQN constructor arguments that replace the adaptation defaults
        :return: the fine-tuned plain SB3 ``DQN`` models, in the order of ``envs``
        """
        seeds = [self.seed] * len(envs) if seeds is None else list(seeds)
        if len(seeds) != len(envs):
            raise ValueError(f"seeds must hold one seed per env ({len(envs)}), got {len(seeds)}")
        models = [
            self.make_adaptation_model(env, initialization=initialization, **{"seed": seed, **dqn_overrides})
            for env, seed in zip(envs, seeds, strict=True)
        ]
        if lanes_can_train(models):
            return BatchedDQN(models).learn(total_timesteps=total_timesteps, n_episodes=n_episodes)
        # SB3's own learn for each, one after the other, each built right before it trains (the global random
        # streams as its construction seeds them): exactly the lone ``adapt`` of each env.
        del models
        return [
            self.adapt(env, n_episodes, total_timesteps, initialization=initialization, **{"seed": seed, **dqn_overrides})
            for env, seed in zip(envs, seeds, strict=True)
        ]

    # ------------------------------------------------------------------ persistence
    def _excluded_save_params(self) -> list[str]:
        return [
            *super()._excluded_save_params(),
            "task_q_nets",
            "task_q_nets_target",
            "lane_optimizer",
            "task_buffers",
            "_lane_envs",
            "_warm_start_learner",
            "_lane_blocker",
            "_setting_up",
        ]

    @classmethod
    def load(  # type: ignore[override]
        cls: type[SelfMetaDQN],
        path: str | pathlib.Path | io.BufferedIOBase,
        env: GymEnv | None = None,
        device: th.device | str = "auto",
        custom_objects: dict[str, Any] | None = None,
        print_system_info: bool = False,
        force_reset: bool = True,
        **kwargs: Any,
    ) -> SelfMetaDQN:
        """
        Load a MetaDQN from a zip file written by ``MetaDQN.save`` (SB3's ``load``, arguments alike).
        A zip of another algorithm, such as a plain SB3 ``DQN``, is refused with a ``ValueError``: it
        holds none of MetaDQN's settings, which would otherwise silently take their defaults.

        :param path: path to the file (or a file-like) where to load the model from
        :param env: the environment to run the loaded model on (it may be None to predict only, but
            ``learn`` needs one with the task protocol)
        :param device: Device on which the code should run.
        :param custom_objects: objects to replace upon loading, as in SB3's ``load``
        :param print_system_info: whether to print the system info of the saved model and the current one
        :param force_reset: force a call to ``reset()`` before training, as in SB3's ``load``
        :param kwargs: extra arguments to change the model when loading
        :return: the loaded MetaDQN
        """
        saved = _saved_data_keys(path)
        if saved is not None and "meta_batch_size" not in saved:
            raise ValueError(
                f"path={path!r} holds a model saved by another algorithm (a plain SB3 DQN or the like), not by "
                f"MetaDQN: it has none of MetaDQN's settings (meta_batch_size, support_episodes, ...). Load it with "
                f"its own class, for example stable_baselines3.DQN.load, and to meta-train from its weights build a "
                f"MetaDQN with the same policy_kwargs and copy them with model.q_net.load_state_dict(dqn.q_net.state_dict())"
            )
        model = super().load(
            path,
            env=env,
            device=device,
            custom_objects=custom_objects,
            print_system_info=print_system_info,
            force_reset=force_reset,
            **kwargs,
        )
        if saved is not None:
            # Zips saved before these settings existed were meta-trained with the paper's loop and its defaults.
            for name, before in (
                ("inner_loop", "paper"),
                ("meta_gradient_steps", 1),
                ("warm_start_timesteps", 0),
                ("adapt_layers", "all"),
                ("adapt_kwargs", {}),
            ):
                if name not in saved:
                    setattr(model, name, before)
            if "_warm_start_steps" not in saved:  # the warm start had run where a meta-epoch had
                model._warm_start_steps = model.num_timesteps if model._meta_epochs == 0 else model.warm_start_timesteps
        return model

    def save_task_buffers(self, path: str) -> None:
        """
        Save the per-task replay buffers of ``inner_loop="paper"`` (they are not part of ``save``) as a pickle file.

        :param path: the file to write
        """
        save_to_pkl(path, self.task_buffers, self.verbose)

    def load_task_buffers(self, path: str) -> None:
        """
        Load per-task replay buffers saved with ``save_task_buffers``.

        :param path: the file to read
        """
        self._load_buffers(load_from_pkl(path, self.verbose))

    def _load_buffers(self, buffers: Any) -> None:
        if not isinstance(buffers, dict) or not all(isinstance(b, ReplayBuffer) for b in buffers.values()):
            raise ValueError(f"path must hold a dict of replay buffers written by save_task_buffers, got {type(buffers)}")
        for buffer in buffers.values():
            buffer.device = self.device
        self.task_buffers = buffers
