"""Play one episode of a policy on ``UavAoIEnv`` and draw it: the trajectory over the grid, the ages and the power.

Needs matplotlib (and pillow, one of its dependencies, for GIFs): ``pip install "sb3-maml[plots]"``.
Both are imported inside the functions that draw, so importing this module needs numpy and Gymnasium only.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.error import DependencyNotInstalled

from uav_aoi_env.env import UavAoIEnv
from uav_aoi_env.rendering import PATH_LENGTH, draw_frame

Episode = dict[str, np.ndarray]


def play_episode(env: gym.Env, policy: Any, seed: int | None = 0, deterministic: bool = True) -> Episode:
    """
    Play one episode of ``policy`` on ``env`` and record it step by step.

    :param env: a ``UavAoIEnv`` or a Gymnasium wrapper of one (a single env, not a ``VecEnv``)
    :param policy: anything with SB3's ``predict(observation, deterministic=...)``, called with single observations
    :param seed: seed of ``env.reset``
    :param deterministic: passed to ``predict``
    :return: per-step arrays: ``positions`` (UAV x, y in metres, ``(T + 1, 2)``, row 0 after the reset),
        ``ages`` (``(T + 1, D)``, row 0 after the reset), ``action``, ``scheduled``, ``power`` (watts),
        ``aoi`` (mean age after the update) and ``reward``, each ``(T,)``; and the episode's
        ``device_positions`` ``(D, 2)``, ``lam``, ``grid_size``, ``n_cells``, ``max_aoi`` as arrays
    """
    base = env.unwrapped
    if not isinstance(base, UavAoIEnv):
        raise ValueError(f"env must be a UavAoIEnv or a wrapper of one, got {type(base).__name__}")
    if not callable(getattr(policy, "predict", None)):
        raise ValueError(f"policy must have SB3's predict(observation, deterministic=...), got {type(policy).__name__}")
    observation, info = env.reset(seed=seed)
    task = base.active_task
    # Ages are read from the base env, not the observation, so that observation wrappers do not matter.
    positions, ages = [np.asarray(info["position"], dtype=np.float64)], [base._aoi.copy()]
    actions, scheduled, power, aoi, rewards = [], [], [], [], []
    done = False
    while not done:
        action, _ = policy.predict(observation, deterministic=deterministic)
        observation, reward, terminated, truncated, info = env.step(action)
        done = terminated or truncated
        actions.append(int(np.asarray(action).reshape(())))
        scheduled.append(int(info["scheduled"]))
        power.append(float(info["power"]))
        aoi.append(float(info["aoi"]))
        rewards.append(float(reward))
        positions.append(np.asarray(info["position"], dtype=np.float64))
        ages.append(base._aoi.copy())
    return {
        "positions": np.stack(positions),
        "ages": np.stack(ages),
        "action": np.asarray(actions, dtype=np.int64),
        "scheduled": np.asarray(scheduled, dtype=np.int64),
        "power": np.asarray(power),
        "aoi": np.asarray(aoi),
        "reward": np.asarray(rewards),
        "device_positions": np.array(task.device_positions),
        "lam": np.asarray(task.lam),
        "grid_size": np.asarray(base.grid_size),
        "n_cells": np.asarray(base.n_cells),
        "max_aoi": np.asarray(base.max_aoi),
    }


def episode_frames(episode: Mapping[str, np.ndarray]) -> list[np.ndarray]:
    """
    The ``rgb_array`` frames of a recorded episode (the env's own frames, drawn from the record).

    :param episode: the record of ``play_episode``
    :return: ``T + 1`` uint8 frames, the first one after the reset
    """
    positions = episode["positions"]
    frames = []
    for step in range(len(positions)):
        frames.append(
            draw_frame(
                grid_size=float(episode["grid_size"]),
                n_cells=int(episode["n_cells"]),
                device_positions=episode["device_positions"],
                ages=episode["ages"][step],
                max_aoi=float(episode["max_aoi"]),
                path=positions[max(0, step + 1 - PATH_LENGTH) : step + 1],
                scheduled=None if step == 0 else int(episode["scheduled"][step - 1]),
                power=None if step == 0 else float(episode["power"][step - 1]),
                step=step,
                max_steps=len(positions) - 1,
                lam=float(episode["lam"]),
            )
        )
    return frames


def save_gif(frames: Sequence[np.ndarray], path: str | Path, fps: float = 4.0) -> None:
    """
    Write frames as an animated GIF that loops forever.

    :param frames: uint8 RGB frames of one size
    :param path: the GIF file
    :param fps: frames per second
    """
    try:
        from PIL import Image
    except ImportError as error:
        raise DependencyNotInstalled('GIFs need pillow, a dependency of matplotlib: pip install "sb3-maml[plots]"') from error
    if len(frames) == 0:
        raise ValueError("frames must hold at least one frame, got none")
    images = [Image.fromarray(np.asarray(frame, dtype=np.uint8)) for frame in frames]
    images[0].save(path, save_all=True, append_images=images[1:], duration=round(1000 / fps), loop=0, optimize=True)


def plot_episode(
    env: gym.Env,
    policy: Any,
    path: str | Path,
    seed: int | None = 0,
    deterministic: bool = True,
    gif_path: str | Path | None = None,
    title: str | None = None,
) -> Episode:
    """
    Play one episode of ``policy`` and write a figure of it: the trajectory over the grid (see
    ``draw_trajectory``), the age of every device over time and the power of every step, coloured by
    the device served.

    :param env: a ``UavAoIEnv`` or a Gymnasium wrapper of one
    :param policy: anything with SB3's ``predict(observation, deterministic=...)``
    :param path: the image file (PNG, or any format matplotlib writes)
    :param seed: seed of ``env.reset``
    :param deterministic: passed to ``predict``
    :param gif_path: if given, also write an animated GIF of the episode's frames there
    :param title: figure title (default: λ and the episode's means)
    :return: the record of ``play_episode``
    """
    plt = _pyplot()
    episode = play_episode(env, policy, seed=seed, deterministic=deterministic)
    figure = plt.figure(figsize=(13.0, 5.6), layout="constrained")
    grid = figure.add_gridspec(2, 2, width_ratios=(1.0, 1.35))
    trajectory = figure.add_subplot(grid[:, 0])
    ages_axes = figure.add_subplot(grid[0, 1])
    power_axes = figure.add_subplot(grid[1, 1], sharex=ages_axes)
    draw_trajectory(trajectory, episode, time_colorbar=True)
    _draw_ages(ages_axes, episode)
    _draw_power(power_axes, episode)
    figure.suptitle(title if title is not None else _summary(episode))
    figure.savefig(path, dpi=110)
    plt.close(figure)
    if gif_path is not None:
        save_gif(episode_frames(episode), gif_path, fps=env.metadata.get("render_fps", 4))
    return episode


def plot_trajectory_grid(
    episodes: Mapping[str, Mapping[str, Mapping[str, np.ndarray]]],
    path: str | Path,
    title: str | None = None,
) -> None:
    """
    Draw recorded episodes side by side: one row per outer key (e.g. a λ), one column per inner key (e.g. a policy).

    :param episodes: ``{row label: {column label: record of play_episode}}``; every row has the same columns
    :param path: the image file
    :param title: figure title
    """
    plt = _pyplot()
    rows = list(episodes)
    if not rows:
        raise ValueError("episodes must hold at least one row, got none")
    columns = list(episodes[rows[0]])
    for row in rows:
        if list(episodes[row]) != columns:
            raise ValueError(f"every row of episodes must have the columns {columns}, row {row!r} has {list(episodes[row])}")
    figure, axes = plt.subplots(
        len(rows), len(columns), figsize=(4.6 * len(columns), 4.9 * len(rows)), squeeze=False, layout="constrained"
    )
    for r, row in enumerate(rows):
        for c, column in enumerate(columns):
            episode = episodes[row][column]
            draw_trajectory(axes[r, c], episode)
            axes[r, c].set_title(f"{column}\n{_summary(episode, with_lam=False)}", fontsize=10)
        axes[r, 0].set_ylabel(f"{row}\n\ny (m)", fontsize=11)
    if title is not None:
        figure.suptitle(title)
    figure.savefig(path, dpi=110)
    plt.close(figure)


def draw_trajectory(axes: Any, episode: Mapping[str, np.ndarray], time_colorbar: bool = False) -> None:
    """
    Draw a recorded episode's trajectory on matplotlib ``axes``: grid, devices, UAV path coloured by
    time (light grey to black), a line from each cell the UAV served from to the device it served
    (wider when used more often, in the device's colour), start and end markers, and how often each
    device was served (the ``N×`` under it).

    :param axes: matplotlib axes
    :param episode: the record of ``play_episode``
    :param time_colorbar: add a colour bar of the time step
    """
    from matplotlib.collections import LineCollection

    grid_size, n_cells = float(episode["grid_size"]), int(episode["n_cells"])
    positions, devices = episode["positions"], episode["device_positions"]
    colors = _device_colors(len(devices))
    for edge in np.linspace(0.0, grid_size, n_cells + 1):
        axes.axhline(edge, color="0.88", lw=0.8, zorder=0)
        axes.axvline(edge, color="0.88", lw=0.8, zorder=0)
    # Where the UAV was when it served whom: one line per (UAV cell, device) pair, as wide as it was used.
    pairs, counts = np.unique(np.column_stack([positions[1:], episode["scheduled"]]), axis=0, return_counts=True)
    pair_devices = pairs[:, 2].astype(np.int64)
    links = np.stack([pairs[:, :2], devices[pair_devices]], axis=1)
    widths = 0.8 + 3.2 * counts / counts.max()
    axes.add_collection(LineCollection(list(links), colors=colors[pair_devices], alpha=0.35, lw=widths, zorder=1))
    # The UAV's path, from light grey (start) to black (end).
    steps = len(positions) - 1
    path_cmap = _truncated_cmap("Greys", 0.3, 1.0)
    segments = np.stack([positions[:-1], positions[1:]], axis=1)
    path = LineCollection(list(segments), cmap=path_cmap, lw=2.6, zorder=3)
    path.set_array(np.arange(steps))
    axes.add_collection(path)
    axes.scatter(*positions[1:].T, c=np.arange(steps), cmap=path_cmap, s=16, zorder=4)
    axes.scatter(*positions[0], marker="^", s=120, color="white", edgecolor="black", lw=1.2, zorder=8, label="start")
    axes.scatter(*positions[-1], marker="*", s=220, color="black", edgecolor="white", lw=0.8, zorder=8, label="end")
    served = np.bincount(episode["scheduled"], minlength=len(devices))
    for device, (x, y) in enumerate(devices):
        axes.scatter(x, y, marker="s", s=260, color=colors[device], edgecolor="black", lw=1.0, zorder=6)
        axes.annotate(str(device), (x, y), ha="center", va="center", color="white", fontweight="bold", fontsize=9, zorder=7)
        axes.annotate(
            f"{served[device]}×",
            (x, y),
            xytext=(0, -15),
            textcoords="offset points",
            ha="center",
            va="top",
            fontsize=7,
            zorder=7,
        )
    axes.set_xlim(0.0, grid_size)
    axes.set_ylim(0.0, grid_size)
    axes.set_aspect("equal")
    axes.set_xlabel("x (m)")
    axes.set_ylabel("y (m)")
    axes.legend(loc="best", fontsize=7, framealpha=0.9)
    if time_colorbar:
        axes.figure.colorbar(path, ax=axes, shrink=0.7, label="step")


def _draw_ages(axes: Any, episode: Mapping[str, np.ndarray]) -> None:
    ages = episode["ages"]
    colors = _device_colors(ages.shape[1])
    steps = np.arange(len(ages))
    for device in range(ages.shape[1]):
        axes.step(steps, ages[:, device], where="post", color=colors[device], lw=1.1, alpha=0.85, label=f"device {device}")
    axes.plot(steps, ages.mean(axis=1), color="black", lw=2.0, ls="--", label="mean")
    axes.set_ylabel("age of information (slots)")
    axes.set_ylim(0.0, float(episode["max_aoi"]) + 1.0)
    axes.legend(loc="upper left", fontsize=7, ncol=min(6, ages.shape[1] + 1), framealpha=0.9)
    axes.tick_params(labelbottom=False)
    axes.grid(alpha=0.3)


def _draw_power(axes: Any, episode: Mapping[str, np.ndarray]) -> None:
    power_mw = episode["power"] * 1e3
    colors = _device_colors(len(episode["device_positions"]))
    steps = np.arange(1, len(power_mw) + 1)
    axes.bar(steps, power_mw, width=1.0, color=colors[episode["scheduled"]], edgecolor="none", align="edge")
    axes.axhline(power_mw.mean(), color="black", lw=1.5, ls="--", label=f"mean {power_mw.mean():.3g} mW")
    axes.set_xlabel("step")
    axes.set_ylabel("power of the served device (mW)")
    axes.set_xlim(0, len(power_mw) + 1)
    axes.legend(loc="upper left", fontsize=7, framealpha=0.9)
    axes.grid(alpha=0.3)


def _summary(episode: Mapping[str, np.ndarray], with_lam: bool = True) -> str:
    text = (
        f"mean AoI {episode['aoi'].mean():.2f}, mean power {episode['power'].mean() * 1e3:.3g} mW, "
        f"return {episode['reward'].sum():.1f}"
    )
    return f"λ = {float(episode['lam']):g}: {text}" if with_lam else text


def _device_colors(num_devices: int) -> np.ndarray:
    from matplotlib import colormaps

    cmap = colormaps["tab10" if num_devices <= 10 else "tab20"]
    return np.asarray([cmap(i % cmap.N) for i in range(num_devices)])


def _truncated_cmap(name: str, low: float, high: float) -> Any:
    from matplotlib import colormaps
    from matplotlib.colors import ListedColormap

    return ListedColormap(colormaps[name](np.linspace(low, high, 256)))


def _pyplot() -> Any:
    try:
        import matplotlib.pyplot as plt
    except ImportError as error:
        raise DependencyNotInstalled('uav_aoi_env.plotting needs matplotlib: pip install "sb3-maml[plots]"') from error
    return plt
