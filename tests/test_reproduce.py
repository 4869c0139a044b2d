"""CI's smoke test of the paper reproduction: the same code as the presets, on tiny budgets."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
FIGURES = ("meta_loss", "meta_train_reward", "convergence", "num_tasks", "aoi_power")


def test_smoke_preset_writes_every_figure_and_resumes(tmp_path: Path) -> None:
    command = [sys.executable, "examples/reproduce_paper.py", "--preset", "smoke", "--out", str(tmp_path), "--workers", "1"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    first = subprocess.run(command, capture_output=True, text=True, cwd=ROOT, env=env, timeout=600, check=False)
    assert first.returncode == 0, first.stdout[-3000:] + first.stderr[-3000:]
    for name in FIGURES:
        frame = pd.read_csv(tmp_path / f"{name}.csv")
        assert not frame.empty and "method" in frame.columns, name
        assert (tmp_path / f"{name}.png").read_bytes()[:4] == b"\x89PNG", name
        assert str(tmp_path / f"{name}.png") in first.stdout
    methods = set(pd.read_csv(tmp_path / "aoi_power.csv")["method"])
    assert {"MetaDQN (FOMAML)", "multi-task DQN", "random init", "max-age-first", "round-robin"} <= methods
    assert set(pd.read_csv(tmp_path / "aoi_power.csv")["lam"]) == {float(lam) for lam in range(0, 1001, 100)}
    assert "Claim 2" in (tmp_path / "tables.md").read_text()

    # A rerun finds every run in the cache and redoes none.
    second = subprocess.run(command, capture_output=True, text=True, cwd=ROOT, env=env, timeout=600, check=False)
    assert second.returncode == 0, second.stderr[-3000:]
    assert "0 to run" in second.stdout and "to run" in second.stdout
    assert all(line.endswith("0 to run") for line in second.stdout.splitlines() if "to run" in line)
