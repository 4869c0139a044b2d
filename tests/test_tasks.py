"""Tests of ``UavTask`` and the paper's task sets."""

import dataclasses
import pickle

import numpy as np
import pytest

from uav_aoi_env import PAPER_LAMBDAS, UavTask, paper_tasks, sample_layout


def as_set(task: UavTask) -> frozenset:
    return frozenset(map(tuple, task.device_positions.tolist()))


@pytest.mark.parametrize("num_devices", [5, 10])
def test_paper_splits_lambdas(num_devices):
    train, test = paper_tasks(num_devices, "train"), paper_tasks(num_devices, "test")
    assert [task.lam for task in train] == [100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0, 900.0, 1000.0]
    assert [task.lam for task in test] == [0.0, 100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0, 900.0, 1000.0]
    assert PAPER_LAMBDAS["train"] == tuple(task.lam for task in train)
    assert PAPER_LAMBDAS["test"] == tuple(task.lam for task in test)
    # The adaptation figure's task.
    assert test[3].lam == 300.0
    assert all(task.num_devices == num_devices for task in train + test)


@pytest.mark.parametrize("num_devices", [5, 10])
@pytest.mark.parametrize("split", ["train", "test"])
def test_paper_layouts_on_distinct_cell_centres(num_devices, split):
    for task in paper_tasks(num_devices, split):
        positions = task.device_positions
        assert positions.shape == (num_devices, 2)
        assert np.all((positions > 0.0) & (positions < 1000.0))
        np.testing.assert_array_equal(positions % 100.0, np.full_like(positions, 50.0))
        assert len(as_set(task)) == num_devices
        np.testing.assert_array_equal(task.weights, np.ones(num_devices))


@pytest.mark.parametrize("num_devices", [5, 10])
def test_paper_tasks_are_fixed(num_devices):
    for split in ("train", "test"):
        assert paper_tasks(num_devices, split) == paper_tasks(num_devices, split)


@pytest.mark.parametrize("num_devices", [5, 10])
def test_layouts_differ_within_and_across_splits(num_devices):
    train = {as_set(task) for task in paper_tasks(num_devices, "train")}
    test = {as_set(task) for task in paper_tasks(num_devices, "test")}
    assert len(train) == 10 and len(test) == 11
    assert not train & test


def test_paper_tasks_follow_the_grid():
    for task in paper_tasks(3, "test", grid_size=200.0, n_cells=4):
        assert np.all(task.device_positions % 50.0 == 25.0)
        assert np.all(task.device_positions < 200.0)


def test_five_and_ten_devices_differ():
    assert paper_tasks(5, "train")[0].num_devices == 5
    assert paper_tasks(10, "train")[0].num_devices == 10


def test_sample_layout():
    rng = np.random.default_rng(0)
    layout = sample_layout(100, rng)
    assert len({tuple(p) for p in layout.tolist()}) == 100
    with pytest.raises(ValueError, match="num_devices"):
        sample_layout(101, rng)
    with pytest.raises(ValueError, match="n_cells"):
        sample_layout(1, rng, n_cells=0)
    with pytest.raises(ValueError, match="grid_size"):
        sample_layout(1, rng, grid_size=-5.0)


# ---------------------------------------------------------------------------------------------- UavTask
def test_weights_default_to_ones():
    task = UavTask(lam=10, device_positions=[[50, 50], [150, 250]])
    assert task.weights.dtype == np.float64
    np.testing.assert_array_equal(task.weights, [1.0, 1.0])
    assert task.lam == 10.0 and isinstance(task.lam, float)
    assert task.num_devices == 2


def test_equality_and_hash():
    task = UavTask(300.0, [[50.0, 50.0], [150.0, 250.0]])
    same = UavTask(300, np.array([[50, 50], [150, 250]]), weights=[1, 1])
    assert task == same and hash(task) == hash(same)
    assert len({task, same}) == 1
    assert {task: "a"}[same] == "a"
    assert task != UavTask(400.0, [[50.0, 50.0], [150.0, 250.0]])
    assert task != UavTask(300.0, [[50.0, 50.0], [150.0, 350.0]])
    assert task != UavTask(300.0, [[50.0, 50.0], [150.0, 250.0]], weights=[1.0, 2.0])
    assert task != "task"
    # -0.0 == 0.0, so the hash must agree too.
    zero, negative_zero = UavTask(1.0, [[0.0, 50.0]]), UavTask(1.0, [[-0.0, 50.0]])
    assert zero == negative_zero and hash(zero) == hash(negative_zero)


def test_immutability():
    positions = np.array([[50.0, 50.0], [150.0, 250.0]])
    task = UavTask(300.0, positions)
    with pytest.raises(dataclasses.FrozenInstanceError):
        task.lam = 1.0  # type: ignore[misc]
    with pytest.raises(ValueError, match="read-only"):
        task.device_positions[0, 0] = 1.0
    with pytest.raises(ValueError, match="read-only"):
        task.weights[0] = 2.0
    # The task owns a copy of its input.
    positions[0, 0] = 999.0
    assert task.device_positions[0, 0] == 50.0


def test_pickled_task_stays_equal_and_read_only():
    task = UavTask(300.0, [[50.0, 50.0], [150.0, 250.0]], weights=[1.0, 2.0])
    clone = pickle.loads(pickle.dumps(task))
    assert clone == task and hash(clone) == hash(task)
    with pytest.raises(ValueError, match="read-only"):
        clone.device_positions[0, 0] = 1.0
    with pytest.raises(ValueError, match="read-only"):
        clone.weights[0] = 1.0


def test_bad_weights():
    with pytest.raises(ValueError, match="weights must be finite and >= 0"):
        UavTask(1.0, [[50.0, 50.0]], weights=[-1.0])
    with pytest.raises(ValueError, match="weights must be finite and >= 0"):
        UavTask(1.0, [[50.0, 50.0]], weights=[float("nan")])


def test_repr_names_lambda():
    assert repr(UavTask(300.0, [[50.0, 50.0]])).startswith("UavTask(lam=300, device_positions=")
