"""Tasks of the UAV age-of-information problem and the paper's task sets.

A task fixes everything that changes from one objective to the next: the trade-off weight λ
between age and power, where the devices sit, and the per-device AoI weights ω.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

PAPER_SPLITS = ("train", "test")

# λ values of the paper's section IV: 10 training tasks (100 ... 1000) and 11 test tasks (0 ... 1000).
PAPER_LAMBDAS: dict[str, tuple[float, ...]] = {
    "train": tuple(float(lam) for lam in range(100, 1001, 100)),
    "test": tuple(float(lam) for lam in range(0, 1001, 100)),
}

# Fixed seeds of the paper task layouts, one stream per split (the paper does not publish its layouts).
_PAPER_LAYOUT_SEEDS = {"train": 20_250_100, "test": 20_250_200}


@dataclass(frozen=True, eq=False)
class UavTask:
    """
    One task of the UAV AoI problem.

    :param lam: trade-off weight λ of the power term in the reward (finite, >= 0)
    :param device_positions: device positions in metres, shape ``(num_devices, 2)`` as (x, y)
    :param weights: per-device AoI importance weights ω, shape ``(num_devices,)``; ones if omitted
    """

    lam: float
    device_positions: np.ndarray
    weights: np.ndarray = field(default=None)  # type: ignore[arg-type,assignment]

    def __post_init__(self) -> None:
        try:
            lam = float(self.lam)
        except (TypeError, ValueError):
            raise ValueError(f"lam must be a finite number >= 0, got {self.lam!r}") from None
        if not math.isfinite(lam) or lam < 0:
            raise ValueError(f"lam must be a finite number >= 0, got {self.lam!r}")
        positions = np.array(self.device_positions, dtype=np.float64)
        if positions.ndim != 2 or positions.shape[1] != 2 or positions.shape[0] < 1:
            raise ValueError(
                f"device_positions must have shape (num_devices, 2) with num_devices >= 1, got shape {positions.shape}"
            )
        if not np.all(np.isfinite(positions)):
            raise ValueError(f"device_positions must be finite, got {positions.tolist()}")
        num_devices = positions.shape[0]
        if self.weights is None:
            weights = np.ones(num_devices, dtype=np.float64)
        else:
            weights = np.array(self.weights, dtype=np.float64)
        if weights.shape != (num_devices,):
            raise ValueError(f"weights must have shape ({num_devices},) to match device_positions, got shape {weights.shape}")
        if not np.all(np.isfinite(weights)) or np.any(weights < 0):
            raise ValueError(f"weights must be finite and >= 0, got {weights.tolist()}")
        # Adding 0.0 turns -0.0 into 0.0: the two compare equal, so they must hash (tobytes) alike.
        positions += 0.0
        weights += 0.0
        positions.setflags(write=False)
        weights.setflags(write=False)
        object.__setattr__(self, "lam", lam)
        object.__setattr__(self, "device_positions", positions)
        object.__setattr__(self, "weights", weights)

    def __reduce__(self) -> tuple[Any, ...]:
        # Rebuild through __init__ so that an unpickled task is validated and read-only again
        # (pickle would otherwise restore writable arrays).
        return (type(self), (self.lam, self.device_positions, self.weights))

    @property
    def num_devices(self) -> int:
        """Number of devices of this task."""
        return int(self.device_positions.shape[0])

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, UavTask):
            return NotImplemented
        return (
            self.lam == other.lam
            and np.array_equal(self.device_positions, other.device_positions)
            and np.array_equal(self.weights, other.weights)
        )

    def __hash__(self) -> int:
        return hash((self.lam, self.device_positions.tobytes(), self.weights.tobytes()))

    def __repr__(self) -> str:
        positions = np.array2string(self.device_positions, separator=", ", max_line_width=10_000)
        return f"UavTask(lam={self.lam:g}, device_positions={positions})"


def sample_layout(
    num_devices: int,
    rng: np.random.Generator,
    *,
    grid_size: float = 1000.0,
    n_cells: int = 10,
) -> np.ndarray:
    """
    Draw a device layout: ``num_devices`` distinct cell centres of the ``n_cells x n_cells`` grid.

    :param num_devices: number of devices, between 1 and ``n_cells ** 2``
    :param rng: random generator to draw from
    :param grid_size: grid side ``L`` in metres
    :param n_cells: cells per side
    :return: positions in metres, shape ``(num_devices, 2)``
    """
    _check_layout_args(num_devices, n_cells)
    if not math.isfinite(grid_size) or grid_size <= 0:
        raise ValueError(f"grid_size must be a finite number > 0, got {grid_size!r}")
    cells = rng.choice(n_cells * n_cells, size=int(num_devices), replace=False)
    cell_size = grid_size / n_cells
    return np.stack([(cells % n_cells + 0.5) * cell_size, (cells // n_cells + 0.5) * cell_size], axis=1)


def paper_tasks(
    num_devices: int,
    split: str,
    *,
    grid_size: float = 1000.0,
    n_cells: int = 10,
) -> list[UavTask]:
    """
    The paper's task sets: ``"train"`` has 10 tasks with λ = 100, 200, ..., 1000 and ``"test"`` has
    11 tasks with λ = 0, 100, ..., 1000. Every task has its own device layout, drawn from a fixed
    seed, and no test layout equals a training layout (the paper does not publish its layouts).

    :param num_devices: devices per task (the paper uses 5 and 10)
    :param split: ``"train"`` or ``"test"``
    :param grid_size: grid side ``L`` in metres
    :param n_cells: cells per side
    """
    if split not in PAPER_SPLITS:
        raise ValueError(f"split must be one of {PAPER_SPLITS}, got {split!r}")
    _check_layout_args(num_devices, n_cells)
    # The test layouts must differ from the training ones, so the test split needs 10 + 11 distinct layouts.
    needed = len(PAPER_LAMBDAS["train"]) + (len(PAPER_LAMBDAS["test"]) if split == "test" else 0)
    available = math.comb(int(n_cells) ** 2, int(num_devices))
    if available < needed:
        raise ValueError(
            f"num_devices={num_devices} devices on n_cells**2 = {n_cells**2} cells admit only {available} distinct "
            f"layouts, but the {split!r} split needs {needed}"
        )
    train_layouts = _paper_layouts(num_devices, "train", grid_size, n_cells)
    if split == "train":
        layouts = train_layouts
    else:
        seen = {_layout_key(layout) for layout in train_layouts}
        layouts = _paper_layouts(num_devices, "test", grid_size, n_cells, exclude=seen)
    return [UavTask(lam=lam, device_positions=layout) for lam, layout in zip(PAPER_LAMBDAS[split], layouts, strict=True)]


def _check_layout_args(num_devices: Any, n_cells: Any) -> None:
    if isinstance(n_cells, (bool, np.bool_)) or not isinstance(n_cells, (int, np.integer)) or n_cells < 1:
        raise ValueError(f"n_cells must be an integer >= 1, got {n_cells!r}")
    if (
        isinstance(num_devices, (bool, np.bool_))
        or not isinstance(num_devices, (int, np.integer))
        or not 1 <= num_devices <= n_cells**2
    ):
        raise ValueError(
            f"num_devices must be an integer between 1 and n_cells**2 = {n_cells**2} to sample a layout "
            f"on distinct cells, got {num_devices!r}"
        )


def _paper_layouts(
    num_devices: int,
    split: str,
    grid_size: float,
    n_cells: int,
    exclude: set[bytes] | None = None,
) -> list[np.ndarray]:
    rng = np.random.default_rng([_PAPER_LAYOUT_SEEDS[split], int(num_devices), int(n_cells)])
    layouts: list[np.ndarray] = []
    seen = set(exclude or ())
    while len(layouts) < len(PAPER_LAMBDAS[split]):
        layout = sample_layout(num_devices, rng, grid_size=grid_size, n_cells=n_cells)
        key = _layout_key(layout)
        if key in seen:
            continue
        seen.add(key)
        layouts.append(layout)
    return layouts


def _layout_key(layout: np.ndarray) -> bytes:
    # Layouts are compared as sets of positions: the same cells in another order are the same layout.
    return layout[np.lexsort(layout.T[::-1])].tobytes()


# The names the env's ``tasks`` argument takes for a paper split: ``"paper-train"`` / ``"paper-test"``,
# and ``"train"`` / ``"test"`` as aliases, the names ``paper_tasks`` and ``point_nav_env`` use.
TASK_SPLIT_NAMES: dict[str, str] = {
    **{f"paper-{split}": split for split in PAPER_SPLITS},
    **{split: split for split in PAPER_SPLITS},
}


def resolve_tasks(tasks: str | Sequence[UavTask], num_devices: int, grid_size: float, n_cells: int) -> list[UavTask]:
    """Turn the env's ``tasks`` argument (a list of tasks or the name of a paper split, ``TASK_SPLIT_NAMES``) into a list."""
    if isinstance(tasks, str):
        if tasks not in TASK_SPLIT_NAMES:
            raise ValueError(f"tasks must be a list of UavTask or one of {list(TASK_SPLIT_NAMES)}, got {tasks!r}")
        return paper_tasks(num_devices, TASK_SPLIT_NAMES[tasks], grid_size=grid_size, n_cells=n_cells)
    task_list = list(tasks)
    if not task_list:
        raise ValueError("tasks must hold at least one task, got an empty sequence")
    for task in task_list:
        if not isinstance(task, UavTask):
            raise ValueError(f"tasks must hold UavTask instances, got {type(task).__name__}: {task!r}")
    return task_list
