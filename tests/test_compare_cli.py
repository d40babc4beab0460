"""`wasserstein-est compare`: table, JSON and CSV output; failures become rows, not crashes;
bad arguments and bad problem files are one line on stderr and exit 2, before anything is solved."""

import csv
import json
import subprocess
import sys

import numpy as np
import pytest

import wasserstein_est as we
from wasserstein_est.cli import main
from wasserstein_est.programs import compare as cmp
from wasserstein_est.programs.compare import CANDIDATE_CVXPY_SOLVERS, COLUMNS, compare, format_table
from wasserstein_est.suite.problems import load_suite, problem_from_dict

SUITE = {p.name: p for p in load_suite()}


def test_compare_cli_writes_table_json_and_csv(tmp_path, capsys):
    js, cs = tmp_path / "t.json", tmp_path / "t.csv"
    rc = main(["compare", "kalman_cross_moment", "duffing_10_component", "--quiet",
               "--solvers", "clarabel", "--json", str(js), "--csv", str(cs)])
    out = capsys.readouterr().out
    assert rc == 0
    assert out.splitlines()[0].split() == [c.removesuffix("_s") for c in COLUMNS if c != "error"]
    rows = json.loads(js.read_text())
    assert len(rows) == 2 * (1 + 1 + 3) and all(set(r) == set(COLUMNS) for r in rows)
    by = {(r["problem"], r["method"]): r for r in rows}
    clar = by[("duffing_10_component", "cvxpy/CLARABEL")]
    assert clar["status"] == "optimal" and clar["max_gain_error"] < 1e-6
    assert clar["reference_kind"] == "per_component_kalman"
    # the bound's reference is the sum of the Kalman posterior traces, computed here by the closed-form GSF
    duff = SUITE["duffing_10_component"]
    traces = np.trace(we.gsf_update(duff.prior, duff.meas, duff.y).covs, axis1=1, axis2=2)
    assert clar["reference"] == pytest.approx(traces.sum(), rel=1e-12)
    cross = by[("kalman_cross_moment", "closed_form")]
    assert cross["status"] == "closed_form_not_optimal_here" and cross["gap"] > 1e-3
    assert cross["reference_kind"] == "normal_equations"
    ipopt = by[("duffing_10_component", "ngsf/ipopt")]
    assert ipopt["reference_kind"] == "analytic_vertex"
    assert ipopt["reference"] == pytest.approx(traces.min(), rel=1e-12)  # all weight on the smallest trace
    assert abs(ipopt["gap"]) < 1e-6 * ipopt["reference"]
    assert 0 < ipopt["solve_time_s"] < 60 and clar["compile_time_s"] > 0 and clar["solve_time_s"] > 0
    assert all(r["error"] is None for r in rows)
    with open(cs) as fh:
        reader = csv.DictReader(fh)
        assert tuple(reader.fieldnames) == COLUMNS
        assert "solve_time_s" in reader.fieldnames and "compile_time_s" in reader.fieldnames
        assert len(list(reader)) == len(rows)
    assert f"wrote {js}" in out and f"wrote {cs}" in out


def test_uninstalled_solvers_are_listed_once_under_the_table(monkeypatch, capsys):
    monkeypatch.setattr(cmp.cp, "installed_solvers", lambda: ["CLARABEL", "SCIPY"])
    rc = main(["compare", "single_gaussian_1d", "--quiet", "--ngsf-methods", "sqpmethod"])
    out = capsys.readouterr().out
    assert rc == 0
    body = out.split("\n\n")[0].splitlines()[2:]
    assert [line.split()[1] for line in body] == ["closed_form", "cvxpy/CLARABEL", "ngsf/sqpmethod"]
    missing = [s for s in CANDIDATE_CVXPY_SOLVERS if s != "CLARABEL"]
    assert out.count("not installed") == 1
    assert out.rstrip().endswith(f"not installed (skipped): {', '.join(missing)}")


def test_compare_refuses_unknown_or_uninstalled_solvers():
    probs = [SUITE["single_gaussian_1d"]]
    with pytest.raises(ValueError, match=r"unknown cvxpy solver\(s\) FOO; choose from CLARABEL, SCS"):
        compare(probs, cvxpy_solvers=["FOO"])
    with pytest.raises(ValueError, match=r"cvxpy solvers must be a non-empty list"):
        compare(probs, cvxpy_solvers=[])
    with pytest.raises(ValueError, match=r"unknown nGSF method\(s\) newton"):
        compare(probs, cvxpy_solvers=["CLARABEL"], ngsf_methods=["newton"])


def test_compare_records_a_failing_nlp_method_as_a_row(monkeypatch):
    def boom(*a, **k):
        raise RuntimeError("no such plugin")

    monkeypatch.setattr(cmp, "get_ngsf_solver", boom)
    rows = compare([SUITE["kalman_2d_full"]], cvxpy_solvers=["CLARABEL"], ngsf_methods=["ipopt"])
    assert rows[-1]["status"] == "build_error" and rows[-1]["error"] == "RuntimeError: no such plugin"


def _doc(name, **changes):
    doc = SUITE["kalman_2d_full"].to_json()
    doc["name"] = name
    for key, value in changes.items():
        section, _, field = key.partition("__")
        (doc[section] if field else doc).__setitem__(field or section, value)
    return doc


def test_a_problem_whose_solve_fails_is_a_row_and_the_table_goes_on():
    bad = [
        problem_from_dict(_doc("singular", prior__covs=[[[0.0, 0.0], [0.0, 0.0]]],
                               measurement__R=[[0.0, 0.0], [0.0, 0.0]])),
        problem_from_dict(_doc("huge_cov", prior__covs=[[[1e308, 0.0], [0.0, 1e308]]])),
        problem_from_dict(_doc("huge_y", y=[1e160, 0.0])),
    ]
    rows = compare([*bad, SUITE["kalman_2d_full"]], cvxpy_solvers=["CLARABEL"], ngsf_methods=["sqpmethod"])
    by = {(r["problem"], r["method"]): r for r in rows}
    assert len(rows) == 4 * 3
    assert by[("singular", "closed_form")]["status"] == "error"
    assert "innovation covariance C P_i C^T + R must be positive definite" in by[("singular", "closed_form")]["error"]
    assert by[("huge_cov", "closed_form")]["status"] == "error"
    assert "overflow" in by[("huge_cov", "closed_form")]["error"]
    assert by[("huge_cov", "cvxpy/CLARABEL")]["objective"] is None  # failed, never a number
    assert by[("huge_y", "ngsf/sqpmethod")]["status"] == "error"
    good = by[("kalman_2d_full", "cvxpy/CLARABEL")]
    assert good["status"] == "optimal" and good["max_gain_error"] < 1e-6
    table = format_table(rows)
    assert "errors:\n  singular closed_form: ValueError: innovation covariance" in table


# --- command-line faults: exit 2, one line on stderr, nothing solved ---------------------------------

GOOD = json.dumps(SUITE["kalman_2d_full"].to_json()).encode()


def _dumps(doc) -> bytes:
    return json.dumps(doc).encode()


FILE_FAULTS = {
    "non_utf8": ({"p.json": GOOD.replace(b"kalman_2d_full", b"kalman_\xff")}, r"p\.json: not UTF-8 text \(byte 0xff"),
    "deep_nesting": ({"p.json": b"[" * 100_000 + b"]" * 100_000}, r"p\.json: JSON nested too deeply"),
    "400_digit_integer": ({"p.json": GOOD.replace(b'"y": [', b'"y": [' + b"7" * 400 + b", ")},
                          r"p\.json: number 777777777777\.\.\.\(400 characters\) is outside the float64 range"),
    "numeric_string": ({"p.json": _dumps(_doc("x", y=["0.5", 1.0]))},
                       r"p\.json: field 'y': entry \[0\] must be a JSON number; got str '0\.5'"),
    "boolean_weight": ({"p.json": _dumps(_doc("x", prior__weights=[True]))},
                       r"field 'prior\.weights': entry \[0\] must be a JSON number; got bool True"),
    "name_with_newline": ({"p.json": _dumps(_doc("a\nb"))}, r"p\.json: field 'name': must be letters, digits"),
    "name_with_control": ({"p.json": _dumps(_doc("a\x1b[31m"))}, r"p\.json: field 'name': must be letters, digits"),
    "duplicate_names": ({"a.json": GOOD, "b.json": GOOD},
                        r"b\.json: field 'name': 'kalman_2d_full' is already the name of .*a\.json"),
    "duplicate_keys": ({"p.json": GOOD[:-1] + b', "y": [0, 0]}'}, r"p\.json: duplicate key 'y' in a JSON object"),
    "empty_folder": ({}, r"no \*\.json problem files in this folder"),
}


@pytest.mark.parametrize("files, pattern", FILE_FAULTS.values(), ids=FILE_FAULTS.keys())
def test_bad_problem_files_exit_2_with_one_line(tmp_path, capsys, files, pattern):
    for name, raw in files.items():
        (tmp_path / name).write_bytes(raw)
    assert main(["compare", "--quiet", "--problems", str(tmp_path), "--solvers", "CLARABEL"]) == 2
    out, err = capsys.readouterr()
    assert out == ""
    assert len(err.splitlines()) == 1 and err.startswith("wasserstein-est compare: ")
    assert _search(pattern, err)


def _search(pattern, text):
    import re

    assert re.search(pattern, text), f"{pattern!r} not in {text!r}"
    return True


ARG_FAULTS = {
    "unknown_solver": (["--solvers", "CLARABEL,FOO"],
                       r"unknown cvxpy solver\(s\) FOO; choose from CLARABEL, SCS, OSQP, ECOS, CVXOPT, PIQP, PROXQP"),
    "empty_solvers": (["--solvers", ""], r"--solvers must be a comma-separated list of names from CLARABEL,SCS"),
    "empty_solver_entry": (["--solvers", "CLARABEL,,SCS"], r"--solvers must be a comma-separated list .* got 'CLARABEL,,SCS'"),
    "empty_methods": (["--ngsf-methods", ""], r"--ngsf-methods must be a comma-separated list of names from ipopt"),
    "unknown_method": (["--ngsf-methods", "newton"], r"unknown nGSF method\(s\) newton; choose from ipopt"),
    "unknown_problem": (["no_such_problem"], r"unknown problem name\(s\) no_such_problem; known: "),
    "json_into_missing_folder": (["--json", "{tmp}/no/such/dir/t.json"], r"--json .*t\.json: the folder .*dir does not exist"),
    "csv_is_a_folder": (["--csv", "{tmp}"], r"--csv .* is a folder; give a file name"),
    "empty_json_name": (["--json", ""], r"--json needs a file name; got ''"),
    "problems_not_a_folder": (["--problems", "{tmp}/nowhere"], r"nowhere: not a directory of problem files"),
}


@pytest.mark.parametrize("extra, pattern", ARG_FAULTS.values(), ids=ARG_FAULTS.keys())
def test_bad_arguments_exit_2_with_one_line_before_solving(tmp_path, capsys, extra, pattern):
    argv = ["compare", "--quiet", *(a.replace("{tmp}", str(tmp_path)) for a in extra), "single_gaussian_1d"]
    assert main(argv) == 2
    out, err = capsys.readouterr()
    assert out == ""  # no table: the fault is found before anything is solved
    assert len(err.splitlines()) == 1 and _search(pattern, err)


def test_compare_help_and_missing_command():
    with pytest.raises(SystemExit):
        main([])


def _cli(args, cwd):
    return subprocess.run([sys.executable, "-m", "wasserstein_est.cli", "compare", "--quiet", *args],
                          cwd=cwd, capture_output=True, text=True, timeout=120)


def test_cli_process_fault_prints_one_line_and_no_traceback(tmp_path):
    # in a real process (the other faults go through main() above): 100,000 nested objects
    (tmp_path / "deep.json").write_bytes(b"{\"a\": " * 100_000 + b"1" + b"}" * 100_000)
    r = _cli(["--problems", str(tmp_path)], cwd=tmp_path)
    assert r.returncode == 2 and r.stdout == ""
    assert r.stderr.strip().endswith("deep.json: JSON nested too deeply (a problem file nests at most 5 levels)")
    assert len(r.stderr.splitlines()) == 1 and "Traceback" not in r.stderr


def test_cli_uses_the_installed_suite_from_any_cwd(tmp_path):
    r = _cli(["single_gaussian_1d", "--solvers", "CLARABEL", "--ngsf-methods", "sqpmethod"], cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    rows = [line.split() for line in r.stdout.splitlines()[2:] if line.strip()]
    assert [row[:3] for row in rows] == [["single_gaussian_1d", "closed_form", "closed_form"],
                                         ["single_gaussian_1d", "cvxpy/CLARABEL", "optimal"],
                                         ["single_gaussian_1d", "ngsf/sqpmethod", "Solve_Succeeded"]]


@pytest.mark.skipif(not __import__("os").path.exists("/dev/full"), reason="needs /dev/full (Linux)")
def test_a_full_disk_at_write_time_is_one_line_and_exit_2(capsys):
    rc = main(["compare", "single_gaussian_1d", "--quiet", "--solvers", "CLARABEL", "--ngsf-methods", "sqpmethod",
               "--json", "/dev/full"])
    out, err = capsys.readouterr()
    assert rc == 2 and "cvxpy/CLARABEL" in out  # the table was printed, the file could not be written
    assert err == "wasserstein-est compare: --json /dev/full: cannot write (No space left on device)\n"


def test_compare_piped_writes_no_progress_bar(capsys):
    # stderr is not a terminal here (pytest captures it): no tqdm bar, no carriage return near the table
    assert main(["compare", "kalman_cross_moment", "--solvers", "clarabel", "--no-robust"]) == 0
    out, err = capsys.readouterr()
    assert "\r" not in err and "\r" not in out and "problems" not in err
    assert out.splitlines()[0].split() == [c.removesuffix("_s") for c in COLUMNS if c != "error"]
