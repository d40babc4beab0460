r"""Robust measurement updates: the Wasserstein (WKF) and the KL-robust (risk-sensitive) filters.

Both have the signature ``update(prior, meas, y, **kw)`` of the filter loop and
return a result with ``.posterior`` (a :class:`~wasserstein_est.Gaussian`),
``.status`` and ``.log_likelihood`` (of ``y`` under the *nominal* predictive
:math:`\mathcal N(C x, C P C^T + R)`).

Wasserstein (Shafieezadeh-Abadeh et al. 2018, Algorithm 3; the authors' ``WKF.m``)
    From the predicted belief :math:`\mathcal N(x, P)` and :math:`y = C x + v`,
    :math:`v \sim \mathcal N(0, R)`, the nominal joint of :math:`(x, y)` is

    .. math:: \mu = \begin{bmatrix} x \\ C x \end{bmatrix}, \qquad
              \Sigma = \begin{bmatrix} P & P C^T \\ C P & C P C^T + R \end{bmatrix}

    (``WKF.m``'s ``A_aug``, ``B_aug`` when process and measurement noise are
    uncorrelated).  With the Nash equilibrium :math:`(G, S^\star)` of the W2
    ball of radius :math:`\rho` around it,

    .. math:: x^+ = x + G (y - C x), \qquad P^+ = S^\star_{xx} - G S^\star_{yx} .

    :math:`\rho = 0` is the Kalman update.

KL-robust (Levy and Nikoukhah 2013; Zorzi 2017's ``rkalman.m`` with :math:`\tau = 0`)
    The least-favorable model within relative entropy :math:`c` of the nominal
    one inflates the predicted covariance,

    .. math:: V = (P^{-1} - \theta I)^{-1}, \qquad
              \mathrm{tr}\bigl((I - \theta P)^{-1} - I\bigr) + \log\det(I - \theta P) = c,

    :math:`0 \le \theta < 1/\lambda_{\max}(P)`, and the update is the Kalman
    update of :math:`\mathcal N(x, V)`.  (``rkalman.m`` runs the same recursion
    as a one-step predictor: its gain is :math:`A V C^T (C V C^T + R)^{-1}`.)
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import brentq

from ..._validation import check_array, check_covariance
from ...types.gaussian import Gaussian
from ...errors import SolverFailedError, WDRFallbackWarning
from ..kalman import check_gaussian_pair, kalman_step
from ...linalg import cholesky_or_raise, symmetric_part
from .frank_wolfe import DEFAULT_MAX_ITER, DEFAULT_TOL, check_fw_options, check_nonnegative, solve_checked

METHODS = ("frank-wolfe", "sdp")


@dataclass(frozen=True)
class RobustStep:
    """Result of a robust measurement update."""

    posterior: Gaussian  #: the robust posterior N(x+, P+)
    gain: np.ndarray  #: the robust gain, (n, m)
    status: str  #: "optimal", "bayes", "max_iter" (Frank-Wolfe) or the solver's status
    log_likelihood: float  #: log N(y; C x, C P C^T + R), nominal
    extras: dict = field(default_factory=dict)  #: method-specific: S*, objective, gap, theta, ...


def nominal_joint(prior: Gaussian, meas) -> tuple[np.ndarray, np.ndarray]:
    r"""Mean :math:`(x, Cx)` and covariance :math:`[P, PC^T; CP, CPC^T + R]` of :math:`(x, y)` (``WKF.m``'s nominal).

    Parameters
    ----------
    prior : Gaussian
        The predicted belief :math:`\mathcal N(x, P)`.
    meas : LinearMeasurement
        :math:`y = C x + v`, :math:`v \sim \mathcal N(0, R)`.

    Returns
    -------
    mu : ndarray (n + m,)
    Sigma : ndarray (n + m, n + m)

    Raises
    ------
    AttributeError
        If ``prior`` or ``meas`` lacks ``mean``/``cov`` or ``C``/``R`` (no validation here:
        :func:`wdr_update` checks the pair first).
    """
    x, P, C, R = prior.mean, prior.cov, meas.C, meas.R
    PCt = P @ C.T
    Sigma = np.block([[P, PCt], [PCt.T, C @ PCt + R]])
    return np.concatenate([x, C @ x]), symmetric_part(Sigma)


UNCONVERGED = ("sdp", "raise")
_FW_OPTIONS = ("tol", "max_iter", "step", "warm_start")


def check_wdr_options(method, options: dict, unconverged) -> dict:
    """Validate :func:`wdr_update`'s method-specific options once; the Frank-Wolfe options with defaults filled in.

    Parameters
    ----------
    method : str
        ``"frank-wolfe"`` or ``"sdp"``.
    options : dict
        The keywords given: ``tol``, ``max_iter``, ``step``, ``warm_start`` (Frank-Wolfe) and ``solver`` (SDP),
        ``None`` for not given.
    unconverged : str
        ``"sdp"`` or ``"raise"``.

    Returns
    -------
    dict
        ``tol``, ``max_iter``, ``step``, ``solver``.

    Raises
    ------
    ValueError
        An unknown method or ``unconverged``, an option of the other method (it would be ignored), or a bad value.
    """
    if method not in METHODS:
        raise ValueError(f"method must be 'frank-wolfe' or 'sdp'; got {method!r}")
    if unconverged not in UNCONVERGED:
        raise ValueError(f"unconverged must be 'sdp' (solve the SDP instead) or 'raise'; got {unconverged!r}")
    given = {k for k, v in options.items() if v is not None}
    if method == "sdp" and given & set(_FW_OPTIONS):
        raise ValueError(f"{', '.join(sorted(given & set(_FW_OPTIONS)))}: Frank-Wolfe option(s), which "
                         "method='sdp' would ignore; drop them or use method='frank-wolfe'")
    if method == "frank-wolfe" and "solver" in given:
        raise ValueError("solver is an option of method='sdp' (the cvxpy solver); Frank-Wolfe would ignore it")
    tol = DEFAULT_TOL if options.get("tol") is None else options["tol"]
    max_iter = DEFAULT_MAX_ITER if options.get("max_iter") is None else options["max_iter"]
    step = "exact" if options.get("step") is None else options["step"]
    tol, max_iter = check_fw_options(tol, max_iter, step)
    return {"tol": tol, "max_iter": max_iter, "step": step, "solver": options.get("solver") or "CLARABEL"}


def wdr_update(
    prior: Gaussian,
    meas,
    y,
    rho: float,
    *,
    method: str = "frank-wolfe",
    tol: float | None = None,
    max_iter: int | None = None,
    step: str | None = None,
    warm_start=None,
    solver: str | None = None,
    unconverged: str = "sdp",
) -> RobustStep:
    r"""Wasserstein distributionally robust measurement update (the WKF step; see the module docstring).

    Parameters
    ----------
    prior : Gaussian
        The predicted belief :math:`\mathcal N(x, P)`.
    meas : LinearMeasurement
    y : array-like (m,)
    rho : float
        W2 radius of the ambiguity set around the nominal joint of (x, y).
    method : {"frank-wolfe", "sdp"}
        :func:`~wasserstein_est.wdr_frank_wolfe` (NumPy) or
        :func:`~wasserstein_est.solve_wdr_sdp` (cvxpy).
    tol, max_iter, step, warm_start
        Frank-Wolfe options (defaults 1e-12, 10000, "exact", none); ``warm_start`` is a gain (n, m),
        e.g. the previous step's ``.gain``.  Given with ``method="sdp"`` they raise (they would be ignored).
    solver : str, optional
        SDP solver name (``method="sdp"``; default "CLARABEL").
    unconverged : {"sdp", "raise"}
        What a Frank-Wolfe solve that ends above its tolerance (certified relative gap > ``tol``) does:
        ``"sdp"`` (default) solves the SDP instead, warns with
        :class:`~wasserstein_est.errors.WDRFallbackWarning` and sets ``status`` to ``"sdp fallback"``
        (``extras["frank_wolfe"]`` keeps the gap and iterations); ``"raise"`` raises
        :class:`~wasserstein_est.SolverFailedError`.  An unconverged answer is never returned.

    Returns
    -------
    RobustStep
        ``extras`` holds ``S`` (the least-favorable covariance), ``objective``
        (the worst-case MSE) and, for Frank-Wolfe, ``gap`` and ``iterations``.

    Raises
    ------
    ValueError
        On mismatched dimensions, a bad ``y``/``rho``/``method``/option, an option of the other method, or a
        nominal covariance that is not positive definite.
    SolverFailedError
        If the SDP fails, or Frank-Wolfe does not converge with ``unconverged="raise"``.

    Examples
    --------
    ``rho = 0`` is the Kalman update; a positive radius inflates the posterior covariance:

    >>> import numpy as np
    >>> import wasserstein_est as we
    >>> prior = we.Gaussian([0.0, 0.0], [[2.9, 0.9], [0.9, 2.8]])
    >>> meas = we.LinearMeasurement([[1.0, -1.0]], [[1.0]])
    >>> kf = we.kalman_update(prior, meas, [0.7])
    >>> step = we.wdr_update(prior, meas, [0.7], rho=0.0)
    >>> step.status, bool(np.allclose(step.posterior.mean, kf.mean, atol=1e-12))
    ('bayes', True)
    >>> robust = we.wdr_update(prior, meas, [0.7], rho=0.1)
    >>> robust.status, bool(np.trace(robust.posterior.cov) > np.trace(kf.cov))
    ('optimal', True)
    """
    check_gaussian_pair(prior, meas)
    yv = meas.check_y(y)
    rho_f = check_nonnegative(rho, "rho", "the W2 radius")
    opts = check_wdr_options(method, {"tol": tol, "max_iter": max_iter, "step": step, "warm_start": warm_start,
                                      "solver": solver}, unconverged)
    G_warm = None
    if warm_start is not None:
        G_warm = check_array(warm_start, "warm_start", shape=(prior.dim, meas.dim_meas))
    mu, Sigma = nominal_joint(prior, meas)
    cholesky_or_raise(Sigma, "the nominal joint covariance [P, PC^T; CP, CPC^T + R]", indexed=False)
    return wdr_step(prior.mean, mu, Sigma, yv, rho_f, method, opts, G_warm, unconverged)


def wdr_step(x, mu, Sigma, y, rho: float, method: str, opts: dict, G_warm, unconverged: str) -> RobustStep:
    r"""The WKF update on validated arrays: the nominal joint ``mu``, ``Sigma`` (positive definite) and ``y``.

    No checks (for loops that built the arrays themselves, e.g. :func:`~wasserstein_est.run_filter`);
    see :func:`wdr_update` for the parameters (``opts`` from :func:`check_wdr_options`).

    Returns
    -------
    RobustStep

    Raises
    ------
    SolverFailedError
        As :func:`wdr_update`.
    """
    n = x.shape[0]
    extras: dict = {}
    res = None
    if method == "frank-wolfe":
        res = solve_checked(mu, Sigma, n, rho, opts["tol"], opts["max_iter"], opts["step"], G_warm, record=False)
        extras = {"S": res.S, "objective": res.objective, "gap": res.gap, "iterations": res.iterations}
        if res.status == "max_iter":
            fw = {"gap": res.gap, "relative_gap": res.relative_gap, "iterations": res.iterations}
            if unconverged == "raise":
                raise SolverFailedError(
                    f"Frank-Wolfe did not converge: relative duality gap {res.relative_gap:.3g} > tol = "
                    f"{opts['tol']:g} after {res.iterations} iterations (rho = {rho:g}); raise max_iter, or "
                    "pass unconverged='sdp' to solve the SDP instead", "max_iter")
            warnings.warn(f"Frank-Wolfe stopped at relative gap {res.relative_gap:.3g} > tol = {opts['tol']:g} "
                          f"({res.iterations} iterations, rho = {rho:g}); solved the SDP instead",
                          WDRFallbackWarning, stacklevel=3)
            res = None
            extras = {"frank_wolfe": fw}
    if res is None:
        from ...programs.wdr_sdp import solve_wdr_sdp

        sdp = solve_wdr_sdp(mu, Sigma, n, rho, solver=opts["solver"])
        G, S, status = sdp.G, sdp.S, sdp.status if method == "sdp" else "sdp fallback"
        extras.update({"S": S, "objective": sdp.objective, "timings": sdp.timings})
    else:
        G, S, status = res.G, res.S, res.status
    cov = symmetric_part(S[:n, :n] - G @ S[n:, :n])
    innovation = y - mu[n:]
    mean = x + G @ innovation
    return RobustStep(Gaussian._trusted(mean, cov), G, status, _nominal_loglik(innovation, Sigma[n:, n:]), extras)


def _nominal_loglik(innovation: np.ndarray, S_yy: np.ndarray) -> float:
    if S_yy.shape[0] == 1:  # scalar sensor: no factorization
        v = float(S_yy[0, 0])
        e = float(innovation[0])
        return -0.5 * (e * e / v + math.log(v) + math.log(2 * math.pi))
    L = np.linalg.cholesky(S_yy)
    z = np.linalg.solve(L, innovation)
    m = innovation.shape[0]
    return float(-0.5 * (z @ z + 2 * np.sum(np.log(np.diag(L))) + m * np.log(2 * np.pi)))


def kl_inflation(P, c: float) -> tuple[np.ndarray, float]:
    r"""The least-favorable covariance :math:`V = (P^{-1} - \theta I)^{-1}` for relative-entropy tolerance ``c``.

    Parameters
    ----------
    P : ndarray (n, n)
        Nominal (predicted) covariance, positive definite.
    c : float
        Tolerance, ``>= 0``; ``c = 0`` returns ``P`` (:math:`\theta = 0`).

    Returns
    -------
    V : ndarray (n, n)
    theta : float
        The root of :math:`\sum_i [1/(1 - \theta p_i) - 1 + \log(1 - \theta p_i)] = c`
        (:math:`p_i` the eigenvalues of P), to machine precision.

    Raises
    ------
    ValueError
        If ``P`` is not a finite, real, symmetric positive definite matrix, ``c`` is not a finite
        non-negative number, or ``c`` is so large that the root lies within 1e-16 of
        :math:`1/\lambda_{\max}(P)`.
    """
    c = check_nonnegative(c, "c", "the relative-entropy tolerance")
    P = check_covariance(P, "P")
    if P.ndim != 2:
        raise ValueError(f"P must be one covariance (n, n); got shape {P.shape} (use kl_inflation_batch for a stack)")
    p, U = np.linalg.eigh(P)
    if not p[0] > 0:
        raise ValueError(f"P must be positive definite; smallest eigenvalue {p[0]:.3g}")
    if c == 0.0:
        return P.copy(), 0.0
    return inflation_from_eigh(p, U, c)


#: Up to this dimension the secular function of :func:`inflation_from_eigh` is summed in Python floats
#: (~1 us a call at n = 2, against ~25 us for the NumPy expression it replaces; brentq calls it ~17 times).
SCALAR_SUM_MAX_DIM = 32


def inflation_from_eigh(p: np.ndarray, U: np.ndarray, c: float) -> tuple[np.ndarray, float]:
    r""":func:`kl_inflation` from the eigendecomposition :math:`P = U \mathrm{diag}(p) U^T` (``p`` ascending, > 0) and ``c > 0``.

    No validation (for callers that checked ``P`` and ``c``).  The root in :math:`u = \theta p_{\max} \in (0, 1)`
    of :math:`\sum_i a_i/(1 - a_i) + \log(1 - a_i) = c`, :math:`a_i = u\, p_i / p_{\max}`, by Brent's method.

    Raises
    ------
    ValueError
        If ``c`` is so large that the root lies within 1e-16 of :math:`u = 1`.
    """
    pmax = float(p[-1])
    ratio = p / pmax
    if ratio.shape[0] <= SCALAR_SUM_MAX_DIM:
        r = ratio.tolist()
        log1p = math.log1p

        def excess(u):  # u = theta * pmax in (0, 1); increasing from -c to +inf
            total = -c
            for ri in r:
                a = u * ri
                total += a / (1.0 - a) + log1p(-a)
            return total
    else:
        def excess(u):
            a = u * ratio
            return float(np.sum(a / (1.0 - a) + np.log1p(-a)) - c)

    hi = 1.0 - 1e-16
    if excess(hi) <= 0.0:  # the left side exceeds 1e16 there: only an absurd c gets here
        raise ValueError(f"c = {c!r} is too large: the least-favorable covariance does not exist")
    u = brentq(excess, 0.0, hi, xtol=1e-17, rtol=4 * np.finfo(float).eps, maxiter=500)
    theta = u / pmax
    V = (U * (p / (1.0 - theta * p))) @ U.T
    return symmetric_part(V), float(theta)


def kl_inflation_batch(P: np.ndarray, c) -> tuple[np.ndarray, np.ndarray]:
    """:func:`kl_inflation` for a stack of positive-definite matrices (safeguarded Newton, in lockstep).

    Parameters
    ----------
    P : ndarray (B, n, n)
        Positive-definite covariances.
    c : float or array-like (B,)
        Tolerances, ``>= 0``.

    Returns
    -------
    V : ndarray (B, n, n)
    theta : ndarray (B,)

    Raises
    ------
    ValueError
        If ``c`` does not broadcast to ``(B,)``.
    """
    from .frank_wolfe import batched_newton

    p, U = np.linalg.eigh(P)
    B = P.shape[0]
    c = np.broadcast_to(np.asarray(c, dtype=float), (B,))
    ratio = p / p[:, -1:]

    def neg_excess(u):  # decreasing in u
        a = u[:, None] * ratio
        return c - np.sum(a / (1.0 - a) + np.log1p(-a), axis=1), -np.sum(ratio * a / (1.0 - a) ** 2, axis=1)

    active = c > 0
    u = batched_newton(neg_excess, np.zeros(B), np.full(B, 1.0 - 1e-16), np.zeros(B), 1e-17, active)
    theta = np.where(active, u / p[:, -1], 0.0)
    V = (U * (p / (1.0 - theta[:, None] * p))[:, None, :]) @ np.swapaxes(U, 1, 2)
    return symmetric_part(V), theta


def kl_robust_update(prior: Gaussian, meas, y, c: float) -> RobustStep:
    r"""KL-robust (risk-sensitive) measurement update: inflate, then the Kalman update (see the module docstring).

    Parameters
    ----------
    prior : Gaussian
        The nominal predicted belief :math:`\mathcal N(x, P)`, ``P`` positive definite.
    meas : LinearMeasurement
    y : array-like (m,)
    c : float
        Relative-entropy tolerance, ``>= 0`` (``c = 0`` is the Kalman update).

    Returns
    -------
    RobustStep
        ``extras`` holds ``theta`` and the inflated prior covariance ``V``.

    Raises
    ------
    ValueError
        On mismatched dimensions, a bad ``y``, a negative or non-finite
        ``c``, or a prior covariance that is not positive definite.
    """
    check_gaussian_pair(prior, meas)
    c_f = check_nonnegative(c, "c", "the relative-entropy tolerance")
    p, U = np.linalg.eigh(prior.cov)  # a Gaussian's covariance is validated: symmetric, finite, PSD
    if not p[0] > 0:
        raise ValueError("prior.cov must be positive definite for the KL-robust update; it is singular")
    V, theta = (prior.cov.copy(), 0.0) if c_f == 0.0 else inflation_from_eigh(p, U, c_f)
    k = kalman_step(Gaussian._trusted(prior.mean, V), meas, y)
    return RobustStep(k.posterior, k.gain, "optimal", _nominal_loglik(k.innovation, meas.C @ prior.cov @ meas.C.T + meas.R),
                      {"theta": theta, "V": V})
