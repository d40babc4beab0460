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
         r"need numbers 0 < objective_lower <= objective_upper"),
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


# Issue 19: each of these was accepted (converted or passed through); each is now refused naming the field.
MALFORMED = [
    ("rho_string", {"rho": "0.1"}, r"rho must be a non-negative number .*got str '0.1'"),
    ("rho_true", {"rho": True}, r"rho must be a non-negative number .*got bool True"),
    ("lower_bool", {"reference": {"objective_lower": True, "objective_upper": 2.0, "method": "m"}},
     r"need numbers 0 < objective_lower"),
    ("upper_bool", {"reference": {"objective_lower": 1.0, "objective_upper": True, "method": "m"}},
     r"need numbers 0 < objective_lower"),
    ("reference_bool", {"reference": True}, r"field 'reference' must be an object"),
    ("method_int", {"reference": {"objective_lower": 1.0, "objective_upper": 2.0, "method": 3}},
     r"field 'reference.method' must be a non-empty string"),
    ("tags_string", {"tags": "abc"}, r"field 'tags' must be a list of non-empty strings"),
    ("tags_dict", {"tags": {"a": 1}}, r"field 'tags' must be a list of non-empty strings"),
    ("name_empty", {"name": ""}, r"field 'name' must be a non-empty one-line string"),
    ("name_null", {"name": None}, r"field 'name' must be a non-empty one-line string.*None"),
    ("name_int", {"name": 5}, r"field 'name' must be a non-empty one-line string.*got 5"),
    ("name_newline", {"name": "a\nb"}, r"field 'name' must be a non-empty one-line string"),
    ("description_null", {"description": None}, r"field 'description' must be a string"),
]


@pytest.mark.parametrize("label, change, match", MALFORMED, ids=[m[0] for m in MALFORMED])
def test_malformed_field_classes_are_refused(tmp_path, label, change, match):
    good = json.loads((DEFAULT_DIR / "paper_d10.json").read_text())
    f = tmp_path / f"{label}.json"
    f.write_text(json.dumps({**good, **change}))
    with pytest.raises(we.ProblemFileError, match=rf"{label}\.json: .*" + match):
        we.load_robust_problem(f)


def test_duplicate_names_and_duplicate_keys_are_refused(tmp_path):
    text = (DEFAULT_DIR / "paper_d10.json").read_text()
    (tmp_path / "a.json").write_text(text)
    (tmp_path / "b.json").write_text(text)
    with pytest.raises(we.ProblemFileError, match=r"b\.json: name 'paper_d10' is also the name of .*a\.json"):
        we.load_robust_suite(tmp_path)
    dup = tmp_path / "dup" / "c.json"
    dup.parent.mkdir()
    dup.write_text(text[:-1].rstrip().rstrip("}") + ', "rho": 0.2}')
    with pytest.raises(we.ProblemFileError, match=r"c\.json: field 'rho' appears twice"):
        we.load_robust_problem(dup)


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
