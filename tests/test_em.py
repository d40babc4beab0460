"""The batched NumPy EM of fit_mixture against scikit-learn's GaussianMixture (the reference).

Tolerances: both run the same algorithm from the same start (scikit-learn's own
k-means), so they differ by the round-off of a different order of operations,
carried through ~10 EM iterations; on the Duffing experiment's clouds the
largest differences measured were 2e-14 (lower bound), 6e-14 (weights) and
2e-14 (means, covariances).  The tests allow 1e-10 (relative), four orders above
that and far below any change of algorithm (a different start or one iteration
more moves the lower bound by ~1e-4 = tol and the parameters by ~1e-3).
"""

from __future__ import annotations

import numpy as np
import pytest
from sklearn.mixture import GaussianMixture as SkGaussianMixture

from wasserstein_est import GaussianMixture
from wasserstein_est.filtering import prediction
from wasserstein_est.errors import SolverFailedError
from wasserstein_est.experiments.duffing.experiment import DuffingConfig, run_trial
from wasserstein_est.filtering.prediction import em_fit, fit_mixture, predict_monte_carlo

RTOL = 1e-10  # see the module docstring


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """BLAS and OpenMP on one thread, as in the Duffing trial (threads spin-waiting on a loaded machine
    made each scikit-learn fit ~10x slower)."""
    import scipy.linalg  # noqa: F401  -- load the BLAS/OpenMP libraries first: only loaded ones are limited
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1):
        yield


def _sklearn(X, M, seed, **options):
    import warnings

    from sklearn.exceptions import ConvergenceWarning

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        return SkGaussianMixture(M, covariance_type="full", random_state=seed, **options).fit(X)


def _assert_same_fit(fit, gmm):
    assert fit.n_iter == gmm.n_iter_ and fit.converged == gmm.converged_
    np.testing.assert_allclose(fit.lower_bound, gmm.lower_bound_, rtol=RTOL, atol=RTOL)
    np.testing.assert_allclose(fit.mixture.weights, gmm.weights_, rtol=RTOL, atol=RTOL)
    scale = np.abs(gmm.means_).max()
    np.testing.assert_allclose(fit.mixture.means, gmm.means_, rtol=RTOL, atol=RTOL * scale)
    # covariances relative to each component's own size (a singleton's is reg_covar I)
    size = np.abs(gmm.covariances_).max(axis=(1, 2))[:, None, None]
    assert np.all(np.abs(fit.mixture.covs - gmm.covariances_) <= RTOL * size)


@pytest.fixture(scope="module")
def duffing_clouds():
    """Every cloud the mixture filters of one Duffing trial fit (default sizes: 2000 points, 10 components)."""
    clouds = []
    real = prediction.fit_mixture

    def spy(points, n_components, **kwargs):
        clouds.append((np.array(points), n_components, kwargs["seed"]))
        return real(points, n_components, **kwargs)

    mp = pytest.MonkeyPatch()
    mp.setattr(prediction, "fit_mixture", spy)
    try:
        run_trial(DuffingConfig(steps=4, filters=("gsf", "ngsf_tr"), seed=3), 0)
    finally:
        mp.undo()
    return clouds


def test_numpy_em_equals_scikit_learn_on_the_duffing_trials_own_fits(duffing_clouds):
    assert len(duffing_clouds) == 8
    spread = [np.ptp(X, axis=0).max() for X, _, _ in duffing_clouds]
    # predict_monte_carlo hands EM the cloud scaled per coordinate by a power of two near its standard
    # deviation (unit-free fits), so the spreads differ less than the raw clouds' (5x): still not all alike
    assert max(spread) > 1.5 * min(spread)
    for X, M, seed in duffing_clouds:
        gmm = _sklearn(X, M, seed)
        _assert_same_fit(fit_mixture(X, M, seed=seed), gmm)
    ref = fit_mixture(X, M, seed=seed, em_backend="sklearn")  # the reference path is scikit-learn itself
    assert ref.lower_bound == gmm.lower_bound_ and np.array_equal(ref.mixture.covs, gmm.covariances_)


@pytest.mark.parametrize("options", [
    dict(init_params="k-means++"), dict(init_params="random"), dict(init_params="random_from_data"),
    dict(n_init=3), dict(n_init=2, init_params="random", tol=1e-5), dict(max_iter=2), dict(max_iter=0), dict(max_iter=0, n_init=3),
    dict(reg_covar=1e-2, tol=0.0, max_iter=30), dict(reg_covar=0.0),
])
def test_numpy_em_equals_scikit_learn_for_every_start_and_stopping_option(duffing_clouds, options):
    X, M, seed = duffing_clouds[1]
    fit, gmm = fit_mixture(X, M, seed=seed, **options), _sklearn(X, M, seed, **options)
    if options.get("max_iter") == 0:  # no iteration: the start itself, lower bound -inf (scikit-learn's)
        assert fit.lower_bound == gmm.lower_bound_ == -np.inf and fit.n_iter == gmm.n_iter_ == 0
        np.testing.assert_allclose(fit.mixture.means, gmm.means_, rtol=RTOL)
        return
    _assert_same_fit(fit, gmm)
    if options.get("max_iter") == 2:
        assert not fit.converged  # ~8 iterations are needed at tol 1e-3


def test_a_given_start_is_scikit_learns_means_weights_and_precisions_init(duffing_clouds):
    X, M, seed = duffing_clouds[5]
    start = fit_mixture(X, M, seed=seed + 1, max_iter=1).mixture  # some other mixture near the cloud
    fit = fit_mixture(X, M, init_mixture=start, n_init=2)
    gmm = _sklearn(X, M, None, weights_init=start.weights, means_init=start.means,
                   precisions_init=np.linalg.inv(start.covs))
    _assert_same_fit(fit, gmm)


def test_em_is_equivariant_under_translation_and_scaling(duffing_clouds):
    """Standardized points give the standardized fit (reg_covar in the points' squared units)."""
    X, M, seed = duffing_clouds[2]
    base = fit_mixture(X, M, seed=seed)
    # a power of two scales k-means' arithmetic exactly (the same start); EM's to round-off (log 4 is inexact)
    four = fit_mixture(4.0 * X, M, seed=seed, reg_covar=16e-6)
    assert four.n_iter == base.n_iter
    np.testing.assert_allclose(four.mixture.weights, base.mixture.weights, rtol=1e-12)
    np.testing.assert_allclose(four.mixture.means, 4.0 * base.mixture.means, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(four.mixture.covs, 16.0 * base.mixture.covs, rtol=1e-10, atol=1e-16)
    assert four.lower_bound == pytest.approx(base.lower_bound - 2 * np.log(4.0), abs=1e-13)
    # a per-axis standardization from a given start (reg_covar 0: a per-axis scale keeps no isotropic
    # reg_covar): equal to round-off, the lower bound shifted by sum(log s)
    mean, s = X.mean(axis=0), X.std(axis=0)
    w, mu, P = base.mixture.weights, base.mixture.means, base.mixture.covs
    raw = em_fit(X, w, mu, P, reg_covar=0.0)
    std = em_fit((X - mean) / s, w, (mu - mean) / s, P / np.outer(s, s), reg_covar=0.0)
    assert std.n_iter == raw.n_iter
    np.testing.assert_allclose(std.mixture.means * s + mean, raw.mixture.means, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(std.mixture.covs * np.outer(s, s), raw.mixture.covs, rtol=1e-10, atol=1e-16)
    assert std.lower_bound == pytest.approx(raw.lower_bound + np.log(s).sum(), abs=1e-12)
    # a scalar scale k with reg_covar scaled by k^2
    k = 3.7
    one = em_fit(X, w, mu, P, reg_covar=1e-6)
    kk = em_fit(k * X, w, k * mu, k * k * P, reg_covar=k * k * 1e-6)
    assert kk.n_iter == one.n_iter and one.lower_bound != raw.lower_bound  # reg_covar matters, in the points' units
    np.testing.assert_allclose(kk.mixture.covs / k**2, one.mixture.covs, rtol=1e-10, atol=1e-16)
    assert kk.lower_bound == pytest.approx(one.lower_bound - 2 * np.log(k), abs=1e-12)


def test_duffing_trials_agree_between_the_backends():
    """A whole trial (predictions, nGSF, scores) with the NumPy EM and with scikit-learn's."""
    cfg = dict(steps=3, particles=400, components=4, pf_particles=300, filters=("gsf", "ngsf", "ngsf_tr"), seed=2)
    a = run_trial(DuffingConfig(**cfg, em_backend="numpy"), 1)
    b = run_trial(DuffingConfig(**cfg, em_backend="sklearn"), 1)
    # the nGSF filters' Ipopt solutions move by its tolerance (measured up to 2e-7) under any round-off change
    # of their prior (the old path with its clouds perturbed by one ulp does the same: bench_duffing.py)
    for name, atol in (("gsf", 1e-9), ("ngsf_tr", 1e-6), ("ngsf", 1e-6)):
        np.testing.assert_allclose(a["filters"][name]["means"], b["filters"][name]["means"], rtol=0, atol=atol)
        np.testing.assert_allclose(a["filters"][name]["covs"], b["filters"][name]["covs"], rtol=0, atol=atol)


def test_breakdowns_and_bad_options_are_reported_alike():
    cloud = np.ones((50, 2))  # collapsed cloud, no regularization: singular covariances
    for backend in ("numpy", "sklearn"):
        with pytest.raises(SolverFailedError, match="mixture fit failed: .*ill-defined") as info:
            fit_mixture(cloud, 2, seed=0, reg_covar=0.0, em_backend=backend)
        assert info.value.status == "fit_failed"
    X = np.random.default_rng(0).standard_normal((50, 2))
    for kwargs, message in [
        (dict(reg_covar=-1.0), "reg_covar must be a finite number >= 0; got -1.0"),
        (dict(tol=-1e-3), "tol must be a finite number >= 0; got -0.001"),
        (dict(max_iter=1.5), "max_iter must be an integer >= 0; got 1.5"),
        (dict(n_init=0), "n_init must be an integer >= 1; got 0"),
        (dict(init_params="bogus"), "init_params must be one of 'kmeans', 'k-means..', 'random', 'random_from_data'; got 'bogus'"),
        (dict(em_backend="torch"), "em_backend must be one of numpy, sklearn; got 'torch'"),
    ]:
        with pytest.raises(ValueError, match=message):
            fit_mixture(X, 2, **kwargs)
    with pytest.raises(ValueError, match="points must be finite; got 1 non-finite entries"):
        fit_mixture(np.vstack([X, [np.nan, 0.0]]), 2)
    with pytest.raises(ValueError, match=r"points must be an \(N, n\) array with N >= 2; got shape \(50,\)"):
        fit_mixture(X[:, 0], 2)
    with pytest.raises(ValueError, match="em_backend must be one of numpy, sklearn"):
        DuffingConfig(em_backend="torch")


def test_monte_carlo_prediction_passes_the_backend_and_the_warm_start():
    from wasserstein_est.experiments.duffing.dynamics import duffing_dynamics

    mix = GaussianMixture([0.5, 0.5], [[-1.0, 0.0], [1.0, 0.0]], np.stack([0.1 * np.eye(2)] * 2))
    for init in ("kmeans", "belief"):
        a = predict_monte_carlo(mix, duffing_dynamics(0.5), n_samples=500, n_components=2, rng=4, init_params=init)
        b = predict_monte_carlo(mix, duffing_dynamics(0.5), n_samples=500, n_components=2, rng=4, init_params=init,
                                em_backend="sklearn")
        assert a.init == b.init == init and a.n_iter == b.n_iter
        np.testing.assert_array_equal(a.particles, b.particles)
        np.testing.assert_allclose(a.mixture.means, b.mixture.means, rtol=RTOL, atol=RTOL)
        np.testing.assert_allclose(a.mixture.covs, b.mixture.covs, rtol=RTOL, atol=RTOL)
