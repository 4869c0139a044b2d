#!/usr/bin/env bash
# CI: the package as a user installs it. Build the sdist and the wheel (python -m build builds the wheel from
# the sdist), check their metadata (twine check --strict), install the wheel with the zoo extra in a fresh venv
# outside the source tree, and from a temporary folder run: the packages' import, gym.make of each env id in a
# fresh interpreter, python -m sb3_maml.zoo train and enjoy of metadqn on PointNav-v0 (no -conf, no
# --gym-packages), and the README's example at a tiny budget. A file the wheel misses fails one of them.
# Runs in the venv of .ci/run's latest-versions step, which it leaves as it found it but for build and twine.
set -euo pipefail
cd "$(dirname "$0")/.."
root="$PWD"
work="$(mktemp -d)"
start=$SECONDS
step() { echo "== wheel: $* ($((SECONDS - start)) s in)"; }

step "build the sdist and the wheel"
python -m pip install -q build twine
python -m build --outdir "$work/dist" . >"$work/build.log" 2>&1 || { cat "$work/build.log"; exit 1; }
ls "$work/dist"
step "twine check"
twine check --strict "$work"/dist/*

step "install the wheel in a fresh venv"
python3 -m venv "$work/venv"
# shellcheck disable=SC1091
. "$work/venv/bin/activate"
python -m pip install -q --upgrade pip
# --no-compile: no bytecode for the hundred-odd dependencies up front (the half of the install's time).
python -m pip install -q --no-compile torch==2.13.0
wheels=("$work"/dist/*.whl)
python -m pip install -q --no-compile "${wheels[0]}[zoo]"

mkdir "$work/run"
cd "$work/run"
export OMP_NUM_THREADS=1 MPLBACKEND=Agg
unset PYTHONPATH

step "import, from outside the source tree"
python - "$root" <<'EOF'
import sys
from pathlib import Path

root = Path(sys.argv[1]).resolve()
import point_nav_env
import sb3_maml
import sb3_maml.zoo
import uav_aoi_env

for module in (sb3_maml, uav_aoi_env, point_nav_env):
    path = Path(module.__file__).resolve()
    assert not path.is_relative_to(root), f"{module.__name__} comes from the source tree: {path}"
    print(module.__name__, sb3_maml.__version__ if module is sb3_maml else "", path.parent)
for path in (sb3_maml.zoo.METADQN_HYPERPARAMS, sb3_maml.zoo.MULTITASK_DQN_HYPERPARAMS):
    assert path.is_file(), f"the wheel misses {path}"
EOF

step "gym.make of each env id, in a fresh interpreter"
python - <<'EOF'
import gymnasium as gym

for env_id in ("point_nav_env:PointNav-v0", "uav_aoi_env:UavAoI-v0", "uav_aoi_env:UavAoI10-v0"):
    env = gym.make(env_id)
    env.reset(seed=0)
    print(env_id, type(env.unwrapped).__name__)
EOF

step "python -m sb3_maml.zoo train and enjoy of metadqn on PointNav-v0"
python -m sb3_maml.zoo train --algo metadqn --env PointNav-v0 -n 2000 | tail -n 3
test -f logs/metadqn/PointNav-v0_1/PointNav-v0.zip
python -m sb3_maml.zoo enjoy --algo metadqn --env PointNav-v0 -f logs -n 150 --no-render | tail -n 4

step "the README's example at a tiny budget"
python - "$root/README.md" <<'EOF'
import re
import sys
from pathlib import Path

code = re.search(r"```python\n(.*?)```", Path(sys.argv[1]).read_text(), re.DOTALL).group(1)
# The budgets of tests/test_docs.py's run of the same example.
small = code.replace("72_000", "1_200").replace("36_000", "600").replace("n_episodes=30", "n_episodes=1")
assert small != code, "the README's example no longer has the budgets this check cuts down"
exec(compile(small, "README.md's example", "exec"), {"__name__": "__main__"})
EOF
deactivate
step "done"
