r"""Mixture-to-mixture 2-Wasserstein distance (Chen, Georgiou and Tannenbaum; Delon and Desolneux).

Restricting couplings to Gaussian mixtures turns W2 between two mixtures into
a discrete optimal-transport problem between their components, with the
squared Bures-Wasserstein distances as costs:

.. math::

    MW_2^2(a, b) = \min_{\pi \ge 0} \sum_{ik} \pi_{ik}\, W_2^2(a_i, b_k)
    \quad \text{s.t.} \quad \sum_k \pi_{ik} = \lambda^a_i,\; \sum_i \pi_{ik} = \lambda^b_k.

:math:`MW_2` is a metric on mixtures, zero for identical mixtures, equal to
:func:`~wasserstein_est.w2_gaussian` for single Gaussians, and an
upper bound of the true :math:`W_2` (every component coupling is a coupling).

Two solvers of the transport LP (Delon and Desolneux 2020, their equation 4.3):

- ``method="emd"`` (default): POT's network simplex ``ot.emd2`` on the cost
  matrix, memory O(M_a M_b), exact to round-off; POT's ``gmm_ot_loss``
  solves the same problem.
- ``method="lp"``: the formulation as a DPP cvxpy program (costs and
  marginals as parameters), built once per shape and solved by Clarabel.
  Its compiled form grows as :math:`(M_a M_b)^2`, so it is refused above
  :data:`~wasserstein_est.programs.mixture_w2.LP_MAX_PAIRS` component pairs.

The costs are computed on data scaled by one power of two
(:func:`~wasserstein_est.objectives.wasserstein.bures_w2_scaled`) and the LP is solved
on the scaled costs, so the distance does not depend on the units and
covariances up to 1e308 give finite costs.
"""

from __future__ import annotations

import numpy as np

from ..types.gaussian import GaussianMixture
from ..errors import SolverFailedError
from ..objectives.wasserstein import bures_w2_scaled, bures_w2_squared
from .transport_lp import LP_MAX_PAIRS, solve_transport_lp



METHODS = ("emd", "lp")


def component_costs_w2(a: GaussianMixture, b: GaussianMixture) -> np.ndarray:
    """Squared Bures-Wasserstein distances between all pairs of components, shape (M_a, M_b)."""
    return bures_w2_squared(a.means[:, None], a.covs[:, None], b.means[None], b.covs[None])


def _scaled_costs(a: GaussianMixture, b: GaussianMixture) -> tuple[np.ndarray, float]:
    """Pairwise costs of the data divided by one power of two s, and s (costs = s^2 * returned)."""
    return bures_w2_scaled(a.means[:, None], a.covs[:, None], b.means[None], b.covs[None])


def _solve_emd(D: np.ndarray, wa: np.ndarray, wb: np.ndarray) -> np.ndarray:
    import ot  # POT, loaded on first use

    # float64 weights summing to one within 1e-8: the network simplex wants equal masses
    plan, log = ot.emd(wa / wa.sum(), wb / wb.sum(), np.ascontiguousarray(D), numItermax=max(100_000, 50 * D.size),
                       log=True, check_marginals=False, center_dual=False)
    if log.get("warning") is not None:
        raise SolverFailedError(f"transport LP: POT's network simplex stopped: {log['warning']}", "emd_" + str(
            log.get("result_code")))
    return np.asarray(plan, dtype=float)


def w2_mixture(a: GaussianMixture, b: GaussianMixture, *, method: str = "emd", solver: str = "CLARABEL",
               return_plan: bool = False):
    r"""Mixture-Wasserstein distance :math:`MW_2(a, b)` (not squared) between two Gaussian mixtures.

    .. math:: MW_2^2(a, b) = \min_{\pi \in \Pi(\lambda^a, \lambda^b)} \sum_{ik} \pi_{ik} W_2^2(a_i, b_k)

    Parameters
    ----------
    a, b : GaussianMixture
        Of the same dimension.
    method : {"emd", "lp"}
        ``"emd"`` (default): POT's network simplex, O(M_a M_b) memory, about
        O((M_a + M_b) M_a M_b log) time; 1000 x 1000 components take seconds.
        ``"lp"``: the cvxpy transport LP, for at most :data:`~wasserstein_est.programs.mixture_w2.LP_MAX_PAIRS` pairs.
    solver : str
        cvxpy solver for ``method="lp"`` (Clarabel by default).
    return_plan : bool
        Also return the optimal component coupling (M_a, M_b).

    Returns
    -------
    float
        :math:`MW_2(a, b)`.
    plan : ndarray (M_a, M_b)
        Only with ``return_plan=True``: the optimal coupling :math:`\pi`
        (rows sum to :math:`\lambda^a`, columns to :math:`\lambda^b`).

    Raises
    ------
    ValueError
        If the arguments are not mixtures of the same dimension, ``method`` is
        unknown, or ``method="lp"`` exceeds :data:`~wasserstein_est.programs.mixture_w2.LP_MAX_PAIRS`.
    SolverFailedError
        If the LP solver does not return an optimal solution (for Clarabel:
        neither at tolerances 1e-11 nor at its defaults).

    Examples
    --------
    Moving one of two equal-weight unit components by 2 costs :math:`\sqrt{0.5 \cdot 2^2}`:

    >>> import wasserstein_est as we
    >>> a = we.GaussianMixture([0.5, 0.5], [[-1.0], [1.0]], [[[1.0]], [[1.0]]])
    >>> b = we.GaussianMixture([0.5, 0.5], [[-1.0], [3.0]], [[[1.0]], [[1.0]]])
    >>> dist, plan = we.w2_mixture(a, b, return_plan=True)
    >>> round(dist, 12), plan.tolist()
    (1.414213562373, [[0.5, 0.0], [0.0, 0.5]])
    """
    for name, g in (("a", a), ("b", b)):
        if not isinstance(g, GaussianMixture):
            raise ValueError(f"{name} must be a GaussianMixture; got {type(g).__name__}")
    if a.dim != b.dim:
        raise ValueError(f"a and b must have the same dimension; got {a.dim} and {b.dim}")
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}; got {method!r}")
    D, s = _scaled_costs(a, b)
    if a.n_components == 1 or b.n_components == 1:  # the only coupling is the product one
        plan = np.outer(a.weights, b.weights)
    elif method == "emd":
        plan = _solve_emd(D, a.weights, b.weights)
    else:
        # the LP sees costs of order one (a power-of-two rescaling, exact), whatever the units
        top = float(np.max(D))
        unit = 1.0 if top == 0.0 else float(np.ldexp(1.0, int(np.frexp(top)[1])))
        if D.size > LP_MAX_PAIRS:
            raise ValueError(
                f"method='lp' is limited to M_a * M_b <= {LP_MAX_PAIRS} component pairs (its cvxpy form grows as "
                f"(M_a M_b)^2); got {D.shape[0]} x {D.shape[1]}: use method='emd'"
            )
        plan = solve_transport_lp(D / unit, a.weights, b.weights, solver, what="transport LP")
    cost = float(np.sum(plan * D))
    dist = float(s * np.sqrt(max(cost, 0.0)))
    return (dist, plan) if return_plan else dist
