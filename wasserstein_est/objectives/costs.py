r"""The paper's W2 objectives as plain NumPy functions.

For the linear map :math:`x^+ = G x^- + H y` with :math:`y = Cx + n` the
posterior error is :math:`e^+ = A\,(x^-, e^-, n)` with
:math:`A = [\,G + HC - I,\; -(HC - I),\; H\,]`, so (eq. (cost))

.. math:: W_2^2(p_{e^+}, \delta_0) = E\|e^+\|^2 = \mathrm{tr}(A\,S\,A^T),

where :math:`S` is the joint second-moment matrix of :math:`(x^-, e^-, n)`:

.. math::

    S = \begin{bmatrix} E[x^- x^{-T}] & E[x^- e^{-T}] & 0 \\
                        E[e^- x^{-T}] & P & 0 \\ 0 & 0 & R \end{bmatrix},
    \qquad E[x^- x^{-T}] = \bar x \bar x^T + \Sigma_{x^-}.

Here :math:`\bar x` is the prior mean, :math:`\Sigma_{x^-}` the covariance
of the random variable :math:`x^-`, :math:`P` the prior error covariance, and
:math:`E[x^- e^{-T}]` the cross moment, zero under the orthogonality
condition (eq. (Exe2)).  The noise is independent of both.

The paper takes :math:`x^-` to be distributed as the prior,
:math:`x^- \sim \mathcal N(\bar x, P)` (and, for a mixture, the latent
:math:`z_i^- \sim \mathcal N(x_i, P_i)`), so by default
:math:`\Sigma_{x^-} = P`.  Then :math:`E[x^- x^{-T}]` is positive definite and
:math:`G` is identifiable; with :math:`\Sigma_{x^-} = 0` the objective sees
:math:`G` only through :math:`G \bar x`.
"""

from __future__ import annotations

import numpy as np

from .._validation import check_array, check_covariance, check_weights
from ..types.gaussian import Gaussian, GaussianMixture
from ..updates.kalman import joseph_covariance
from ..models.measurement import LinearMeasurement


def joint_second_moment(
    prior: Gaussian, meas: LinearMeasurement, *, estimate_cov=None, cross_moment=None
) -> np.ndarray:
    r"""Second-moment matrix :math:`S` of :math:`(x^-, e^-, n)`, shape (2n + m, 2n + m).

    Parameters
    ----------
    prior : Gaussian
        Mean :math:`\bar x` (the prior estimate) and error covariance :math:`P`.
    meas : LinearMeasurement
    estimate_cov : array-like (n, n), optional
        :math:`\Sigma_{x^-}`, the covariance of :math:`x^-`; the prior
        covariance :math:`P` by default (the paper's reading).  Pass zeros
        for an estimate known exactly at update time.
    cross_moment : array-like (n, n), optional
        :math:`E[x^- e^{-T}]`; zero by default (the paper's orthogonality condition).

    Returns
    -------
    ndarray (2n + m, 2n + m)
        :math:`S = E[w w^T]` for :math:`w = (x^-, e^-, n)`, symmetric PSD.

    Raises
    ------
    ValueError
        If an input is malformed, or if the blocks do not form a PSD matrix
        (a cross moment too large for the given moments).
    """
    n, m = prior.dim, meas.dim_meas
    meas.check_state_dim(n)
    spread = prior.cov if estimate_cov is None else check_covariance(estimate_cov, "estimate_cov", dim=n)
    Sxx = np.outer(prior.mean, prior.mean) + spread
    X = np.zeros((n, n)) if cross_moment is None else check_array(cross_moment, "cross_moment", shape=(n, n))
    S = np.zeros((2 * n + m, 2 * n + m))
    S[:n, :n] = Sxx
    S[:n, n : 2 * n] = X
    S[n : 2 * n, :n] = X.T
    S[n : 2 * n, n : 2 * n] = prior.cov
    S[2 * n :, 2 * n :] = meas.R
    try:
        check_covariance(S, "joint second moment S")
    except ValueError as exc:
        raise ValueError(
            f"cross_moment is inconsistent with the other moments: {exc} "
            "(the matrix [[E x x^T, X], [X^T, P]] must be PSD)"
        ) from None
    return S


def error_map(G: np.ndarray, H: np.ndarray, C: np.ndarray) -> np.ndarray:
    r"""The error map of Theorem 1: :math:`e^+ = A\,(x^-, e^-, n)` with
    :math:`A = [\,G + HC - I,\; -(HC - I),\; H\,]`.

    Parameters
    ----------
    G : ndarray (n, n)
        Weight of the prior estimate :math:`x^-`.
    H : ndarray (n, m)
        Weight of the measurement (the gain).
    C : ndarray (m, n)
        Measurement matrix.

    Returns
    -------
    ndarray (n, 2n + m)
        :math:`A`; arrays are not validated (an internal building block).
    """
    n = G.shape[0]
    HC = H @ C
    return np.hstack([G + HC - np.eye(n), np.eye(n) - HC, H])


def w2_squared_linear_map(G, H, meas: LinearMeasurement, S: np.ndarray) -> float:
    r"""The objective of Theorem 1, eq. (cost): :math:`W_2^2(p_{e^+}, \delta_0) = \mathrm{tr}(A S A^T)`.

    Parameters
    ----------
    G : array-like (n, n)
    H : array-like (n, m)
        The linear update :math:`x^+ = G x^- + H y`.
    meas : LinearMeasurement
    S : ndarray (2n + m, 2n + m)
        The joint second moment, :func:`joint_second_moment`.

    Returns
    -------
    float
        :math:`\mathrm{tr}(A S A^T)` with :math:`A` = :func:`error_map` (G, H, C).

    Raises
    ------
    ValueError
        If ``G`` or ``H`` is non-finite or not of shape (n, n), (n, m).

    Examples
    --------
    At the Kalman gain, with :math:`G = I - HC`, the objective is the trace of the
    posterior covariance:

    >>> import numpy as np
    >>> import wasserstein_est as we
    >>> prior = we.Gaussian([0.0, 1.0], [[2.0, 0.5], [0.5, 1.0]])
    >>> meas = we.LinearMeasurement([[1.0, 0.0]], [[0.5]])
    >>> H = we.kalman_gain(prior, meas)
    >>> S = we.joint_second_moment(prior, meas)
    >>> cost = we.w2_squared_linear_map(np.eye(2) - H @ meas.C, H, meas, S)
    >>> bool(np.isclose(cost, np.trace(we.kalman_update(prior, meas, [0.3]).cov)))
    True
    """
    n, m = meas.dim_state, meas.dim_meas
    Gm = check_array(G, "G", shape=(n, n))
    Hm = check_array(H, "H", shape=(n, m))
    return linear_map_cost(Gm, Hm, meas.C, S)


def linear_map_cost(G: np.ndarray, H: np.ndarray, C: np.ndarray, S: np.ndarray) -> float:
    r""":math:`\mathrm{tr}(A S A^T)` on validated arrays (the body of :func:`w2_squared_linear_map`)."""
    A = error_map(G, H, C)
    return float(np.trace(A @ S @ A.T))


def component_costs(gains: np.ndarray, covs: np.ndarray, meas: LinearMeasurement) -> np.ndarray:
    r"""Per-component costs of eq. (costi2): :math:`J_i = \mathrm{tr}\{(H_iC - I)P_i(H_iC - I)^T + H_iRH_i^T\}`.

    :math:`J_i` is the trace of the Joseph-form posterior covariance for gain :math:`H_i`.

    Parameters
    ----------
    gains : ndarray (M, n, m)
        :math:`H_i`.
    covs : ndarray (M, n, n)
        Prior component covariances :math:`P_i`.
    meas : LinearMeasurement

    Returns
    -------
    ndarray (M,)
        :math:`J_i`; arrays are not validated (use :func:`gsf_bound_objective`
        or :func:`ngsf_objective` for checked input).
    """
    return costs_per_component(gains, covs, meas.C, meas.R)


def costs_per_component(gains: np.ndarray, covs: np.ndarray, C: np.ndarray, R: np.ndarray) -> np.ndarray:
    r""":math:`J_i` with C, R shared or per component (C (M, m, n), R (M, m, m)); arrays in, (M,) out."""
    return np.trace(joseph_covariance(covs, gains, C, R), axis1=1, axis2=2)


def ngsf_objective(gains, weights, prior_mixture: GaussianMixture, meas: LinearMeasurement) -> float:
    r"""The nGSF objective, eq. (costmod): :math:`\sum_i \lambda_i J_i(H_i)`.

    Parameters
    ----------
    gains : array-like (M, n, m)
    weights : array-like (M,)
        Non-negative, summing to one.
    prior_mixture : GaussianMixture
        M components of dimension n.
    meas : LinearMeasurement

    Returns
    -------
    float
        :math:`\sum_i \lambda_i J_i(H_i)`.

    Raises
    ------
    ValueError
        If ``meas`` does not match the prior's dimension, ``gains`` is not
        (M, n, m) and finite, or ``weights`` are not M non-negative numbers
        summing to one.
    """
    M, n, m = prior_mixture.n_components, prior_mixture.dim, meas.dim_meas
    meas.check_state_dim(n, "prior_mixture")
    H = check_array(gains, "gains", shape=(M, n, m))
    lam = check_weights(weights, "weights", size=M)
    return float(lam @ component_costs(H, prior_mixture.covs, meas))


def gsf_bound_objective(gains, prior_mixture: GaussianMixture, meas: LinearMeasurement) -> float:
    r"""The convex upper bound of eq. (ubound) with :math:`G_i = I - H_iC`: :math:`\sum_i J_i(H_i)`.

    Parameters
    ----------
    gains : array-like (M, n, m)
        :math:`H_i`, one gain per component.
    prior_mixture : GaussianMixture
        M components of dimension n.
    meas : LinearMeasurement

    Returns
    -------
    float
        :math:`\sum_i J_i(H_i)`; its minimizer is the per-component Kalman gains.

    Raises
    ------
    ValueError
        If ``meas`` does not match the prior's dimension or ``gains`` is not
        (M, n, m) and finite.
    """
    M, n, m = prior_mixture.n_components, prior_mixture.dim, meas.dim_meas
    meas.check_state_dim(n, "prior_mixture")
    H = check_array(gains, "gains", shape=(M, n, m))
    return float(np.sum(component_costs(H, prior_mixture.covs, meas)))
