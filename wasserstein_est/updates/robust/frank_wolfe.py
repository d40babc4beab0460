r"""The Wasserstein distributionally robust MMSE estimator by Frank-Wolfe.

Shafieezadeh-Abadeh, Nguyen, Kuhn and Mohajerin Esfahani, "Wasserstein
Distributionally Robust Kalman Filtering", NeurIPS 2018 (arXiv 1809.08830).
Let :math:`w = (x, y) \in \mathbb R^{n+m}`, :math:`d = n + m`, with nominal
distribution :math:`\mathcal N(\mu, \Sigma)`, and let :math:`\mathcal B_\rho`
be the Gaussians within 2-Wasserstein distance :math:`\rho` of it.  The
estimator solves

.. math::

    \min_{\psi \text{ affine}} \; \max_{Q \in \mathcal B_\rho} \; E_Q \|x - \psi(y)\|^2 .

The game has a Nash equilibrium: the least-favorable distribution is
:math:`\mathcal N(\mu, S^\star)` and the estimator is its Bayes estimator
:math:`\psi^\star(y) = G(y - \mu_y) + \mu_x`, :math:`G = S^\star_{xy}
{S^\star_{yy}}^{-1}`, where :math:`S^\star` solves the convex program (the
paper's convex reformulation, its Section 3)

.. math::

    \max_{S \succeq \lambda_{\min}(\Sigma) I} \; f(S) = \mathrm{tr}\,(S_{xx} - S_{xy} S_{yy}^{-1} S_{yx})
    \quad\text{s.t.}\quad
    \mathrm{tr}\,\bigl(S + \Sigma - 2 (\Sigma^{1/2} S \Sigma^{1/2})^{1/2}\bigr) \le \rho^2 .

:math:`f` is concave with gradient :math:`D = \nabla f(S) = [I, -G]^T [I, -G]`.

Frank-Wolfe (the paper's Algorithm 2)
-------------------------------------
The linear oracle :math:`L = \arg\max_{L \in \mathcal B_\rho} \langle D, L\rangle`
is quasi-closed (the paper's Algorithm 1):

.. math::

    L = K \Sigma K, \qquad K = \gamma (\gamma I - D)^{-1}, \qquad
    \mathrm{tr}\,\bigl(\Sigma (K - I)^2\bigr) = \rho^2, \quad \gamma > \lambda_{\max}(D).

:math:`D` has rank :math:`n`: with :math:`D = W \Lambda W^T` (``W`` ``(d, n)``
orthonormal, :math:`\Lambda` the eigenvalues of :math:`I + G G^T`),
:math:`K - I = W\,\mathrm{diag}(\lambda_i / (\gamma - \lambda_i))\,W^T` and the
equation for :math:`\gamma` is the scalar secular equation
:math:`\sum_i (W^T \Sigma W)_{ii}\, \lambda_i^2 / (\gamma - \lambda_i)^2 = \rho^2`,
solved to machine precision by bracketed Newton iteration inside the paper's bracket
:math:`[\lambda_1 (1 + \sqrt{w_1^T \Sigma w_1}/\rho),\; \lambda_1 (1 + \sqrt{\mathrm{tr}\,\Sigma}/\rho)]`.
Concavity gives the duality-gap certificate

.. math:: f(S^\star) - f(S) \le \langle D, L - S \rangle ,

and the iteration stops when :math:`\langle D, L - S\rangle \le \mathrm{tol}\cdot f(S)`
(the authors' relative-gap rule).

Departures from the authors' ``Frank_Wolfe.m``
-----------------------------------------------
- ``step="exact"`` (default) maximizes :math:`f` exactly on the segment
  :math:`S + \alpha (L - S)`, :math:`\alpha \in [0, 1]`.  With the generalized
  eigendecomposition :math:`E_{yy} V = S_{yy} V \mathrm{diag}(\kappa)`,
  :math:`V^T S_{yy} V = I` (:math:`E = L - S`), the segment objective is the
  scalar rational function

  .. math:: f(S + \alpha E) = \mathrm{tr}\,S_{xx} + \alpha\,\mathrm{tr}\,E_{xx}
            - \sum_j \frac{\|p_j + \alpha q_j\|^2}{1 + \alpha \kappa_j},
            \qquad p_j = S_{xy} v_j,\; q_j = E_{xy} v_j,

  concave in :math:`\alpha`; its derivative is decreasing and its root is
  found by bracketed Newton iteration.  Measured convergence is linear (a
  1e-12 relative gap in 85-190 steps for the paper's d = 10 ... 100), as
  expected for Frank-Wolfe with line search over a strongly convex set with
  the gradient bounded away from zero (:math:`\|D\| \ge 1`; Levitin and Polyak
  1966, Garber and Hazan 2015) -- we have not proved the Gelbrich ball's strong
  convexity constant here.  The authors' step :math:`2/(k+2)`
  (``step="authors"``) converges as :math:`O(1/k)`.
- The oracle's :math:`\gamma` is computed exactly from the rank-``n``
  eigendecomposition instead of a power method plus bisection.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..._validation import check_array, check_covariance
from ...linalg import cholesky_or_raise, symmetric_part

#: Default relative duality gap.  The objective is flat at the optimum, so the
#: gain (and the filter's trajectory) is accurate only to about the square
#: root of the gap.  Measured on a 200-step trajectory of the paper's filter
#: (large time-varying perturbation, rho = 0.1; states of size ~10), the
#: largest estimate error against a 1e-13 solve is 0.55 at 1e-4 (the authors'
#: default), 1.3e-2 at 1e-6, 2.6e-3 at 1e-8, 4.5e-4 at 1e-10 and 1.2e-5 at
#: 1e-12, for 1.0, 2.7, 3.8, 4.8 and 6.5 Frank-Wolfe steps per filter step.
DEFAULT_TOL = 1e-12
DEFAULT_MAX_ITER = 10_000
STEPS = ("exact", "authors")


@dataclass(frozen=True)
class WDRResult:
    r"""The Nash equilibrium of the Wasserstein minimax MSE problem.

    The robust estimator is :math:`\psi(y) = G y + g`; the least-favorable
    distribution is :math:`\mathcal N(\mu, S)`.
    """

    S: np.ndarray  #: least-favorable covariance S*, (d, d)
    G: np.ndarray  #: gain S*_xy S*_yy^{-1}, (n, m)
    g: np.ndarray  #: intercept mu_x - G mu_y, (n,)
    mu: np.ndarray  #: nominal (and least-favorable) mean, (d,)
    objective: float  #: worst-case MSE f(S) = tr(S_xx - G S_yx)
    gap: float  #: duality-gap certificate <D, L - S> >= f(S*) - f(S)
    iterations: int  #: Frank-Wolfe steps taken
    status: str  #: "optimal" (gap met), "max_iter", or "bayes" (rho = 0)
    method: str  #: "frank-wolfe (exact)", "frank-wolfe (authors)", or an SDP solver name
    history: dict = field(default_factory=dict)  #: "objective", "gap", "step" per iteration
    timings: dict = field(default_factory=dict)  #: seconds

    @property
    def relative_gap(self) -> float:
        """gap / objective (the stopping rule)."""
        return self.gap / self.objective if self.objective > 0 else 0.0

    @property
    def posterior_cov(self) -> np.ndarray:
        r""":math:`S_{xx} - G S_{yx}`, the least-favorable conditional covariance of x given y."""
        n = self.G.shape[0]
        return symmetric_part(self.S[:n, :n] - self.G @ self.S[n:, :n])


def check_wdr_inputs(mu, Sigma, n, rho):
    """Validate the inputs of the minimax MSE problem.

    Parameters
    ----------
    mu : array-like (d,)
        Nominal mean of ``w = (x, y)``.
    Sigma : array-like (d, d)
        Nominal covariance.
    n : int
        Dimension of x.
    rho : float
        W2 radius.

    Returns
    -------
    mu : ndarray (d,)
    Sigma : ndarray (d, d)
        Symmetrized.
    n : int
    rho : float

    Raises
    ------
    ValueError
        Naming the argument: a non-finite or wrongly shaped ``mu``/``Sigma``, a ``Sigma`` that is not
        symmetric positive definite, ``n`` outside ``1 <= n < d``, or a negative or non-finite ``rho``.
    """
    muv = check_array(mu, "mu", ndim=1)
    d = muv.shape[0]
    Sig = check_covariance(Sigma, "Sigma", dim=d)
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or not 1 <= n < d:
        raise ValueError(
            f"n (the dimension of x in w = (x, y)) must be an integer with 1 <= n < d = {d}; got {n!r}"
        )
    rho_f = check_nonnegative(rho, "rho", "the W2 radius")
    cholesky_or_raise(Sig, "Sigma", indexed=False)
    return muv, symmetric_part(Sig), int(n), rho_f


def check_nonnegative(value, name: str, meaning: str) -> float:
    """``value`` as a float that is finite and >= 0 (a radius, a tolerance); else a ValueError naming ``name``."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a non-negative number ({meaning}); got {type(value).__name__}") from None
    if not np.isfinite(v) or v < 0:
        raise ValueError(f"{name} must be a finite non-negative number ({meaning}); got {value!r}")
    return v


def _check_options(tol, max_iter, step):
    try:
        tol_f = float(tol)
    except (TypeError, ValueError):
        raise ValueError(f"tol must be a positive number; got {type(tol).__name__}") from None
    if not np.isfinite(tol_f) or tol_f <= 0:
        raise ValueError(f"tol must be a finite positive number (a relative duality gap); got {tol!r}")
    if isinstance(max_iter, bool) or not isinstance(max_iter, (int, np.integer)) or max_iter < 0:
        raise ValueError(f"max_iter must be a non-negative integer; got {max_iter!r}")
    if step not in STEPS:
        raise ValueError(f"step must be 'exact' or 'authors'; got {step!r}")
    return tol_f, int(max_iter)


def bayes_gain(S: np.ndarray, n: int) -> tuple[np.ndarray, float]:
    r"""Gain :math:`G = S_{xy} S_{yy}^{-1}` and MMSE :math:`\mathrm{tr}(S_{xx} - G S_{yx})` of a joint covariance.

    Parameters
    ----------
    S : ndarray (d, d)
        Joint covariance of ``(x, y)``, x first; ``S_yy`` positive definite.
    n : int
        Dimension of x.

    Returns
    -------
    G : ndarray (n, d - n)
    mmse : float

    Raises
    ------
    numpy.linalg.LinAlgError
        If ``S_yy`` is not positive definite (no validation: an internal kernel).
    """
    L = np.linalg.cholesky(S[n:, n:])
    Z = np.linalg.solve(L, S[n:, :n])  # L^{-1} S_yx
    G = np.linalg.solve(L.T, Z).T
    return G, float(np.trace(S[:n, :n]) - np.sum(Z * Z))


def linear_oracle(Sigma: np.ndarray, G: np.ndarray, rho: float) -> tuple[np.ndarray, float]:
    r"""The paper's Algorithm 1: :math:`\arg\max \langle D, L \rangle` over the W2 ball, :math:`D = [I,-G]^T[I,-G]`.

    Parameters
    ----------
    Sigma : ndarray (d, d)
        Nominal covariance, positive definite.
    G : ndarray (n, m)
    rho : float
        Radius, positive.

    Returns
    -------
    L : ndarray (d, d)
        :math:`K \Sigma K` with :math:`K = \gamma(\gamma I - D)^{-1}` on the ball's boundary.
    gamma : float
        The multiplier :math:`\gamma > \lambda_{\max}(D)`.

    Raises
    ------
    ValueError
        Never for valid inputs; an internal kernel (no validation: ``rho > 0`` and a positive definite
        ``Sigma`` are the caller's, as in :func:`wdr_frank_wolfe`).
    """
    n = G.shape[0]
    U = np.vstack([np.eye(n), -G.T])  # D = U U^T, (d, n)
    lam, V = np.linalg.eigh(U.T @ U)  # eigenvalues of I + G G^T, all >= 1
    W = (U @ V) / np.sqrt(lam)  # orthonormal eigenvectors of D for lam
    B = Sigma @ W
    M = symmetric_part(W.T @ B)
    s = np.clip(np.diag(M), 0.0, None)
    lam1, s1 = lam[-1], s[-1]

    lo = lam1 * (1.0 + np.sqrt(s1) / rho)
    hi = lam1 * (1.0 + np.sqrt(np.trace(Sigma)) / rho)
    gamma = _secular_root(lam, s, rho, lo, hi)
    c = lam / (gamma - lam)
    Wc = W * c
    L = Sigma + Wc @ B.T + B @ Wc.T + Wc @ M @ Wc.T
    return symmetric_part(L), float(gamma)


def _safeguarded_newton(fun, lo: float, hi: float, x: float, xtol: float) -> float:
    """Root of a decreasing ``fun`` (returning value and derivative) in [lo, hi]: Newton, bisection when it leaves the bracket."""
    for _ in range(100):
        f, df = fun(x)
        if f > 0:
            lo = x
        else:
            hi = x
        if f == 0.0 or hi - lo <= xtol:
            return x
        x_new = x - f / df if df < 0 else 0.5 * (lo + hi)
        if not lo < x_new < hi:
            x_new = 0.5 * (lo + hi)
        if abs(x_new - x) <= xtol:
            return x_new
        x = x_new
    return x


def _secular_root(lam: np.ndarray, s: np.ndarray, rho: float, lo: float, hi: float) -> float:
    r"""Solve :math:`\sum_i s_i \lambda_i^2/(\gamma - \lambda_i)^2 = \rho^2` for :math:`\gamma \in [lo, hi]`.

    Newton on :math:`\rho^{-1} - \varphi(\gamma)^{-1/2}` (decreasing, and linear in :math:`\gamma` when one
    term dominates), safeguarded by the bracket.
    """

    def fun(gamma):
        c = lam / (gamma - lam)
        phi = s @ c**2
        dphi = -2.0 * (s @ (c**2 / (gamma - lam)))
        return 1.0 / rho - phi**-0.5, 0.5 * phi**-1.5 * dphi

    return _safeguarded_newton(fun, lo, hi, lo, 4 * np.finfo(float).eps * hi)


def _exact_step(S: np.ndarray, E: np.ndarray, n: int) -> tuple[float, np.ndarray, float]:
    r"""argmax over :math:`\alpha \in [0, 1]` of the concave :math:`f(S + \alpha E)` (see the module docstring).

    Returns :math:`\alpha`, and the gain and objective at :math:`S + \alpha E` from the same
    decomposition: :math:`G = (P + \alpha Q)\,\mathrm{diag}(1/(1 + \alpha\kappa))\,V^T`.
    """
    Ly = np.linalg.cholesky(S[n:, n:])
    Li_E = np.linalg.solve(Ly, E[n:, n:])
    kappa, Wy = np.linalg.eigh(symmetric_part(np.linalg.solve(Ly, Li_E.T)))  # L^-1 E_yy L^-T
    V = np.linalg.solve(Ly.T, Wy)  # E_yy V = S_yy V diag(kappa), V^T S_yy V = I
    P = S[:n, n:] @ V
    Q = E[:n, n:] @ V
    p = np.sum(P * P, axis=0)
    r = np.sum(P * Q, axis=0)
    q = np.sum(Q * Q, axis=0)
    trE = np.trace(E[:n, :n])

    def slope(a):  # d/da f(S + a E) and its derivative; den > 0 on [0, 1]
        den = 1.0 + a * kappa
        num = p + 2 * a * r + a * a * q
        dnum = 2 * r + 2 * a * q
        t1 = dnum * den - kappa * num
        return trE - np.sum(t1 / den**2), -np.sum((2 * q * den**2 - 2 * kappa * t1) / den**3)

    if slope(1.0)[0] >= 0.0:
        a = 1.0
    elif slope(0.0)[0] <= 0.0:
        a = 0.0
    else:
        a = _safeguarded_newton(slope, 0.0, 1.0, 0.0, 1e-15)
    den = 1.0 + a * kappa
    G = ((P + a * Q) / den) @ V.T
    obj = float(np.trace(S[:n, :n]) + a * trE - np.sum((p + 2 * a * r + a * a * q) / den))
    return a, G, obj


def wdr_frank_wolfe(
    mu,
    Sigma,
    n: int,
    rho: float,
    *,
    tol: float = DEFAULT_TOL,
    max_iter: int = DEFAULT_MAX_ITER,
    step: str = "exact",
) -> WDRResult:
    r"""Solve the Wasserstein minimax MSE problem by Frank-Wolfe (the paper's Algorithm 2).

    Parameters
    ----------
    mu : array-like (d,)
        Nominal mean of :math:`w = (x, y)`, x first.
    Sigma : array-like (d, d)
        Nominal covariance, symmetric positive definite.
    n : int
        Dimension of x (``1 <= n < d``); y has ``m = d - n`` entries.
    rho : float
        W2 radius, ``>= 0``.  ``rho = 0`` returns the Bayes (Kalman)
        estimator of :math:`\mathcal N(\mu, \Sigma)` with zero iterations.
    tol : float, default 1e-12
        Relative duality gap :math:`\langle D, L - S\rangle / f(S)` at which to
        stop.  See :data:`~wasserstein_est.updates.robust.frank_wolfe.DEFAULT_TOL` for why it is this small.
    max_iter : int, default 10000
        Frank-Wolfe steps at most; when reached, ``status`` is ``"max_iter"``
        (the result is still feasible and its certificate ``gap`` valid).
    step : {"exact", "authors"}
        ``"exact"`` line search (linear convergence) or the authors'
        :math:`\alpha_k = 2/(k+2)`.

    Returns
    -------
    WDRResult
        :math:`S^\star`, :math:`G`, :math:`g`, the worst-case MSE, the gap
        certificate, the iteration count and the per-iteration history.

    Raises
    ------
    ValueError
        On a non-finite or mis-shaped ``mu``/``Sigma``, a ``Sigma`` that is not
        symmetric positive definite, ``n`` outside ``[1, d)``, a negative
        ``rho``, or bad ``tol``/``max_iter``/``step``.

    Examples
    --------
    ``rho = 0`` is the Bayes estimator :math:`G = \Sigma_{xy} \Sigma_{yy}^{-1}`; a positive radius
    costs worst-case MSE, certified by the duality gap:

    >>> import numpy as np
    >>> from wasserstein_est import wdr_frank_wolfe
    >>> Sigma = np.array([[2.0, 0.5, 0.3], [0.5, 1.0, 0.2], [0.3, 0.2, 1.5]])
    >>> bayes = wdr_frank_wolfe(np.zeros(3), Sigma, 2, 0.0)
    >>> bayes.status, bayes.iterations, bool(np.allclose(bayes.G, Sigma[:2, 2:] / Sigma[2, 2]))
    ('bayes', 0, True)
    >>> robust = wdr_frank_wolfe(np.zeros(3), Sigma, 2, 0.5)
    >>> robust.status, bool(robust.objective > bayes.objective), bool(robust.relative_gap <= 1e-12)
    ('optimal', True, True)
    """
    import time

    t0 = time.perf_counter()
    muv, Sig, n, rho = check_wdr_inputs(mu, Sigma, n, rho)
    tol, max_iter = _check_options(tol, max_iter, step)
    method = f"frank-wolfe ({step})"
    S = Sig.copy()
    G, obj = bayes_gain(S, n)
    if rho == 0.0:
        return WDRResult(S, G, muv[:n] - G @ muv[n:], muv, obj, 0.0, 0, "bayes", method,
                         {"objective": np.array([obj]), "gap": np.array([0.0]), "step": np.array([])},
                         {"total": time.perf_counter() - t0})
    objs, gaps, steps = [], [], []
    status = "max_iter"
    k = 0
    while True:
        L, _ = linear_oracle(Sig, G, rho)
        E = L - S
        Dfac = np.vstack([np.eye(n), -G.T])  # D = Dfac Dfac^T
        gap = float(np.sum((Dfac.T @ E) * Dfac.T))  # <D, L - S> = tr(Dfac^T E Dfac)
        objs.append(obj)
        gaps.append(gap)
        if gap <= tol * obj:
            status = "optimal"
            break
        if k >= max_iter:
            break
        if step == "exact":
            alpha, G, obj = _exact_step(S, E, n)
            S = symmetric_part(S + alpha * E)
        else:
            alpha = 2.0 / (k + 2.0)
            S = symmetric_part(S + alpha * E)
            G, obj = bayes_gain(S, n)
        steps.append(alpha)
        k += 1
    history = {"objective": np.array(objs), "gap": np.array(gaps), "step": np.array(steps)}
    return WDRResult(S, G, muv[:n] - G @ muv[n:], muv, obj, max(gap, 0.0), k, status, method, history,
                     {"total": time.perf_counter() - t0})


def _batched_newton(fun, lo, hi, x, xtol, active):
    """:func:`_safeguarded_newton` on arrays (B,): every entry is an independent decreasing scalar function."""
    lo, hi, x = lo.copy(), hi.copy(), x.copy()
    todo = active.copy()
    for _ in range(100):
        f, df = fun(x)
        pos = f > 0
        lo = np.where(pos & todo, x, lo)
        hi = np.where(~pos & todo, x, hi)
        done = (f == 0.0) | (hi - lo <= xtol)
        with np.errstate(divide="ignore", invalid="ignore"):
            x_new = np.where(df < 0, x - f / df, 0.5 * (lo + hi))
        x_new = np.where((x_new > lo) & (x_new < hi), x_new, 0.5 * (lo + hi))
        done |= np.abs(x_new - x) <= xtol
        x = np.where(todo & ~done, x_new, np.where(todo & done & (np.abs(x_new - x) <= xtol), x_new, x))
        todo &= ~done
        if not todo.any():
            break
    return x


def wdr_frank_wolfe_batch(mu, Sigma, n: int, rho, *, tol: float = DEFAULT_TOL,
                          max_iter: int = DEFAULT_MAX_ITER) -> dict:
    r""":func:`wdr_frank_wolfe` (exact line search) for a stack of problems sharing ``n`` and ``rho``.

    The same iterations as the single-problem solver, batched over a leading
    axis (each problem stops at its own certificate), so that Monte Carlo
    campaigns pay NumPy's per-call overhead once per iteration, not once per
    problem.

    Parameters
    ----------
    mu : array-like (B, d)
    Sigma : array-like (B, d, d)
        Each symmetric positive definite (checked by Cholesky).
    n, tol, max_iter
        As :func:`wdr_frank_wolfe`.
    rho : float or array-like (B,)
        One radius, or one per problem (each ``>= 0``).

    Returns
    -------
    dict
        ``S`` (B, d, d), ``G`` (B, n, m), ``objective`` (B,), ``gap`` (B,),
        ``iterations`` (B,), ``converged`` (B,) bool.

    Raises
    ------
    ValueError
        On mis-shaped input, a ``Sigma`` that is not positive definite, or a bad ``n``/``rho``/``tol``.
    """
    muv = check_array(mu, "mu", ndim=2)
    B, d = muv.shape
    Sig = check_array(Sigma, "Sigma", shape=(B, d, d))
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or not 1 <= n < d:
        raise ValueError(f"n (the dimension of x in w = (x, y)) must be an integer with 1 <= n < d = {d}; got {n!r}")
    rho = np.broadcast_to(np.asarray(rho, dtype=float), (B,)).copy()
    if not np.all(np.isfinite(rho)) or np.any(rho < 0):
        raise ValueError(f"rho must be finite non-negative numbers (the W2 radii); got {rho!r}")
    tol, max_iter = _check_options(tol, max_iter, "exact")
    rho_safe = np.where(rho > 0, rho, 1.0)
    Sig = symmetric_part(Sig)
    cholesky_or_raise(Sig, "Sigma")
    S = Sig.copy()
    G, obj = _batch_gain(S, n)
    iters = np.zeros(B, dtype=int)
    gap = np.zeros(B)
    converged = rho == 0.0
    eye_n = np.broadcast_to(np.eye(n), (B, n, n))
    trSig = np.trace(Sig, axis1=1, axis2=2)
    eps4 = 4 * np.finfo(float).eps
    for k in range(max_iter + 1):
        if converged.all():
            break
        active = ~converged
        # --- linear oracle (Algorithm 1), batched
        U = np.concatenate([eye_n, -np.swapaxes(G, 1, 2)], axis=1)  # (B, d, n)
        lam, V = np.linalg.eigh(np.swapaxes(U, 1, 2) @ U)
        W = (U @ V) / np.sqrt(lam)[:, None, :]
        BW = Sig @ W
        M = symmetric_part(np.swapaxes(W, 1, 2) @ BW)
        s = np.clip(np.diagonal(M, axis1=1, axis2=2), 0.0, None)
        lam1, s1 = lam[:, -1], s[:, -1]
        lo = lam1 * (1.0 + np.sqrt(s1) / rho_safe)
        hi = lam1 * (1.0 + np.sqrt(trSig) / rho_safe)

        def secular(gamma):
            c = lam / (gamma[:, None] - lam)
            phi = np.sum(s * c**2, axis=1)
            dphi = -2.0 * np.sum(s * c**2 / (gamma[:, None] - lam), axis=1)
            return 1.0 / rho_safe - phi**-0.5, 0.5 * phi**-1.5 * dphi

        gamma = _batched_newton(secular, lo, hi, lo, eps4 * hi, active)
        c = lam / (gamma[:, None] - lam)
        Wc = W * c[:, None, :]
        WcBt = Wc @ np.swapaxes(BW, 1, 2)
        L = symmetric_part(Sig + WcBt + np.swapaxes(WcBt, 1, 2) + Wc @ M @ np.swapaxes(Wc, 1, 2))
        E = L - S
        gap = np.einsum("bij,bjk,bki->b", np.swapaxes(U, 1, 2), E, U)
        newly = active & (gap <= tol * obj)
        converged |= newly
        active = ~converged
        if not active.any() or k == max_iter:
            break
        # --- exact line search, batched
        Ly = np.linalg.cholesky(S[:, n:, n:])
        LiE = np.linalg.solve(Ly, E[:, n:, n:])
        kappa, Wy = np.linalg.eigh(symmetric_part(np.linalg.solve(Ly, np.swapaxes(LiE, 1, 2))))
        Vy = np.linalg.solve(np.swapaxes(Ly, 1, 2), Wy)
        P = S[:, :n, n:] @ Vy
        Qm = E[:, :n, n:] @ Vy
        p, r, q = np.sum(P * P, axis=1), np.sum(P * Qm, axis=1), np.sum(Qm * Qm, axis=1)
        trE = np.trace(E[:, :n, :n], axis1=1, axis2=2)

        def slope(a):
            den = 1.0 + a[:, None] * kappa
            num = p + 2 * a[:, None] * r + a[:, None] ** 2 * q
            t1 = (2 * r + 2 * a[:, None] * q) * den - kappa * num
            return trE - np.sum(t1 / den**2, axis=1), -np.sum((2 * q * den**2 - 2 * kappa * t1) / den**3, axis=1)

        zeros, ones = np.zeros(B), np.ones(B)
        s1_, _ = slope(ones)
        s0_, _ = slope(zeros)
        interior = active & (s1_ < 0) & (s0_ > 0)
        alpha = np.where(s1_ >= 0, 1.0, 0.0)
        if interior.any():
            alpha = np.where(interior, _batched_newton(slope, zeros, ones, zeros, 1e-15, interior), alpha)
        alpha = np.where(active, alpha, 0.0)
        S = symmetric_part(S + alpha[:, None, None] * E)
        G_new, obj_new = _batch_gain(S, n)
        G = np.where(active[:, None, None], G_new, G)
        obj = np.where(active, obj_new, obj)
        iters += active
    return {"S": S, "G": G, "objective": obj, "gap": np.clip(gap, 0.0, None), "iterations": iters,
            "converged": converged}


def _batch_gain(S: np.ndarray, n: int):
    L = np.linalg.cholesky(S[:, n:, n:])
    Z = np.linalg.solve(L, S[:, n:, :n])
    G = np.swapaxes(np.linalg.solve(np.swapaxes(L, 1, 2), Z), 1, 2)
    return G, np.trace(S[:, :n, :n], axis1=1, axis2=2) - np.sum(Z * Z, axis=(1, 2))
