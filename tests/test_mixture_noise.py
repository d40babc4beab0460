"""Mixture noise (against grid Bayes), mixture reduction, and the mixture-Wasserstein distance."""

import numpy as np
import ot
import pytest
from scipy.special import logsumexp
from scipy.stats import norm

import wasserstein_est as we
from wasserstein_est.updates.mixture_noise import mixture_noise_update
from wasserstein_est.programs.mixture_w2 import w2_mixture
from wasserstein_est.updates.reduction import reduce_mixture
from strategies import random_mixture_arrays

NOISE_1D = we.GaussianMixture([0.9, 0.1], [[0.0], [0.5]], [[[0.1]], [[2.0]]])


def _grid_moments(log_post, pts, log_dv):
    p = np.exp(log_post - logsumexp(log_post))
    mean = p @ pts
    d = pts - mean
    return mean, (p[:, None] * d).T @ d, logsumexp(log_post) + log_dv


def test_mixture_noise_equals_bayes_on_a_1d_grid():
    prior = we.GaussianMixture([0.3, 0.7], [[-1.0], [1.5]], [[[0.5]], [[0.8]]])
    meas = we.LinearMeasurement([[1.0]], [[0.05]])
    y = 2.7
    step = mixture_noise_update(prior, meas, NOISE_1D, [y])
    assert step.posterior.n_components == 4
    x = np.linspace(-12, 14, 52001)
    log_prior = prior.logpdf(x[:, None])
    lik = np.log(0.9 * norm.pdf(y - x, 0.0, np.sqrt(0.15)) + 0.1 * norm.pdf(y - x, 0.5, np.sqrt(2.05)))
    mean, cov, log_ev = _grid_moments(log_prior + lik, x[:, None], np.log(x[1] - x[0]))
    np.testing.assert_allclose(step.posterior.mean, mean, atol=1e-8)
    np.testing.assert_allclose(step.posterior.cov, cov, atol=1e-8)
    assert step.log_likelihood == pytest.approx(log_ev, abs=1e-8)


def test_mixture_noise_equals_bayes_on_a_2d_grid():
    rng = np.random.default_rng(0)
    prior = we.GaussianMixture(*random_mixture_arrays(rng, 3, 2, spread=1.0))
    meas = we.LinearMeasurement([[1.0, 0.5]], [[0.0]])  # all noise in the mixture
    noise = we.GaussianMixture([0.8, 0.2], [[0.0], [0.0]], [[[0.1]], [[3.0]]])
    y = 1.1
    step = mixture_noise_update(prior, meas, noise, [y])
    g = np.linspace(-9, 9, 601)
    X1, X2 = np.meshgrid(g, g, indexing="ij")
    pts = np.stack([X1.ravel(), X2.ravel()], axis=1)
    r = y - pts @ meas.C[0]
    lik = np.log(0.8 * norm.pdf(r, 0, np.sqrt(0.1)) + 0.2 * norm.pdf(r, 0, np.sqrt(3.0)))
    mean, cov, log_ev = _grid_moments(prior.logpdf(pts) + lik, pts, 2 * np.log(g[1] - g[0]))
    np.testing.assert_allclose(step.posterior.mean, mean, atol=1e-6)
    np.testing.assert_allclose(step.posterior.cov, cov, atol=1e-6)
    assert step.log_likelihood == pytest.approx(log_ev, abs=1e-6)


def test_reduction_preserves_the_first_two_moments_and_reports_its_cost():
    rng = np.random.default_rng(1)
    mix = we.GaussianMixture(*random_mixture_arrays(rng, 20, 2))
    red = reduce_mixture(mix, 10)
    assert red.mixture.n_components == 10 and red.n_merged == 10
    np.testing.assert_allclose(red.mixture.mean, mix.mean, atol=1e-12)
    np.testing.assert_allclose(red.mixture.cov, mix.cov, atol=1e-11)
    assert red.w2_cost > 0
    assert reduce_mixture(mix, 1).mixture.cov == pytest.approx(mix.cov, abs=1e-11)
    same = reduce_mixture(mix, 20)
    assert same.n_merged == 0 and same.w2_cost == pytest.approx(0.0, abs=1e-6)


def test_mixture_noise_update_caps_components():
    prior = we.GaussianMixture(*random_mixture_arrays(np.random.default_rng(2), 10, 2))
    noise = we.GaussianMixture([0.9, 0.1], np.zeros((2, 2)), np.stack([0.1 * np.eye(2), 2 * np.eye(2)]))
    step = mixture_noise_update(prior, we.LinearMeasurement(np.eye(2), np.zeros((2, 2))), noise, [0.3, 0.3],
                                max_components=10)
    assert step.exact_posterior.n_components == 20 and step.posterior.n_components == 10
    assert step.reduction_w2 == pytest.approx(w2_mixture(step.exact_posterior, step.posterior), rel=1e-9)
    np.testing.assert_allclose(step.posterior.mean, step.exact_posterior.mean, atol=1e-12)


def test_w2_mixture_matches_pot_and_its_properties():
    rng = np.random.default_rng(3)
    a = we.GaussianMixture(*random_mixture_arrays(rng, 6, 2))
    b = we.GaussianMixture(*random_mixture_arrays(rng, 4, 2))
    ref = ot.gmm.gmm_ot_loss(a.means, b.means, a.covs, b.covs, a.weights, b.weights)
    assert w2_mixture(a, b) ** 2 == pytest.approx(ref, rel=1e-6)  # Clarabel's LP tolerance ~1e-8 on the gap
    assert w2_mixture(a, a) == pytest.approx(0.0, abs=1e-5)  # sqrt of an LP optimum solved to ~1e-11
    assert w2_mixture(b, a) == pytest.approx(w2_mixture(a, b), rel=1e-6)
    g1, g2 = we.Gaussian([0.0, 1.0], np.eye(2)), we.Gaussian([1.0, 0.0], np.diag([2.0, 0.5]))
    single = lambda g: we.GaussianMixture([1.0], g.mean[None], g.cov[None])  # noqa: E731
    assert w2_mixture(single(g1), single(g2)) == pytest.approx(we.w2_gaussian(g1, g2), rel=1e-12)


def test_w2_mixture_upper_bounds_the_true_w2():
    # 1-D: the true W2 from quantile functions, to quadrature accuracy
    a = we.GaussianMixture([0.5, 0.5], [[-1.0], [1.0]], [[[1.0]], [[1.0]]])
    b = we.GaussianMixture([1.0], [[0.0]], [[[2.0]]])
    u = (np.arange(200000) + 0.5) / 200000
    from scipy.optimize import brentq

    cdf_a = lambda x: 0.5 * norm.cdf(x, -1, 1) + 0.5 * norm.cdf(x, 1, 1)  # noqa: E731
    qa = np.array([brentq(lambda x: cdf_a(x) - p, -20, 20) for p in u[::100]])
    qb = norm.ppf(u[::100], 0, np.sqrt(2.0))
    true_w2 = np.sqrt(np.mean((qa - qb) ** 2))
    mw2 = w2_mixture(a, b)
    assert mw2 == pytest.approx(np.sqrt(1.0 + (1.0 - np.sqrt(2.0)) ** 2), rel=1e-12)
    assert true_w2 < mw2 - 0.5  # the restriction to component couplings costs a lot here
    # 2-D: exact OT between samples (POT emd2) stays below MW2
    rng = np.random.default_rng(4)
    A = we.GaussianMixture(*random_mixture_arrays(rng, 3, 2, spread=2.0))
    B = we.GaussianMixture(*random_mixture_arrays(rng, 3, 2, spread=2.0))
    xa, xb = A.sample(1500, rng), B.sample(1500, rng)
    emp = np.sqrt(ot.emd2(np.full(1500, 1 / 1500), np.full(1500, 1 / 1500), ot.dist(xa, xb), numItermax=10**6))
    assert emp <= w2_mixture(A, B) * 1.05  # finite-sample W2 is biased upward; 5% margin at n = 1500


def test_mixture_noise_and_reduction_validation():
    prior = we.GaussianMixture([1.0], np.zeros((1, 2)), np.eye(2)[None])
    meas = we.LinearMeasurement(np.eye(2), np.eye(2))
    with pytest.raises(ValueError, match="noise has dimension 1 but the measurement has 2"):
        mixture_noise_update(prior, meas, NOISE_1D, [0.0, 0.0])
    with pytest.raises(ValueError, match="noise must be a GaussianMixture"):
        mixture_noise_update(prior, meas, we.Gaussian(np.zeros(2), np.eye(2)), [0.0, 0.0])
    with pytest.raises(ValueError, match="max_components must be a positive integer"):
        reduce_mixture(prior, 0)
    with pytest.raises(ValueError, match="removes every component"):
        reduce_mixture(we.GaussianMixture([0.5, 0.5], np.zeros((2, 2)), np.stack([np.eye(2)] * 2)), 1, prune_below=0.9)
    with pytest.raises(ValueError, match="a and b must have the same dimension"):
        w2_mixture(prior, NOISE_1D)


def test_reduction_keeps_its_result_when_the_cost_lp_fails(monkeypatch):
    from wasserstein_est.updates import reduction
    from wasserstein_est.errors import SolverFailedError

    def failing(a, b):
        raise SolverFailedError("transport LP: status 'optimal_inaccurate'", "optimal_inaccurate")

    from wasserstein_est.programs import mixture_w2

    monkeypatch.setattr(mixture_w2, "w2_mixture", failing)
    mix = we.GaussianMixture(*random_mixture_arrays(np.random.default_rng(7), 6, 2))
    red = reduce_mixture(mix, 3)
    assert red.mixture.n_components == 3 and red.w2_cost is None and red.cost_status == "optimal_inaccurate"
