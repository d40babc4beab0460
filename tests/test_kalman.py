"""Closed-form Kalman update against FilterPy (an independent implementation)."""

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter
from hypothesis import given, settings

import wasserstein_est as we
from strategies import random_spd, seeds, state_and_meas_dims


def _instance(seed, n, m):
    rng = np.random.default_rng(seed)
    x = rng.standard_normal(n)
    P = random_spd(rng, n)
    C = rng.standard_normal((m, n))
    R = random_spd(rng, m, scale=0.5)
    y = C @ x + rng.standard_normal(m)
    return x, P, C, R, y


def _filterpy_update(x, P, C, R, y):
    kf = KalmanFilter(dim_x=len(x), dim_z=len(y))
    kf.x, kf.P, kf.H, kf.R = x.copy(), P.copy(), C.copy(), R.copy()
    kf.update(y)
    return kf


# Agreement to 1e-9 relative: both sides are O(1) well-conditioned float64
# computations that differ only in the order of operations (FilterPy uses inv(S)).
@settings(max_examples=60, deadline=None)
@given(seed=seeds, dims=state_and_meas_dims(8))
def test_kalman_update_matches_filterpy(seed, dims):
    n, m = dims
    x, P, C, R, y = _instance(seed, n, m)
    step = we.kalman_step(we.Gaussian(x, P), we.LinearMeasurement(C, R), y)
    kf = _filterpy_update(x, P, C, R, y)
    np.testing.assert_allclose(step.posterior.mean, kf.x, rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(step.posterior.cov, kf.P, rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(step.gain, kf.K, rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(step.innovation, kf.y, rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(step.innovation_cov, kf.S, rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(step.log_likelihood, kf.log_likelihood, rtol=1e-9, atol=1e-9)


@settings(max_examples=30, deadline=None)
@given(seed=seeds, dims=state_and_meas_dims(6))
def test_standard_and_joseph_forms_agree(seed, dims):
    n, m = dims
    x, P, C, R, y = _instance(seed, n, m)
    prior, meas = we.Gaussian(x, P), we.LinearMeasurement(C, R)
    a = we.kalman_update(prior, meas, y, covariance_form="joseph")
    b = we.kalman_update(prior, meas, y, covariance_form="standard")
    np.testing.assert_allclose(a.cov, b.cov, rtol=1e-8, atol=1e-10)


def test_gain_update_with_kalman_gain_equals_kalman_update():
    x, P, C, R, y = _instance(3, 4, 2)
    prior, meas = we.Gaussian(x, P), we.LinearMeasurement(C, R)
    K = we.kalman_gain(prior, meas)
    np.testing.assert_allclose(K, P @ C.T @ np.linalg.inv(C @ P @ C.T + R), rtol=1e-10)
    a, b = we.gain_update(prior, meas, y, K), we.kalman_update(prior, meas, y)
    np.testing.assert_allclose(a.mean, b.mean, rtol=1e-12)
    np.testing.assert_allclose(a.cov, b.cov, rtol=1e-10, atol=1e-14)


def test_gain_update_is_the_error_covariance_of_the_linear_map():
    # Monte Carlo reference: e+ = (I - HC) e- + H n for an arbitrary (non-Kalman) H.
    rng = np.random.default_rng(7)
    x, P, C, R, y = _instance(11, 3, 2)
    H = rng.standard_normal((3, 2))
    post = we.gain_update(we.Gaussian(x, P), we.LinearMeasurement(C, R), y, H)
    N = 400_000
    e_minus = rng.multivariate_normal(np.zeros(3), P, N)
    noise = rng.multivariate_normal(np.zeros(2), R, N)
    e_plus = e_minus @ (np.eye(3) - H @ C).T + noise @ H.T
    emp = np.cov(e_plus.T)
    # sampling error of a covariance entry ~ sqrt(2/N) * scale ~ 2e-3 * scale
    np.testing.assert_allclose(post.cov, emp, atol=0.02 * np.max(np.abs(post.cov)))
    np.testing.assert_allclose(post.mean, x + H @ (y - C @ x))


def test_trace_of_kalman_posterior_minimizes_w2_over_gains():
    # Theorem 1: the Kalman gain minimizes tr((I-HC)P(I-HC)^T + HRH^T) over all H.
    rng = np.random.default_rng(5)
    x, P, C, R, y = _instance(1, 3, 2)
    prior, meas = we.Gaussian(x, P), we.LinearMeasurement(C, R)
    K = we.kalman_gain(prior, meas)
    best = np.trace(we.gain_update(prior, meas, y, K).cov)
    for _ in range(200):
        H = K + 0.1 * rng.standard_normal(K.shape)
        assert np.trace(we.gain_update(prior, meas, y, H).cov) > best


def test_kalman_update_rejects_bad_inputs():
    prior = we.Gaussian(np.zeros(2), np.eye(2))
    meas = we.LinearMeasurement(np.eye(2), np.eye(2))
    with pytest.raises(ValueError, match=r"y must have shape \(2,\)"):
        we.kalman_update(prior, meas, [1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="y must be finite"):
        we.kalman_update(prior, meas, [1.0, np.nan])
    with pytest.raises(ValueError, match="C has 3 columns"):
        we.kalman_update(prior, we.LinearMeasurement(np.ones((1, 3)), [[1.0]]), [1.0])
    with pytest.raises(ValueError, match="prior must be a Gaussian"):
        we.kalman_update("x", meas, [1.0, 2.0])
    with pytest.raises(ValueError, match="meas must be a LinearMeasurement"):
        we.kalman_update(prior, (np.eye(2), np.eye(2)), [1.0, 2.0])
    with pytest.raises(ValueError, match="covariance_form must be"):
        we.kalman_update(prior, meas, [1.0, 2.0], covariance_form="fast")
    singular = we.Gaussian(np.zeros(2), np.diag([1.0, 0.0]))
    with pytest.raises(ValueError, match=r"innovation covariance C P C\^T \+ R must be positive definite"):
        we.kalman_update(singular, we.LinearMeasurement([[0.0, 1.0]], [[0.0]]), [1.0])
    with pytest.raises(ValueError, match=r"H must have shape \(2, 2\)"):
        we.gain_update(prior, meas, [1.0, 2.0], np.ones((2, 3)))


def test_scalar_measurement_accepted_when_m_is_one():
    prior = we.Gaussian([0.0, 0.0], np.eye(2))
    meas = we.LinearMeasurement([[1.0, 0.0]], [[1.0]])
    post = we.kalman_update(prior, meas, 2.0)
    np.testing.assert_allclose(post.mean, [1.0, 0.0])
    np.testing.assert_allclose(post.cov, np.diag([0.5, 1.0]))
