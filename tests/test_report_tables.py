"""The reports as a reader sees them: tables without constant columns, figures a regeneration repeats byte for byte."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from sb3_maml.experiments import MarkdownTables
from sb3_maml.experiments.tables import split_constant
from sb3_maml.results import FIGURE_DPI, FIGURE_WIDTH, PANEL_HEIGHT, plot_lines


def results(setups: list[tuple[int, float]]) -> pd.DataFrame:
    rng = np.random.default_rng(0)
    return pd.DataFrame(
        [
            {"method": m, "devices": d, "noise_dbm": n, "seed": s, "task": t, "episode": e, "return": -e - rng.random()}
            for m in ("a", "b")
            for d, n in setups
            for s in range(3)
            for t in range(2)
            for e in (0, 5, 10)
        ]
    )


def test_a_column_with_one_value_is_said_once_above_the_table() -> None:
    summary = pd.DataFrame({"method": ["a", "b"], "devices": [5, 5], "noise_dbm": [-90.0, -90.0]})
    assert split_constant(summary, ["method", "devices", "noise_dbm"]) == (
        ["method"],
        "Every row: devices 5, noise_dbm -90.0.",
    )
    assert split_constant(summary.iloc[:1], ["method", "devices"]) == (["method", "devices"], "")  # one row keeps all
    tables = MarkdownTables()
    frame = results([(5, -90.0)])
    tables.table(frame[frame["episode"] == 10], ["method", "devices", "noise_dbm"], "return", "Return")
    tables.paired(frame, "a", ["devices", "noise_dbm", "episode"], "Minus a")
    text = "\n".join(tables.lines)
    assert text.count("Every row: devices 5, noise_dbm -90.0.") == 1  # the paired table has one arm: method too
    assert "Every row: method b, devices 5, noise_dbm -90.0." in text
    assert "| method | return (mean [95% CI]) | seeds | n |" in text
    assert "| episode | difference (mean [95% CI])" in text
    assert "devices |" not in text and "noise_dbm |" not in text
    # Where the set-ups differ, their columns stay.
    both = MarkdownTables()
    two = results([(5, -90.0), (10, -90.0)])
    both.table(two[two["episode"] == 10], ["method", "devices", "noise_dbm"], "return", "Return")
    assert "| method | devices | return (mean [95% CI]) | seeds | n |" in both.lines
    assert "Every row: noise_dbm -90.0." in both.lines


def test_figures_stack_their_panels_and_repeat_byte_for_byte(tmp_path: Path) -> None:
    from PIL import Image

    frame = results([(5, -90.0), (10, -90.0)])
    references = pd.DataFrame([{"method": "ref", "return": -4.0}])
    first, second = (
        plot_lines(frame, "episode", "return", tmp_path / name, col="devices", references=references, n_resamples=50)
        for name in ("first.png", "second.png")
    )
    assert first.read_bytes() == second.read_bytes()
    image = Image.open(first)
    assert b"Software" not in first.read_bytes() and "Software" not in image.info
    width, height = image.size
    assert width == FIGURE_WIDTH * FIGURE_DPI and height > 2 * PANEL_HEIGHT * FIGURE_DPI  # two panels, one above the other
