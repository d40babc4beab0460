r"""The scaled unscented transform (van der Merwe), for the UKF peer of the Duffing experiment.

Sigma points :math:`\chi_0 = \mu`, :math:`\chi_{\pm i} = \mu \pm (\sqrt{(n+\lambda)P})_i`
with :math:`\lambda = \alpha^2 (n + \kappa) - n` and weights

.. math::

    W^m_0 = \frac{\lambda}{n+\lambda}, \quad W^c_0 = W^m_0 + 1 - \alpha^2 + \beta, \quad
    W^m_i = W^c_i = \frac{1}{2(n+\lambda)}.

Defaults :math:`\alpha = 1, \beta = 2, \kappa = 3 - n` (Julier's choice, all
weights positive for n <= 2).  The square root is the lower Cholesky factor
(the columns of :math:`L`, as FilterPy's ``MerweScaledSigmaPoints`` uses);
for a singular covariance, where Cholesky fails, the eigendecomposition
factor is used instead (another valid square root, so other sigma points).
"""

from __future__ import annotations

import numpy as np

from .linalg import psd_factor, symmetric_part


def sigma_points(mean: np.ndarray, cov: np.ndarray, *, alpha: float = 1.0, beta: float = 2.0, kappa=None):
    """Sigma points (2n + 1, n) and weights (mean weights, covariance weights)."""
    n = mean.shape[0]
    kappa = 3.0 - n if kappa is None else kappa
    lam = alpha**2 * (n + kappa) - n
    try:
        root = np.linalg.cholesky((n + lam) * cov)  # columns are the square-root directions
    except np.linalg.LinAlgError:
        root = psd_factor((n + lam) * cov)
    pts = np.vstack([mean, mean + root.T, mean - root.T])
    wm = np.full(2 * n + 1, 1.0 / (2.0 * (n + lam)))
    wc = wm.copy()
    wm[0] = lam / (n + lam)
    wc[0] = wm[0] + 1.0 - alpha**2 + beta
    return pts, wm, wc


def unscented_transform(fn, mean: np.ndarray, cov: np.ndarray, **kwargs) -> tuple[np.ndarray, np.ndarray]:
    """Mean and covariance of ``fn(x)`` for ``x ~ N(mean, cov)`` by the unscented transform.

    ``fn`` maps an array of points (k, n) to (k, n').
    """
    pts, wm, wc = sigma_points(mean, cov, **kwargs)
    out = fn(pts)
    mu = wm @ out
    d = out - mu
    return mu, symmetric_part((wc[:, None] * d).T @ d)
