r"""The ensemble Kalman filter: perturbed observations (Burgers et al. 1998) and the
symmetric square root (ETKF; Bishop et al. 2001, Hunt et al. 2007), optionally localized
(LETKF), as DAPPER's ``EnKF('PertObs' | 'Sqrt')`` and ``LETKF``.

With anomalies :math:`A = X - \mathbf 1 \bar x^T` (N, n), observed anomalies
:math:`Y = (H(X) - \mathbf 1 \bar y^T) L^{-T}` and innovation
:math:`\delta = L^{-1} (y - \bar y)` whitened by :math:`R = L L^T`, the square root
analysis is

.. math::

    G = Y Y^T + (N - 1) I, \qquad
    w = G^{-1} Y \delta, \qquad
    T = \sqrt{N - 1}\, G^{-1/2}, \qquad
    X^a = \mathbf 1 (\bar x + A^T w)^T + T A,

and the perturbed-observation analysis :math:`X^a = X + (y - D - H(X)) K^T` with
:math:`K = A^T Y_r (Y_r^T Y_r + (N-1) R)^{-1}` (unwhitened :math:`Y_r`) and :math:`D` a
centred draw of the noise.  Both are followed by inflation
:math:`\bar x + \gamma (x_j - \bar x)` and, optionally, a random mean-preserving rotation
of the anomalies.  The LETKF does the square-root analysis for each state variable
:math:`l` with the observations tapered by :math:`\rho_{lk}`
(:class:`~wasserstein_est.Localization`): :math:`Y` and
:math:`\delta` scaled by :math:`\sqrt{\rho_{l\cdot}}`.
"""

from __future__ import annotations

import numpy as np

from ...types.ensemble import Ensemble
from .common import (EnsembleStep, check_pair, check_positive, generator, inflate, innovations, mean_preserving_rotation,
                     noise_factor, observe, whiten, LOG_2PI)
from .localization import Localization

VARIANTS = ("sqrt", "pertobs")


def _gaussian_evidence(Yw: np.ndarray, dw: np.ndarray, L: np.ndarray) -> float:
    r""":math:`\log \mathcal N(y; \bar y, Y_r^T Y_r/(N-1) + R)` from whitened anomalies and innovation."""
    N, m = Yw.shape
    S = np.eye(m) + Yw.T @ Yw / (N - 1)
    Ls = np.linalg.cholesky(S)
    z = np.linalg.solve(Ls, dw)
    logdet = 2.0 * np.sum(np.log(np.diag(Ls))) + 2.0 * np.sum(np.log(np.diag(L)))
    return float(-0.5 * (z @ z + logdet + m * LOG_2PI))


def sqrt_transform(Yw: np.ndarray, dw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    r"""The ETKF's mean weights :math:`w` (..., N) and transform :math:`T` (..., N, N) from whitened
    observed anomalies Yw (..., N, m) and innovation dw (..., m) (module docstring).

    With more members than observations (N > m) it works from the thin SVD
    :math:`Y = U \operatorname{diag}(s) V^T` (DAPPER's ``'Sqrt svd'``):
    :math:`w = U \operatorname{diag}(s / (s^2 + N - 1)) V^T \delta` and
    :math:`T = I + U \operatorname{diag}(\sqrt{N-1}/\sqrt{s^2 + N - 1} - 1) U^T`, which costs
    :math:`O(N m^2)` instead of the :math:`O(N^3)` of the eigendecomposition of :math:`G`.
    """
    N, m = Yw.shape[-2], Yw.shape[-1]
    if N > m:
        U, s, Vt = np.linalg.svd(Yw, full_matrices=False)  # (..., N, m), (..., m), (..., m, m)
        c = s**2 + (N - 1)
        w = np.einsum("...ij,...j->...i", U, s / c * np.einsum("...jk,...k->...j", Vt, dw))
        f = np.sqrt(N - 1) / np.sqrt(c) - 1.0
        T = np.eye(N) + (U * f[..., None, :]) @ np.swapaxes(U, -1, -2)
        return w, T
    G = Yw @ np.swapaxes(Yw, -1, -2) + (N - 1) * np.eye(N)
    d, V = np.linalg.eigh(G)
    w = np.einsum("...ij,...j,...kj,...kl,...l->...i", V, 1.0 / d, V, Yw, dw, optimize=True)  # unoptimized: ~1000x
    T = (V * (np.sqrt(N - 1) / np.sqrt(d))[..., None, :]) @ np.swapaxes(V, -1, -2)
    return w, T


def enkf_update(prior: Ensemble, meas, y, *, variant: str = "sqrt", inflation: float = 1.0, rotate: bool = False,
                localization: Localization | None = None, rng=None) -> EnsembleStep:
    r"""The EnKF analysis of an ensemble (module docstring).

    Parameters
    ----------
    prior : Ensemble
        The forecast, unweighted.
    meas : LinearMeasurement or NonlinearMeasurement
        The sensor; :math:`R` must be positive definite.
    y : array-like (m,)
    variant : {"sqrt", "pertobs"}, default "sqrt"
        Square root (ETKF, deterministic) or perturbed observations.
    inflation : float, default 1.0
        Multiplicative inflation :math:`\gamma` of the analysis anomalies.
    rotate : bool, default False
        Apply a random mean-preserving orthogonal rotation to the anomalies.
    localization : Localization, optional
        Localize the square-root analysis (LETKF); needs a diagonal R.
    rng : int, Generator or None
        For the perturbations and the rotation.

    Returns
    -------
    EnsembleStep
        ``log_likelihood`` is the Gaussian evidence
        :math:`\log \mathcal N(y; \bar y, \hat C_{yy} + R)`; ``effective_size`` is N.

    Raises
    ------
    ValueError
        On a bad prior, sensor or ``y``, an unknown ``variant``, ``inflation``
        not positive, localization with ``"pertobs"`` or a non-diagonal R.

    Examples
    --------
    The square-root analysis of a linear-Gaussian ensemble has the Kalman
    filter's mean and covariance:

    >>> import numpy as np, wasserstein_est as we
    >>> X = np.random.default_rng(0).normal(size=(50, 2))
    >>> meas = we.LinearMeasurement([[1.0, 0.0]], [[0.5]])
    >>> step = we.enkf_update(we.Ensemble(X), meas, [1.0])
    >>> kf = we.kalman_update(we.Gaussian(X.mean(0), np.cov(X.T)), meas, [1.0])
    >>> bool(np.allclose(step.posterior.mean, kf.mean) and np.allclose(step.posterior.cov, kf.cov))
    True
    """
    yv = check_pair(prior, meas, y)
    if not prior.uniform:
        raise ValueError("prior must be an unweighted ensemble for the EnKF (its weights are not uniform); "
                         "resample it first, or use update='etpf' or 'pf'")
    if variant not in VARIANTS:
        raise ValueError(f"variant must be one of {', '.join(VARIANTS)}; got {variant!r}")
    gamma = check_positive(inflation, "inflation")
    if not isinstance(rotate, bool):
        raise ValueError(f"rotate must be True or False; got {rotate!r}")
    R = meas.R
    if localization is not None:
        if variant != "sqrt":
            raise ValueError("localization is for variant='sqrt' (the LETKF); the perturbed-observation EnKF "
                             "is not localized here")
        if not isinstance(localization, Localization):
            raise ValueError(f"localization must be a Localization; got {type(localization).__name__}")
        localization.check(prior.dim, R.shape[0])
        if np.any(R != np.diag(np.diag(R))):
            raise ValueError("localization needs a diagonal R (observations tapered one by one)")
    return kalman_analysis(prior, meas, yv, noise_factor(R), variant=variant, inflation=gamma, rotate=rotate,
                           localization=localization, rng=rng)


def kalman_analysis(prior: Ensemble, meas, yv: np.ndarray, L: np.ndarray, *, variant: str, inflation: float,
                    rotate: bool, localization, rng) -> EnsembleStep:
    """The EnKF analysis for validated options and the noise factor L, R = L L^T (the hybrid shares it)."""
    X = prior.members
    N, n = X.shape
    HX = observe(meas, X)
    ybar = HX.mean(axis=0)
    mu = X.mean(axis=0)
    A = X - mu
    Yr = HX - ybar
    Yw = whiten(L, Yr)
    dw = whiten(L, innovations(meas, yv, ybar[None, :]))[0]
    ll = _gaussian_evidence(Yw, dw, L)
    gen = None
    if localization is not None:
        Xa = _letkf(mu, A, Yw, dw, localization.obs_taper)
    elif variant == "sqrt":
        w, T = sqrt_transform(Yw, dw)
        Xa = mu + w @ A + T @ A
    else:
        gen = generator(rng)
        D = gen.standard_normal((N, L.shape[0])) @ L.T
        D -= D.mean(axis=0)
        C = Yr.T @ Yr + (N - 1) * (L @ L.T)
        K = np.linalg.solve(C, Yr.T @ A).T  # A^T Yr C^-1 (C symmetric)
        Xa = X + innovations(meas, yv, HX + D) @ K.T
    Xa = inflate(Xa, inflation)
    if rotate:
        gen = generator(rng) if gen is None else gen
        mu_a = Xa.mean(axis=0)
        Xa = mu_a + mean_preserving_rotation(N, gen) @ (Xa - mu_a)
    return EnsembleStep(Ensemble._wrap(Xa), ll, float(N), "ok")


def _letkf(mu: np.ndarray, A: np.ndarray, Yw: np.ndarray, dw: np.ndarray, taper: np.ndarray) -> np.ndarray:
    """The square-root analysis for every state variable l with observations tapered by taper[l] (n, m)."""
    root = np.sqrt(taper)  # (n, m)
    Yl = Yw[None, :, :] * root[:, None, :]  # (n, N, m)
    dl = dw[None, :] * root  # (n, m)
    w, T = sqrt_transform(Yl, dl)  # (n, N), (n, N, N)
    # member j, variable l: mu_l + sum_i w[l, i] A[i, l] + sum_i T[l, j, i] A[i, l]
    return mu + np.einsum("li,il->l", w, A)[None, :] + np.einsum("lji,il->jl", T, A)
