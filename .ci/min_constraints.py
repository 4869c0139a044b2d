"""
Print pip constraints that pin every requirement of setup.cfg (install_requires and every extra) at
its declared lower bound, for CI's minimum-versions step::

    python .ci/min_constraints.py > min.txt && pip install -c min.txt -e ".[tests,zoo,plots]"

Fails if a requirement has no ``>=`` lower bound, or if two entries of one package disagree on it,
so that every declared minimum is one that CI installs and tests.
"""

from __future__ import annotations

import configparser
import re
import sys
from pathlib import Path

SETUP_CFG = Path(__file__).resolve().parents[1] / "setup.cfg"
REQUIREMENT = re.compile(r"^(?P<name>[A-Za-z0-9][A-Za-z0-9._-]*)\s*(?:\[[^\]]*\])?\s*(?P<spec>[^;]*)")
LOWER_BOUND = re.compile(r">=\s*(?P<version>[0-9][^,\s]*)")


def requirements(setup_cfg: Path = SETUP_CFG) -> list[str]:
    """Every requirement line of ``install_requires`` and ``extras_require``."""
    config = configparser.ConfigParser()
    config.read(setup_cfg)
    values = [config["options"]["install_requires"], *config["options.extras_require"].values()]
    return [line.strip() for value in values for line in value.splitlines() if line.strip()]


def min_constraints(lines: list[str]) -> dict[str, str]:
    """Package name (normalized) -> its declared lower bound."""
    pins: dict[str, str] = {}
    for line in lines:
        match = REQUIREMENT.match(line)
        if match is None:
            raise SystemExit(f"setup.cfg: cannot parse requirement {line!r}")
        name = re.sub(r"[-_.]+", "-", match["name"]).lower()
        bound = LOWER_BOUND.search(match["spec"])
        if bound is None:
            raise SystemExit(f"setup.cfg: {line!r} declares no lower bound (>=)")
        if pins.setdefault(name, bound["version"]) != bound["version"]:
            raise SystemExit(f"setup.cfg: {name} has two lower bounds, {pins[name]} and {bound['version']}")
    return pins


def main() -> None:
    for name, version in sorted(min_constraints(requirements()).items()):
        sys.stdout.write(f"{name}=={version}\n")


if __name__ == "__main__":
    main()
