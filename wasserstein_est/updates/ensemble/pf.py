r"""The bootstrap particle filter's analysis, as DAPPER's ``PartFilt(N, reg, NER)``.

Importance weights :math:`w_j \propto w_j^- \mathcal N(y; h(x_j), R)` (log domain,
:func:`~wasserstein_est.updates.ensemble.common.bayes_weights`).  When the effective
sample size :math:`N_{\mathrm{eff}} = 1/\sum_j w_j^2` falls to ``threshold`` :math:`\times N`
or below, the members are resampled systematically (one uniform draw,
:math:`u_k = (U + k)/N`) and the duplicated ones are jittered by
:math:`\mathcal N(0, (\text{reg}\, h_N)^2 P_w)`, with :math:`P_w` the weighted covariance
before resampling and Scott's bandwidth :math:`h_N = N^{-1/(n+4)}` (regularization,
Doucet et al. 2001, sec. 12.2.2); the weights are then uniform.  Otherwise the weighted
ensemble is carried on.  With degenerate weights (one member holding all but
:math:`10^{-10}`), :math:`P_w` is the unweighted covariance about the unweighted mean, as
DAPPER's ``raw_C12``: an earlier version took it about the weighted mean (that member),
which jittered a collapsed ensemble by its second moment about one member.
"""

from __future__ import annotations

import numpy as np

from ...linalg import psd_factor
from ...types.ensemble import Ensemble
from .common import EnsembleStep, bayes_weights, check_pair, check_positive, generator, innovations, log_likelihoods, \
    noise_factor, observe, whiten


def systematic_resample(w: np.ndarray, gen: np.random.Generator) -> np.ndarray:
    """Indices (N,) of systematic resampling of weights w (N,): sorted, member j kept about N w_j times."""
    N = w.shape[0]
    u = (gen.random() + np.arange(N)) / N
    cdf = np.cumsum(w)
    cdf[-1] = 1.0  # the sum's round-off must not drop the last member
    return np.searchsorted(cdf, u)


def scott_bandwidth(N: int, n: int) -> float:
    """Scott's rule of thumb :math:`N^{-1/(n+4)}` for a Gaussian kernel in n dimensions."""
    return N ** (-1.0 / (n + 4))


def weighted_spread(X: np.ndarray, w: np.ndarray) -> np.ndarray:
    r"""The unbiased weighted covariance :math:`P_w` of members X (N, n) with weights w (DAPPER's ``raw_C12``).

    .. math::

        P_w = \frac{\sum_j w_j (x_j - \bar x_w)(x_j - \bar x_w)^T}{1 - \sum_j w_j^2},
        \qquad \bar x_w = \sum_j w_j x_j,

    with uniform weights in place of degenerate ones (:math:`\max_j w_j \ge 1 - 10^{-10}`),
    in the mean as well as in the sum, as DAPPER's ``raw_C12`` does.
    """
    A = weighted_anomalies(X, w)
    return A.T @ A


def weighted_anomalies(X: np.ndarray, w: np.ndarray) -> np.ndarray:
    r"""Anomalies A (N, n) with :math:`A^T A = P_w`
    (:func:`~wasserstein_est.updates.ensemble.pf.weighted_spread`, degenerate weights included):
    :math:`A_j = \sqrt{w_j / (1 - \sum_i w_i^2)}\,(x_j - \bar x_w)`."""
    N = X.shape[0]
    wu = w if w.max() < 1 - 1e-10 else np.full(N, 1.0 / N)
    return np.sqrt(wu / (1.0 - float(wu @ wu)))[:, None] * (X - wu @ X)


def jitter_factor(X: np.ndarray, w: np.ndarray, reg: float) -> np.ndarray:
    r"""L with :math:`L L^T = (\text{reg}\, h_N)^2 P_w` (:func:`weighted_spread`, :func:`scott_bandwidth`)."""
    N, n = X.shape
    return reg * scott_bandwidth(N, n) * psd_factor(weighted_spread(X, w))


def pf_update(prior: Ensemble, meas, y, *, threshold: float = 1.0, regularization: float = 0.0,
              jitter_duplicates_only: bool = True, rng=None) -> EnsembleStep:
    r"""Reweight, and resample with regularization when :math:`N_{\mathrm{eff}} \le` ``threshold`` N.

    Parameters
    ----------
    prior : Ensemble
    meas : LinearMeasurement or NonlinearMeasurement
    y : array-like (m,)
    threshold : float in [0, 1], default 1.0
        DAPPER's ``NER``: resample when :math:`N_{\mathrm{eff}} \le` ``threshold`` :math:`N`
        (1.0: at every analysis; 0: never).
    regularization : float, default 0.0
        DAPPER's ``reg``: the jitter's scale relative to Scott's bandwidth.
    jitter_duplicates_only : bool, default True
        Jitter only the members that were duplicated (DAPPER's ``nuj``).
    rng : int, Generator or None

    Returns
    -------
    EnsembleStep
        ``log_likelihood`` is :math:`\log \sum_j w_j^- \mathcal N(y; h(x_j), R)`; ``status``
        ``"resampled"``, ``"ok"`` (weights carried) or ``"degenerate"``.

    Raises
    ------
    ValueError
        On a bad prior, sensor or ``y``, ``threshold`` outside [0, 1] or a
        negative ``regularization``.
    """
    yv = check_pair(prior, meas, y)
    ner = check_positive(threshold, "threshold", allow_zero=True)
    if ner > 1:
        raise ValueError(f"threshold must be in [0, 1] (a share of N); got {threshold!r}")
    reg = check_positive(regularization, "regularization", allow_zero=True)
    X = prior.members
    N, n = X.shape
    L = noise_factor(meas.R)
    Dw = whiten(L, innovations(meas, yv, observe(meas, X)))
    w, log_evidence, status = bayes_weights(prior, log_likelihoods(L, Dw))
    n_eff = float(1.0 / (w @ w))
    if n_eff > ner * N:
        return EnsembleStep(Ensemble._wrap(X.copy(), w), log_evidence, n_eff, status, weights=w)
    gen = generator(rng)
    if reg > 0:
        root = jitter_factor(X, w, reg)
    idx = systematic_resample(w, gen)
    Xa = X[idx]
    if reg > 0:
        if jitter_duplicates_only:
            dup = (idx == np.roll(idx, 1)) | (idx == np.roll(idx, -1))
            Xa[dup] += gen.standard_normal((int(dup.sum()), n)) @ root.T
        else:
            Xa += gen.standard_normal((N, n)) @ root.T
    return EnsembleStep(Ensemble._wrap(Xa), log_evidence, n_eff,
                        "degenerate" if status == "degenerate" else "resampled", weights=w)
