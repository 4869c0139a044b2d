"""The UAV age-of-information environment of the paper's section II."""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from uav_aoi_env.physics import db_to_linear, dbm_to_watts, transmit_power
from uav_aoi_env.rendering import PATH_LENGTH, HumanWindow, draw_frame
from uav_aoi_env.tasks import UavTask, resolve_tasks

# Cell offsets (dx, dy) of the moves of eq. ``eqn:directions``: north (+y), east (+x), south (-y), west (-x), hover.
MOVES: tuple[tuple[int, int], ...] = ((0, 1), (1, 0), (0, -1), (-1, 0), (0, 0))
MOVE_NAMES: tuple[str, ...] = ("north", "east", "south", "west", "hover")
NUM_MOVES = len(MOVES)


class UavAoIEnv(gym.Env[np.ndarray, np.int64]):
    """
    ## Description

    A UAV flies at a fixed altitude over an ``L x L`` grid of ``n_cells x n_cells`` cells and collects
    data from ``D`` stationary IoT devices (Sarathchandra et al., "Age and Power Minimization via
    Meta-Deep Reinforcement Learning in UAV Networks", section II). Each time slot it moves one cell
    (or hovers) and schedules one device, which uploads a packet from the UAV's new position. The
    agent trades the devices' age of information (AoI) against the transmit power they spend; the
    weight λ of that trade-off and the device layout form the *task*.

    ## Action Space

    ``Discrete(5 * D)``: action ``a = 5 * d + m`` schedules device ``d`` (0-based) and makes move ``m``:

    | m | move  | cell change |
    |---|-------|-------------|
    | 0 | north | (0, +1)     |
    | 1 | east  | (+1, 0)     |
    | 2 | south | (0, -1)     |
    | 3 | west  | (-1, 0)     |
    | 4 | hover | (0, 0)      |

    A move that would leave the grid leaves the UAV where it is (the device is still scheduled).

    ## Observation Space

    ``Box(0, 1, (2 + D,), float32)``: ``(x_u / L, y_u / L, A_1 / A_max, ..., A_D / A_max)`` with the
    UAV at the centre of its cell, ``((i + 0.5) * d0, (j + 0.5) * d0)``, ``d0 = L / n_cells``.
    With ``observe_task=True`` the episode's task follows, ``(2 + D + 1 + 2D,)``: ``λ / lam_scale``
    (unbounded above) and the device positions ``x_1 / L, y_1 / L, ..., x_D / L, y_D / L``.

    ## Rewards

    One step, in this order: the UAV moves; device ``d`` transmits from the new position with power
    ``P_d = (2^(M/BW) - 1) * sigma^2 / g0 * (r^2 + h_u^2)`` watts; ages update (eq. ``AOI_CALC``:
    ``A_d <- 1``, every other ``A_k <- min(A_max, A_k + 1)``); the reward (eq. ``REW_CALC``) uses the
    updated ages: ``r = -(1 / D) * sum_k w_k * A_k - λ * P_d``. Only the scheduled device transmits,
    so the paper's sum of powers is ``P_d``.

    ## Starting State

    The UAV starts in a uniformly random cell (drawn from ``np_random``) and every age is 1.

    ## Episode End

    Truncation after ``max_episode_steps`` steps (``truncated=True``, ``terminated=False``), so that
    value-based agents bootstrap through the time limit. The env never terminates.

    ## Info

    Every step: ``aoi`` (mean age after the update), ``power`` (watts of this step's transmission),
    ``scheduled`` (device index), ``position`` (UAV x, y in metres), ``lam`` (λ of the task). The last
    step of an episode adds ``episode_mean_aoi`` and ``episode_mean_power``, the episode means of
    ``aoi`` and ``power``.

    ## Rendering

    ``render_mode="rgb_array"``: ``render()`` returns a ``(700, 600, 3)`` uint8 frame drawn with numpy
    only: the grid (cell indices i, j in the margins), the devices labelled with their index and
    shaded by their current age (green at 1, red at ``max_aoi``), the UAV and its last 10 cells, a
    dashed link to the device served this step, and a legend with t, λ, the mean AoI and this
    step's power. ``render_mode="human"`` shows the same frames in a matplotlib window at
    ``metadata["render_fps"]`` (needs matplotlib, the ``plots`` extra; without a display it shows
    nothing). With ``render_mode=None`` nothing is drawn.

    ## Tasks

    ``sample_tasks(n)`` draws ``n`` distinct tasks from the pool with the env's own task generator
    (reseeded by ``reset(seed=...)``), ``set_task(task)`` selects a task for the next reset and
    ``get_task()`` returns the selected task. With ``resample_tasks=True`` every reset draws a new
    task from the pool (multi-task training).

    ## Interpretations where the paper is silent or inconsistent

    1. ``channel_gain_db=-30``: the paper's table says "channel gain at 1 m: 30 dB"; read as a gain of
       +30 dB the power would be about 1e-9 W and λ would not matter, so we read it as the usual
       30 dB loss at 1 m (``g0 = 1e-3``), as the authors' public code does.
    2. ``noise_dbm=-100``: the paper's table; the authors' public code uses -90 dBm (1e-12 W), where
       λ between 100 and 1000 trades age against power for real.
    3. ``max_episode_steps=100`` (the paper does not state T; the authors' code uses 100), ages start
       at 1 and the move comes before the transmission.

    ## Arguments

    :param num_devices: number of devices ``D``
    :param tasks: the task pool: a list of ``UavTask`` or the name of a paper split,
        ``"paper-train"`` / ``"paper-test"`` or their aliases ``"train"`` / ``"test"`` (the split names
        of ``paper_tasks`` and ``PointNavEnv``); the env starts on the first task of the pool
    :param noise_dbm: noise power ``sigma^2`` in dBm
    :param grid_size: grid side ``L`` in metres
    :param n_cells: cells per side of the grid
    :param altitude: UAV altitude ``h_u`` in metres
    :param bandwidth: bandwidth ``BW`` in Hz
    :param packet_size: packet size ``M`` in bits
    :param channel_gain_db: channel gain ``g0`` at 1 m in dB
    :param max_aoi: the AoI cap ``A_max``
    :param max_episode_steps: episode length ``T``
    :param resample_tasks: draw a new task from the pool at every reset
    :param observe_task: append the task of the episode to the observation (the task-aware variant,
        an upper reference for adaptation methods): ``λ / lam_scale``, then each device's position
        divided by ``grid_size`` as (x_1, y_1, x_2, y_2, ...)
    :param lam_scale: the λ that ``observe_task`` maps to 1 (the paper's largest, 1000)
    :param render_mode: ``None`` (no rendering), ``"rgb_array"`` or ``"human"``

    ## Version History

    * v0: initial version; render modes ``rgb_array`` and ``human`` added later without changing the dynamics.
    """

    metadata: dict[str, Any] = {"render_modes": ["human", "rgb_array"], "render_fps": 4}

    def __init__(
        self,
        num_devices: int = 5,
        tasks: str | Sequence[UavTask] = "paper-train",
        noise_dbm: float = -100.0,
        grid_size: float = 1000.0,
        n_cells: int = 10,
        altitude: float = 100.0,
        bandwidth: float = 1e6,
        packet_size: float = 5e6,
        channel_gain_db: float = -30.0,
        max_aoi: int = 30,
        max_episode_steps: int = 100,
        resample_tasks: bool = False,
        observe_task: bool = False,
        lam_scale: float = 1000.0,
        render_mode: str | None = None,
    ) -> None:
        super().__init__()
        _check_int("num_devices", num_devices, minimum=1)
        _check_int("n_cells", n_cells, minimum=1)
        _check_int("max_aoi", max_aoi, minimum=1)
        _check_int("max_episode_steps", max_episode_steps, minimum=1)
        for name, value in (
            ("grid_size", grid_size),
            ("altitude", altitude),
            ("bandwidth", bandwidth),
            ("packet_size", packet_size),
            ("lam_scale", lam_scale),
        ):
            _check_positive(name, value)
        for name, value in (("noise_dbm", noise_dbm), ("channel_gain_db", channel_gain_db)):
            if not isinstance(value, (int, float, np.floating, np.integer)) or not math.isfinite(value):
                raise ValueError(f"{name} must be a finite number, got {value!r}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or one of {self.metadata['render_modes']}, got {render_mode!r}")

        self.num_devices = int(num_devices)
        self.grid_size = float(grid_size)
        self.n_cells = int(n_cells)
        self.cell_size = self.grid_size / self.n_cells
        self.altitude = float(altitude)
        self.bandwidth = float(bandwidth)
        self.packet_size = float(packet_size)
        self.noise_dbm = float(noise_dbm)
        self.noise_power = dbm_to_watts(self.noise_dbm)
        self.channel_gain_db = float(channel_gain_db)
        self.reference_gain = db_to_linear(self.channel_gain_db)
        self.max_aoi = int(max_aoi)
        self.max_episode_steps = int(max_episode_steps)
        self.resample_tasks = bool(resample_tasks)
        self.observe_task = bool(observe_task)
        self.lam_scale = float(lam_scale)
        self.render_mode = render_mode

        if self.num_devices > self.n_cells**2 and isinstance(tasks, str):
            raise ValueError(
                f"num_devices must be at most n_cells**2 = {self.n_cells**2} to sample a layout on distinct cells, "
                f"got {self.num_devices}"
            )
        self.tasks: list[UavTask] = resolve_tasks(tasks, self.num_devices, self.grid_size, self.n_cells)
        for task in self.tasks:
            self._check_task(task)

        self.num_actions = NUM_MOVES * self.num_devices
        self.action_space = spaces.Discrete(self.num_actions)
        # Position and ages in [0, 1]; with ``observe_task`` also λ / lam_scale (λ has no upper bound) and the layout.
        low = np.zeros(2 + self.num_devices, dtype=np.float32)
        high = np.ones(2 + self.num_devices, dtype=np.float32)
        if self.observe_task:
            low = np.concatenate([low, np.zeros(1 + 2 * self.num_devices, dtype=np.float32)])
            high = np.concatenate([high, [np.inf], np.ones(2 * self.num_devices, dtype=np.float32)]).astype(np.float32)
        self.observation_space = spaces.Box(low, high, dtype=np.float32)

        centres = (np.arange(self.n_cells) + 0.5) * self.cell_size
        self._cell_centres = centres
        self._task_rng = np.random.default_rng()
        self._power_tables: dict[UavTask, np.ndarray] = {}
        self._task = self.tasks[0]
        self._activate(self._task)
        self._cell = [0, 0]
        self._aoi = np.ones(self.num_devices, dtype=np.float64)
        self._obs = np.empty(2 + self.num_devices, dtype=np.float32)
        self._elapsed = 0
        self._sum_aoi = 0.0
        self._sum_power = 0.0
        # What a frame draws besides the state: the UAV's recent cells and this step's transmission.
        # Steps only append to the bounded deque; drawing happens in render() alone.
        self._path: deque[list[int]] = deque([self._cell], maxlen=PATH_LENGTH)
        self._last_scheduled: int | None = None
        self._last_power: float | None = None
        self._window: HumanWindow | None = None

    # ------------------------------------------------------------------ task protocol
    def sample_tasks(self, n: int) -> list[UavTask]:
        """Draw ``n`` distinct tasks from the pool with the env's task generator."""
        _check_int("n", n, minimum=1)
        if n > len(self.tasks):
            raise ValueError(f"n must be at most the pool size {len(self.tasks)}, got {n}")
        indices = self._task_rng.choice(len(self.tasks), size=int(n), replace=False)
        return [self.tasks[i] for i in indices]

    def set_task(self, task: UavTask) -> None:
        """Select ``task``; it takes effect at the next reset."""
        self._check_task(task)
        self._task = task

    def get_task(self) -> UavTask:
        """The task selected last (the one in effect since the last reset, unless ``set_task`` was called since)."""
        return self._task

    def task_features(self, task: UavTask) -> np.ndarray:
        """
        The task as numbers, what ``observe_task=True`` appends: ``λ / lam_scale``, then each device's
        position divided by ``grid_size`` as (x_1, y_1, x_2, y_2, ...).
        """
        layout = np.asarray(task.device_positions, dtype=float).reshape(-1) / self.grid_size
        return np.concatenate([[task.lam / self.lam_scale], layout]).astype(np.float32)

    @property
    def active_task(self) -> UavTask:
        """The task the current episode runs on."""
        return self._active_task

    # ------------------------------------------------------------------ gymnasium API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        if seed is not None:
            # The task generator gets its own stream so that sampling tasks never shifts episode randomness.
            self._task_rng = np.random.default_rng([int(seed), 1])
        if self.resample_tasks:
            self._task = self.tasks[int(self._task_rng.integers(len(self.tasks)))]
        self._activate(self._task)
        self._cell = [int(c) for c in self.np_random.integers(self.n_cells, size=2)]
        self._aoi.fill(1.0)
        self._elapsed = 0
        self._sum_aoi = 0.0
        self._sum_power = 0.0
        self._path.clear()
        self._path.append(self._cell)
        self._last_scheduled = None
        self._last_power = None
        if self.render_mode == "human":
            self.render()
        return self._observation(), {"aoi": 1.0, "position": self._position(), "lam": self._active_task.lam}

    def step(self, action: Any) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict[str, Any]]:
        device, move = divmod(self._check_action(action), NUM_MOVES)
        # eq. eqn:directions: a move off the grid leaves the UAV in place.
        dx, dy = MOVES[move]
        x, y = self._cell[0] + dx, self._cell[1] + dy
        if 0 <= x < self.n_cells and 0 <= y < self.n_cells:
            self._cell = [x, y]
        # The scheduled device transmits from the UAV's new position.
        power = float(self._power_table[self._cell[0], self._cell[1], device])
        # eq. AOI_CALC
        aoi = self._aoi
        aoi += 1.0
        np.minimum(aoi, self.max_aoi, out=aoi)
        aoi[device] = 1.0
        # eq. REW_CALC, on the updated ages.
        task = self._active_task
        reward = -float(self._weights @ aoi) / self.num_devices - task.lam * power

        mean_aoi = float(aoi.mean())
        self._elapsed += 1
        self._sum_aoi += mean_aoi
        self._sum_power += power
        truncated = self._elapsed >= self.max_episode_steps
        info: dict[str, Any] = {
            "aoi": mean_aoi,
            "power": power,
            "scheduled": device,
            "position": self._position(),
            "lam": task.lam,
        }
        if truncated:
            info["episode_mean_aoi"] = self._sum_aoi / self._elapsed
            info["episode_mean_power"] = self._sum_power / self._elapsed
        # self._cell is replaced, never changed in place, so the deque can hold it without a copy.
        self._path.append(self._cell)
        self._last_scheduled = device
        self._last_power = power
        if self.render_mode == "human":
            self.render()
        return self._observation(), reward, False, truncated, info

    def render(self) -> np.ndarray | None:
        """
        Draw the current state: an RGB frame (``render_mode="rgb_array"``) or a window (``"human"``).

        :return: the ``(700, 600, 3)`` uint8 frame in ``rgb_array`` mode, else ``None``
        """
        if self.render_mode is None:
            gym.logger.warn(
                "You are calling render method without specifying any render mode. You can specify the render_mode at "
                'initialization, e.g. gym.make("uav_aoi_env:UavAoI-v0", render_mode="rgb_array")'
            )
            return None
        cells = np.asarray(self._path, dtype=np.float64)
        frame = draw_frame(
            grid_size=self.grid_size,
            n_cells=self.n_cells,
            device_positions=self._active_task.device_positions,
            ages=self._aoi,
            max_aoi=self.max_aoi,
            path=(cells + 0.5) * self.cell_size,
            scheduled=self._last_scheduled,
            power=self._last_power,
            step=self._elapsed,
            max_steps=self.max_episode_steps,
            lam=self._active_task.lam,
        )
        if self.render_mode == "human":
            if self._window is None:
                self._window = HumanWindow()
            self._window.show(frame, fps=self.metadata["render_fps"])
            return None
        return frame

    def close(self) -> None:
        """Close the ``human`` window, if one is open."""
        if self._window is not None:
            self._window.close()
            self._window = None
        super().close()

    # ------------------------------------------------------------------ physics helpers
    def power_at(self, position: Sequence[float] | np.ndarray, device: int, task: UavTask | None = None) -> float:
        """Transmit power in watts of ``device`` of ``task`` (default: the active task) to a UAV above ``position``."""
        task = self._active_task if task is None else task
        distance = float(np.hypot(*(np.asarray(task.device_positions[device]) - np.asarray(position, dtype=np.float64))))
        return float(self._power(distance))

    def _power(self, distance: np.ndarray | float) -> np.ndarray | float:
        return transmit_power(
            distance,
            altitude=self.altitude,
            reference_gain=self.reference_gain,
            noise_power=self.noise_power,
            packet_size=self.packet_size,
            bandwidth=self.bandwidth,
        )

    def _activate(self, task: UavTask) -> None:
        self._active_task = task
        self._weights = task.weights
        table = self._power_tables.get(task)
        if table is None:
            # P[i, j, d]: power of device d to a UAV above cell (i, j), so that a step is a table look-up.
            dx = self._cell_centres[:, None, None] - task.device_positions[None, None, :, 0]
            dy = self._cell_centres[None, :, None] - task.device_positions[None, None, :, 1]
            table = np.asarray(self._power(np.hypot(dx, dy)))
            self._power_tables[task] = table
        self._power_table = table

    def _observation(self) -> np.ndarray:
        obs = self._obs
        obs[0] = (self._cell[0] + 0.5) / self.n_cells
        obs[1] = (self._cell[1] + 0.5) / self.n_cells
        obs[2:] = self._aoi / self.max_aoi
        if self.observe_task:
            return np.concatenate([obs, self.task_features(self._active_task)]).astype(np.float32)
        return obs.copy()

    def _position(self) -> np.ndarray:
        return (np.asarray(self._cell, dtype=np.float64) + 0.5) * self.cell_size

    def _check_action(self, action: Any) -> int:
        if isinstance(action, np.ndarray) and action.size == 1:
            action = action.reshape(()).item()
        if isinstance(action, (bool, np.bool_)) or not isinstance(action, (int, np.integer)):
            raise ValueError(f"action must be an integer in [0, {self.num_actions}), got {action!r}")
        if not 0 <= action < self.num_actions:
            raise ValueError(f"action must be an integer in [0, {self.num_actions}), got {action!r}")
        return int(action)

    def _check_task(self, task: Any) -> None:
        if not isinstance(task, UavTask):
            raise ValueError(f"task must be a UavTask, got {type(task).__name__}: {task!r}")
        if task.num_devices != self.num_devices:
            raise ValueError(
                f"task.device_positions must have shape (num_devices, 2) = ({self.num_devices}, 2), "
                f"got {task.device_positions.shape}"
            )
        positions = task.device_positions
        if np.any(positions < 0.0) or np.any(positions > self.grid_size):
            raise ValueError(
                f"task.device_positions must lie inside the grid [0, {self.grid_size:g}]^2 m, got {positions.tolist()}"
            )


def _check_int(name: str, value: Any, *, minimum: int) -> None:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")


def _check_positive(name: str, value: Any) -> None:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
    if not math.isfinite(value) or value <= 0:
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
