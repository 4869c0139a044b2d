"""The stacked task networks and the per-lane inner optimizer against their one-network counterparts."""

from __future__ import annotations

import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.dqn.policies import CnnPolicy, MlpPolicy

from sb3_maml.common.lanes import StackedInnerOptimizer, StackedQNetworks, _mlp_plan


def _q_nets(policy_class, observation_space: spaces.Box, n: int, **kwargs):
    return [policy_class(observation_space, spaces.Discrete(4), lambda _: 1e-3, **kwargs).q_net for _ in range(n)]


@pytest.mark.parametrize(
    ("policy_class", "observation_space", "kwargs", "batched_matmul"),
    [
        (MlpPolicy, spaces.Box(0.0, 1.0, (7,)), dict(net_arch=[16, 16]), True),
        (
            CnnPolicy,
            spaces.Box(0, 255, (1, 36, 36), dtype="uint8"),
            dict(features_extractor_kwargs=dict(features_dim=8)),
            False,
        ),
    ],
)
def test_stacked_forward_equals_each_network(policy_class, observation_space, kwargs, batched_matmul: bool) -> None:
    th.manual_seed(0)
    nets = _q_nets(policy_class, observation_space, 3, **kwargs)
    assert (_mlp_plan(nets[0]) is not None) == batched_matmul
    stacked = StackedQNetworks(nets[0], n_lanes=3, requires_grad=True)
    for lane, net in enumerate(nets):
        stacked.load_(net, slice(lane, lane + 1))
    obs = th.stack([th.as_tensor(observation_space.sample()) for _ in range(3 * 5)]).reshape(3, 5, *observation_space.shape)
    expected = th.stack([net(obs[lane]) for lane, net in enumerate(nets)])
    th.testing.assert_close(stacked.forward(obs), expected, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("kind", ["sgd", "adam"])
def test_inner_optimizer_matches_torch_per_lane(kind: str) -> None:
    th.manual_seed(1)
    params = [th.randn(2, 3, 4), th.randn(2, 4)]
    stacked = [p.clone() for p in params]
    optimizer = StackedInnerOptimizer(stacked, kind, learning_rate=0.01, max_grad_norm=0.5)
    single = [[p[lane].clone().requires_grad_(True) for p in params] for lane in range(2)]
    torch_optimizers = [(th.optim.SGD if kind == "sgd" else th.optim.Adam)(lane_params, lr=0.01) for lane_params in single]
    for step in range(4):
        grads = [th.randn_like(p) for p in params]
        # Lane 1 sits out the second step: it must neither move nor count an Adam step.
        mask = th.tensor([True, step != 1])
        optimizer.step([grad.clone() for grad in grads], mask)  # the optimizer consumes (scales) its gradients
        for lane in range(2):
            if not mask[lane]:
                continue
            for param, grad in zip(single[lane], grads, strict=True):
                param.grad = grad[lane].clone()
            th.nn.utils.clip_grad_norm_(single[lane], 0.5)
            torch_optimizers[lane].step()
    for lane in range(2):
        for stacked_param, param in zip(stacked, single[lane], strict=True):
            th.testing.assert_close(stacked_param[lane], param.detach(), rtol=1e-5, atol=1e-6)
