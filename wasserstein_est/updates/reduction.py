r"""Gaussian-mixture reduction: pruning, then moment-preserving merging by Runnalls' criterion.

Merging components :math:`i, j` into one with the same weight, mean and covariance,

.. math::

    \lambda = \lambda_i + \lambda_j, \quad \mu = (\lambda_i\mu_i + \lambda_j\mu_j)/\lambda, \quad
    P = \frac{\lambda_i P_i + \lambda_j P_j}{\lambda} + \frac{\lambda_i\lambda_j}{\lambda^2}(\mu_i-\mu_j)(\mu_i-\mu_j)^T,

costs at most (Runnalls 2007, an upper bound on the KL divergence it causes)

.. math:: B_{ij} = \tfrac12\left[\lambda\log\det P - \lambda_i\log\det P_i - \lambda_j\log\det P_j\right];

the cheapest pair is merged until at most ``max_components`` remain.  The
reduction's cost is reported as the mixture-Wasserstein distance between the
mixture before and after (:func:`~wasserstein_est.w2_mixture`).

References
----------
A. R. Runnalls, "Kullback-Leibler approach to Gaussian mixture reduction",
IEEE Trans. Aerospace and Electronic Systems 43(3), 2007.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..types.gaussian import GaussianMixture
from ..linalg import symmetric_part
from ..errors import SolverFailedError
from ..objectives.wasserstein import power_of_two_scale


@dataclass(frozen=True)
class ReductionResult:
    mixture: GaussianMixture  #: the reduced mixture
    w2_cost: float | None  #: MW2(original, reduced); None when not computed
    n_pruned: int  #: components dropped for weight below the threshold
    n_merged: int  #: merges performed
    cost_status: str = "optimal"  #: status of the MW2 cost's LP ("not computed" or the solver's failure status)


def _merge(wi, mui, Pi, wj, muj, Pj):
    """Moment-preserving merges of component i with each j (batched over j): weights, means, covariances."""
    wij = wi + wj
    m = (wi * mui + wj[:, None] * muj) / wij[:, None]
    d = mui - muj
    C = (wi * Pi + wj[:, None, None] * Pj) / wij[:, None, None] + (
        (wi * wj / wij**2)[:, None, None] * d[:, :, None] * d[:, None, :]
    )
    return wij, m, symmetric_part(C)


def _logdet(C: np.ndarray) -> np.ndarray:
    """log det of a stack of symmetric positive-definite matrices; closed form for 1 x 1 and 2 x 2 blocks.

    The closed form is ~5x faster than LAPACK's LU for the millions of 2 x 2 pair
    covariances of a large reduction, and agrees with ``slogdet`` to round-off.
    """
    n = C.shape[-1]
    if n == 1:
        return np.log(C[..., 0, 0])
    if n == 2:
        return np.log(C[..., 0, 0] * C[..., 1, 1] - C[..., 0, 1] * C[..., 1, 0])
    return np.linalg.slogdet(C)[1]


def _merge_costs(a: int, others: np.ndarray, w, mu, P, logdet) -> np.ndarray:
    """Runnalls costs of merging a with each j in ``others``.

    The terms are summed in the order of the pair (i < j), as the plain loop over
    ``triu_indices`` sums them.
    """
    wij, _, C = _merge(w[a], mu[a], P[a], w[others], mu[others], P[others])
    ld = _logdet(C)
    a_first = 0.5 * (wij * ld - w[a] * logdet[a] - w[others] * logdet[others])
    a_second = 0.5 * (wij * ld - w[others] * logdet[others] - w[a] * logdet[a])
    return np.where(others > a, a_first, a_second)


def _all_pair_costs(w, mu, P, logdet, chunk: int = 200_000) -> np.ndarray:
    """The upper triangle B[i, j] (i < j) of all Runnalls costs, in chunks of pairs; inf elsewhere."""
    M = w.shape[0]
    B = np.full((M, M), np.inf)
    i_all, j_all = np.triu_indices(M, 1)
    for start in range(0, i_all.size, chunk):
        i, j = i_all[start : start + chunk], j_all[start : start + chunk]
        wi, wj = w[i], w[j]
        wij = wi + wj
        d = mu[i] - mu[j]
        if P.shape[-1] == 2:  # entry by entry, the same operations as below without (K, 2, 2) temporaries
            f = wi * wj / wij**2
            c = {}
            for r, q in ((0, 0), (1, 1), (0, 1), (1, 0)):
                c[r, q] = (wi * P[i, r, q] + wj * P[j, r, q]) / wij + (f * d[:, r]) * d[:, q]
            s01 = 0.5 * (c[0, 1] + c[1, 0])
            s00, s11 = 0.5 * (c[0, 0] + c[0, 0]), 0.5 * (c[1, 1] + c[1, 1])
            B[i, j] = 0.5 * (wij * np.log(s00 * s11 - s01 * s01) - wi * logdet[i] - wj * logdet[j])
            continue
        C = (wi[:, None, None] * P[i] + wj[:, None, None] * P[j]) / wij[:, None, None] + (
            (wi * wj / wij**2)[:, None, None] * d[:, :, None] * d[:, None, :]
        )
        C = symmetric_part(C)
        B[i, j] = 0.5 * (wij * _logdet(C) - wi * logdet[i] - wj * logdet[j])
    return B


class _PairCosts:
    """Runnalls costs of all active pairs i < j, cached; a merge recomputes only the merged row and column.

    ``B[i, j]`` (i < j) holds the cost, inf elsewhere; ``rowmin[i]`` and
    ``rowarg[i]`` the first minimum of row i.  The cheapest pair is the first
    minimum in row-major order, the pair the plain O(M^3) loop over
    ``triu_indices`` picks, so ties break the same way.
    """

    def __init__(self, w, mu, P, logdet):
        M = w.shape[0]
        self.B = _all_pair_costs(w, mu, P, logdet)
        self.rowarg = np.argmin(self.B, axis=1)
        self.rowmin = self.B[np.arange(M), self.rowarg]

    def _refresh(self, i: int) -> None:
        self.rowarg[i] = int(np.argmin(self.B[i]))
        self.rowmin[i] = self.B[i, self.rowarg[i]]

    def cheapest(self) -> tuple[int, int]:
        a = int(np.argmin(self.rowmin))
        return a, int(self.rowarg[a])

    def merged(self, a: int, b: int, active: np.ndarray, w, mu, P, logdet) -> None:
        """Update after component b was merged into a (w, mu, P, logdet already updated; b inactive)."""
        B = self.B
        B[b, :] = np.inf
        B[:, b] = np.inf
        self.rowmin[b] = np.inf
        idx = np.flatnonzero(active)
        idx = idx[idx != a]
        costs = _merge_costs(a, idx, w, mu, P, logdet) if idx.size else np.zeros(0)
        before, after = idx[idx < a], idx[idx > a]
        B[a, :] = np.inf
        B[a, after] = costs[idx > a]
        self._refresh(a)
        if before.size:
            new = costs[idx < a]
            B[before, a] = new
            arg, low = self.rowarg[before], self.rowmin[before]
            lost = (arg == a) | (arg == b)  # the row's minimum changed or went away: rescan it
            better = ~lost & ((new < low) | ((new == low) & (a < arg)))
            self.rowmin[before[better]], self.rowarg[before[better]] = new[better], a
            for i in before[lost]:
                self._refresh(i)
        mid = idx[(idx > a) & (idx < b)]
        for i in mid[self.rowarg[mid] == b]:
            self._refresh(i)


#: Covariances whose largest entry lies in this range are reduced as they are; others are divided by a
#: power of two t^2 of their size first (exact; the merges are homogeneous and Runnalls' cost does not
#: change), so that 2 x 2 determinants neither overflow (1e308) nor underflow.
_BENIGN = (1e-100, 1e100)


def _unit_of(covs: np.ndarray) -> float:
    """1, or a power of two t with covs / t^2 of order one when the covariances are outside :data:`_BENIGN`."""
    top = float(np.max(np.abs(covs)))
    if _BENIGN[0] <= top <= _BENIGN[1]:
        return 1.0
    return power_of_two_scale(np.sqrt(top))


def _merge_down(w, mu, P, logdet, max_components: int):
    """Merge the cheapest pair (Runnalls' cost) until at most ``max_components`` remain (arrays updated in place)."""
    n_merged = 0
    n_active = w.shape[0]
    if n_active <= max_components:
        return w, mu, P, 0
    active = np.ones(n_active, dtype=bool)
    costs = _PairCosts(w, mu, P, logdet)
    while n_active > max_components:
        a, b = costs.cheapest()
        wab, mab, Pab = _merge(w[a], mu[a], P[a], w[b : b + 1], mu[b : b + 1], P[b : b + 1])
        w[a], mu[a], P[a] = wab[0], mab[0], Pab[0]
        logdet[a] = _logdet(Pab[0])
        active[b] = False
        costs.merged(a, b, active, w, mu, P, logdet)
        n_active -= 1
        n_merged += 1
    return w[active], mu[active], P[active], n_merged


def _check_reduce_args(mixture, max_components, prune_below) -> float:
    if not isinstance(mixture, GaussianMixture):
        raise ValueError(
            f"mixture must be a GaussianMixture; got {type(mixture).__name__} "
            "(wrap a Gaussian g as GaussianMixture([1.0], g.mean[None], g.cov[None]))"
        )
    if isinstance(max_components, bool) or not isinstance(max_components, (int, np.integer)) or max_components < 1:
        raise ValueError(f"max_components must be a positive integer; got {max_components!r}")
    if isinstance(prune_below, bool) or not isinstance(prune_below, (int, float, np.integer, np.floating)):
        raise ValueError(f"prune_below must be a number in [0, 1); got {type(prune_below).__name__} {prune_below!r}")
    if not (0.0 <= prune_below < 1.0):
        raise ValueError(f"prune_below must be in [0, 1); got {prune_below!r}")
    return float(prune_below)


def reduce_mixture(mixture: GaussianMixture, max_components: int, *, prune_below: float = 0.0,
                   cost_metric: bool = True) -> ReductionResult:
    """Prune components with weight below ``prune_below``, then merge by Runnalls' criterion.

    Components of weight exactly zero are always dropped (they carry no mass
    and their merges are 0/0), and counted in ``n_pruned`` with those below
    ``prune_below``.  Pruning renormalizes the remaining weights.  Needs
    positive-definite component covariances.

    Complexity: the pair costs are computed once (O(M^2 n^3) time, O(M^2)
    memory) and a merge recomputes only the merged component's row and
    column, so reducing M components costs O(M^2 n^3) in all instead of
    O(M^3 n^3) for the plain loop (M = 1000 to 10: 37 s -> about 2 s; 2000
    to 10 in under 10 s on a shared 2-core machine).

    Parameters
    ----------
    mixture : GaussianMixture
        M components with positive-definite covariances.
    max_components : int
        At most this many components are kept (positive).
    prune_below : float, default 0
        Components with weight below it are dropped first; in [0, 1).
    cost_metric : bool, default True
        Also compute ``w2_cost``, the mixture-W2 distance between the input
        and the result (:func:`~wasserstein_est.w2_mixture`).

    Returns
    -------
    ReductionResult
        ``mixture`` (the reduced mixture, moments of merged pairs preserved),
        ``w2_cost``, ``n_pruned``, ``n_merged`` and ``cost_status``.

    Raises
    ------
    ValueError
        If ``mixture`` is not a GaussianMixture, on a non-positive
        ``max_components``, a ``prune_below`` that is not a number in [0, 1)
        or would remove every component, or a singular covariance.

    Examples
    --------
    Two pairs of close components merge into one component each, keeping each
    pair's mean:

    >>> import wasserstein_est as we
    >>> mix = we.GaussianMixture([0.25] * 4, [[-1.0], [-0.9], [1.0], [1.1]], [[[0.1]]] * 4)
    >>> red = we.reduce_mixture(mix, 2)
    >>> red.mixture.means.ravel().round(6).tolist(), red.n_merged
    ([-0.95, 1.05], 2)
    """
    prune_below = _check_reduce_args(mixture, max_components, prune_below)
    keep = (mixture.weights >= prune_below) & (mixture.weights > 0)
    if not np.any(keep):
        raise ValueError(f"prune_below={prune_below} removes every component (largest weight {mixture.weights.max():.3g})")
    w = mixture.weights[keep] / mixture.weights[keep].sum()
    t = _unit_of(mixture.covs[keep])
    mu, P = mixture.means[keep] / t, mixture.covs[keep] / t / t  # exact: t is a power of two
    sign, _ = np.linalg.slogdet(P)
    if np.any(sign <= 0):
        raise ValueError("reduce_mixture needs positive-definite covariances; a component covariance is singular")
    logdet = _logdet(P)
    with np.errstate(over="ignore", invalid="ignore"):  # a merge beyond float64 is reported below
        w, mu, P, n_merged = _merge_down(w, mu, P, logdet, max_components)
        mu, P = mu * t, P * t * t
    if not (np.all(np.isfinite(mu)) and np.all(np.isfinite(P))):
        raise ValueError(
            "reduce_mixture: a merged component's covariance is beyond float64 (the merge adds the spread of the "
            f"means, here up to {float(np.ptp(mixture.means, axis=0).max()):.3g} apart, squared); rescale the units or "
            "keep more components"
        )
    reduced = GaussianMixture._trusted(w / w.sum(), mu, P)
    status = "optimal"
    if n_merged == 0 and np.all(keep):
        cost = 0.0  # nothing changed
    elif not cost_metric:
        cost, status = None, "not computed"
    else:
        try:
            from ..programs.mixture_w2 import w2_mixture  # loaded on first use

            cost = w2_mixture(mixture, reduced)
        except SolverFailedError as exc:  # the reduction stands; only its cost is unknown
            cost, status = None, exc.status
    return ReductionResult(reduced, cost, int(np.sum(~keep)), n_merged, status)
