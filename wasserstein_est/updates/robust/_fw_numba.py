r"""Frank-Wolfe with exact line search for the Wasserstein minimax MSE problem, compiled by Numba.

The same iteration as :func:`wasserstein_est.updates.robust.frank_wolfe._fw_iterate` (``step="exact"``),
function by function -- the rank-``r`` oracle :func:`oracle`, the secular equation in
:math:`t = \gamma - \lambda_1`, the gap :math:`\langle D, L - S\rangle`, the exact line search -- in
Numba's nopython mode, so that a small problem does not pay NumPy's per-call overhead (~1 us a call,
~60 calls an iteration).  Imported only when Numba is installed and the compiled backend is asked for
(:func:`wasserstein_est.updates.robust.frank_wolfe.solve_checked`); tested against the NumPy iteration.
Internal: unit-scale, validated inputs only.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

EPS = np.finfo(np.float64).eps


@njit(cache=True)
def gain(S, n):
    """(G, f(S), ok): the gain S_xy S_yy^-1 and the MMSE; ok False if S_yy is not positive definite."""
    d = S.shape[0]
    m = d - n
    tr = 0.0
    for i in range(n):
        tr += S[i, i]
    if m == 1:
        a = S[n, n]
        G = np.empty((n, 1))
        if not a > 0.0:
            return G, -np.inf, False
        f = tr
        for i in range(n):
            G[i, 0] = S[i, n] / a
            f -= G[i, 0] * S[i, n]
        return G, f, True
    Syy = np.ascontiguousarray(S[n:, n:])
    for i in range(m):  # a Cholesky that reports instead of raising
        if not Syy[i, i] > 0.0:
            return np.empty((n, m)), -np.inf, False
    w = np.linalg.eigvalsh(Syy)
    if not w[0] > 0.0:
        return np.empty((n, m)), -np.inf, False
    Syx = np.ascontiguousarray(S[n:, :n])
    G = np.linalg.solve(Syy, Syx).T.copy()
    f = tr
    for i in range(n):
        for j in range(m):
            f -= G[i, j] * S[i, n + j]
    return G, f, True


@njit(cache=True)
def newton_secular(lam, s, delta, inv_rho, lo, hi, x, xtol):
    """Safeguarded Newton on the decreasing secular function (as frank_wolfe._safeguarded_newton)."""
    for _ in range(200):
        f, df = secular(x, lam, s, delta, inv_rho)
        if f > 0:
            lo = x
        else:
            hi = x
        if f == 0.0 or hi - lo <= xtol:
            return x
        x_new = x - f / df if df < 0 else 0.5 * (lo + hi)
        if not (lo < x_new < hi):
            x_new = 0.5 * (lo + hi)
        if abs(x_new - x) <= xtol:
            return x_new
        x = x_new
    return x


@njit(cache=True)
def newton_slope(kappa, p, r, q, trE, lo, hi, x, xtol):
    """Safeguarded Newton on the decreasing line-search slope."""
    for _ in range(200):
        f, df = slope(x, kappa, p, r, q, trE)
        if f > 0:
            lo = x
        else:
            hi = x
        if f == 0.0 or hi - lo <= xtol:
            return x
        x_new = x - f / df if df < 0 else 0.5 * (lo + hi)
        if not (lo < x_new < hi):
            x_new = 0.5 * (lo + hi)
        if abs(x_new - x) <= xtol:
            return x_new
        x = x_new
    return x


@njit(cache=True)
def secular(t, lam, s, delta, inv_rho):
    phi = 0.0
    dphi = 0.0
    for i in range(lam.shape[0]):
        q = lam[i] / (t + delta[i])
        w = s[i] * q * q
        phi += w
        dphi -= 2.0 * w / (t + delta[i])
    return inv_rho - phi ** -0.5, 0.5 * phi ** -1.5 * dphi


@njit(cache=True)
def slope(al, kappa, p, r, q, trE):
    g = trE
    dg = 0.0
    for j in range(kappa.shape[0]):
        den = 1.0 + al * kappa[j]
        num = p[j] + 2 * al * r[j] + al * al * q[j]
        t1 = (2 * r[j] + 2 * al * q[j]) * den - kappa[j] * num
        g -= t1 / (den * den)
        dg -= (2 * q[j] * den * den - 2 * kappa[j] * t1) / (den * den * den)
    return g, dg


@njit(cache=True)
def oracle(Sig, n, G, rho, tr_xx):
    """L = K Sigma K in the rank-r form (see frank_wolfe._oracle)."""
    d = Sig.shape[0]
    m = d - n
    if m == 1:
        s2 = 0.0
        for i in range(n):
            s2 += G[i, 0] * G[i, 0]
        U = np.zeros((n, 1))
        Vs = np.zeros((1, 1))
        if s2 > 0.0:
            sg = math.sqrt(s2)
            for i in range(n):
                U[i, 0] = G[i, 0] / sg
            Vs[0, 0] = sg
        else:
            U[0, 0] = 1.0
        sig2 = np.array([s2])
    else:
        U, sv, Vt = np.linalg.svd(np.ascontiguousarray(G), full_matrices=False)
        sig2 = sv * sv
        Vs = Vt.T * sv
    r = U.shape[1]
    Z = np.zeros((d, 2 * r))
    for j in range(r):
        sq = math.sqrt(1.0 + sig2[j])
        for i in range(n):
            Z[i, j] = U[i, j]
            Z[i, r + j] = U[i, j] / sq
        for i in range(m):
            Z[n + i, r + j] = -Vs[i, j] / sq
    SZ = Sig @ Z
    block = n > r
    nt = r + 1 if block else r
    lam = np.empty(nt)
    s = np.empty(nt)
    acc = 0.0
    for j in range(r):
        a = 0.0
        b = 0.0
        for i in range(d):
            a += Z[i, j] * SZ[i, j]
            b += Z[i, r + j] * SZ[i, r + j]
        acc += a
        lam[j] = 1.0 + sig2[j]
        s[j] = max(b, 0.0)
    if block:
        lam[r] = 1.0
        s[r] = max(tr_xx - acc, 0.0)
    lam1 = lam.max()
    delta = lam1 - lam
    lo = 0.0
    tot = 0.0
    for i in range(nt):
        lo = max(lo, lam[i] * math.sqrt(s[i]) / rho - delta[i])
        tot += s[i]
    hi = lam1 * math.sqrt(tot) / rho
    if lo <= 0.0:
        lo = hi * 1e-300
    t = newton_secular(lam, s, delta, 1.0 / rho, lo, hi, lo, 4 * EPS * hi)
    c0 = 1.0 / (t + delta[r]) if block else 0.0
    e = np.empty(2 * r)
    for j in range(r):
        e[j] = -c0
        e[r + j] = lam[j] / (t + delta[j])
    Ze = Z * e
    AS = Ze @ SZ.T
    A = Ze @ Z.T
    if block:
        for i in range(n):
            A[i, i] += c0
            for j in range(d):
                AS[i, j] += c0 * Sig[i, j]
    L = Sig + AS + AS.T + AS @ A
    return 0.5 * (L + L.T)


@njit(cache=True)
def gap_of(E, G, n):
    d = E.shape[0]
    m = d - n
    g = 0.0
    for i in range(n):
        g += E[i, i]
        for j in range(m):
            g -= 2.0 * G[i, j] * E[i, n + j]
    Eyy = np.ascontiguousarray(E[n:, n:])
    GE = G @ Eyy
    for i in range(n):
        for j in range(m):
            g += GE[i, j] * G[i, j]
    return g


@njit(cache=True)
def exact_step(S, E, n):
    d = S.shape[0]
    m = d - n
    if m == 1:
        a = S[n, n]
        V = np.array([[1.0 / math.sqrt(a)]])
        kappa = np.array([E[n, n] / a])
    else:
        Ly = np.linalg.cholesky(np.ascontiguousarray(S[n:, n:]))
        LiE = np.linalg.solve(Ly, np.ascontiguousarray(E[n:, n:]))
        M = np.linalg.solve(Ly, np.ascontiguousarray(LiE.T))
        kappa, Wy = np.linalg.eigh(0.5 * (M + M.T))
        V = np.ascontiguousarray(np.linalg.solve(np.ascontiguousarray(Ly.T), Wy))
    P = np.ascontiguousarray(S[:n, n:]) @ V
    Q = np.ascontiguousarray(E[:n, n:]) @ V
    p = np.zeros(m)
    rr = np.zeros(m)
    q = np.zeros(m)
    for j in range(m):
        for i in range(n):
            p[j] += P[i, j] * P[i, j]
            rr[j] += P[i, j] * Q[i, j]
            q[j] += Q[i, j] * Q[i, j]
    trE = 0.0
    trS = 0.0
    for i in range(n):
        trE += E[i, i]
        trS += S[i, i]
    if slope(1.0, kappa, p, rr, q, trE)[0] >= 0.0:
        al = 1.0
    elif slope(0.0, kappa, p, rr, q, trE)[0] <= 0.0:
        al = 0.0
    else:
        al = newton_slope(kappa, p, rr, q, trE, 0.0, 1.0, 0.0, 1e-15)
    W = np.empty((n, m))
    obj = trS + al * trE
    for j in range(m):
        den = 1.0 + al * kappa[j]
        obj -= (p[j] + 2 * al * rr[j] + al * al * q[j]) / den
        for i in range(n):
            W[i, j] = (P[i, j] + al * Q[i, j]) / den
    G = W @ np.ascontiguousarray(V.T)
    return al, G, obj


@njit(cache=True)
def fw_exact(Sig, n, rho, tol, max_iter, G_warm, warm, stall_start, stall_window, stall_slack):
    """Frank-Wolfe, exact line search, on a unit-scale problem; (S, G, obj, gap, iterations, converged)."""
    tr_xx = 0.0
    for i in range(n):
        tr_xx += Sig[i, i]
    S = Sig.copy()
    G, obj, ok = gain(S, n)
    if warm:
        S1 = oracle(Sig, n, G_warm, rho, tr_xx)
        G1, obj1, ok1 = gain(S1, n)
        if ok1 and obj1 > obj:
            S, G, obj = S1, G1, obj1
    k = 0
    prev = np.inf
    best = np.inf
    while True:
        L = oracle(Sig, n, G, rho, tr_xx)
        E = L - S
        gap = gap_of(E, G, n)
        if gap <= tol * obj:
            return S, G, obj, gap, k, True
        if k >= max_iter:
            return S, G, obj, gap, k, False
        best = min(best, gap)
        if k >= stall_start - stall_window and k % stall_window == 0:  # frank_wolfe.stall_check
            if k >= stall_start and np.isfinite(prev) and best > 0 and prev > 0:
                q = (best / prev) ** (1.0 / stall_window)
                if q >= 1.0 or k + math.log(max(tol * obj, 1e-300) / best) / math.log(q) / stall_slack > max_iter:
                    return S, G, obj, gap, k, False
            prev = best
        al, G, obj = exact_step(S, E, n)
        S = S + al * E
        S = 0.5 * (S + S.T)
        k += 1
