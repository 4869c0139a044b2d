"""The meta-update rules as small pure functions (learn2learn style), used by ``MetaDQN``.

Both return the *meta-gradient* ``g`` that the meta optimizer applies to the shared weights θ
(``θ <- MetaOptimizer(θ, g)``; with plain SGD of learning rate β that is ``θ <- θ - β g``).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch as th


def fomaml_meta_gradient(task_gradients: Sequence[Sequence[th.Tensor]]) -> list[th.Tensor]:
    """
    First-order MAML (Finn et al., 2017, section 5.2): the mean over tasks of the query-loss
    gradient taken at the adapted weights, ``g = mean_i grad L_i(θ_i')``, applied to θ as if it
    were taken at θ (the second-order term is dropped).

    :param task_gradients: for each task, the gradients of its query loss w.r.t. its adapted weights
    :return: the meta-gradient, one tensor per parameter
    """
    _check_aligned("task_gradients", task_gradients)
    return [th.stack(grads).mean(dim=0) for grads in zip(*task_gradients, strict=True)]


def reptile_meta_gradient(
    initial_parameters: Sequence[th.Tensor],
    adapted_parameters: Sequence[Sequence[th.Tensor]],
) -> list[th.Tensor]:
    """
    Reptile (Nichol et al., 2018): ``g = mean_i (θ - θ_i')``, so that an SGD meta-step of size ε is
    the original ``θ <- θ + ε (mean_i θ_i' - θ)``.

    :param initial_parameters: the shared weights θ the tasks started from
    :param adapted_parameters: for each task, its adapted weights θ_i'
    :return: the meta-gradient, one tensor per parameter
    """
    _check_aligned("adapted_parameters", adapted_parameters)
    if len(adapted_parameters[0]) != len(initial_parameters):
        raise ValueError(
            f"adapted_parameters hold {len(adapted_parameters[0])} tensors per task but initial_parameters hold "
            f"{len(initial_parameters)}"
        )
    return [
        theta.detach() - th.stack([p.detach() for p in adapted]).mean(dim=0)
        for theta, *adapted in zip(initial_parameters, *adapted_parameters, strict=True)
    ]


def _check_aligned(name: str, per_task: Sequence[Sequence[th.Tensor]]) -> None:
    if len(per_task) == 0:
        raise ValueError(f"{name} must hold at least one task, got none")
    sizes = {len(tensors) for tensors in per_task}
    if len(sizes) != 1:
        raise ValueError(f"{name} must hold the same number of tensors for every task, got {sorted(sizes)}")
