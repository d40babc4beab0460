r"""2-Wasserstein distances between Gaussians and to a Dirac.

Between Gaussians (the paper's Proposition 1, eq. (wassdef), Bures form):

.. math::

    W_2^2(\mathcal N(m_1, A), \mathcal N(m_2, B))
    = \|m_1 - m_2\|^2 + \mathrm{tr}\,A + \mathrm{tr}\,B
      - 2\,\mathrm{tr}\,(A^{1/2} B A^{1/2})^{1/2}.

The cross term is evaluated as the nuclear norm
:math:`\mathrm{tr}(A^{1/2} B A^{1/2})^{1/2} = \|A^{1/2} B^{1/2}\|_*` (the
singular values of :math:`A^{1/2}B^{1/2}` are the square roots of the
eigenvalues of :math:`A^{1/2} B A^{1/2}`), with eigen-decomposition square
roots, so rank-deficient covariances give finite, correct distances.

To a Dirac at :math:`p` (Corollary 1, eq. (W_dirac); Proposition 3 for a
mixture, eq. (MoGW)) the only coupling is the product one, so

.. math::

    W_2^2(\mu, \delta_p) = E_\mu \|X - p\|^2
    = \sum_i \lambda_i \left(\|x_i - p\|^2 + \mathrm{tr}\,P_i\right).
"""

from __future__ import annotations

import numpy as np

from .._validation import check_array, check_weights
from ..types.gaussian import Gaussian, GaussianMixture
from ..linalg import psd_sqrt


def power_of_two_scale(*magnitudes) -> float:
    r"""The power of two :math:`2^k` just above the largest finite magnitude (1 if all are zero).

    Dividing by it is exact (only the exponent changes), so data scaled by it
    and results unscaled by it carry no extra rounding error.
    """
    top = max((float(v) for v in magnitudes), default=0.0)
    if not np.isfinite(top):
        raise ValueError(f"cannot scale data with a non-finite magnitude {top}")
    if top <= 0.0:
        return 1.0
    return float(np.ldexp(1.0, min(int(np.frexp(top)[1]), 1023)))  # 2**1024 is not a float64


def _half_difference(m1: np.ndarray, m2: np.ndarray) -> np.ndarray:
    """(m1 - m2) / 2, which cannot overflow for finite input (m1 - m2 can, near 1.8e308)."""
    return 0.5 * m1 - 0.5 * m2


def _nuclear_norm(X: np.ndarray) -> np.ndarray:
    r"""Sum of singular values of a stack of square matrices.

    For 2 x 2 blocks :math:`\sigma_1 + \sigma_2 = (\|X\|_F^2 + 2|\det X|)^{1/2}` exactly, which
    avoids a million LAPACK calls for a 1000 x 1000 mixture cost matrix; larger
    blocks use the batched SVD.
    """
    n = X.shape[-1]
    if n == 1:
        return np.abs(X[..., 0, 0])
    if n == 2:
        det = X[..., 0, 0] * X[..., 1, 1] - X[..., 0, 1] * X[..., 1, 0]
        return np.sqrt(np.sum(X**2, axis=(-2, -1)) + 2.0 * np.abs(det))
    return np.linalg.svd(X, compute_uv=False).sum(axis=-1)


def bures_w2_scaled(m1: np.ndarray, A: np.ndarray, m2: np.ndarray, B: np.ndarray) -> tuple[np.ndarray, float]:
    r"""Squared Bures-Wasserstein distances of data scaled by one power of two, and that scale.

    Returns ``(d, s)`` with :math:`W_2^2 = s^2 d`, where
    :math:`s = 2^k \ge \max(\|m_1 - m_2\|_\infty, \max|A|^{1/2}, \max|B|^{1/2})`;
    the squares of means near 1e160, or traces near 1e308, which would
    overflow float64, are thus never formed.  Batched over leading axes.
    """
    half = _half_difference(m1, m2)
    s = power_of_two_scale(
        2.0 * float(np.max(np.abs(half), initial=0.0)),
        np.sqrt(float(np.max(np.abs(A), initial=0.0))),
        np.sqrt(float(np.max(np.abs(B), initial=0.0))),
    )
    As, Bs, diff = (A / s) / s, (B / s) / s, 2.0 * (half / s)  # s**2 itself may overflow
    cross = _nuclear_norm(psd_sqrt(As) @ psd_sqrt(Bs))
    tr = np.trace(As, axis1=-2, axis2=-1) + np.trace(Bs, axis1=-2, axis2=-1) - 2.0 * cross
    d = np.sum(diff**2, axis=-1) + np.clip(tr, 0.0, None)
    # identical Gaussians are at distance exactly 0 (the trace terms would leave ~eps, i.e. ~1e-8 in W2)
    same = np.all(m1 == m2, axis=-1) & np.all(A == B, axis=(-2, -1))
    return np.where(same, 0.0, d), s


def bures_w2_squared(m1: np.ndarray, A: np.ndarray, m2: np.ndarray, B: np.ndarray) -> np.ndarray:
    r"""Squared Bures-Wasserstein distance, batched over leading axes (validated arrays).

    Parameters
    ----------
    m1, m2 : ndarray (..., n)
    A, B : ndarray (..., n, n)
        Symmetric PSD.

    Returns
    -------
    ndarray (...)
        :math:`W_2^2`, clipped at zero against round-off; computed on data
        scaled by a power of two (:func:`~wasserstein_est.objectives.wasserstein.bures_w2_scaled`), so it is inf only
        where :math:`W_2^2` itself exceeds float64's range.
    """
    d, s = bures_w2_scaled(m1, A, m2, B)
    with np.errstate(over="ignore"):
        return (d * s) * s


def w2_gaussian(a: Gaussian, b: Gaussian) -> float:
    r"""2-Wasserstein distance (not squared) between two Gaussians, eq. (wassdef).

    .. math:: W_2^2(a, b) = \|\mu_a - \mu_b\|^2 + \mathrm{tr}\big(\Sigma_a + \Sigma_b
        - 2 (\Sigma_b^{1/2} \Sigma_a \Sigma_b^{1/2})^{1/2}\big)

    Finite and correct for singular (rank-deficient) PSD covariances.

    Parameters
    ----------
    a, b : Gaussian
        Of the same dimension.

    Returns
    -------
    float
        :math:`W_2(a, b) \ge 0`.

    Raises
    ------
    ValueError
        If the arguments are not Gaussians of the same dimension.

    Examples
    --------
    Equal covariances: the distance of the means; equal means in 1-D: the distance
    of the standard deviations.

    >>> import wasserstein_est as we
    >>> we.w2_gaussian(we.Gaussian([0.0, 0.0], [[1.0, 0.0], [0.0, 1.0]]),
    ...                we.Gaussian([3.0, 4.0], [[1.0, 0.0], [0.0, 1.0]]))
    5.0
    >>> we.w2_gaussian(we.Gaussian([0.0], [[1.0]]), we.Gaussian([0.0], [[4.0]]))
    1.0
    """
    for name, g in (("a", a), ("b", b)):
        if not isinstance(g, Gaussian):
            raise ValueError(f"{name} must be a Gaussian; got {type(g).__name__}")
    if a.dim != b.dim:
        raise ValueError(f"a and b must have the same dimension; got {a.dim} and {b.dim}")
    d, s = bures_w2_scaled(a.mean, a.cov, b.mean, b.cov)
    return float(s * np.sqrt(d))


def w2_to_dirac(dist, point=None, *, sample_weights=None) -> float:
    r"""2-Wasserstein distance from ``dist`` to the Dirac at ``point`` (origin by default).

    Parameters
    ----------
    dist : Gaussian, GaussianMixture or array-like (n_samples, n)
        A Gaussian (eq. (W_dirac)), a mixture (eq. (MoGW),
        :math:`\sum_i \lambda_i W_i^2`) or an empirical distribution given
        by samples.
    point : array-like (n,), optional
        Location of the Dirac; the origin if omitted.
    sample_weights : array-like (n_samples,), optional
        Weights of the samples (non-negative, summing to one); uniform if
        omitted.  Only for sample input.

    Returns
    -------
    float
        :math:`W_2 = (E\|X - p\|^2)^{1/2}`.

    Raises
    ------
    ValueError
        If ``dist`` is none of the three forms (or has no samples), ``point``
        does not match its dimension, or ``sample_weights`` is given for a
        Gaussian or a mixture, or is not non-negative summing to one.

    Examples
    --------
    >>> import numpy as np
    >>> import wasserstein_est as we
    >>> we.w2_to_dirac(we.Gaussian([3.0, 4.0], np.zeros((2, 2))))
    5.0
    >>> round(we.w2_to_dirac(we.Gaussian([0.0, 0.0], np.eye(2)), point=[1.0, 0.0]), 12)
    1.732050807569
    >>> we.w2_to_dirac(np.array([[1.0, 0.0], [-1.0, 0.0]]))
    1.0
    """
    if isinstance(dist, Gaussian):
        means, covs, w = dist.mean[None], dist.cov[None], np.ones(1)
    elif isinstance(dist, GaussianMixture):
        means, covs, w = dist.means, dist.covs, dist.weights
    else:
        x = check_array(dist, "dist", ndim=2)
        if x.shape[0] == 0:
            raise ValueError("dist must hold at least one sample; got shape (0, n)")
        n = x.shape[1]
        if sample_weights is None:
            w = np.full(x.shape[0], 1.0 / x.shape[0])
        else:
            w = check_weights(sample_weights, "sample_weights", size=x.shape[0])
        p = np.zeros(n) if point is None else check_array(point, "point", shape=(n,))
        half = _half_difference(x, p)
        s = power_of_two_scale(2.0 * float(np.max(np.abs(half))))
        return float(s * np.sqrt(w @ np.sum((2.0 * (half / s)) ** 2, axis=1)))
    if sample_weights is not None:
        raise ValueError("sample_weights applies to sample input only, not to a Gaussian or a mixture")
    n = means.shape[1]
    p = np.zeros(n) if point is None else check_array(point, "point", shape=(n,))
    # scaled by a power of two so that |x_i - p|^2 and tr P_i never overflow (means up to 1.8e308)
    half = _half_difference(means, p)
    s = power_of_two_scale(2.0 * float(np.max(np.abs(half))), np.sqrt(float(np.max(np.abs(covs)))))
    per_component = np.sum((2.0 * (half / s)) ** 2, axis=1) + np.trace((covs / s) / s, axis1=1, axis2=2)
    return float(s * np.sqrt(w @ per_component))
