r"""Gaussian Sum Filter measurement update: the minimizer of the bound (ubound), Theorem 2.

For a prior :math:`\sum_i \lambda_i^- \mathcal N(x_i, P_i)` and the sensor
:math:`y = Cx + n`, the paper's Algorithm 1 updates each component with its
own Kalman gain (eqs. (Hi), (Gi)) and reweights by the measurement
likelihood (eq. (lamu)):

.. math::

    S_i &= C P_i C^T + R, \qquad H_i = P_i C^T S_i^{-1}, \\
    x_i^+ &= x_i + H_i (y - C x_i), \qquad P_i^+ = (I - H_i C) P_i (I - H_i C)^T + H_i R H_i^T, \\
    \lambda_i^+ &= \frac{\lambda_i^- \mathcal N(y; C x_i, S_i)}{\sum_j \lambda_j^- \mathcal N(y; C x_j, S_j)}.

(The paper prints the innovation covariance in eq. (lamu) as
:math:`C^T \Sigma_i C + R`; the dimensionally consistent
:math:`C \Sigma_i C^T + R` is meant and used.)  For a linear Gaussian sensor
this posterior is exactly Bayes' rule.  The weights are computed in the log
domain (``numpy.logaddexp.reduce``, a stable log-sum-exp), so a measurement far from every component still
gives finite weights that sum to one.

Far measurements.  The weights depend only on the differences of the
squared Mahalanobis distances, which are computed from the differences of
the predicted measurements (:func:`~wasserstein_est.updates.kalman.relative_mahalanobis`)
instead of as a difference of two huge quadratic forms: at 1e8 sigma from two
equally likely components the weights equal the prior's to ~1e-8 (the
cancelling form gave [.269, .731] for [.3, .7]).  Limit: the distance to the
nearest component must stay within float64, :math:`|y - Cx|/\sigma \lesssim 10^{154}`;
beyond it the update raises ``ValueError`` naming ``y``.  That guarded path costs a dozen array
calls more than the update, so it runs only for a measurement farther than :data:`FAR_SIGMA`
standard deviations from every component (or data outside the kernels' benign range, or a
nonlinear sensor); nearer, a linear sensor's update runs on the batched kernels of
:mod:`wasserstein_est.updates.kalman` (equal to the guarded path to round-off).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from ..types.gaussian import Gaussian, GaussianMixture
from .._validation import as_measurement_batch
from .kalman import (CovarianceForm, CovariancePartBatch, LinearUpdateBatch, fast_y, check_linearization,
                     fast_linear_update_batch, linear_update_batch, mean_part_batch, measurement_batch)
from ..models.measurement import LinearMeasurement
from ..models.nonlinear import Linearization, NonlinearMeasurement, component_models, innovation_residual

#: A measurement farther than this many standard deviations (sqrt of the smallest squared Mahalanobis
#: distance) from every component is updated by :func:`~wasserstein_est.updates.kalman.linear_update_batch`,
#: whose relative Mahalanobis distances keep the weights accurate there; nearer, the batched kernels
#: (:func:`~wasserstein_est.updates.kalman.fast_linear_update_batch`, the trials, :func:`~wasserstein_est.gsf_update_batch`) use
#: plain distances, whose differences then carry errors of at most ~eps * FAR_SIGMA**2 ~ 2e-10.
FAR_SIGMA = 1e3


@dataclass(frozen=True)
class GSFStep:
    """The result of a GSF update with its per-component quantities."""

    posterior: GaussianMixture  #: the posterior mixture
    gains: np.ndarray  #: Kalman gains H_i, (M, n, m)
    log_weights: np.ndarray  #: log lambda_i^+, (M,); -inf where lambda_i^- = 0
    log_likelihood: float  #: log p(y) = log sum_i lambda_i^- N(y; C x_i, S_i)
    batch: LinearUpdateBatch  #: innovations, innovation covariances, component log-likelihoods
    C: np.ndarray  #: C_i (M, m, n) when linearized; the shared C (m, n) for a linear sensor
    R: np.ndarray  #: R_i = R + Omega_i (M, m, m) when linearized; the shared R (m, m) for a linear sensor


def check_mixture_pair(prior: GaussianMixture, meas) -> None:
    if not isinstance(prior, GaussianMixture):
        fix = (": a Gaussian prior takes the Kalman update, kalman_step (update='kalman' in run_filter), or make "
               "it a one-component mixture GaussianMixture([1.0], [g.mean], [g.cov])" if isinstance(prior, Gaussian)
               else "")
        raise ValueError(f"prior_mixture must be a GaussianMixture; got {type(prior).__name__}{fix}")
    if not isinstance(meas, (LinearMeasurement, NonlinearMeasurement)):
        raise ValueError(f"meas must be a LinearMeasurement or NonlinearMeasurement; got {type(meas).__name__}")
    meas.check_state_dim(prior.dim, "prior_mixture")


def bayes_log_weights(prior_weights: np.ndarray, log_likelihoods: np.ndarray):
    r"""Normalized log posterior weights :math:`\log\lambda_i^- + \ell_i - \log\sum_j e^{\log\lambda_j^- + \ell_j}`.

    ``log_likelihoods`` is (M,) or a batch (T, M) over measurements.  Returns
    the log weights, of the same shape, and the log evidence: a float for
    (M,) input, an array (T,) for a batch.
    """
    log_prior = np.log(prior_weights, out=np.full(prior_weights.shape, -np.inf), where=prior_weights > 0)
    unnorm = log_prior + log_likelihoods
    # the numerically stable log-sum-exp ufunc reduction
    lse = np.logaddexp.reduce(unnorm, axis=-1, keepdims=True)
    evidence = float(lse[0]) if unnorm.ndim == 1 else lse[..., 0]
    return unnorm - lse, evidence


def gsf_step(
    prior_mixture: GaussianMixture,
    meas: LinearMeasurement,
    y,
    *,
    covariance_form: CovarianceForm = "joseph",
    linearization: Linearization = "unscented",
    unscented_params: dict | None = None,
) -> GSFStep:
    """GSF update returning the posterior and its per-component quantities.

    Parameters
    ----------
    prior_mixture : GaussianMixture
    meas : LinearMeasurement or NonlinearMeasurement
    y : array-like (m,)
    covariance_form, linearization, unscented_params
        As in :func:`gsf_update`.

    Returns
    -------
    GSFStep
        ``.posterior`` (GaussianMixture), the per-component ``.gains``
        (M, n, m) and ``.log_weights``, ``.batch`` (innovations and their
        covariances), and the ``.log_likelihood`` of ``y`` under the
        predictive mixture.

    Raises
    ------
    ValueError
        As :func:`gsf_update`.
    """
    check_mixture_pair(prior_mixture, meas)
    check_linearization(meas, linearization)
    yv = fast_y(y, meas)
    b = None
    if type(meas) is LinearMeasurement and covariance_form == "joseph":  # the batched kernels, unguarded
        C, R = meas.C, meas.R
        b = fast_linear_update_batch(prior_mixture.means, prior_mixture.covs, meas, yv, FAR_SIGMA**2)
    fast = b is not None
    if not fast:  # a nonlinear sensor, or data outside the kernels' range: the guarded update
        C, R, offsets = component_models(prior_mixture.means, prior_mixture.covs, meas, linearization,
                                         unscented_params)
        b = linear_update_batch(prior_mixture.means, prior_mixture.covs, C, R, yv,
                                covariance_form=covariance_form, offsets=offsets,
                                residual=innovation_residual(meas))
    return gsf_result(prior_mixture.weights, b, fast, C, R)


def gsf_result(prior_weights: np.ndarray, b: LinearUpdateBatch, checked: bool, C, R) -> GSFStep:
    """The :class:`~wasserstein_est.GSFStep` of the per-component update ``b``: Bayes' weights (eq. (lamu)) and the posterior.

    ``checked``: ``b`` comes from the batched kernels, whose results are checked finite (else the posterior
    is checked here).
    """
    # weights from the log-likelihoods relative to the nearest component (see linear_update_batch):
    # a measurement 1e8 sigma away still gives the weights to ~1e-8, not to exp(+-1)
    logw, lse = bayes_log_weights(prior_weights, b.relative_log_likelihoods)
    w = np.exp(logw)
    w /= w.sum()  # exact normalization of the float weights; logw already normalized
    post = GaussianMixture._wrap(w, b.means, b.covs) if checked else GaussianMixture._trusted(w, b.means, b.covs)
    return GSFStep(post, b.gains, logw, lse + b.log_likelihood_offset, b, C, R)


def update_from_part(means: np.ndarray, part: CovariancePartBatch, C: np.ndarray, y: np.ndarray
                     ) -> LinearUpdateBatch | None:
    r"""The batched linear update of components with ``means`` from their data-free ``part`` (Joseph form).

    :func:`~wasserstein_est.updates.kalman.fast_linear_update_batch` with the covariance part given (a filter
    loop reuses it: the covariance recursion does not depend on the data), with the same checks: None when
    a component is outside the kernel's range, a result is not finite, or ``y`` is :data:`~wasserstein_est.updates.gsf.FAR_SIGMA` or
    more standard deviations from every component (the caller then runs :func:`~wasserstein_est.gsf_step`, guarded).
    """
    if not part.ok.all():
        return None
    with np.errstate(all="ignore"):
        post_means, loglik, maha, nu = mean_part_batch(means, y, C, part)
        maha_r = float(maha.min())
        if not (maha_r < FAR_SIGMA**2 and np.isfinite(loglik.sum() + post_means.sum() + part.post_covs.sum())):
            return None
    gains = part.gains[:, :, None] if C.shape[0] == 1 else part.gains
    return LinearUpdateBatch(gains, nu, part.S, loglik, post_means, part.post_covs, loglik + 0.5 * maha_r,
                             -0.5 * maha_r)


def gsf_update(
    prior_mixture: GaussianMixture,
    meas: LinearMeasurement,
    y,
    *,
    covariance_form: CovarianceForm = "joseph",
    linearization: Linearization = "unscented",
    unscented_params: dict | None = None,
) -> GaussianMixture:
    """Posterior mixture of the Gaussian Sum Filter (the paper's Algorithm 1).

    Vectorized over components (no Python loop over M).

    Parameters
    ----------
    prior_mixture : GaussianMixture
        Prior with M components of dimension n.
    meas : LinearMeasurement or NonlinearMeasurement
        The sensor, with C of shape (m, n); a nonlinear sensor is linearized
        about each component (:mod:`wasserstein_est.models.nonlinear`).
    y : array-like (m,)
        The measurement; also a column (m, 1), or a scalar when m = 1.
    covariance_form : {"joseph", "standard"}
        How each component covariance is evaluated (see :func:`kalman_step`).
    linearization : {"unscented", "first-order"}
        For a nonlinear sensor: statistical (sigma-point) or first-order
        linearization per component (the extended Gaussian-sum filter).
    unscented_params : dict, optional
        Sigma-point ``alpha``, ``beta``, ``kappa`` (defaults 1, 2, 0;
        :mod:`wasserstein_est.models.unscented`).

    Returns
    -------
    GaussianMixture
        The posterior mixture (M components, weights of eq. (lamu)).

    Raises
    ------
    ValueError
        On mismatched dimensions, a non-finite ``y``, or an innovation
        covariance that is not positive definite (naming the component).

    Examples
    --------
    >>> import numpy as np, wasserstein_est as we
    >>> prior = we.GaussianMixture([0.5, 0.5], [[-1.0], [1.0]], [[[1.0]], [[1.0]]])
    >>> post = we.gsf_update(prior, we.LinearMeasurement([[1.0]], [[1.0]]), [1.0])
    >>> post.means[:, 0]  # each component's Kalman update, gain 1/2
    array([0., 1.])
    >>> np.round(post.weights, 4)  # N(1; -1, 2) : N(1; 1, 2) = exp(-1) : 1
    array([0.2689, 0.7311])
    """
    return gsf_step(prior_mixture, meas, y, covariance_form=covariance_form, linearization=linearization,
                    unscented_params=unscented_params).posterior


def gsf_update_batch(prior_mixture: GaussianMixture, meas, Y, *, linearization: Linearization = "unscented",
                     unscented_params: dict | None = None):
    """:func:`gsf_update` for a batch of measurements ``Y`` (T, m) with the same prior.

    ``Y`` may also be stacked columns (T, m, 1), or (T,) for a 1-D sensor.
    Gains and covariances are computed once and the T updates are vectorized;
    returns a list of T posterior mixtures (their covariance arrays are shared).
    A measurement farther than :data:`~wasserstein_est.updates.gsf.FAR_SIGMA` standard deviations from every
    component is updated by :func:`gsf_update` instead, whose relative
    Mahalanobis distances keep the weights accurate there (or raise where
    float64 cannot give them).

    Parameters
    ----------
    prior_mixture : GaussianMixture
    meas : LinearMeasurement or NonlinearMeasurement
    Y : array-like (T, m)
    linearization, unscented_params
        As in :func:`gsf_update`.

    Returns
    -------
    list of GaussianMixture
        T posteriors, one per row of ``Y``.

    Raises
    ------
    ValueError
        On mismatched shapes, non-finite ``Y``, or an innovation covariance
        that is not positive definite.
    """
    check_mixture_pair(prior_mixture, meas)
    Yv = as_measurement_batch(Y, meas.dim_meas)
    C, R, offsets = component_models(prior_mixture.means, prior_mixture.covs, meas, linearization, unscented_params)
    _, covs, means, loglik, maha = measurement_batch(prior_mixture.means, prior_mixture.covs, C, R, Yv,
                                                     offsets=offsets, residual=innovation_residual(meas))
    logw, _ = bayes_log_weights(prior_mixture.weights, loglik)
    w = np.exp(logw)
    w /= w.sum(axis=1, keepdims=True)
    covs = covs.copy()
    far = ~(maha.min(axis=1) < FAR_SIGMA**2)  # also NaN
    return [gsf_update(prior_mixture, meas, Yv[t], linearization=linearization, unscented_params=unscented_params)
            if far[t] else GaussianMixture._trusted(w[t], means[t], covs) for t in range(Yv.shape[0])]
