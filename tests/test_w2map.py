"""The map-level W2 estimator (w2map) against independent references: Kalman, GSF, grid Bayes, cvxpy."""

import numpy as np
import pytest
from scipy.special import logsumexp

import wasserstein_est as we
from wasserstein_est.updates.joint_sampling import sample_joint
from wasserstein_est.updates.w2map import gain_features, n_coefficients


def _mixture_1d():
    return we.GaussianMixture([0.3, 0.4, 0.3], [[-1.5], [0.2], [1.4]], [[[0.3]], [[0.2]], [[0.4]]])


def _mixture_2d():
    covs = np.array([[[0.5, 0.2], [0.2, 0.4]], [[0.3, -0.1], [-0.1, 0.6]], [[0.4, 0.0], [0.0, 0.3]]])
    return we.GaussianMixture([0.5, 0.3, 0.2], [[-1.0, 0.5], [1.0, -0.5], [0.3, 1.5]], covs)


def _gsf_means(prior, meas, Y, linearization="unscented"):
    return np.array([p.mean for p in we.gsf_update_batch(prior, meas, Y, linearization=linearization)])


def test_affine_class_reproduces_the_kalman_gain_within_sampling_error():
    prior = we.Gaussian([0.5, -1.0], [[1.0, 0.3], [0.3, 0.8]])
    meas = we.LinearMeasurement([[1.0, 0.5]], [[0.2]])
    N = 20000
    fit = we.fit_w2_map(prior, meas, map_class="affine", n_samples=N, holdout=0.0, rng=0)
    K = we.kalman_gain(prior, meas)
    post = we.kalman_update(prior, meas, [0.0])
    S = (meas.C @ prior.cov @ meas.C.T + meas.R).item()
    # OLS: se(B_k) = sqrt(P+_kk / (N S)); 5 standard errors
    se = np.sqrt(np.diag(post.cov) / (N * S))
    np.testing.assert_array_less(np.abs(fit.gains[0][:, 0] - K[:, 0]), 5 * se)
    # the estimate at y = C m +- 1.5 sqrt(S): se of the fitted mean sqrt(P+_kk (1 + z^2) / N)
    for z in (-1.5, 1.5):
        y = meas.C @ prior.mean + z * np.sqrt(S)
        ref = we.kalman_update(prior, meas, y).mean
        np.testing.assert_array_less(np.abs(fit(y) - ref), 5 * np.sqrt(np.diag(post.cov) * (1 + z**2) / N))
    # training MSE vs the Kalman posterior variance tr P+: relative se of a mean of chi-square-like terms ~ sqrt(2/N)
    assert fit.train_mse == pytest.approx(np.trace(post.cov), rel=5 * np.sqrt(2 / N))


@pytest.mark.parametrize("map_class", ["gsf", pytest.param("joint", marks=pytest.mark.slow)])
def test_linear_sensor_mixture_prior_matches_the_gsf_within_sampling_error(map_class):
    prior = _mixture_2d()
    meas = we.LinearMeasurement([[1.0, 0.3]], [[0.1]])
    N = 6000 if map_class == "joint" else 20000
    fit = we.fit_w2_map(prior, meas, map_class=map_class, n_samples=N, rng=1)
    _, Y = sample_joint(prior, meas, 300, rng=2)
    d2 = np.mean(np.sum((fit(Y) - _gsf_means(prior, meas, Y)) ** 2, axis=1))
    # least squares with p coefficients per coordinate: E||T - T*||^2 ~ (p / N_train) * Bayes MSE;
    # the held-out MSE estimates the Bayes MSE (here the GSF is exact); tolerance 4x
    p = n_coefficients(map_class, prior.n_components, 1)
    assert d2 < 4 * p / fit.n_train * fit.holdout_mse
    if map_class == "joint":
        assert fit.objective <= fit.warm_start_objective


def test_cvxpy_program_gives_the_lstsq_coefficients():
    prior, meas = _mixture_2d(), we.LinearMeasurement([[1.0, 0.3]], [[0.1]])
    X, Y = sample_joint(prior, meas, 1500, rng=3)
    for ridge in (0.0, 1e-3):
        a = we.fit_w2_map(prior, meas, samples=(X, Y), ridge=ridge)
        b = we.fit_w2_map(prior, meas, samples=(X, Y), ridge=ridge, solver="cvxpy")
        assert b.status == "cvxpy: optimal"
        # Clarabel's default tolerances 1e-8 on an O(1) objective: coefficients to ~1e-5
        np.testing.assert_allclose(b.gains, a.gains, atol=1e-5 * np.max(np.abs(a.gains)))
        np.testing.assert_allclose(b.offsets, a.offsets, atol=1e-5 * np.max(np.abs(a.offsets)))


def _grid_bayes_1d(prior, g, R, Y, grid):
    logp = prior.logpdf(grid[:, None])  # (G,)
    ll = -0.5 * (Y[:, None] - g(grid)[None]) ** 2 / R
    lw = ll + logp[None]
    w = np.exp(lw - logsumexp(lw, axis=1, keepdims=True))
    return w @ grid


def _paired_below(e_map, e_ref, k=3.0):
    d = e_map - e_ref
    return d.mean() + k * d.std(ddof=1) / np.sqrt(d.size) < 0


def test_cubic_sensor_1d_beats_both_gsf_and_approaches_grid_bayes():
    prior, R = _mixture_1d(), 0.1
    meas = we.NonlinearMeasurement(lambda x: x[0] ** 3, [[R]], 1)
    fit = we.fit_w2_map(prior, meas, n_samples=20000, rng=4)
    X, Y = sample_joint(prior, meas, 4000, rng=5)
    e_map = (X[:, 0] - fit(Y)[:, 0]) ** 2
    bayes = _grid_bayes_1d(prior, lambda x: x**3, R, Y[:, 0], np.linspace(-5, 5, 4001))
    for lin in ("unscented", "first-order"):
        e_gsf = (X[:, 0] - _gsf_means(prior, meas, Y, lin)[:, 0]) ** 2
        assert _paired_below(e_map, e_gsf)  # lower MSE by more than 3 paired standard errors
        # and closer to the exact posterior mean than the GSF
        assert np.mean((fit(Y)[:, 0] - bayes) ** 2) < np.mean((_gsf_means(prior, meas, Y, lin)[:, 0] - bayes) ** 2)
    # the map cannot beat Bayes beyond sampling error
    e_bayes = (X[:, 0] - bayes) ** 2
    assert not _paired_below(e_map, e_bayes)


def test_cubic_sensor_2d_on_the_duffing_prior_beats_both_gsf():
    prior = we.load_problem(_duffing_path()).prior
    meas = we.NonlinearMeasurement(lambda x: x[0] ** 3, [[0.1]], 2)
    fit = we.fit_w2_map(prior, meas, n_samples=20000, rng=6)
    X, Y = sample_joint(prior, meas, 5000, rng=7)
    e_map = np.sum((X - fit(Y)) ** 2, axis=1)
    for lin in ("unscented", "first-order"):
        assert _paired_below(e_map, np.sum((X - _gsf_means(prior, meas, Y, lin)) ** 2, axis=1))


def _duffing_path():
    from pathlib import Path

    return Path(__file__).parent.parent / "problems" / "duffing_10_component.json"


def test_update_result_and_evidence_against_the_gsf():
    prior, meas = _mixture_2d(), we.LinearMeasurement([[1.0, 0.3]], [[0.1]])
    y = [0.4]
    res = we.w2map_update(prior, meas, y, n_samples=20000, rng=8)
    step = we.gsf_step(prior, meas, y)
    assert res.estimate.shape == (2,) and res.particles.shape == (20000, 2)
    assert isinstance(res.posterior, we.GaussianMixture) and res.posterior.n_components == 3
    np.testing.assert_allclose(res.estimate, res.map(y))
    # transported particles have mean T(y*) exactly up to the mean residual of the fit
    assert np.linalg.norm(res.particles.mean(axis=0) - res.estimate) < 0.05
    # Monte Carlo log-evidence: relative se of a mean of likelihoods, a few per cent at N = 2e4
    assert res.log_likelihood == pytest.approx(step.log_likelihood, abs=0.05)
    # the refitted posterior's mean is the particles' mean (EM preserves the sample mean)
    np.testing.assert_allclose(res.posterior.mean, res.particles.mean(axis=0), atol=1e-3)


def test_gsf_class_features_reproduce_the_gsf_map_exactly():
    # independent construction: the GSF's own map a_i = x_i - H_i C x_i, B_i = H_i lies in the class
    prior, meas = _mixture_2d(), we.LinearMeasurement([[1.0, 0.3]], [[0.1]])
    _, Y = sample_joint(prior, meas, 50, rng=9)
    fit = we.fit_w2_map(prior, meas, n_samples=2000, rng=9)
    W = fit.weights(Y)
    step = [we.gsf_step(prior, meas, y) for y in Y]
    np.testing.assert_allclose(W, [s.posterior.weights for s in step], atol=1e-12)
    assert gain_features(W, Y).shape == (50, 3 * 2)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"map_class": "kernel"}, "map_class must be one of gsf, affine, joint"),
        ({"n_samples": 10}, "n_samples = 10 leaves 8 training samples for 6 coefficients"),
        ({"n_samples": 2.5}, "n_samples must be None or a positive integer"),
        ({"holdout": 1.0}, r"holdout must be a fraction in \[0, 1\)"),
        ({"ridge": -1.0}, "ridge must be a finite number >= 0"),
        ({"solver": "scs"}, "solver must be one of lstsq, cvxpy"),
        ({"map_class": "joint", "solver": "cvxpy"}, "solver='cvxpy' fits the convex classes"),
        ({"noise": we.GaussianMixture([1.0], [[0.0, 0.0]], np.eye(2)[None])}, "noise has dimension 2 but the measurement has 1"),
    ],
)
def test_bad_options_raise(kwargs, match):
    prior, meas = _mixture_2d(), we.LinearMeasurement([[1.0, 0.3]], [[0.1]])
    with pytest.raises(ValueError, match=match):
        we.fit_w2_map(prior, meas, **kwargs)


def test_bad_update_inputs_raise():
    prior, meas = _mixture_2d(), we.LinearMeasurement([[1.0, 0.3]], [[0.1]])
    with pytest.raises(ValueError, match=r"y must have shape \(1,\)"):
        we.w2map_update(prior, meas, [0.1, 0.2], n_samples=2000)
    with pytest.raises(ValueError, match="n_components must be None or a positive integer"):
        we.w2map_update(prior, meas, [0.1], n_samples=2000, n_components=0)
    with pytest.raises(ValueError, match="prior must be a Gaussian or GaussianMixture"):
        we.w2map_update("prior", meas, [0.1])
    fit = we.fit_w2_map(prior, meas, n_samples=2000, rng=0)
    with pytest.raises(ValueError, match=r"y must have shape \(1,\) or \(T, 1\)"):
        fit(np.zeros((3, 2)))


def test_mixture_noise_samples_and_weights():
    # y = C x + n, n ~ 0.9 N(0, 0.1) + 0.1 N(0, 2): the sample variance of y - C x is the mixture's
    prior, meas = _mixture_2d(), we.LinearMeasurement([[1.0, 0.3]], [[0.0]])
    noise = we.GaussianMixture([0.9, 0.1], [[0.0], [0.0]], [[[0.1]], [[2.0]]])
    X, Y = sample_joint(prior, meas, 40000, noise=noise, rng=10)
    v = np.var(Y[:, 0] - X @ meas.C[0])
    assert v == pytest.approx(0.29, rel=5 * np.sqrt(2 / 40000) * 3)  # heavy tail: kurtosis inflates the se
    fit = we.fit_w2_map(prior, meas, noise=noise, n_samples=20000, rng=11)
    # the weights are the exact Bayes weights of the mixture-noise update
    y = np.array([0.7])
    ref = we.mixture_noise_update(prior, meas, noise, y).exact_posterior.weights.reshape(3, 2).sum(axis=1)
    np.testing.assert_allclose(fit.weights(y[None])[0], ref, atol=1e-10)


def test_range_sensor_2d_is_not_worse_than_the_gsf():
    # Measured: on the Duffing prior the range sensor's GSF is already near the best of its class;
    # the fitted map ties it (2.836 vs 2.839 at N = 1e5), it does not beat it.  Not worse beyond 3 paired se.
    prior = we.load_problem(_duffing_path()).prior
    meas = we.NonlinearMeasurement(lambda x: np.sqrt(x[0] ** 2 + x[1] ** 2), [[0.1]], 2)
    fit = we.fit_w2_map(prior, meas, n_samples=60000, rng=12)
    X, Y = sample_joint(prior, meas, 5000, rng=13)
    d = np.sum((X - fit(Y)) ** 2, axis=1) - np.sum((X - _gsf_means(prior, meas, Y)) ** 2, axis=1)
    assert d.mean() < 3 * d.std(ddof=1) / np.sqrt(d.size)


def test_joint_fit_falls_back_to_the_gsf_class_when_ipopt_fails(monkeypatch):
    from wasserstein_est.programs import w2map_programs

    class Broken:
        def solve(self, *args):
            raise RuntimeError("simulated Ipopt crash")

    monkeypatch.setattr(w2map_programs, "get_joint_solver", lambda *a: Broken())
    prior, meas = _mixture_2d(), we.LinearMeasurement([[1.0, 0.3]], [[0.1]])
    X, Y = sample_joint(prior, meas, 3000, rng=14)
    with pytest.warns(we.W2MapFallbackWarning, match="Ipopt failed with status 'error: RuntimeError"):
        fit = we.fit_w2_map(prior, meas, map_class="joint", samples=(X, Y))
    ref = we.fit_w2_map(prior, meas, map_class="gsf", samples=(X, Y))
    assert fit.fallback and fit.status.startswith("fallback to gsf class: error")
    np.testing.assert_allclose(fit(Y[:20]), ref(Y[:20]), rtol=1e-12, atol=1e-12)
    # a scalar y is accepted for m = 1 and gives one estimate
    assert fit(0.3).shape == (2,)
