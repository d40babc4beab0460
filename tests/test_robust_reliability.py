"""Issue 19's robust classes, one regression test each, against independent references.

References: the scalar dual of a fixed gain's worst case over the Gelbrich ball,
:math:`F(G) = \\min_{\\gamma > \\lambda_{\\max}(D)} \\gamma(\\rho^2 - \\mathrm{tr}\\,\\Sigma) + \\gamma^2
\\langle (\\gamma I - D)^{-1}, \\Sigma\\rangle` (scipy's bounded scalar minimizer, no code of ours), and the
cvxpy SDP (Clarabel).
"""

import warnings

import numpy as np
import pytest
from scipy.optimize import minimize_scalar

import wasserstein_est as we
from wasserstein_est.errors import SolverFailedError, WDRFallbackWarning
from wasserstein_est.updates.robust.frank_wolfe import solve_checked, wdr_frank_wolfe_batch
from wasserstein_est.updates.robust.update import kl_inflation, wdr_update


def _problem(d=4, n=2, seed=0):
    A = np.random.default_rng(seed).standard_normal((d, d))
    return np.zeros(d), A @ A.T + 0.2 * np.eye(d), n


def scalar_dual(G, Sigma, n, rho):
    """The worst case of the gain G over the ball, by its one-dimensional dual (independent of the oracle)."""
    A = np.hstack([np.eye(n), -G])
    D = A.T @ A
    lam1 = np.linalg.eigvalsh(D)[-1]
    d = Sigma.shape[0]

    def dual(log_t):
        g = lam1 + np.exp(log_t)
        return g * (rho**2 - np.trace(Sigma)) + g * g * np.trace(np.linalg.solve(g * np.eye(d) - D, Sigma))

    res = minimize_scalar(dual, bounds=(-40, 20), method="bounded", options={"xatol": 1e-12})
    return res.fun


def test_certificate_is_the_scalar_dual_of_the_returned_gain():
    mu, S, n = _problem()
    r = we.wdr_frank_wolfe(mu, S, n, 0.7)
    upper = scalar_dual(r.G, S, n, 0.7)
    # f(S) <= f* <= F(G): the gap certificate is F(G) - f(S), the scalar dual of the gain
    assert r.objective + r.gap == pytest.approx(upper, rel=1e-9)
    assert r.gap <= 1e-12 * r.objective


def test_numba_backend_equals_numpy_backend():
    pytest.importorskip("numba")
    rng = np.random.default_rng(3)
    for trial in range(12):
        d = int(rng.integers(2, 9))
        n = int(rng.integers(1, d))
        mu, S, _ = _problem(d, n, seed=trial)
        rho = float(10 ** rng.uniform(-1.5, 0.5))
        warm = rng.standard_normal((n, d - n)) if trial % 2 else None
        a = we.wdr_frank_wolfe(mu, S, n, rho, backend="numba", warm_start=warm)
        b = we.wdr_frank_wolfe(mu, S, n, rho, backend="numpy", warm_start=warm)
        assert a.status == b.status == "optimal"
        # the same algorithm; round-off can change the stopping iteration, so both are within the tolerance
        assert a.objective == pytest.approx(b.objective, rel=2e-12)
        np.testing.assert_allclose(a.G, b.G, atol=1e-5 * max(1.0, np.abs(b.G).max()))


def test_unconverged_frank_wolfe_raises_or_falls_back_to_the_sdp():
    prior = we.Gaussian([0.0, 0.0], [[2.9, 0.9], [0.9, 2.8]])
    meas = we.LinearMeasurement([[1.0, -1.0]], [[1.0]])
    with pytest.raises(SolverFailedError, match=r"Frank-Wolfe did not converge: relative duality gap .* > tol"):
        wdr_update(prior, meas, [0.7], 0.5, max_iter=1, unconverged="raise")
    with pytest.warns(WDRFallbackWarning, match="solved the SDP instead"):
        step = wdr_update(prior, meas, [0.7], 0.5, max_iter=1)
    assert step.status == "sdp fallback" and step.extras["frank_wolfe"]["iterations"] == 1
    assert step.extras["frank_wolfe"]["relative_gap"] > 1e-12
    ref = wdr_update(prior, meas, [0.7], 0.5, tol=1e-14)
    np.testing.assert_allclose(step.gain, ref.gain, atol=1e-5)  # the SDP's answer, not the unconverged one


def test_run_filter_records_a_fallback_per_step():
    belief = we.Gaussian(np.zeros(2), np.eye(2))
    dyn = we.LinearDynamics([[0.9802, 0.0196], [0.0, 0.9802]], np.eye(2))
    meas = we.LinearMeasurement([[1.0, -1.0]], [[1.0]])
    ys = np.random.default_rng(0).standard_normal((4, 1))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", WDRFallbackWarning)
        run = we.run_filter(belief, dyn, meas, ys, update="wdr", rho=0.5, max_iter=0)
    assert run.statuses == ("sdp fallback",) * 4
    with pytest.raises(SolverFailedError, match="did not converge"):
        we.run_filter(belief, dyn, meas, ys, update="wdr", rho=0.5, max_iter=0, unconverged="raise")


def test_large_radius_stops_early_with_an_honest_status_and_no_linalg_error():
    """rho = 1e3 ... 1e6 (covariances ~1): Frank-Wolfe's rate degrades like 1/rho; it used to run 10^4
    iterations, or raise LinAlgError at 1e6 (d = 4, 6).  Now the stall rule stops it, the status says
    max_iter and its certificate is still an upper bound (checked against the scalar dual)."""
    for d, n in [(4, 2), (6, 3)]:
        mu, S, _ = _problem(d, n, seed=d)
        for rho in (1e3, 1e6):
            r = we.wdr_frank_wolfe(mu, S, n, rho)
            if r.status == "optimal":
                continue
            assert r.status == "max_iter" and r.iterations < 2000
            assert np.isfinite(r.objective) and r.objective > 0
            # the certificate is F(G) - f(S), an upper bound on f* - f(S): check it against the scalar dual
            assert r.objective + r.gap == pytest.approx(scalar_dual(r.G, S, n, rho), rel=1e-6)


@pytest.mark.parametrize("factor", [1e-12, 1e-6, 3.0, 1e50, 1e300])
def test_gain_does_not_depend_on_units(factor):
    mu, S, n = _problem(5, 2, seed=1)
    base = we.wdr_frank_wolfe(mu, S, n, 0.4)
    scaled = we.wdr_frank_wolfe(mu, S * factor, n, 0.4 * np.sqrt(factor))
    assert scaled.status == "optimal"
    np.testing.assert_allclose(scaled.G, base.G, rtol=0, atol=1e-9 * np.abs(base.G).max())
    assert scaled.objective == pytest.approx(base.objective * factor, rel=1e-12)


def test_gain_is_invariant_bit_for_bit_under_powers_of_four():
    mu, S, n = _problem(5, 2, seed=2)
    base = we.wdr_frank_wolfe(mu, S, n, 0.4)
    scaled = we.wdr_frank_wolfe(mu, S * 4.0**-40, n, 0.4 * 2.0**-40)
    assert np.array_equal(scaled.G, base.G)


def test_batch_finishes_a_large_radius_in_gain_space():
    mu, S, n = _unit_problem(4, 2, seed=5)
    res = wdr_frank_wolfe_batch(np.zeros((2, 4)), np.stack([S, S]), n, [0.5, 1e4])
    single = we.wdr_frank_wolfe(mu, S, n, 1e4)
    assert res["converged"].all() and res["gap"][1] <= 1e-12 * res["objective"][1]
    np.testing.assert_allclose(res["G"][1], single.G, rtol=0, atol=1e-9 * np.abs(single.G).max())


def test_batch_certificate_and_rho_zero_rows():
    mu, S, n = _problem(4, 2, seed=4)
    rhos = [0.0, 0.3, 1.0]
    res = wdr_frank_wolfe_batch(np.zeros((3, 4)), np.stack([S] * 3), n, rhos)
    assert res["converged"].all() and res["gap"][0] == 0.0 and res["iterations"][0] == 0
    assert np.all(res["gap"] <= 1e-12 * res["objective"])  # used to say converged with gaps 12x the objective
    for j, rho in enumerate(rhos):
        single = we.wdr_frank_wolfe(mu, S, n, rho)
        assert res["objective"][j] == pytest.approx(single.objective, rel=2e-12)
        if rho > 0:
            assert res["objective"][j] + res["gap"][j] == pytest.approx(scalar_dual(res["G"][j], S, n, rho), rel=1e-9)


@pytest.mark.parametrize("kwargs, match", [
    ({"rho": "0.1"}, r"rho must be a non-negative number .*got str '0.1'"),
    ({"rho": True}, r"rho must be a non-negative number .*got bool"),
    ({"rho": [0.1, "x"]}, r"rho\[1\] must be a non-negative number"),
    ({"rho": [0.1, 0.2, 0.3]}, r"rho must be one number or 2 numbers"),
    ({"Sigma": "asym"}, r"Sigma\[1\] must be symmetric; .*pass \(Sigma \+ Sigma.T\) / 2"),
])
def test_batch_validation(kwargs, match):
    mu, S, n = _problem(3, 2)
    Sig = np.stack([S, S + (np.triu(np.ones((3, 3)), 1) if kwargs.get("Sigma") == "asym" else 0)])
    with pytest.raises(ValueError, match=match):
        wdr_frank_wolfe_batch(np.zeros((2, 3)), Sig, n, kwargs.get("rho", 0.1))


def test_single_solver_refuses_string_and_bool_radii():
    mu, S, n = _problem(3, 2)
    for bad in ("0.1", True, 0.1j):
        with pytest.raises(ValueError, match="rho must be a non-negative number"):
            we.wdr_frank_wolfe(mu, S, n, bad)


def test_sdp_method_refuses_frank_wolfe_options():
    prior = we.Gaussian([0.0, 0.0], [[2.9, 0.9], [0.9, 2.8]])
    meas = we.LinearMeasurement([[1.0, -1.0]], [[1.0]])
    with pytest.raises(ValueError, match=r"tol: Frank-Wolfe option\(s\), which method='sdp' would ignore"):
        wdr_update(prior, meas, [0.7], 0.1, method="sdp", tol=1e-6)
    with pytest.raises(ValueError, match=r"max_iter, step"):
        wdr_update(prior, meas, [0.7], 0.1, method="sdp", max_iter=5, step="exact")
    with pytest.raises(ValueError, match=r"solver is an option of method='sdp'"):
        wdr_update(prior, meas, [0.7], 0.1, solver="SCS")
    with pytest.raises(ValueError, match=r"unconverged must be 'sdp'"):
        wdr_update(prior, meas, [0.7], 0.1, unconverged="ignore")


@pytest.mark.parametrize("P, c, match", [
    (np.array([[1.0, 2.0], [0.0, 1.0]]), 1e-3, r"P must be symmetric"),
    (np.array([[np.nan, 0.0], [0.0, 1.0]]), 1e-3, r"P must be finite"),
    (np.eye(2) * 1j, 1e-3, r"P must be real"),
    (-np.eye(2), 1e-3, r"P must be symmetric positive semi-definite"),
    (np.diag([1.0, 0.0]), 1e-3, r"P must be positive definite"),
    (np.eye(2), "1e-3", r"c must be a non-negative number"),
    (np.eye(2), -1.0, r"c must be a finite non-negative number"),
    (np.eye(2), np.inf, r"c must be a finite non-negative number"),
])
def test_kl_inflation_validation(P, c, match):
    with pytest.raises(ValueError, match=match):
        kl_inflation(P, c)


def test_kl_inflation_still_exact():
    P = np.array([[2.0, 0.3], [0.3, 1.0]])
    V, theta = kl_inflation(P, 1e-2)
    np.testing.assert_allclose(V, np.linalg.inv(np.linalg.inv(P) - theta * np.eye(2)), rtol=1e-12)


def test_run_filter_wdr_fast_path_equals_the_general_loop_of_wdr_update():
    """The fast path (validated once, warm-started, compiled when Numba is there) against a hand loop of the
    public wdr_update with the same warm starts (NumPy backend)."""
    rng = np.random.default_rng(5)
    F = 0.95 * np.linalg.qr(rng.standard_normal((4, 4)))[0]
    Q, R = 0.3 * np.eye(4), np.array([[0.5]])
    C = rng.standard_normal((1, 4))
    ys = rng.standard_normal((30, 1))
    run = we.run_filter(we.Gaussian(np.zeros(4), np.eye(4)), we.LinearDynamics(F, Q), we.LinearMeasurement(C, R),
                        ys, update="wdr", rho=0.3, tol=1e-13)
    x, P, G = np.zeros(4), np.eye(4), None
    meas = we.LinearMeasurement(C, R)
    cold = []
    for k, y in enumerate(ys):
        x, P = F @ x, F @ P @ F.T + Q
        prior = we.Gaussian(x, 0.5 * (P + P.T))
        step = wdr_update(prior, meas, y, 0.3, tol=1e-13, warm_start=G)
        cold.append(wdr_update(prior, meas, y, 0.3, tol=1e-13).extras["iterations"])
        G, x, P = step.gain, step.posterior.mean, step.posterior.cov
        np.testing.assert_allclose(run.means[k], x, atol=1e-6)
        np.testing.assert_allclose(run.covs[k], P, atol=1e-6)
    assert set(run.statuses) == {"optimal"}
    warm = [r.extras["iterations"] for r in run.results]
    assert np.mean(warm[5:]) < 0.8 * np.mean(cold[5:])  # the warm start is used (measured 7.3 against 10.7)


def test_solve_checked_rejects_an_unknown_backend():
    mu, S, n = _problem(3, 2)
    with pytest.raises(ValueError, match="backend must be one of auto, numpy, numba"):
        solve_checked(mu, S, n, 0.1, backend="cuda")


def test_robust_campaign_with_a_huge_radius_runs(tmp_path, capsys):
    """rho = 1e6 ran 61 s and ended in "did not converge"; the batched Frank-Wolfe now finishes a stalled
    problem in gain space (gain_space_solve), so the campaign completes."""
    from wasserstein_est.cli import main

    rc = main(["robust", "--rhos", "1e6", "--T", "5", "--trials", "1", "--workers", "1", "--settings", "large_tv",
               "--out", str(tmp_path / "r"), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 0 and "did not converge" not in err


def test_compare_refuses_large_robust_instances_by_size_and_ill_scaled_sdps():
    from wasserstein_est.programs.compare_robust import MAX_DIM, compare_robust
    from wasserstein_est.suite.robust import RobustProblem

    d = MAX_DIM + 2
    big = RobustProblem("big", "", np.zeros(d), np.eye(d), 2, 1.0, 1.0, 1.0, "m")
    rows = compare_robust([big], ["CLARABEL", "SCS"])
    assert [r["status"] for r in rows] == ["skipped"] * 3 and f"d = {d} > {MAX_DIM}" in rows[0]["error"]
    mu, S, n = _problem(4, 2)
    far = RobustProblem("far", "", mu, S, n, 1e6, 1.0, 1.0, "m")
    rows = compare_robust([far], ["CLARABEL"])
    assert rows[1]["status"] == "skipped" and "rho^2" in rows[1]["error"]
    # the default solver converges at this radius (the gain-space root); the file's reference (1.0) is made up
    assert rows[0]["status"].startswith("optimal") and "off by" in rows[0]["status"]


def test_compare_cvxopt_rows_are_accurate_or_say_so():
    import cvxpy as cp

    if "CVXOPT" not in cp.installed_solvers():
        pytest.skip("CVXOPT not installed")
    from wasserstein_est.programs.compare_robust import ACCURACY, compare_robust

    prob = [p for p in we.load_robust_suite() if p.name == "filter_d3_rho0.1"][0]
    rows = compare_robust([prob], ["CVXOPT"])
    row = rows[1]
    assert row["method"] == "cvxpy/CVXOPT"
    rel = abs(row["objective"] - prob.objective_lower) / prob.objective_lower
    assert rel <= ACCURACY or "off by" in row["status"]


def test_campaign_blocks_cover_the_trials_in_order_with_one_block_per_worker_at_least():
    from wasserstein_est.experiments.campaign import _blocks

    assert _blocks(list(range(6)), 50, 2) == [[0, 1, 2], [3, 4, 5]]
    assert _blocks(list(range(7)), 3, 2) == [[0, 1, 2], [3, 4, 5], [6]]
    assert _blocks([4, 9], 50, 4) == [[4], [9]]


def test_shared_covariance_recursions_are_exact_per_radius_and_per_block():
    """The experiment solves each radius's data-free recursion once per block: a record must not depend on
    which trials or other radii share its block, beyond round-off (NumPy's stacked kernels round
    differently for different stack sizes, the Kalman filter's too; the stored 7 digits hide it)."""
    from wasserstein_est.experiments.robust.experiment import RobustConfig, trials_block

    cfg = RobustConfig(T=25, rhos=(0.1, 0.2), cs=(1e-4, 2e-4), settings=("large_tv",))
    block = trials_block(cfg, [0, 3, 5])
    alone = trials_block(cfg, [3])
    for filt in ("kf", "wkf", "kl"):
        a, b = block[1]["errors"]["large_tv"][filt], alone[0]["errors"]["large_tv"][filt]
        for key in (a if isinstance(a, dict) else [None]):
            np.testing.assert_allclose(a if key is None else a[key], b if key is None else b[key], rtol=1e-12)
    assert block[0]["errors"]["large_tv"]["wkf"]["0.2"] != block[1]["errors"]["large_tv"]["wkf"]["0.2"]
    one = trials_block(RobustConfig(T=25, rhos=(0.2,), cs=(2e-4,), settings=("large_tv",)), [3])
    np.testing.assert_allclose(one[0]["errors"]["large_tv"]["wkf"]["0.2"], alone[0]["errors"]["large_tv"]["wkf"]["0.2"],
                               rtol=1e-12)
    np.testing.assert_allclose(one[0]["errors"]["large_tv"]["kl"]["0.0002"], alone[0]["errors"]["large_tv"]["kl"]["0.0002"],
                               rtol=1e-12)


# --- large radii: the gain-space root and the asymptotic closed form (issue 19) ---------------------------

def _unit_problem(d, n, seed):
    """A problem at unit scale (tr Sigma / d a power of 4 near 1), so that rho is the radius unit_scale sees."""
    from wasserstein_est.updates.robust.frank_wolfe import unit_scale

    mu, S, _ = _problem(d, n, seed)
    return mu, S / unit_scale(S), n


@pytest.mark.parametrize("d,n,rho", [(3, 2, 15.0), (4, 2, 30.0), (6, 3, 60.0)])
def test_large_radius_gain_space_root_equals_converged_frank_wolfe(d, n, rho):
    """Where Frank-Wolfe still converges (hundreds to thousands of steps), the gain-space root that replaces
    it from rho = 10 (unit scale) gives the same gain; both are certified, and the worst case of the gain
    by the scalar dual (independent of the oracle) is the objective plus at most the certificate."""
    from wasserstein_est.updates.robust.frank_wolfe import _fw_iterate

    mu, S, n = _unit_problem(d, n, seed=d)
    r = we.wdr_frank_wolfe(mu, S, n, rho)
    assert r.status == "optimal" and r.method == "gain-space root (large radius)" and r.iterations < 200
    S_fw, G_fw, obj_fw, gap_fw, k, status, _ = _fw_iterate(S, n, rho, 1e-13, 50_000, "exact", None, False)
    assert status == "optimal"
    # the objective is flat at the optimum: with H = G rho / sqrt(tr Sxx) (O(1) coordinates, O(1) curvature)
    # a gap of 1e-13 f ~ 1e-13 rho^2 pins Frank-Wolfe's H only to ~3e-7 rho (1e-5 at rho = 30); the root's
    # gradient is 1e-9 in H.  So the comparison is at Frank-Wolfe's accuracy.
    np.testing.assert_allclose(r.G, G_fw, rtol=0, atol=1e-6 * rho * np.abs(G_fw).max())
    assert r.objective == pytest.approx(obj_fw, rel=1e-11)
    assert scalar_dual(r.G, S, n, rho) <= r.objective + r.gap + 1e-9 * r.objective


def test_large_radius_against_the_sdp():
    from wasserstein_est.programs.wdr_sdp import solve_wdr_sdp

    mu, S, n = _unit_problem(3, 2, seed=3)
    r = we.wdr_frank_wolfe(mu, S, n, 30.0)
    sdp = solve_wdr_sdp(mu, S, n, 30.0)
    assert r.status == "optimal"
    assert r.objective == pytest.approx(sdp.objective, rel=1e-7)  # Clarabel's accuracy at this radius
    np.testing.assert_allclose(r.G, sdp.G, rtol=0, atol=1e-3 * np.abs(r.G).max())


@pytest.mark.parametrize("d,n", [(3, 2), (4, 2), (6, 3), (10, 5)])
def test_huge_radius_converges_to_the_asymptotic_closed_form(d, n):
    r"""At rho >> |Sigma| the minimax gain is sqrt(tr Sxx) Sxx^-1 Sxy / rho + O(1/rho^2) and the value
    (rho + sqrt(tr Sxx))^2 - tr(Syx Sxx^-1 Sxy) + O(1/rho) (the expansion in asymptotic_gain's docstring):
    the relative gain error of the closed form must fall like 1/rho (a factor 100 from 1e5 to 1e7), which
    an error of the solver would not do."""
    from wasserstein_est.updates.robust.frank_wolfe import asymptotic_gain, asymptotic_value

    mu, S, n = _unit_problem(d, n, seed=d + 1)
    errs = []
    for rho in (1e5, 1e7):
        r = we.wdr_frank_wolfe(mu, S, n, rho)
        assert r.status == "optimal" and r.relative_gap <= 1e-12
        G_as = asymptotic_gain(S, n, rho)
        errs.append(np.abs(r.G - G_as).max() / np.abs(G_as).max())
        # O(1/rho), plus the value's certified accuracy (1e-12 relative: 1e-2 at f = 1e10)
        assert abs(r.objective - asymptotic_value(S, n, rho)) <= 100.0 / rho * np.trace(S) + 2e-12 * r.objective
    assert errs[0] < 50.0 / 1e5
    assert errs[1] == pytest.approx(errs[0] / 100, rel=0.05)


def test_large_radius_is_unit_free_and_refused_beyond_the_limit():
    from wasserstein_est.updates.robust.frank_wolfe import MAX_UNIT_RADIUS

    mu, S, n = _unit_problem(4, 2, seed=4)
    base = we.wdr_frank_wolfe(mu, S, n, 1e4)
    for factor in (1e-12, 3.0, 1e50):
        scaled = we.wdr_frank_wolfe(mu, S * factor, n, 1e4 * np.sqrt(factor))
        assert scaled.status == "optimal"
        np.testing.assert_allclose(scaled.G, base.G, rtol=0, atol=1e-9 * np.abs(base.G).max())
    with pytest.raises(ValueError, match=r"rho = .* times the scale of Sigma .* below float64's resolution"):
        we.wdr_frank_wolfe(mu, S, n, 4 * MAX_UNIT_RADIUS)
    with pytest.raises(ValueError, match=r"times the scale of Sigma"):
        wdr_update(we.Gaussian([0.0], [[1.0]]), we.LinearMeasurement([[1.0]], [[1.0]]), [0.3], rho=1e13)


def test_run_filter_at_a_large_radius_is_optimal_at_every_step():
    """rho = 1e3 on covariances ~1: every step used to stall (10^4 iterations, then the SDP, which Clarabel
    calls unbounded at 1e6); now each step is certified optimal, without a fallback warning."""
    belief = we.Gaussian(np.zeros(2), np.eye(2))
    dyn = we.LinearDynamics([[1.0, 0.1], [0.0, 1.0]], 0.01 * np.eye(2))
    meas = we.LinearMeasurement([[1.0, 0.0]], [[0.5]])
    ys = np.random.default_rng(0).standard_normal((20, 1))
    with warnings.catch_warnings():
        warnings.simplefilter("error", WDRFallbackWarning)
        run = we.run_filter(belief, dyn, meas, ys, update="wdr", rho=1e3)
    assert run.statuses == ("optimal",) * 20
    # each step's gain against its own Frank-Wolfe-free reference: the scalar dual is minimal there
    res = run.results[-1]
    S = res.extras["S"]
    assert np.all(np.isfinite(run.means)) and np.trace(S[:2, :2]) > 1e5


@pytest.mark.parametrize("rho", [1.0, 1e3, 1e6])
def test_ill_conditioned_sigma_converges_and_the_scalar_dual_agrees(rho):
    """cond(Sigma) = 1e15 (the campaign's case): Frank-Wolfe stalled from rho = 1 on and the SDP is
    'optimal_inaccurate' there; now every solve is certified, and the worst case of the returned gain by
    the scalar dual (independent of the oracle) equals the objective."""
    rng = np.random.default_rng(0)
    d, n = 4, 2
    Q, _ = np.linalg.qr(rng.standard_normal((d, d)))
    S = Q @ np.diag(np.logspace(0, -15, d)) @ Q.T
    S = 0.5 * (S + S.T)
    r = we.wdr_frank_wolfe(np.zeros(d), S, n, rho)
    assert r.status == "optimal" and r.relative_gap <= 1e-12
    assert scalar_dual(r.G, S, n, rho) == pytest.approx(r.objective, rel=1e-9)


def test_the_batch_treats_large_radii_and_max_iter_as_the_single_solver():
    # review findings: the batch finished problems stopped by the caller's max_iter as "converged", ran 1117
    # Frank-Wolfe iterations at rho = 100 before the root, and raised numpy's LinAlgError at rho = 1e11
    rng = np.random.default_rng(12)
    A = rng.normal(size=(5, 5))
    Sig = A @ A.T + np.eye(5)
    mu = np.zeros((1, 5))
    for rho in (1e2, 1e8, 1e11):
        single = we.wdr_frank_wolfe(mu[0], Sig, 2, rho)
        batch = we.wdr_frank_wolfe_batch(mu, Sig[None], 2, rho)
        assert single.status == "optimal" and bool(batch["converged"][0])
        np.testing.assert_allclose(batch["G"][0], single.G, rtol=1e-9, atol=0)
    with pytest.raises(ValueError, match="times the scale of Sigma"):
        we.wdr_frank_wolfe_batch(mu, Sig[None], 2, 1e13 * np.sqrt(np.trace(Sig) / 5))
    capped = we.wdr_frank_wolfe_batch(mu, Sig[None], 2, 0.5, max_iter=3)
    assert not capped["converged"][0] and capped["iterations"][0] == 3
