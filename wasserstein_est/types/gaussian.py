r"""Immutable Gaussian and Gaussian-mixture types.

Arrays are laid out as scikit-learn's ``GaussianMixture`` lays them out:
weights ``(M,)``, means ``(M, n)``, covariances ``(M, n, n)``.  Every
constructor validates its input (see :mod:`wasserstein_est._validation`);
the arrays it keeps are private read-only copies.
"""

from __future__ import annotations

import numpy as np
from scipy.special import logsumexp

from .._validation import as_means, as_square, as_vector, check_array, check_covariance, check_rng, check_weights, freeze
from ..linalg import chol_logdet, cholesky_or_raise, psd_factor

LOG_2PI = np.log(2.0 * np.pi)


class Frozen:
    __slots__ = ()

    def __setattr__(self, key, value):
        raise AttributeError(f"{type(self).__name__} is immutable; build a new one instead")


def gaussian_logpdf(x: np.ndarray, means: np.ndarray, covs: np.ndarray, name: str) -> np.ndarray:
    """log N(x_k; means_i, covs_i) for x (N, n), means (M, n), covs (M, n, n) -> (N, M)."""
    L = cholesky_or_raise(covs, name, indexed=means.shape[0] > 1)  # (M, n, n)
    diff = x[:, None, :] - means[None, :, :]  # (N, M, n)
    # Solve L_i z = diff_{k,i} for all k, i at once: (M, n, n) against (M, n, N).
    z = np.linalg.solve(L, np.transpose(diff, (1, 2, 0)))  # (M, n, N)
    maha = np.sum(z**2, axis=1).T  # (N, M)
    n = means.shape[1]
    return -0.5 * (maha + chol_logdet(L)[None, :] + n * LOG_2PI)


def _as_points(x, n: int) -> tuple[np.ndarray, bool]:
    arr = check_array(x, "x")
    single = arr.ndim == 1
    arr = np.atleast_2d(arr)
    if arr.ndim != 2 or arr.shape[1] != n:
        raise ValueError(f"x must have shape ({n},) or (N, {n}); got {np.shape(x)}")
    return arr, single


class Gaussian(Frozen):
    r"""A multivariate Gaussian :math:`\mathcal N(x, P)`.

    Parameters
    ----------
    mean : array-like (n,)
        Or a column (n, 1); a scalar for n = 1.
    cov : array-like (n, n)
        Symmetric positive semi-definite (singular allowed); a scalar for n = 1.
    symmetrize : bool, default False
        Opt-in repair: use :math:`(P + P^T)/2`; warns when that changes more
        than round-off.

    Raises
    ------
    ValueError
        On non-finite values, mismatched shapes, or a covariance that is not
        symmetric PSD.
    """

    __slots__ = ("_mean", "_cov")

    def __init__(self, mean, cov, *, symmetrize: bool = False):
        m = as_vector(mean, "mean")
        P = as_square(cov, "cov", dim=m.shape[0], match="mean", kind="state", symmetrize=symmetrize)
        object.__setattr__(self, "_mean", freeze(m))
        object.__setattr__(self, "_cov", freeze(P))

    @classmethod
    def _trusted(cls, mean: np.ndarray, cov: np.ndarray) -> "Gaussian":
        """Wrap arrays freshly computed by this library from validated input (finite-checked only, not copied)."""
        if not (np.isfinite(mean).all() and np.isfinite(cov).all()):
            raise FloatingPointError("a computed Gaussian is not finite; this is a bug, please report it")
        obj = object.__new__(cls)
        object.__setattr__(obj, "_mean", freeze(np.asarray(mean, dtype=float)))
        object.__setattr__(obj, "_cov", freeze(np.asarray(cov, dtype=float)))
        return obj

    @classmethod
    def _wrap(cls, mean: np.ndarray, cov: np.ndarray) -> "Gaussian":
        """Wrap float64 arrays that this library computed and has already checked finite (no check, no copy)."""
        obj = object.__new__(cls)
        mean.setflags(write=False)
        cov.setflags(write=False)
        object.__setattr__(obj, "_mean", mean)
        object.__setattr__(obj, "_cov", cov)
        return obj

    @property
    def mean(self) -> np.ndarray:
        """Mean, shape (n,)."""
        return self._mean

    @property
    def cov(self) -> np.ndarray:
        """Covariance, shape (n, n)."""
        return self._cov

    @property
    def dim(self) -> int:
        """State dimension n."""
        return self._mean.shape[0]

    def logpdf(self, x) -> np.ndarray | float:
        """Log density at ``x`` of shape (n,) or (N, n); needs a positive-definite covariance."""
        pts, single = _as_points(x, self.dim)
        out = gaussian_logpdf(pts, self._mean[None], self._cov[None], "cov")[:, 0]
        return float(out[0]) if single else out

    def sample(self, n_samples: int, rng=None) -> np.ndarray:
        """Draw ``n_samples`` points, shape (n_samples, n); works for singular covariances."""
        gen = check_rng(rng)
        n_samples = check_n_samples(n_samples)
        z = gen.standard_normal((n_samples, self.dim))
        return self._mean + z @ psd_factor(self._cov).T

    def __repr__(self) -> str:
        return f"Gaussian(mean={self._mean!r}, cov={self._cov!r})"


def check_n_samples(n_samples) -> int:
    if isinstance(n_samples, bool) or not isinstance(n_samples, (int, np.integer)) or n_samples < 1:
        raise ValueError(f"n_samples must be a positive integer; got {n_samples!r}")
    return int(n_samples)


class GaussianMixture(Frozen):
    r"""A Gaussian mixture :math:`\sum_i \lambda_i \mathcal N(x_i, P_i)` (the paper's eq. (MoG1)).

    Parameters
    ----------
    weights : array-like (M,)
        Non-negative, summing to one within 1e-8.
    means : array-like (M, n)
        Or stacked columns (M, n, 1).
    covs : array-like (M, n, n)
        Each symmetric PSD.
    renormalize : bool, default False
        Opt-in repair: divide the weights by their sum (warns if the sum was
        off by more than 1e-8).
    symmetrize : bool, default False
        Opt-in repair: symmetrize each covariance.

    Raises
    ------
    ValueError
        On non-finite values, mismatched shapes, negative weights or weights
        not summing to one, or a covariance that is not symmetric PSD.
    """

    __slots__ = ("_weights", "_means", "_covs")

    def __init__(self, weights, means, covs, *, renormalize: bool = False, symmetrize: bool = False):
        mu = as_means(means, "means")
        M, n = mu.shape
        if M == 0:
            raise ValueError("means must have at least one component; got shape (0, n)")
        w = check_weights(weights, "weights", size=M, renormalize=renormalize)
        P = check_covariance(covs, "covs", dim=n, symmetrize=symmetrize)
        if P.shape != (M, n, n):
            raise ValueError(f"covs must have shape ({M}, {n}, {n}) to match means; got {P.shape}")
        for key, val in (("_weights", w), ("_means", mu), ("_covs", P)):
            object.__setattr__(self, key, freeze(val))

    @classmethod
    def _trusted(cls, weights: np.ndarray, means: np.ndarray, covs: np.ndarray) -> "GaussianMixture":
        """Wrap arrays freshly computed by this library from validated input (finite-checked only, not copied)."""
        if not (np.isfinite(weights).all() and np.isfinite(means).all() and np.isfinite(covs).all()):
            raise FloatingPointError("a computed mixture is not finite; this is a bug, please report it")
        obj = object.__new__(cls)
        for key, val in (("_weights", weights), ("_means", means), ("_covs", covs)):
            object.__setattr__(obj, key, freeze(np.asarray(val, dtype=float)))
        return obj

    @classmethod
    def _wrap(cls, weights: np.ndarray, means: np.ndarray, covs: np.ndarray) -> "GaussianMixture":
        """Wrap float64 arrays that this library computed and has already checked finite (no check, no copy)."""
        obj = object.__new__(cls)
        for key, val in (("_weights", weights), ("_means", means), ("_covs", covs)):
            object.__setattr__(obj, key, freeze(val))
        return obj

    @classmethod
    def from_sklearn(cls, gmm) -> "GaussianMixture":
        """Build from a fitted ``sklearn.mixture.GaussianMixture`` (any ``covariance_type``).

        Raises
        ------
        ValueError
            If ``gmm`` is not fitted or has an unknown covariance type.
        """
        if not hasattr(gmm, "means_"):
            raise ValueError("gmm must be a fitted sklearn.mixture.GaussianMixture (call .fit first)")
        means = np.asarray(gmm.means_, dtype=float)
        M, n = means.shape
        kind = gmm.covariance_type
        c = np.asarray(gmm.covariances_, dtype=float)
        if kind == "full":
            covs = c
        elif kind == "tied":
            covs = np.broadcast_to(c, (M, n, n))
        elif kind == "diag":
            covs = c[:, :, None] * np.eye(n)
        elif kind == "spherical":
            covs = c[:, None, None] * np.eye(n)
        else:
            raise ValueError(f"gmm.covariance_type must be full, tied, diag or spherical; got {kind!r}")
        # scikit-learn's weights sum to one up to float round-off, inside our tolerance.
        return cls(gmm.weights_, means, covs)

    @property
    def weights(self) -> np.ndarray:
        """Weights, shape (M,)."""
        return self._weights

    @property
    def means(self) -> np.ndarray:
        """Component means, shape (M, n)."""
        return self._means

    @property
    def covs(self) -> np.ndarray:
        """Component covariances, shape (M, n, n)."""
        return self._covs

    @property
    def n_components(self) -> int:
        """Number of components M."""
        return self._weights.shape[0]

    @property
    def dim(self) -> int:
        """State dimension n."""
        return self._means.shape[1]

    def component(self, i: int) -> Gaussian:
        """Component ``i`` as a :class:`Gaussian`."""
        return Gaussian._trusted(self._means[i], self._covs[i])

    @property
    def mean(self) -> np.ndarray:
        r"""Mixture mean :math:`\bar x = \sum_i \lambda_i x_i`, shape (n,)."""
        return self._weights @ self._means

    @property
    def cov(self) -> np.ndarray:
        r"""Moment-matched covariance :math:`\sum_i \lambda_i (P_i + (x_i - \bar x)(x_i - \bar x)^T)`."""
        d = self._means - self.mean
        return np.einsum("i,ijk->jk", self._weights, self._covs) + (self._weights[:, None] * d).T @ d

    def sample(self, n_samples: int, rng=None) -> np.ndarray:
        """Draw ``n_samples`` points, shape (n_samples, n); singular covariances are fine."""
        return self._sample_labelled(check_n_samples(n_samples), check_rng(rng))[0]

    def _sample_labelled(self, n_samples: int, gen: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`sample` (the same draws) with each point's component index, shape (n_samples,)."""
        labels = gen.choice(self.n_components, size=n_samples, p=self._weights)
        z = gen.standard_normal((n_samples, self.dim))
        L = psd_factor(self._covs)  # (M, n, n)
        return self._means[labels] + np.einsum("kij,kj->ki", L[labels], z), labels

    def component_logpdf(self, x) -> np.ndarray:
        """Per-component log densities, shape (N, M) for x of shape (N, n)."""
        pts, _ = _as_points(x, self.dim)
        return gaussian_logpdf(pts, self._means, self._covs, "covs")

    def logpdf(self, x) -> np.ndarray | float:
        r"""Log density :math:`\log \sum_i \lambda_i \mathcal N(x; x_i, P_i)` via ``logsumexp``.

        Needs positive-definite component covariances; ``x`` of shape (n,) or (N, n).
        """
        pts, single = _as_points(x, self.dim)
        with np.errstate(divide="ignore"):
            logw = np.log(self._weights)
        out = logsumexp(gaussian_logpdf(pts, self._means, self._covs, "covs") + logw, axis=1)
        return float(out[0]) if single else out

    def __repr__(self) -> str:
        return f"GaussianMixture(n_components={self.n_components}, dim={self.dim})"
