"""``wasserstein-est compare`` on the robust instances: Frank-Wolfe and the SDP solvers against the certificate."""

import json

import numpy as np
import pytest

import wasserstein_est as we
from wasserstein_est.cli import main
from wasserstein_est.programs import compare_robust as cr
from wasserstein_est.programs.compare import COLUMNS, REFERENCE_KINDS

SUITE = {p.name: p for p in we.load_robust_suite()}


def test_cli_rows_for_a_robust_instance(tmp_path, capsys):
    out = tmp_path / "rows.json"
    rc = main(["compare", "filter_d3_rho0.1", "--quiet", "--solvers", "CLARABEL,SCS,OSQP", "--json", str(out)])
    assert rc == 0
    table = capsys.readouterr().out
    assert "filter_d3_rho0.1" in table and "wdr_certified" in table
    rows = json.loads(out.read_text())
    assert [r["method"] for r in rows] == ["frank_wolfe", "cvxpy/CLARABEL", "cvxpy/SCS"]  # OSQP has no PSD cone
    prob = SUITE["filter_d3_rho0.1"]
    for r in rows:
        assert set(r) == set(COLUMNS) and r["reference_kind"] == "wdr_certified"
        assert r["reference"] == prob.objective_lower and r["gap"] == pytest.approx(r["objective"] - r["reference"])
    fw, clar, scs = rows
    assert fw["status"].startswith("optimal") and abs(fw["gap"]) <= 1e-11 * prob.objective_lower
    assert clar["status"] == "optimal" and abs(clar["gap"]) <= 1e-7 * prob.objective_lower
    assert scs["status"] == "optimal" and abs(scs["gap"]) <= 1e-4 * prob.objective_lower
    assert fw["max_gain_error"] < 1e-6 and clar["max_gain_error"] < 1e-4
    assert "wdr_certified" in REFERENCE_KINDS


def test_reference_gain_is_the_bayes_gain_of_the_least_favorable_covariance_from_the_sdp():
    # independent check of the gain reference: Clarabel's S* gives G = S_xy S_yy^-1 to the SDP's accuracy
    prob = SUITE["paper_d10"]
    sdp = we.solve_wdr_sdp(prob.mu, prob.Sigma, prob.n, prob.rho)
    n = prob.n
    G_sdp = np.linalg.solve(sdp.S[n:, n:], sdp.S[n:, :n]).T
    np.testing.assert_allclose(cr.reference_gain(prob), G_sdp, atol=2e-5)


def test_interior_point_solvers_are_capped_by_dimension(monkeypatch):
    monkeypatch.setitem(cr.IPM_MAX_DIM, "CLARABEL", 2)
    rows = cr.compare_robust([SUITE["filter_d3_rho0.1"]], ["CLARABEL"])
    assert [r["status"] for r in rows] == [rows[0]["status"], "skipped"]
    assert rows[1]["error"].startswith("not run: d = 3 > 2") and rows[1]["objective"] is None


def test_a_failing_solver_is_an_error_row_and_the_comparison_goes_on(monkeypatch):
    from wasserstein_est.errors import SolverFailedError

    def boom(*a, **k):
        raise SolverFailedError("solver CLARABEL returned status 'infeasible'", "infeasible")

    monkeypatch.setattr("wasserstein_est.programs.wdr_sdp.solve_wdr_sdp", boom)
    rows = cr.compare_robust([SUITE["filter_d3_rho0.1"]], ["CLARABEL"])
    assert rows[0]["status"].startswith("optimal")
    assert rows[1]["status"] == "error" and "returned status 'infeasible'" in rows[1]["error"]


def test_no_robust_and_bad_robust_folder(tmp_path, capsys):
    assert main(["compare", "single_gaussian_1d", "--quiet", "--solvers", "CLARABEL", "--ngsf-methods", "slsqp",
                 "--no-robust"]) == 0
    assert "wdr_certified" not in capsys.readouterr().out
    assert main(["compare", "--quiet", "--robust-problems", str(tmp_path / "nowhere")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("wasserstein-est compare: ") and "not a directory" in err[0]


def test_clarabel_inaccurate_at_tight_tolerances_is_rerun_at_its_defaults_and_says_so():
    # d10_small_rho: Clarabel ends "optimal_inaccurate" at CLARABEL_TIGHT (wdr_sdp's note)
    prob = SUITE["d10_small_rho"]
    rows = cr.compare_robust([prob], ["CLARABEL"])
    assert rows[1]["status"].startswith("optimal (at 1e-8: inaccurate at 1e-9)")
    assert abs(rows[1]["gap"]) <= 3e-7 * prob.objective_lower
    # and a row off by more than ACCURACY says so (measured 1.1e-7 here)
    rel = abs(rows[1]["gap"]) / prob.objective_lower
    assert ("off by" in rows[1]["status"]) == (rel > cr.ACCURACY)
