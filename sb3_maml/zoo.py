"""
RL Baselines3 Zoo integration.

Importing this module adds ``MetaDQN`` to ``rl_zoo3.ALGOS`` under ``"metadqn"``; running it hands
the command line to RL Zoo's own entry points::

    python -m sb3_maml.zoo train --algo metadqn --env UavAoI-v0 --gym-packages uav_aoi_env \\
        -conf examples/hyperparams/metadqn.yml
    python -m sb3_maml.zoo enjoy --algo metadqn --env UavAoI-v0 --gym-packages uav_aoi_env -f logs/

RL Zoo's plots need no registration: ``python -m rl_zoo3.plots.plot_train -a metadqn -e UavAoI-v0 -f logs/``
(the Monitor files' training returns) and ``python -m rl_zoo3.plots.all_plots -a metadqn -e UavAoI-v0 -f logs/``
(the evaluations of ``--eval-freq``).

Needs the ``zoo`` extra (``pip install -e ".[zoo]"`` in a clone): rl_zoo3, and what its ``enjoy`` and plots
import beyond rl_zoo3's own requirements.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

from rl_zoo3.utils import ALGOS

from sb3_maml.metadqn import MetaDQN

ALGO_NAME = "metadqn"
ALGOS[ALGO_NAME] = MetaDQN

_COMMANDS = ("train", "enjoy")


def main(argv: Sequence[str] | None = None) -> None:
    """Run RL Zoo's ``train`` or ``enjoy`` with ``metadqn`` registered."""
    args = list(sys.argv[1:] if argv is None else argv)
    usage = f"usage: python -m sb3_maml.zoo {{{','.join(_COMMANDS)}}} [RL Zoo arguments]  (COMMAND --help: RL Zoo's help)"
    if args[:1] in (["-h"], ["--help"]):
        print(usage)
        return
    if not args or args[0] not in _COMMANDS:
        raise SystemExit(usage)
    command, rest = args[0], args[1:]
    # RL Zoo's entry points parse sys.argv themselves.
    sys.argv = [f"sb3_maml.zoo {command}", *rest]
    if command == "train":
        from rl_zoo3.train import train

        train()
    else:
        from rl_zoo3.enjoy import enjoy

        enjoy()


if __name__ == "__main__":
    main()
