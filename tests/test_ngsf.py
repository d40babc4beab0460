"""nGSF (problem (costmod)) with CasADi: the analytic optimum, the trust region, the fallback."""

import casadi
import numpy as np
import pytest

import wasserstein_est as we
from wasserstein_est.programs import ngsf
from wasserstein_est.errors import NGSFFallbackWarning
from wasserstein_est.programs.ngsf import get_ngsf_solver, ngsf_analytic_optimum, ngsf_update
from wasserstein_est.suite.problems import load_suite
from strategies import random_mixture_arrays

SUITE = load_suite()


def _kalman_traces(problem):
    post = we.gsf_update(problem.prior, problem.meas, problem.y)
    return np.trace(post.covs, axis1=1, axis2=2)


@pytest.mark.parametrize("problem", SUITE, ids=[p.name for p in SUITE])
def test_ipopt_reaches_the_analytic_optimum_on_every_problem(problem):
    r = ngsf_update(problem.prior, problem.meas, problem.y)
    traces = _kalman_traces(problem)  # independent: GSF posterior covariances
    i_star = int(np.argmin(traces))
    assert r.success and not r.fallback, r.status
    # Ipopt stops at tol 1e-10 with the losing weights ~1e-7 above their bound 0
    assert r.objective == pytest.approx(traces[i_star], rel=1e-6)
    ties = traces <= traces[i_star] * (1 + 1e-9)  # equal covariances tie (mixture_far_measurement)
    assert r.weights[ties].sum() == pytest.approx(1.0, abs=1e-5)
    assert ngsf_analytic_optimum(problem.prior, problem.meas) == (pytest.approx(traces[i_star], rel=1e-12), i_star)
    if ties.sum() == 1:
        # the weight lands on that component's Kalman update: the posterior is (nearly) that Gaussian
        gsf_mean = we.gsf_update(problem.prior, problem.meas, problem.y).means[i_star]
        np.testing.assert_allclose(r.posterior.mean, gsf_mean, atol=1e-4 * (1 + np.abs(gsf_mean).max()))


@pytest.mark.parametrize("method", ["sqpmethod", "slsqp"])
@pytest.mark.parametrize("name", ["duffing_10_component", "mixture_n10_m4", "mixture_ill_conditioned", "kalman_2d_full"])
def test_other_nlp_methods_reach_the_analytic_optimum(method, name):
    problem = next(p for p in SUITE if p.name == name)
    r = ngsf_update(problem.prior, problem.meas, problem.y, method=method)
    assert r.success, r.status
    assert r.objective == pytest.approx(np.min(_kalman_traces(problem)), rel=1e-6)


@pytest.mark.slow
def test_sqpmethod_on_m100():
    problem = next(p for p in SUITE if p.name == "mixture_M100")
    r = ngsf_update(problem.prior, problem.meas, problem.y, method="sqpmethod")
    assert r.objective == pytest.approx(np.min(_kalman_traces(problem)), rel=1e-6)


def test_optimum_does_not_depend_on_the_measurement():
    problem = next(p for p in SUITE if p.name == "duffing_10_component")
    a = ngsf_update(problem.prior, problem.meas, problem.y)
    b = ngsf_update(problem.prior, problem.meas, problem.y + 5.0)
    assert np.argmax(a.weights) == np.argmax(b.weights)
    assert a.objective == pytest.approx(b.objective, rel=1e-6)


def test_trust_region_zero_reproduces_the_gsf():
    problem = next(p for p in SUITE if p.name == "duffing_10_component")
    r = ngsf_update(problem.prior, problem.meas, problem.y, trust_region=0.0)
    gsf = we.gsf_update(problem.prior, problem.meas, problem.y)
    assert r.success
    np.testing.assert_allclose(r.weights, gsf.weights, atol=1e-12)
    np.testing.assert_allclose(r.posterior.means, gsf.means, atol=1e-8)
    np.testing.assert_allclose(r.posterior.covs, gsf.covs, atol=1e-8)
    assert r.objective == pytest.approx(r.gsf_objective, rel=1e-9)


@pytest.mark.parametrize("rho", [0.05, 0.5, 2.0])
def test_trust_region_bounds_the_kl_and_interpolates(rho):
    problem = next(p for p in SUITE if p.name == "duffing_10_component")
    r = ngsf_update(problem.prior, problem.meas, problem.y, trust_region=rho)
    gsf = we.gsf_update(problem.prior, problem.meas, problem.y)
    w = r.weights
    kl = float(np.sum(np.where(w > 0, w * np.log(np.maximum(w, 1e-300) / gsf.weights), 0.0)))
    assert r.success
    assert kl <= rho * (1 + 1e-6) + 1e-9
    free = ngsf_update(problem.prior, problem.meas, problem.y)
    assert free.objective - 1e-9 <= r.objective <= r.gsf_objective + 1e-9


def test_failure_falls_back_to_gsf_with_status_and_warning():
    problem = next(p for p in SUITE if p.name == "duffing_10_component")
    with pytest.warns(NGSFFallbackWarning, match="Maximum_Iterations_Exceeded"):
        r = ngsf_update(problem.prior, problem.meas, problem.y, max_iter=1)
    gsf = we.gsf_update(problem.prior, problem.meas, problem.y)
    assert r.fallback and not r.success and r.status == "Maximum_Iterations_Exceeded"
    np.testing.assert_array_equal(r.posterior.weights, gsf.weights)
    assert np.all(np.isfinite(r.posterior.weights))


def test_a_crashing_solver_falls_back(monkeypatch):
    problem = next(p for p in SUITE if p.name == "kalman_2d_full")
    solver = get_ngsf_solver(1, 2, 2, "slsqp")

    def crash(*a, **k):
        raise ValueError("internal failure")

    monkeypatch.setattr(solver, "solve", crash)
    with pytest.warns(NGSFFallbackWarning, match="internal failure"):
        r = ngsf_update(problem.prior, problem.meas, problem.y, method="slsqp")
    assert r.fallback and r.status == "error: ValueError: internal failure"


def test_solver_is_built_once_and_reused(monkeypatch):
    rng = np.random.default_rng(9)
    mix = we.GaussianMixture(*random_mixture_arrays(rng, 7, 2))
    meas = we.LinearMeasurement(np.eye(2), 0.1 * np.eye(2))
    get_ngsf_solver.cache_clear()
    calls = []
    real = casadi.nlpsol
    monkeypatch.setattr(ngsf.ca, "nlpsol", lambda *a, **k: calls.append(a[0]) or real(*a, **k))
    for k in range(5):
        ngsf_update(mix, meas, rng.standard_normal(2))
    assert calls == ["ngsf_ipopt"]


def test_ngsf_input_validation():
    rng = np.random.default_rng(0)
    mix = we.GaussianMixture(*random_mixture_arrays(rng, 3, 2))
    meas = we.LinearMeasurement(np.eye(2), np.eye(2))
    with pytest.raises(ValueError, match="trust_region must be None or a finite rho >= 0"):
        ngsf_update(mix, meas, [0.0, 0.0], trust_region=-1.0)
    with pytest.raises(ValueError, match="trust_region must be None or a finite rho >= 0"):
        ngsf_update(mix, meas, [0.0, 0.0], trust_region="big")
    with pytest.raises(ValueError, match="method must be one of"):
        ngsf_update(mix, meas, [0.0, 0.0], method="newton")
    with pytest.raises(ValueError, match="solver was built for"):
        ngsf_update(mix, meas, [0.0, 0.0], solver=get_ngsf_solver(4, 2, 2))
    with pytest.raises(ValueError, match="y must have shape"):
        ngsf_update(mix, meas, [0.0])
