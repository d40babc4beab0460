"""Nonlinear measurements: CasADi Jacobians, linearizations, and exact reduction to the linear case."""

import numpy as np
import pytest

import wasserstein_est as we
from wasserstein_est.programs.linear_map import solve_gsf_bound
from wasserstein_est.programs.ngsf import ngsf_update
from wasserstein_est.models.nonlinear import NonlinearMeasurement, linearize
from strategies import random_mixture_arrays

RANGE = lambda x: np.sqrt(x[0] ** 2 + x[1] ** 2)  # noqa: E731
CUBIC = lambda x: x[0] ** 3  # noqa: E731
TWO = lambda x: np.array([x[0] * x[1], np.sin(x[0]) + x[1] ** 2])  # noqa: E731


def _fd_jacobian(f, x, h=1e-6):
    f0 = np.atleast_1d(f(x))
    J = np.zeros((f0.size, x.size))
    for k in range(x.size):
        e = np.zeros(x.size)
        e[k] = h
        J[:, k] = (np.atleast_1d(f(x + e)) - np.atleast_1d(f(x - e))) / (2 * h)
    return J


@pytest.mark.parametrize("g, m", [(RANGE, 1), (CUBIC, 1), (TWO, 2)], ids=["range", "cubic", "two-output"])
def test_casadi_jacobian_matches_finite_differences(g, m):
    meas = NonlinearMeasurement(g, np.eye(m), 2)
    pts = np.random.default_rng(0).standard_normal((7, 2)) + 0.5
    vals, jacs = meas.evaluate(pts)
    for p, v, J in zip(pts, vals, jacs):
        np.testing.assert_allclose(v, np.atleast_1d(g(p)), rtol=1e-13)
        np.testing.assert_allclose(J, _fd_jacobian(g, p), rtol=1e-7, atol=1e-8)  # central differences, h=1e-6


def _linear_pair():
    rng = np.random.default_rng(3)
    C = rng.standard_normal((2, 3))
    R = np.array([[0.3, 0.05], [0.05, 0.2]])
    return C, R, we.LinearMeasurement(C, R), NonlinearMeasurement(lambda x: C @ x, R, 3)


@pytest.mark.parametrize("method", ["first-order", "unscented"])
def test_linear_g_reproduces_the_linear_updates(method):
    C, R, lin, nl = _linear_pair()
    rng = np.random.default_rng(1)
    mix = we.GaussianMixture(*random_mixture_arrays(rng, 4, 3))
    y = rng.standard_normal(2)
    a = we.gsf_update(mix, lin, y)
    b = we.gsf_update(mix, nl, y, linearization=method)
    np.testing.assert_allclose(b.weights, a.weights, rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(b.means, a.means, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(b.covs, a.covs, rtol=1e-10, atol=1e-12)
    g = mix.component(0)
    np.testing.assert_allclose(we.kalman_update(g, nl, y, linearization=method).mean,
                               we.kalman_update(g, lin, y).mean, rtol=1e-10, atol=1e-12)
    assert solve_gsf_bound(mix, nl, linearization=method).objective == pytest.approx(
        solve_gsf_bound(mix, lin).objective, rel=1e-9)
    assert ngsf_update(mix, nl, y, linearization=method).objective == pytest.approx(
        ngsf_update(mix, lin, y).objective, rel=1e-8)
    mod = linearize(nl, mix.means, mix.covs, method)
    np.testing.assert_allclose(mod.C, np.broadcast_to(C, mod.C.shape), atol=1e-12)
    np.testing.assert_allclose(mod.R, np.broadcast_to(R, mod.R.shape), atol=1e-12)  # no linearization error
    np.testing.assert_allclose(mod.offsets, 0.0, atol=1e-12)


def test_statistical_linearization_moments_match_monte_carlo():
    # For a quadratic g the sigma-point mean and the cross covariance are exact,
    # so they must agree with a large sample within its standard error.
    g = lambda x: np.array([x[0] ** 2 + 0.5 * x[1], x[0] * x[1]])  # noqa: E731
    meas = NonlinearMeasurement(g, 0.01 * np.eye(2), 2)
    mu, P = np.array([0.7, -0.3]), np.array([[0.4, 0.1], [0.1, 0.2]])
    mod = linearize(meas, mu[None], P[None], "unscented")
    ybar = mod.C[0] @ mu + mod.offsets[0]
    Pxy = P @ mod.C[0].T
    rng = np.random.default_rng(0)
    x = rng.multivariate_normal(mu, P, 1_000_000)
    Y = np.stack([x[:, 0] ** 2 + 0.5 * x[:, 1], x[:, 0] * x[:, 1]], axis=1)
    se_mean = Y.std(axis=0) / np.sqrt(len(Y))
    assert np.all(np.abs(ybar - Y.mean(axis=0)) < 4 * se_mean)
    d = (x - mu)[:, :, None] * (Y - Y.mean(axis=0))[:, None, :]
    se_cross = d.std(axis=0) / np.sqrt(len(Y))
    assert np.all(np.abs(Pxy - d.mean(axis=0)) < 4 * se_cross)
    # the total predicted measurement covariance C P C^T + Omega is the sigma-point estimate of Var g(x)
    # (only approximate for the 4th moments, and dependent on the square root): it must be exactly
    # FilterPy's unscented transform at the same (Cholesky, alpha=1, beta=2, kappa=0) sigma points
    from filterpy.kalman import MerweScaledSigmaPoints, unscented_transform as fp_ut
    Pyy_pred = mod.C[0] @ P @ mod.C[0].T + mod.R[0] - meas.R
    sp = MerweScaledSigmaPoints(2, alpha=1.0, beta=2.0, kappa=0.0)
    _, Pyy_ref = fp_ut(np.array([g(p) for p in sp.sigma_points(mu, P)]), sp.Wm, sp.Wc)
    np.testing.assert_allclose(Pyy_pred, Pyy_ref, rtol=1e-12, atol=1e-14)
    assert np.all(np.linalg.eigvalsh(mod.R[0] - meas.R) > -1e-12)  # Omega is PSD


def test_first_order_linearization_is_the_jacobian_at_the_mean():
    meas = NonlinearMeasurement(RANGE, [[0.1]], 2)
    mod = linearize(meas, np.array([[3.0, 4.0]]), np.eye(2)[None], "first-order")
    np.testing.assert_allclose(mod.C[0], [[0.6, 0.8]])
    np.testing.assert_allclose(mod.offsets[0], [5.0 - (0.6 * 3 + 0.8 * 4)])


def test_nonlinear_measurement_validation():
    with pytest.raises(ValueError, match=r"R must have shape \(2, 2\) to match g's output length 2"):
        NonlinearMeasurement(TWO, [[1.0]], 2)
    with pytest.raises(ValueError, match="g could not be traced by CasADi"):
        NonlinearMeasurement(lambda x: float(x[0]) ** 2, [[1.0]], 2)
    ok = NonlinearMeasurement(lambda x: float(x[0]) ** 2, [[1.0]], 2, jacobian=lambda x: np.array([[2 * x[0], 0.0]]))
    vals, jacs = ok.evaluate(np.array([[2.0, 1.0]]))
    assert vals[0, 0] == 4.0 and jacs[0, 0, 0] == 4.0
    with pytest.raises(ValueError, match="dim_state must be a positive integer"):
        NonlinearMeasurement(RANGE, [[1.0]], 0)
    with pytest.raises(ValueError, match="g must be callable"):
        NonlinearMeasurement("sqrt", [[1.0]], 2)
    meas = NonlinearMeasurement(RANGE, [[1.0]], 2)
    mix = we.GaussianMixture([1.0], np.zeros((1, 3)), np.eye(3)[None])
    with pytest.raises(ValueError, match="measurement function g takes 2"):
        we.gsf_update(mix, meas, [1.0])
    with pytest.raises(ValueError, match="linearization must be one of first-order, unscented"):
        we.gsf_update(we.GaussianMixture([1.0], np.ones((1, 2)), np.eye(2)[None]), meas, [1.0], linearization="x")


@pytest.mark.parametrize("nonlinear", [False, True])
def test_batched_updates_equal_the_loop(nonlinear):
    rng = np.random.default_rng(5)
    mix = we.GaussianMixture(*random_mixture_arrays(rng, 6, 2))
    meas = NonlinearMeasurement(RANGE, [[0.1]], 2) if nonlinear else we.LinearMeasurement([[1.0, 0.5]], [[0.1]])
    Y = rng.standard_normal((40, 1)) + 2.0
    batch = we.gsf_update_batch(mix, meas, Y)
    for y, b in zip(Y, batch):
        ref = we.gsf_update(mix, meas, y)
        np.testing.assert_allclose(b.weights, ref.weights, rtol=1e-10, atol=1e-15)
        np.testing.assert_allclose(b.means, ref.means, rtol=1e-11, atol=1e-13)
        np.testing.assert_allclose(b.covs, ref.covs, rtol=1e-11, atol=1e-14)
    g = mix.component(0)
    for y, k in zip(Y[:5], we.kalman_update_batch(g, meas, Y[:5])):
        np.testing.assert_allclose(k.mean, we.kalman_update(g, meas, y).mean, rtol=1e-11, atol=1e-13)
    with pytest.raises(ValueError, match=r"Y must have shape \(\*, 1\)"):
        we.gsf_update_batch(mix, meas, np.zeros((3, 2)))
