"""Sphinx configuration of the sb3-maml documentation (``sphinx-build -W -n -b html docs <out>``)."""

from __future__ import annotations

import importlib.util
import inspect
import sys
import types
import typing
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
# The envs are packages under envs/ (setup.cfg's package_dir); put them on the path for a build
# from a clone that was not installed.
for path in (ROOT, ROOT / "envs"):
    if str(path) not in sys.path:
        sys.path.insert(0, str(path))

from sb3_maml.version import __version__  # noqa: E402

project = "sb3-maml"
author = "sb3-maml contributors"
copyright = "2026, sb3-maml contributors"
release = __version__
version = __version__

extensions = [
    "sphinx.ext.autodoc",
    "sphinx.ext.autosummary",
    "sphinx.ext.napoleon",
    "sphinx.ext.viewcode",
    "sphinx.ext.mathjax",
    "myst_parser",
    "sphinx_copybutton",
    "sphinx.ext.intersphinx",
]

source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
root_doc = "index"

# The data folders hold the study's outputs (CSVs, PNGs, generated tables.md): pages include or
# link them, but they are not pages of their own.
exclude_patterns = [
    "_build",
    "baselines/**",
    "benchmark/**",
    "budget/**",
    "figures/**",
    "payoff/**",
    "results/**",
    "results-*/**",
    "search/**",
]

myst_enable_extensions = ["colon_fence", "dollarmath"]
myst_heading_anchors = 3

# The site shows text as written: no "--" turned into a dash nor quotes into typographic ones, which
# would break the commands that a table cell shows (docs/timings.csv's) for whoever pastes them.
smartquotes = False

# The types of SB3, Gymnasium, PyTorch and NumPy link to their documentation. The build is offline, so
# the inventories are files of docs/_intersphinx/ (make_inventories.py there says what each holds).
intersphinx_mapping = {
    "sb3": ("https://stable-baselines3.readthedocs.io/en/master/", "_intersphinx/stable-baselines3.inv"),
    "gymnasium": ("https://gymnasium.farama.org/", "_intersphinx/gymnasium.inv"),
    "torch": ("https://docs.pytorch.org/docs/stable/", "_intersphinx/pytorch.inv"),
    "numpy": ("https://numpy.org/doc/stable/", "_intersphinx/numpy.inv"),
}
# Signatures name some classes by the module that defines them, their documentation by where it documents them.
INTERSPHINX_ALIASES = {
    "torch.nn.modules.module.Module": "torch.nn.Module",
    "numpy.random._generator.Generator": "numpy.random.Generator",
}

nitpicky = True
# What no inventory holds: the other libraries' types, and the SB3 classes that SB3's own pages do not document.
nitpick_ignore_regex = [
    (r"py:.*", r"(pandas|pd|matplotlib|seaborn|rliable|ray|optuna|rl_zoo3|argparse|tqdm)(\..*)?"),
    (
        r"py:.*",
        r"stable_baselines3\.(common\.buffers\.ReplayBuffer|dqn\.policies\.(QNetwork|DQNPolicy)|common\.type_aliases\..*"
        r"|common\.torch_layers\.BaseFeaturesExtractor)",
    ),
    (r"py:.*", r"numpy\.(int64|float32|float64|floating|integer)"),
    (
        r"py:.*",
        r"(DQN|DQNPolicy|QNetwork|BaseCallback|MaybeCallback|GymEnv|VecEnv|DummyVecEnv|ReplayBuffer|Schedule|TrainFreq|BasePolicy|Monitor|BaseAlgorithm)",
    ),
    (
        r"py:.*",
        r"(Tensor|ndarray|NDArray|DataFrame|Series|Axes|Figure|Env|Space|Discrete|Box|ArgumentParser|Namespace|Generator|RandomState)",
    ),
    (
        r"py:.*",
        r"(SelfMetaDQN|ObsType|ActType|RenderFrame|T|_T|Path|PathLike|IO|Hashable|Callable|Sequence|Mapping|Iterable|Iterator)",
    ),
    (r"py:.*", r"(th\.Tensor|gym\.Env|ReplayBufferSamples|DictReplayBufferSamples)"),
    (r"py:class", r"(float32|float64|int64|floating|integer)"),
    (r"py:.*", r"(collections\.abc|typing|pathlib|io|os|abc|concurrent\.futures|multiprocessing)\..*"),
    # Type variables, aliases and private helpers that signatures name but the reference does not document.
    (r"py:.*", r"(.*\.)?(_\w+|JobT|Spec|SelfMetaDQN|MetaLearner|WrapperObsType|WrapperActType)"),
]

autodoc_member_order = "bysource"
# Gymnasium's own docstrings of Env.step and Env.reset are not valid reStructuredText.
autodoc_inherit_docstrings = False
autodoc_typehints = "description"
# Types of the parameters a docstring describes (and the return type), as SB3's pages show them: not of
# ``self`` or of the class attributes that share a parameter's name.
autodoc_typehints_description_target = "documented_params"
autodoc_typehints_format = "short"
autodoc_default_options = {"members": True, "show-inheritance": False}
# Optional extras that a docs-only install lacks: ray and optuna are imported lazily, RL Zoo at
# import of sb3_maml.zoo, which adds MetaDQN to rl_zoo3.utils.ALGOS (a dict).
autodoc_mock_imports = [name for name in ("ray", "optuna") if importlib.util.find_spec(name) is None]
if importlib.util.find_spec("rl_zoo3") is None:
    _rl_zoo3, _rl_zoo3_utils = types.ModuleType("rl_zoo3"), types.ModuleType("rl_zoo3.utils")
    _rl_zoo3_utils.ALGOS = {}  # type: ignore[attr-defined]
    _rl_zoo3.utils = _rl_zoo3_utils  # type: ignore[attr-defined]
    sys.modules.update({"rl_zoo3": _rl_zoo3, "rl_zoo3.utils": _rl_zoo3_utils})
autosummary_generate = False
napoleon_google_docstring = False
napoleon_numpy_docstring = False

html_theme = "sphinx_rtd_theme"
html_title = f"sb3-maml {__version__}"
html_static_path = ["_static"]
html_css_files = ["tables.css"]
html_show_sourcelink = False

copybutton_prompt_text = r"\$ "
copybutton_prompt_is_regexp = True


def _gymnasium_docstring_to_rst(lines: list[str]) -> None:
    """Turn the Markdown of a Gymnasium-template env docstring (``## Heading``, pipe tables) into reST."""
    if not any(line.startswith("## ") for line in lines):
        return
    out: list[str] = []
    index = 0
    while index < len(lines):
        line = lines[index]
        if line.startswith("## "):
            out += [f".. rubric:: {line[3:].strip()}", ""]
            index += 1
        elif line.lstrip().startswith("|") and line.rstrip().endswith("|"):
            rows = []
            while index < len(lines) and lines[index].lstrip().startswith("|"):
                cells = [cell.strip() for cell in lines[index].strip().strip("|").split("|")]
                if not all(set(cell) <= set("-: ") for cell in cells):
                    rows.append(cells)
                index += 1
            out += [".. list-table::", "   :header-rows: 1", ""]
            for row in rows:
                out += [f"   * - {row[0]}"] + [f"     - {cell}" for cell in row[1:]]
            out.append("")
        else:
            out.append(line)
            index += 1
    lines[:] = out


def _process_docstring(app: Any, what: str, name: str, obj: Any, options: Any, lines: list[str]) -> None:
    _gymnasium_docstring_to_rst(lines)
    # Members that MetaDQN inherits from SB3 (predict, save, set_parameters, ...) keep SB3's own docstring,
    # as SB3's pages show it (docstrings are not inherited in general: Gymnasium's are not reST).
    owner = getattr(obj, "__module__", "") or ""
    if not lines and what in ("method", "function", "property") and owner.startswith("stable_baselines3"):
        doc = inspect.getdoc(obj)
        if doc:
            lines.extend(doc.splitlines())


def _constructor_typehints(app: Any, objtype: str, name: str, obj: Any, options: Any, args: Any, retann: Any) -> None:
    """
    A class's parameter types from its ``__init__`` signature: Sphinx would take the type of a class attribute
    of the same name (SB3's ``policy: DQNPolicy``) over the constructor's (``str | type[DQNPolicy]``).
    """
    if objtype != "class" or not isinstance(obj, type) or "__init__" not in vars(obj):
        return
    from sphinx.util.typing import stringify_annotation

    try:
        hints = typing.get_type_hints(obj.__init__)
    except Exception:  # unresolvable annotations: keep Sphinx's own
        return
    document = getattr(app.env, "current_document", None)
    store = document.autodoc_annotations if document is not None else app.env.temp_data.setdefault("annotations", {})
    annotations = store.setdefault(name, {})
    for parameter, hint in hints.items():
        if parameter in annotations and parameter != "return":
            annotations[parameter] = stringify_annotation(hint, "smart")


def _link_figures(app: Any, doctree: Any) -> None:
    """
    Every figure of a page links to its full-size PNG: Sphinx links the images it scales
    (html_scaled_image_link), so an image without a size of its own is marked as scaled to 100%.
    """
    from docutils import nodes

    for image in doctree.findall(nodes.image):
        if not isinstance(image.parent, nodes.reference) and not any(key in image for key in ("scale", "width", "height")):
            image["scale"] = 100


def _alias_reference(app: Any, env: Any, node: Any, contnode: Any) -> None:
    """Before intersphinx resolves a reference, rename a class named by its defining module (INTERSPHINX_ALIASES)."""
    target = node.get("reftarget")
    if target in INTERSPHINX_ALIASES:
        node["reftarget"] = INTERSPHINX_ALIASES[target]


def setup(app: Any) -> None:
    # Before sphinx.ext.intersphinx's own missing-reference handler (priority 500).
    app.connect("missing-reference", _alias_reference, priority=400)
    app.connect("autodoc-process-docstring", _process_docstring)
    app.connect("doctree-read", _link_figures)
    # After sphinx.ext.autodoc.typehints' own recording (priority 500).
    app.connect("autodoc-process-signature", _constructor_typehints, priority=600)
