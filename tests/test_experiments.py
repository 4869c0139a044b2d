"""The study machinery of ``sb3_maml.experiments``: cache keys, the job graph, backends and batched jobs."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch as th

from sb3_maml import MetaDQN, ResumeCheckpointCallback, save_resume_checkpoint
from sb3_maml.evaluation import GreedyLanes, evaluate_greedy, evaluate_greedy_batched
from sb3_maml.experiments import (
    JobGraph,
    ProcessBackend,
    RunCache,
    SerialBackend,
    make_backend,
    run_job,
    run_key,
    run_study,
)
from sb3_maml.experiments.graph import Job

ROOT = Path(__file__).resolve().parents[1]


def _graph(training: list[dict], adaptation: list[dict], folder: Path, workers: int = 1, max_lanes: int = 64) -> JobGraph:
    return JobGraph(
        training, adaptation, RunCache(folder), lambda s: s["arm"] == "multitask", lambda s: 1.0, workers, max_lanes
    )


def _adapt_spec(seed: int, task: int, **extra) -> dict:
    return {**dict(kind="adapt", arm="random", devices=5, seed=seed, task=task, init=None, episodes=2, eval_every=1), **extra}


def test_run_key_is_stable_and_names_the_run() -> None:
    spec = dict(kind="adapt", arm="random", devices=5, noise_dbm=-90.0, seed=3, task=1)
    key = run_key(spec)
    assert key.startswith("adapt_random_5_-90.0_3_") and len(key.rsplit("_", 1)[1]) == 10
    assert run_key(dict(reversed(list(spec.items())))) == key  # the order of the keys does not matter
    assert run_key({**spec, "seed": 4}) != key
    with pytest.raises(ValueError, match="JSON-serialisable"):
        run_key({"kind": "adapt", "init": object()})


def test_the_committed_studies_hold_every_run_of_their_commands(import_example) -> None:
    # docs/results, docs/results-10dev and docs/results-100dbm are made by their documented commands with
    # the default (batched) learners: planning each must name exactly runs its cache holds, so that the
    # command redoes nothing, and none of them holds a run of lone SB3 learners.
    study = import_example("uav_study.study")
    docs = study.PRESETS["docs"]
    three_arms = dict(meta_arms=["fomaml", "fomaml_adam", "reptile"])
    folders = {
        "results": (dict(docs), None),
        "results-10dev": (
            dict(docs, devices=[10], **three_arms),
            ("meta_loss", "meta_train_reward", "convergence", "aoi_power"),
        ),
        "results-100dbm": (dict(docs, noise_dbm=[-100.0], **three_arms), None),
    }
    for folder, (preset, figures) in folders.items():
        figures = tuple(figures or study.preset_figures(preset))
        train, adapt = study.plan(preset, figures)
        cache = RunCache(ROOT / "docs" / folder / "runs")
        missing = [run_key(spec) for spec in [*train, *adapt] if not cache.done(spec)]
        assert not missing and len(train) + len(adapt) > 300, folder
        lone_train, lone_adapt = study.plan(dict(preset, learners="sb3"), figures)
        assert not any(cache.done(spec) for spec in [*lone_train, *lone_adapt]), folder
    with pytest.raises(ValueError, match="learners must be one of"):
        study.plan(dict(docs, learners="gpu"), tuple(study.preset_figures(docs)))


def test_the_lone_against_batched_pair_holds_every_run_of_its_commands(import_example) -> None:
    # The benchmarks page's pair: the quick preset's runs with lone SB3 learners, and with batched ones,
    # each in its own cache under docs/benchmark/lone-vs-batched, so that their commands redo nothing.
    study = import_example("uav_study.study")
    for learners in ("sb3", "batched"):
        quick = dict(study.PRESETS["quick"], learners=learners)
        train, adapt = study.plan(quick, tuple(study.preset_figures(quick)))
        cache = RunCache(ROOT / "docs" / "benchmark" / "lone-vs-batched" / learners / "runs")
        missing = [run_key(spec) for spec in [*train, *adapt] if not cache.done(spec)]
        assert not missing and len(train) + len(adapt) > 50


def test_batched_adaptation_specs_are_grouped_by_their_shared_settings(tmp_path: Path) -> None:
    batched = [_adapt_spec(seed, task, learners="batched") for seed in range(5) for task in range(11)]
    longer = [dict(spec, episodes=10) for spec in batched[:20]]
    lone = [_adapt_spec(seed, 0) for seed in range(3)]
    stage = _graph([], [*batched, *longer, *lone], tmp_path, workers=2, max_lanes=30).stages()[-1]
    sizes = sorted(len(job.specs) for job in stage.jobs)
    # 55 runs in lockstep need two jobs of at most 30; 20 longer ones, two jobs (one per worker); 3 lone runs.
    assert sizes == [1, 1, 1, 10, 10, 27, 28]
    for job in stage.jobs:
        shared = {(spec["episodes"], spec.get("learners")) for spec in job.specs}
        assert len(shared) == 1
    assert stage.summary().startswith("adaptation: 0 of 78 runs cached, 78 to run\n  as 7 jobs")
    # Cached runs are left out.
    RunCache(tmp_path).write(batched[0], pd.DataFrame({"episode": [0]}))
    again = _graph([], batched, tmp_path, workers=1).stages()[-1]
    assert again.n_cached == 1 and sum(len(job.specs) for job in again.jobs) == 54


def test_multitask_runs_batch_by_seed_and_training_without_weights_is_redone(tmp_path: Path) -> None:
    common = dict(kind="train", devices=5, n_tasks=10, meta_epochs=2, learners="batched")
    multitask = [dict(common, arm="multitask", seed=seed) for seed in range(3)]
    meta = [dict(common, arm="fomaml", seed=seed) for seed in range(3)]
    warm = dict(common, arm="searched", seed=0, init=f"{run_key(multitask[0])}.pt")
    adapt = [_adapt_spec(0, task, init=f"{run_key(meta[0])}.pt", learners="batched") for task in range(2)]
    stages = _graph([*multitask, *meta, warm], adapt, tmp_path).stages()
    assert [stage.label for stage in stages] == [
        "meta-training and pre-training",
        "meta-training from pre-trained θ",
        "adaptation",
    ]
    assert sorted(len(job.specs) for job in stages[0].jobs) == [1, 1, 1, 3]
    # Everything finished, but the weights are gone (docs keep none): a missing adaptation run needs
    # its θ again, and only that training run is redone.
    cache = RunCache(tmp_path)
    for spec in [*multitask, *meta, warm, adapt[1]]:
        cache.write(spec, pd.DataFrame({"timesteps": [0]}))
    stages = _graph([*multitask, *meta, warm], adapt, tmp_path).stages()
    assert [len(stage.jobs) for stage in stages] == [1, 0, 1]
    assert stages[0].jobs[0].specs == (meta[0],)


def test_backends_validate_their_arguments() -> None:
    with pytest.raises(ValueError, match="workers must be an integer >= 1, got 0"):
        ProcessBackend(0)
    with pytest.raises(ValueError, match="backend must be one of"):
        make_backend("threads", 2)
    with pytest.raises(ValueError, match="address is for the ray backend only, got address='auto'"):
        make_backend("process", 2, address="auto")
    seen: list[int] = []
    SerialBackend().run(seen.append, [1, 2, 3], "test")
    assert seen == [1, 2, 3]


def test_the_ray_backend_refuses_an_address_where_no_cluster_listens() -> None:
    pytest.importorskip("ray")
    with pytest.raises(ValueError, match=r"address='127\.0\.0\.1:1': no Ray cluster could be reached there"):
        make_backend("ray", 2, address="127.0.0.1:1")
    with pytest.raises(ValueError, match=r"address must be 'HOST:PORT', 'ray://HOST:PORT' or 'auto', got 'nowhere'"):
        make_backend("ray", 2, address="nowhere")


def test_the_ray_backend_without_ray_says_how_to_install_it(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)  # as if Ray were not installed
    with pytest.raises(ImportError, match=r'backend "ray" needs Ray, which is an optional extra: pip install -e "\.\[ray\]"'):
        make_backend("ray", 2)


def test_greedy_lanes_act_like_each_weight_set(import_example) -> None:
    from sb3_maml import make_dqn
    from uav_aoi_env import UavAoIEnv, paper_tasks

    settings = import_example("paper_settings").DQN_SETTINGS
    tasks = paper_tasks(5, "test")[:3]
    models = [make_dqn(UavAoIEnv(num_devices=5, tasks=[task]), dict(settings, seed=seed)) for seed, task in enumerate(tasks)]
    lanes = GreedyLanes(models[0].q_net, [model.q_net.state_dict() for model in models])
    envs = [UavAoIEnv(num_devices=5, tasks=[task]) for task in tasks]
    batched = evaluate_greedy_batched(lanes, range(3), envs, 2, seed=7)
    lone = [
        evaluate_greedy(model, UavAoIEnv(num_devices=5, tasks=[task]), 2, seed=7)
        for model, task in zip(models, tasks, strict=True)
    ]
    for a, b in zip(batched, lone, strict=True):
        assert a == pytest.approx(b)
    state = models[0].q_net.state_dict()
    with pytest.raises(ValueError, match=r"states\[1\] has keys"):
        GreedyLanes(models[0].q_net, [state, {"q_net.0.weight": state["q_net.0.weight"]}])
    wrong = {name: value[..., :-1] if name == "q_net.0.weight" else value for name, value in state.items()}
    with pytest.raises(ValueError, match=r"states\[1\]\['q_net.0.weight'\] has shape"):
        GreedyLanes(models[0].q_net, [state, wrong])


def _tiny(spec: dict) -> dict:
    # 2 training tasks, 1 support + 1 query episode: one meta-epoch is 400 steps.
    return dict(spec, devices=5, noise_dbm=-90.0, n_tasks=2, shots=1, query_episodes=1, checkpoint_every=1, eval_episodes=1)


@pytest.mark.parametrize("kind", ["multitask", "adapt"])
def test_batched_jobs_compute_what_the_lone_sb3_runs_compute(tmp_path: Path, import_example, kind: str) -> None:
    study = import_example("uav_study.study").UavStudy()
    if kind == "multitask":
        specs = [_tiny(dict(kind="train", arm="multitask", seed=seed, meta_epochs=1)) for seed in (0, 1)]
    else:
        specs = [_tiny(_adapt_spec(seed, task, noise_dbm=-90.0, eval_episodes=1)) for seed, task in ((0, 2), (1, 7))]
    batched = [dict(spec, learners="batched") for spec in specs]
    for spec in specs:
        run_job(study, Job(kind, (spec,)), tmp_path)
    written = run_job(study, Job(kind, tuple(batched)), tmp_path)
    assert len(written) == 2
    cache = RunCache(tmp_path)
    for lone, lockstep in zip(specs, batched, strict=True):
        a, b = pd.read_csv(cache.path(lone)), pd.read_csv(cache.path(lockstep))
        assert list(a.columns) == list(b.columns) and len(a) == len(b) > 1
        # 300 gradient steps: the batched float rounding has not flipped a greedy evaluation action yet.
        pd.testing.assert_frame_equal(a, b, check_exact=False, rtol=1e-6)
        if kind == "multitask":
            assert set(a["meta_epoch"]) == {0.0, 1.0} and set(a["task"]) == set(range(11))
    if kind == "multitask":
        # The weights, after 50 gradient steps. Over the 300 steps above they can part ways on some CPUs
        # (seed 1 on an AMD EPYC: 1e-8 apart after 150 env steps, 2e-3 after 400), most likely because
        # rounding flipped a training action, after which the two runs learn from different transitions.
        short = [dict(spec, total_timesteps=150) for spec in specs]
        short_batched = [dict(spec, learners="batched") for spec in short]
        for spec in short:
            run_job(study, Job(kind, (spec,)), tmp_path)
        run_job(study, Job(kind, tuple(short_batched)), tmp_path)
        for spec, lockstep in zip(short, short_batched, strict=True):
            lone_weights = th.load(cache.path(spec, ".pt"))
            lockstep_weights = th.load(cache.path(lockstep, ".pt"))
            assert lone_weights.keys() == lockstep_weights.keys()
            for name, weight in lone_weights.items():
                assert th.allclose(weight, lockstep_weights[name], rtol=0.0, atol=1e-6), (spec["seed"], name)


def test_weights_that_do_not_fit_name_the_run(tmp_path: Path, import_example) -> None:
    study = import_example("uav_study.study").UavStudy()
    th.save({"q_net.0.weight": th.zeros(3, 3)}, tmp_path / "wrong.pt")
    spec = _tiny(_adapt_spec(0, 1, noise_dbm=-90.0, init="wrong.pt", eval_episodes=1, learners="batched"))
    with pytest.raises(ValueError, match=rf"adaptation run {run_key(spec)} \(init='wrong.pt'\): initial_weights do not fit"):
        run_job(study, Job("adaptation", (spec,)), tmp_path)


def test_run_study_runs_the_graph_and_then_finds_everything_cached(tmp_path: Path, import_example, capsys) -> None:
    study_module = import_example("uav_study.study")
    study = study_module.UavStudy()
    train = [_tiny(dict(kind="train", arm="fomaml", seed=0, meta_epochs=1, learners="batched", probe=False))]
    adapt = [
        _tiny(_adapt_spec(0, task, noise_dbm=-90.0, init=f"{run_key(train[0])}.pt", eval_episodes=1, learners="batched"))
        for task in (0, 10)
    ]
    run_study(study, train, adapt, tmp_path, SerialBackend())
    first = capsys.readouterr().out
    assert "adaptation: 0 of 2 runs cached, 2 to run" in first and "1 of them batched (2 to 2 runs" in first
    curves = RunCache(tmp_path).load(adapt, columns=("task",))
    assert set(curves["task"]) == {0, 10} and set(curves["lam"]) == {0.0, 1000.0}
    assert np.isfinite(curves["return"]).all()
    log = pd.read_csv(RunCache(tmp_path).path(train[0], "_log.csv"))
    assert "train/meta_loss" in log.columns
    run_study(study, train, adapt, tmp_path, SerialBackend())
    second = capsys.readouterr().out
    assert all(line.endswith(" 0 to run") for line in second.splitlines() if "to run" in line)
    json.dumps(train)  # specs stay JSON (they are the cache keys)


@pytest.mark.parametrize("arm", ["fomaml", "multitask"])
def test_an_interrupted_training_run_resumes_from_its_checkpoint(
    tmp_path: Path, import_example, monkeypatch: pytest.MonkeyPatch, arm: str
) -> None:
    study = import_example("uav_study.study").UavStudy()
    spec = _tiny(dict(kind="train", arm=arm, seed=0, meta_epochs=3))
    run_job(study, Job("train", (spec,)), tmp_path / "whole")
    study.resume_every = 1
    original = ResumeCheckpointCallback._on_rollout_start

    def crash_after_a_checkpoint(self: ResumeCheckpointCallback) -> None:
        if self.path.exists():  # the rollout after the first checkpoint: the machine is lost here
            raise KeyboardInterrupt
        original(self)

    with monkeypatch.context() as patch:
        patch.setattr(ResumeCheckpointCallback, "_on_rollout_start", crash_after_a_checkpoint)
        with pytest.raises(KeyboardInterrupt):
            run_job(study, Job("train", (spec,)), tmp_path / "broken")
    cache, whole = RunCache(tmp_path / "broken"), RunCache(tmp_path / "whole")
    checkpoint = cache.path(spec, ".resume.pt")
    assert checkpoint.exists() and not cache.done(spec)
    run_job(study, Job("train", (spec,)), tmp_path / "broken")
    assert not checkpoint.exists()
    for name, weight in th.load(whole.path(spec, ".pt")).items():
        assert th.equal(weight, th.load(cache.path(spec, ".pt"))[name]), name
    pd.testing.assert_frame_equal(pd.read_csv(whole.path(spec)), pd.read_csv(cache.path(spec)))
    assert set(pd.read_csv(cache.path(spec))["meta_epoch"]) == {0.0, 1.0, 2.0, 3.0}
    if arm == "fomaml":
        logs = [pd.read_csv(folder.path(spec, "_log.csv")) for folder in (whole, cache)]
        assert len(logs[0]) == len(logs[1]) == 3
        assert logs[0]["train/meta_loss"].tolist() == logs[1]["train/meta_loss"].tolist()


def test_a_checkpoint_of_another_run_is_refused(tmp_path: Path, import_example) -> None:
    study = import_example("uav_study.study").UavStudy()
    study.resume_every = 1
    spec = _tiny(dict(kind="train", arm="fomaml", seed=0, meta_epochs=2))
    other = dict(spec, seed=1)
    cache = RunCache(tmp_path)
    meta = MetaDQN(env=study.training_env(other), **study.meta_kwargs(other))
    meta.learn(10)
    save_resume_checkpoint(meta, cache.path(spec, ".resume.pt"), dict(spec=other, states=[]))
    with pytest.raises(ValueError, match=r"resume checkpoint '.*\.resume\.pt' was written for another run"):
        run_job(study, Job("train", (spec,)), tmp_path)
    cache.path(spec, ".resume.pt").write_bytes(b"\0" * 10)
    with pytest.raises(ValueError, match=r"\.resume\.pt' is not a readable resume checkpoint"):
        run_job(study, Job("train", (spec,)), tmp_path)


def test_a_batched_multitask_job_resumes_each_run_from_its_own_checkpoint(
    tmp_path: Path, import_example, monkeypatch: pytest.MonkeyPatch
) -> None:
    from sb3_maml.experiments import jobs

    study = import_example("uav_study.study").UavStudy()
    specs = tuple(_tiny(dict(kind="train", arm="multitask", seed=seed, meta_epochs=3, learners="batched")) for seed in (0, 1))
    run_job(study, Job("train", specs), tmp_path / "whole")
    study.resume_every = 1
    broken = RunCache(tmp_path / "broken")
    original = jobs._Resume.save_lane

    def crash_between_two_checkpoints(self, batched, k, states) -> None:
        # The machine is lost after the first run's first checkpoint, before the second run's.
        if k == 1 and broken.path(specs[0], ".resume.pt").exists():
            raise KeyboardInterrupt
        original(self, batched, k, states)

    with monkeypatch.context() as patch:
        patch.setattr(jobs._Resume, "save_lane", crash_between_two_checkpoints)
        with pytest.raises(KeyboardInterrupt):
            run_job(study, Job("train", specs), broken.folder)
    assert broken.path(specs[0], ".resume.pt").exists() and not broken.path(specs[1], ".resume.pt").exists()
    run_job(study, Job("train", specs), broken.folder)  # one run resumes, the other starts afresh, in one batch
    whole = RunCache(tmp_path / "whole")
    for spec in specs:
        assert not broken.path(spec, ".resume.pt").exists()
        for name, weight in th.load(whole.path(spec, ".pt")).items():
            assert th.equal(weight, th.load(broken.path(spec, ".pt"))[name]), (spec["seed"], name)
        pd.testing.assert_frame_equal(pd.read_csv(whole.path(spec)), pd.read_csv(broken.path(spec)))
