r"""The hybrid ensemble transform filter (Chustagulprom, Reich and Reinhardt 2016): the
likelihood split by a bridging parameter :math:`\alpha \in [0, 1]`,

.. math::

    \pi(y \mid x) = \pi(y \mid x)^{\alpha}\, \pi(y \mid x)^{1 - \alpha},

the first factor assimilated by the ETPF (the noise covariance :math:`R/\alpha`), the
second by the ETKF (:math:`R/(1-\alpha)`), each optionally localized.
:math:`\alpha = 1` is the ETPF, :math:`\alpha = 0` the ETKF.  The evidence factors
exactly by tempering, :math:`p(y) = \int \pi^{\alpha} p \cdot \int \pi^{1-\alpha} p_\alpha`
with :math:`p_\alpha \propto \pi^\alpha p`; a Gaussian density to the power
:math:`\alpha` is :math:`\mathcal N(y; h, R/\alpha)` times
:math:`c_\alpha = (2\pi)^{m(1-\alpha)/2} |R|^{(1-\alpha)/2} \alpha^{-m/2}`.
"""

from __future__ import annotations

import numpy as np

from ...types.ensemble import Ensemble
from .common import EnsembleStep, check_pair, check_positive, generator, noise_factor
from .enkf import enkf_update, kalman_analysis
from .etpf import check_etpf_options, transport_analysis
from .localization import Localization


def _log_c(alpha: float, m: int, logdet_R: float) -> float:
    return m * (1 - alpha) / 2 * np.log(2 * np.pi) + (1 - alpha) / 2 * logdet_R - m / 2 * np.log(alpha)


def hybrid_etpf_update(prior: Ensemble, meas, y, *, alpha: float = 0.5, inflation: float = 1.0,
                       rotate: bool = False, method: str = "exact", epsilon: float = 0.01,
                       rejuvenation: float = 0.0, second_order: bool = False,
                       localization: Localization | None = None, rng=None) -> EnsembleStep:
    r"""ETPF with :math:`R/\alpha`, then ETKF with :math:`R/(1-\alpha)` (module docstring).

    Parameters
    ----------
    prior : Ensemble
    meas : LinearMeasurement or NonlinearMeasurement
    y : array-like (m,)
    alpha : float in [0, 1], default 0.5
        The ETPF's share of the likelihood.
    inflation, rotate
        Of the ETKF stage (:func:`~wasserstein_est.enkf_update`).
    method, epsilon, rejuvenation, second_order
        Of the ETPF stage (:func:`~wasserstein_est.etpf_update`).
    localization : Localization, optional
        Localizes both stages (localized ETPF and LETKF).
    rng : int, Generator or None

    Returns
    -------
    EnsembleStep
        The ETKF stage's ensemble; ``effective_size``, ``weights`` and
        ``coupling`` of the ETPF stage; ``log_likelihood`` the product of the
        two stages' evidences (exact factorization; the ETKF's is Gaussian).

    Raises
    ------
    ValueError
        On ``alpha`` outside [0, 1] and on the stages' bad options.
    """
    yv = check_pair(prior, meas, y)
    a = check_positive(alpha, "alpha", allow_zero=True)
    if a > 1:
        raise ValueError(f"alpha must be in [0, 1] (the ETPF's share of the likelihood); got {alpha!r}")
    R = meas.R
    eps, h = check_etpf_options(method, epsilon, rejuvenation, second_order, localization, prior.dim, R.shape[0], R)
    gen = generator(rng)
    if a == 0.0:
        return enkf_update(prior, meas, yv, inflation=inflation, rotate=rotate, localization=localization, rng=gen)
    first = transport_analysis(prior, meas, yv, noise_factor(R, 1.0 / a), method=method, epsilon=eps,
                               rejuvenation=h, second_order=second_order, localization=localization, gen=gen)
    if a == 1.0:
        if inflation != 1.0 or rotate:
            raise ValueError("alpha = 1 is the ETPF alone: inflation and rotate are options of the ETKF stage")
        return first
    gamma = check_positive(inflation, "inflation")
    if not isinstance(rotate, bool):
        raise ValueError(f"rotate must be True or False; got {rotate!r}")
    second = kalman_analysis(first.posterior, meas, yv, noise_factor(R, 1.0 / (1.0 - a)), variant="sqrt",
                             inflation=gamma, rotate=rotate, localization=localization, rng=gen)
    logdet_R = 2.0 * np.sum(np.log(np.diag(noise_factor(R))))
    m = R.shape[0]
    ll = first.log_likelihood + second.log_likelihood + _log_c(a, m, logdet_R) + _log_c(1.0 - a, m, logdet_R)
    return EnsembleStep(second.posterior, ll, first.effective_size, first.status, coupling=first.coupling,
                        weights=first.weights)
