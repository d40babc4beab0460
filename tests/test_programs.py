"""The cvxpy programs of Theorems 1 and 2 against closed forms and the normal equations."""

import cvxpy as cp
import numpy as np
import pytest

import wasserstein_est as we
from wasserstein_est.programs.linear_map import (
    LinearMapW2Program,
    SolverFailedError,
    get_program,
    kalman_maps_closed_form,
    normal_equations_gains,
    solve_gsf_bound,
    solve_kalman_w2,
)
from wasserstein_est.suite.problems import load_suite
from strategies import random_spd

SUITE = load_suite()
SINGLE = [p for p in SUITE if p.is_single_gaussian]
MIXTURES = [p for p in SUITE if not p.is_single_gaussian]

# Gains to 1e-6: the programs are strongly convex QPs whose Hessian blocks are
# S (or C P C^T + R); Clarabel (tolerances 1e-11) and the closed form agree to
# ~1e-11 on well-conditioned data, and the cond-1e8 instances amplify the
# solver's residual by up to ~1e4, leaving a margin below 1e-6.
GAIN_TOL = 1e-6


def test_program_is_dpp_and_built_once_per_shape():
    prog = get_program(3, 2, 1)
    assert prog.problem.is_dpp()
    assert get_program(3, 2, 1) is prog
    assert get_program(3, 2, 1, rebuild=True) is not prog


@pytest.mark.parametrize("problem", SINGLE, ids=[p.name for p in SINGLE])
def test_kalman_program_matches_reference_on_suite(problem):
    r = solve_kalman_w2(problem.prior_gaussian(), problem.meas, estimate_cov=problem.estimate_cov,
                        cross_moment=problem.cross_moment)
    assert r.status == cp.OPTIMAL
    assert r.gain_error < GAIN_TOL
    assert abs(r.objective_gap) <= 1e-9 * max(1.0, abs(r.reference_objective))
    expected = "closed form, eqs. (H), (G)" if problem.closed_form_applies else "normal equations"
    assert r.extras["reference"] == expected


@pytest.mark.parametrize("problem", MIXTURES, ids=[p.name for p in MIXTURES])
def test_gsf_bound_program_gives_per_component_kalman_gains(problem):
    r = solve_gsf_bound(problem.prior, problem.meas)
    G_ref, H_ref = kalman_maps_closed_form(problem.prior.covs, problem.meas.C, problem.meas.R)
    assert r.status == cp.OPTIMAL
    np.testing.assert_allclose(r.H, H_ref, atol=GAIN_TOL)
    np.testing.assert_allclose(r.G, G_ref, atol=GAIN_TOL)
    # the bound at its minimizer is the sum of the Kalman posterior traces
    post = we.gsf_update(problem.prior, problem.meas, problem.y)
    assert r.objective == pytest.approx(np.trace(post.covs, axis1=1, axis2=2).sum(), rel=1e-9)


def test_warm_and_cold_solves_agree():
    p = next(q for q in SINGLE if q.name == "kalman_n10_m4")
    g = p.prior_gaussian()
    warm1 = solve_kalman_w2(g, p.meas)
    shifted = we.Gaussian(g.mean + 1.0, 2.0 * g.cov)
    warm2 = solve_kalman_w2(shifted, p.meas)  # re-solve of the cached, compiled problem with new data
    cold2 = solve_kalman_w2(shifted, p.meas, rebuild=True)
    np.testing.assert_allclose(warm2.H, cold2.H, atol=1e-9)
    np.testing.assert_allclose(warm2.G, cold2.G, atol=1e-9)
    assert warm2.objective == pytest.approx(cold2.objective, rel=1e-10)
    assert not np.allclose(warm1.H, warm2.H)  # the re-solve really used the new data


def test_normal_equations_reference_reduces_to_kalman_without_cross_moment():
    rng = np.random.default_rng(0)
    g = we.Gaussian(rng.standard_normal(3), random_spd(rng, 3))
    meas = we.LinearMeasurement(rng.standard_normal((2, 3)), random_spd(rng, 2))
    G, H = normal_equations_gains(we.joint_second_moment(g, meas), meas.C)
    K = we.kalman_gain(g, meas)
    np.testing.assert_allclose(H, K, atol=1e-10)
    np.testing.assert_allclose(G, np.eye(3) - K @ meas.C, atol=1e-10)


def test_cross_moment_program_beats_the_kalman_map():
    p = next(q for q in SINGLE if not q.closed_form_applies)
    g = p.prior_gaussian()
    r = solve_kalman_w2(g, p.meas, cross_moment=p.cross_moment)
    S = we.joint_second_moment(g, p.meas, cross_moment=p.cross_moment)
    K = we.kalman_gain(g, p.meas)
    kalman_obj = we.w2_squared_linear_map(np.eye(g.dim) - K @ p.meas.C, K, p.meas, S)
    assert r.objective < kalman_obj - 1e-3
    # and any perturbation of the program's map is worse (it is the minimizer)
    rng = np.random.default_rng(1)
    for _ in range(50):
        dG, dH = 1e-3 * rng.standard_normal(r.G.shape), 1e-3 * rng.standard_normal(r.H.shape)
        assert we.w2_squared_linear_map(r.G + dG, r.H + dH, p.meas, S) > r.objective


@pytest.mark.parametrize("solver", ["SCS", "OSQP"])
def test_other_installed_solvers_agree(solver):
    if solver not in cp.installed_solvers():
        pytest.skip(f"{solver} not installed")
    p = next(q for q in SINGLE if q.name == "kalman_2d_full")
    r = solve_kalman_w2(p.prior_gaussian(), p.meas, solver=solver)
    assert r.gain_error < 1e-5  # SCS is a first-order method: ~1e-8 seen, 1e-5 allowed


def test_solver_failure_raises_documented_error():
    p = next(q for q in SINGLE if q.name == "kalman_n10_m4")
    with pytest.raises(SolverFailedError, match="returned status 'user_limit'") as info:
        solve_kalman_w2(p.prior_gaussian(), p.meas, solver="OSQP", max_iter=1, rebuild=True)
    assert info.value.status == "user_limit"
    # an "inaccurate" optimum is a failure, not an answer (SCS after one iteration)
    with pytest.raises(SolverFailedError, match="optimal_inaccurate"):
        solve_kalman_w2(p.prior_gaussian(), p.meas, solver="SCS", max_iters=1, rebuild=True)
    with pytest.raises(SolverFailedError):
        solve_kalman_w2(p.prior_gaussian(), p.meas, solver="NO_SUCH_SOLVER")


def test_program_input_validation():
    g = we.Gaussian(np.zeros(2), np.eye(2))
    meas = we.LinearMeasurement(np.eye(2), np.eye(2))
    with pytest.raises(ValueError, match="cross_moment is inconsistent"):
        solve_kalman_w2(g, meas, estimate_cov=np.zeros((2, 2)), cross_moment=np.eye(2))
    with pytest.raises(ValueError, match="prior_mixture must be a GaussianMixture"):
        solve_gsf_bound(g, meas)
    assert isinstance(LinearMapW2Program(1, 1, 1).problem, cp.Problem)


@pytest.mark.parametrize("M,n,m", [(3, 2, 1), (4, 3, 2)])
def test_gsf_bound_per_component_equals_the_joint_program(M, n, m):
    """The bound is separable: the M one-component solves (what solve_gsf_bound runs) give the joint
    program's optimum and gains, to the solver's tolerance."""
    from wasserstein_est.linalg import psd_factor
    from wasserstein_est.programs.linear_map import LinearMapW2Program, solve_per_component

    rng = np.random.default_rng(M + n)
    C = rng.standard_normal((M, m, n))  # per-component sensors, as after a linearization
    S = np.stack([we.joint_second_moment(we.Gaussian(rng.standard_normal(n), random_spd(rng, n)),
                                         we.LinearMeasurement(C[i], random_spd(rng, m))) for i in range(M)])
    F = psd_factor(S)
    joint = LinearMapW2Program(M, n, m)
    joint.set_data(F, C)
    ref = joint.solve()
    split = solve_per_component(F, C)
    assert split["status"] == ref["status"] == "optimal"
    assert split["objective"] == pytest.approx(ref["objective"], rel=1e-9)
    np.testing.assert_allclose(split["H"], ref["H"], atol=1e-7)
    np.testing.assert_allclose(split["G"], ref["G"], atol=1e-7)


def test_the_shared_cached_program_is_safe_across_threads():
    # two threads solve different mixtures of one shape through the one cached (1, n, m) program: each
    # objective equals its own closed form (the GSF's posterior traces); unlocked, the threads overwrote each
    # other's parameters (wrong objectives or "Already mutably borrowed")
    import threading

    from wasserstein_est.programs.linear_map import solve_gsf_bound

    rng = np.random.default_rng(8)
    n, m, M = 3, 2, 4
    meas = we.LinearMeasurement(rng.normal(size=(m, n)), 0.5 * np.eye(m))
    mixes = [we.GaussianMixture(np.full(M, 1 / M), rng.normal(size=(M, n)),
                                [s * (np.eye(n) + 0.3 * np.diag(rng.uniform(size=n))) for _ in range(M)])
             for s in (1.0, 50.0)]
    refs = [float(np.trace(we.gsf_update(mx, meas, np.zeros(m)).covs, axis1=1, axis2=2).sum()) for mx in mixes]
    results, errors = [[], []], []

    def work(i):
        for _ in range(8):
            try:
                results[i].append(solve_gsf_bound(mixes[i], meas).objective)
            except Exception as exc:  # noqa: BLE001 - any exception is the failure under test
                errors.append(repr(exc))

    threads = [threading.Thread(target=work, args=(i,)) for i in (0, 1)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    for i in (0, 1):
        np.testing.assert_allclose(results[i], refs[i], rtol=1e-6)
