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

Adaptive bridging (``alpha="adaptive"``; as Frei and Künsch 2013 choose their
:math:`\gamma`): at each analysis :math:`\alpha` is the largest value in :math:`[0, 1]`
whose tempered weights :math:`w_j(\alpha) \propto w_j^- \pi(y \mid x_j)^{\alpha}` keep

.. math::

    \frac{N_{\mathrm{eff}}(\alpha)}{N} = \frac{(\sum_j w_j(\alpha))^2}{N \sum_j w_j(\alpha)^2}
    \ge \tau \quad (\tau = \texttt{ess\_target}),

found by bisection to :data:`~wasserstein_est.updates.ensemble.hybrid.ALPHA_TOL` on
:math:`\log N_{\mathrm{eff}}(\alpha) =
2 \operatorname{logsumexp}(\log w^- + \alpha \ell) - \operatorname{logsumexp}(2 \log w^- +
2 \alpha \ell)` (:math:`\ell_j` the members' log-likelihoods).  For uniform :math:`w^-`
(the hybrid's own output) :math:`N_{\mathrm{eff}}(\alpha)` is non-increasing in
:math:`\alpha` (its log's derivative is :math:`2(\mathbb E_{\alpha}\ell - \mathbb E_{2\alpha}\ell)
\le 0`), so the crossing is unique.  Near-uniform weights give :math:`\alpha = 1` (the
ETPF, then the ETKF stage's inflation and rotation only: its :math:`R/(1-\alpha)` is
infinite), sharp likelihoods give a small :math:`\alpha` (mostly ETKF).  A weighted
prior (:math:`N^-_{\mathrm{eff}} < N`) is held to :math:`\tau N^-_{\mathrm{eff}}` instead of
:math:`\tau N`, which :math:`\alpha = 0` always meets (a weighted prior could miss
:math:`\tau N` at every :math:`\alpha`, and the ETKF of :math:`\alpha = 0` takes no weights).
"""

from __future__ import annotations

import numpy as np

from dataclasses import replace

from scipy.special import logsumexp

from ...types.ensemble import Ensemble
from .common import (EnsembleStep, check_pair, check_positive, generator, inflate, innovations, log_likelihoods,
                     mean_preserving_rotation, noise_factor, observe, whiten)
from .enkf import enkf_update, kalman_analysis
from .etpf import check_etpf_options, check_rejuvenation_cov, transport_analysis
from .localization import Localization


def _log_c(alpha: float, m: int, logdet_R: float) -> float:
    return m * (1 - alpha) / 2 * np.log(2 * np.pi) + (1 - alpha) / 2 * logdet_R - m / 2 * np.log(alpha)


#: Bisection tolerance on the adaptive alpha (the chosen alpha meets the target; alpha + ALPHA_TOL does not).
ALPHA_TOL = 1e-6


def log_effective_size(log_w0: np.ndarray, loglik: np.ndarray, alpha: float) -> float:
    r""":math:`\log N_{\mathrm{eff}}` of the tempered weights
    :math:`w_j \propto e^{\log w^-_j + \alpha \ell_j}` (log domain)."""
    lw = log_w0 + alpha * loglik
    return float(2.0 * logsumexp(lw) - logsumexp(2.0 * lw))


def adaptive_alpha(log_w0: np.ndarray, loglik: np.ndarray, ess_target: float, tol: float = ALPHA_TOL) -> float:
    r"""The largest :math:`\alpha \in [0, 1]` with :math:`N_{\mathrm{eff}}(\alpha) \ge \tau N`
    (:math:`\tau N^-_{\mathrm{eff}}` for a weighted prior; module docstring).

    Parameters
    ----------
    log_w0 : ndarray (N,)
        Log prior weights (``-inf`` allowed for zero weights).
    loglik : ndarray (N,)
        The members' log-likelihoods :math:`\ell_j` at the full :math:`R`.
    ess_target : float in (0, 1]
        :math:`\tau`.
    tol : float
        Bisection stops when the bracket is shorter.

    Returns
    -------
    float
        1.0 if the untempered weights meet the target; else the bracket's lower end
        (meets the target; ``alpha + tol`` does not); 0.0 if no positive
        :math:`\alpha` found by the bisection meets it.
    """
    N = loglik.shape[0]
    uniform = bool(np.all(log_w0 == log_w0[0]))
    # tau N, or tau times a weighted prior's own N_eff (module docstring)
    goal = np.log(ess_target * N) if uniform else np.log(ess_target) + log_effective_size(log_w0, loglik, 0.0)
    if log_effective_size(log_w0, loglik, 1.0) >= goal:
        return 1.0
    lo, hi = 0.0, 1.0
    while hi - lo > tol:
        mid = 0.5 * (lo + hi)
        if log_effective_size(log_w0, loglik, mid) >= goal:
            lo = mid
        else:
            hi = mid
    return lo


def check_alpha(alpha, ess_target) -> tuple[float | None, float]:
    """``alpha`` as a float in [0, 1] (None for "adaptive") and the validated ``ess_target``."""
    tau = check_positive(ess_target, "ess_target")
    if tau > 1:
        raise ValueError(f"ess_target must be in (0, 1] (a share of N); got {ess_target!r}")
    if isinstance(alpha, str):
        if alpha != "adaptive":
            raise ValueError(f"alpha must be a number in [0, 1] or 'adaptive'; got {alpha!r}")
        return None, tau
    a = check_positive(alpha, "alpha", allow_zero=True)
    if a > 1:
        raise ValueError(f"alpha must be in [0, 1] (the ETPF's share of the likelihood) or 'adaptive'; got {alpha!r}")
    return a, tau


def member_log_likelihoods(prior: Ensemble, meas, yv: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Log prior weights and the members' log-likelihoods at the full R (for the adaptive alpha)."""
    L = noise_factor(R)
    with np.errstate(divide="ignore"):
        log_w0 = np.log(prior.weights)
    return log_w0, log_likelihoods(L, whiten(L, innovations(meas, yv, observe(meas, prior.members))))


def spread_stage(step: EnsembleStep, inflation: float, rotate: bool, gen) -> EnsembleStep:
    """The ETKF stage's limit at alpha = 1 (noise R/(1 - alpha) infinite): inflation and rotation only."""
    if inflation == 1.0 and not rotate:
        return step
    Xa = inflate(step.posterior.members, inflation)
    if rotate:
        mu = Xa.mean(axis=0)
        Xa = mu + mean_preserving_rotation(Xa.shape[0], gen) @ (Xa - mu)
    return replace(step, posterior=Ensemble._wrap(Xa))


def hybrid_etpf_update(prior: Ensemble, meas, y, *, alpha: float | str = 0.5, ess_target: float = 0.5,
                       inflation: float = 1.0,
                       rotate: bool = False, method: str = "exact", epsilon: float = 0.01,
                       rejuvenation: float = 0.0, second_order: bool = False,
                       localization: Localization | None = None, rng=None,
                       rejuvenation_cov: str = "forecast") -> EnsembleStep:
    r"""ETPF with :math:`R/\alpha`, then ETKF with :math:`R/(1-\alpha)` (module docstring).

    Parameters
    ----------
    prior : Ensemble
    meas : LinearMeasurement or NonlinearMeasurement
    y : array-like (m,)
    alpha : float in [0, 1] or "adaptive", default 0.5
        The ETPF's share of the likelihood; ``"adaptive"``: chosen at each
        analysis as the largest alpha whose tempered weights keep
        :math:`N_{\mathrm{eff}} \ge` ``ess_target`` N (module docstring; at
        alpha = 1 inflation and rotation still apply).
    ess_target : float in (0, 1], default 0.5
        :math:`\tau` of the adaptive alpha (unused for a numeric alpha).
    inflation, rotate
        Of the ETKF stage (:func:`~wasserstein_est.enkf_update`).
    method, epsilon, rejuvenation, second_order, rejuvenation_cov
        Of the ETPF stage (:func:`~wasserstein_est.etpf_update`).
    localization : Localization, optional
        Localizes both stages (localized ETPF and LETKF).
    rng : int, Generator or None

    Returns
    -------
    EnsembleStep
        The ETKF stage's ensemble; ``effective_size``, ``weights`` and
        ``coupling`` of the ETPF stage; ``log_likelihood`` the product of the
        two stages' evidences (exact factorization; the ETKF's is Gaussian);
        ``alpha`` the bridging parameter used.

    Raises
    ------
    ValueError
        On ``alpha`` outside [0, 1] (and not ``"adaptive"``), ``ess_target``
        outside (0, 1], and on the stages' bad options.
    """
    yv = check_pair(prior, meas, y)
    a, tau = check_alpha(alpha, ess_target)
    R = meas.R
    eps, h = check_etpf_options(method, epsilon, rejuvenation, second_order, localization, prior.dim, R.shape[0], R)
    cov = check_rejuvenation_cov(rejuvenation_cov)
    gen = generator(rng)
    gamma = check_positive(inflation, "inflation")
    if not isinstance(rotate, bool):
        raise ValueError(f"rotate must be True or False; got {rotate!r}")
    if a is None:
        a = adaptive_alpha(*member_log_likelihoods(prior, meas, yv, R), tau)
        if a == 1.0:
            first = transport_analysis(prior, meas, yv, noise_factor(R), method=method, epsilon=eps,
                                       rejuvenation=h, second_order=second_order, localization=localization, gen=gen,
                               rejuvenation_cov=cov)
            return replace(spread_stage(first, gamma, rotate, gen), alpha=1.0)
    if a == 0.0:
        return replace(enkf_update(prior, meas, yv, inflation=inflation, rotate=rotate, localization=localization,
                                   rng=gen), alpha=0.0)
    first = transport_analysis(prior, meas, yv, noise_factor(R, 1.0 / a), method=method, epsilon=eps,
                               rejuvenation=h, second_order=second_order, localization=localization, gen=gen,
                               rejuvenation_cov=cov)
    if a == 1.0:
        if inflation != 1.0 or rotate:
            raise ValueError("alpha = 1 is the ETPF alone: inflation and rotate are options of the ETKF stage "
                             "(alpha='adaptive' applies them at alpha = 1)")
        return replace(first, alpha=1.0)
    second = kalman_analysis(first.posterior, meas, yv, noise_factor(R, 1.0 / (1.0 - a)), variant="sqrt",
                             inflation=gamma, rotate=rotate, localization=localization, rng=gen)
    logdet_R = 2.0 * np.sum(np.log(np.diag(noise_factor(R))))
    m = R.shape[0]
    ll = first.log_likelihood + second.log_likelihood + _log_c(a, m, logdet_R) + _log_c(1.0 - a, m, logdet_R)
    return EnsembleStep(second.posterior, ll, first.effective_size, first.status, coupling=first.coupling,
                        weights=first.weights, alpha=a)
