"""Vague (diffuse) priors: run_filter and run_filter_trials against an exact-fraction Kalman filter.

The reference runs the textbook recursion in ``fractions.Fraction`` on the very float64 inputs
(exact rational arithmetic: no rounding at all), so the only error allowed is float64 round-off of
the result.  The plain float64 recursion was off by 2.1 (relative) at P0 = 1e16 x a normal prior and
by 4e84 at 1e100 in this model; the tolerance 1e-9 is the issue's.
"""

import math
from fractions import Fraction

import numpy as np
import pytest

import wasserstein_est as we
from wasserstein_est.updates.kalman import diffuse_start

TOL = 1e-9


def _fr(a):
    return [[Fraction(float(v)) for v in row] for row in np.atleast_2d(np.asarray(a, dtype=float))]


def _mm(A, B):
    return [[sum(A[i][k] * B[k][j] for k in range(len(B))) for j in range(len(B[0]))] for i in range(len(A))]


def _tr(A):
    return [list(r) for r in zip(*A)]


def _add(A, B, sign=1):
    return [[a + sign * b for a, b in zip(r, s)] for r, s in zip(A, B)]


def _inv_det(A):
    n = len(A)
    M = [list(r) + [Fraction(int(i == j)) for j in range(n)] for i, r in enumerate(A)]
    det = Fraction(1)
    for c in range(n):
        p = next(r for r in range(c, n) if M[r][c] != 0)
        if p != c:
            M[c], M[p] = M[p], M[c]
            det = -det
        pv = M[c][c]
        det *= pv
        M[c] = [v / pv for v in M[c]]
        for r in range(n):
            if r != c and M[r][c] != 0:
                f = M[r][c]
                M[r] = [a - f * b for a, b in zip(M[r], M[c])]
    return [r[n:] for r in M], det


def exact_filter(x0, P0, models, ys, update_first=False):
    """Means, covariances and log-likelihoods of the Kalman filter in exact rational arithmetic."""
    x, P = [[Fraction(float(v))] for v in x0], _fr(P0)
    means, covs, lls = [], [], []
    for k, y in enumerate(ys):
        F, Q, C, R = (_fr(a) for a in models[k])
        if not update_first:
            x, P = _mm(F, x), _add(_mm(_mm(F, P), _tr(F)), Q)
        S = _add(_mm(_mm(C, P), _tr(C)), R)
        Si, det = _inv_det(S)
        K = _mm(_mm(P, _tr(C)), Si)
        nu = _add([[Fraction(float(v))] for v in y], _mm(C, x), -1)
        maha = _mm(_mm(_tr(nu), Si), nu)[0][0]
        lls.append(-0.5 * (float(maha) + math.log(det) + len(y) * math.log(2 * math.pi)))
        x, P = _add(x, _mm(K, nu)), _add(P, _mm(_mm(K, C), P), -1)
        means.append(np.array([float(v[0]) for v in x]))
        covs.append(np.array([[float(v) for v in r] for r in P]))
        if update_first:
            x, P = _mm(F, x), _add(_mm(_mm(F, P), _tr(F)), Q)
    return np.array(means), np.array(covs), np.array(lls)


def _rel(got, want):
    """Per step: max |error| over max |entry| of the reference."""
    axes = tuple(range(1, want.ndim))
    return np.max(np.abs(got - want), axis=axes) / np.max(np.abs(want), axis=axes)


F3 = np.array([[1.0, 1.0, 0.5], [0.0, 1.0, 1.0], [0.0, 0.0, 1.0]])
Q3 = 0.01 * np.eye(3)
_rng = np.random.default_rng(0)
_A = _rng.normal(size=(3, 3))
P_NORMAL = _A @ _A.T + np.eye(3)


@pytest.mark.parametrize("scale", [1e16, 1e50, 1e100])
@pytest.mark.parametrize("update_first", [False, True])
def test_run_filter_diffuse_equals_exact_fractions(scale, update_first):
    C, R = np.array([[1.0, 0.0, 0.0], [0.3, 1.0, 0.0]]), np.array([[0.25, 0.05], [0.05, 0.5]])
    ys = np.random.default_rng(1).normal(size=(6, 2))
    P0 = scale * P_NORMAL
    means, covs, lls = exact_filter(np.ones(3), P0, [(F3, Q3, C, R)] * 6, ys, update_first)
    run = we.run_filter(we.Gaussian(np.ones(3), P0), we.LinearDynamics(F3, Q3), we.LinearMeasurement(C, R), ys,
                        update_first=update_first)
    assert np.all(_rel(run.covs, covs) < TOL)
    assert np.all(_rel(run.means, means) < TOL)
    np.testing.assert_allclose(run.log_likelihoods, lls, rtol=TOL)


@pytest.mark.parametrize("scale", [1e16, 1e50, 1e100])
def test_run_filter_diffuse_time_varying_scalar_sensor(scale):
    # a sequence of models runs the general loop after the diffuse steps; a missing row in the middle
    models = [(F3 * (1 + 0.1 * k), Q3, np.array([[1.0, 0.2 * k, 0.0]]), np.array([[0.1 + k]])) for k in range(6)]
    ys = [[0.3], [1.2], None, [-0.4], [2.0], [0.7]]
    P0 = scale * P_NORMAL
    idx = [0, 1, 3, 4, 5]
    run = we.run_filter(we.Gaussian(np.zeros(3), P0), [we.LinearDynamics(F, Q) for F, Q, _, _ in models],
                        [we.LinearMeasurement(C, R) for _, _, C, R in models], ys)
    # the exact filter with step 2 a prediction only: merge its dynamics into step 3's
    F2, F3_ = models[2][0], models[3][0]
    merged = [models[0], models[1], (F3_ @ F2, F3_ @ models[2][1] @ F3_.T + models[3][1], *models[3][2:]),
              models[4], models[5]]
    means, covs, lls = exact_filter(np.zeros(3), P0, merged, [ys[k] for k in idx])
    assert np.all(_rel(run.covs[idx], covs) < TOL)
    assert np.all(_rel(run.means[idx], means) < TOL)
    np.testing.assert_allclose(run.log_likelihoods[idx], lls, rtol=TOL)


def test_run_filter_partly_diffuse_diagonal_prior():
    # velocity unknown (1e16), position known: the diffuse part is the velocity alone
    F, Q = np.array([[1.0, 1.0], [0.0, 1.0]]), 1e-3 * np.eye(2)
    C, R = np.array([[1.0, 0.0]]), np.array([[0.04]])
    ys = np.array([[0.1], [1.3], [2.2], [2.9]])
    P0 = np.diag([1.0, 1e16])
    assert diffuse_start(we.Gaussian([0.0, 0.0], P0), we.LinearMeasurement(C, R))
    means, covs, lls = exact_filter([0.0, 0.0], P0, [(F, Q, C, R)] * 4, ys)
    run = we.run_filter(we.Gaussian([0.0, 0.0], P0), we.LinearDynamics(F, Q), we.LinearMeasurement(C, R), ys)
    assert np.all(_rel(run.covs, covs) < TOL)
    np.testing.assert_allclose(run.log_likelihoods, lls, rtol=TOL)


@pytest.mark.parametrize("scale", [1e16, 1e100])
def test_run_filter_trials_diffuse_equals_exact_fractions(scale):
    C, R = np.array([[1.0, 0.0, 0.0]]), np.array([[0.25]])
    ys = np.random.default_rng(2).normal(size=(3, 5, 1))
    ys[1, 2] = np.nan  # a missing measurement in a diffuse trial
    covs0 = np.stack([scale * P_NORMAL, P_NORMAL, scale * np.eye(3)])  # trial 1 is not diffuse
    trials = we.GaussianTrials(np.zeros((3, 3)), covs0)
    run = we.run_filter_trials(trials, we.LinearDynamics(F3, Q3), we.LinearMeasurement(C, R), ys)
    for b in (0, 2):
        means, covs, lls = exact_filter(np.zeros(3), covs0[b], [(F3, Q3, C, R)] * 5, ys[b])
        assert np.all(_rel(run.covs[b], covs) < TOL)
        np.testing.assert_allclose(run.log_likelihoods[b], lls, rtol=TOL)
    # trial 1 (normal prior) through the batched loop equals the single run
    single = we.run_filter(we.Gaussian(np.zeros(3), P_NORMAL), we.LinearDynamics(F3, Q3), we.LinearMeasurement(C, R),
                           ys[1])
    np.testing.assert_allclose(run.covs[1], single.covs, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(run.log_likelihoods[1], single.log_likelihoods, rtol=1e-12)


def test_run_filter_diffuse_singular_non_diagonal_prior():
    # P0 = 1e50 v v^T: rank one, not diagonal (the eigen factor's round-off column is dropped)
    F, Q = np.array([[1.0, 1.0], [0.0, 1.0]]), 0.01 * np.eye(2)
    C, R = np.array([[1.0, 0.0]]), np.array([[0.5]])
    P0 = 1e50 * np.outer([1.0, 2.0], [1.0, 2.0])
    ys = np.array([[0.3], [0.5], [0.9], [1.4]])
    means, covs, lls = exact_filter([0.0, 0.0], P0, [(F, Q, C, R)] * 4, ys)
    run = we.run_filter(we.Gaussian([0.0, 0.0], P0), we.LinearDynamics(F, Q), we.LinearMeasurement(C, R), ys)
    assert np.all(_rel(run.covs, covs) < TOL)
    np.testing.assert_allclose(run.log_likelihoods, lls, rtol=TOL)
