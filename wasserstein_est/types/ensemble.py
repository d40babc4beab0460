r"""An ensemble belief: N members :math:`x_j` with importance weights :math:`w_j`.

The empirical measure :math:`\sum_j w_j \delta_{x_j}` is what the ensemble
filters carry (:mod:`wasserstein_est.updates.ensemble`).  Its moments are

.. math::

    \bar x = \sum_j w_j x_j, \qquad
    P = \frac{1}{1 - \sum_j w_j^2} \sum_j w_j (x_j - \bar x)(x_j - \bar x)^T,

the reliability-weighted unbiased covariance, which for uniform weights is the
sample covariance :math:`A^T A / (N - 1)` of the anomalies :math:`A`.  The
effective sample size is :math:`N_{\mathrm{eff}} = 1 / \sum_j w_j^2`.
"""

from __future__ import annotations

import numpy as np

from .._validation import check_array, check_weights, freeze
from .gaussian import Frozen


class Ensemble(Frozen):
    r"""N weighted members :math:`\sum_j w_j \delta_{x_j}` (see the module docstring).

    Parameters
    ----------
    members : array-like (N, n)
        Finite; at least two members.
    weights : array-like (N,), optional
        Non-negative, summing to one within 1e-8.  Default: uniform
        :math:`1/N`.

    Raises
    ------
    ValueError
        On fewer than two members, non-finite members, or weights that are
        negative, of the wrong length or do not sum to one.

    Examples
    --------
    >>> import numpy as np, wasserstein_est as we
    >>> ens = we.Ensemble([[0.0, 1.0], [2.0, 1.0], [4.0, 4.0]])
    >>> ens.mean.tolist(), ens.effective_size
    ([2.0, 2.0], 3.0)
    >>> ens.cov.round(12).tolist()   # sample covariance, divisor N - 1
    [[4.0, 3.0], [3.0, 3.0]]
    """

    __slots__ = ("_X", "_w", "_uniform")

    def __init__(self, members, weights=None):
        X = check_array(members, "members")
        if X.ndim != 2:
            raise ValueError(f"members must be a 2-D array of shape (N, n): one row per member, one column per "
                             f"state variable; got shape {X.shape}")
        if X.shape[0] < 2:
            raise ValueError(f"members must hold at least two members (rows); got shape {X.shape}")
        if weights is None:
            w, uniform = np.full(X.shape[0], 1.0 / X.shape[0]), True
        else:
            w = check_weights(weights, "weights", size=X.shape[0])
            uniform = bool(np.all(w == w[0]))
        for key, val in (("_X", freeze(X)), ("_w", freeze(w)), ("_uniform", uniform)):
            object.__setattr__(self, key, val)

    @classmethod
    def _wrap(cls, members: np.ndarray, weights: np.ndarray | None = None) -> "Ensemble":
        """Wrap arrays this library computed (finite-checked here, not copied)."""
        if not np.all(np.isfinite(members)):
            raise FloatingPointError("the ensemble's members are not finite (the dynamics or the update "
                                     "overflowed float64)")
        obj = object.__new__(cls)
        N = members.shape[0]
        uniform = weights is None
        w = np.full(N, 1.0 / N) if uniform else weights
        object.__setattr__(obj, "_X", freeze(np.asarray(members, dtype=float)))
        object.__setattr__(obj, "_w", freeze(np.asarray(w, dtype=float)))
        object.__setattr__(obj, "_uniform", uniform or bool(np.all(w == w[0])))
        return obj

    @property
    def members(self) -> np.ndarray:
        """Members, shape (N, n), read-only."""
        return self._X

    @property
    def weights(self) -> np.ndarray:
        """Importance weights, shape (N,), summing to one."""
        return self._w

    @property
    def uniform(self) -> bool:
        """Whether all weights are equal (an unweighted ensemble)."""
        return self._uniform

    @property
    def size(self) -> int:
        """Number of members N."""
        return self._X.shape[0]

    @property
    def dim(self) -> int:
        """State dimension n."""
        return self._X.shape[1]

    @property
    def mean(self) -> np.ndarray:
        r"""Weighted mean :math:`\sum_j w_j x_j`, shape (n,)."""
        return self._w @ self._X

    @property
    def anomalies(self) -> np.ndarray:
        r"""Members minus the weighted mean, :math:`x_j - \bar x`, shape (N, n)."""
        return self._X - self.mean

    @property
    def cov(self) -> np.ndarray:
        """Reliability-weighted unbiased covariance (the module docstring), shape (n, n)."""
        A = self.anomalies
        w = self._w
        denom = 1.0 - float(w @ w)
        if denom <= 0.0:  # all weight on one member: no spread
            return np.zeros((self.dim, self.dim))
        return (A.T * w) @ A / denom

    @property
    def effective_size(self) -> float:
        r"""Effective sample size :math:`1 / \sum_j w_j^2`, between 1 and N."""
        return float(1.0 / (self._w @ self._w))

    def __repr__(self) -> str:
        kind = "uniform" if self._uniform else f"N_eff={self.effective_size:.3g}"
        return f"Ensemble(N={self.size}, n={self.dim}, {kind})"
