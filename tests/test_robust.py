"""The Wasserstein distributionally robust estimator: Frank-Wolfe vs the SDP, the saddle point, the ball's
boundary, rho = 0 against the Kalman update, the KL-robust update against its closed form, and both
against the authors' MATLAB code (fixtures made under GNU Octave by tests/fixtures/octave/make_fixtures.m).
"""

import json
from pathlib import Path

import numpy as np
import pytest

import wasserstein_est as we
from wasserstein_est.updates.robust.frank_wolfe import linear_oracle, wdr_frank_wolfe
from wasserstein_est.updates.robust.update import kl_inflation, kl_robust_update, nominal_joint, wdr_update

FIXTURES = Path(__file__).parent / "fixtures"


def paper_instance(d, seed):
    """The paper's random instance (figure4ab_code.m): Sigma = R diag(lambda) R^T, lambda ~ U[0.1, 10]."""
    rng = np.random.default_rng(seed)
    _, R = np.linalg.eigh(rng.standard_normal((d, d)) + rng.standard_normal((d, d)).T)
    lam = 0.1 + 9.9 * rng.random(d)
    Sigma = (R * lam) @ R.T
    return rng.standard_normal(d), 0.5 * (Sigma + Sigma.T)


# (d, n, rho): the filter's shape (d = 3), a mid-size one, and the paper's d = 10, 20 settings.
INSTANCES = [(3, 2, 0.1, 0), (6, 3, 0.5, 1), (10, 2, np.sqrt(10), 2), (12, 4, 1.0, 3), (20, 4, np.sqrt(20), 4)]


@pytest.fixture(scope="module", params=INSTANCES, ids=lambda p: f"d{p[0]}-n{p[1]}-rho{p[2]:.3g}")
def solved(request):
    d, n, rho, seed = request.param
    mu, Sigma = paper_instance(d, seed)
    fw = wdr_frank_wolfe(mu, Sigma, n, rho, tol=1e-12)
    from wasserstein_est.programs.wdr_sdp import solve_wdr_sdp

    sdp = solve_wdr_sdp(mu, Sigma, n, rho)
    return mu, Sigma, n, rho, fw, sdp


# Frank-Wolfe's certificate brackets the optimum: f_fw <= f* <= f_fw + gap.  Clarabel at
# CLARABEL_TIGHT (1e-9) is accurate to ~4e-9 relative here, hence the 2e-8 allowance on each side.
def test_frank_wolfe_objective_equals_sdp(solved):
    mu, Sigma, n, rho, fw, sdp = solved
    assert fw.status == "optimal" and fw.relative_gap <= 1e-12
    assert sdp.objective >= fw.objective * (1 - 2e-8)
    assert sdp.objective <= (fw.objective + fw.gap) * (1 + 2e-8)
    # the SDP's optimum is the Schur-complement value of its own S*
    assert sdp.gain_objective == pytest.approx(sdp.objective, rel=1e-8)


# The objective is flat at the optimum, so a gain is accurate to about the square root of the relative
# objective error: 1e-6 for Frank-Wolfe at a 1e-12 gap, ~6e-5 for Clarabel's ~4e-9.
def test_frank_wolfe_gain_equals_sdp(solved):
    mu, Sigma, n, rho, fw, sdp = solved
    scale = max(1.0, np.abs(fw.G).max())
    np.testing.assert_allclose(fw.G, sdp.G, atol=1e-4 * scale)
    np.testing.assert_allclose(fw.g, sdp.g, atol=1e-4 * scale * max(1.0, np.abs(mu).max()) * mu.size)


def test_saddle_point_worst_case_of_returned_estimator(solved):
    """max over the ball of the returned estimator's MSE (a second SDP, mean shifts allowed) = the optimum."""
    from wasserstein_est.programs.wdr_sdp import worst_case_mse_sdp

    mu, Sigma, n, rho, fw, sdp = solved
    wc = worst_case_mse_sdp(fw.G, mu, Sigma, n, rho)
    assert wc.value == pytest.approx(fw.objective, rel=5e-8)  # Clarabel at its default 1e-8
    assert wc.mean_shift2 <= 1e-7 * rho**2  # the least-favorable mean is the nominal one


def test_least_favorable_on_ball_boundary(solved):
    mu, Sigma, n, rho, fw, sdp = solved
    w2 = we.w2_gaussian(we.Gaussian(mu, fw.S), we.Gaussian(mu, Sigma))
    assert w2 == pytest.approx(rho, rel=1e-6)
    w2_sdp = we.w2_gaussian(we.Gaussian(mu, sdp.S), we.Gaussian(mu, Sigma))
    assert w2_sdp == pytest.approx(rho, rel=1e-6)


def test_oracle_equals_worst_case_sdp_for_any_gain():
    """Algorithm 1 (the linear oracle) against the SDP for a gain that is not the equilibrium one."""
    from wasserstein_est.programs.wdr_sdp import worst_case_mse_sdp

    mu, Sigma = paper_instance(8, 11)
    n, rho = 3, 0.7
    G = np.random.default_rng(5).standard_normal((n, 5))
    L, gamma = linear_oracle(Sigma, G, rho)
    A = np.hstack([np.eye(n), -G])
    assert gamma > np.linalg.eigvalsh(A.T @ A)[-1]
    wc = worst_case_mse_sdp(G, mu, Sigma, n, rho)
    assert wc.value == pytest.approx(np.trace(A @ L @ A.T), rel=5e-8)
    assert we.w2_gaussian(we.Gaussian(mu, L), we.Gaussian(mu, Sigma)) == pytest.approx(rho, rel=1e-9)


def test_sdp_answer_independent_of_units():
    from wasserstein_est.programs.wdr_sdp import solve_wdr_sdp

    mu, Sigma = paper_instance(6, 7)
    ref = solve_wdr_sdp(mu, Sigma, 2, 0.8)
    for s in (1e-6, 1e6):
        out = solve_wdr_sdp(np.sqrt(s) * mu, s * Sigma, 2, np.sqrt(s) * 0.8)
        assert out.objective == pytest.approx(s * ref.objective, rel=2e-8)
        np.testing.assert_allclose(out.G, ref.G, atol=1e-6)
        fw = wdr_frank_wolfe(np.sqrt(s) * mu, s * Sigma, 2, np.sqrt(s) * 0.8)
        assert fw.objective == pytest.approx(out.objective, rel=2e-8)


def test_sdp_program_is_built_once_per_shape():
    from wasserstein_est.programs.wdr_sdp import _wdr_program, solve_wdr_sdp

    mu, Sigma = paper_instance(5, 1)
    solve_wdr_sdp(mu, Sigma, 2, 0.3)
    prog = _wdr_program(5, 2)
    solve_wdr_sdp(mu, 2 * Sigma, 2, 0.6)
    assert _wdr_program(5, 2) is prog and prog.problem.is_dpp()


def test_scs_agrees_with_clarabel_to_its_tolerance():
    pytest.importorskip("scs")
    from wasserstein_est.programs.wdr_sdp import solve_wdr_sdp

    mu, Sigma = paper_instance(6, 2)
    a = solve_wdr_sdp(mu, Sigma, 2, 0.5)
    b = solve_wdr_sdp(mu, Sigma, 2, 0.5, solver="SCS", eps_abs=1e-9, eps_rel=1e-9, max_iters=200_000)
    assert b.objective == pytest.approx(a.objective, rel=1e-5)


def test_rho_zero_is_bayes_and_kalman():
    mu, Sigma = paper_instance(6, 3)
    fw = wdr_frank_wolfe(mu, Sigma, 2, 0.0)
    assert fw.status == "bayes" and fw.iterations == 0
    np.testing.assert_allclose(fw.G, np.linalg.solve(Sigma[2:, 2:], Sigma[2:, :2]).T, rtol=1e-12)
    rng = np.random.default_rng(4)
    prior = we.Gaussian(rng.standard_normal(3), Sigma[:3, :3])
    meas = we.LinearMeasurement(rng.standard_normal((2, 3)), np.diag([0.5, 2.0]))
    y = rng.standard_normal(2)
    out = wdr_update(prior, meas, y, 0.0)
    ref = we.kalman_update(prior, meas, y)
    np.testing.assert_allclose(out.posterior.mean, ref.mean, rtol=1e-12, atol=1e-13)
    np.testing.assert_allclose(out.posterior.cov, ref.cov, rtol=1e-11, atol=1e-13)
    assert out.status == "bayes"


def test_wdr_update_methods_agree_and_inflate():
    rng = np.random.default_rng(8)
    prior = we.Gaussian(rng.standard_normal(2), np.array([[2.0, 0.3], [0.3, 1.0]]))
    meas = we.LinearMeasurement([[1.0, -1.0]], [[1.0]])
    y = np.array([0.7])
    fw = wdr_update(prior, meas, y, 0.1)
    sdp = wdr_update(prior, meas, y, 0.1, method="sdp")
    np.testing.assert_allclose(fw.posterior.mean, sdp.posterior.mean, atol=1e-5)  # the SDP's gain accuracy
    np.testing.assert_allclose(fw.posterior.cov, sdp.posterior.cov, atol=1e-5)
    kf = we.kalman_update(prior, meas, y)
    assert np.trace(fw.posterior.cov) > np.trace(kf.cov)  # the robust posterior is more cautious
    mu, Sigma = nominal_joint(prior, meas)
    np.testing.assert_allclose(Sigma[2, 2], meas.C @ prior.cov @ meas.C.T + meas.R)


def test_authors_step_converges_sublinearly_exact_step_linearly():
    mu, Sigma = paper_instance(10, 9)
    exact = wdr_frank_wolfe(mu, Sigma, 2, np.sqrt(10), tol=1e-8)
    authors = wdr_frank_wolfe(mu, Sigma, 2, np.sqrt(10), tol=1e-8, step="authors", max_iter=500)
    assert exact.status == "optimal" and exact.iterations < 150
    assert authors.status == "max_iter" and authors.relative_gap > 1e-7
    assert authors.objective <= exact.objective + exact.gap


# --------------------------------------------------------------------------- KL-robust update

def test_kl_inflation_has_relative_entropy_c():
    """c = 2 KL(N(0, V) || N(0, P)), evaluated by the Gaussian KL formula."""
    P = np.array([[2.0, 0.4], [0.4, 0.5]])
    for c in (1e-4, 0.1, 2.0):
        V, theta = kl_inflation(P, c)
        M = np.linalg.solve(P, V)
        kl = 0.5 * (np.trace(M) - 2 - np.log(np.linalg.det(M)))
        assert 2 * kl == pytest.approx(c, rel=1e-9)
        np.testing.assert_allclose(np.linalg.inv(V), np.linalg.inv(P) - theta * np.eye(2), rtol=1e-9)


def test_kl_robust_update_c_zero_is_kalman():
    prior = we.Gaussian([1.0, -1.0], [[2.0, 0.3], [0.3, 1.0]])
    meas = we.LinearMeasurement([[1.0, -1.0]], [[1.0]])
    out = kl_robust_update(prior, meas, [0.5], 0.0)
    ref = we.kalman_update(prior, meas, [0.5])
    np.testing.assert_allclose(out.posterior.mean, ref.mean, rtol=1e-13)
    np.testing.assert_allclose(out.posterior.cov, ref.cov, rtol=1e-12)


# --------------------------------------------------------------------------- bad input

@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"n": 0}, r"n \(the dimension of x"),
        ({"n": 4}, r"1 <= n < d = 4"),
        ({"n": 1.5}, r"n \(the dimension of x"),
        ({"rho": -1.0}, r"rho must be a finite non-negative number"),
        ({"rho": np.nan}, r"rho must be a finite non-negative number"),
        ({"rho": "a"}, r"rho must be a non-negative number"),
        ({"tol": 0.0}, r"tol must be a finite positive number"),
        ({"max_iter": -1}, r"max_iter must be a non-negative integer"),
        ({"step": "fast"}, r"step must be 'exact' or 'authors'"),
        ({"Sigma": np.diag([1.0, 1.0, 1.0, 0.0])}, r"Sigma must be positive definite"),
        ({"Sigma": np.diag([1.0, 1.0, 1.0])}, r"Sigma must be 4 x 4"),
        ({"mu": [0.0, np.inf, 0.0, 0.0]}, r"mu must be finite"),
    ],
)
def test_frank_wolfe_bad_input(kwargs, match):
    args = {"mu": np.zeros(4), "Sigma": np.eye(4), "n": 2, "rho": 1.0, **kwargs}
    mu, Sigma, n, rho = args.pop("mu"), args.pop("Sigma"), args.pop("n"), args.pop("rho")
    with pytest.raises(ValueError, match=match):
        wdr_frank_wolfe(mu, Sigma, n, rho, **args)


def test_sdp_bad_input():
    from wasserstein_est.programs.wdr_sdp import solve_wdr_sdp, worst_case_mse_sdp

    with pytest.raises(ValueError, match=r"solver 'NOPE' is not installed"):
        solve_wdr_sdp(np.zeros(3), np.eye(3), 1, 0.5, solver="NOPE")
    with pytest.raises(ValueError, match=r"solver must be a cvxpy solver name"):
        solve_wdr_sdp(np.zeros(3), np.eye(3), 1, 0.5, solver=3)
    with pytest.raises(ValueError, match=r"G must have shape \(1, 2\)"):
        worst_case_mse_sdp(np.zeros((2, 1)), np.zeros(3), np.eye(3), 1, 0.5)
    with pytest.raises(ValueError, match=r"rho must be a finite non-negative number"):
        solve_wdr_sdp(np.zeros(3), np.eye(3), 1, -0.5)


def test_sdp_failure_raises_solver_failed():
    from wasserstein_est.programs.wdr_sdp import solve_wdr_sdp

    with pytest.raises(we.SolverFailedError, match=r"solver SCS (failed|returned status)"):
        solve_wdr_sdp(np.zeros(6), paper_instance(6, 1)[1], 2, 1.0, solver="SCS", max_iters=2)


def test_update_bad_input():
    prior = we.Gaussian([0.0, 0.0], np.eye(2))
    meas = we.LinearMeasurement([[1.0, -1.0]], [[1.0]])
    with pytest.raises(ValueError, match=r"method must be 'frank-wolfe' or 'sdp'"):
        wdr_update(prior, meas, [0.0], 0.1, method="newton")
    with pytest.raises(ValueError, match=r"rho must be a finite non-negative number"):
        wdr_update(prior, meas, [0.0], -0.1)
    with pytest.raises(ValueError, match=r"y must have shape \(1,\)"):
        wdr_update(prior, meas, [0.0, 1.0], 0.1)
    with pytest.raises(ValueError, match=r"prior has state dimension 3"):
        wdr_update(we.Gaussian(np.zeros(3), np.eye(3)), meas, [0.0], 0.1)
    with pytest.raises(ValueError, match=r"c must be a finite non-negative number"):
        kl_robust_update(prior, meas, [0.0], -1.0)
    with pytest.raises(ValueError, match=r"prior.cov must be positive definite"):
        kl_robust_update(we.Gaussian([0.0, 0.0], np.diag([1.0, 0.0])), meas, [0.0], 0.1)


# --------------------------------------------------------------------------- the authors' code (Octave fixtures)

def _load(name):
    return json.loads((FIXTURES / name).read_text())


@pytest.mark.parametrize("k", range(5))
def test_frank_wolfe_against_authors_matlab(k):
    """The authors' Frank_Wolfe.m: the same iterates with their step rule, and the optimum within their gap."""
    inst = _load("wkf_frank_wolfe.json")["instances"][k]
    d, n, rho, tol = inst["d"], inst["n"], inst["rho"], inst["tol"]
    mu, Sigma = np.array(inst["mu"]), np.array(inst["Sigma"])
    ours = wdr_frank_wolfe(mu, Sigma, n, rho, step="authors", tol=tol, max_iter=30_000)
    # same step rule, same oracle (theirs: power method + bisection to 1e-8): same iteration count,
    # S to ~1e-8 (measured: 4e-9), objective to 1e-9 (measured: 6e-10)
    assert ours.iterations == inst["iterations"]
    np.testing.assert_allclose(ours.S, np.array(inst["S"]), atol=1e-7 * np.abs(Sigma).max())
    assert ours.objective == pytest.approx(inst["objective"], rel=1e-8)
    # the optimum (exact line search, gap 1e-12) lies within their certificate: f_theirs <= f* <= f_theirs (1 + tol)
    tight = wdr_frank_wolfe(mu, Sigma, n, rho, tol=1e-12)
    assert inst["objective"] * (1 - 1e-9) <= tight.objective <= inst["objective"] * (1 + tol) * (1 + 1e-9)


def test_rho_zero_against_authors_matlab():
    b = _load("wkf_frank_wolfe.json")["bayes"]
    mu, Sigma, n = np.array(b["mu"]), np.array(b["Sigma"]), b["n"]
    fw = wdr_frank_wolfe(mu, Sigma, n, 0.0)
    np.testing.assert_allclose(fw.G, np.reshape(b["G"], fw.G.shape), rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(fw.g, np.reshape(b["g"], fw.g.shape), rtol=1e-12, atol=1e-14)


def _filters():
    f = _load("wkf_filters.json")["filters"]
    return f, np.reshape(f["y"], (-1, 1)), np.reshape(f["y0"], (1,))


def test_kalman_filter_against_authors_wkf_rho_zero():
    from wasserstein_est.experiments.robust.experiment import Q_NOMINAL, run_kf

    f, ys, _ = _filters()
    np.testing.assert_allclose(np.array(f["Q"]), Q_NOMINAL, atol=1e-12)  # B B^T with B = sqrtm(Q)
    np.testing.assert_allclose(run_kf(ys), np.array(f["kf"]["xhat"]), atol=1e-11)


def test_wasserstein_filter_against_authors_wkf():
    """WKF.m at FW tolerance 1e-8 vs ours at 1e-10: the trajectories differ by the authors' FW error.

    Measured: 1.7e-4 at our tol 1e-8 (their FW is sublinear, ours linear: different iterates), 2.5e-5 at
    1e-10.  Their objective error at 1e-8 makes gains uncertain to ~1e-4 (the issue's "tolerance matters").
    """
    from wasserstein_est.experiments.robust.experiment import run_wkf

    f, ys, _ = _filters()
    est, meta = run_wkf(ys, f["wkf"]["rho"], 1e-10)
    assert meta["statuses"] == {"optimal": ys.shape[0]}
    np.testing.assert_allclose(est, np.array(f["wkf"]["xhat"]), atol=1e-4)


def test_wasserstein_filter_batch_equals_loop_of_wdr_update():
    from wasserstein_est.experiments.robust.experiment import run_wkf, run_wkf_batch

    # The batch warm-starts each step from the previous gains and the loop does not: different paths to
    # the same certified tolerance, so the estimates agree to the gains' accuracy, ~sqrt(tol) (measured
    # 2e-5 at 1e-10, 4e-7 at 1e-13).
    f, ys, _ = _filters()
    est, _ = run_wkf(ys[:15], 0.1, 1e-13)
    est_b, iters, unconverged = run_wkf_batch(np.stack([ys[:15]] * 2), np.array([0.1, 0.0]), 1e-13)
    np.testing.assert_allclose(est_b[0], est, atol=5e-6)
    assert unconverged.sum() == 0 and iters[1] == 0


def test_kl_filter_against_authors_rkalman():
    """rkalman.m (tau = 0) solves for theta by bisection to |value| < 1e-9; measured agreement 3e-7."""
    from wasserstein_est.experiments.robust.experiment import run_kl

    f, ys, y0 = _filters()
    pred, _ = run_kl(ys, y0, f["kl"]["c"])
    np.testing.assert_allclose(pred, np.array(f["kl"]["xhat"]), atol=2e-6)


def test_experiment_trial_is_seed_deterministic_and_block_independent():
    from wasserstein_est.experiments.robust.experiment import RobustConfig, trial, trials_block

    cfg = RobustConfig(T=30, cs=(1e-4,), rhos=(0.1,))
    block = trials_block(cfg, [0, 1, 2])
    single = trial(cfg, 1)
    for name in single["errors"]:
        for filt in ("wkf", "kl"):
            np.testing.assert_allclose(single["errors"][name][filt]["0.1" if filt == "wkf" else "0.0001"],
                                       block[1]["errors"][name][filt]["0.1" if filt == "wkf" else "0.0001"],
                                       rtol=1e-10)
    assert block[0]["errors"] != block[1]["errors"]


def test_batch_frank_wolfe_equals_single_problem_solver():
    from wasserstein_est.updates.robust.frank_wolfe import wdr_frank_wolfe_batch

    insts = [paper_instance(6, s) for s in range(4)]
    rhos = np.array([0.5, 0.0, 1.0, 2.0])
    out = wdr_frank_wolfe_batch(np.stack([m for m, _ in insts]), np.stack([S for _, S in insts]), 2, rhos, tol=1e-12)
    for i, (mu, Sigma) in enumerate(insts):
        ref = wdr_frank_wolfe(mu, Sigma, 2, rhos[i], tol=1e-12)
        assert out["iterations"][i] == ref.iterations
        assert out["objective"][i] == pytest.approx(ref.objective, rel=1e-13)
        np.testing.assert_allclose(out["G"][i], ref.G, atol=1e-9)
    assert out["converged"].all()
    with pytest.raises(ValueError, match=r"rho\[1\] must be a finite non-negative number"):
        wdr_frank_wolfe_batch(np.zeros((2, 3)), np.stack([np.eye(3)] * 2), 1, [0.1, -1.0])
    with pytest.raises(ValueError, match=r"Sigma must have shape \(2, 3, 3\)"):
        wdr_frank_wolfe_batch(np.zeros((2, 3)), np.eye(3), 1, 0.1)


def test_kl_inflation_batch_equals_single():
    from wasserstein_est.updates.robust.update import kl_inflation_batch

    P = np.stack([np.array([[2.0, 0.4], [0.4, 0.5]]), np.diag([1.0, 3.0]), np.eye(2)])
    c = np.array([1e-4, 0.3, 0.0])
    V, theta = kl_inflation_batch(P, c)
    for i in range(3):
        V1, t1 = kl_inflation(P[i], c[i])
        assert theta[i] == pytest.approx(t1, rel=1e-12, abs=0.0)
        np.testing.assert_allclose(V[i], V1, rtol=1e-12)
