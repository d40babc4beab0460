"""The docs' tables stay in step with the code, checked without building the site."""

import importlib.util
import re
from pathlib import Path

import wasserstein_est as we

ROOT = Path(__file__).parent.parent
DOCS = ROOT / "docs"


def _api_themes():
    spec = importlib.util.spec_from_file_location("api_themes", DOCS / "api_themes.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_every_public_name_has_one_api_theme():
    assert _api_themes().check(we.__all__) == []


def test_a_missing_name_is_reported_with_the_line_to_add():
    themes = _api_themes()
    problems = themes.check([*we.__all__, "a_future_name"])
    assert len(problems) == 1
    assert re.search(r"'a_future_name' is in no API theme: add the line +'a_future_name': \"<theme>\", +to API_THEMES",
                     problems[0])


def test_a_stale_or_misspelt_entry_is_reported():
    themes = _api_themes()
    assert any("'w2_gaussian', which is not in wasserstein_est.__all__" in p
               for p in themes.check([n for n in we.__all__ if n != "w2_gaussian"]))
    themes.API_THEMES["w2_gaussian"] = "distances"
    assert any("'distances' is not a theme" in p for p in themes.check(we.__all__))


def _cited_labels() -> set[str]:
    """Paper labels cited in the package as eq. (X) or eqs. (X), (Y) and (Z)."""
    labels = set()
    for path in (ROOT / "wasserstein_est").rglob("*.py"):
        for m in re.finditer(r"eqs?\. (\([^()\s]+\)(?:(?:,| and) \([^()\s]+\))*)", path.read_text()):
            labels |= set(re.findall(r"\(([^()\s]+)\)", m.group(1)))
    return labels


def test_every_equation_label_the_code_cites_has_an_anchor_on_the_theory_page():
    theory = (DOCS / "theory.rst").read_text()
    cited = _cited_labels()
    assert {"costmod", "ubound", "update", "sigmae+", "lamu"} <= cited
    missing = sorted(label for label in cited if f"\\tag{{{label}}}" not in theory
                     or f".. _eq-{label.replace('+', '-plus')}:" not in theory)
    assert not missing, f"docs/theory.rst lacks \\tag{{...}} and an .. _eq-...: anchor for {missing}"


def test_the_front_page_snippet_runs(capsys):
    text = (DOCS / "index.rst").read_text()
    block = re.search(r"\.\. code-block:: python\n\n((?:   .*\n|\n)+)", text).group(1)
    namespace: dict = {}
    exec(compile("\n".join(line[3:] for line in block.splitlines()), "index.rst", "exec"), namespace)  # noqa: S102
    w2 = float(capsys.readouterr().out)
    assert abs(w2 - namespace["we"].w2_to_dirac(namespace["gpost"])) < 1e-12
    assert abs(w2**2 - sum(namespace["gpost"].weights * namespace["np"].trace(namespace["gpost"].covs, axis1=1, axis2=2))
               - namespace["np"].sum(namespace["gpost"].weights[:, None] * namespace["gpost"].means ** 2)) < 1e-9


# ---------------------------------------------------------------- the nitpicky build's rules, without building

_ROLE = re.compile(r":(func|data|class|meth|attr|obj|exc|mod):`~?([A-Za-z_][\w.]*)`")


def _doc_sources() -> list[Path]:
    return [*(ROOT / "wasserstein_est").rglob("*.py"), *(ROOT / "examples").glob("*.py"), *DOCS.glob("*.rst")]


def test_public_names_are_referenced_by_their_public_path():
    """`wasserstein_est.updates.gsf.gsf_update` does not resolve (the API documents wasserstein_est.gsf_update)."""
    public = set(we.__all__)
    wrong = [f"{path.relative_to(ROOT)}: {target}" for path in _doc_sources()
             for _, target in _ROLE.findall(path.read_text())
             if target.startswith("wasserstein_est.") and target.rsplit(".", 1)[-1] in public
             and target != "wasserstein_est." + target.rsplit(".", 1)[-1]]
    assert not wrong, "write these as :func:`~wasserstein_est.NAME`:\n" + "\n".join(wrong)


def test_every_module_path_reference_names_an_existing_object():
    """What the generated 'Modules and internals' page documents exists (a renamed constant fails here)."""
    import importlib

    missing = []
    for path in _doc_sources():
        for role, target in _ROLE.findall(path.read_text()):
            if not target.startswith("wasserstein_est."):
                continue
            try:
                importlib.import_module(target)
                continue
            except ImportError:
                pass
            module, name = target.rsplit(".", 1)
            try:
                if not hasattr(importlib.import_module(module), name):
                    missing.append(f"{path.relative_to(ROOT)}: {target}")
            except ImportError:
                missing.append(f"{path.relative_to(ROOT)}: {target} (no module {module})")
    assert not missing, "\n".join(missing)


def test_the_docs_conf_is_nitpicky_and_ignores_none_of_the_package_names():
    conf = (DOCS / "conf.py").read_text()
    assert re.search(r"^nitpicky = True$", conf, flags=re.M)
    ignored = re.search(r"^nitpick_ignore[^=]*= (\[.*?\])", conf, flags=re.M | re.S).group(1)
    assert "wasserstein_est" not in ignored
    assert re.search(r"python -m sphinx -n -W -b html docs docs/_build/html", (ROOT / ".ci" / "run").read_text())


def test_the_cli_page_keeps_double_hyphens_and_states_defaults_once():
    """Docutils' smart quotes turn ``--out`` into an en dash unless dashes are left alone;
    sphinx-argparse appends "Default: ..." to helps that already state their default."""
    import argparse

    from wasserstein_est.cli import build_parser

    conf = (DOCS / "conf.py").read_text()
    assert re.search(r'^smartquotes_action = "q?e?"$', conf, flags=re.M), "smartquotes must not convert dashes"
    assert "\u2013" not in (DOCS / "cli.rst").read_text()
    assert re.search(r"\.\. argparse::\n(   :.*\n)*   :nodefault:", (DOCS / "cli.rst").read_text())

    def actions(parser):
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                for sub in action.choices.values():
                    yield from actions(sub)
            else:
                yield action

    unstated = [a.option_strings or a.dest for a in actions(build_parser())
                if a.default not in (None, False, argparse.SUPPRESS) and a.help != argparse.SUPPRESS
                and "default" not in (a.help or "")]
    assert not unstated, f"with :nodefault: these options' helps must state their default: {unstated}"


def test_the_gallery_writes_no_cdn_execution_times_pages():
    conf = (DOCS / "conf.py").read_text()
    assert re.search(r'"write_computation_times": False', conf)
    assert "sg_execution_times.rst" in conf  # a stale copy is excluded


def test_install_page_lists_the_extras_as_pyproject_does():
    import tomllib

    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    install = (DOCS / "install.rst").read_text()
    runtime = install.split("Extras:")[0]
    extras = {m.group(1): m.group(2) for m in re.finditer(r"``\.\[(\w+)\]``\n((?:    .*\n)+)", install)}
    assert "POT" in runtime and "POT" not in extras["test"]
    assert any(d.startswith("POT") for d in project["dependencies"])
    assert "Stone Soup" in extras["test"] and any(d.startswith("stonesoup") for d in project["optional-dependencies"]["test"])
    assert "DAPPER" in extras["bench"] and any(d.startswith("dapper") for d in project["optional-dependencies"]["bench"])


def test_public_docstrings_link_the_public_names_they_mention():
    """``predict`` in a docstring is a dead word; :func:`~wasserstein_est.predict` is a link."""
    import inspect

    literal = re.compile(r"(?<!scikit-learn's )``(?:we\.|wasserstein_est\.)?([A-Za-z_]\w*)(?:\(\))?``")
    public = set(we.__all__)
    unlinked = [f"{name}: {m.group(0)}" for name in sorted(public)
                for m in literal.finditer(inspect.getdoc(getattr(we, name)) or "")
                if m.group(1) in public and m.group(1) != name]
    for path in [*DOCS.glob("*.rst"), *(ROOT / "examples").glob("*.py")]:
        unlinked += [f"{path.name}: {m.group(0)}" for m in literal.finditer(path.read_text()) if m.group(1) in public]
    assert not unlinked, "write these as :func:`~wasserstein_est.NAME` (or :class:):\n" + "\n".join(unlinked)
