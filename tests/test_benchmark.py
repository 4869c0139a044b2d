"""The benchmark script's adaptation mode runs end to end on tiny settings (no timing is asserted)."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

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
