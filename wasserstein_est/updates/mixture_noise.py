r"""Measurement update with non-Gaussian (Gaussian-mixture) noise.

For the sensor :math:`y = g(x) + n_0 + n_1` with :math:`n_0 \sim \mathcal N(0, R)`
(the measurement model's own noise; ``R = 0`` is allowed) and
:math:`n_1 \sim \sum_k \pi_k \mathcal N(m_k, R_k)`, an :math:`M`-component prior
gives an exact :math:`M K`-component posterior for a linear sensor: component
:math:`(i, k)` is the Kalman update of prior component :math:`i` with noise
:math:`\mathcal N(m_k, R + R_k)`, weighted (in the log domain) by

.. math:: \lambda_{ik}^+ \propto \lambda_i \pi_k\, \mathcal N(y;\ C x_i + m_k,\ C P_i C^T + R + R_k).

A nonlinear sensor is linearized per prior component first.  The count is
then capped by :func:`~wasserstein_est.reduce_mixture`, whose cost
in mixture-W2 is reported.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..types.gaussian import GaussianMixture
from .gsf import check_mixture_pair, bayes_log_weights
from .kalman import check_linearization, linear_update_batch
from ..models.nonlinear import component_models, innovation_residual, per_component
from .reduction import reduce_mixture


@dataclass(frozen=True)
class MixtureNoiseStep:
    posterior: GaussianMixture  #: the (reduced) posterior
    exact_posterior: GaussianMixture  #: the M K-component posterior before reduction
    log_likelihood: float  #: log p(y)
    reduction_w2: float | None  #: MW2(exact, reduced); None when no reduction was needed
    n_pruned: int
    n_merged: int


def mixture_noise_update(
    prior_mixture: GaussianMixture,
    meas,
    noise: GaussianMixture,
    y,
    *,
    max_components: int | None = None,
    prune_below: float = 0.0,
    linearization: str = "unscented",
    unscented_params: dict | None = None,
) -> MixtureNoiseStep:
    r"""Bayes update of a mixture prior under Gaussian-mixture measurement noise (see the module docstring).

    Parameters
    ----------
    prior_mixture : GaussianMixture
    meas : LinearMeasurement or NonlinearMeasurement
        The sensor; its ``R`` is an extra independent Gaussian noise term.
    noise : GaussianMixture
        The mixture noise, of dimension m.
    y : array-like (m,)
        Also a column (m, 1), or a scalar when m = 1.
    max_components : int, optional
        Cap on the posterior's components (reduction by pruning and Runnalls
        merging); no cap by default.
    prune_below : float
        Weight below which components are dropped before merging.
    linearization, unscented_params
        For a nonlinear sensor, as in :func:`~wasserstein_est.gsf_update`.

    Returns
    -------
    MixtureNoiseStep
        ``posterior`` (reduced if ``max_components`` is set), ``exact_posterior``
        (the M K components before reduction), ``log_likelihood``
        (:math:`\log p(y)`), ``reduction_w2``, ``n_pruned``, ``n_merged``.

    Raises
    ------
    ValueError
        On mismatched dimensions or an innovation covariance that is not
        positive definite.

    Examples
    --------
    A glint-noise sensor (90 % narrow, 10 % wide) on a Gaussian prior: the posterior
    has one component per noise component, weighted by Bayes' rule.

    >>> import numpy as np
    >>> import wasserstein_est as we
    >>> prior = we.GaussianMixture([1.0], [[0.0, 0.0]], [np.eye(2)])
    >>> sensor = we.LinearMeasurement([[1.0, 0.0]], [[0.0]])
    >>> glint = we.GaussianMixture([0.9, 0.1], [[0.0], [0.0]], [[[0.1]], [[10.0]]])
    >>> step = we.mixture_noise_update(prior, sensor, glint, [2.0])
    >>> step.posterior.n_components, step.posterior.weights.round(4).tolist()
    (2, [0.8471, 0.1529])
    """
    check_mixture_pair(prior_mixture, meas)
    check_linearization(meas, linearization)
    if prune_below != 0.0 and max_components is None:
        raise ValueError(
            f"prune_below={prune_below!r} needs max_components (pruning is part of the reduction); "
            "pass max_components as well, e.g. the prior's component count"
        )
    if not isinstance(noise, GaussianMixture):
        raise ValueError(f"noise must be a GaussianMixture; got {type(noise).__name__}")
    if noise.dim != meas.dim_meas:
        raise ValueError(f"noise has dimension {noise.dim} but the measurement has {meas.dim_meas}")
    yv = meas.check_y(y)
    M, K = prior_mixture.n_components, noise.n_components
    C, R, offsets = component_models(prior_mixture.means, prior_mixture.covs, meas, linearization, unscented_params)
    C, R = per_component(M, C, R)
    offsets = np.zeros((M, meas.dim_meas)) if offsets is None else offsets
    # component (i, k) at index i * K + k
    rep = lambda a: np.repeat(a, K, axis=0)  # noqa: E731
    Rik = rep(R) + np.tile(noise.covs, (M, 1, 1))
    bik = rep(offsets) + np.tile(noise.means, (M, 1))
    b = linear_update_batch(rep(prior_mixture.means), rep(prior_mixture.covs), rep(C), Rik, yv, offsets=bik,
                            residual=innovation_residual(meas))
    prior_w = np.outer(prior_mixture.weights, noise.weights).ravel()
    logw, lse = bayes_log_weights(prior_w, b.relative_log_likelihoods)
    lse += b.log_likelihood_offset
    w = np.exp(logw)
    exact = GaussianMixture._trusted(w / w.sum(), b.means, b.covs)
    if max_components is None or (exact.n_components <= max_components and prune_below == 0.0):
        return MixtureNoiseStep(exact, exact, lse, None, 0, 0)
    red = reduce_mixture(exact, max_components, prune_below=prune_below)
    return MixtureNoiseStep(red.mixture, exact, lse, red.w2_cost, red.n_pruned, red.n_merged)
