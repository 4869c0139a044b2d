"""
CI: the committed study folders under docs/ are what their report code writes from their committed caches.

Each folder's commands (those of docs/guide/reproduce.md, docs/results.md and docs/guide/payoff.md)
run on a temporary copy of it, with every backend's ``run`` and Optuna's ``Study.optimize`` refusing
work: the reports (figure CSVs, PNGs, tables) are rebuilt from the cached runs, and a command that
would train fails instead. Then every file of the copy, its run cache included, must equal the
committed one byte for byte, and the copy must hold no file that is not committed.

    python .ci/regenerate_reports.py                 # the check: every folder, 2 at a time
    python .ci/regenerate_reports.py results budget  # some folders only
    python .ci/regenerate_reports.py --update        # write the regenerated reports into docs/

``--update`` is for after a change of the report code. The PNGs are byte-identical only with the
matplotlib (and its FreeType) that wrote them: where those change, ``--update`` rewrites them.
"""

from __future__ import annotations

import argparse
import filecmp
import os
import runpy
import shlex
import shutil
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
# Folder under docs/: the commands that wrote it, longest first (each folder takes 1 to 3 minutes on one core).
FOLDERS: dict[str, list[str]] = {
    "payoff": [
        # --workers 1: a trial still to do would run in this process, where Study.optimize refuses it.
        "examples/search_meta.py --preset docs --families uav nav --out docs/payoff/search --workers 1",
        "examples/measure_payoff.py --preset docs --families uav nav --search-dir docs/payoff/search --out docs/payoff",
        "examples/map_payoff.py --preset docs --out docs/payoff/map --workers 1",
    ],
    "benchmark/lone-vs-batched": [
        "examples/reproduce_paper.py --preset quick --out docs/benchmark/lone-vs-batched/sb3 --learners sb3",
        "examples/reproduce_paper.py --preset quick --out docs/benchmark/lone-vs-batched/batched",
        "examples/compare_results.py docs/benchmark/lone-vs-batched/sb3 docs/benchmark/lone-vs-batched/batched "
        "--out docs/benchmark/lone-vs-batched/comparison.md",
    ],
    "results-10dev": [
        "examples/reproduce_paper.py --preset docs --devices 10 --arms fomaml fomaml_adam reptile "
        "--figure meta_loss meta_train_reward convergence aoi_power --out docs/results-10dev"
    ],
    "results": ["examples/reproduce_paper.py --preset docs --out docs/results"],
    "results-100dbm": [
        "examples/reproduce_paper.py --preset docs --noise-dbm -100 --arms fomaml fomaml_adam reptile "
        "--out docs/results-100dbm"
    ],
    "budget": [
        "examples/reproduce_paper.py --preset budget --out docs/budget --budget-points 2 --resume-every 50 --workers 2"
    ],
    "search": ["examples/search_hyperparams.py --preset docs --out docs/search --learners sb3"],
}
# Committed folders that a folder's commands read besides its own (compare_results.py compares two folders).
READS: dict[str, list[str]] = {}


def refuse(*args: object, **kwargs: object) -> None:
    raise SystemExit(
        "regenerate_reports: this command would run training or adaptation runs that the committed cache lacks; "
        "a report regeneration runs none (run the study itself to fill the cache)"
    )


def guarded(script: str, arguments: list[str]) -> None:
    """Run ``script`` as ``__main__`` with every backend's ``run`` and Optuna's ``optimize`` refusing work."""
    from sb3_maml.experiments import backends

    for backend in (backends.SerialBackend, backends.ProcessBackend, backends.RayBackend):
        backend.run = refuse  # type: ignore[method-assign]
    try:
        import optuna
    except ImportError:
        pass
    else:
        optuna.study.Study.optimize = refuse  # type: ignore[method-assign]
    sys.path.insert(0, str(Path(script).resolve().parent))
    sys.argv = [script, *arguments]
    runpy.run_path(script, run_name="__main__")


def files(folder: Path) -> set[Path]:
    return {path.relative_to(folder) for path in folder.rglob("*") if path.is_file()}


def regenerate(name: str, root: Path) -> tuple[list[str], str]:
    """
    Copy the folder (and the folders it reads) to ``root/docs`` and run its commands from ``root``, so
    that the paths the reports name read ``docs/...`` as committed; return the copy's differences from
    the committed folder, and the commands' output.
    """
    for folder in [name, *READS.get(name, [])]:
        shutil.copytree(DOCS / folder, root / "docs" / folder)
    env = dict(os.environ, OMP_NUM_THREADS="1", MPLBACKEND="Agg")
    output = ""
    for command in FOLDERS[name]:
        script, *arguments = shlex.split(command)
        result = subprocess.run(
            [sys.executable, str(Path(__file__).resolve()), "--guarded", str(ROOT / script), *arguments],
            cwd=root, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        )  # fmt: skip
        output += f"$ {command}\n{result.stdout}"
        if result.returncode != 0:
            return [f"FAILED: `{command}` exited with {result.returncode}"], output
    committed, written = DOCS / name, root / "docs" / name
    problems = [f"{path}: written, not committed" for path in sorted(files(written) - files(committed))]
    problems += [f"{path}: committed, not written" for path in sorted(files(committed) - files(written))]
    for path in sorted(files(written) & files(committed)):
        if not filecmp.cmp(written / path, committed / path, shallow=False):
            problems.append(f"{path}: differs")
    return problems, output


def check(name: str, update: bool) -> tuple[bool, str]:
    """Regenerate one folder; return whether it passed (or was updated) and what to print."""
    began = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        problems, output = regenerate(name, Path(tmp))
        stages = [line for line in output.splitlines() if " to run" in line]
        lines = [f"docs/{name}: {'differs' if problems else 'identical'} ({time.perf_counter() - began:.0f} s)"]
        lines += [f"  {line}" for line in [*stages, *problems]]
        if any(problem.startswith("FAILED") for problem in problems):
            return False, "\n".join([*lines, output[-6000:]])
        if any(Path(problem.split(":")[0]).parts[0] == "runs" for problem in problems):
            return False, "\n".join([*lines, "  the run cache changed: nothing is copied back"])
        if problems and update:
            written = Path(tmp) / "docs" / name
            for path in sorted(files(written)):
                if path.parts[0] != "runs":
                    shutil.copyfile(written / path, DOCS / name / path)
            return True, "\n".join([*lines, f"  updated docs/{name}"])
        return not problems, "\n".join(lines)


def main() -> int:
    if sys.argv[1:2] == ["--guarded"]:
        guarded(sys.argv[2], sys.argv[3:])
        return 0
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("folders", nargs="*", metavar="FOLDER", help=f"under docs/ (default: all): {', '.join(FOLDERS)}")
    parser.add_argument("--update", action="store_true", help="copy the regenerated reports (not runs/) into docs/")
    parser.add_argument("--jobs", type=int, default=2, help="folders regenerated at once (default 2)")
    args = parser.parse_args()
    unknown = sorted(set(args.folders) - set(FOLDERS))
    if unknown:
        parser.error(f"unknown folders {unknown}; the folders are {', '.join(FOLDERS)}")
    names = [name for name in FOLDERS if not args.folders or name in args.folders]
    start = time.perf_counter()
    with ThreadPoolExecutor(max_workers=max(args.jobs, 1)) as pool:
        results = [pool.submit(check, name, args.update) for name in names]
        passed = True
        for future in results:
            ok, text = future.result()
            print(text, flush=True)
            passed &= ok
    print(f"{'done' if passed else 'FAILED'} in {(time.perf_counter() - start) / 60:.1f} min")
    return 0 if passed else 1


if __name__ == "__main__":
    sys.exit(main())
