"""Rendering of ``UavAoIEnv`` (rgb_array and human modes) and the episode figures of ``uav_aoi_env.plotting``."""

import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

from uav_aoi_env import ENV_ID, MaxAgeFirstPolicy, UavAoIEnv, rendering
from uav_aoi_env.rendering import FRAME_HEIGHT, FRAME_WIDTH, PATH_LENGTH, format_power


@pytest.fixture
def agg_backend():
    """Draw with the Agg backend for the test only, and restore the previous backend afterwards."""
    matplotlib = pytest.importorskip("matplotlib")
    import matplotlib.pyplot as plt

    previous = matplotlib.get_backend()
    plt.switch_backend("Agg")
    yield
    plt.close("all")
    plt.switch_backend(previous)


@pytest.mark.parametrize("num_devices", [5, 10])
def test_rgb_array_frame(num_devices):
    env = UavAoIEnv(num_devices=num_devices, render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert isinstance(frame, np.ndarray)
    assert frame.shape == (FRAME_HEIGHT, FRAME_WIDTH, 3)
    assert frame.dtype == np.uint8
    # Not a blank canvas: grid, devices, UAV and legend put many colours on it.
    assert len(np.unique(frame.reshape(-1, 3), axis=0)) > 50


def test_frames_follow_the_state():
    env = UavAoIEnv(num_devices=5, render_mode="rgb_array")
    env.reset(seed=0)
    start = env.render()
    assert np.array_equal(env.render(), start)  # drawing has no side effects
    env.step(4)  # hover and serve device 0: ages and legend change, the UAV does not move
    hover = env.render()
    assert not np.array_equal(hover, start)
    cell = tuple(env.unwrapped._cell)
    move = 1 if cell[0] < env.n_cells - 1 else 3  # east, or west at the east edge
    env.step(move)
    assert tuple(env.unwrapped._cell) != cell
    assert not np.array_equal(env.render(), hover)
    # The same state gives the same frame.
    other = UavAoIEnv(num_devices=5, render_mode="rgb_array")
    other.reset(seed=0)
    other.step(4)
    other.step(move)
    assert np.array_equal(other.render(), env.render())


def test_path_is_bounded():
    env = UavAoIEnv(num_devices=5, render_mode="rgb_array")
    env.reset(seed=0)
    for _ in range(3 * PATH_LENGTH):
        env.step(env.action_space.sample())
    assert len(env.unwrapped._path) == PATH_LENGTH
    env.reset(seed=1)
    assert list(env.unwrapped._path) == [env.unwrapped._cell]


def test_no_rendering_without_render_mode(monkeypatch):
    def fail(**kwargs):
        raise AssertionError("draw_frame called with render_mode=None")

    monkeypatch.setattr("uav_aoi_env.env.draw_frame", fail)
    env = UavAoIEnv(num_devices=5)
    env.reset(seed=0)
    for _ in range(2 * env.max_episode_steps):
        _, _, _, truncated, _ = env.step(env.action_space.sample())
        if truncated:
            env.reset()
    with pytest.warns(UserWarning, match="render_mode"):
        assert env.render() is None


def test_env_imports_only_numpy_and_gymnasium():
    code = (
        "import sys\n"
        "from uav_aoi_env import UavAoIEnv\n"
        "import uav_aoi_env.plotting\n"
        "env = UavAoIEnv(render_mode='rgb_array')\n"
        "env.reset(seed=0)\n"
        "env.step(0)\n"
        "assert env.render().shape == (700, 600, 3)\n"
        "heavy = sorted(name for name in ('matplotlib', 'PIL', 'torch', 'pandas') if name in sys.modules)\n"
        "assert not heavy, heavy\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_bad_render_mode():
    with pytest.raises(ValueError, match="render_mode"):
        UavAoIEnv(render_mode="rgb_array_list")


def test_human_mode_without_display(agg_backend):
    env = UavAoIEnv(num_devices=5, render_mode="human")
    env.reset(seed=0)
    env.step(0)
    assert env.render() is None
    env.close()
    env.close()


def test_human_mode_without_matplotlib(monkeypatch):
    monkeypatch.setitem(sys.modules, "matplotlib", None)
    monkeypatch.setitem(sys.modules, "matplotlib.pyplot", None)
    env = UavAoIEnv(num_devices=5, render_mode="human")
    with pytest.raises(gym.error.DependencyNotInstalled, match="matplotlib"):
        env.reset(seed=0)


@pytest.mark.parametrize("render_mode", ["rgb_array", "human"])
def test_check_env_with_render_modes(render_mode, agg_backend):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        sb3_check_env(UavAoIEnv(num_devices=5, render_mode=render_mode), warn=True, skip_render_check=False)
        # Gymnasium's checker also makes the env in every declared render mode through its spec.
        env = gym.make(f"uav_aoi_env:{ENV_ID}", num_devices=5, render_mode=render_mode)
        gym_check_env(env.unwrapped)
        env.close()


def test_format_power():
    assert format_power(31e-6) == "31.0 µW"
    assert format_power(5.05e-3) == "5.05 mW"
    assert format_power(0.25e-3) == "250 µW"
    assert format_power(1.2) == "1.20 W"


def test_draw_text_clips_at_the_border():
    canvas = np.zeros((20, 20, 3), dtype=np.float32)
    rendering.draw_text(canvas, "λ=1 µW?~", -7, 15, (255, 255, 255))
    assert canvas.max() == 255


def test_plot_episode_writes_png_and_gif(tmp_path, agg_backend):
    from uav_aoi_env.plotting import plot_episode, plot_trajectory_grid

    env = gym.make(f"uav_aoi_env:{ENV_ID}", num_devices=3, max_episode_steps=12)
    policy = MaxAgeFirstPolicy(env, seed=0)
    episode = plot_episode(env, policy, tmp_path / "episode.png", seed=0, gif_path=tmp_path / "episode.gif")
    assert (tmp_path / "episode.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (tmp_path / "episode.gif").read_bytes()[:6] == b"GIF89a"
    assert episode["positions"].shape == (13, 2)
    assert episode["ages"].shape == (13, 3)
    for key in ("action", "scheduled", "power", "aoi", "reward"):
        assert episode[key].shape == (12,)
    np.testing.assert_array_equal(episode["ages"][1:, :][np.arange(12), episode["scheduled"]], 1.0)
    np.testing.assert_allclose(episode["aoi"], episode["ages"][1:].mean(axis=1))
    # Playing again with the same seed gives the same episode.
    again = plot_episode(env, MaxAgeFirstPolicy(env, seed=0), tmp_path / "again.png", seed=0)
    np.testing.assert_array_equal(again["action"], episode["action"])

    plot_trajectory_grid({"λ = 100": {"a": episode, "b": again}}, tmp_path / "grid.png", title="two")
    assert (tmp_path / "grid.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_plot_episode_bad_input(tmp_path, agg_backend):
    from uav_aoi_env.plotting import play_episode, plot_trajectory_grid

    with pytest.raises(ValueError, match="env must be a UavAoIEnv"):
        play_episode(gym.make("CartPole-v1"), MaxAgeFirstPolicy(UavAoIEnv()))
    with pytest.raises(ValueError, match="policy must have"):
        play_episode(UavAoIEnv(), object())
    with pytest.raises(ValueError, match="episodes must hold"):
        plot_trajectory_grid({}, tmp_path / "empty.png")
