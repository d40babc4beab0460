r"""Closed-form Kalman measurement update: the minimizer of Theorem 1.

With the linear map :math:`x^+ = G x^- + H y` and the orthogonality condition
:math:`E[x^- e^{-T}] = 0`, minimizing :math:`W_2^2(p_{e^+}, \delta_0)` gives
(the paper's eqs. (H), (G), (sigmae+), (update))

.. math::

    S &= C P C^T + R, \qquad K = P C^T S^{-1}, \qquad G = I - K C, \\
    x^+ &= x + K (y - C x), \\
    P^+ &= (I - K C) P (I - K C)^T + K R K^T \quad (= P - K S K^T).

For an arbitrary gain :math:`H` the posterior-error covariance is the Joseph
form :math:`(I - HC) P (I - HC)^T + H R H^T`, which :func:`~wasserstein_est.gain_update`
computes (nGSF's gains are not Kalman gains).

The kernels work on stacks of components ``(M, n)``, ``(M, n, n)`` so that
the Gaussian-sum update is the same code without a Python loop.  Two sets of
them: :func:`~wasserstein_est.updates.kalman.linear_update_batch`, with every guard (rescaling, relative
Mahalanobis distances for far measurements, per-component sensors), and the
unguarded batched kernels at the end of the module (:func:`~wasserstein_est.updates.kalman.covariance_part_batch`,
:func:`~wasserstein_est.updates.kalman.mean_part_batch`, :func:`~wasserstein_est.updates.kalman.fast_linear_update_batch`), which mark what they
cannot take so that the callers send it to the guarded one.  For long stacks of
small matrices those factor and solve by closed-form column recursions on the
stack laid out entries-first (each entry of a factor one elementwise operation
over the stack), since NumPy's stacked LAPACK calls cost ~0.1 us per matrix.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, NamedTuple

import math

import numpy as np
from scipy.linalg import solve_triangular
from scipy.linalg.lapack import dpotrf, dpotrs

from .._validation import PSD_RTOL, as_measurement_batch, check_array, freeze
from ..types.gaussian import Gaussian, GaussianMixture, LOG_2PI
from ..linalg import chol_logdet, chol_solve, cholesky_or_raise, psd_factor, symmetric_part
from ..models.measurement import LinearMeasurement
from ..models.dynamics import LinearDynamics
from ..models.nonlinear import LINEARIZATIONS, NonlinearMeasurement, component_models, innovation_residual
from ..objectives.wasserstein import power_of_two_scale

CovarianceForm = Literal["joseph", "standard"]


@dataclass(frozen=True)
class LinearUpdateBatch:
    """Per-component quantities of a linear Gaussian update (arrays over a leading axis M)."""

    gains: np.ndarray  #: K_i, (M, n, m)
    innovations: np.ndarray  #: y - C x_i, (M, m)
    innovation_covs: np.ndarray  #: S_i = C P_i C^T + R, (M, m, m)
    log_likelihoods: np.ndarray  #: log N(y; C x_i, S_i), (M,)
    means: np.ndarray  #: x_i + K_i (y - C x_i), (M, n)
    covs: np.ndarray  #: posterior covariances, (M, n, n)
    #: log_likelihoods minus the common offset -maha_r / 2 of the nearest component r, (M,);
    #: accurate to round-off in the differences between components (see :func:`~wasserstein_est.updates.kalman.linear_update_batch`)
    relative_log_likelihoods: np.ndarray | None = None
    log_likelihood_offset: float = 0.0  #: -maha_r / 2


def innovation_covariance(covs: np.ndarray, C: np.ndarray, R: np.ndarray) -> np.ndarray:
    r""":math:`S_i = C_i P_i C_i^T + R_i` for covs (M, n, n) -> (M, m, m); C and R shared or per component."""
    return symmetric_part(C @ covs @ np.swapaxes(C, -1, -2) + R)


def joseph_covariance(covs: np.ndarray, gains: np.ndarray, C: np.ndarray, R: np.ndarray) -> np.ndarray:
    r"""Joseph form :math:`(I - H_i C_i) P_i (I - H_i C_i)^T + H_i R_i H_i^T`, batched; valid for any gain.

    ``C`` (m, n) and ``R`` (m, m) are shared, or given per component as (M, m, n), (M, m, m).
    Evaluated as a Gram matrix :math:`F F^T` with :math:`F = [(I - H_iC_i) L_{P_i},\; H_i L_{R_i}]`
    (:math:`L L^T` factors), so the result is positive semi-definite to
    round-off *of the result* even when the prior's condition number is 1e16
    (the plain sum of two products can come out indefinite there).
    """
    n = covs.shape[-1]
    A = np.eye(n) - gains @ C
    F = np.concatenate(
        [A @ _psd_root(covs), np.broadcast_to(gains @ _psd_root(R), (*A.shape[:-1], gains.shape[-1]))], axis=-1
    )
    return symmetric_part(F @ np.swapaxes(F, -1, -2))


def _psd_root(P: np.ndarray) -> np.ndarray:
    """A factor L with L L^T = P: Cholesky where it exists, else the eigendecomposition factor (singular P)."""
    try:
        return np.linalg.cholesky(P)
    except np.linalg.LinAlgError:
        return psd_factor(P)


def _check_finite_update(what: str, *arrays) -> None:
    """ValueError naming the inputs when an update overflowed float64 (instead of a FloatingPointError later)."""
    for a in arrays:
        if not np.all(np.isfinite(a)):
            raise ValueError(
                f"the update overflowed float64 ({what} is not finite): the prior covariance, R, y and the gain "
                "must be small enough that C P C^T + R, the gain and P^+ fit in float64 (entries below ~1e150 "
                "are safe); rescale the units"
            )


def relative_mahalanobis(nu: np.ndarray, S: np.ndarray, X_nu: np.ndarray, predicted: np.ndarray):
    r"""Squared Mahalanobis distances :math:`\nu_i^T S_i^{-1} \nu_i` as ``(maha_r, delta)``, maha = maha_r + delta.

    ``r`` is the nearest component.  For a measurement far from every component
    the distances are huge (1e16 at 1e8 sigma) and their differences, which
    alone set the weights, would be lost to cancellation; with
    :math:`d_i = \nu_i - \nu_r = \hat y_r - \hat y_i` (the difference of the
    predicted measurements, computed directly) they are evaluated as

    .. math:: \delta_i = u_i^T (S_r - S_i) u_r + 2\, \nu_r^T S_i^{-1} d_i + d_i^T S_i^{-1} d_i,
              \quad u_i = S_i^{-1} \nu_r,

    whose error is ~ eps times the size of each term, not of maha_r.  Limit:
    maha_r itself must be finite (:math:`|\nu| / \sigma \lesssim 10^{154}`).
    """
    maha = np.einsum("ij,ij->i", nu, X_nu)
    r = int(np.argmin(maha))
    maha_r = float(maha[r])
    d = predicted[r] - predicted  # (M, m)
    Sb = np.broadcast_to(S, (nu.shape[0], *S.shape[-2:]))
    rhs = np.stack([np.broadcast_to(nu[r], d.shape), d], axis=-1)  # (M, m, 2)
    sol = np.linalg.solve(Sb, rhs)
    u, v = sol[..., 0], sol[..., 1]  # S_i^{-1} nu_r, S_i^{-1} d_i
    dS = Sb[r] - Sb
    term1 = np.einsum("ij,ijk,k->i", u, dS, X_nu[r])
    delta = term1 + 2.0 * np.einsum("j,ij->i", nu[r], v) + np.einsum("ij,ij->i", d, v)
    delta[r] = 0.0
    # Reach: the terms carry rounding errors ~ eps * (sqrt(maha_r * dd_i) + |term1_i| + |delta_i|); where
    # that is of order one for a component whose weight is not negligible, float64 cannot give the weights.
    dd = np.abs(np.einsum("ij,ij->i", d, v))
    err = 8.0 * np.finfo(float).eps * (np.sqrt(maha_r * dd) + np.abs(term1) + np.abs(delta))
    if np.isfinite(maha_r) and np.any((err > 0.1) & (delta - err < 1400.0)):
        raise ValueError(
            f"y is beyond float64's reach for the mixture weights: at {np.sqrt(maha_r):.3g} sigma from the nearest "
            f"component the components' relative likelihoods are lost to rounding (estimated log-weight error "
            f"{float(np.max(err)):.2g}); weights are accurate to ~eps * distance * separation, in sigmas"
        )
    return maha_r, delta


def linear_update_batch(
    means: np.ndarray,
    covs: np.ndarray,
    C: np.ndarray,
    R: np.ndarray,
    y: np.ndarray,
    *,
    covariance_form: CovarianceForm = "joseph",
    name: str = "innovation covariance C P_i C^T + R",
    indexed: bool = True,
    offsets: np.ndarray | None = None,
    residual=None,
) -> LinearUpdateBatch:
    r"""Kalman update of every component at once (validated arrays in).

    ``C`` (m, n) and ``R`` (m, m) may instead be per component, (M, m, n) and
    (M, m, m), as a linearized nonlinear sensor gives them; ``offsets`` (M, m)
    then holds :math:`b_i` of the affine model :math:`y \approx C_i x + b_i + n`,
    whose predicted measurement is :math:`C_i x_i + b_i`.  ``residual(a, b)``,
    when given, replaces ``a - b`` in the innovations (angles wrapped).

    The log-likelihoods are also returned relative to the nearest component
    (:func:`~wasserstein_est.updates.kalman.relative_mahalanobis`), which the mixture weights use.

    Raises
    ------
    ValueError
        If an innovation covariance is not positive definite (the message
        names the component); if ``y`` is so far from every component that
        the squared Mahalanobis distance overflows float64; if the update
        overflows float64; or if ``covariance_form="standard"`` gives an
        indefinite covariance (use the Joseph form).
    """
    if covariance_form not in ("joseph", "standard"):
        raise ValueError(f"covariance_form must be 'joseph' or 'standard'; got {covariance_form!r}")
    with np.errstate(over="ignore", invalid="ignore"):
        S = innovation_covariance(covs, C, R)
    _check_finite_update("the innovation covariance C P C^T + R", S)
    L = cholesky_or_raise(S, name, indexed=indexed)  # positive-definiteness check and log det
    CP = C @ covs  # (M, m, n)
    predicted = np.einsum("...jk,...k->...j", C, means)  # C_i x_i, (M, m)
    if offsets is not None:
        predicted = predicted + offsets
    nu = y - predicted if residual is None else residual(y, predicted)
    # One batched solve gives S_i^{-1} C P_i (= K_i^T, S_i symmetric) and S_i^{-1} nu_i together, on data
    # divided by a power of two t of the size of sqrt(S) (exact): S / t^2, C P / t^2, nu / t.  The gains
    # and Mahalanobis distances are unchanged, and subnormal (1e-310) or huge S do not overflow 1 / S.
    t = power_of_two_scale(np.sqrt(float(np.max(np.abs(S)))))
    St, nut = (S / t) / t, nu / t
    with np.errstate(over="ignore", invalid="ignore"):
        X = np.linalg.solve(St, np.concatenate([(CP / t) / t, nut[..., None]], axis=-1))
        gains = np.swapaxes(X[..., :-1], -1, -2)
        m = C.shape[-2]
        # d_i = nu_i - nu_r: from the predicted measurements directly, or (wrapped residuals) from nu itself
        pred_t = np.broadcast_to(predicted / t, nu.shape) if residual is None else -nut
        maha_r, delta = relative_mahalanobis(nut, St, X[..., -1], pred_t)
    if not np.isfinite(maha_r):
        raise ValueError(
            f"y is beyond float64's reach: its squared Mahalanobis distance to the nearest component overflows "
            f"(|y - C x| / sigma above ~1e154; max |y| = {float(np.max(np.abs(y))):.3g})"
        )
    rel = -0.5 * (delta + chol_logdet(L) + m * LOG_2PI)
    loglik = rel - 0.5 * maha_r
    with np.errstate(over="ignore", invalid="ignore"):
        post_means = means + np.einsum("ijk,ik->ij", gains, nu)
        if covariance_form == "joseph":
            post_covs = joseph_covariance(covs, gains, C, R)
        else:
            post_covs = symmetric_part(covs - gains @ CP)
    _check_finite_update("the gain or the posterior", gains, post_means, post_covs, rel)
    if covariance_form == "standard":
        _check_standard_form(post_covs)
    return LinearUpdateBatch(gains, nu, S, loglik, post_means, post_covs, rel, -0.5 * maha_r)


#: The fast path of a single-Gaussian linear update runs only where every guard of
#: :func:`~wasserstein_est.updates.kalman.linear_update_batch` is certainly silent: the largest entry of S (in absolute value) inside this range (no scaling is needed:
#: the power-of-two scaling is exact, so the unscaled arithmetic gives the same numbers), S, P and R
#: positive definite (Cholesky succeeds), and every result finite.  Anything else goes through
#: :func:`~wasserstein_est.updates.kalman.linear_update_batch`, which raises its documented errors or returns the guarded result.
FAST_RANGE = (1e-140, 1e140)


def _fast_linear_update(mean, cov, meas: LinearMeasurement, y, covariance_form: str = "joseph"):
    r"""Kalman update of one Gaussian on validated arrays with LAPACK ``potrf``/``potrs``, or None.

    Returns ``(post_mean, post_cov, gain, innovation, S, log_likelihood)``
    when the data are benign, else ``None`` (the caller then runs
    :func:`~wasserstein_est.updates.kalman.linear_update_batch`, whose guards decide).  The formulas are
    those of :func:`~wasserstein_est.updates.kalman.linear_update_batch` with ``M = 1`` (equal to round-off): the nearest
    component is the only one, so the relative Mahalanobis distance is zero and the weights'
    reach test is void.
    It is :func:`~wasserstein_est.updates.kalman.fast_covariance_part` followed by :func:`~wasserstein_est.updates.kalman.fast_mean_part`.
    """
    C = meas.C
    with np.errstate(all="ignore"):
        part = fast_covariance_part(cov, C, meas.R, covariance_form, meas.R_factor)
        moved = None if part is None else fast_mean_part(mean, y, C, part)
    if moved is None:
        return None
    post_mean, nu, loglik = moved
    return post_mean, part.post_cov, part.gain, nu, part.S, loglik


class _CovariancePart(NamedTuple):
    """What the kernel computes from the prior covariance alone, for a constant sensor.

    The Kalman covariance recursion does not see the data, so a run whose
    prior covariance repeats bit for bit (a time-invariant model whose Riccati
    recursion has reached its floating-point fixed point or cycle) may reuse
    this part and compute only :func:`~wasserstein_est.updates.kalman.fast_mean_part`: the numbers are those
    of a recomputation, bit for bit.
    """

    post_cov: np.ndarray  #: the posterior covariance (n, n), read-only
    gain: np.ndarray  #: K (n, m), read-only
    S: np.ndarray  #: C P C^T + R (m, m), read-only
    chol: np.ndarray | tuple | None  #: lower Cholesky factor of S; None for the scalar-sensor form (``gain[:, 0]``
    #: and ``S[0, 0]`` suffice there), the floats (l00, l10, l11) for a 2-D sensor
    log_norm: float  #: log det S + m log(2 pi)


def fast_covariance_part(cov, C, R, covariance_form: str, R_factor=None) -> _CovariancePart | None:
    """The covariance, gain and innovation covariance of the kernel, or None outside its range.

    ``R_factor`` is the sensor's ``R_factor`` (:class:`~wasserstein_est.LinearMeasurement`; factored once per sensor; factored here when
    None).  Call under ``np.errstate(all="ignore")`` (a non-finite intermediate makes it decline; an
    underflow to zero is harmless).
    """
    m, n = C.shape
    if covariance_form == "joseph":
        if m == 1:
            return _fast_scalar_covariance(cov, C[0], float(R[0, 0]))
        if m == 2:
            return _fast_pair_covariance(cov, C, R, R_factor)
        return _fast_joseph_covariance(cov, C, R, R_factor)
    CP = C @ cov  # (m, n)
    S = CP @ C.T + R
    S = 0.5 * (S + S.T)
    if not FAST_RANGE[0] < abs(S).max() < FAST_RANGE[1]:  # also False for NaN
        return None
    L, info = dpotrf(S, lower=1, clean=1)
    if info != 0:
        return None
    X, info = dpotrs(L, CP, lower=1)
    gain = freeze(X).T  # (n, m) = P C^T S^-1, a view of a read-only base
    post_cov = cov - gain @ CP
    post_cov = 0.5 * (post_cov + post_cov.T)
    if not math.isfinite(post_cov.sum()):  # a non-finite gain makes the posterior non-finite too
        return None
    _check_standard_form(post_cov[None])
    log_norm = _log_det_factor(L.diagonal().tolist()) + m * LOG_2PI
    return _CovariancePart(freeze(post_cov), gain, freeze(S), L, log_norm)


def _fast_joseph_covariance(cov, C, R, R_factor) -> _CovariancePart | None:
    r"""The Joseph-form covariance part for m > 1, from the factor :math:`L_P` of the prior covariance.

    With :math:`G = C L_P`: :math:`S = G G^T + R` (a Gram product, exactly symmetric),
    :math:`K = P C^T S^{-1}` by the Cholesky factor of S, and
    :math:`P^+ = F F^T`, :math:`F = [L_P - K G,\; K L_R]` as in :func:`~wasserstein_est.updates.kalman.joseph_covariance`.
    """
    m, n = C.shape
    LP, info = dpotrf(cov, lower=1, clean=1)
    if info != 0:  # singular P: the eigendecomposition factor of the general path
        return None
    G = C @ LP  # (m, n)
    S = G @ G.T  # BLAS syrk: symmetric
    S += R
    diag = S.diagonal().tolist()
    # the range that needs no rescaling: max |S_ij| = max_i S_ii for positive definite S
    if not FAST_RANGE[0] < max(diag) < FAST_RANGE[1]:  # also False for NaN
        return None
    L, info = dpotrf(S, lower=1, clean=1)
    if info != 0:
        return None
    X, info = dpotrs(L, C @ cov, lower=1)
    gain = freeze(X).T  # (n, m) = P C^T S^-1, a view of a read-only base
    if R_factor is None:
        R_factor, info = dpotrf(R, lower=1, clean=1)
        if info != 0:
            return None
    F = np.empty((n, n + m))
    np.subtract(LP, gain @ G, out=F[:, :n])
    np.matmul(gain, R_factor, out=F[:, n:])
    post_cov = F @ F.T  # a Gram product: BLAS syrk, symmetric
    if not math.isfinite(post_cov.sum()):  # a non-finite gain makes the posterior non-finite too
        return None
    log_norm = _log_det_factor(L.diagonal().tolist()) + m * LOG_2PI
    return _CovariancePart(freeze(post_cov), gain, freeze(S), L, log_norm)


def _fast_pair_covariance(cov, C, R, R_factor) -> _CovariancePart | None:
    r"""The Joseph-form covariance part for a 2-D sensor: S, its Cholesky factor and inverse in closed form.

    With :math:`G = C L_P` and :math:`S = G G^T + R = [[a, b], [b, d]]`: :math:`L_S = [[\sqrt a, 0], [l_{10}, l_{11}]]`,
    :math:`l_{10} = b / \sqrt a`, :math:`l_{11} = \sqrt{d - l_{10}^2}`, and
    :math:`S^{-1} = L_S^{-T} L_S^{-1}` in Python floats (a LAPACK call costs more than the arithmetic);
    :math:`K = (S^{-1} C P)^T` and :math:`P^+ = \Phi \Phi^T`,
    :math:`\Phi = [L_P - K C L_P,\; K L_R]` as :func:`~wasserstein_est.updates.kalman._fast_joseph_covariance`.
    ``chol`` is the tuple :math:`(l_{00}, l_{10}, l_{11})`, which
    :func:`~wasserstein_est.updates.kalman.fast_mean_part` uses in floats too.
    """
    n = C.shape[1]
    LP, info = dpotrf(cov, lower=1, clean=1)
    if info != 0:  # singular P: the eigendecomposition factor of the general path
        return None
    G = C @ LP  # (2, n)
    (s00, s01), (_, s11) = (G @ G.T).tolist()  # a Gram product (BLAS syrk): exactly symmetric
    (r00, r01), (_, r11) = R.tolist()
    a, b, d = s00 + r00, s01 + r01, s11 + r11
    lo, hi = FAST_RANGE  # the range that needs no rescaling: max |S_ij| = max(a, d) for positive definite S
    if not (a > 0.0 and d > 0.0 and a < hi and d < hi and (a > lo or d > lo)):  # also False for NaN
        return None
    l00 = math.sqrt(a)
    l10 = b / l00
    t = d - l10 * l10
    if not t > 0.0:
        return None
    l11 = math.sqrt(t)
    u, v, w = 1.0 / l00, -l10 / (l00 * l11), 1.0 / l11  # L_S^-1 = [[u, 0], [v, w]]
    X = np.array([[u * u + v * v, v * w], [v * w, w * w]]) @ (C @ cov)  # S^-1 C P, (2, n)
    gain = freeze(X).T  # (n, 2) = P C^T S^-1
    F = np.empty((n, n + 2))
    np.subtract(LP, gain @ G, out=F[:, :n])
    np.matmul(gain, R_factor, out=F[:, n:])
    post_cov = F @ F.T  # a Gram product: BLAS syrk, symmetric
    # PSD: a finite trace bounds every entry (|P_ij| <= sqrt(P_ii P_jj)); NaN propagates to it
    if not math.isfinite(post_cov.trace()):
        return None
    log_norm = _log_det_factor([l00, l11]) + 2.0 * LOG_2PI
    return _CovariancePart(freeze(post_cov), gain, freeze(np.array([[a, b], [b, d]])), (l00, l10, l11), log_norm)


def _log_det_factor(diag: list) -> float:
    """log det(L L^T) from the (positive) diagonal of L: one log of the product unless it could under/overflow."""
    p = math.prod(diag)
    return 2.0 * math.log(p) if 1e-300 < p < 1e300 else 2.0 * math.fsum(map(math.log, diag))


def _fast_scalar_covariance(cov, c, r) -> _CovariancePart | None:
    """The Joseph-form covariance part for a scalar sensor y = c^T x + n, n ~ N(0, r): S is a number."""
    Pc = cov @ c  # P c = (c^T P)^T, P symmetric
    s = float(Pc @ c) + r  # Python floats from here: cheaper than NumPy scalars
    if not FAST_RANGE[0] < s < FAST_RANGE[1]:  # not positive definite, not finite, or needs scaling
        return None
    k = Pc / s  # the gain, (n,)
    LP, info = dpotrf(cov, lower=1, clean=1)
    if info != 0:  # singular P: the eigendecomposition factor of the general path
        return None
    n = len(c)
    F = np.empty((n, n + 1))  # [(I - k c^T) L_P, k sqrt(r)], as joseph_covariance
    F[:, :n] = LP - np.multiply.outer(k, c @ LP)
    F[:, n] = k * math.sqrt(r) if r > 0.0 else 0.0
    # |F|^2 finite makes every entry of F F^T finite (Cauchy-Schwarz); NaN propagates
    if not math.isfinite(np.vdot(F, F)):
        return None
    post_cov = F @ F.T  # a Gram product: BLAS syrk, symmetric
    return _CovariancePart(freeze(post_cov), freeze(k)[:, None], freeze(np.array([[s]])), None,
                           math.log(s) + LOG_2PI)


def fast_mean_part(mean, y, C, part: _CovariancePart):
    r"""``(post_mean, innovation, log_likelihood)`` of the kernel given its covariance part, or None.

    .. math:: \nu = y - C x, \quad x^+ = x + K \nu, \quad
              \log p(y) = -\tfrac12 (\nu^T S^{-1} \nu + \log\det S + m \log 2\pi).

    None when a result is not finite (the caller runs the guarded update).
    """
    if part.chol is None:  # scalar sensor
        nu = y[0] - mean @ C[0]
        post_mean = mean + part.gain[:, 0] * nu
        loglik = -0.5 * (nu * nu / part.S[0, 0] + part.log_norm)
        nu = freeze(np.array([nu]))
    elif type(part.chol) is tuple:  # 2-D sensor: L_S's entries as floats
        nu = freeze(y - C @ mean)
        n0, n1 = nu.tolist()
        l00, l10, l11 = part.chol
        z0 = n0 / l00
        z1 = (n1 - l10 * z0) / l11
        post_mean = mean + part.gain @ nu
        loglik = -0.5 * (z0 * z0 + z1 * z1 + part.log_norm)
    else:
        nu = freeze(y - C @ mean)
        z, _ = dpotrs(part.chol, nu, lower=1)
        post_mean = mean + part.gain @ nu
        loglik = -0.5 * (nu @ z + part.log_norm)
    if not math.isfinite(loglik + post_mean @ post_mean):
        return None
    return post_mean, nu, float(loglik)


def _check_standard_form(post_covs: np.ndarray) -> None:
    """P - K C P loses positive semi-definiteness to cancellation when P is ill-conditioned: refuse, never return it."""
    eig = np.linalg.eigvalsh(post_covs)
    bad = eig[..., 0] < -PSD_RTOL * np.max(np.abs(eig), axis=-1)
    if np.any(bad):
        raise ValueError(
            "covariance_form='standard' gave an indefinite posterior covariance (smallest eigenvalue "
            f"{float(np.min(eig[..., 0])):.3g}): P - K C P cancels in float64 for an ill-conditioned prior; "
            "use covariance_form='joseph' (the default)"
        )


@dataclass(frozen=True)
class KalmanStep:
    """The result of a Kalman update with its intermediate quantities (arrays read-only)."""

    posterior: Gaussian  #: the posterior N(x^+, P^+)
    gain: np.ndarray  #: Kalman gain K (n, m), the paper's H*
    innovation: np.ndarray  #: y - C x (m,)
    innovation_cov: np.ndarray  #: S = C P C^T + R (m, m)
    log_likelihood: float  #: log N(y; C x, S)


def check_linearization(meas, linearization) -> None:
    """``linearization`` must name a method even for a linear sensor (where it is not used)."""
    if not isinstance(linearization, str) or linearization not in LINEARIZATIONS:
        raise ValueError(f"linearization must be one of {', '.join(LINEARIZATIONS)}; got {linearization!r}")


def fast_y(y, meas) -> np.ndarray:
    """``meas.check_y(y)``, skipped (same value) for a finite float64 vector of the right length."""
    if (type(y) is np.ndarray and y.dtype == np.float64 and y.shape == (meas.dim_meas,)
            and math.isfinite(y[0] if y.shape[0] == 1 else y.sum())):  # a finite sum: every entry finite
        return y
    return meas.check_y(y)


def check_gaussian_pair(prior: Gaussian, meas, *, allow_nonlinear: bool = False) -> None:
    if not isinstance(prior, Gaussian):
        fix = (": a mixture prior takes the Gaussian sum filter, gsf_step (update='gsf' in run_filter)"
               if isinstance(prior, GaussianMixture) else "")
        raise ValueError(f"prior must be a Gaussian; got {type(prior).__name__}{fix}")
    kinds = (LinearMeasurement, NonlinearMeasurement) if allow_nonlinear else (LinearMeasurement,)
    if not isinstance(meas, kinds):
        names = " or ".join(k.__name__ for k in kinds)
        raise ValueError(f"meas must be a {names}; got {type(meas).__name__}")
    meas.check_state_dim(prior.dim)


def kalman_step(
    prior: Gaussian, meas, y, *, covariance_form: CovarianceForm = "joseph", linearization: str = "unscented",
    unscented_params: dict | None = None,
) -> KalmanStep:
    r"""Kalman update returning the posterior, gain, innovation, its covariance and log-likelihood.

    Parameters
    ----------
    prior : Gaussian
    meas : LinearMeasurement or NonlinearMeasurement
        A nonlinear sensor is linearized about the prior: ``"first-order"``
        gives the extended Kalman filter, ``"unscented"`` (default) the
        unscented (statistical-linearization) update.
    y : array-like (m,)
        Or a column (m, 1); a scalar when m = 1.
    covariance_form : {"joseph", "standard"}
        ``"joseph"`` (default) evaluates :math:`(I-KC)P(I-KC)^T + KRK^T`, which
        stays PSD under round-off; ``"standard"`` evaluates the paper's
        eq. (sigmae+), :math:`P - K C P`.
    linearization : {"unscented", "first-order"}
    unscented_params : dict, optional
        Sigma-point ``alpha``, ``beta``, ``kappa`` of the unscented
        linearization (defaults 1, 2, 0; :mod:`wasserstein_est.models.unscented`).

    Returns
    -------
    KalmanStep
        ``.posterior`` (Gaussian), ``.gain`` (n, m), ``.innovation`` (m,),
        ``.innovation_cov`` (m, m) and ``.log_likelihood``
        :math:`\log \mathcal N(y; C x, C P C^T + R)`.

    Raises
    ------
    ValueError
        As :func:`~wasserstein_est.kalman_update`.
    """
    yv, fast = _checked_fast_update(prior, meas, y, covariance_form, linearization)
    if fast is not None:
        mean, cov, gain, nu, S, loglik = fast
        return KalmanStep(Gaussian._wrap(mean, cov), gain, nu, S, loglik)
    return _guarded_kalman_step(prior, meas, yv, covariance_form, linearization, unscented_params)


def _checked_fast_update(prior, meas, y, covariance_form, linearization):
    """The argument checks of :func:`~wasserstein_est.kalman_step`; returns (validated y, the kernel's result or None)."""
    check_gaussian_pair(prior, meas, allow_nonlinear=True)
    check_linearization(meas, linearization)
    yv = fast_y(y, meas)
    if covariance_form not in ("joseph", "standard"):
        raise ValueError(f"covariance_form must be 'joseph' or 'standard'; got {covariance_form!r}")
    if type(meas) is not LinearMeasurement:
        return yv, None
    return yv, _fast_linear_update(prior.mean, prior.cov, meas, yv, covariance_form)


def _guarded_kalman_step(prior, meas, yv, covariance_form, linearization, unscented_params) -> KalmanStep:
    """:func:`~wasserstein_est.kalman_step` by :func:`~wasserstein_est.updates.kalman.linear_update_batch` (any sensor; its guards raise or rescale)."""
    C, R, offsets = component_models(prior.mean[None], prior.cov[None], meas, linearization, unscented_params)
    b = linear_update_batch(
        prior.mean[None],
        prior.cov[None],
        C,
        R,
        yv,
        covariance_form=covariance_form,
        name="innovation covariance C P C^T + R",
        indexed=False,
        offsets=offsets,
        residual=innovation_residual(meas),
    )
    post = Gaussian._trusted(b.means[0], b.covs[0])
    gain, nu, S = (freeze(np.array(a[0])) for a in (b.gains, b.innovations, b.innovation_covs))  # own bases
    return KalmanStep(post, gain, nu, S, float(b.log_likelihoods[0]))


def kalman_update(
    prior: Gaussian, meas, y, *, covariance_form: CovarianceForm = "joseph", linearization: str = "unscented",
    unscented_params: dict | None = None,
) -> Gaussian:
    r"""Posterior of the Kalman update, the paper's eqs. (update) and (sigmae+).

    .. math:: x^+ = x + K(y - Cx), \quad P^+ = (I - KC) P (I - KC)^T + K R K^T,
              \quad K = P C^T (C P C^T + R)^{-1}.

    Parameters
    ----------
    prior, meas, y, covariance_form, linearization, unscented_params
        As :func:`~wasserstein_est.kalman_step`.

    Returns
    -------
    Gaussian
        The posterior :math:`\mathcal N(x^+, P^+)`.

    Raises
    ------
    ValueError
        On mismatched dimensions, a non-finite ``y``, an innovation
        covariance that is not positive definite, a ``y`` so far from the
        prior that its squared Mahalanobis distance overflows float64
        (:math:`|y - Cx|/\sigma \gtrsim 10^{154}`: the log-likelihood would be
        -inf), an update that overflows float64, or an indefinite result of
        ``covariance_form="standard"``.

    Examples
    --------
    >>> import numpy as np, wasserstein_est as we
    >>> prior = we.Gaussian([0.0, 1.0], np.eye(2))
    >>> post = we.kalman_update(prior, we.LinearMeasurement([[1.0, 0.0]], [[1.0]]), [2.0])
    >>> post.mean  # the gain is P C^T / (C P C^T + R) = [0.5, 0]
    array([1., 1.])
    >>> post.cov
    array([[0.5, 0. ],
           [0. , 1. ]])
    """
    yv, fast = _checked_fast_update(prior, meas, y, covariance_form, linearization)
    if fast is not None:  # the kernel's posterior, without the KalmanStep record
        return Gaussian._wrap(fast[0], fast[1])
    return _guarded_kalman_step(prior, meas, yv, covariance_form, linearization, unscented_params).posterior


def kalman_gains(
    covs: np.ndarray, C: np.ndarray, R: np.ndarray, *, name: str = "innovation covariance C P_i C^T + R"
) -> np.ndarray:
    r"""Batched Kalman gains :math:`H_i = P_i C^T (C P_i C^T + R)^{-1}`, eqs. (H), (Hi); (M, n, n) -> (M, n, m)."""
    S = innovation_covariance(covs, C, R)
    L = cholesky_or_raise(S, name, indexed=covs.shape[0] > 1)
    return np.swapaxes(chol_solve(L, C @ covs), -1, -2)


def kalman_gain(prior: Gaussian, meas: LinearMeasurement) -> np.ndarray:
    r"""Kalman gain :math:`K = P C^T (C P C^T + R)^{-1}`, the paper's eq. (H).

    Parameters
    ----------
    prior : Gaussian
    meas : LinearMeasurement

    Returns
    -------
    ndarray (n, m)
        The gain :math:`K`.

    Raises
    ------
    ValueError
        On mismatched dimensions, or an innovation covariance
        :math:`C P C^T + R` that is not positive definite.
    """
    check_gaussian_pair(prior, meas)
    return kalman_gains(prior.cov[None], meas.C, meas.R, name="innovation covariance C P C^T + R")[0]


def gain_update(prior: Gaussian, meas: LinearMeasurement, y, H) -> Gaussian:
    r"""Posterior for an arbitrary gain :math:`H` (with :math:`G = I - HC`).

    .. math:: x^+ = x + H (y - C x), \quad P^+ = (I - HC) P (I - HC)^T + H R H^T.

    This is the posterior-error covariance of the linear map for any ``H``
    (the bracket of the paper's eq. (costi2)); with the Kalman gain it equals
    :func:`~wasserstein_est.kalman_update`.

    Parameters
    ----------
    prior : Gaussian
    meas : LinearMeasurement
    y : array-like (m,)
        Or a column (m, 1); a scalar when m = 1.
    H : array-like (n, m)
        Any gain.

    Returns
    -------
    Gaussian
        :math:`\mathcal N(x^+, P^+)` as above (Joseph form, exactly symmetric).

    Raises
    ------
    ValueError
        On mismatched shapes, non-finite ``y`` or ``H``, or a result that
        overflows float64.
    """
    check_gaussian_pair(prior, meas)
    yv = meas.check_y(y)
    Hm = check_array(H, "H", shape=(meas.dim_state, meas.dim_meas))
    with np.errstate(over="ignore", invalid="ignore"):
        mean = prior.mean + Hm @ (yv - meas.C @ prior.mean)
        cov = joseph_covariance(prior.cov[None], Hm[None], meas.C, meas.R)[0]
    if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(cov))):
        raise ValueError(
            f"H is too large for float64 here: the posterior x + H(y - Cx), (I-HC)P(I-HC)^T + HRH^T overflows "
            f"(max |H| = {float(np.max(np.abs(Hm))):.3g}); rescale the units"
        )
    return Gaussian._trusted(mean, cov)


def measurement_batch(means, covs, C, R, Y, *, offsets=None, name="innovation covariance C P_i C^T + R",
                      residual=None):
    r"""Updates of the same components for T measurements at once (Monte Carlo campaigns).

    The gains and posterior covariances do not depend on ``y``, so they are
    computed once; the innovations :math:`\nu_{ti} = y_t - C_i x_i - b_i`, the
    means and the log-likelihoods are batched over (T, M).  ``residual`` as in
    :func:`~wasserstein_est.updates.kalman.linear_update_batch`.

    Returns
    -------
    gains (M, n, m), post_covs (M, n, n), post_means (T, M, n), log_likelihoods (T, M),
    squared Mahalanobis distances (T, M)
    """
    with np.errstate(over="ignore", invalid="ignore"):
        S = innovation_covariance(covs, C, R)
    _check_finite_update("the innovation covariance C P C^T + R", S)
    L = cholesky_or_raise(S, name, indexed=covs.shape[0] > 1)
    CP = C @ covs
    with np.errstate(over="ignore", invalid="ignore"):
        gains = np.swapaxes(chol_solve(L, CP), -1, -2)
        post_covs = joseph_covariance(covs, gains, C, R)
    _check_finite_update("the gain or the posterior covariance", gains, post_covs)
    predicted = np.einsum("...jk,...k->...j", C, means)
    if offsets is not None:
        predicted = predicted + offsets
    nu = Y[:, None, :] - predicted[None] if residual is None else residual(Y[:, None, :], predicted[None])  # (T, M, m)
    z = np.linalg.solve(L, np.transpose(nu, (1, 2, 0)))  # (M, m, T)
    maha = np.sum(z**2, axis=1).T  # (T, M)
    m = C.shape[-2]
    loglik = -0.5 * (maha + chol_logdet(L)[None] + m * LOG_2PI)
    with np.errstate(over="ignore", invalid="ignore"):
        post_means = means[None] + np.einsum("ijk,tik->tij", gains, nu)
    _check_finite_update("the posterior mean", post_means)
    return gains, post_covs, post_means, loglik, maha


def kalman_update_batch(prior: Gaussian, meas, Y, *, linearization: str = "unscented",
                        unscented_params: dict | None = None) -> list[Gaussian]:
    """:func:`~wasserstein_est.kalman_update` for a batch of measurements ``Y`` (T, m): one posterior per row.

    ``Y`` may also be stacked columns (T, m, 1), or (T,) for a 1-D sensor.

    Parameters
    ----------
    prior : Gaussian
    meas : LinearMeasurement or NonlinearMeasurement
    Y : array-like (T, m)
    linearization, unscented_params
        As in :func:`~wasserstein_est.kalman_update`.

    Returns
    -------
    list of Gaussian
        T posteriors, one per row of ``Y``.

    Raises
    ------
    ValueError
        On mismatched shapes, non-finite ``Y``, or an innovation covariance
        that is not positive definite.
    """
    check_gaussian_pair(prior, meas, allow_nonlinear=True)
    Yv = as_measurement_batch(Y, meas.dim_meas)
    C, R, offsets = component_models(prior.mean[None], prior.cov[None], meas, linearization, unscented_params)
    _, covs, means, _, _ = measurement_batch(prior.mean[None], prior.cov[None], C, R, Yv, offsets=offsets,
                                          name="innovation covariance C P C^T + R",
                                          residual=innovation_residual(meas))
    return [Gaussian._trusted(means[t, 0], covs[0]) for t in range(Yv.shape[0])]


#: F_inf = |A^T c|^2 at or below this fraction of |c|^2 |A|_F^2 is round-off of an earlier projection
#: (~(n eps)^2 ~ 1e-30): the sensor row does not see the diffuse part.  A genuine diffuse variance below
#: 1e-24 of the largest (a standard deviation 1e-12 of the largest) is taken for round-off too.
DIFFUSE_TOL = 1e-24


@dataclass(frozen=True)
class DiffuseBelief:
    r"""A Gaussian whose covariance is kept in two parts, :math:`P = \kappa A A^T + P_*`.

    ``kappa`` is a power of two (the prior's scale), ``A`` (n, r) a factor of
    the diffuse part :math:`P_\infty = A A^T` (r columns, one fewer after each
    measurement row that sees it) and ``Ps`` the finite part.  Every update and
    prediction on it is exact at this finite :math:`\kappa` (no
    :math:`1/\kappa` term is dropped); see :func:`~wasserstein_est.updates.kalman.diffuse_update`.
    """

    mean: np.ndarray
    A: np.ndarray
    Ps: np.ndarray
    kappa: float

    @property
    def rank(self) -> int:
        """Columns of ``A`` left (0: the diffuse period is over and the covariance is ``Ps``)."""
        return self.A.shape[1]

    def cov(self) -> np.ndarray:
        """The covariance :math:`\\kappa A A^T + P_*` in one array."""
        return symmetric_part(self.kappa * (self.A @ self.A.T) + self.Ps)

    def gaussian(self) -> Gaussian:
        """The belief as a :class:`~wasserstein_est.Gaussian`."""
        return Gaussian._trusted(self.mean.copy(), self.cov())


def diffuse_split(prior: Gaussian) -> DiffuseBelief:
    r"""The prior as :math:`\kappa P_\infty + P_*`, exactly: :math:`\kappa` a power of two of its scale.

    A diagonal prior puts the variances below 1e-8 of the largest in
    :math:`P_*` (they are then not confused with round-off of the diffuse
    part); otherwise :math:`P_\infty = P / \kappa` and :math:`P_* = 0`
    (dividing by a power of two is exact).
    """
    P = prior.cov
    d = np.diag(P)
    kappa = power_of_two_scale(float(d.max()))
    if np.count_nonzero(P - np.diag(d)) == 0:
        big = d >= 1e-8 * d.max()
        A = np.diag(np.sqrt(np.where(big, d, 0.0) / kappa))[:, big]
        Ps = np.diag(np.where(big, 0.0, d))
    else:
        Ps = np.zeros_like(P)
        A = _psd_root(P / kappa)
        norms = np.sqrt(np.sum(A * A, axis=0))
        # a singular prior's eigen factor has columns at round-off: below P's own rounding (eps |P|), dropped
        A = A[:, norms > np.sqrt(np.finfo(float).eps) * norms.max()]
    return DiffuseBelief(prior.mean.copy(), np.array(A, dtype=float), Ps, kappa)


def _diffuse_row(b: DiffuseBelief, c: np.ndarray, v: float):
    r"""One whitened scalar row :math:`y = c^T x + n`, :math:`n \sim N(0, 1)`, with innovation ``v``.

    With :math:`a = A^T c`, :math:`F_\infty = a^T a`, :math:`M_\infty = A a`,
    :math:`M_* = P_* c`, :math:`F_* = c^T P_* c + 1` the exact update at finite
    :math:`\kappa` (:math:`F = \kappa F_\infty + F_*`, :math:`g = \kappa / F`) is

    .. math::

        K &= g (M_\infty + M_* / \kappa), \qquad x^+ = x + K v, \\
        A^+ &= A\, Q_\perp \quad (Q_\perp: \text{an orthonormal basis of } a^\perp), \\
        P_*^+ &= (I - K c^T) P_* (I - K c^T)^T + K K^T + \frac{g^2 F_\infty}{\kappa} e e^T,
        \quad e = M_\infty F_* / F_\infty - M_*,

    and :math:`\kappa A^+ A^{+T} + P_*^+` is the Joseph form of the whole
    covariance.  When the row does not see the diffuse part
    (:math:`F_\infty` at round-off, :data:`DIFFUSE_TOL`) it is the usual
    update of :math:`P_*` and ``A`` is unchanged.  Returns the new belief and
    :math:`\log N(v; 0, F)`.
    """
    kappa, A, Ps = b.kappa, b.A, b.Ps
    a = A.T @ c
    f_inf = float(a @ a)
    Ms = Ps @ c
    f_s = float(c @ Ms) + 1.0
    n = len(c)
    if A.shape[1] and f_inf > DIFFUSE_TOL * float(c @ c) * float(np.vdot(A, A)):
        M_inf = A @ a
        denom = f_inf + f_s / kappa  # F / kappa
        g = 1.0 / denom
        K = g * (M_inf + Ms / kappa)
        e = M_inf * (f_s / f_inf) - Ms
        J = np.eye(n) - np.outer(K, c)
        Ps = J @ Ps @ J.T + np.outer(K, K) + (g * g * f_inf / kappa) * np.outer(e, e)
        Q, _ = np.linalg.qr(a[:, None], mode="complete")
        A = A @ Q[:, 1:]
        loglik = -0.5 * (LOG_2PI + math.log(kappa) + math.log(denom) + v * v / denom / kappa)
    else:
        K = Ms / f_s
        J = np.eye(n) - np.outer(K, c)
        Ps = J @ Ps @ J.T + np.outer(K, K)
        loglik = -0.5 * (LOG_2PI + math.log(f_s) + v * v / f_s)
    return DiffuseBelief(b.mean + K * v, A, symmetric_part(Ps), kappa), loglik


def diffuse_update(b: DiffuseBelief, meas: LinearMeasurement, y: np.ndarray):
    r"""The Kalman update of a :class:`DiffuseBelief`, exact at its finite :math:`\kappa` (eqs. (update), (sigmae+)).

    The sensor is whitened, :math:`L_R^{-1} y = L_R^{-1} C x + n'` with
    :math:`R = L_R L_R^T`, and its rows are processed one at a time
    (Koopman and Durbin's univariate treatment of the exact diffuse
    initialization; here no :math:`1/\kappa` term is dropped, so the result
    is that of the finite prior).  A row that sees the diffuse part removes
    one column of ``A``.

    Returns
    -------
    (DiffuseBelief, KalmanStep)
        The posterior and the step record (its ``posterior`` is the
        posterior as one Gaussian; ``gain`` is :math:`P^+ C^T R^{-1}`, which
        equals :math:`P C^T S^{-1}`).
    """
    C, R = meas.C, meas.R
    L = np.linalg.cholesky(R)
    Cw = solve_triangular(L, C, lower=True)
    nu = y - C @ b.mean
    S = symmetric_part(b.kappa * ((C @ b.A) @ (C @ b.A).T) + C @ b.Ps @ C.T + R)
    yw = solve_triangular(L, y, lower=True)
    loglik = -float(np.log(np.diag(L)).sum())
    post = b
    for i in range(C.shape[0]):
        post, ll = _diffuse_row(post, Cw[i], float(yw[i] - Cw[i] @ post.mean))
        loglik += ll
    # A^+ is orthogonal to every row of C (each was projected out or did not see it): K = P_*^+ C^T R^-1
    gain = solve_triangular(L, Cw @ post.Ps, lower=True, trans="T").T
    step = KalmanStep(post.gaussian(), freeze(gain), freeze(nu), freeze(S), loglik)
    return post, step


def diffuse_predict(b: DiffuseBelief, dynamics, u=None) -> DiffuseBelief:
    r"""Linear prediction of a :class:`DiffuseBelief`: :math:`x' = F x + B u`, :math:`A' = F A`, :math:`P_*' = F P_* F^T + Q`."""
    F = dynamics.F
    mean = F @ b.mean
    off = dynamics.offset(u)
    if off is not None:
        mean = mean + off
    return DiffuseBelief(mean, F @ b.A, symmetric_part(F @ b.Ps @ F.T + dynamics.Q), b.kappa)


#: A Gaussian prior starts diffuse (:func:`~wasserstein_est.updates.kalman.run_diffuse_head`) when a whitened sensor row sees a prior
#: variance this many times its noise, or when the prior's variances span this ratio squared: the
#: plain Kalman recursion loses ~eps x this ratio to cancellation (2.4 % at 1e16, 4e51 at 1e100).
DIFFUSE_RATIO = 1e4


def whitened_sensor(L: np.ndarray, C: np.ndarray) -> np.ndarray:
    """:math:`L^{-1} C` for the lower Cholesky factor L of R, by NumPy's LAPACK solve.

    SciPy's ``solve_triangular`` and its LAPACK ``trtrs`` (SciPy's own OpenBLAS) cost ~17 us to ~20 ms a
    call on a 2 x 4 system here, the slow end when their threads contend with other work on the machine
    (as :func:`~wasserstein_est.updates.ensemble.common.whiten` found), against a few microseconds for
    ``numpy.linalg.solve``; ``run_filter`` calls this once per run.
    """
    return np.linalg.solve(L, C)


def diffuse_start(belief: Gaussian, meas) -> bool:
    """Whether a Kalman run starts ``belief`` in the two-part form of :class:`DiffuseBelief` (:data:`~wasserstein_est.updates.kalman.DIFFUSE_RATIO`)."""
    if type(meas) is not LinearMeasurement or meas.dim_state != belief.dim:
        return False
    try:
        L = np.linalg.cholesky(meas.R)
    except np.linalg.LinAlgError:  # a singular R: no whitening; the plain recursion
        return False
    Cw = whitened_sensor(L, meas.C)
    seen = np.einsum("ij,jk,ik->i", Cw, belief.cov, Cw)
    d = np.diag(belief.cov)
    pos = d[d > 0]
    return bool(seen.max() >= DIFFUSE_RATIO or (pos.size and pos.max() >= DIFFUSE_RATIO**2 * pos.min()))


@dataclass(frozen=True)
class DiffuseHead:
    """What :func:`~wasserstein_est.updates.kalman.run_diffuse_head` hands to the ordinary loop."""

    start: int  #: the first step the ordinary loop runs
    belief: Gaussian  #: its belief (the covariance is the finite part alone once the diffuse part is gone)
    lists: tuple  #: priors, posteriors, log-likelihoods, statuses, results of steps 0 .. start - 1


def run_diffuse_head(belief: Gaussian, dyn_at, meas_at, rows, us, update_first: bool) -> DiffuseHead:
    r"""The first steps of a Kalman run from a vague prior, exact at its finite scale.

    The prior covariance is kept as :math:`\kappa A A^T + P_*`
    (:func:`~wasserstein_est.updates.kalman.diffuse_split`) and updated and predicted
    in that form (:func:`~wasserstein_est.updates.kalman.diffuse_update`,
    :func:`~wasserstein_est.updates.kalman.diffuse_predict`) until every column of
    ``A`` has been seen by a measurement row; the ordinary loop takes over
    from there, on :math:`P_*`.  A step whose models are not linear hands
    over at once (as the plain Kalman recursion).
    """
    T = len(rows)
    b = diffuse_split(belief)
    lists = ([], [], [], [], [])
    k = 0
    while k < T and b.rank:
        dyn, m_k = dyn_at(k), meas_at(k)
        if type(m_k) is not LinearMeasurement or (type(dyn) is not LinearDynamics and not (update_first and k == T - 1)):
            break
        m_k.check_state_dim(b.mean.shape[0])
        if not update_first:
            b = _diffuse_predicted(b, dyn, us[k])
        prior = b.gaussian()
        if rows[k] is None:
            post, ll, res = prior, 0.0, None
        else:
            try:
                y = m_k.check_y(rows[k])
            except ValueError as exc:
                raise ValueError(f"ys[{k}]: {exc}") from None
            b, res = diffuse_update(b, m_k, y)
            post, ll = res.posterior, res.log_likelihood
        for lst, v in zip(lists, (prior, post, ll, None, res)):
            lst.append(v)
        if update_first and k < T - 1:
            b = _diffuse_predicted(b, dyn, us[k])
        k += 1
    return DiffuseHead(k, b.gaussian(), lists)


def _diffuse_predicted(b, dyn, u):
    """:func:`~wasserstein_est.updates.kalman.diffuse_predict` with the checks and errors of the exact prediction (state dimension, ``u``, overflow)."""
    dyn.check_state_dim(b.mean.shape[0])
    with np.errstate(over="ignore", invalid="ignore"):
        out = diffuse_predict(b, dyn, u)  # dyn.offset(u) validates u
        finite = np.isfinite(out.mean.sum() + out.Ps.sum() + out.kappa * np.vdot(out.A, out.A))
    if not finite:
        raise FloatingPointError("the predicted belief overflows float64 (its mean or covariance is not finite): "
                                 "the dynamics grow the belief beyond ~1e308")
    return out


# ---------------------------------------------------------------------------------------------------------
# Batched kernels on stacks of K components (the GSF's M components, the trials' B x M): validated arrays
# in, no guards; every result comes with a mask ``ok`` of the components inside the benign range, and the
# callers send the others through :func:`~wasserstein_est.updates.kalman.linear_update_batch` (which raises or returns its guarded result).
# ---------------------------------------------------------------------------------------------------------

#: Stacks of at least SMALL_STACK matrices of size up to SMALL_DIM are factored and solved by closed-form
#: column recursions on the stack's entries (a few elementwise NumPy calls per entry) instead of one LAPACK
#: call per matrix (NumPy's stacked ``cholesky`` / ``solve`` cost ~0.1-0.3 us of fixed overhead per matrix,
#: so they win on short stacks and lose on long ones).
SMALL_DIM, SMALL_STACK = 6, 48


def stack_right(X: np.ndarray, A: np.ndarray) -> np.ndarray:
    """X_k A for a stack X (K, p, q) and one A (q, r), as one BLAS product (K p, q) x (q, r)."""
    K, p, q = X.shape
    return (np.ascontiguousarray(X).reshape(K * p, q) @ A).reshape(K, p, A.shape[1])


def gram(A: np.ndarray) -> np.ndarray:
    """A_k A_k^T for a stack (K, n, q), exactly symmetric.

    For long stacks of small matrices entry by entry, :math:`G_{ij} = \\sum_l A_{il} A_{jl}` for
    i <= j, on the stack laid out entries-first (n, q, K), so that every operation runs over K
    contiguous numbers (a stack of tiny matrix products costs ~0.1 us per matrix in NumPy, and
    elementwise passes over strided views of the stack cost several times more than over contiguous
    ones); else a stacked matmul.
    """
    K, n, q = A.shape
    if K < SMALL_STACK or n > SMALL_DIM:
        return A @ np.swapaxes(A, -1, -2)
    At = np.ascontiguousarray(A.transpose(1, 2, 0))  # (n, q, K)
    G = np.empty((n, n, K))
    for i in range(n):
        for j in range(i + 1):
            G[i, j] = G[j, i] = np.einsum("lk,lk->k", At[i], At[j])
    return np.ascontiguousarray(G.transpose(2, 0, 1))


def small_cholesky(S: np.ndarray) -> np.ndarray:
    r"""Lower Cholesky factors of a stack (K, m, m) by the column recursion (elementwise over the stack).

    .. math:: L_{jj} = \sqrt{S_{jj} - \textstyle\sum_{k<j} L_{jk}^2}, \quad
              L_{ij} = (S_{ij} - \textstyle\sum_{k<j} L_{ik} L_{jk}) / L_{jj} \quad (i > j),

    on the stack laid out entries-first (m, m, K) (see :func:`~wasserstein_est.updates.kalman.gram`).  Call under
    ``np.errstate(all="ignore")``: where S_k is not positive definite a diagonal entry is NaN or not
    positive (see :func:`~wasserstein_est.updates.kalman.factor_ok`).
    """
    return np.ascontiguousarray(_cholesky_t(_entries_first(S)).transpose(2, 0, 1))


def factor_ok(L: np.ndarray) -> np.ndarray:
    """(K,) bool: the factors whose diagonal is positive (the matrix was numerically positive definite)."""
    return (np.diagonal(L, axis1=-2, axis2=-1) > 0.0).all(axis=-1)


def stack_cholesky(S: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Lower Cholesky factors of a stack (K, m, m) and the mask of the positive definite ones.

    The column recursion (:func:`~wasserstein_est.updates.kalman.small_cholesky`) for long stacks of small matrices, else LAPACK
    (failing matrices found one by one); a failed factor is the identity.  Call under
    ``np.errstate(all="ignore")``.
    """
    K, m, _ = S.shape
    if K >= SMALL_STACK and m <= SMALL_DIM:
        L = small_cholesky(S)
        ok = factor_ok(L)
    else:
        ok = np.ones(K, dtype=bool)
        try:
            return np.linalg.cholesky(S), ok
        except np.linalg.LinAlgError:
            L = np.empty_like(S)
            for k in range(K):  # one by one: an eigenvalue test can pass where Cholesky fails
                try:
                    L[k] = np.linalg.cholesky(S[k])
                except np.linalg.LinAlgError:
                    ok[k], L[k] = False, np.eye(m)
            return L, ok
    if not ok.all():
        L = np.where(ok[:, None, None], L, np.eye(m))
    return L, ok


def small_forward(L: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Z with L_k Z_k = B_k for lower-triangular L (K, m, m) and B (K, m, r): forward substitution
    (entries-first, as :func:`~wasserstein_est.updates.kalman.small_cholesky`)."""
    return np.ascontiguousarray(_forward_t(_entries_first(L), _entries_first(B)).transpose(2, 0, 1))


def _entries_first(A: np.ndarray) -> np.ndarray:
    """A stack (K, p, q) laid out as (p, q, K), contiguous."""
    return np.ascontiguousarray(A.transpose(1, 2, 0))


def _forward_t(Lt: np.ndarray, Bt: np.ndarray) -> np.ndarray:
    """Forward substitution on entries-first stacks Lt (m, m, K), Bt (m, r, K)."""
    m = Lt.shape[0]
    Z = np.empty_like(Bt)
    for j in range(m):
        e = Bt[j]
        for k in range(j):
            e = e - Lt[j, k] * Z[k]
        Z[j] = e / Lt[j, j]
    return Z


def stack_forward(L: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Z with L_k Z_k = B_k (L lower triangular): :func:`~wasserstein_est.updates.kalman.small_forward` or LAPACK, as :func:`~wasserstein_est.updates.kalman.stack_cholesky`."""
    K, m, _ = L.shape
    return small_forward(L, B) if K >= SMALL_STACK and m <= SMALL_DIM else np.linalg.solve(L, B)


def stack_cho_solve(L: np.ndarray, B: np.ndarray, S: np.ndarray) -> np.ndarray:
    """X with S_k X_k = B_k given the Cholesky factors L_k of S_k: forward and back substitution on the
    factors for long stacks of small matrices, else one LAPACK solve with S (cheaper than two)."""
    K, m, _ = L.shape
    if not (K >= SMALL_STACK and m <= SMALL_DIM):
        return np.linalg.solve(S, B)
    Lt = _entries_first(L)
    return np.ascontiguousarray(_back_t(Lt, _forward_t(Lt, _entries_first(B))).transpose(2, 0, 1))


def psd_roots(P: np.ndarray) -> np.ndarray:
    """Factors L_k L_k^T = P_k of a stack: Cholesky, with the eigendecomposition factor where P_k is singular."""
    L, ok = stack_cholesky(P)
    if not ok.all():
        L[~ok] = psd_factor(P[~ok])
    return L


def joseph_gram(covs: np.ndarray, gains: np.ndarray, C: np.ndarray, R_factor: np.ndarray) -> np.ndarray:
    r"""The Joseph form of :func:`~wasserstein_est.updates.kalman.joseph_covariance` for a shared sensor, given :math:`L_R` (one per sensor).

    :math:`F F^T` with :math:`F = [L_{P_k} - K_k (C L_{P_k}),\; K_k L_R]`; stacks (K, n, n),
    (K, n, m), one C (m, n) and :math:`L_R` (m, m).  Stacked products for short stacks, sums of
    elementwise outer products for long ones (:func:`~wasserstein_est.updates.kalman.gram`); exactly symmetric either way.
    """
    LP = psd_roots(covs)
    K, n, m = gains.shape
    if K < SMALL_STACK:
        F = np.concatenate((LP - gains @ (C @ LP), gains @ R_factor), axis=-1)
        return symmetric_part(F @ np.swapaxes(F, -1, -2))
    CL = stack_right(np.swapaxes(LP, -1, -2), C.T)  # (K, n, m): (C L_P)^T
    if m <= 3:
        AL = LP - gains[:, :, None, 0] * CL[:, None, :, 0]
        for j in range(1, m):
            AL -= gains[:, :, None, j] * CL[:, None, :, j]
    else:
        AL = LP - gains @ np.swapaxes(CL, -1, -2)
    return gram(AL) + gram(stack_right(gains, R_factor))


class CovariancePartBatch(NamedTuple):
    """The data-free part of the batched Kalman update of K components (constant sensor)."""

    S: np.ndarray  #: S_k = C P_k C^T + R (K, m, m)
    chol: np.ndarray  #: lower Cholesky factors of S_k (K, m, m); for m = 1 S_k itself (K,)
    log_norm: np.ndarray  #: log det S_k + m log(2 pi), (K,)
    gains: np.ndarray  #: K_k (K, n, m); for m = 1 (K, n)
    post_covs: np.ndarray  #: Joseph-form posterior covariances (K, n, n)
    ok: np.ndarray  #: (K,) bool: S_k positive definite and inside the range that needs no rescaling

    def take(self, index: np.ndarray) -> "CovariancePartBatch":
        """The part of the components ``index`` (an integer array; repeats allowed)."""
        return CovariancePartBatch(*(a[index] for a in self))

    def repeat(self, count: int) -> "CovariancePartBatch":
        """The part of ``count`` copies of the whole stack, one after the other (read-only views for K = 1)."""
        if len(self.ok) == 1:
            return CovariancePartBatch(*(np.broadcast_to(a, (count, *a.shape[1:])) for a in self))
        return CovariancePartBatch(*(np.tile(a, (count,) + (1,) * (a.ndim - 1)) for a in self))


def covariance_part_batch(covs: np.ndarray, C: np.ndarray, R: np.ndarray, R_factor: np.ndarray
                          ) -> CovariancePartBatch:
    r"""Gains, innovation and posterior covariances of K components, batched, no data (Joseph form).

    .. math:: S_k = C P_k C^T + R, \quad K_k = P_k C^T S_k^{-1}, \quad
              P_k^+ = (I - K_k C) P_k (I - K_k C)^T + K_k R K_k^T,

    with the factors of :func:`~wasserstein_est.updates.kalman.stack_cholesky` (closed-form column recursions for long stacks of
    small matrices, LAPACK otherwise; the scalar formulas for m = 1).  Call under ``np.errstate(all="ignore")``; the
    components outside the kernel's range have ``ok`` False (their numbers are not to be used).
    """
    K, n = covs.shape[:2]
    m = C.shape[0]
    if m == 1:
        return _scalar_covariance_part_batch(covs, C[0], float(R[0, 0]))
    if K >= SMALL_STACK and max(m, n) <= SMALL_DIM:
        return _long_covariance_part_batch(covs, C, R, R_factor)
    PCt = stack_right(covs, C.T)  # (K, n, m) = P_k C^T = (C P_k)^T, P_k symmetric
    S = symmetric_part(stack_right(np.swapaxes(PCt, -1, -2), C.T) + R)
    L, ok = stack_cholesky(S)
    # the range that needs no rescaling: max |S_ij| = max_i S_ii for positive definite S
    diag = np.diagonal(S, axis1=-2, axis2=-1)
    if K and not (FAST_RANGE[0] < diag.min() and diag.max() < FAST_RANGE[1]):  # one test where all are benign
        smax = diag.max(axis=-1)
        ok &= (smax > FAST_RANGE[0]) & (smax < FAST_RANGE[1])  # also False for NaN
    if not ok.all():
        S = np.where(ok[:, None, None], S, np.eye(m))
        L = np.where(ok[:, None, None], L, np.eye(m))
    gains = np.swapaxes(stack_cho_solve(L, np.swapaxes(PCt, -1, -2), S), -1, -2)
    log_norm = chol_logdet(L) + m * LOG_2PI
    return CovariancePartBatch(S, L, log_norm, gains, joseph_gram(covs, gains, C, R_factor), ok)


def _long_covariance_part_batch(covs, C, R, R_factor) -> CovariancePartBatch:
    """:func:`~wasserstein_est.updates.kalman.covariance_part_batch` for a long stack of small matrices, entries-first throughout.

    Every array is laid out (rows, columns, K), so that a product with the shared C is one BLAS call
    on (n, n K) and every entry of a factor, a solve or the Joseph form's Gram product is one
    elementwise operation over K contiguous numbers.
    """
    K, n, _ = covs.shape
    m = C.shape[0]
    Pt = _entries_first(covs)  # (n, n, K)
    CPt = (C @ Pt.reshape(n, n * K)).reshape(m, n, K)  # (C P_k)_{aj}
    X = (C @ np.ascontiguousarray(CPt.transpose(1, 0, 2)).reshape(n, m * K)).reshape(m, m, K)  # X_ba = S_ab
    St = 0.5 * (X + X.transpose(1, 0, 2)) + R[:, :, None]
    Lt = _cholesky_t(St)
    diag = np.diagonal(Lt).T  # (m, K)
    ok = (diag > 0.0).all(axis=0)
    sdiag = np.diagonal(St).T  # the range that needs no rescaling: max |S_ij| = max_i S_ii for PD S
    if not (FAST_RANGE[0] < sdiag.min() and sdiag.max() < FAST_RANGE[1]):
        smax = sdiag.max(axis=0)
        ok &= (smax > FAST_RANGE[0]) & (smax < FAST_RANGE[1])  # also False for NaN
    if not ok.all():
        St[:, :, ~ok] = Lt[:, :, ~ok] = np.eye(m)[:, :, None]
        diag = np.diagonal(Lt).T
    gains_t = _back_t(Lt, _forward_t(Lt, CPt)).transpose(1, 0, 2)  # (n, m, K) = (S^-1 C P)^T = P C^T S^-1
    log_norm = 2.0 * np.log(diag).sum(axis=0) + m * LOG_2PI
    LPt = _cholesky_t(Pt)
    okP = (np.diagonal(LPt) > 0.0).all(axis=1)
    if not okP.all():  # singular P_k: the eigendecomposition factor
        LPt[:, :, ~okP] = psd_factor(covs[~okP]).transpose(1, 2, 0)
    # Joseph form F F^T, F = [L_P - K (C L_P), K L_R] (see joseph_covariance), entries-first
    CLt = (C @ LPt.reshape(n, n * K)).reshape(m, n, K)
    Ft = np.empty((n, n + m, K))
    AL = Ft[:, :n]
    np.subtract(LPt, gains_t[:, 0, None, :] * CLt[0][None], out=AL)
    for a in range(1, m):
        AL -= gains_t[:, a, None, :] * CLt[a][None]
    Ft[:, n:] = np.einsum("iak,ab->ibk", gains_t, R_factor)
    post_t = np.empty((n, n, K))
    for i in range(n):
        for j in range(i + 1):
            post_t[i, j] = post_t[j, i] = np.einsum("lk,lk->k", Ft[i], Ft[j])
    back = lambda A: np.ascontiguousarray(A.transpose(2, 0, 1))  # noqa: E731
    return CovariancePartBatch(back(St), back(Lt), log_norm, back(gains_t), back(post_t), ok)


def _cholesky_t(St: np.ndarray) -> np.ndarray:
    """The column recursion of :func:`~wasserstein_est.updates.kalman.small_cholesky` on an entries-first stack (m, m, K)."""
    m = St.shape[0]
    L = np.zeros_like(St)
    for j in range(m):
        d = St[j, j]
        for k in range(j):
            d = d - L[j, k] * L[j, k]
        r = np.sqrt(d)
        L[j, j] = r
        for i in range(j + 1, m):
            e = St[i, j]
            for k in range(j):
                e = e - L[i, k] * L[j, k]
            L[i, j] = e / r
    return L


def _back_t(Lt: np.ndarray, Zt: np.ndarray) -> np.ndarray:
    """Back substitution L_k^T X_k = Z_k on entries-first stacks Lt (m, m, K), Zt (m, r, K) (in place)."""
    m = Lt.shape[0]
    for j in range(m - 1, -1, -1):
        e = Zt[j]
        for k in range(j + 1, m):
            e = e - Lt[k, j] * Zt[k]
        Zt[j] = e / Lt[j, j]
    return Zt


def _scalar_covariance_part_batch(covs, c, r) -> CovariancePartBatch:
    """:func:`~wasserstein_est.updates.kalman.covariance_part_batch` for a scalar sensor y = c^T x + n, n ~ N(0, r): elementwise, no solve."""
    K, n = covs.shape[:2]
    CP = (covs.reshape(K * n, n) @ c).reshape(K, n)  # P_k c = (c^T P_k)^T
    s = CP @ c + r  # S_k
    ok = (s > FAST_RANGE[0]) & (s < FAST_RANGE[1])  # positive definite and needs no rescaling
    s = np.where(ok, s, 1.0)
    gains = CP / s[:, None]  # (K, n)
    # Joseph form as a Gram matrix F F^T, F = [(I - k c^T) L_P, k sqrt(r)] (see joseph_covariance)
    LP = psd_roots(covs)
    cL = (np.swapaxes(LP, -1, -2).reshape(K * n, n) @ c).reshape(K, n)  # c^T L_P
    post_covs = gram(LP - gains[:, :, None] * cL[:, None, :])
    if r > 0.0:
        post_covs += r * gains[:, :, None] * gains[:, None, :]
    return CovariancePartBatch(s[:, None, None], s, np.log(s) + LOG_2PI, gains, symmetric_part(post_covs), ok)


def mean_part_batch(means: np.ndarray, Y: np.ndarray, C: np.ndarray, part: CovariancePartBatch):
    r"""The data part: ``(post means (K, n), log-likelihoods (K,), squared Mahalanobis (K,), innovations (K, m))``.

    .. math:: \nu_k = y_k - C x_k, \quad x_k^+ = x_k + K_k \nu_k, \quad
              \log p(y_k) = -\tfrac12 (\nu_k^T S_k^{-1} \nu_k + \log\det S_k + m \log 2\pi).

    ``Y`` is (K, m), or (m,) for one measurement shared by the components.
    """
    m = C.shape[0]
    if m == 1:
        nu = Y[..., 0] - means @ C[0]
        maha = nu * nu / part.chol
        post = means + part.gains * nu[:, None]
        nu = nu[:, None]
    else:
        nu = Y - means @ C.T  # (K, m)
        z = stack_forward(part.chol, nu[..., None])[..., 0]
        maha = np.einsum("ki,ki->k", z, z)
        post = means + np.einsum("kij,kj->ki", part.gains, nu)
    return post, -0.5 * (maha + part.log_norm), maha, nu


def fast_linear_update_batch(means: np.ndarray, covs: np.ndarray, meas: LinearMeasurement, y: np.ndarray,
                             max_maha: float) -> LinearUpdateBatch | None:
    r""":func:`~wasserstein_est.updates.kalman.linear_update_batch` (Joseph form, a linear sensor) by the batched kernels, or None.

    The numbers are those of :func:`~wasserstein_est.updates.kalman.linear_update_batch` to round-off.  Its relative Mahalanobis
    distances (:func:`~wasserstein_est.updates.kalman.relative_mahalanobis`) matter only for a measurement far from every component;
    here, with the smallest squared distance :math:`d_r` below ``max_maha``, the differences
    :math:`d_i - d_r` are taken directly (error ~ eps * ``max_maha``).  None -- the caller then runs
    :func:`~wasserstein_est.updates.kalman.linear_update_batch`, whose guards decide -- when a component leaves the kernel's range
    (:func:`~wasserstein_est.updates.kalman.covariance_part_batch`), a result is not finite, or :math:`d_r \ge` ``max_maha``.
    """
    C = meas.C
    with np.errstate(all="ignore"):
        part = covariance_part_batch(covs, C, meas.R, meas.R_factor)
        if not part.ok.all():
            return None
        post_means, loglik, maha, nu = mean_part_batch(means, y, C, part)
        maha_r = float(maha.min())
        if not (maha_r < max_maha and math.isfinite(loglik.sum() + post_means.sum() + part.post_covs.sum())):
            return None
    gains = part.gains[:, :, None] if C.shape[0] == 1 else part.gains
    return LinearUpdateBatch(gains, nu, part.S, loglik, post_means, part.post_covs, loglik + 0.5 * maha_r,
                             -0.5 * maha_r)
