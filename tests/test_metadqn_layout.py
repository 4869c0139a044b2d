"""
MetaDQN's logging and module layout: one TensorBoard run per ``learn``, each task's own ε in the
query episodes, and an import graph without cycles in which ``sb3_maml.common`` stands alone.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest
from stable_baselines3.common.callbacks import BaseCallback

import sb3_maml.metadqn.metadqn as metadqn_module
from sb3_maml import MetaDQN
from tests.test_any_env import SETTINGS, _undeclared
from tests.toy_envs import ChainGoalEnv

PACKAGE = Path(metadqn_module.__file__).resolve().parents[1]


@pytest.mark.parametrize("warm_start_timesteps", [0, 40])
def test_one_tensorboard_run_per_learn(tmp_path: Path, warm_start_timesteps: int) -> None:
    pytest.importorskip("tensorboard")
    meta = MetaDQN(
        "MlpPolicy", ChainGoalEnv(), tensorboard_log=str(tmp_path), warm_start_timesteps=warm_start_timesteps, **SETTINGS
    )
    meta.learn(total_timesteps=120)  # a warm start and 2 meta-epochs of 2 tasks, or 3 meta-epochs
    meta.learn(total_timesteps=40, reset_num_timesteps=False)
    assert sorted(path.name for path in tmp_path.iterdir()) == ["MetaDQN_1"]
    meta.learn(total_timesteps=40)
    assert sorted(path.name for path in tmp_path.iterdir()) == ["MetaDQN_1", "MetaDQN_2"]
    assert any((tmp_path / "MetaDQN_1").glob("events.out.tfevents.*"))


@pytest.mark.parametrize("general", [False, True])
@pytest.mark.parametrize("support_episodes", [1, 2])
def test_the_query_acts_with_each_tasks_final_epsilon(support_episodes: int, general: bool) -> None:
    """
    Each task queries at the ε its adaptation ended with: the schedule's end, also after a single support
    episode on an env that declares no episode length (where ε stays at its initial value through that
    episode, the query must not go on acting at random), on both paths.
    """
    used: list[float] = []

    class Record(BaseCallback):
        def _on_step(self) -> bool:
            if self.locals["phase"] == "query":
                used.append(self.locals["learner"].exploration_rate)
            return True

    settings = {**SETTINGS, "exploration_fraction": 1.0, "support_episodes": support_episodes, "seed": 1}
    meta = MetaDQN("MlpPolicy", _undeclared("terminates"), **settings)
    if general:
        meta._lane_blocker = "forced onto the general path by the test"
    meta.learn(total_timesteps=1, callback=Record())
    assert used and all(rate == pytest.approx(meta.exploration_final_eps) for rate in used)


def _imports(path: Path) -> set[str]:
    """The ``sb3_maml`` modules (and packages) a module imports, type-only imports included."""
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names if alias.name.startswith("sb3_maml"))
        elif isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("sb3_maml"):
            for alias in node.names:
                submodule = f"{node.module}.{alias.name}"
                is_module = (PACKAGE.parent / (submodule.replace(".", "/") + ".py")).exists()
                found.add(submodule if is_module else node.module)
    return found


def _module_graph() -> dict[str, set[str]]:
    graph = {}
    for path in PACKAGE.rglob("*.py"):
        parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        graph[name] = _imports(path)
    return graph


def test_the_package_has_no_import_cycle() -> None:
    graph = _module_graph()
    state: dict[str, str] = {}

    def visit(node: str, path: list[str]) -> None:
        state[node] = "open"
        for target in sorted(graph.get(node, ())):
            if state.get(target) == "open":
                raise AssertionError(f"import cycle: {' -> '.join([*path, node, target])}")
            if target not in state:
                visit(target, [*path, node])
        state[node] = "done"

    for module in sorted(graph):
        if module not in state:
            visit(module, [])


def test_common_imports_nothing_of_metadqn_and_metadqn_py_holds_the_meta_epoch() -> None:
    graph = _module_graph()
    for module, targets in graph.items():
        if module.startswith("sb3_maml.common"):
            assert not {t for t in targets if t.startswith(("sb3_maml.metadqn", "sb3_maml.experiments"))}, module
            assert "sb3_maml" not in targets, module
    source = (PACKAGE / "metadqn" / "metadqn.py").read_text()
    for helper in ("def _run_lanes", "def _inner_step", "def _adapt_lanes", "def _lane_actions"):
        assert helper not in source  # the paper's loop lives in paper_loop.py


def test_common_stands_alone_at_run_time() -> None:
    """In a fresh interpreter, importing any module of sb3_maml.common loads nothing of metadqn or experiments."""
    modules = sorted(f"sb3_maml.common.{path.stem}" for path in (PACKAGE / "common").glob("*.py") if path.stem != "__init__")
    code = (
        "import sys\n"
        f"for name in {modules!r}:\n"
        "    __import__(name)\n"
        "loaded = sorted(m for m in sys.modules if m.startswith(('sb3_maml.metadqn', 'sb3_maml.experiments')))\n"
        "assert not loaded, loaded\n"
        "import sb3_maml\n"
        "assert sb3_maml.MetaDQN.__name__ == 'MetaDQN'  # the package's names still import on first use\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=PACKAGE.parent)
