"""
Runs the Python examples of the README, the quick start and the MetaDQN page as written, and writes
what each printed, with its times, to ``docs/examples/<name>.txt``: the output the pages quote.

    OMP_NUM_THREADS=1 python examples/page_examples.py            # all three, one after another
    OMP_NUM_THREADS=1 python examples/page_examples.py quickstart

Each example is the first ```python block of its page's section, and its quoted output the first
```text block of the same section. It runs in a fresh interpreter in an empty temporary folder, with
one torch thread, in phases cut at the lines that start a phase (``multitask_env = ...``: the multi-task
DQN's training, ``test_env`` or ``for init``: the adaptation to the test tasks), so that the file gives the CPU time
(user + system) and the wall clock of each. ``tests/test_docs.py`` runs the same code with tiny budgets
(``SMALL``) and checks that it prints the same labelled lines, that each page quotes the committed
output and that the times it quotes are these.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import re
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "docs" / "examples"

# name: (page, the heading of the section that holds the example)
EXAMPLES = {
    "quickstart": ("docs/guide/quickstart.md", "## A first example"),
    "readme": ("README.md", "## Example"),
    "metadqn": ("docs/modules/metadqn.md", "## Example"),
}
# The tests' budgets: each replacement must change the code.
SMALL = {
    "quickstart": [("72_000", "3_600"), ("n_episodes=10", "n_episodes=1")],
    "readme": [("72_000", "1_200"), ("36_000", "600"), ("n_episodes=30", "n_episodes=1")],
    "metadqn": [("72_000", "1_200"), ("36_000", "600"), ("n_episodes=30", "n_episodes=1")],
}
# A top-level line that starts with one of these starts a new phase.
PHASES = {"multitask_env": "multi-task DQN training", "test_env": "adaptation", "for init": "adaptation"}
FIRST_PHASE = "training"


def section(name: str) -> str:
    """The text of the example's section, from its heading to the next heading of the same level."""
    page, heading = EXAMPLES[name]
    text = (ROOT / page).read_text()
    start = text.index(f"\n{heading}\n") + 1
    end = text.find(f"\n{heading.split()[0]} ", start + len(heading))
    return text[start : len(text) if end < 0 else end]


def _block(name: str, language: str) -> str:
    match = re.search(rf"```{language}\n(.*?)```", section(name), re.DOTALL)
    if match is None:
        raise ValueError(f"{name}: no ```{language} block in {EXAMPLES[name][0]}, {EXAMPLES[name][1]!r}")
    return match.group(1)


def code(name: str) -> str:
    """The example's code: the first ```python block of its section."""
    return _block(name, "python")


def quoted_output(name: str) -> str:
    """The output the page quotes: the first ```text block of the section."""
    return _block(name, "text")


def small_code(name: str) -> str:
    """The example with the tests' budgets."""
    small = code(name)
    for old, new in SMALL[name]:
        if old not in small:
            raise ValueError(f"{name}: {old!r} is not in the example")
        small = small.replace(old, new)
    return small


def phases(source: str) -> list[tuple[str, str]]:
    """The code cut into (phase name, code) at the lines that start a phase."""
    parts: list[tuple[str, list[str]]] = [(FIRST_PHASE, [])]
    for line in source.splitlines(keepends=True):
        marker = next((label for start, label in PHASES.items() if line.startswith(start)), None)
        if marker is not None and marker not in [label for label, _ in parts]:
            parts.append((marker, []))
        parts[-1][1].append(line)
    return [(label, "".join(lines)) for label, lines in parts if "".join(lines).strip()]


_CHILD = r"""
import json, os, sys, time
import torch
torch.set_num_threads(1)
parts = json.loads(sys.argv[1])
namespace = {"__name__": "__main__"}
times = []
for label, source in parts:
    cpu, wall = time.process_time(), time.perf_counter()
    exec(compile(source, "<example>", "exec"), namespace)
    sys.stdout.flush()
    times.append((label, time.process_time() - cpu, time.perf_counter() - wall))
print(json.dumps(times), file=sys.stderr)
"""


def run(source: str, timeout: float | None = None) -> tuple[str, list[tuple[str, float, float]]]:
    """Run ``source`` in a fresh interpreter in an empty folder: its stdout and (phase, CPU s, wall s) per phase."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": os.pathsep.join([str(ROOT), str(ROOT / "envs")])}
    with tempfile.TemporaryDirectory() as folder:
        result = subprocess.run(
            [sys.executable, "-c", _CHILD, json.dumps(phases(source))],
            cwd=folder, env=env, capture_output=True, text=True, timeout=timeout,
        )  # fmt: skip
    if result.returncode != 0:
        raise RuntimeError(f"the example failed:\n{result.stderr}")
    times = [tuple(entry) for entry in json.loads(result.stderr.strip().splitlines()[-1])]
    return result.stdout, times  # type: ignore[return-value]


def header(name: str, times: list[tuple[str, float, float]]) -> str:
    import torch

    page, heading = EXAMPLES[name]
    lines = [
        f'# the example of {page}, "{heading}", as written, run by examples/page_examples.py',
        f"# {datetime.date.today().isoformat()}, Python {platform.python_version()}, torch {torch.__version__}, "
        f"one torch thread, OMP_NUM_THREADS=1, on {os.cpu_count()} CPU cores",
    ]
    for label, cpu, wall in [*times, ("total", sum(t[1] for t in times), sum(t[2] for t in times))]:
        lines.append(f"# {label}: CPU time {cpu:.1f} s, wall clock {wall:.1f} s")
    return "\n".join(lines) + "\n"


def read(name: str) -> tuple[str, dict[str, float]]:
    """A committed output: what the example printed, and the CPU seconds of each phase (and ``total``)."""
    text = (OUT / f"{name}.txt").read_text()
    cpu = {label: float(value) for label, value in re.findall(r"^# ([\w -]+): CPU time ([\d.]+) s", text, re.MULTILINE)}
    return "".join(line for line in text.splitlines(keepends=True) if not line.startswith("# ")), cpu


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("names", nargs="*", metavar="NAME", help=f"the examples to run (default: all): {', '.join(EXAMPLES)}")
    args = parser.parse_args(argv)
    unknown = sorted(set(args.names) - set(EXAMPLES))
    if unknown:
        parser.error(f"unknown examples {unknown}; choose from {list(EXAMPLES)}")
    OUT.mkdir(parents=True, exist_ok=True)
    for name in args.names or list(EXAMPLES):
        print(f"running the {name} example ...", file=sys.stderr, flush=True)
        stdout, times = run(code(name))
        (OUT / f"{name}.txt").write_text(header(name, times) + stdout)
        print(header(name, times) + stdout, file=sys.stderr, flush=True)


if __name__ == "__main__":
    main()
