"""Every command the README, the docs pages (.rst and .md) and the gallery's docstrings show, run as a user would copy it.

The commands are extracted from the files at test time (code blocks, ``inline`` and `inline` spans, lines
after ``&&``), so a command added to the docs is tested without touching this file.  Each is run in
process with its own options plus a tiny size appended (argparse keeps the last value: ``--trials 1``,
``--steps 2``, ``--T 10``, a results folder under tmp_path, a two-problem suite), so what is tested is that
the command as written parses and runs to exit 0.  Templates with placeholders (``[--noise mixture]``,
``--measure M``) and Dask addresses (``tcp://host:port``) cannot be run as written; they are listed by
:func:`unrunnable` and still parsed where they can be.
"""

from __future__ import annotations

import ast
import json
import re
import runpy
import shlex
import shutil
import sys
from importlib.metadata import entry_points
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PREFIXES = ("wasserstein-est", "python -m wasserstein_est")
SPAN = re.compile(r"``([^`]+)``|`([^`]+)`")


def doc_sources() -> dict[str, str]:
    """File (relative to the repository) -> the text its commands are taken from."""
    texts = {}
    for path in [REPO / "README.md", *sorted((REPO / "docs").glob("*.rst")), *sorted((REPO / "docs").glob("*.md"))]:
        if path.is_file():
            texts[str(path.relative_to(REPO))] = path.read_text()
    for path in sorted((REPO / "examples").glob("*.py")):
        doc = ast.get_docstring(ast.parse(path.read_text()))
        if doc:
            texts[str(path.relative_to(REPO))] = doc
    return texts


def _candidates(line: str):
    for m in SPAN.finditer(line):
        yield (m.group(1) or m.group(2)).strip()
    stripped = line.strip().lstrip("$ ").strip()
    for part in re.split(r"&&|;", stripped):
        part = part.strip()
        if part.startswith(PREFIXES):
            yield part.split("`")[0].strip()  # a code line, or prose up to a closing backtick


def extract_commands(text: str) -> list[str]:
    """The distinct commands of ``text`` that start with a :data:`PREFIXES` entry, in order of appearance."""
    text = re.sub(r"\\\n\s*", " ", text)  # shell line continuations
    found = []
    for line in text.splitlines():
        for cand in _candidates(line):
            if not cand.startswith(PREFIXES):
                continue
            try:
                argv = shlex.split(cand, comments=True)
            except ValueError:  # an unbalanced quote: prose, not a command
                continue
            if argv == ["wasserstein-est"]:  # the program's name in prose, not a command
                continue
            cmd = shlex.join(argv)
            if cmd not in found:
                found.append(cmd)
    return found


def all_commands() -> list[tuple[str, str]]:
    """(file, command) for every command in the docs, the first file that shows it."""
    seen, out = set(), []
    for name, text in doc_sources().items():
        for cmd in extract_commands(text):
            if cmd not in seen:
                seen.add(cmd)
                out.append((name, cmd))
    return out


def unrunnable(cmd: str) -> str | None:
    """Why a command cannot be run as written (a template or an external service), or None."""
    if re.search(r"\[[^\]]*\]|(?<=\s)[A-Z](?=\s|$)|\.\.\.", cmd):
        return "a template with placeholders"
    if "host:" in cmd or "tcp://" in cmd:
        return "needs a running Dask scheduler"
    return None


COMMANDS = all_commands()


def test_the_extraction_finds_the_commands_the_docs_are_known_to_show():
    """Hand-checked against the files (a broken extractor must not silently test nothing)."""
    cmds = [c for _, c in COMMANDS]
    assert "wasserstein-est duffing" in cmds  # the README's main job
    assert any(c.startswith("wasserstein-est robust") for c in cmds)
    assert any(c.startswith("wasserstein-est compare") for c in cmds)
    assert any(c.startswith("python -m wasserstein_est.experiments.robust") and "--rhos 0.1 0.15 0.2" in c
               for c in cmds)  # the gallery story's and the findings page's space-separated grid
    text = 'x ``wasserstein-est robust --rhos 0.1 0.2`` y\n   wasserstein-est duffing --trials 100 \\\n  --seed 0  # c\n' \
           "python -m pip install . && wasserstein-est duffing\n"
    assert extract_commands(text) == ["wasserstein-est robust --rhos 0.1 0.2",
                                      "wasserstein-est duffing --trials 100 --seed 0", "wasserstein-est duffing"]


def _argv(cmd: str) -> tuple[str, list[str]]:
    """The module or entry point a command runs and its arguments."""
    words = shlex.split(cmd)
    if words[0] == "wasserstein-est":
        return "wasserstein-est", words[1:]
    assert words[:2] == ["python", "-m"], cmd
    return words[2], words[3:]


def _tiny(sub: str, args: list[str], out: Path, suite: Path, robust_suite: Path) -> list[str]:
    """Options appended to a command so that it runs in seconds (argparse keeps the last value)."""
    if "--help" in args or "-h" in args or "--version" in args:
        return []
    if sub == "duffing":
        extra = ["--trials", "1", "--steps", "2", "--particles", "200", "--components", "2",
                 "--pf-particles", "200", "--workers", "1", "--quiet", "--out", str(out)]
        if "--reference-particles" in args:
            extra += ["--reference-particles", "300"]
        return extra
    if sub == "robust":
        return ["--trials", "1", "--T", "10", "--workers", "1", "--quiet", "--out", str(out)]
    if sub == "lorenz":
        return ["--trials", "1", "--ko", "10", "--burn-in", "0", "--ensemble-size", "10", "--workers", "1",
                "--quiet", "--out", str(out)]
    if sub == "compare":
        extra = ["--quiet"]
        if "--problems" not in args:
            extra += ["--problems", str(suite)]
        if "--robust-problems" not in args:
            extra += ["--robust-problems", str(robust_suite)]
        return extra
    return []


def _subcommand(module: str, args: list[str]) -> str:
    if module == "wasserstein_est.experiments.robust":
        return "robust"
    return next((a for a in args if not a.startswith("-")), "")


def _tiny_suites(tmp: Path, names: list[str]) -> tuple[Path, Path]:
    """Folders with the problems a command names (or two cheap ones), and a problems folder it may name."""
    suite, robust = tmp / "suite", tmp / "robust_suite"
    suite.mkdir()
    robust.mkdir()
    main_names = {p.stem for p in (REPO / "problems").glob("*.json")}
    robust_names = {p.stem for p in (REPO / "problems" / "robust").glob("*.json")}
    wanted = [n for n in names if n in main_names] or ["kalman_2d_full", "mixture_single_component"]
    for n in wanted:
        shutil.copy(REPO / "problems" / f"{n}.json", suite)
    for n in [n for n in names if n in robust_names] or ["filter_d3_rho0.1"]:
        shutil.copy(REPO / "problems" / "robust" / f"{n}.json", robust)
    mine = tmp / "my_problems"  # the README's "--problems my_problems/"
    mine.mkdir()
    shutil.copy(REPO / "problems" / "kalman_2d_full.json", mine)
    return suite, robust


def run_command(cmd: str, tmp: Path, monkeypatch) -> int:
    """Run ``cmd`` (with the tiny size appended) in process, in ``tmp`` as working directory; its exit code."""
    module, args = _argv(cmd)
    sub = _subcommand(module, args)
    suite, robust = _tiny_suites(tmp, [a for a in args if not a.startswith("-")])
    argv = [*args, *_tiny(sub, args, tmp / "out", suite, robust)]
    monkeypatch.chdir(tmp)
    try:
        if module == "wasserstein-est":
            (ep,) = entry_points(group="console_scripts", name="wasserstein-est")
            return ep.load()(argv)
        monkeypatch.setattr(sys, "argv", [module, *argv])
        runpy.run_module(module, run_name="__main__", alter_sys=True)
        return 0
    except SystemExit as exc:
        return 0 if exc.code is None else exc.code if isinstance(exc.code, int) else 1


RUNNABLE = [pytest.param(cmd, id=f"{name}: {cmd}") for name, cmd in COMMANDS if unrunnable(cmd) is None]
TEMPLATES = [pytest.param(cmd, id=f"{name}: {cmd}") for name, cmd in COMMANDS if unrunnable(cmd) is not None]


@pytest.mark.parametrize("cmd", [p.values[0] for p in RUNNABLE + TEMPLATES
                                 if "[" not in p.values[0] and not re.search(r"(?<=\s)[A-Z](?=\s|$)", p.values[0])])
def test_every_command_parses(cmd):
    """Cheap and always run: the parser accepts every command as written (e.g. ``--rhos 0.1 0.15 0.2``)."""
    from wasserstein_est.cli import build_parser

    module, args = _argv(cmd)
    if module == "wasserstein_est.experiments.robust":
        args = ["robust", *args]
    elif module not in ("wasserstein-est", "wasserstein_est.cli", "wasserstein_est"):
        pytest.fail(f"{cmd!r}: {module} is not the package's command line")
    if "--help" in args or "--version" in args:
        return
    build_parser().parse_args(args)  # raises SystemExit(2) on a bad option


@pytest.mark.slow
@pytest.mark.parametrize("cmd", RUNNABLE)
def test_every_command_runs(cmd, tmp_path, monkeypatch, capsys):
    assert run_command(cmd, tmp_path, monkeypatch) == 0, capsys.readouterr().err


@pytest.mark.slow
def test_rerunning_the_main_job_exits_0_and_changes_no_finished_trial(tmp_path, monkeypatch, capsys):
    assert run_command("wasserstein-est duffing", tmp_path, monkeypatch) == 0
    trials = (tmp_path / "out" / "trials.jsonl").read_bytes()
    first = capsys.readouterr().out
    shutil.rmtree(tmp_path / "suite")
    shutil.rmtree(tmp_path / "robust_suite")
    shutil.rmtree(tmp_path / "my_problems")
    assert run_command("wasserstein-est duffing", tmp_path, monkeypatch) == 0
    again = capsys.readouterr()
    assert (tmp_path / "out" / "trials.jsonl").read_bytes() == trials
    assert again.out.splitlines()[:7] == first.splitlines()[:7]  # the same summary table
    assert "holds this campaign (the same options): 1 of 1 trial(s) done; nothing to run" in again.err
    assert json.loads((tmp_path / "out" / "config.json").read_text())["trials"] == 1


def test_templates_are_few_and_named():
    """The commands not run as written, so that a new one is a decision (their reasons printed on failure)."""
    reasons = {c: unrunnable(c) for _, c in COMMANDS if unrunnable(c)}
    assert len(reasons) <= 4, reasons
