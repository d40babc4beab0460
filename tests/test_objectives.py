"""The W2 objectives against a Monte Carlo simulation of the error e+ = x+ - x."""

import numpy as np
import pytest

import wasserstein_est as we
from strategies import random_mixture_arrays, random_spd


def test_w2_squared_linear_map_equals_simulated_error():
    rng = np.random.default_rng(0)
    n, m = 3, 2
    prior = we.Gaussian(rng.standard_normal(n), random_spd(rng, n))
    meas = we.LinearMeasurement(rng.standard_normal((m, n)), random_spd(rng, m))
    X = 0.2 * random_spd(rng, n)
    S = we.joint_second_moment(prior, meas, estimate_cov=np.eye(n), cross_moment=X)
    G, H = rng.standard_normal((n, n)), rng.standard_normal((n, m))
    # Simulate (x-, e-, n) with second moment S: mean (xbar, 0, 0) plus zero-mean Gaussian.
    mu = np.concatenate([prior.mean, np.zeros(n + m)])
    z = rng.multivariate_normal(mu, S - np.outer(mu, mu), 1_000_000)
    xm, em, noise = z[:, :n], z[:, n : 2 * n], z[:, 2 * n :]
    x_true = xm - em
    y = x_true @ meas.C.T + noise
    e_plus = xm @ G.T + y @ H.T - x_true  # e+ = x+ - x, built from the definitions
    sq = np.sum(e_plus**2, axis=1)
    assert we.w2_squared_linear_map(G, H, meas, S) == pytest.approx(sq.mean(), abs=4 * sq.std() / np.sqrt(len(sq)))


def test_w2_at_kalman_map_is_posterior_trace():
    rng = np.random.default_rng(1)
    prior = we.Gaussian(rng.standard_normal(2), random_spd(rng, 2))
    meas = we.LinearMeasurement([[1.0, 0.0]], [[0.3]])
    K = we.kalman_gain(prior, meas)
    S = we.joint_second_moment(prior, meas)
    post = we.kalman_update(prior, meas, [0.0])
    assert we.w2_squared_linear_map(np.eye(2) - K @ meas.C, K, meas, S) == pytest.approx(np.trace(post.cov), rel=1e-12)


def test_ngsf_and_bound_objectives_are_sums_of_joseph_traces():
    rng = np.random.default_rng(2)
    w, mu, P = random_mixture_arrays(rng, 4, 2)
    mix = we.GaussianMixture(w, mu, P)
    meas = we.LinearMeasurement(np.eye(2), 0.1 * np.eye(2))
    H = rng.standard_normal((4, 2, 2))
    traces = [np.trace(we.gain_update(mix.component(i), meas, np.zeros(2), H[i]).cov) for i in range(4)]
    assert we.ngsf_objective(H, w, mix, meas) == pytest.approx(np.dot(w, traces), rel=1e-12)
    assert we.gsf_bound_objective(H, mix, meas) == pytest.approx(np.sum(traces), rel=1e-12)


def test_objective_validation_messages():
    prior = we.Gaussian(np.zeros(2), np.eye(2))
    meas = we.LinearMeasurement(np.eye(2), np.eye(2))
    with pytest.raises(ValueError, match="cross_moment is inconsistent with the other moments"):
        we.joint_second_moment(prior, meas, estimate_cov=0.01 * np.eye(2), cross_moment=np.eye(2))
    with pytest.raises(ValueError, match=r"cross_moment must have shape \(2, 2\)"):
        we.joint_second_moment(prior, meas, cross_moment=np.eye(3))
    with pytest.raises(ValueError, match="estimate_cov must be symmetric positive semi-definite"):
        we.joint_second_moment(prior, meas, estimate_cov=-np.eye(2))
    S = we.joint_second_moment(prior, meas)
    with pytest.raises(ValueError, match=r"H must have shape \(2, 2\)"):
        we.w2_squared_linear_map(np.eye(2), np.eye(3), meas, S)
    mix = we.GaussianMixture([1.0], np.zeros((1, 2)), np.eye(2)[None])
    with pytest.raises(ValueError, match="weights must sum to one"):
        we.ngsf_objective(np.zeros((1, 2, 2)), [0.5], mix, meas)
