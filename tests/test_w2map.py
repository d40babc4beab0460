"""The map-level W2 estimator (w2map) against independent references: Kalman, GSF, grid Bayes, cvxpy."""

import numpy as np
import pytest
from scipy.special import logsumexp

import wasserstein_est as we
from wasserstein_est.updates.joint_sampling import sample_joint
from wasserstein_est.updates.w2map import n_coefficients
from wasserstein_est.updates.w2map_features import gain_features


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
    # the training MSE estimates the Bayes MSE (here the GSF is exact); tolerance 4x (the ridge toward
    # the GSF map, which is exact here, only shrinks the gap)
    p = n_coefficients(map_class, prior.n_components, 1)
    assert d2 < 4 * p / fit.n_train * fit.train_mse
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
    assert isinstance(res.posterior, we.Gaussian) and not res.gsf_fallback
    np.testing.assert_allclose(res.estimate, res.map(y))
    np.testing.assert_allclose(res.posterior.mean, res.estimate)
    np.testing.assert_allclose(res.posterior.cov, res.map.covariance(y))
    # transported particles have mean T(y*) up to sampling (the whitened residuals average ~0): se ~ sd / sqrt(N)
    sd = np.sqrt(np.diag(step.posterior.cov))
    assert np.all(np.abs(res.particles.mean(axis=0) - res.estimate) < 5 * sd / np.sqrt(20000) + 0.01)
    # Monte Carlo log-evidence: relative se of a mean of likelihoods, a few per cent at N = 2e4
    assert res.log_likelihood == pytest.approx(step.log_likelihood, abs=0.05)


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
        ({"n_samples": 10}, "n_samples = 10 leaves 10 training samples for 6 coefficients"),
        ({"n_samples": 10, "holdout": 0.2}, "n_samples = 10 leaves 8 training samples for 6 coefficients"),
        ({"n_samples": 2.5}, "n_samples must be None or a positive integer"),
        ({"holdout": 1.0}, r"holdout must be a fraction in \[0, 1\)"),
        ({"ridge": -1.0}, r"ridge must be 'cv' or a number >= 0 \(inf: the GSF map\); got -1.0"),
        ({"ridge": "auto"}, "ridge must be 'cv' or a number >= 0"),
        ({"degree": 3}, "degree must be 1 or 2; got 3"),
        ({"map_class": "joint", "degree": 2}, "map_class='joint' fits degree-1 gains only"),
        ({"cov_floor": 0.0}, r"cov_floor must be a number in \(0, 1\]; got 0.0"),
        ({"solver": "cvxpy", "ridge": np.inf}, "solver='cvxpy' needs a finite ridge"),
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
    with pytest.raises(ValueError, match="clip must be None or a positive number; got -1"):
        we.w2map_update(prior, meas, [0.1], n_samples=2000, clip=-1)
    with pytest.raises(ValueError, match="particles must hold at least 2 draws; got 1"):
        we.w2map_update(prior, meas, [0.1], n_samples=2000, particles=np.zeros((1, 2)))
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


def _cubic_duffing():
    return we.load_problem(_duffing_path()).prior, we.NonlinearMeasurement(lambda x: x[0] ** 3, [[0.1]], 2)


def _quadrature_posterior(prior, y, R, grid):
    """Exact posterior mean and covariance of x = (x1, x2) under y = x1^3 + v by 1-D quadrature over x1.

    Per component, x2 | x1 is Gaussian (mean linear in x1), so only x1 needs a grid.
    """
    lam, mu, P = prior.weights, prior.means, prior.covs
    s1 = P[:, 0, 0]
    lw = (np.log(lam)[:, None] - 0.5 * (grid[None] - mu[:, :1]) ** 2 / s1[:, None]
          - 0.5 * np.log(2 * np.pi * s1)[:, None] - 0.5 * (y - grid[None] ** 3) ** 2 / R)
    w = np.exp(lw - logsumexp(lw))
    m2 = mu[:, 1:2] + (P[:, 1, 0] / s1)[:, None] * (grid[None] - mu[:, :1])
    v2 = (P[:, 1, 1] - P[:, 1, 0] ** 2 / s1)[:, None]
    e1, e2 = np.sum(w * grid[None]), np.sum(w * m2)
    c11 = np.sum(w * grid[None] ** 2) - e1**2
    c22 = np.sum(w * (v2 + m2**2)) - e2**2
    c12 = np.sum(w * grid[None] * m2) - e1 * e2
    return np.array([e1, e2]), np.array([[c11, c12], [c12, c22]])


def test_conditional_covariance_against_a_quadrature_posterior():
    prior, meas = _cubic_duffing()
    fit = we.fit_w2_map(prior, meas, n_samples=20000, rng=3)
    grid = np.linspace(-7.0, 7.0, 140001)  # spacing 1e-4, 270 points per posterior sd at y = 8
    sds = {}
    for y in (-3.0, 0.0, 1.0, 3.0):
        _, V = _quadrature_posterior(prior, y, 0.1, grid)
        ratio = np.sqrt(np.diag(fit.covariance([y])) / np.diag(V))
        sds[y] = np.sqrt(V[0, 0])
        # k = 142 neighbours: relative se of an sd ~ 1/sqrt(2k) = 6 %; plus the bias of a window in y;
        # measured 0.88 to 1.19: tolerance 25 %
        np.testing.assert_array_less(np.abs(ratio - 1.0), 0.25)
    # the exact posterior's position sd falls 8.4x from y = 0 to y = 3; the map's follows
    # (the pooled-residual posterior of earlier code had the same sd at every y)
    assert sds[0.0] / sds[3.0] > 8
    assert np.sqrt(fit.covariance([0.0])[0, 0] / fit.covariance([3.0])[0, 0]) > 6
    # the transported particles carry that spread: sd(x1) at y = 3 within 25 % of the quadrature's
    res = we.w2map_update(prior, meas, [3.0], n_samples=20000, rng=4)
    assert np.std(res.particles[:, 0]) == pytest.approx(sds[3.0], rel=0.25)
    assert res.n_clipped < 0.01 * res.particles.shape[0]


def test_outside_the_support_the_map_is_the_gsf_update():
    prior, meas = _cubic_duffing()
    fit = we.fit_w2_map(prior, meas, n_samples=4000, rng=5)
    low, high = fit.support
    for y in (high + 0.5, low - 3.0, 10 * high):
        assert fit.outside_support(y)[0]
        ref = we.gsf_update(prior, meas, y)
        np.testing.assert_allclose(fit(y), ref.mean, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(fit.covariance(y), ref.cov, rtol=1e-10, atol=1e-14)
    inside = np.array([0.5 * (low + high)])
    assert not fit.outside_support(inside)[0]
    assert np.linalg.norm(fit(inside) - we.gsf_update(prior, meas, inside).mean) > 1e-3  # the fitted map there
    res = we.w2map_update(prior, meas, 10 * high, n_samples=4000, rng=6)
    assert res.gsf_fallback
    np.testing.assert_allclose(res.estimate, we.gsf_update(prior, meas, 10 * high).mean, rtol=1e-10)
    # particles whose simulated y is far outside (x1 = 10: y = 1000) are counted
    far = np.tile([10.0, 0.0], (50, 1))
    res = we.w2map_update(prior, meas, [0.3], n_samples=4000, rng=6, particles=far)
    assert res.n_particle_fallbacks == 50 and not res.gsf_fallback


@pytest.mark.parametrize("degree", [1, 2])
def test_infinite_ridge_is_the_gsf_map(degree):
    prior, meas = _cubic_duffing()
    fit = we.fit_w2_map(prior, meas, n_samples=3000, ridge=np.inf, degree=degree, rng=7)
    _, Y = sample_joint(prior, meas, 200, rng=8)
    Y = Y[~fit.outside_support(Y)]
    np.testing.assert_allclose(fit(Y), _gsf_means(prior, meas, Y), rtol=1e-9, atol=1e-9)


def test_generalization_mse_against_a_fresh_test_mse():
    prior, meas = _cubic_duffing()
    X, Y = sample_joint(prior, meas, 20000, rng=10)
    gsf = np.sum((X - _gsf_means(prior, meas, Y)) ** 2, axis=1)
    for seed in (0, 1, 2):
        fit = we.fit_w2_map(prior, meas, rng=seed)  # the defaults: ridge by CV, N by the learning curve
        e = np.sum((X - fit(Y)) ** 2, axis=1)
        # relative se of the 20k-draw test MSE ~1.5 %, of the 5-fold CV at N = 4000 ~3 %;
        # measured over 30 seeds: gen / test in [0.91, 1.08]; tolerance 15 %
        assert fit.generalization_mse == pytest.approx(e.mean(), rel=0.15)
        assert _paired_below(e, gsf)  # and below the GSF by more than 3 paired standard errors


def test_affine_transport_on_a_linear_gaussian_model_is_the_kalman_posterior():
    prior = we.Gaussian([0.5, -1.0], [[1.0, 0.3], [0.3, 0.8]])
    meas = we.LinearMeasurement([[1.0, 0.5]], [[0.2]])
    y = [0.7]
    ref = we.kalman_update(prior, meas, y)
    res = we.w2map_update(prior, meas, y, map_class="affine", n_samples=20000, rng=11)
    k = res.map.residuals.k
    # Sigma(y*) is a mean of k outer products: relative se of a variance sqrt(2/k) (12 % at k = 142): 4 se
    np.testing.assert_array_less(np.abs(np.diag(res.posterior.cov) / np.diag(ref.cov) - 1), 4 * np.sqrt(2 / k))
    # the particles: mean and covariance of the transported draws within sampling error of the Kalman posterior
    sd = np.sqrt(np.diag(ref.cov))
    np.testing.assert_array_less(np.abs(res.particles.mean(axis=0) - ref.mean), 5 * sd / np.sqrt(20000) + 0.02 * sd)
    np.testing.assert_array_less(np.abs(np.diag(np.cov(res.particles.T)) / np.diag(ref.cov) - 1), 4 * np.sqrt(2 / k))


def test_cross_validation_chooses_a_ridge_from_the_grid_and_records_it():
    from wasserstein_est.updates import w2map as w2map_mod

    prior, meas = _cubic_duffing()
    fit = we.fit_w2_map(prior, meas, rng=12)
    assert fit.ridge in w2map_mod.RIDGES
    assert fit.n_train >= w2map_mod.default_n_samples("gsf", prior.n_components, 1)
    assert fit.n_train <= w2map_mod.MAX_GROWTH * w2map_mod.default_n_samples("gsf", prior.n_components, 1)
    fixed = we.fit_w2_map(prior, meas, rng=12, n_samples=3000, ridge=1e-3)
    assert fixed.ridge == 1e-3 and fixed.n_train == 3000 and fixed.generalization_mse > 0


def test_learning_curve_grows_n_until_the_excess_is_small(monkeypatch):
    from wasserstein_est.updates import w2map
    # a cubic sensor (on a linear one the CV picks the GSF map, ridge inf, and there is no excess at all)
    prior, meas = _mixture_1d(), we.NonlinearMeasurement(lambda x: x[0] ** 3, [[0.1]], 1)
    base = w2map.default_n_samples("gsf", 3, 1)
    # measured: from the default 1200 the estimated excess (heavy-tailed residuals) is above 1 % until N = 4800;
    # with a zero tolerance N doubles up to the cap
    fit = we.fit_w2_map(prior, meas, rng=13)
    assert base < fit.n_train <= w2map.MAX_GROWTH * base
    excess = (fit.generalization_mse - fit.train_mse) / (1 + w2map.N_FOLDS / (w2map.N_FOLDS - 1))
    assert excess <= w2map.EXCESS_TOL * fit.generalization_mse * 1.5  # where it stopped (final-fit train MSE)
    monkeypatch.setattr(w2map, "EXCESS_TOL", 0.0)
    monkeypatch.setattr(w2map, "MAX_GROWTH", 4)
    fit = we.fit_w2_map(prior, meas, rng=13, holdout=0.2)
    assert fit.n_train >= 4 * base - round(0.2 * base) and fit.n_holdout == round(0.2 * base)
    assert fit.holdout_mse > 0 and fit.ridge < np.inf
