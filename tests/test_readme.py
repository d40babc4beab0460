"""The Python snippets of the README and of the guide run as written (in order, in one namespace each)."""

import re
from pathlib import Path

import numpy as np

ROOT = Path(__file__).parent.parent
README = ROOT / "README.md"
GUIDE = ROOT / "docs" / "guide.md"


def _run_blocks(path):
    blocks = re.findall(r"```python\n(.*?)```", path.read_text(), flags=re.S)
    namespace: dict = {}
    for block in blocks:
        exec(compile(block, str(path.name), "exec"), namespace)  # noqa: S102 - our own documentation
    return blocks, namespace


def test_readme_python_blocks_run(capsys):
    blocks, ns = _run_blocks(README)
    assert len(blocks) >= 1
    assert ns["post"].dim == 2 and ns["gpost"].n_components == 2
    assert ns["prog"].status == "optimal" and ns["prog"].gain_error < 1e-6
    np.testing.assert_allclose(ns["etpf"].posterior.mean, ns["etpf"].weights @ ns["ens"].members, atol=1e-12)
    assert capsys.readouterr().out.split() == ["optimal", "True", "True"]


def test_guide_python_blocks_run(capsys):
    blocks, ns = _run_blocks(GUIDE)
    assert len(blocks) >= 3
    assert ns["post"].dim == 2 and ns["step"].posterior.n_components <= 10
