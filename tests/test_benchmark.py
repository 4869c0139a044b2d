"""The benchmark script runs end to end on tiny settings, in both modes (no timing is asserted)."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pandas as pd

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def test_adaptation_benchmark_reports_equal_returns_and_a_speed_up(tmp_path: Path) -> None:
    out = tmp_path / "adaptation.csv"
    command = [sys.executable, "benchmark.py", "--adaptation", "--threads", "1", "--runs", "2", "--episodes", "2"]
    command += ["--eval-every", "1", "--eval-episodes", "1", "--num-devices", "3", "--out", str(out)]
    result = subprocess.run(
        command, cwd=EXAMPLES, capture_output=True, text=True, timeout=300, env={**os.environ, "OMP_NUM_THREADS": "1"}
    )
    assert result.returncode == 0, result.stderr
    lines = result.stdout.strip().splitlines()
    assert re.fullmatch(r"adaptation speed-up: \d+\.\d+", lines[-1])
    # The batched runs compute what the lone SB3 runs compute: the same evaluated returns.
    assert "identical curves in 2 of 2 runs; final return, batched minus SB3: +0.0 [+0.0, +0.0]" in result.stdout
    assert "SB3 DQN one after another: run 2/2" in result.stderr
    assert out.exists()


def test_meta_training_benchmark_runs_both_learners_and_reports_their_ratio(tmp_path: Path) -> None:
    out = tmp_path / "benchmark.csv"
    command = [sys.executable, "benchmark.py", "--threads", "1", "--repeats", "1", "--steps", "100", "--num-devices", "3"]
    command += ["--support-episodes", "1", "--query-episodes", "1", "--out", str(out)]
    result = subprocess.run(
        command, cwd=EXAMPLES, capture_output=True, text=True, timeout=300, env={**os.environ, "OMP_NUM_THREADS": "1"}
    )
    assert result.returncode == 0, result.stderr
    assert re.search(r"fastest MetaDQN: 1 torch thread\(s\), ratio \d+\.\d\d", result.stdout)
    assert "1 thread(s), repeat 1/1: DQN" in result.stderr
    table = pd.read_csv(out)
    assert list(table.columns) == ["threads", "repeat", "dqn_steps_per_s", "metadqn_steps_per_s", "ratio"]
    assert len(table) == 1 and (table[["dqn_steps_per_s", "metadqn_steps_per_s"]] > 0).all(axis=None)


def test_context_benchmark_times_every_encoder_against_the_plain_dqn(tmp_path: Path) -> None:
    out = tmp_path / "context.csv"
    command = [sys.executable, "benchmark.py", "--context", "--threads", "1", "--repeats", "1", "--steps", "100"]
    command += ["--out", str(out)]
    result = subprocess.run(
        command, cwd=EXAMPLES, capture_output=True, text=True, timeout=300, env={**os.environ, "OMP_NUM_THREADS": "1"}
    )
    assert result.returncode == 0, result.stderr
    for family in ("nav", "uav"):
        assert re.search(rf"1 thread\(s\), {family}: DQN \d+ steps/s, mean \d+\.\d\dx, gru \d+\.\d\dx, window", result.stdout)
    table = pd.read_csv(out)
    assert set(table["learner"]) == {"dqn", "mean", "gru", "window"} and (table["steps_per_s"] > 0).all()
