"""
Lanes: several independent Q-learners advanced in lockstep.

Each learner runs in a *lane*: its own env, its own replay buffer and its own slice of a stack of
Q-network weights. ``MetaDQN`` runs the tasks of a meta-batch in lanes (they are independent during
the support and query phases) and ``BatchedDQN`` runs independent SB3 DQN learners in them: one
env step across the lanes, one batched forward for action selection and one batched TD update for
all networks replace separate loops. With a single lane the same code is the plain loop.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
import torch as th
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.preprocessing import preprocess_obs
from stable_baselines3.common.torch_layers import FlattenExtractor
from stable_baselines3.dqn.policies import QNetwork
from torch import nn
from torch.func import functional_call
from torch.nn import functional as F
from torch.optim.adam import adam


class StackedBatch(NamedTuple):
    """Minibatches of several lanes, stacked along a leading lane dimension."""

    observations: th.Tensor  # (lanes, batch, *obs_shape)
    actions: th.Tensor  # (lanes, batch, 1), int64
    next_observations: th.Tensor
    rewards: th.Tensor  # (lanes, batch, 1)
    dones: th.Tensor  # (lanes, batch, 1): terminations only, time-outs excluded


class StackedQNetworks:
    """
    ``n_lanes`` sets of weights of one Q-network architecture, stacked along a leading dimension.

    A plain MLP (SB3's ``MlpPolicy``: flatten, then linear layers and activations) is evaluated with
    batched matrix multiplies; any other network with ``torch.func.vmap`` over ``functional_call``.
    """

    def __init__(self, template: QNetwork, n_lanes: int, requires_grad: bool) -> None:
        self.template = template
        self.n_lanes = n_lanes
        self.names = [name for name, _ in template.named_parameters()]
        self.params = [
            th.zeros((n_lanes, *param.shape), dtype=param.dtype, device=param.device).requires_grad_(requires_grad)
            for _, param in template.named_parameters()
        ]
        self._mlp = _mlp_plan(template)

    def load_(self, source: nn.Module, lanes: slice | None = None) -> None:
        """Copy the weights of ``source`` into the given lanes (all by default), in place."""
        index = slice(None) if lanes is None else lanes
        with th.no_grad():
            for stacked, param in zip(self.params, source.parameters(), strict=True):
                stacked[index].copy_(param)

    def copy_from_(self, other: StackedQNetworks, lanes: th.Tensor | None = None, tau: float = 1.0) -> None:
        """Polyak update ``self <- (1 - tau) self + tau other`` on the lanes selected by the boolean mask ``lanes``."""
        with th.no_grad():
            if lanes is not None:
                lanes = lanes.to(self.params[0].device)
            for target, source in zip(self.params, other.params, strict=True):
                update = source if tau >= 1 else (1 - tau) * target + tau * source
                if lanes is None:
                    target.copy_(update)
                else:
                    target[lanes] = update[lanes]

    def forward(self, obs: th.Tensor, params: list[th.Tensor] | None = None) -> th.Tensor:
        """Q-values ``(lanes, batch, n_actions)`` of observations ``(lanes, batch, *obs_shape)``."""
        params = self.params if params is None else params
        if self._mlp is not None:
            # SB3's own input preprocessing (uint8 images / 255, ...), as ``QNetwork.extract_features`` does.
            features = preprocess_obs(obs, self.template.observation_space, self.template.normalize_images)
            assert isinstance(features, th.Tensor)  # the lanes take Box observations only (Dict ones take the general path)
            # Feature-major layout (lanes, features, batch): ``W x + b`` as one batched matmul per layer,
            # whose weight gradients come out dense (no transposed copy before the optimizer step).
            x = features.flatten(start_dim=2).transpose(1, 2)
            for step in self._mlp:
                if isinstance(step, int):
                    weight, bias = params[step], params[step + 1]
                    x = th.baddbmm(bias.unsqueeze(2), weight, x)
                else:
                    x = step(x)  # an elementwise activation
            return x.transpose(1, 2)
        names = self.names

        def single(lane_params: tuple[th.Tensor, ...], lane_obs: th.Tensor) -> th.Tensor:
            return functional_call(self.template, dict(zip(names, lane_params, strict=True)), (lane_obs,))

        # The generic path calls ``QNetwork.forward``, which preprocesses the observations itself.
        return th.vmap(single)(tuple(params), obs)


# Parameterless layers that act elementwise, so that any memory layout of the activations will do.
_ELEMENTWISE = (
    nn.Identity,
    nn.ReLU,
    nn.ReLU6,
    nn.LeakyReLU,
    nn.ELU,
    nn.SELU,
    nn.CELU,
    nn.GELU,
    nn.SiLU,
    nn.Mish,
    nn.Tanh,
    nn.Sigmoid,
    nn.Softplus,
    nn.Hardtanh,
    nn.Hardswish,
    nn.Hardsigmoid,
)


def _mlp_plan(q_net: QNetwork) -> list[int | nn.Module] | None:
    """Layer plan of a flatten-then-MLP Q-network (parameter index per linear layer), or None."""
    if not isinstance(q_net.features_extractor, FlattenExtractor) or not isinstance(q_net.q_net, nn.Sequential):
        return None
    plan: list[int | nn.Module] = []
    index = 0
    for module in q_net.q_net:
        if isinstance(module, nn.Linear) and module.bias is not None:
            plan.append(index)
            index += 2
        elif isinstance(module, _ELEMENTWISE):
            plan.append(module)
        else:
            return None
    return plan


class StackedInnerOptimizer:
    """
    SGD or Adam on stacked weights, lane by lane: each lane clips its own gradient norm (as
    ``clip_grad_norm_`` does for one network), keeps its own Adam moments and step count, and only
    the lanes in ``mask`` move. Matches ``torch.optim.SGD`` / ``torch.optim.Adam`` with default
    arguments; Adam runs as torch's own functional Adam (its fused kernel on CPU and CUDA) over the
    lanes' slices, one pass over memory per step instead of a dozen elementwise ones.
    """

    def __init__(
        self, params: list[th.Tensor], kind: str, learning_rate: float | Sequence[float], max_grad_norm: float
    ) -> None:
        self.params = params
        self.kind = kind
        # One rate for every lane, or one rate per lane.
        self.learning_rate = learning_rate
        self.max_grad_norm = max_grad_norm
        self.n_lanes = params[0].shape[0]
        device = params[0].device
        # Every state tensor lives on the parameters' device (CUDA included).
        self.exp_avg = [th.zeros_like(p) for p in params] if kind == "adam" else []
        self.exp_avg_sq = [th.zeros_like(p) for p in params] if kind == "adam" else []
        # Adam's step counts as torch keeps them (a float32 "step" per parameter), for all lanes at once.
        self._steps = [th.zeros(self.n_lanes, dtype=th.float32, device=device) for _ in params]
        self._fused = device.type in ("cpu", "cuda", "meta")  # where torch has the fused kernel (meta: shapes only)
        self._lane_states = [
            [(p[k], m[k], v[k], s[k]) for p, m, v, s in zip(params, self.exp_avg, self.exp_avg_sq, self._steps, strict=True)]
            for k in range(self.n_lanes if kind == "adam" else 0)
        ]

    @property
    def steps(self) -> th.Tensor:
        """The Adam step count of each lane."""
        return self._steps[0]

    def set_steps(self, lane: int, value: float) -> None:
        """Set the Adam step count of one lane (as when loading an optimizer state)."""
        for steps in self._steps:
            steps[lane] = value

    def reset(self) -> None:
        """A fresh state, as for a new task network."""
        for state in (*self._steps, *self.exp_avg, *self.exp_avg_sq):
            state.zero_()

    def _rates(self) -> list[float]:
        rate = self.learning_rate
        return [float(r) for r in rate] if isinstance(rate, Sequence | np.ndarray) else [float(rate)] * self.n_lanes

    def step(self, grads: list[th.Tensor], mask: th.Tensor) -> None:
        """One step of the lanes selected by the boolean ``mask``; ``grads`` (stacked like the weights) are consumed."""
        n_lanes = self.n_lanes
        device = self.params[0].device
        lanes = np.flatnonzero(mask.cpu().numpy())
        mask = mask.to(device)
        with th.no_grad():
            # Batched matmuls hand back transposed (non-contiguous) weight gradients: one dense copy serves
            # the norms below and the fused kernel, which needs dense tensors.
            grads = [grad.contiguous() for grad in grads]
            norms = th.stack([g.view(n_lanes, -1).norm(dim=1) for g in grads]).norm(dim=0)
            clip = (self.max_grad_norm / (norms + 1e-6)).clamp(max=1.0)
            if self.kind == "sgd":
                lane_rates = th.as_tensor(self._rates(), dtype=clip.dtype, device=device)
                lane_scale = th.where(mask, clip * lane_rates, th.zeros_like(clip))
                for param, grad in zip(self.params, grads, strict=True):
                    param.sub_(grad * lane_scale.view((n_lanes,) + (1,) * (param.dim() - 1)))
                return
            for grad in grads:
                grad.mul_(clip.view((n_lanes,) + (1,) * (grad.dim() - 1)))
            rates = self._rates()
            for rate in sorted({rates[k] for k in lanes}):
                group = [k for k in lanes if rates[k] == rate]
                states = [state for k in group for state in self._lane_states[k]]
                lane_grads = [grad[k] for k in group for grad in grads]
                adam(
                    [state[0] for state in states],
                    lane_grads,
                    [state[1] for state in states],
                    [state[2] for state in states],
                    [],
                    [state[3] for state in states],
                    foreach=False,
                    fused=self._fused,
                    amsgrad=False,
                    beta1=0.9,
                    beta2=0.999,
                    lr=rate,
                    weight_decay=0.0,
                    eps=1e-8,
                    maximize=False,
                )


def td_losses(
    online: StackedQNetworks,
    target: StackedQNetworks | None,
    batch: StackedBatch,
    gamma: float,
    params: list[th.Tensor] | None = None,
    target_params: list[th.Tensor] | None = None,
) -> th.Tensor:
    """
    Per-lane DQN TD loss (SB3's Huber loss, eq. ``task_spec_loss``), shape ``(lanes,)``; with
    ``target=None`` the TD targets come from ``target_params`` (weights of ``online``'s architecture,
    stacked like ``params``) or, without them, from the online weights themselves (eq. ``loss_each_task``).
    """
    with th.no_grad():
        if target is None and target_params is not None:
            next_q = online.forward(batch.next_observations, target_params)
        elif target is None:
            next_q = online.forward(batch.next_observations, None if params is None else [p.detach() for p in params])
        else:
            next_q = target.forward(batch.next_observations)
        next_q_values = next_q.max(dim=2, keepdim=True).values
        target_q_values = batch.rewards + (1 - batch.dones) * gamma * next_q_values
    current = online.forward(batch.observations, params).gather(2, batch.actions)
    return F.smooth_l1_loss(current, target_q_values, reduction="none").mean(dim=(1, 2))


def buffer_add(
    buffer: ReplayBuffer,
    obs: np.ndarray,
    next_obs: np.ndarray,
    action: int,
    reward: float,
    done: bool,
    timeout: bool,
) -> int:
    """Write one transition into an SB3 ``ReplayBuffer`` of one env and return its position."""
    pos = buffer.pos
    buffer.observations[pos, 0] = obs
    if buffer.optimize_memory_usage:  # ``ReplayBuffer.add``: the next observation goes in the following slot
        buffer.observations[(pos + 1) % buffer.buffer_size, 0] = next_obs
    else:
        buffer.next_observations[pos, 0] = next_obs
    buffer.actions[pos, 0] = action
    buffer.rewards[pos, 0] = reward
    buffer.dones[pos, 0] = done
    if buffer.handle_timeout_termination:
        buffer.timeouts[pos, 0] = timeout
    buffer.pos += 1
    if buffer.pos == buffer.buffer_size:
        buffer.full = True
        buffer.pos = 0
    return pos


def gather_batch(buffers: list[ReplayBuffer], indices: list[np.ndarray], device: th.device) -> StackedBatch:
    """The transitions at ``indices[k]`` of ``buffers[k]``, stacked over lanes (equal lengths)."""

    def stack(name: str) -> np.ndarray:
        return np.stack([getattr(buffer, name)[index, 0] for buffer, index in zip(buffers, indices, strict=True)])

    def next_observation(buffer: ReplayBuffer, index: np.ndarray) -> np.ndarray:
        if buffer.optimize_memory_usage:  # SB3 stores a transition's next observation in the following slot
            return buffer.observations[(index + 1) % buffer.buffer_size, 0]
        return buffer.next_observations[index, 0]

    # ``ReplayBuffer._get_samples``: only terminations end the bootstrap (timeouts stay 0 where they are not kept).
    dones = stack("dones") * (1 - stack("timeouts"))
    next_observations = np.stack([next_observation(buffer, index) for buffer, index in zip(buffers, indices, strict=True)])
    return StackedBatch(
        observations=th.as_tensor(stack("observations"), device=device),
        actions=th.as_tensor(stack("actions"), device=device).long().reshape(len(buffers), -1, 1),
        next_observations=th.as_tensor(next_observations, device=device),
        rewards=th.as_tensor(stack("rewards"), device=device).float().reshape(len(buffers), -1, 1),
        dones=th.as_tensor(dones, device=device).float().reshape(len(buffers), -1, 1),
    )
