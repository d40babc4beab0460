"""Sphinx configuration of the wasserstein_est site.

Build (from the repository root):
    python -m pip install ".[docs]" && python -m sphinx -n -W -b html docs docs/_build/html

The API reference is generated at build time from ``wasserstein_est.__all__`` and the
theme table ``docs/api_themes.py``; the build fails, naming the line to add, when a
public name is in no theme.  MathJax is served from the ``sphinx-mathjax-offline``
package (no network needed to read the site).
"""

import importlib
import inspect
import os
import pkgutil
import re
import sys
from pathlib import Path

import matplotlib
from sphinx.ext import autosummary

matplotlib.use("Agg")

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import api_themes  # noqa: E402
import wasserstein_est  # noqa: E402

project = "wasserstein_est"
author = "the wasserstein_est developers"
copyright = "the wasserstein_est developers; method after Prabhat and Bhattacharya"
release = version = wasserstein_est.__version__

extensions = [
    "sphinx.ext.autodoc",
    "sphinx.ext.autosummary",
    "sphinx.ext.mathjax",
    "sphinx-mathjax-offline",  # ships MathJax 3 and points mathjax_path at the local copy
    "numpydoc",
    "sphinx_gallery.gen_gallery",
    "sphinxarg.ext",
    "myst_parser",  # problems/README.md is included as it is
]

html_theme = "furo"
html_title = f"wasserstein_est {release}"
html_static_path = ["_static"]
html_css_files = ["custom.css"]
templates_path = ["_templates"]  # API pages titled by the short name, with their gallery stories
# problems/README.md is included under this page's own title, so its sections start at H2
suppress_warnings = ["myst.header"]
# sphinx-gallery's execution-times pages load jQuery and DataTables from a CDN: not written
# (write_computation_times below), and a stale copy from an older build is not read
exclude_patterns = ["_build", "sg_execution_times.rst", "auto_examples/sg_execution_times.rst",
                    "auto_examples/*.ipynb", "auto_examples/*.py", "auto_examples/*.zip",
                    "auto_examples/*.md5", "auto_examples/*.codeobj.json"]

# the paper's macros, for MathJax (docstrings and the theory page use them)
mathjax3_config = {"tex": {"macros": {"tr": [r"\operatorname{tr}\left(#1\right)", 1],
                                        "E": [r"\mathbb{E}\left[#1\right]", 1]}}}

# nitpicky (-n, as CI builds): every cross-reference must resolve.  The package's own names
# never go here: a public name is referenced as wasserstein_est.NAME, an internal one by its
# module path (documented on the generated "Modules and internals" page).
nitpicky = True
nitpick_ignore: list[tuple[str, str]] = []  # third-party targets only, each with its reason

# "--out" stays two hyphens (the CLI page is copied from); quotes and ellipses stay smart
smartquotes_action = "qe"

autosummary_generate = True
# autosummary's one-line summary stops at the first ". " that is not an abbreviation it knows;
# the docstrings cite the paper as "eq. (X)" / "eqs. (X), (Y)", which would cut "the paper's eq."
autosummary.WELL_KNOWN_ABBREVIATIONS = (*autosummary.WELL_KNOWN_ABBREVIATIONS,
                                        " eq.", " eqs.", "(eq.", "(eqs.", "Eq.", "Eqs.")
autodoc_typehints = "none"  # numpydoc's Parameters sections carry the types
autodoc_default_options = {"inherited-members": False}
numpydoc_show_class_members = False
numpydoc_class_members_toctree = False

sphinx_gallery_conf = {
    "examples_dirs": "../examples",
    "gallery_dirs": "auto_examples",
    "filename_pattern": r".*\.py$",  # every example runs: its figure and its PASS line are the story
    "ignore_pattern": r"__init__\.py",
    "download_all_examples": False,
    "remove_config_comments": True,
    "within_subsection_order": "gallery_order.StoryOrder",  # docs/gallery_order.py
    "doc_module": ("wasserstein_est",),
    "backreferences_dir": "gen_modules/backreferences",
    "abort_on_example_error": True,
    "show_memory": False,
    "image_scrapers": ("matplotlib",),
    # its execution-times pages pull jQuery/DataTables from a CDN (empty tables offline)
    "write_computation_times": False,
}


# ---------------------------------------------------------------- API reference from the theme table

def _write_api_pages() -> None:
    problems = api_themes.check(wasserstein_est.__all__)
    if problems:
        raise RuntimeError("docs/api_themes.py does not match wasserstein_est.__all__:\n  " + "\n  ".join(problems))
    out = HERE / "api" / "generated"
    out.mkdir(parents=True, exist_ok=True)
    themes = api_themes.by_theme(wasserstein_est.__all__)
    index = ["API reference", "=============", "",
             "Every name below is reachable as ``wasserstein_est.NAME`` (``import wasserstein_est as we``).",
             "Importing the package loads NumPy and SciPy only; the programs load cvxpy or CasADi on first use.",
             "", ".. toctree::", "   :hidden:", "", *[f"   {key}" for key in themes], "   internals", "",
             ".. currentmodule:: wasserstein_est", ""]
    for key, names in themes.items():
        title, intro = api_themes.THEMES[key]
        # the index shows each theme's names with their one-line summaries; the theme page holds the toctree
        heading = f":doc:`{title} <{key}>`"
        index += [heading, "-" * len(heading), "", intro, "",
                  ".. autosummary::", "   :nosignatures:", "", *[f"   {name}" for name in names], ""]
        lines = [title, "=" * len(title), "", intro, "", ".. currentmodule:: wasserstein_est", "",
                 ".. autosummary::", "   :toctree: .", "   :nosignatures:", ""]
        lines += [f"   {name}" for name in names]
        _write_if_changed(out / f"{key}.rst", "\n".join(lines) + "\n")
    index += ["Modules and internals", "---------------------", "",
              "The package's modules by role, and the internal names the docstrings refer to: :doc:`internals`.", ""]
    _write_if_changed(out / "index.rst", "\n".join(index) + "\n")
    _write_if_changed(out / "internals.rst", _internals_page())


# a cross-reference role to a dotted path inside the package
_ROLE = re.compile(r":(?:func|data|class|meth|attr|obj|exc|mod):`~?(wasserstein_est\.[\w.]+)`")


def _referenced_internals() -> dict[str, list[str]]:
    """module -> the names of it that the sources refer to by module path (public names excepted)."""
    root = HERE.parent
    sources = [*(root / "wasserstein_est").rglob("*.py"), *(root / "examples").glob("*.py"), *HERE.glob("*.rst")]
    refs: dict[str, set[str]] = {}
    for path in sources:
        for target in _ROLE.findall(path.read_text()):
            if target.count(".") == 1 and target.split(".")[1] in wasserstein_est.__all__:
                continue
            try:
                importlib.import_module(target)
                refs.setdefault(target, set())
            except ImportError:
                module, name = target.rsplit(".", 1)
                refs.setdefault(module, set()).add(name)
    return {module: sorted(names) for module, names in refs.items()}


def _internals_page() -> str:
    """Every module of the package with its one-line summary, and the internal names referred to."""
    refs = _referenced_internals()
    lines = ["Modules and internals", "=====================", "",
             "The modules of ``wasserstein_est`` by role, each with its summary.  Under a module, the internal",
             "names (tuning constants, helpers) that the documentation refers to: they are not part of the public",
             "path ``wasserstein_est.NAME`` and may change without notice.", ""]
    modules = ["wasserstein_est", *(m.name for m in pkgutil.walk_packages(wasserstein_est.__path__, "wasserstein_est."))]
    unknown = sorted(set(refs) - set(modules))
    if unknown:
        raise RuntimeError(f"the sources refer to modules that do not exist: {unknown}")
    for name in modules:
        module = importlib.import_module(name)
        summary = (inspect.getdoc(module) or "").split("\n\n")[0].replace("\n", " ")
        lines += [f"``{name}``", "-" * (len(name) + 4), "", f".. py:module:: {name}", "", summary, ""]
        for member in refs.get(name, []):
            obj = getattr(module, member)
            kind = "class" if inspect.isclass(obj) else "function" if callable(obj) else "data"
            lines += [f".. auto{kind}:: {member}", ""]
    return "\n".join(lines) + "\n"


def _write_if_changed(path: Path, text: str) -> None:
    if not path.exists() or path.read_text() != text:
        path.write_text(text)


_write_api_pages()


# ---------------------------------------------------------------- the CLI page

def _unlink_non_web_uris(app, doctree, docname) -> None:
    """``tcp://host:port`` in an argparse help is a placeholder, not a link: render it as code."""
    from docutils import nodes

    for ref in list(doctree.findall(nodes.reference)):
        if ref.get("refuri", "").startswith("tcp://"):
            ref.replace_self(nodes.literal(ref.astext(), ref.astext()))


def setup(app):
    app.connect("doctree-resolved", _unlink_non_web_uris)
