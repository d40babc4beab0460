r"""Closed-form Kalman measurement update: the minimizer of Theorem 1.

With the linear map :math:`x^+ = G x^- + H y` and the orthogonality condition
:math:`E[x^- e^{-T}] = 0`, minimizing :math:`W_2^2(p_{e^+}, \delta_0)` gives
(the paper's eqs. (H), (G), (sigmae+), (update))

.. math::

    S &= C P C^T + R, \qquad K = P C^T S^{-1}, \qquad G = I - K C, \\
    x^+ &= x + K (y - C x), \\
    P^+ &= (I - K C) P (I - K C)^T + K R K^T \quad (= P - K S K^T).

For an arbitrary gain :math:`H` the posterior-error covariance is the Joseph
form :math:`(I - HC) P (I - HC)^T + H R H^T`, which :func:`gain_update`
computes (nGSF's gains are not Kalman gains).

The kernels work on stacks of components ``(M, n)``, ``(M, n, n)`` so that
the Gaussian-sum update is the same code without a Python loop.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, NamedTuple

import math

import numpy as np
from scipy.linalg import solve_triangular
from scipy.linalg.lapack import dpotrf, dpotrs

from .._validation import PSD_RTOL, as_measurement_batch, check_array, freeze
from ..types.gaussian import Gaussian, _LOG_2PI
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
    #: accurate to round-off in the differences between components (see :func:`linear_update_batch`)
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
    (:func:`relative_mahalanobis`), which the mixture weights use.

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
    rel = -0.5 * (delta + chol_logdet(L) + m * _LOG_2PI)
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
#: :func:`linear_update_batch` is certainly silent: max |S| inside this range (no scaling is needed:
#: the power-of-two scaling is exact, so the unscaled arithmetic gives the same numbers), S, P and R
#: positive definite (Cholesky succeeds), and every result finite.  Anything else goes through
#: :func:`linear_update_batch`, which raises its documented errors or returns the guarded result.
_FAST_RANGE = (1e-140, 1e140)


def _fast_linear_update(mean, cov, C, R, y, covariance_form: str = "joseph"):
    r"""Kalman update of one Gaussian on validated arrays with LAPACK ``potrf``/``potrs``, or None.

    Returns ``(post_mean, post_cov, gain, innovation, S, log_likelihood)``
    when the data are benign, else ``None`` (the caller then runs
    :func:`linear_update_batch`, whose guards decide).  The formulas are
    those of :func:`linear_update_batch` with ``M = 1`` (equal to round-off): the nearest
    component is the only one, so the relative Mahalanobis distance is zero and the weights'
    reach test is void.
    It is :func:`_fast_covariance_part` followed by :func:`_fast_mean_part`.
    """
    with np.errstate(all="ignore"):
        part = _fast_covariance_part(cov, C, R, covariance_form)
        moved = None if part is None else _fast_mean_part(mean, y, C, part)
    if moved is None:
        return None
    post_mean, nu, loglik = moved
    return post_mean, part.post_cov, part.gain, nu, part.S, loglik


class _CovariancePart(NamedTuple):
    """What the kernel computes from the prior covariance alone, for a constant sensor.

    The Kalman covariance recursion does not see the data, so a run whose
    prior covariance repeats bit for bit (a time-invariant model whose Riccati
    recursion has reached its floating-point fixed point or cycle) may reuse
    this part and compute only :func:`_fast_mean_part`: the numbers are those
    of a recomputation, bit for bit.
    """

    post_cov: np.ndarray  #: the posterior covariance (n, n), read-only
    gain: np.ndarray  #: K (n, m), read-only
    S: np.ndarray  #: C P C^T + R (m, m), read-only
    chol: np.ndarray | None  #: lower Cholesky factor of S, None for the scalar-sensor form (``gain[:, 0]`` and
    #: ``S[0, 0]`` suffice there)
    log_norm: float  #: log det S + m log(2 pi)


def _fast_covariance_part(cov, C, R, covariance_form: str) -> _CovariancePart | None:
    """The covariance, gain and innovation covariance of the kernel, or None outside its range.

    Call under ``np.errstate(all="ignore")`` (a non-finite intermediate
    makes it decline; an underflow to zero is harmless).
    """
    if C.shape[0] == 1 and covariance_form == "joseph":
        return _fast_scalar_covariance(cov, C[0], float(R[0, 0]))
    CP = C @ cov  # (m, n)
    S = CP @ C.T + R
    S = 0.5 * (S + S.T)
    smax = abs(S).max()
    if not _FAST_RANGE[0] < smax < _FAST_RANGE[1]:  # also False for NaN
        return None
    L, info = dpotrf(S, lower=1, clean=1)
    if info != 0:
        return None
    X, info = dpotrs(L, CP, lower=1)
    gain = freeze(X).T  # (n, m) = P C^T S^-1, a view of a read-only base
    if covariance_form == "joseph":
        # Gram form F F^T, F = [(I - K C) L_P, K L_R], as joseph_covariance: PSD to round-off of the result
        LP, info_p = dpotrf(cov, lower=1, clean=1)
        LR, info_r = dpotrf(R, lower=1, clean=1)
        if info_p != 0 or info_r != 0:  # singular P or R: the eigendecomposition factor of the general path
            return None
        F = np.concatenate((LP - gain @ (C @ LP), gain @ LR), axis=1)
        post_cov = F @ F.T  # a Gram product: BLAS syrk, symmetric
    else:
        post_cov = cov - gain @ CP
        post_cov = 0.5 * (post_cov + post_cov.T)
    # a non-finite gain makes the posterior covariance non-finite, so one sum covers both
    if not math.isfinite(post_cov.sum()):
        return None
    if covariance_form == "standard":
        _check_standard_form(post_cov[None])
    log_norm = 2.0 * float(np.log(L.diagonal()).sum()) + C.shape[0] * _LOG_2PI
    return _CovariancePart(freeze(post_cov), gain, freeze(S), L, log_norm)


def _fast_scalar_covariance(cov, c, r) -> _CovariancePart | None:
    """The Joseph-form covariance part for a scalar sensor y = c^T x + n, n ~ N(0, r): S is a number."""
    Pc = cov @ c  # P c = (c^T P)^T, P symmetric
    s = float(Pc @ c) + r  # Python floats from here: cheaper than NumPy scalars
    if not _FAST_RANGE[0] < s < _FAST_RANGE[1]:  # not positive definite, not finite, or needs scaling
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
                           math.log(s) + _LOG_2PI)


def _fast_mean_part(mean, y, C, part: _CovariancePart):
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


def _fast_y(y, meas) -> np.ndarray:
    """``meas.check_y(y)``, skipped (same value) for a finite float64 vector of the right length."""
    if (type(y) is np.ndarray and y.dtype == np.float64 and y.shape == (meas.dim_meas,)
            and (math.isfinite(y[0]) if y.shape[0] == 1 else np.isfinite(y).all())):
        return y
    return meas.check_y(y)


def _check_pair(prior: Gaussian, meas, *, allow_nonlinear: bool = False) -> None:
    if not isinstance(prior, Gaussian):
        raise ValueError(f"prior must be a Gaussian; got {type(prior).__name__}")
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
        As :func:`kalman_update`.
    """
    yv, fast = _checked_fast_update(prior, meas, y, covariance_form, linearization)
    if fast is not None:
        mean, cov, gain, nu, S, loglik = fast
        return KalmanStep(Gaussian._wrap(mean, cov), gain, nu, S, loglik)
    return _guarded_kalman_step(prior, meas, yv, covariance_form, linearization, unscented_params)


def _checked_fast_update(prior, meas, y, covariance_form, linearization):
    """The argument checks of :func:`kalman_step`; returns (validated y, the kernel's result or None)."""
    _check_pair(prior, meas, allow_nonlinear=True)
    check_linearization(meas, linearization)
    yv = _fast_y(y, meas)
    if covariance_form not in ("joseph", "standard"):
        raise ValueError(f"covariance_form must be 'joseph' or 'standard'; got {covariance_form!r}")
    if type(meas) is not LinearMeasurement:
        return yv, None
    return yv, _fast_linear_update(prior.mean, prior.cov, meas.C, meas.R, yv, covariance_form)


def _guarded_kalman_step(prior, meas, yv, covariance_form, linearization, unscented_params) -> KalmanStep:
    """:func:`kalman_step` by :func:`linear_update_batch` (any sensor; its guards raise or rescale)."""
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
        As :func:`kalman_step`.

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
    _check_pair(prior, meas)
    return kalman_gains(prior.cov[None], meas.C, meas.R, name="innovation covariance C P C^T + R")[0]


def gain_update(prior: Gaussian, meas: LinearMeasurement, y, H) -> Gaussian:
    r"""Posterior for an arbitrary gain :math:`H` (with :math:`G = I - HC`).

    .. math:: x^+ = x + H (y - C x), \quad P^+ = (I - HC) P (I - HC)^T + H R H^T.

    This is the posterior-error covariance of the linear map for any ``H``
    (the bracket of the paper's eq. (costi2)); with the Kalman gain it equals
    :func:`kalman_update`.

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
    _check_pair(prior, meas)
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
    :func:`linear_update_batch`.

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
    loglik = -0.5 * (maha + chol_logdet(L)[None] + m * _LOG_2PI)
    with np.errstate(over="ignore", invalid="ignore"):
        post_means = means[None] + np.einsum("ijk,tik->tij", gains, nu)
    _check_finite_update("the posterior mean", post_means)
    return gains, post_covs, post_means, loglik, maha


def kalman_update_batch(prior: Gaussian, meas, Y, *, linearization: str = "unscented",
                        unscented_params: dict | None = None) -> list[Gaussian]:
    """:func:`kalman_update` for a batch of measurements ``Y`` (T, m): one posterior per row.

    ``Y`` may also be stacked columns (T, m, 1), or (T,) for a 1-D sensor.

    Parameters
    ----------
    prior : Gaussian
    meas : LinearMeasurement or NonlinearMeasurement
    Y : array-like (T, m)
    linearization, unscented_params
        As in :func:`kalman_update`.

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
    _check_pair(prior, meas, allow_nonlinear=True)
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
    :math:`1/\kappa` term is dropped); see :func:`diffuse_update`.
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
        loglik = -0.5 * (_LOG_2PI + math.log(kappa) + math.log(denom) + v * v / denom / kappa)
    else:
        K = Ms / f_s
        J = np.eye(n) - np.outer(K, c)
        Ps = J @ Ps @ J.T + np.outer(K, K)
        loglik = -0.5 * (_LOG_2PI + math.log(f_s) + v * v / f_s)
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


#: A Gaussian prior starts diffuse (:func:`run_diffuse_head`) when a whitened sensor row sees a prior
#: variance this many times its noise, or when the prior's variances span this ratio squared: the
#: plain Kalman recursion loses ~eps x this ratio to cancellation (2.4 % at 1e16, 4e51 at 1e100).
DIFFUSE_RATIO = 1e4


def diffuse_start(belief: Gaussian, meas) -> bool:
    """Whether a Kalman run starts ``belief`` in the two-part form of :class:`DiffuseBelief` (:data:`~wasserstein_est.updates.kalman.DIFFUSE_RATIO`)."""
    if type(meas) is not LinearMeasurement or meas.dim_state != belief.dim:
        return False
    try:
        L = np.linalg.cholesky(meas.R)
    except np.linalg.LinAlgError:  # a singular R: no whitening; the plain recursion
        return False
    Cw = solve_triangular(L, meas.C, lower=True)
    seen = np.einsum("ij,jk,ik->i", Cw, belief.cov, Cw)
    d = np.diag(belief.cov)
    pos = d[d > 0]
    return bool(seen.max() >= DIFFUSE_RATIO or (pos.size and pos.max() >= DIFFUSE_RATIO**2 * pos.min()))


@dataclass(frozen=True)
class DiffuseHead:
    """What :func:`run_diffuse_head` hands to the ordinary loop."""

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
    """:func:`diffuse_predict` with the checks and errors of the exact prediction (state dimension, ``u``, overflow)."""
    dyn.check_state_dim(b.mean.shape[0])
    with np.errstate(over="ignore", invalid="ignore"):
        out = diffuse_predict(b, dyn, u)  # dyn.offset(u) validates u
        finite = np.isfinite(out.mean.sum() + out.Ps.sum() + out.kappa * np.vdot(out.A, out.A))
    if not finite:
        raise FloatingPointError("the predicted belief overflows float64 (its mean or covariance is not finite): "
                                 "the dynamics grow the belief beyond ~1e308")
    return out


