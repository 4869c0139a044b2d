"""
Writes the intersphinx inventories of ``docs/conf.py``, so that the site links the types of SB3,
Gymnasium, PyTorch and NumPy to their documentation without fetching anything at build time.

    python docs/_intersphinx/make_inventories.py          # pytorch.inv and numpy.inv, from TABLE below
    python docs/_intersphinx/make_inventories.py --from BUILT/objects.inv --project "Stable Baselines3" \
        --version "master (2.9.0a4 )" --out docs/_intersphinx/stable-baselines3.inv

``stable-baselines3.inv`` and ``gymnasium.inv`` are the Python objects of the inventories that those
projects' own documentation sources produce (SB3's ``docs/`` built with its ``conf.py``; Gymnasium's
``docs/api`` pages built with the ``dirhtml`` builder, as its site is), written by the second form. The
inventories of PyTorch and NumPy are far larger than what these pages name, so ``TABLE`` lists the
objects the pages name, at the addresses where the two projects' documentation documents them.
"""

from __future__ import annotations

import argparse
import posixpath
import zlib
from pathlib import Path

HERE = Path(__file__).resolve().parent

# inventory file: (project, version, [(name, domain:role, address relative to the base URL)])
TABLE = {
    "pytorch.inv": (
        "PyTorch",
        "2.13",
        [
            ("torch.Tensor", "py:class", "tensors.html#$"),
            ("torch.device", "py:class", "tensor_attributes.html#$"),
            ("torch.dtype", "py:class", "tensor_attributes.html#$"),
            ("torch.nn.Module", "py:class", "generated/torch.nn.Module.html#$"),
            ("torch.optim.Optimizer", "py:class", "optim.html#$"),
            ("torch.optim.Adam", "py:class", "generated/torch.optim.Adam.html#$"),
            ("torch.optim.SGD", "py:class", "generated/torch.optim.SGD.html#$"),
        ],
    ),
    "numpy.inv": (
        "NumPy",
        "2.4",
        [
            ("numpy.ndarray", "py:class", "reference/generated/numpy.ndarray.html#$"),
            ("numpy.random.Generator", "py:class", "reference/random/generator.html#$"),
            ("numpy.random.RandomState", "py:class", "reference/random/legacy.html#$"),
        ],
    ),
}


def write(path: Path, project: str, version: str, rows: list[tuple[str, str, str, str]]) -> None:
    """An inventory in Sphinx's format 2: a plain header, then one zlib-compressed line per object."""
    header = (
        "# Sphinx inventory version 2\n"
        f"# Project: {project}\n"
        f"# Version: {version}\n"
        "# The remainder of this file is compressed using zlib.\n"
    )
    body = "".join(f"{name} {role} 1 {uri} {shown}\n" for name, role, uri, shown in sorted(rows))
    path.write_bytes(header.encode() + zlib.compress(body.encode(), 9))


def python_objects(built: Path) -> list[tuple[str, str, str, str]]:
    """The Python objects of a built inventory, with addresses relative to its site."""
    from sphinx.util.inventory import InventoryFile

    with built.open("rb") as stream:
        inventory = InventoryFile.load(stream, "", posixpath.join)
    rows = []
    for role, items in inventory.items():
        if role.startswith("py:"):
            for name, item in items.items():
                uri = item.uri[: -len(name)] + "$" if item.uri.endswith("#" + name) else item.uri
                rows.append((name, role, uri, item.display_name))
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--from", dest="built", type=Path, help="a built objects.inv to keep the Python objects of")
    parser.add_argument("--project")
    parser.add_argument("--version")
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    if args.built is not None:
        write(args.out, args.project, args.version, python_objects(args.built))
        return
    for name, (project, version, entries) in TABLE.items():
        write(HERE / name, project, version, [(obj, role, uri, "-") for obj, role, uri in entries])


if __name__ == "__main__":
    main()
