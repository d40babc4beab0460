r"""The scaled unscented transform (van der Merwe): one sigma-point code for the whole package.

Sigma points of :math:`\mathcal N(\mu, P)` in dimension :math:`n`:
:math:`\chi_0 = \mu`, :math:`\chi_{\pm i} = \mu \pm \sqrt{n+\lambda}\, L_{:,i}` with
:math:`\lambda = \alpha^2 (n + \kappa) - n` and weights

.. math::

    W^m_0 = \frac{\lambda}{n+\lambda}, \quad W^c_0 = W^m_0 + 1 - \alpha^2 + \beta, \quad
    W^m_i = W^c_i = \frac{1}{2(n+\lambda)}, \qquad i = \pm 1, \dots, \pm n.

These are FilterPy's ``MerweScaledSigmaPoints`` and Stone Soup's
``gauss2sigma`` (whose ``UnscentedKalmanUpdater`` defaults are
:math:`\alpha = 0.5, \beta = 2, \kappa = 3 - n`).

Defaults :math:`\alpha = 1, \beta = 2, \kappa = 0` (:data:`~wasserstein_est.models.unscented.DEFAULT_PARAMS`):
:math:`\lambda = 0`, so :math:`W^m_0 = 0` and every weight is non-negative for
every :math:`n`; the statistical linearization's error covariance
:math:`\Omega` (:mod:`wasserstein_est.models.nonlinear`) is then PSD.  A negative
:math:`W^c_0` (e.g. small :math:`\alpha` with :math:`\beta < \alpha^2 - 1`)
is allowed but can make :math:`\Omega` indefinite.

The square root :math:`L` is the lower Cholesky factor, as in FilterPy,
Stone Soup and pyest.  Fallback: where Cholesky fails (a singular PSD
covariance), the eigendecomposition factor :math:`U \Lambda_+^{1/2}`
(:func:`~wasserstein_est.linalg.psd_factor`) is used for that matrix only;
it is another square root (:math:`L L^T = P`), so the transformed mean and
covariance agree for linear maps and differ only in higher-order terms.
"""

from __future__ import annotations

import numpy as np

from .._validation import PSD_RTOL, SYMMETRY_RTOL, check_array
from ..linalg import psd_factor, symmetric_part

#: The package's sigma-point parameters unless told otherwise.
DEFAULT_PARAMS = {"alpha": 1.0, "beta": 2.0, "kappa": 0.0}


def check_unscented_params(params, n: int, name: str = "unscented_params") -> tuple[float, float, float]:
    """Validate a dict of sigma-point parameters (missing keys take :data:`~wasserstein_est.models.unscented.DEFAULT_PARAMS`).

    Returns
    -------
    alpha, beta, kappa : float

    Raises
    ------
    ValueError
        On an unknown key, a non-finite value, ``alpha <= 0``, or
        ``n + kappa <= 0`` (the spread :math:`n + \\lambda` must be positive).
    """
    if params is None:
        params = {}
    if not isinstance(params, dict):
        raise ValueError(f"{name} must be a dict with keys alpha, beta, kappa (or None); got {type(params).__name__}")
    unknown = sorted(set(params) - set(DEFAULT_PARAMS))
    if unknown:
        raise ValueError(f"{name} has unknown key(s) {', '.join(map(repr, unknown))}; valid keys: alpha, beta, kappa")
    label = (lambda key: f"{name}[{key!r}]") if name else (lambda key: key)  # noqa: E731
    vals = {}
    for key, default in DEFAULT_PARAMS.items():
        v = params.get(key, default)
        if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not np.isfinite(v):
            raise ValueError(f"{label(key)} must be a finite number; got {v!r}")
        vals[key] = float(v)
    if vals["alpha"] <= 0:
        raise ValueError(f"{label('alpha')} must be positive; got {vals['alpha']:g}")
    if n + vals["kappa"] <= 0:
        raise ValueError(
            f"{label('kappa')} must exceed -n = {-n} (the spread alpha^2 (n + kappa) must be positive); "
            f"got {vals['kappa']:g}"
        )
    return vals["alpha"], vals["beta"], vals["kappa"]


def sigma_weights(n: int, alpha: float, beta: float, kappa: float) -> tuple[np.ndarray, np.ndarray, float]:
    """Mean weights (2n + 1,), covariance weights (2n + 1,) and the spread :math:`n + \\lambda`."""
    c = alpha**2 * (n + kappa)  # n + lambda
    lam = c - n
    wm = np.full(2 * n + 1, 1.0 / (2.0 * c))
    wc = wm.copy()
    wm[0] = lam / c
    wc[0] = wm[0] + 1.0 - alpha**2 + beta
    return wm, wc, c


def sqrt_factor(P: np.ndarray, name: str = "cov") -> np.ndarray:
    """Lower Cholesky factor of each PSD matrix in ``P`` (n, n) or (M, n, n); eigen factor where Cholesky fails.

    Raises
    ------
    ValueError
        Where Cholesky fails and the matrix is indefinite beyond round-off
        (smallest eigenvalue below ``-PSD_RTOL`` times the largest), naming ``name``.
    """
    try:
        return np.linalg.cholesky(P)
    except np.linalg.LinAlgError:
        if P.ndim == 2:
            lam = np.linalg.eigvalsh(P)
            if lam[0] < -PSD_RTOL * np.max(np.abs(lam)):
                raise ValueError(f"{name} must be symmetric positive semi-definite; smallest eigenvalue "
                                 f"{lam[0]:.3g}") from None
            return psd_factor(P)
        return np.stack([sqrt_factor(Pi, f"{name}[{i}]") for i, Pi in enumerate(P)])


def _check_moments(mean, cov) -> tuple[np.ndarray, np.ndarray]:
    """``mean`` (n,) or (M, n) and ``cov`` (n, n) or (M, n, n): real, finite, matching, symmetric."""
    mu = check_array(mean, "mean")
    P = check_array(cov, "cov")
    if mu.ndim not in (1, 2):
        raise ValueError(f"mean must have shape (n,) or (M, n); got {mu.shape}")
    if P.shape != (*mu.shape, mu.shape[-1]):
        want = (*mu.shape, mu.shape[-1])
        raise ValueError(f"cov must have shape {want} to match mean {mu.shape}; got {P.shape}")
    asym = np.max(np.abs(P - np.swapaxes(P, -1, -2)))
    if asym > SYMMETRY_RTOL * np.max(np.abs(P)):
        raise ValueError(f"cov must be symmetric; max |P - P^T| = {asym:.3g} (relative "
                         f"{asym / np.max(np.abs(P)):.3g} > {SYMMETRY_RTOL:g})")
    return mu, P


def sigma_points(mean: np.ndarray, cov: np.ndarray, *, alpha: float = 1.0, beta: float = 2.0, kappa: float = 0.0):
    r"""Sigma points and weights of :math:`\mathcal N(\mu, P)` (see the module docstring).

    Parameters
    ----------
    mean : ndarray (n,) or (M, n)
    cov : ndarray (n, n) or (M, n, n)
    alpha, beta, kappa : float
        Validated by :func:`~wasserstein_est.models.unscented.check_unscented_params`.

    Returns
    -------
    points : ndarray (2n + 1, n) or (M, 2n + 1, n)
        Order :math:`\chi_0, \chi_{+1}, \dots, \chi_{+n}, \chi_{-1}, \dots, \chi_{-n}` (FilterPy's).
    wm, wc : ndarray (2n + 1,)

    Raises
    ------
    ValueError
        If ``mean`` or ``cov`` is not real and finite, their shapes do not
        match, ``cov`` is not symmetric positive semi-definite; if ``alpha``,
        ``beta`` or ``kappa`` is not finite, ``alpha`` is not positive, or
        :math:`n + \kappa \le 0`.
    """
    mean, cov = _check_moments(mean, cov)
    return sigma_points_unchecked(mean, cov, alpha=alpha, beta=beta, kappa=kappa)


def sigma_points_unchecked(mean: np.ndarray, cov: np.ndarray, *, alpha: float = 1.0, beta: float = 2.0,
                           kappa: float = 0.0):
    """:func:`sigma_points` on arrays the caller has validated (a belief's moments): only the parameters
    and the factor are checked."""
    n = mean.shape[-1]
    alpha, beta, kappa = check_unscented_params({"alpha": alpha, "beta": beta, "kappa": kappa}, n, "")
    wm, wc, c = sigma_weights(n, alpha, beta, kappa)
    # row j: column j of the factor of (n + lambda) P
    dirs = np.swapaxes(sqrt_factor(c * cov, f"{c:g} * cov (the spread n + lambda times cov)"), -1, -2)
    if not np.isfinite(dirs.sum()):
        raise ValueError(f"cov is too large for the sigma points: (n + lambda) P = {c:.3g} P overflows float64")
    mu = mean[..., None, :]
    plus = mu + dirs
    _check_resolved(plus - mu, dirs, mean)
    return np.concatenate([mu, plus, mu - dirs], axis=-2), wm, wc


#: The sigma points must carry their spread to this relative accuracy: at |x| = 1e200 a unit spread is
#: below float64's resolution (the points equal the mean; the unscented update returned the prior, 91 %
#: off), and at |x| = 1e12 with a unit spread the posterior variance was 5e-5 off.
RESOLUTION_RTOL = 1e-6


def _check_resolved(stored: np.ndarray, dirs: np.ndarray, mean: np.ndarray) -> None:
    """ValueError when mean + direction, as stored in float64, lost the direction to the mean's rounding."""
    size = np.sqrt(np.sum(dirs * dirs, axis=-1))
    err = np.sqrt(np.sum((stored - dirs) ** 2, axis=-1))
    bad = err > RESOLUTION_RTOL * size
    if np.any(bad):
        worst = float(np.max(err[bad] / size[bad]))
        raise ValueError(
            f"the sigma points cannot resolve the spread: the mean (max |x| = {float(np.max(np.abs(mean))):.3g}) "
            f"is so large that x + sqrt(n + lambda) L e_i loses {worst:.2g} of the spread (relative) to rounding; "
            "express the state about a nearby reference point (subtract it from the mean), or use "
            "linearization='first-order' / method='first-order'"
        )


def unscented_transform(fn, mean: np.ndarray, cov: np.ndarray, *, alpha: float = 1.0, beta: float = 2.0,
                        kappa: float = 0.0, mean_fn=None, residual_fn=None) -> tuple[np.ndarray, np.ndarray]:
    r"""Mean and covariance of ``fn(x)`` for :math:`x \sim \mathcal N(\mu, P)` by the unscented transform.

    .. math:: \bar y = \sum_j W^m_j\, f(\chi_j), \qquad
              P_y = \sum_j W^c_j\, (f(\chi_j) - \bar y)(f(\chi_j) - \bar y)^T.

    Parameters
    ----------
    fn : callable
        Maps an array of points (k, n) to (k, n').
    mean : ndarray (n,)
    cov : ndarray (n, n)
    alpha, beta, kappa : float
        Sigma-point parameters; defaults :data:`~wasserstein_est.models.unscented.DEFAULT_PARAMS`.
    mean_fn : callable, optional
        ``mean_fn(Y, wm)`` for Y (k, n'): the weighted mean, for outputs that are
        not in a vector space (angles); default ``wm @ Y``.
    residual_fn : callable, optional
        ``residual_fn(a, b)``: the difference ``a - b`` (e.g. wrapped angles),
        vectorized: called once with ``a`` (k, n') and ``b`` (n',); default subtraction.
        FilterPy's ``unscented_transform`` takes the same two hooks;
        :meth:`NonlinearMeasurement.weighted_mean` and
        :meth:`NonlinearMeasurement.residual` are such a pair.

    Returns
    -------
    mean : ndarray (n',)
    cov : ndarray (n', n')
    """
    pts, wm, wc = sigma_points_unchecked(mean, cov, alpha=alpha, beta=beta, kappa=kappa)
    out = fn(pts)
    mu = wm @ out if mean_fn is None else mean_fn(out, wm)
    d = out - mu if residual_fn is None else residual_fn(out, mu)
    return mu, symmetric_part((wc[:, None] * d).T @ d)


def unscented_transform_stack(fn, means: np.ndarray, covs: np.ndarray, *, alpha: float = 1.0, beta: float = 2.0,
                              kappa: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    r""":func:`~wasserstein_est.unscented_transform` of each component of a stack, with one call of ``fn`` on all sigma points.

    For means (M, n) and covariances (M, n, n) the :math:`M (2n + 1)` sigma points go to ``fn`` as one
    array (a mixture's prediction calls the dynamics once, not M times); per component

    .. math:: \bar y_i = \sum_j W^m_j\, f(\chi_{ij}), \qquad
              P_{y,i} = \sum_j W^c_j\, (f(\chi_{ij}) - \bar y_i)(f(\chi_{ij}) - \bar y_i)^T.

    Returns
    -------
    means : ndarray (M, n')
    covs : ndarray (M, n', n')
    """
    pts, wm, wc = sigma_points_unchecked(means, covs, alpha=alpha, beta=beta, kappa=kappa)
    M, k, n = pts.shape
    out = fn(pts.reshape(M * k, n))
    out = out.reshape(M, k, out.shape[-1])
    mu = np.einsum("j,mja->ma", wm, out)
    d = out - mu[:, None, :]
    return mu, symmetric_part(np.einsum("mja,mjb->mab", wc[None, :, None] * d, d))
