"""problems/robust/: every instance loads, Frank-Wolfe lands in its certified bracket, the SDP agrees."""

import json

import numpy as np
import pytest

import wasserstein_est as we
from pathlib import Path

REPO_ROBUST = Path(__file__).resolve().parents[1] / "problems" / "robust"
DEFAULT_DIR = REPO_ROBUST

SUITE = we.load_robust_suite()


def test_suite_covers_the_paper_settings():
    names = {p.name for p in SUITE}
    assert {"paper_d10", "paper_d20", "filter_d3_rho0.1"} <= names and len(SUITE) >= 8
    for p in SUITE:
        assert p.objective_upper - p.objective_lower <= 1e-12 * p.objective_lower


@pytest.mark.parametrize("prob", SUITE, ids=lambda p: p.name)
def test_frank_wolfe_lands_in_bracket(prob):
    fw = we.wdr_frank_wolfe(prob.mu, prob.Sigma, prob.n, prob.rho, tol=1e-10)
    assert prob.objective_lower * (1 - 1e-10) <= fw.objective + fw.gap
    assert fw.objective <= prob.objective_upper * (1 + 1e-13)
    assert fw.objective >= prob.objective_lower * (1 - 1e-10)


# Clarabel at its default tolerances (1e-8): measured worst relative error 1.1e-7, at the small radius
# rho = 0.05 (at CLARABEL_TIGHT that instance ends "optimal_inaccurate"; the others agree to ~4e-9).
# d = 50 is left to the benchmark.
@pytest.mark.parametrize("prob", [p for p in SUITE if p.Sigma.shape[0] <= 20], ids=lambda p: p.name)
def test_sdp_agrees_with_bracket(prob):
    out = we.solve_wdr_sdp(prob.mu, prob.Sigma, prob.n, prob.rho, tol_gap_abs=1e-8, tol_gap_rel=1e-8)
    assert out.objective == pytest.approx(prob.objective_lower, rel=3e-7)


def test_malformed_files_name_file_and_field(tmp_path):
    good = json.loads((DEFAULT_DIR / "paper_d10.json").read_text())
    cases = [
        ({**good, "rho": -1.0}, r"bad\.json: rho must be a finite non-negative number"),
        ({**good, "extra": 1}, r"bad\.json: unknown field\(s\) extra"),
        ({k: v for k, v in good.items() if k != "Sigma"}, r"bad\.json: missing field\(s\) Sigma"),
        ({**good, "schema": "x"}, r"field 'schema' must be"),
        ({**good, "reference": {"objective_lower": 2.0, "objective_upper": 1.0, "method": "m"}},
         r"need 0 < objective_lower <= objective_upper"),
        ({**good, "n": 10}, r"1 <= n < d = 10"),
    ]
    for data, match in cases:
        f = tmp_path / "bad.json"
        f.write_text(json.dumps(data))
        with pytest.raises(we.ProblemFileError, match=match):
            we.load_robust_problem(f)
    f = tmp_path / "bad.json"
    f.write_text("{not json")
    with pytest.raises(we.ProblemFileError, match=r"cannot read JSON"):
        we.load_robust_problem(f)


def test_installed_robust_suite_is_found_from_another_cwd_and_equals_the_repository_files(monkeypatch, tmp_path):
    from wasserstein_est.suite.robust import installed_robust_suite

    monkeypatch.chdir(tmp_path)
    d = installed_robust_suite()
    shipped = {f.name: f.read_bytes() for f in d.glob("*.json")}
    in_repo = {f.name: f.read_bytes() for f in DEFAULT_DIR.glob("*.json")}
    assert len(shipped) >= 8 and shipped == in_repo
    assert [p.name for p in we.load_robust_suite()] == [p.name for p in SUITE]
    assert all(p.path.startswith(str(d)) for p in we.load_robust_suite())


def test_the_installed_distribution_ships_the_robust_files_byte_for_byte():
    # After a non-editable install (CI: pip install ".[test]") the RECORD lists the copies under
    # wasserstein_est/problem_suite/robust/; an editable install ships none and reads problems/robust/ itself.
    from importlib import metadata

    from wasserstein_est.suite.robust import installed_robust_suite

    shipped = [f for f in metadata.files("wasserstein_est") or []
               if f.parts[:3] == ("wasserstein_est", "problem_suite", "robust") and f.name.endswith(".json")]
    in_repo = {f.name: f.read_bytes() for f in DEFAULT_DIR.glob("*.json")}
    if shipped:
        assert {f.name: Path(f.locate()).read_bytes() for f in shipped} == in_repo
    else:
        assert installed_robust_suite().resolve() == DEFAULT_DIR.resolve()


def test_pyproject_ships_the_robust_subfolder():
    import tomllib

    cfg = tomllib.loads((DEFAULT_DIR.parents[1] / "pyproject.toml").read_text())["tool"]["setuptools"]
    data = cfg["package-data"]["wasserstein_est.problem_suite"]
    assert "robust/*.json" in data and "robust/README.md" in data


def test_missing_installed_robust_suite_says_what_to_do(monkeypatch, tmp_path):
    from wasserstein_est.suite import problems

    monkeypatch.setattr(problems, "installed_suite", lambda: tmp_path)
    with pytest.raises(we.ProblemFileError, match=r"installed robust problems .* are missing: reinstall"):
        we.load_robust_suite()
