"""Shared test settings: one torch thread, like CI, and SB3's style of tiny budgets."""

import importlib
import sys
from collections.abc import Callable
from pathlib import Path
from types import ModuleType

import pytest
import torch as th

th.set_num_threads(1)

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


@pytest.fixture
def import_example() -> Callable[[str], ModuleType]:
    """Import a module of ``examples/`` (which is not a package) by name."""

    def load(name: str) -> ModuleType:
        sys.path.insert(0, str(EXAMPLES))
        try:
            return importlib.import_module(name)
        finally:
            sys.path.remove(str(EXAMPLES))

    return load
