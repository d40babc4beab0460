"""The problems/ suite: coverage of the required cases and rejection of malformed files."""

import json
from pathlib import Path

import numpy as np
import pytest

from wasserstein_est.errors import ProblemFileError
from wasserstein_est.suite.problems import load_problem, load_suite

SUITE = {p.name: p for p in load_suite()}
REPO_PROBLEMS = Path(__file__).resolve().parent.parent / "problems"


def test_suite_has_the_required_instances():
    assert len(SUITE) >= 12
    paper = SUITE["duffing_10_component"]
    assert paper.prior.n_components == 10 and paper.prior.dim == 2
    assert any(np.array_equal(p.meas.C, [[1.0, 0.0]]) for p in SUITE.values())
    assert any(p.prior.dim == 10 and p.meas.dim_meas == 4 for p in SUITE.values())
    conds = [np.linalg.cond(c) for p in SUITE.values() for c in p.prior.covs]
    assert max(conds) > 1e7
    assert any(np.linalg.eigvalsh(p.meas.R)[0] < 1e-9 for p in SUITE.values())
    assert any(p.prior.n_components == 100 for p in SUITE.values())
    assert any(p.prior.n_components == 1 for p in SUITE.values())
    assert any(not p.closed_form_applies for p in SUITE.values())
    far = SUITE["mixture_far_measurement"]
    S = far.prior.covs[:, 0, 0] + far.meas.R[0, 0]
    assert np.min(np.abs(far.y[0] - far.prior.means[:, 0]) / np.sqrt(S)) > 45
    assert all(p.reference.strip() for p in SUITE.values())


def _write(tmp_path, doc, name="p.json"):
    path = tmp_path / name
    path.write_text(doc if isinstance(doc, str) else json.dumps(doc))
    return path


@pytest.fixture
def good():
    return SUITE["kalman_2d_full"].to_json()


def test_round_trip(tmp_path, good):
    p = load_problem(_write(tmp_path, good))
    np.testing.assert_array_equal(p.prior.covs, SUITE["kalman_2d_full"].prior.covs)


@pytest.mark.parametrize(
    "mutate, pattern",
    [
        (lambda d: d.pop("prior"), r"p\.json: field '<top level>': missing key\(s\) prior"),
        (lambda d: d.update(extra=1), r"field '<top level>': unknown key\(s\) extra"),
        (lambda d: d.update(schema="v0"), r"field 'schema': must be 'wasserstein_est.problem/1'"),
        (lambda d: d.update(name=""), r"field 'name': must be a non-empty string"),
        (lambda d: d["prior"].update(weights=[0.7]), r"field 'prior.weights': weights must sum to one"),
        (lambda d: d["prior"].update(covs=[[[1.0, 0.5], [0.0, 1.0]]]), r"field 'prior.covs': covs\[0\] must be symmetric"),
        (lambda d: d["prior"].update(covs=[[[1.0, 0.0], [0.0, -1.0]]]), r"field 'prior.covs': .*positive semi-definite"),
        (lambda d: d["prior"].update(means=[[0.0, "a"]]), r"field 'prior.means': entry \[0\]\[1\] must be a JSON number; got str 'a'"),
        # numbers written as strings or booleans are refused, not converted
        (lambda d: d["prior"].update(weights=["1.0"]), r"field 'prior.weights': entry \[0\] must be a JSON number; got str '1.0'"),
        (lambda d: d["prior"].update(weights=[True]), r"field 'prior.weights': entry \[0\] must be a JSON number; got bool True"),
        (lambda d: d["measurement"].update(R=[[0.1, 0.0], [0.0, "0.1"]]), r"field 'measurement.R': entry \[1\]\[1\] must be a JSON number"),
        (lambda d: d.update(y=[1.0, False]), r"field 'y': entry \[1\] must be a JSON number; got bool False"),
        (lambda d: d.update(estimate_cov=[[1, 0], [0, "1"]]), r"field 'estimate_cov': entry \[1\]\[1\] must be a JSON number"),
        (lambda d: d["prior"].update(weights=[[1.0]]), r"field 'prior.weights': nested deeper than 1 level\(s\) at entry \[0\]"),
        (lambda d: d["prior"].update(covs={"a": 1}), r"field 'prior.covs': the value must be a JSON number; got dict"),
        # names are used on the command line: no newline, control characters or spaces
        (lambda d: d.update(name="two\nlines"), r"field 'name': must be letters, digits, .*got 'two\\nlines'"),
        (lambda d: d.update(name="bell\x07"), r"field 'name': must be letters, digits, .*got 'bell\\x07'"),
        (lambda d: d.update(name="a b"), r"field 'name': must be letters, digits"),
        (lambda d: d.update(name=["x"]), r"field 'name': must be a non-empty string; got \['x'\]"),
        (lambda d: d["measurement"].update(C=[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]), r"field 'measurement.C': .*C has 3 columns"),
        (lambda d: d["measurement"].update(R=[[1.0]]), r"field 'measurement.R': R must have shape \(2, 2\)"),
        (lambda d: d.update(y=[1.0]), r"field 'y': y must have shape \(2,\)"),
        (lambda d: d.update(y=[1.0, None]), r"field 'y': entry \[1\] must be a JSON number; got null"),
        (lambda d: d.update(cross_moment=[[5.0, 0.0], [0.0, 5.0]]), r"field 'cross_moment': cross_moment is inconsistent"),
        (lambda d: d.update(tags="x"), r"field 'tags': must be a list of strings"),
        (lambda d: d.update(prior=[1, 2]), r"field 'prior': must be a JSON object"),
    ],
)
def test_malformed_files_are_rejected_naming_file_and_field(tmp_path, good, mutate, pattern):
    mutate(good)
    with pytest.raises(ProblemFileError, match=pattern):
        load_problem(_write(tmp_path, good))


def test_cross_moment_on_a_mixture_is_rejected(tmp_path):
    doc = SUITE["duffing_10_component"].to_json()
    doc["cross_moment"] = np.zeros((2, 2)).tolist()
    with pytest.raises(ProblemFileError, match="field 'cross_moment': applies to single-Gaussian problems only"):
        load_problem(_write(tmp_path, doc))


def test_unreadable_and_invalid_json(tmp_path):
    with pytest.raises(ProblemFileError, match=r"not valid JSON \(line 1"):
        load_problem(_write(tmp_path, "{not json"))
    with pytest.raises(ProblemFileError, match="cannot be read"):
        load_problem(tmp_path / "missing.json")
    with pytest.raises(ProblemFileError, match="unknown problem name"):
        load_suite(names=["nope"])
    with pytest.raises(ProblemFileError, match="not a directory"):
        load_suite(tmp_path / "nowhere")


@pytest.mark.parametrize(
    "raw, pattern",
    [
        (b'{"name": "caf\xe9"}', r"p\.json: not UTF-8 text \(byte 0xe9 at offset 13\)"),
        (b"[" * 100_000 + b"]" * 100_000, r"p\.json: JSON nested too deeply"),
        (b'{"y": [' + b"1" * 400 + b"]}", r"p\.json: number 111111111111\.\.\.\(400 characters\) is outside the float64 range"),
        (b'{"y": [' + b"9" * 5000 + b"]}", r"number 999999999999\.\.\.\(5000 characters\) is outside the float64 range"),
        (b'{"y": [1e400]}', r"number 1e400 is outside the float64 range"),
        (b'{"y": [-1e400]}', r"number -1e400 is outside the float64 range"),
        (b'{"y": [NaN]}', r"NaN is not a valid JSON number"),
        (b'{"y": [-Infinity]}', r"-Infinity is not a valid JSON number"),
        (b'{"y": [1], "y": [2]}', r"p\.json: duplicate key 'y' in a JSON object"),
        (b'{"prior": {"weights": [1], "weights": [1]}}', r"duplicate key 'weights'"),
    ],
)
def test_undecodable_files_give_one_problem_file_error(tmp_path, raw, pattern):
    path = tmp_path / "p.json"
    path.write_bytes(raw)
    with pytest.raises(ProblemFileError, match=pattern):
        load_problem(path)


def test_integers_are_read_as_the_same_float64(tmp_path, good):
    # an integer literal with more digits than float64 holds is read as the nearest float64, like int->float
    good["y"] = [10**30, 3]
    p = load_problem(_write(tmp_path, good))
    assert p.y.tolist() == [float(10**30), 3.0]


def test_suite_level_defects(tmp_path, good):
    with pytest.raises(ProblemFileError, match=r"no \*\.json problem files in this folder"):
        load_suite(tmp_path)
    _write(tmp_path, good, "a.json")
    _write(tmp_path, good, "b.json")
    with pytest.raises(ProblemFileError, match=r"b\.json: field 'name': 'kalman_2d_full' is already the name of .*a\.json"):
        load_suite(tmp_path)
    (tmp_path / "f.json").write_text("{}")
    with pytest.raises(ProblemFileError, match="not a directory"):
        load_suite(tmp_path / "f.json")


def test_missing_installed_suite_says_what_to_do(monkeypatch):
    from wasserstein_est.suite import problems
    monkeypatch.setattr(problems, "SUITE_PACKAGE", "wasserstein_est.no_such_suite")
    monkeypatch.setattr(problems, "_SOURCE_SUITE", REPO_PROBLEMS)
    assert problems.installed_suite() == REPO_PROBLEMS  # not installed, imported from a checkout
    monkeypatch.setattr(problems, "_SOURCE_SUITE", REPO_PROBLEMS / "nowhere")
    with pytest.raises(ProblemFileError, match=r"installed problem suite .* is missing: reinstall .* or pass --problems DIR"):
        problems.load_suite()


def test_installed_suite_is_found_from_another_cwd_and_equals_the_repository_files(monkeypatch, tmp_path):
    from wasserstein_est.suite.problems import installed_suite

    monkeypatch.chdir(tmp_path)
    suite = installed_suite()
    shipped = {f.name: f.read_bytes() for f in suite.iterdir() if f.name.endswith(".json")}
    in_repo = {f.name: f.read_bytes() for f in REPO_PROBLEMS.glob("*.json")}
    assert len(shipped) >= 12 and shipped == in_repo
    assert [p.name for p in load_suite()] == list(SUITE)
    assert str(suite) in SUITE["kalman_2d_full"].path


def test_the_installed_distribution_ships_the_repository_files_byte_for_byte():
    # After a non-editable install (CI: pip install ".[test]") the distribution's RECORD lists the copies;
    # an editable install ships none and reads problems/ itself.
    from importlib import metadata

    from wasserstein_est.suite.problems import installed_suite

    shipped = [f for f in metadata.files("wasserstein_est") or []
               if f.parts[:2] == ("wasserstein_est", "problem_suite") and f.name.endswith(".json")]
    in_repo = {f.name: f.read_bytes() for f in REPO_PROBLEMS.glob("*.json")}
    if shipped:
        assert {f.name: Path(f.locate()).read_bytes() for f in shipped} == in_repo
    else:
        assert Path(str(installed_suite())).resolve() == REPO_PROBLEMS


def test_pyproject_ships_every_package_and_the_suite():
    # the package list is explicit (because of the problems/ mapping): it must name every package of the tree
    import tomllib

    root = REPO_PROBLEMS.parent
    cfg = tomllib.loads((root / "pyproject.toml").read_text())["tool"]["setuptools"]
    on_disk = {".".join(d.relative_to(root).parts) for d in (root / "wasserstein_est").rglob("*")
               if (d / "__init__.py").is_file()} | {"wasserstein_est"}
    assert set(cfg["packages"]) == on_disk | {"wasserstein_est.problem_suite"}
    assert cfg["package-dir"] == {"wasserstein_est.problem_suite": "problems"}
    assert "*.json" in cfg["package-data"]["wasserstein_est.problem_suite"]
