"""
The package as a user installs it: the sdist and the wheel built from the source tree's files, the wheel
installed in a venv of its own, and ``python -m sb3_maml.zoo`` run from a folder outside the repository.

CI's ``.ci/wheel_check.sh`` does the same with ``python -m build``, ``twine check`` and every dependency
installed from the index; this test builds with setuptools' own PEP 517 hooks and lends the new venv
the dependencies of the running one, so that it needs no index and takes seconds.
"""

from __future__ import annotations

import os
import subprocess
import sys
import sysconfig
import tarfile
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# Where each package of setup.cfg's package_dir lives in the source tree.
PACKAGE_FOLDERS = {"sb3_maml": "sb3_maml", "uav_aoi_env": "envs/uav_aoi_env", "point_nav_env": "envs/point_nav_env"}


def source_files() -> list[str]:
    """The files a clone holds (tracked, or new and not ignored), relative to the repository's root."""
    try:
        listed = subprocess.run(
            ["git", "ls-files", "--cached", "--others", "--exclude-standard", "-z"],
            cwd=ROOT, capture_output=True, check=True, timeout=60,
        )  # fmt: skip
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("needs a git checkout of the repository")
    return [name for name in listed.stdout.decode().split("\0") if name and (ROOT / name).is_file()]


def expected_wheel_files(files: list[str]) -> set[str]:
    """The files of the three packages, at their paths in the wheel."""
    expected = set()
    for package, folder in PACKAGE_FOLDERS.items():
        expected |= {package + name[len(folder) :] for name in files if name.startswith(folder + "/")}
    return expected


def build(hook: str, source: Path, out: Path) -> Path:
    """``setuptools.build_meta.HOOK(out)`` run in ``source`` (a fresh process, as a build frontend runs it)."""
    out.mkdir(exist_ok=True)
    code = f"import sys\nfrom setuptools import build_meta\nprint(build_meta.{hook}(sys.argv[1]))"
    result = subprocess.run(
        [sys.executable, "-c", code, str(out)], cwd=source, capture_output=True, text=True, timeout=300, check=False
    )
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    return out / result.stdout.strip().splitlines()[-1]


# The two commands of a new user, as the docs quote them and the test below runs them.
TRAIN = ("-m", "sb3_maml.zoo", "train", "--algo", "metadqn", "--env", "PointNav-v0", "-n", "2000")
ENJOY = ("-m", "sb3_maml.zoo", "enjoy", "--algo", "metadqn", "--env", "PointNav-v0", "-f", "logs", "-n", "150", "--no-render")


def test_the_docs_commands_are_those_of_a_plain_install() -> None:
    """The RL Zoo page's commands need neither -conf nor --gym-packages; the install pages quote the ones tested below."""
    import re

    page = (ROOT / "docs" / "guide" / "rl_zoo.md").read_text()
    commands = re.findall(r"`(python -m sb3_maml\.zoo [^`]*)`", page) + re.findall(
        r"^(python -m sb3_maml\.zoo .*(?:\n {4}.*)*)", page, re.MULTILINE
    )
    assert len(commands) >= 10, commands
    for command in commands:
        assert "-conf" not in command.split() and "--gym-packages" not in command.split(), command
    for name in ("install.md", "env_point_nav.md"):
        text = (ROOT / "docs" / "guide" / name).read_text()
        for command in (TRAIN, ENJOY):
            assert " ".join(("python", *command)) in text, (name, command)


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_the_installed_wheel_holds_every_file_and_runs_the_zoo(tmp_path: Path) -> None:
    pytest.importorskip("setuptools", minversion="64")
    files = source_files()
    source = tmp_path / "source"
    for name in files:
        (source / name).parent.mkdir(parents=True, exist_ok=True)
        (source / name).write_bytes((ROOT / name).read_bytes())

    # The sdist, and the wheel built from it, as python -m build builds them.
    sdist = build("build_sdist", source, tmp_path / "dist")
    with tarfile.open(sdist) as archive:
        members = {name.split("/", 1)[1] for name in archive.getnames() if "/" in name}
        kwargs = {"filter": "data"} if hasattr(tarfile, "data_filter") else {}
        archive.extractall(tmp_path / "unpacked", **kwargs)  # type: ignore[arg-type]
    for name in ("README.md", "LICENSE", "setup.cfg", "pyproject.toml", "sb3_maml/hyperparams/metadqn.yml"):
        assert name in members, name
    (unpacked,) = (tmp_path / "unpacked").iterdir()
    wheel = build("build_wheel", unpacked, tmp_path / "dist")
    with zipfile.ZipFile(wheel) as archive:
        in_wheel = {name for name in archive.namelist() if ".dist-info/" not in name}
    expected = expected_wheel_files(files)
    assert {"sb3_maml/hyperparams/metadqn.yml", "sb3_maml/hyperparams/multitask_dqn.yml"} <= expected
    assert sorted(expected - in_wheel) == [], "files the wheel misses"
    assert sorted(in_wheel - expected) == [], "files in the wheel that the source tree does not hold"

    # A venv of its own with the wheel installed (not editable), the dependencies lent by the running
    # interpreter's site-packages (a plain path: its .pth files, the editable install's among them, stay out).
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=300)
    python = venv / ("Scripts" if os.name == "nt" else "bin") / "python"
    subprocess.run(
        [sys.executable, "-m", "pip", "--python", str(python), "install", "-q", "--no-deps", "--no-index", str(wheel)],
        check=True, timeout=300, capture_output=True,
    )  # fmt: skip
    site_packages = subprocess.run(
        [str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        capture_output=True, text=True, check=True, timeout=60,
    ).stdout.strip()  # fmt: skip
    lent = {sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]}
    (Path(site_packages) / "lent_dependencies.pth").write_text("\n".join(sorted(lent)) + "\n")

    work = tmp_path / "work"  # outside the repository, as a user's own folder
    work.mkdir()
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MPLBACKEND": "Agg"}
    env.pop("PYTHONPATH", None)

    def run(*arguments: str) -> str:
        result = subprocess.run(
            [str(python), *arguments], cwd=work, env=env, capture_output=True, text=True, timeout=600, check=False
        )
        assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
        return result.stdout

    where = run("-c", "import sb3_maml, uav_aoi_env as u, point_nav_env as p\nfor m in (sb3_maml, u, p): print(m.__file__)")
    for path in where.split():
        assert Path(path).is_relative_to(site_packages), where
    # The two commands of a new user: no -conf, no --gym-packages.
    train = run(*TRAIN)
    assert f"Loading hyperparameters from: {Path(site_packages) / 'sb3_maml' / 'hyperparams' / 'metadqn.yml'}" in train
    assert (work / "logs" / "metadqn" / "PointNav-v0_1" / "PointNav-v0.zip").is_file()
    enjoy = run(*ENJOY)
    assert "Episode Length 100" in enjoy, enjoy[-2000:]
