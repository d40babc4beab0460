"""Sigma points: one Cholesky-based code, configurable (alpha, beta, kappa), checked against FilterPy.

Reference: FilterPy's ``MerweScaledSigmaPoints`` (Cholesky square root, the same point order and
weights) with its ``unscented_transform`` and ``UnscentedKalmanFilter.update``.  Tolerances 1e-12:
both sides evaluate the same formulas in float64 on O(1) data, so only round-off separates them.
"""

import numpy as np
import pytest
from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter
from filterpy.kalman import unscented_transform as fp_unscented_transform

import wasserstein_est as we
from wasserstein_est.models.nonlinear import NonlinearMeasurement, linearize
from wasserstein_est.models.unscented import DEFAULT_PARAMS, check_unscented_params, sigma_points, unscented_transform

# (alpha, beta, kappa): the package default, Stone Soup's UKF default (kappa = 3 - n for n = 3),
# a small spread with a negative central weight, Julier's kappa = 3 - n, and beta = 0
SETTINGS = [(1.0, 2.0, 0.0), (0.5, 2.0, 0.0), (0.1, 2.0, 1.0), (1.0, 2.0, -1.0), (0.8, 0.0, 2.0)]


def _prior(n=3, seed=0):
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((n, n))
    P = A @ A.T + 0.3 * np.eye(n)  # non-diagonal, correlations up to ~0.8
    return rng.standard_normal(n), P


def _g1(x):  # one state (3,) -> (2,): smooth and clearly nonlinear; traceable by CasADi
    return np.array([np.sin(x[0]) + x[1] * x[2], np.exp(0.3 * x[1]) - x[0] ** 2])


def _g(x):  # the same on points (k, 3) -> (k, 2)
    return np.array([_g1(p) for p in np.asarray(x)])


@pytest.mark.parametrize("alpha, beta, kappa", SETTINGS)
def test_sigma_points_and_weights_equal_filterpy(alpha, beta, kappa):
    mean, P = _prior()
    ref = MerweScaledSigmaPoints(3, alpha=alpha, beta=beta, kappa=kappa)
    pts, wm, wc = sigma_points(mean, P, alpha=alpha, beta=beta, kappa=kappa)
    np.testing.assert_allclose(pts, ref.sigma_points(mean, P), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(wm, ref.Wm, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(wc, ref.Wc, rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("alpha, beta, kappa", SETTINGS)
def test_unscented_transform_equals_filterpy(alpha, beta, kappa):
    mean, P = _prior(seed=1)
    ref = MerweScaledSigmaPoints(3, alpha=alpha, beta=beta, kappa=kappa)
    mu_ref, P_ref = fp_unscented_transform(_g(ref.sigma_points(mean, P)), ref.Wm, ref.Wc)
    mu, Py = unscented_transform(_g, mean, P, alpha=alpha, beta=beta, kappa=kappa)
    np.testing.assert_allclose(mu, mu_ref, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(Py, P_ref, rtol=1e-12, atol=1e-12)


def _filterpy_ukf_update(mean, P, R, y, alpha, beta, kappa):
    pts = MerweScaledSigmaPoints(3, alpha=alpha, beta=beta, kappa=kappa)
    ukf = UnscentedKalmanFilter(dim_x=3, dim_z=2, dt=1.0, hx=_g1, fx=lambda x, dt: x, points=pts)
    ukf.x, ukf.P, ukf.R = mean.copy(), P.copy(), R
    ukf.sigmas_f = pts.sigma_points(mean, P)  # the prior's sigma points: a pure measurement update
    ukf.update(y)
    return ukf


@pytest.mark.parametrize("alpha, beta, kappa", SETTINGS)
def test_unscented_kalman_update_equals_filterpy_ukf(alpha, beta, kappa):
    # the statistical linearization (C_i, b_i, Omega_i) + the Kalman update is the UKF update
    mean, P = _prior(seed=2)
    R = np.array([[0.2, 0.05], [0.05, 0.1]])
    y = _g1(mean) + np.array([0.3, -0.2])
    meas = NonlinearMeasurement(_g1, R, 3)
    params = {"alpha": alpha, "beta": beta, "kappa": kappa}
    step = we.kalman_step(we.Gaussian(mean, P), meas, y, linearization="unscented", unscented_params=params)
    ukf = _filterpy_ukf_update(mean, P, R, y, alpha, beta, kappa)
    np.testing.assert_allclose(step.posterior.mean, ukf.x, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(step.posterior.cov, ukf.P, rtol=1e-11, atol=1e-12)
    np.testing.assert_allclose(step.innovation_cov, ukf.S, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(step.gain, ukf.K, rtol=1e-11, atol=1e-12)
    assert step.log_likelihood == pytest.approx(ukf.log_likelihood, rel=1e-12)


def test_gsf_components_are_filterpy_ukf_updates():
    # each GSF component is its UKF update; the weights are lambda_i N(y; ybar_i, S_i), renormalized
    alpha, beta, kappa = 0.5, 2.0, 0.0
    R = np.diag([0.3, 0.2])
    priors = [_prior(seed=s) for s in (3, 4, 5)]
    lam = np.array([0.2, 0.5, 0.3])
    mix = we.GaussianMixture(lam, np.stack([m for m, _ in priors]), np.stack([P for _, P in priors]))
    y = np.array([0.4, -0.1])
    post = we.gsf_update(mix, NonlinearMeasurement(_g1, R, 3), y,
                         unscented_params={"alpha": alpha, "beta": beta, "kappa": kappa})
    ukfs = [_filterpy_ukf_update(m, P, R, y, alpha, beta, kappa) for m, P in priors]
    np.testing.assert_allclose(post.means, [u.x for u in ukfs], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(post.covs, [u.P for u in ukfs], rtol=1e-11, atol=1e-12)
    logw = np.log(lam) + np.array([u.log_likelihood for u in ukfs])
    np.testing.assert_allclose(post.weights, np.exp(logw - np.logaddexp.reduce(logw)), rtol=1e-12)


def test_default_parameters_are_documented_values():
    assert DEFAULT_PARAMS == {"alpha": 1.0, "beta": 2.0, "kappa": 0.0}
    mean, P = _prior(seed=6)
    meas = NonlinearMeasurement(_g1, np.eye(2), 3)
    a = linearize(meas, mean[None], P[None], "unscented")
    b = linearize(meas, mean[None], P[None], "unscented", {"alpha": 1.0, "beta": 2.0, "kappa": 0.0})
    np.testing.assert_array_equal(a.C, b.C)
    np.testing.assert_array_equal(a.R, b.R)
    # and they are FilterPy's Merwe points with those values
    ref = MerweScaledSigmaPoints(3, alpha=1.0, beta=2.0, kappa=0.0)
    np.testing.assert_allclose(sigma_points(mean, P)[0], ref.sigma_points(mean, P), rtol=1e-12, atol=1e-12)


def test_factor_is_cholesky_and_eigen_only_for_singular_covariances():
    mean, P = _prior(seed=7)
    pts, _, _ = sigma_points(mean, P)  # kappa = 0, alpha = 1: n + lambda = n
    L = np.linalg.cholesky(3 * P)
    np.testing.assert_allclose(pts[1:4] - mean, L.T, rtol=1e-13, atol=1e-13)
    # rank-2 covariance in 3-D: Cholesky fails, the eigen factor is used; the points still carry
    # the exact mean and covariance, and a linear map is transformed exactly
    B = np.array([[1.0, 0.0], [0.5, 1.0], [0.2, -0.7]])
    S = B @ B.T
    with pytest.raises(np.linalg.LinAlgError):
        np.linalg.cholesky(3 * S)
    pts, wm, wc = sigma_points(mean, S)
    np.testing.assert_allclose(wm @ pts, mean, rtol=1e-13, atol=1e-13)
    d = pts - mean
    np.testing.assert_allclose((wc[:, None] * d).T @ d, S, rtol=1e-12, atol=1e-13)
    A = np.array([[1.0, -2.0, 0.5], [0.3, 0.0, 1.0]])
    mu, Py = unscented_transform(lambda x: x @ A.T, mean, S)
    np.testing.assert_allclose(mu, A @ mean, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(Py, A @ S @ A.T, rtol=1e-12, atol=1e-13)
    # a stack with one singular member: Cholesky for the others (same points as one at a time)
    stack, _, _ = sigma_points(np.stack([mean, mean]), np.stack([P, S]))
    np.testing.assert_array_equal(stack[0], sigma_points(mean, P)[0])
    np.testing.assert_array_equal(stack[1], sigma_points(mean, S)[0])


def test_old_eigen_factor_differed_from_filterpy_on_a_non_diagonal_prior():
    # the gap the issue reports: with the eigen square root the unscented covariance of a
    # nonlinear map differs from FilterPy's Cholesky-based one (here by more than 1 %); now it does not
    mean, P = np.array([0.5, -0.3, 1.0]), _prior(seed=8)[1]
    ref = MerweScaledSigmaPoints(3, alpha=1.0, beta=2.0, kappa=0.0)
    _, P_ref = fp_unscented_transform(_g(ref.sigma_points(mean, P)), ref.Wm, ref.Wc)
    lam, U = np.linalg.eigh(3 * P)
    eig_pts = np.vstack([mean, mean + (U * np.sqrt(lam)).T, mean - (U * np.sqrt(lam)).T])
    _, P_eig = fp_unscented_transform(_g(eig_pts), ref.Wm, ref.Wc)
    assert np.max(np.abs(P_eig - P_ref) / np.abs(P_ref)) > 0.01
    _, Py = unscented_transform(_g, mean, P)
    np.testing.assert_allclose(Py, P_ref, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize(
    "params, pattern",
    [
        ({"alpha": 0.0}, r"unscented_params\['alpha'\] must be positive; got 0"),
        ({"kappa": -3.0}, r"unscented_params\['kappa'\] must exceed -n = -3"),
        ({"beta": np.nan}, r"unscented_params\['beta'\] must be a finite number; got nan"),
        ({"alpha": "1"}, r"unscented_params\['alpha'\] must be a finite number; got '1'"),
        ({"lambda": 1.0}, r"unscented_params has unknown key\(s\) 'lambda'; valid keys: alpha, beta, kappa"),
        ((1.0, 2.0, 0.0), r"unscented_params must be a dict with keys alpha, beta, kappa \(or None\); got tuple"),
    ],
)
def test_unscented_params_validation(params, pattern):
    mean, P = _prior(seed=9)
    with pytest.raises(ValueError, match=pattern):
        we.kalman_update(we.Gaussian(mean, P), NonlinearMeasurement(_g1, np.eye(2), 3), [0.0, 0.0],
                         unscented_params=params)
    with pytest.raises(ValueError, match=pattern):
        check_unscented_params(params, 3)


def test_sigma_points_keyword_validation():
    with pytest.raises(ValueError, match=r"alpha must be positive; got -1"):
        sigma_points(np.zeros(2), np.eye(2), alpha=-1.0)
    with pytest.raises(ValueError, match=r"kappa must exceed -n = -2"):
        unscented_transform(lambda x: x, np.zeros(2), np.eye(2), kappa=-2.5)
