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
- The oracle's :math:`\gamma` is computed exactly instead of by a power method plus bisection, from
  the thin SVD of the gain (:func:`_oracle`: :math:`D` has at most ``min(n, m) + 1`` distinct nonzero
  eigenvalues, so the secular equation has that many terms and :math:`K - I` is a rank-``2 min(n, m)``
  update of a multiple of the x-block identity; for a scalar y all of it is closed form), solved for
  :math:`t = \gamma - \lambda_1` so that a large radius (:math:`t \sim 1/\rho`) loses no digits.
- Every solve runs at unit scale (:func:`~wasserstein_est.updates.robust.frank_wolfe.unit_scale`, an exact power of 4 of :math:`\mathrm{tr}\,\Sigma/d`):
  the gain does not depend on the units, bit for bit under powers of 4 and to round-off otherwise.
- ``warm_start``: a gain (the previous filter step's) whose oracle answer :math:`L(G_0)`, a feasible
  point, starts the iteration when it beats :math:`\Sigma`.  The stopping rule is unchanged.
- The stall rule (:class:`_Stall`): Frank-Wolfe's linear rate degrades as the radius grows past the
  covariance's scale (measured on d = 3 ... 10: 6-19 steps at rho = 0.1-1, 50-430 at 10, 800-2500 at 100,
  and more than 10^4 from 1e3 on); a problem whose measured rate cannot reach the tolerance within
  ``max_iter`` is stopped early with status ``"max_iter"`` (and a valid certificate) instead of running to
  the limit.  Callers must not use such an answer: :func:`~wasserstein_est.wdr_update`
  falls back to the SDP or raises.
- Large radii: Frank-Wolfe's rate degrades with the radius because the scaled ball
  :math:`\mathcal B_\rho / \rho^2` tends to the spectraplex :math:`\{X \succeq 0: \mathrm{tr}\,X \le 1\}`, whose
  flat faces leave the maximizer undetermined to leading order; the gain is decided by the
  :math:`O(\rho)` terms.  From :data:`~wasserstein_est.updates.robust.frank_wolfe.GAIN_SPACE_RADIUS` on (unit scale) the default solver minimizes the
  oracle's value over the gain instead (:func:`~wasserstein_est.updates.robust.frank_wolfe.gain_space_solve`, convex, O(1) in the coordinates
  :math:`G \rho / \sqrt{\mathrm{tr}\,\Sigma_{xx}}`) from the leading-order closed form
  (:func:`~wasserstein_est.updates.robust.frank_wolfe.asymptotic_gain`), with its own duality-gap certificate; a Frank-Wolfe run stopped by the stall rule
  below that radius is finished the same way.  Beyond :data:`~wasserstein_est.updates.robust.frank_wolfe.MAX_UNIT_RADIUS` the call raises ValueError.  (A
  relative gap of 1e-12 pins Frank-Wolfe's gain only to ~3e-7 rho relative at radius rho: at 1e3 its
  "optimal" gains were 1e-4 off; the gain-space root's are accurate to round-off.)
- The secular equation's gaps :math:`\lambda_1 - \lambda_i` are taken from the squared singular values
  (:math:`\sigma_1^2 - \sigma_i^2`), not as differences of :math:`1 + \sigma^2` (which rounds away
  :math:`\sigma^2 < \varepsilon`, a relative error ~eps * rho in the oracle at radius rho).
- Backends: the NumPy iteration, and the same iteration compiled by Numba
  (:mod:`wasserstein_est.updates.robust._fw_numba`, when installed; the filter loops use it), which a small
  problem needs: NumPy's ~1 us per call times ~40 calls an iteration is most of an update's cost at
  d = 10 (the profile is in ``benchmarks/bench_wdr_filter.py``'s notes).
"""

from __future__ import annotations

import functools
import math
import time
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
BACKENDS = ("auto", "numpy", "numba")
#: The stall rule (:class:`_Stall`): first check at this iteration, then every STALL_WINDOW iterations.
STALL_START = 200
STALL_WINDOW = 100
#: The stall rule stops a problem only if even this many times its measured rate would not reach the tolerance.
STALL_SLACK = 3.0
#: From this radius on (at unit scale, :func:`~wasserstein_est.updates.robust.frank_wolfe.unit_scale`) the default solver (``step="exact"``) works in
#: gain space (:func:`~wasserstein_est.updates.robust.frank_wolfe.gain_space_solve`) from the large-radius closed form (:func:`~wasserstein_est.updates.robust.frank_wolfe.asymptotic_gain`): Frank-Wolfe
#: needs 250 steps at 10, ~1600 at 100 and stalls from 1e3 on, the gain-space root 10-100 oracle calls.
GAIN_SPACE_RADIUS = 10.0
#: The largest radius (at unit scale) solved.  The gain-space solve's gain matches the closed form's
#: O(1/rho) expansion to round-off up to 1e14 (measured, d = 3 ... 10); but the gain changes the worst-case
#: MSE (~rho^2) only by O(1), a relative 1/rho^2 = 1e-24 here, far below float64's resolution of it, so no
#: certificate can tell gains apart; beyond, the call raises ValueError (the gain is then within 1e-12 of
#: zero relative to the nominal one, and :func:`~wasserstein_est.updates.robust.frank_wolfe.asymptotic_gain` is accurate to O(1 / rho)).
MAX_UNIT_RADIUS = 1e12
#: The gain-space root is accepted when its gradient (in the O(1) coordinates H = G rho / sqrt(tr Sigma_xx))
#: is below this, besides the duality-gap certificate.
GAIN_GRAD_TOL = 1e-9


@functools.lru_cache(maxsize=1)
def compiled_kernel():
    """The Numba-compiled Frank-Wolfe iteration (:func:`._fw_numba.fw_exact`), or None without Numba.

    Imported (and compiled, or loaded from Numba's cache) on first use, so that ``import wasserstein_est``
    does not load Numba.  ``WASSERSTEIN_EST_NUMBA=0`` in the environment turns it off.
    """
    import os

    if os.environ.get("WASSERSTEIN_EST_NUMBA", "1") == "0":
        return None
    try:
        from ._fw_numba import fw_exact
    except ImportError:
        return None
    return fw_exact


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
    Sig = check_sigma(Sigma, d)
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or not 1 <= n < d:
        raise ValueError(
            f"n (the dimension of x in w = (x, y)) must be an integer with 1 <= n < d = {d}; got {n!r}"
        )
    rho_f = check_nonnegative(rho, "rho", "the W2 radius")
    cholesky_or_raise(Sig, "Sigma", indexed=False)
    return muv, symmetric_part(Sig), int(n), rho_f


def check_sigma(Sigma, dim: int | None = None) -> np.ndarray:
    """``Sigma`` (or a stack) checked finite, real, square and symmetric (relative 1e-9); a ValueError otherwise."""
    try:
        return check_covariance(Sigma, "Sigma", dim=dim)
    except ValueError as exc:
        raise ValueError(str(exc).replace("pass symmetrize=True to repair",
                                          "pass (Sigma + Sigma.T) / 2 if that is what is meant")) from None


def check_nonnegative(value, name: str, meaning: str) -> float:
    """``value`` as a float that is finite and >= 0 (a radius, a tolerance); else a ValueError naming ``name``.

    Only real numbers are accepted (int, float, NumPy scalars and 0-d arrays of them): a string such as
    ``'0.1'``, a bool or a complex number is refused, not converted.
    """
    v = value.item() if isinstance(value, np.ndarray) and value.ndim == 0 else value
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name} must be a non-negative number ({meaning}), e.g. 0.1; got {type(value).__name__} "
                         f"{value!r}")
    v = float(v)
    if not np.isfinite(v) or v < 0:
        raise ValueError(f"{name} must be a finite non-negative number ({meaning}); got {value!r}")
    return v


def check_fw_options(tol, max_iter, step):
    """Validate Frank-Wolfe's ``tol`` (> 0), ``max_iter`` (int >= 0) and ``step``; returns ``(tol, max_iter)``."""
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
    if S.shape[0] - n == 1:  # scalar y: no factorization
        Sxy = S[:n, n:]
        G = Sxy / S[n, n]
        return G, float(np.trace(S[:n, :n]) - np.sum(G * Sxy))
    L = np.linalg.cholesky(S[n:, n:])
    Z = np.linalg.solve(L, S[n:, :n])  # L^{-1} S_yx
    G = np.linalg.solve(L.T, Z).T
    return G, float(np.trace(S[:n, :n]) - np.sum(Z * Z))


def _gain_directions(G: np.ndarray):
    r"""Thin SVD :math:`G = \bar U \mathrm{diag}(\sigma) \bar V^T`: ``U`` (n, r), ``sigma2`` (r,), ``Vs`` = :math:`\bar V \mathrm{diag}(\sigma)` (m, r), r = min(n, m).

    For a column G (m = 1) in closed form.
    """
    n, m = G.shape
    if m == 1:
        g = G[:, 0]
        s2 = float(g @ g)
        if s2 > 0.0:
            s = math.sqrt(s2)
            return (g / s)[:, None], np.array([s2]), np.array([[s]])
        U = np.zeros((n, 1))
        U[0, 0] = 1.0
        return U, np.zeros(1), np.zeros((1, 1))
    U, sv, Vt = np.linalg.svd(G, full_matrices=False)
    return U, sv * sv, Vt.T * sv


def _secular_t(lam, s, lam1, rho, delta=None):
    r"""The root :math:`t = \gamma - \lambda_1 > 0` of :math:`\sum_i s_i \lambda_i^2 / (t + \lambda_1 - \lambda_i)^2 = \rho^2`.

    In :math:`t` rather than :math:`\gamma`: at a large radius :math:`\gamma - \lambda_1 \sim \rho^{-1}`
    and :math:`\gamma - \lambda_i` would lose its digits to cancellation.  Safeguarded Newton on the
    decreasing :math:`\rho^{-1} - \varphi(t)^{-1/2}` (linear in :math:`t` when one term dominates) inside
    the bracket :math:`\max_i(\lambda_i \sqrt{s_i}/\rho - \delta_i) \le t \le \lambda_1 \sqrt{\sum_i s_i}/\rho`.
    ``lam``, ``s`` are Python lists (a few terms) or arrays; ``delta`` the gaps :math:`\lambda_1 - \lambda_i`
    if the caller has them more accurately than the differences (at a large radius :math:`\lambda_i =
    1 + \sigma_i^2` with :math:`\sigma_i^2 \sim \rho^{-2}` below the rounding of 1).
    """
    if delta is None:
        delta = [lam1 - li for li in lam]
    lo = max(max(li * math.sqrt(si) / rho - di for li, si, di in zip(lam, s, delta)), 0.0)
    hi = lam1 * math.sqrt(sum(s)) / rho
    inv_rho = 1.0 / rho

    def fun(t):
        phi = dphi = 0.0
        for li, si, di in zip(lam, s, delta):
            q = li / (t + di)
            w = si * q * q
            phi += w
            dphi -= 2.0 * w / (t + di)
        return inv_rho - phi**-0.5, 0.5 * phi**-1.5 * dphi

    if lo <= 0.0:
        lo = hi * 1e-300
    return _safeguarded_newton(fun, lo, hi, lo, 4 * np.finfo(float).eps * hi)


def _oracle(Sig: np.ndarray, n: int, G: np.ndarray, rho: float, tr_xx: float):
    r"""The linear oracle :math:`L = K \Sigma K` (the paper's Algorithm 1) in the rank-``r`` form.

    With :math:`G = \bar U \mathrm{diag}(\sigma) \bar V^T`, :math:`D = [I, -G]^T [I, -G]` has the
    eigenvalues :math:`\lambda_j = 1 + \sigma_j^2` on :math:`w_j = [\bar u_j; -\sigma_j \bar v_j] / \sqrt{\lambda_j}`,
    1 on :math:`\{[z; 0]: z \perp \bar U\}` and 0 elsewhere, so

    .. math:: K - I = c_0 \begin{bmatrix} I - \bar U \bar U^T & 0 \\ 0 & 0 \end{bmatrix}
              + \sum_j c_j w_j w_j^T, \qquad c_j = \frac{\lambda_j}{\gamma - \lambda_j},\;
              c_0 = \frac{1}{\gamma - 1},

    and the secular equation has ``r + 1`` terms (:math:`s_0 = \mathrm{tr}\,\Sigma_{xx} - \mathrm{tr}\,\bar U^T
    \Sigma_{xx} \bar U`, :math:`s_j = w_j^T \Sigma w_j`).  Returns ``L`` and :math:`\gamma`.
    """
    d = Sig.shape[0]
    U, sig2, Vs = _gain_directions(G)
    r = U.shape[1]
    lam = 1.0 + sig2
    Z = np.zeros((d, 2 * r))
    Z[:n, :r] = U
    Z[:n, r:] = U / np.sqrt(lam)
    Z[n:, r:] = -Vs / np.sqrt(lam)
    SZ = Sig @ Z
    ZSZ = np.sum(Z * SZ, axis=0)
    s = np.clip(ZSZ[r:], 0.0, None).tolist()
    lam_l = lam.tolist()
    block = n > r  # the eigenvalue 1 on x-directions orthogonal to range(G)
    if block:
        s0 = max(tr_xx - float(np.sum(ZSZ[:r])), 0.0)
        lam_l.append(1.0)
        s.append(s0)
    lam1 = max(lam_l)
    # the gaps from the squared singular values: 1 + sigma^2 loses sigma^2 < eps to rounding
    sig_l = sig2.tolist() + ([0.0] if block else [])
    top = max(sig_l)
    delta = [top - v for v in sig_l]
    t = _secular_t(lam_l, s, lam1, rho, delta)
    c = [li / (t + di) for li, di in zip(lam_l, delta)]
    c0 = c.pop() if block else 0.0
    e = np.empty(2 * r)
    e[:r] = -c0
    e[r:] = c
    Ze = Z * e
    AS = Ze @ SZ.T  # (K - I) Sigma, without the c0 J part
    if block:
        AS[:n] += c0 * Sig[:n]
    A = Ze @ Z.T
    if block:
        A[:n, :n] += c0 * np.eye(n)
    L = Sig + AS + AS.T + AS @ A
    return symmetric_part(L), lam1 + t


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
        ``Sigma`` are the caller's, as in :func:`~wasserstein_est.wdr_frank_wolfe`).
    """
    n = G.shape[0]
    return _oracle(Sigma, n, G, float(rho), float(np.trace(Sigma[:n, :n])))


def _safeguarded_newton(fun, lo: float, hi: float, x: float, xtol: float) -> float:
    """Root of a decreasing ``fun`` (returning value and derivative) in [lo, hi]: Newton, bisection when it leaves the bracket."""
    for _ in range(200):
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


def _exact_step(S: np.ndarray, E: np.ndarray, n: int) -> tuple[float, np.ndarray, float]:
    r"""argmax over :math:`\alpha \in [0, 1]` of the concave :math:`f(S + \alpha E)` (see the module docstring).

    Returns :math:`\alpha`, and the gain and objective at :math:`S + \alpha E` from the same
    decomposition: :math:`G = (P + \alpha Q)\,\mathrm{diag}(1/(1 + \alpha\kappa))\,V^T`.  For a scalar y
    the decomposition is a division.
    """
    m = S.shape[0] - n
    if m == 1:
        a = S[n, n]
        V = np.array([[1.0 / math.sqrt(a)]])
        kappa = [E[n, n] / a]
    else:
        Ly = np.linalg.cholesky(S[n:, n:])
        Li_E = np.linalg.solve(Ly, E[n:, n:])
        kap, Wy = np.linalg.eigh(symmetric_part(np.linalg.solve(Ly, Li_E.T)))  # L^-1 E_yy L^-T
        V = np.linalg.solve(Ly.T, Wy)  # E_yy V = S_yy V diag(kappa), V^T S_yy V = I
        kappa = kap.tolist()
    P = S[:n, n:] @ V
    Q = E[:n, n:] @ V
    p = np.sum(P * P, axis=0).tolist()
    r = np.sum(P * Q, axis=0).tolist()
    q = np.sum(Q * Q, axis=0).tolist()
    trE = float(np.trace(E[:n, :n]))
    terms = list(zip(kappa, p, r, q))

    def slope(al):  # d/da f(S + a E) and its derivative; den > 0 on [0, 1]
        g = trE
        dg = 0.0
        for kj, pj, rj, qj in terms:
            den = 1.0 + al * kj
            num = pj + 2 * al * rj + al * al * qj
            t1 = (2 * rj + 2 * al * qj) * den - kj * num
            g -= t1 / (den * den)
            dg -= (2 * qj * den * den - 2 * kj * t1) / (den * den * den)
        return g, dg

    if slope(1.0)[0] >= 0.0:
        al = 1.0
    elif slope(0.0)[0] <= 0.0:
        al = 0.0
    else:
        al = _safeguarded_newton(slope, 0.0, 1.0, 0.0, 1e-15)
    den = 1.0 + al * np.array(kappa)
    G = ((P + al * Q) / den) @ V.T
    obj = float(np.trace(S[:n, :n]) + al * trE - np.sum((np.array(p) + 2 * al * np.array(r) + al * al * np.array(q)) / den))
    return al, G, obj


def _gap(E: np.ndarray, G: np.ndarray, n: int) -> float:
    r""":math:`\langle D, E \rangle = \mathrm{tr}([I, -G] E [I, -G]^T)` without forming D."""
    Exy = E[:n, n:]
    return float(np.trace(E[:n, :n]) - 2.0 * np.sum(G * Exy) + np.sum((G @ E[n:, n:]) * G))


def unit_scale(Sigma: np.ndarray) -> float:
    r"""A power of 4 near :math:`\mathrm{tr}\,\Sigma / d`: dividing by it (and :math:`\rho` by its exact root) is exact.

    The minimax problem is homogeneous: :math:`(\Sigma, \rho) \to (s\Sigma, \sqrt s \rho)` maps
    :math:`S^\star \to s S^\star` and keeps :math:`G`; the solvers work at unit scale so that their
    tolerances and brackets do not depend on the units.
    """
    v = float(np.trace(Sigma)) / Sigma.shape[0]
    return 4.0 ** round(math.log(v, 4.0))


def _fw_iterate(Sig, n, rho, tol, max_iter, step, G_warm, record):
    """Frank-Wolfe on the unit-scale problem; returns S, G, obj, gap, iterations, status, history lists."""
    tr_xx = float(np.trace(Sig[:n, :n]))
    S = Sig
    G, obj = bayes_gain(S, n)
    if G_warm is not None:  # warm start: the oracle's answer to the previous gain is feasible here
        S1 = _oracle(Sig, n, G_warm, rho, tr_xx)[0]
        try:
            G1, obj1 = bayes_gain(S1, n)
        except np.linalg.LinAlgError:
            obj1 = -np.inf
        if obj1 > obj:
            S, G, obj = S1, G1, obj1
    objs, gaps, steps = [], [], []
    k = 0
    stall = [math.inf, math.inf]
    while True:
        L = _oracle(Sig, n, G, rho, tr_xx)[0]
        E = L - S
        gap = _gap(E, G, n)
        if record:
            objs.append(obj)
            gaps.append(gap)
        if gap <= tol * obj:
            return S, G, obj, gap, k, "optimal", (objs, gaps, steps)
        if k >= max_iter or stall_check(k, gap, stall, tol * obj, max_iter):
            return S, G, obj, gap, k, "max_iter", (objs, gaps, steps)
        if step == "exact":
            alpha, G, obj = _exact_step(S, E, n)
            S = symmetric_part(S + alpha * E)
        else:
            alpha = 2.0 / (k + 2.0)
            S = symmetric_part(S + alpha * E)
            G, obj = bayes_gain(S, n)
        if record:
            steps.append(alpha)
        k += 1


def asymptotic_gain(Sigma: np.ndarray, n: int, rho: float) -> np.ndarray:
    r"""The robust gain to leading order at a large radius: :math:`G \approx \sqrt{\mathrm{tr}\,\Sigma_{xx}}\, \Sigma_{xx}^{-1} \Sigma_{xy} / \rho`.

    Derivation.  For a gain :math:`G`, with :math:`A = [I, -G]`, :math:`N = A A^T = I + G G^T` and
    :math:`Q = A \Sigma A^T` (the error covariance of :math:`G` under the nominal), the linear oracle's value
    (the worst case of :math:`G` over the Gelbrich ball) is, by the push-through identity,

    .. math:: \varphi(G) = \gamma^2\, \mathrm{tr}\big((\gamma I - N)^{-2} Q\big), \qquad
              \mathrm{tr}\big(N (\gamma I - N)^{-2} Q\big) = \rho^2, \quad \gamma > \lambda_{\max}(N),

    and the robust gain minimizes it.  With :math:`G = H/\rho`, :math:`\gamma = 1 + \tau/\rho` and
    :math:`q_0 = \mathrm{tr}\,\Sigma_{xx}`, expanding in :math:`1/\rho` gives :math:`\tau = \sqrt{q_0} + O(1/\rho)` and

    .. math:: \varphi = (\rho + \sqrt{q_0})^2 + \mathrm{tr}(H^T \Sigma_{xx} H)/q_0
              - 2\, \mathrm{tr}(H \Sigma_{yx})/\sqrt{q_0} + O(1/\rho),

    a quadratic in :math:`H` minimized by :math:`H = \sqrt{q_0}\, \Sigma_{xx}^{-1} \Sigma_{xy}`; the minimax
    value is :math:`(\rho + \sqrt{q_0})^2 - \mathrm{tr}(\Sigma_{yx} \Sigma_{xx}^{-1} \Sigma_{xy}) + O(1/\rho)`
    (:func:`~wasserstein_est.updates.robust.frank_wolfe.asymptotic_value`).  The least-favorable covariance inflates x by about :math:`\rho/\sqrt{q_0}` and
    decorrelates it from y: the robust estimate tends to the prior mean.  Relative error :math:`O(1/\rho)`
    (measured: 1.7 / rho to 11 / rho at unit scale, d = 3 ... 10, against the SDP and the gain-space solve).

    Parameters
    ----------
    Sigma : ndarray (d, d)
        Nominal covariance, positive definite (not validated).
    n : int
    rho : float
        Radius, > 0.

    Returns
    -------
    ndarray (n, d - n)
    """
    Sxx = Sigma[:n, :n]
    return math.sqrt(float(np.trace(Sxx))) * np.linalg.solve(Sxx, Sigma[:n, n:]) / rho


def asymptotic_value(Sigma: np.ndarray, n: int, rho: float) -> float:
    r"""The minimax MSE to :math:`O(1/\rho)`: :math:`(\rho + \sqrt{\mathrm{tr}\,\Sigma_{xx}})^2 - \mathrm{tr}(\Sigma_{yx} \Sigma_{xx}^{-1} \Sigma_{xy})` (see :func:`~wasserstein_est.updates.robust.frank_wolfe.asymptotic_gain`)."""
    Sxx, Sxy = Sigma[:n, :n], Sigma[:n, n:]
    return (rho + math.sqrt(float(np.trace(Sxx)))) ** 2 - float(np.sum(Sxy * np.linalg.solve(Sxx, Sxy)))


def gain_space_solve(Sig: np.ndarray, n: int, rho: float, tol: float, G0: np.ndarray | None = None):
    r"""The robust gain as the minimizer of the oracle's value :math:`\varphi(G)` (unit-scale problem).

    :math:`\varphi(G) = \max_{S \in \mathcal B_\rho} \langle D(G), S\rangle` is convex in :math:`G`, and by
    Danskin's theorem :math:`\nabla \varphi(G) = 2 (G L_{yy} - L_{xy})` with :math:`L = L(G)` the oracle's
    answer (:func:`~wasserstein_est.updates.robust.frank_wolfe.linear_oracle`): its root is the Nash equilibrium :math:`G = L_{xy} L_{yy}^{-1}`.  The
    root is found by MINPACK's hybrid method (``scipy.optimize.root``, ``"hybr"``) in the coordinates
    :math:`H = G \rho / \sqrt{\mathrm{tr}\,\Sigma_{xx}}`, in which the problem is O(1) at every large radius
    (:func:`~wasserstein_est.updates.robust.frank_wolfe.asymptotic_gain`), from ``G0`` (default: the asymptotic gain).  The certificate is

    .. math:: \varphi(G) - f(L) = \mathrm{tr}\big((G - G_L) L_{yy} (G - G_L)^T\big) \;\ge\;
              \max\big(\varphi(G) - \varphi^\star,\; f^\star - f(L)\big), \qquad G_L = L_{xy} L_{yy}^{-1},

    so :math:`G`'s worst-case MSE is within it of the minimax value and :math:`L` is a feasible point
    within it of the optimum.

    Returns
    -------
    S, G, objective, gap, evaluations, status
        ``S = L(G)``, the objective :math:`f(S)`, the certificate, the oracle calls, and ``"optimal"``
        when the certificate is at most ``tol * objective`` and the gradient (in ``H``) at most
        :data:`~wasserstein_est.updates.robust.frank_wolfe.GAIN_GRAD_TOL`, else ``"max_iter"``.
    """
    from scipy.optimize import root

    d = Sig.shape[0]
    m = d - n
    tr_xx = float(np.trace(Sig[:n, :n]))
    kappa = math.sqrt(tr_xx) / rho
    if G0 is None:
        G0 = asymptotic_gain(Sig, n, rho)
    calls = [0]

    def grad(h):
        G = kappa * h.reshape(n, m)
        L = _oracle(Sig, n, G, rho, tr_xx)[0]
        calls[0] += 1
        return (2.0 * kappa * (G @ L[n:, n:] - L[:n, n:])).ravel()

    with np.errstate(all="ignore"):
        sol = root(grad, (G0 / kappa).ravel(), method="hybr", options={"xtol": 1e-14})
    G = kappa * sol.x.reshape(n, m)
    L = _oracle(Sig, n, G, rho, tr_xx)[0]
    G_L, obj = bayes_gain(L, n)
    dG = G - G_L
    gap = float(np.sum((dG @ L[n:, n:]) * dG))
    ok = (np.all(np.isfinite(sol.fun)) and float(np.max(np.abs(sol.fun))) <= GAIN_GRAD_TOL
          and gap <= tol * obj)
    return L, G, obj, gap, calls[0] + 1, "optimal" if ok else "max_iter"


def check_unit_radius(rho_unit: float, s: float) -> None:
    """ValueError when the radius at unit scale exceeds :data:`~wasserstein_est.updates.robust.frank_wolfe.MAX_UNIT_RADIUS` (see there)."""
    if rho_unit > MAX_UNIT_RADIUS:
        raise ValueError(
            f"rho = {rho_unit * math.sqrt(s):.3g} is {rho_unit:.3g} times the scale of Sigma (sqrt(tr Sigma / d) ~ "
            f"{math.sqrt(s):.3g}); beyond {MAX_UNIT_RADIUS:g} times the gain's effect on the worst-case MSE is "
            "below float64's resolution of it (a relative 1/rho^2).  There the robust estimate is x = mu_x + G (y - mu_y) with "
            "G = sqrt(tr Sigma_xx) Sigma_xx^-1 Sigma_xy / rho to relative O(scale / rho) "
            "(wasserstein_est.updates.robust.frank_wolfe.asymptotic_gain); or pass a smaller rho")


def wdr_frank_wolfe(
    mu,
    Sigma,
    n: int,
    rho: float,
    *,
    tol: float = DEFAULT_TOL,
    max_iter: int = DEFAULT_MAX_ITER,
    step: str = "exact",
    warm_start=None,
    backend: str = "numpy",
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
    warm_start : array-like (n, m), optional
        A gain, e.g. the previous filter step's: the iteration starts from the
        oracle's answer :math:`L(G_0)` (a feasible point) when its objective beats
        the nominal :math:`\Sigma`'s.  Only the path changes: the stopping rule and
        the certificate are the same.
    backend : {"numpy", "auto", "numba"}, default "numpy"
        ``"numba"`` (or ``"auto"`` with Numba installed) runs the same exact-step iteration compiled
        (:mod:`wasserstein_est.updates.robust._fw_numba`; ``history`` then holds only the last objective and
        gap); the filter loops use ``"auto"``.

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
        ``rho``, or bad ``tol``/``max_iter``/``step``/``warm_start``; a radius above
        :data:`~wasserstein_est.updates.robust.frank_wolfe.MAX_UNIT_RADIUS` times the scale
        :math:`\sqrt{\mathrm{tr}\,\Sigma / d}` (the message gives the leading-order gain).

    Notes
    -----
    The solve runs at unit scale (:func:`~wasserstein_est.updates.robust.frank_wolfe.unit_scale`: :math:`\Sigma / s`, :math:`\rho / \sqrt s`,
    exact powers of two) and scales back (:math:`S^\star s`), so the gain does not depend on the units.

    Large radii (``step="exact"``): from :data:`~wasserstein_est.updates.robust.frank_wolfe.GAIN_SPACE_RADIUS`
    times the scale on, the solver is the gain-space root
    (:func:`~wasserstein_est.updates.robust.frank_wolfe.gain_space_solve`, ``method`` says so; ``iterations``
    counts its oracle calls, ``max_iter`` does not bound it), which converges where Frank-Wolfe stalls;
    as :math:`\rho \to \infty`, :math:`G \to \sqrt{\mathrm{tr}\,\Sigma_{xx}}\, \Sigma_{xx}^{-1} \Sigma_{xy} / \rho`
    (:func:`~wasserstein_est.updates.robust.frank_wolfe.asymptotic_gain`).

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
    t0 = time.perf_counter()
    muv, Sig, n, rho = check_wdr_inputs(mu, Sigma, n, rho)
    tol, max_iter = check_fw_options(tol, max_iter, step)
    G_warm = None if warm_start is None else check_array(warm_start, "warm_start", shape=(n, Sig.shape[0] - n))
    return solve_checked(muv, Sig, n, rho, tol, max_iter, step, G_warm, backend=backend, t0=t0)


def solve_checked(muv, Sig, n, rho, tol=DEFAULT_TOL, max_iter=DEFAULT_MAX_ITER, step="exact", G_warm=None, *,
                  record=True, backend="auto", t0=None) -> WDRResult:
    r""":func:`~wasserstein_est.wdr_frank_wolfe` on inputs already validated (no checks: for callers that built them).

    Parameters
    ----------
    muv : ndarray (d,)
    Sig : ndarray (d, d)
        Symmetric positive definite.
    n : int
    rho : float
        ``>= 0``.
    tol, max_iter, step
        As :func:`~wasserstein_est.wdr_frank_wolfe`.
    G_warm : ndarray (n, m) or None
        Warm-start gain.
    record : bool
        Keep the per-iteration history (NumPy backend; the compiled one keeps the last objective and gap).
    backend : {"auto", "numpy", "numba"}
        ``"auto"``: the compiled iteration (:mod:`._fw_numba`) when Numba is installed and ``step="exact"``,
        else NumPy.  Both run the same algorithm (tested to agree to round-off amplified by the stopping rule).
    t0 : float, optional
        ``time.perf_counter()`` at the start of the call, for ``timings``.

    Returns
    -------
    WDRResult

    Raises
    ------
    numpy.linalg.LinAlgError
        Only on inputs that are not as stated (no validation).
    """
    t0 = time.perf_counter() if t0 is None else t0
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {', '.join(BACKENDS)}; got {backend!r}")
    method = f"frank-wolfe ({step})"
    if rho == 0.0:
        G, obj = bayes_gain(Sig, n)
        return WDRResult(Sig, G, muv[:n] - G @ muv[n:], muv, obj, 0.0, 0, "bayes", method,
                         {"objective": np.array([obj]), "gap": np.array([0.0]), "step": np.array([])},
                         {"total": time.perf_counter() - t0})
    s = unit_scale(Sig)
    rho_u = rho / math.sqrt(s)
    check_unit_radius(rho_u, s)
    kernel = compiled_kernel() if backend != "numpy" and step == "exact" else None
    if backend == "numba" and kernel is None:
        raise ValueError("backend='numba' needs Numba (pip install numba) and step='exact'")
    if step == "exact" and rho_u >= GAIN_SPACE_RADIUS:  # Frank-Wolfe's rate degrades with the radius
        S, G, obj, gap, k, status = gain_space_solve(Sig / s, n, rho_u, tol, G_warm)
        objs, gaps, steps = [obj], [gap], []
        method = "gain-space root (large radius)"
    elif kernel is not None:
        Gw = np.zeros((n, Sig.shape[0] - n)) if G_warm is None else np.ascontiguousarray(G_warm, dtype=float)
        S, G, obj, gap, k, ok = kernel(Sig / s, n, rho / math.sqrt(s), tol, max_iter, Gw, G_warm is not None,
                                     STALL_START, STALL_WINDOW, STALL_SLACK)
        status = "optimal" if ok else "max_iter"
        objs, gaps, steps = [obj], [gap], []
        method += " numba"
    else:
        S, G, obj, gap, k, status, (objs, gaps, steps) = _fw_iterate(Sig / s, n, rho / math.sqrt(s), tol,
                                                                    max_iter, step, G_warm, record)
    if status == "max_iter" and step == "exact" and rho_u < GAIN_SPACE_RADIUS and k < max_iter:
        # stopped by the stall rule (not the user's max_iter): its gain starts the gain-space root
        S2, G2, obj2, gap2, k2, status2 = gain_space_solve(Sig / s, n, rho_u, tol, G)
        if status2 == "optimal":
            S, G, obj, gap, status = S2, G2, obj2, gap2, status2
            k += k2
            objs, gaps = objs + [obj], gaps + [gap]
            method += " + gain-space root"
    history = {"objective": s * np.array(objs), "gap": s * np.array(gaps), "step": np.array(steps)} if record else {}
    return WDRResult(s * S, G, muv[:n] - G @ muv[n:], muv, s * obj, s * max(gap, 0.0), k, status, method, history,
                     {"total": time.perf_counter() - t0})


def batched_newton(fun, lo, hi, x, xtol, active):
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
                          max_iter: int = DEFAULT_MAX_ITER, warm_start=None) -> dict:
    r""":func:`~wasserstein_est.wdr_frank_wolfe` (exact line search) for a stack of problems sharing ``n``.

    The same iterations as the single-problem solver (the rank-``r`` oracle, the secular equation in
    :math:`t = \gamma - \lambda_1`, each problem at its own unit scale), batched over a leading axis
    (each problem stops at its own certificate), so that Monte Carlo campaigns pay NumPy's per-call
    overhead once per iteration, not once per problem.

    Parameters
    ----------
    mu : array-like (B, d)
    Sigma : array-like (B, d, d)
        Each symmetric positive definite.
    n, tol, max_iter
        As :func:`~wasserstein_est.wdr_frank_wolfe`.
    rho : float or array-like (B,)
        One radius, or one per problem (each a number ``>= 0``).
    warm_start : array-like (B, n, m), optional
        Gains to start from, as :func:`~wasserstein_est.wdr_frank_wolfe`'s ``warm_start``.

    Returns
    -------
    dict
        ``S`` (B, d, d), ``G`` (B, n, m), ``objective`` (B,), ``gap`` (B,) (the certificate
        :math:`\langle D, L - S\rangle` at the returned point; 0 for ``rho = 0``), ``iterations`` (B,),
        ``converged`` (B,) bool: ``gap <= tol * objective``.

    Raises
    ------
    ValueError
        On mis-shaped or non-finite input, a ``Sigma`` that is not symmetric positive definite, a bad
        ``n``/``rho``/``tol``/``warm_start``, or a radius beyond
        :data:`~wasserstein_est.updates.robust.frank_wolfe.MAX_UNIT_RADIUS` times its problem's scale
        (as :func:`~wasserstein_est.wdr_frank_wolfe`; large radii below it take the gain-space root).
    """
    muv = check_array(mu, "mu", ndim=2)
    B, d = muv.shape
    Sig = check_sigma(Sigma)
    if Sig.shape != (B, d, d):
        raise ValueError(f"Sigma must have shape ({B}, {d}, {d}) to match mu; got {Sig.shape}")
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or not 1 <= n < d:
        raise ValueError(f"n (the dimension of x in w = (x, y)) must be an integer with 1 <= n < d = {d}; got {n!r}")
    rho = check_radii(rho, B)
    tol, max_iter = check_fw_options(tol, max_iter, "exact")
    Sig = symmetric_part(Sig)
    cholesky_or_raise(Sig, "Sigma")
    G_warm = None if warm_start is None else check_array(warm_start, "warm_start", shape=(B, n, d - n))
    return solve_batch_checked(Sig, n, rho, tol, max_iter, G_warm)


def check_radii(rho, B: int) -> np.ndarray:
    """``rho`` as B finite non-negative floats (one number for all, or one per problem); else a ValueError."""
    if np.ndim(rho) == 0:
        return np.full(B, check_nonnegative(rho, "rho", "the W2 radius"))
    arr = np.asarray(rho, dtype=object)
    if arr.shape != (B,):
        raise ValueError(f"rho must be one number or {B} numbers (one radius per problem); got shape {arr.shape}")
    return np.array([check_nonnegative(v, f"rho[{i}]", "a W2 radius") for i, v in enumerate(arr)])


def _batch_oracle(Sig, n, G, rho, tr_xx, active):
    """:func:`_oracle` for a stack (rho > 0 where ``active``); returns L (B, d, d)."""
    B, d, _ = Sig.shape
    m = d - n
    if m == 1:
        g = G[:, :, 0]
        s2 = np.sum(g * g, axis=1)
        sg = np.sqrt(s2)
        U = np.where(s2[:, None] > 0, g / np.where(sg > 0, sg, 1.0)[:, None], np.eye(n)[0])[:, :, None]
        sig2, Vs = s2[:, None], sg[:, None, None]
    else:
        U, sv, Vt = np.linalg.svd(G, full_matrices=False)
        sig2, Vs = sv * sv, np.swapaxes(Vt, 1, 2) * sv[:, None, :]
    r = U.shape[2]
    lam = 1.0 + sig2
    root = np.sqrt(lam)[:, None, :]
    Z = np.zeros((B, d, 2 * r))
    Z[:, :n, :r] = U
    Z[:, :n, r:] = U / root
    Z[:, n:, r:] = -Vs / root
    SZ = Sig @ Z
    ZSZ = np.sum(Z * SZ, axis=1)
    s = np.clip(ZSZ[:, r:], 0.0, None)
    block = n > r
    if block:
        lam = np.concatenate([lam, np.ones((B, 1))], axis=1)
        s = np.concatenate([s, np.clip(tr_xx - np.sum(ZSZ[:, :r], axis=1), 0.0, None)[:, None]], axis=1)
    lam1 = lam.max(axis=1)
    delta = lam1[:, None] - lam
    rho_s = np.where(active, rho, 1.0)
    lo = np.clip(np.max(lam * np.sqrt(s) / rho_s[:, None] - delta, axis=1), 0.0, None)
    hi = lam1 * np.sqrt(np.sum(s, axis=1)) / rho_s
    lo = np.where(lo > 0, lo, hi * 1e-300)

    def secular(t):
        q = lam / (t[:, None] + delta)
        w = s * q * q
        phi = np.sum(w, axis=1)
        dphi = -2.0 * np.sum(w / (t[:, None] + delta), axis=1)
        return 1.0 / rho_s - phi**-0.5, 0.5 * phi**-1.5 * dphi

    t = batched_newton(secular, lo, hi, lo, 4 * np.finfo(float).eps * hi, active)
    c = lam / (t[:, None] + delta)
    c0 = c[:, r] if block else np.zeros(B)
    e = np.concatenate([np.repeat(-c0[:, None], r, axis=1), c[:, :r]], axis=1)
    Ze = Z * e[:, None, :]
    AS = Ze @ np.swapaxes(SZ, 1, 2)
    A = Ze @ np.swapaxes(Z, 1, 2)
    if block:
        AS[:, :n] += c0[:, None, None] * Sig[:, :n]
        A[:, :n, :n] += c0[:, None, None] * np.eye(n)
    return symmetric_part(Sig + AS + np.swapaxes(AS, 1, 2) + AS @ A)


def _batch_gap(E, G, n):
    Exy = E[:, :n, n:]
    return (np.trace(E[:, :n, :n], axis1=1, axis2=2) - 2.0 * np.sum(G * Exy, axis=(1, 2))
            + np.sum((G @ E[:, n:, n:]) * G, axis=(1, 2)))


def solve_batch_checked(Sig, n, rho, tol=DEFAULT_TOL, max_iter=DEFAULT_MAX_ITER, G_warm=None) -> dict:
    """:func:`~wasserstein_est.wdr_frank_wolfe_batch` on validated inputs (``Sig`` (B, d, d) symmetric positive definite, ``rho`` (B,))."""
    B, d, _ = Sig.shape
    scale = np.array([unit_scale(S) for S in Sig])
    Sg = Sig / scale[:, None, None]
    rh = rho / np.sqrt(scale)
    tr_xx = np.trace(Sg[:, :n, :n], axis1=1, axis2=2)
    for i in np.flatnonzero(rh > MAX_UNIT_RADIUS):  # as the single solver: refused with the leading-order gain
        check_unit_radius(float(rh[i]), float(scale[i]))
    large = (rho > 0) & (rh >= GAIN_SPACE_RADIUS)  # as the single solver: the gain-space root, no Frank-Wolfe
    active = (rho > 0) & ~large
    S = Sg.copy()
    G, obj = _batch_gain(S, n)
    if G_warm is not None and active.any():
        S1 = _batch_oracle(Sg, n, G_warm, rh, tr_xx, active)
        G1, obj1 = _batch_gain(S1, n)
        better = active & (obj1 > obj)
        S = np.where(better[:, None, None], S1, S)
        G = np.where(better[:, None, None], G1, G)
        obj = np.where(better, obj1, obj)
    iters = np.zeros(B, dtype=int)
    gap = np.zeros(B)
    converged = ~active
    monitor = _Stall(B)
    stalled = np.zeros(B, dtype=bool)
    for k in range(max_iter + 1):
        if (converged | stalled).all():
            break
        todo = ~converged & ~stalled
        L = _batch_oracle(Sg, n, G, rh, tr_xx, todo)
        E = L - S
        gap = np.where(todo, _batch_gap(E, G, n), gap)
        converged |= todo & (gap <= tol * obj)
        todo = ~converged & ~stalled
        stalled |= monitor.stalled(k, gap, tol * obj, max_iter, todo)
        todo &= ~stalled
        if not todo.any() or k == max_iter:
            break
        alpha = _batch_exact_alpha(S, E, n, todo)
        S = symmetric_part(S + alpha[:, None, None] * E)
        G_new, obj_new = _batch_gain(S, n)
        G = np.where(todo[:, None, None], G_new, G)
        obj = np.where(todo, obj_new, obj)
        iters += todo
    # stalled problems (not those stopped by the caller's max_iter) are finished in gain space, as the
    # single solver does; the large radii are solved there from the start
    converged[large] = False
    for i in np.flatnonzero((active & stalled & ~converged) | large):
        G0 = G[i] if active[i] else (None if G_warm is None else G_warm[i])
        S2, G2, obj2, gap2, k2, status2 = gain_space_solve(Sg[i], n, float(rh[i]), tol, G0)
        if status2 == "optimal":
            S[i], G[i], obj[i], gap[i], converged[i] = S2, G2, obj2, gap2, True
            iters[i] += k2
    return {"S": S * scale[:, None, None], "G": G, "objective": obj * scale, "gap": np.clip(gap, 0.0, None) * scale,
            "iterations": iters, "converged": converged}


def _batch_exact_alpha(S, E, n, todo):
    """The exact line-search steps of a stack (0 where not ``todo``)."""
    B = S.shape[0]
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
    interior = todo & (s1_ < 0) & (s0_ > 0)
    alpha = np.where(s1_ >= 0, 1.0, 0.0)
    if interior.any():
        alpha = np.where(interior, batched_newton(slope, zeros, ones, zeros, 1e-15, interior), alpha)
    return np.where(todo, alpha, 0.0)


class _Stall:
    r"""Stops a problem early when its linear rate cannot reach the tolerance within ``max_iter``.

    The certified gap :math:`g_k` of Frank-Wolfe with exact line search falls linearly but not
    monotonically, so the rule watches its running minimum :math:`\bar g_k`: every :data:`STALL_WINDOW`
    iterations from :data:`STALL_START` on, with :math:`q = (\bar g_k / \bar g_{k-w})^{1/w}`, a problem
    with :math:`q \ge 1` (no progress in a whole window) or :math:`k + \log(\mathrm{tol}\,f / \bar g_k) /
    \log q / 3 >` ``max_iter`` (even 3x that rate would reach the limit first) is stopped, with status ``max_iter`` and its
    certificate still valid, instead of running to the limit.
    """

    def __init__(self, B):
        self.prev = np.full(B, np.inf)
        self.best = np.full(B, np.inf)

    def stalled(self, k, gap, target, max_iter, todo):
        self.best = np.where(todo, np.minimum(self.best, gap), self.best)
        out = np.zeros_like(todo)
        if k < STALL_START - STALL_WINDOW or k % STALL_WINDOW:
            return out
        if k >= STALL_START:
            with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
                b = np.clip(self.best, 1e-300, None)
                q = (b / self.prev) ** (1.0 / STALL_WINDOW)
                need = np.log(np.clip(target, 1e-300, None) / b) / np.log(q)
            out = todo & np.isfinite(self.prev) & ((q >= 1.0) | (k + need / STALL_SLACK > max_iter))
        self.prev = np.where(todo, self.best, self.prev)
        return out


def stall_check(k: int, gap: float, state: list, target: float, max_iter: int) -> bool:
    """:class:`_Stall` for one problem; ``state`` is ``[previous checkpoint's minimum, running minimum]``."""
    state[1] = min(state[1], gap)
    if k < STALL_START - STALL_WINDOW or k % STALL_WINDOW:
        return False
    prev, best = state
    state[0] = best
    if k >= STALL_START and math.isfinite(prev) and best > 0 and prev > 0:
        q = (best / prev) ** (1.0 / STALL_WINDOW)
        if q >= 1.0 or k + math.log(max(target, 1e-300) / best) / math.log(q) / STALL_SLACK > max_iter:
            return True
    return False


def _batch_gain(S: np.ndarray, n: int):
    L = np.linalg.cholesky(S[:, n:, n:])
    Z = np.linalg.solve(L, S[:, n:, :n])
    G = np.swapaxes(np.linalg.solve(np.swapaxes(L, 1, 2), Z), 1, 2)
    return G, np.trace(S[:, :n, :n], axis1=1, axis2=2) - np.sum(Z * Z, axis=(1, 2))
