r"""The Kalman filter over many trials, compiled by Numba: the trials in lockstep, no NumPy calls per step.

The recursion of :func:`wasserstein_est.run_filter_trials` for Gaussian trials, a linear model and
a constant sensor, formula by formula (the paper's eqs. (update) and (sigmae+)):

.. math::

    x' = F x, \quad P' = \tfrac12 (A + A^T),\ A = F P F^T + Q, \qquad
    S = \tfrac12 (B + B^T),\ B = C P' C^T + R, \quad K = P' C^T S^{-1}, \\
    x^+ = x' + K (y - C x'), \quad P^+ = \Phi \Phi^T,\ \Phi = [L_{P'} - K C L_{P'},\; K L_R], \\
    \log p(y) = -\tfrac12 \left(|L_S^{-1}(y - C x')|^2 + \log\det S + m \log 2\pi\right),

with :math:`L_S, L_{P'}` lower Cholesky factors and :math:`L_R` the sensor's ``R_factor``.  The
batched NumPy recursion spends ~170 whole-array operations per step on a 2-D sensor (each ~1 us of
fixed cost plus a temporary and a pass over the stack).  Here the same entries-first layout (every
matrix entry a contiguous row over the B trials) is kept through prediction and update, and every
operation is a compiled loop over B without temporaries: ~3x the NumPy recursion at n = 4, m = 2,
B = 1000, and ~2x a compiled loop over one trial at a time (which cannot use SIMD).  Imported only
when Numba is installed
(:func:`wasserstein_est.filtering.trials.compiled_kalman_run`); tested against the NumPy recursion.

Internal: validated inputs only.  A trial leaves the kernel (``ok`` False, its outputs not to be
used) wherever the NumPy kernel would decline -- an innovation covariance that is not positive
definite or outside :data:`~wasserstein_est.updates.kalman.FAST_RANGE`, a prior covariance whose
Cholesky factor fails (the NumPy path then takes the eigendecomposition factor), or a number that is
not finite -- and the caller reruns it by the NumPy path, whose guards raise or repair.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

LOG_2PI = math.log(2.0 * math.pi)


@njit(cache=True)
def _predict_t(x, P, F, Q, xo, Po, W):
    """Entries-first over the trials (last axis B): xo = F x, Po = sym(F P F^T + Q); W (n, n, B) scratch."""
    n, B = x.shape
    for i in range(n):
        o = xo[i]
        o[:] = 0.0
        for j in range(n):
            f = F[i, j]
            xj = x[j]
            for b in range(B):
                o[b] += f * xj[b]
    for i in range(n):  # W = P F^T
        for j in range(n):
            o = W[i, j]
            o[:] = 0.0
            for k in range(n):
                f = F[j, k]
                p = P[i, k]
                for b in range(B):
                    o[b] += p[b] * f
    for i in range(n):  # Po = F W + Q
        for j in range(n):
            o = Po[i, j]
            o[:] = Q[i, j]
            for k in range(n):
                f = F[i, k]
                w = W[k, j]
                for b in range(B):
                    o[b] += f * w[b]
    _symmetrize_t(Po)


@njit(cache=True)
def _symmetrize_t(A):
    """:math:`A \leftarrow \tfrac12 (A + A^T)` in place for an entries-first stack A (d, d, B)."""
    d, _, B = A.shape
    for i in range(d):
        for j in range(i):
            u = A[i, j]
            v = A[j, i]
            for b in range(B):
                s = 0.5 * (u[b] + v[b])
                u[b] = s
                v[b] = s


@njit(cache=True)
def _cholesky_t(A, L, good):
    """Lower Cholesky factors of an entries-first stack A (d, d, B) into L; good[b] False where A_b is not PD."""
    d, _, B = A.shape
    for j in range(d):
        r = L[j, j]
        r[:] = A[j, j]
        for k in range(j):
            l = L[j, k]
            for b in range(B):
                r[b] -= l[b] * l[b]
        for b in range(B):
            if not r[b] > 0.0:
                good[b] = False
            r[b] = math.sqrt(r[b]) if r[b] > 0.0 else 1.0
        for i in range(j + 1, d):
            e = L[i, j]
            e[:] = A[i, j]
            for k in range(j):
                li = L[i, k]
                lj = L[j, k]
                for b in range(B):
                    e[b] -= li[b] * lj[b]
            for b in range(B):
                e[b] /= r[b]
        for i in range(j):
            L[i, j][:] = 0.0


@njit(cache=True)
def _update_t(x, P, y, C, R, LR, lo, hi, xo, Po, ll, good, PCt, S, LS, Kg, LP, Phi, nu, z):
    """The Joseph-form update of an entries-first stack (x (n, B), P (n, n, B), y (m, B)) into (xo, Po, ll)."""
    n, B = x.shape
    m = C.shape[0]
    for i in range(n):  # PCt = P C^T
        for a in range(m):
            o = PCt[i, a]
            o[:] = 0.0
            for k in range(n):
                c = C[a, k]
                p = P[i, k]
                for b in range(B):
                    o[b] += p[b] * c
    for a in range(m):  # S = sym(C P C^T + R)
        for c2 in range(m):
            o = S[a, c2]
            o[:] = R[a, c2]
            for k in range(n):
                c = C[a, k]
                p = PCt[k, c2]
                for b in range(B):
                    o[b] += c * p[b]
    _symmetrize_t(S)
    for b in range(B):  # the range that needs no rescaling: max_a S_aa (NaN fails)
        smax = S[0, 0, b]
        for a in range(1, m):
            if not S[a, a, b] <= smax:
                smax = S[a, a, b]
        if not (lo < smax < hi):
            good[b] = False
    _cholesky_t(S, LS, good)
    for i in range(n):  # K = P C^T S^-1: forward, then back substitution
        for a in range(m):
            o = Kg[i, a]
            o[:] = PCt[i, a]
            for k in range(a):
                l = LS[a, k]
                q = Kg[i, k]
                for b in range(B):
                    o[b] -= l[b] * q[b]
            d = LS[a, a]
            for b in range(B):
                o[b] /= d[b]
        for a in range(m - 1, -1, -1):
            o = Kg[i, a]
            for k in range(a + 1, m):
                l = LS[k, a]
                q = Kg[i, k]
                for b in range(B):
                    o[b] -= l[b] * q[b]
            d = LS[a, a]
            for b in range(B):
                o[b] /= d[b]
    for a in range(m):  # nu = y - C x, z = L_S^-1 nu
        o = nu[a]
        o[:] = y[a]
        for k in range(n):
            c = C[a, k]
            xk = x[k]
            for b in range(B):
                o[b] -= c * xk[b]
    for b in range(B):
        ll[b] = 0.0
    for a in range(m):
        o = z[a]
        o[:] = nu[a]
        for k in range(a):
            l = LS[a, k]
            q = z[k]
            for b in range(B):
                o[b] -= l[b] * q[b]
        d = LS[a, a]
        for b in range(B):
            o[b] /= d[b]
            ll[b] += o[b] * o[b] + 2.0 * math.log(d[b])
    for b in range(B):
        ll[b] = -0.5 * (ll[b] + m * LOG_2PI)
    for i in range(n):  # x+ = x + K nu
        o = xo[i]
        o[:] = x[i]
        for a in range(m):
            q = Kg[i, a]
            v = nu[a]
            for b in range(B):
                o[b] += q[b] * v[b]
    _cholesky_t(P, LP, good)
    for j in range(n):  # Phi = [L_P - K (C L_P), K L_R]
        for a in range(m):  # z_a = (C L_P)_{a j}
            o = z[a]
            o[:] = 0.0
            for k in range(n):
                c = C[a, k]
                l = LP[k, j]
                for b in range(B):
                    o[b] += c * l[b]
        for i in range(n):
            o = Phi[i, j]
            o[:] = LP[i, j]
            for a in range(m):
                q = Kg[i, a]
                v = z[a]
                for b in range(B):
                    o[b] -= q[b] * v[b]
    for i in range(n):
        for c2 in range(m):
            o = Phi[i, n + c2]
            o[:] = 0.0
            for a in range(m):
                f = LR[a, c2]
                q = Kg[i, a]
                for b in range(B):
                    o[b] += q[b] * f
    for i in range(n):
        for j in range(i + 1):
            o = Po[i, j]
            o[:] = 0.0
            for k in range(n + m):
                u = Phi[i, k]
                v = Phi[j, k]
                for b in range(B):
                    o[b] += u[b] * v[b]
            if j < i:
                Po[j, i][:] = o


@njit(cache=True)
def kalman_trials_run(x0, P0, F, Q, C, R, LR, Y, measured, update_first, lo, hi, means, covs, lls,
                      record, prior_means, prior_covs, gains, innovations, innovation_covs):
    """Run B trials over T steps in lockstep, entries-first (the trial axis last), into the outputs.

    ``x0`` (n, B), ``P0`` (n, n, B), ``Y`` (T, m, B) (zeros where unmeasured), ``measured`` (T, B) bool;
    outputs ``means`` (T, n, B), ``covs`` (T, n, n, B), ``lls`` (T, B).  With ``record`` also the priors
    ``prior_means`` (T, n, B), ``prior_covs`` (T, n, n, B) and, at measured steps, the ``gains`` (T, n, m, B),
    ``innovations`` (T, m, B) and ``innovation_covs`` (T, m, m, B) (without ``record`` these may be empty).
    Every operation is a loop over the B trials (contiguous), which the compiler vectorizes; the update is
    computed for every trial and kept where measured.  Returns ``ok`` (B,) bool: False where a trial left
    the kernel's range at some step (its outputs are not to be used).
    """
    T, m, B = Y.shape
    n = x0.shape[0]
    good = np.ones(B, dtype=np.bool_)
    x = x0.copy()
    P = P0.copy()
    xp = np.empty((n, B))
    Pp = np.empty((n, n, B))
    xu = np.empty((n, B))
    Pu = np.empty((n, n, B))
    ll = np.empty(B)
    W = np.empty((n, n, B))
    PCt = np.empty((n, m, B))
    S = np.empty((m, m, B))
    LS = np.empty((m, m, B))
    Kg = np.empty((n, m, B))
    LP = np.empty((n, n, B))
    Phi = np.empty((n, n + m, B))
    nu = np.empty((m, B))
    z = np.empty((m, B))
    step_good = np.ones(B, dtype=np.bool_)
    for k in range(T):
        if not update_first:
            _predict_t(x, P, F, Q, xp, Pp, W)
            x, xp = xp, x
            P, Pp = Pp, P
        if record:
            prior_means[k] = x
            prior_covs[k] = P
        step_good[:] = True
        _update_t(x, P, Y[k], C, R, LR, lo, hi, xu, Pu, ll, step_good, PCt, S, LS, Kg, LP, Phi, nu, z)
        if record:
            gains[k] = Kg
            innovations[k] = nu
            innovation_covs[k] = S
        mk = measured[k]
        for b in range(B):
            if mk[b]:
                if not step_good[b]:
                    good[b] = False
                for i in range(n):
                    x[i, b] = xu[i, b]
                    for j in range(n):
                        P[i, j, b] = Pu[i, j, b]
                lls[k, b] = ll[b]
            else:
                lls[k, b] = 0.0
            s = lls[k, b]
            for i in range(n):
                s += x[i, b]
                for j in range(n):
                    s += P[i, j, b]
            if not math.isfinite(s):
                good[b] = False
        means[k] = x
        covs[k] = P
        if update_first and k < T - 1:
            _predict_t(x, P, F, Q, xp, Pp, W)
            x, xp = xp, x
            P, Pp = Pp, P
    return good
