r"""The discrete optimal-transport linear program as a DPP cvxpy program (Clarabel).

.. math::

    \min_{\pi \ge 0} \sum_{ik} D_{ik}\, \pi_{ik}
    \quad \text{s.t.} \quad \pi \mathbf 1 = w^a, \quad \pi^T \mathbf 1 = w^b .

Built once per shape (costs and marginals are parameters) and solved with tight
Clarabel tolerances; used by :func:`~wasserstein_est.w2_mixture`
(``method="lp"``, components as atoms) and by the ETPF (``method="cvxpy"``, members as
atoms), where POT's network simplex is the default solver of the same problem.
"""

from __future__ import annotations

import warnings
from functools import lru_cache

import numpy as np

from ..errors import SolverFailedError

#: Largest number of atom pairs (a plan's size): cvxpy's DPP tensor has (M_a M_b)^2 entries
#: (60 GiB at 300 x 300); at 50 x 50 pairs it compiles in about a second.
LP_MAX_PAIRS = 2500


class _TransportLP:
    def __init__(self, Ma: int, Mb: int):
        import threading

        import cvxpy as cp  # only for the LP forms: the default paths need POT alone

        self.lock = threading.RLock()
        self.D = cp.Parameter((Ma, Mb), nonneg=True)
        self.wa = cp.Parameter(Ma, nonneg=True)
        self.wb = cp.Parameter(Mb, nonneg=True)
        self.plan = cp.Variable((Ma, Mb), nonneg=True)
        cons = [cp.sum(self.plan, axis=1) == self.wa, cp.sum(self.plan, axis=0) == self.wb]
        self.problem = cp.Problem(cp.Minimize(cp.sum(cp.multiply(self.D, self.plan))), cons)
        if not self.problem.is_dpp():  # a programming error
            raise AssertionError("the transport LP must be DPP")


@lru_cache(maxsize=16)
def _lp(Ma: int, Mb: int) -> _TransportLP:
    return _TransportLP(Ma, Mb)


def solve_transport_lp(D: np.ndarray, wa: np.ndarray, wb: np.ndarray, solver: str = "CLARABEL", *,
                       what: str = "transport LP") -> np.ndarray:
    """The optimal plan (M_a, M_b) of the transport LP for costs D >= 0 (scaled by the caller) and marginals.

    Raises
    ------
    SolverFailedError
        When the solver fails or ends with a status other than optimal (``what``
        names the problem in the message).
    """
    import cvxpy as cp

    from .linear_map import CLARABEL_TIGHT

    lp = _lp(*D.shape)
    with lp.lock:  # the cached program is shared: data, solve and plan in one step
        lp.D.value, lp.wa.value, lp.wb.value = D, wa, wb
        # Tight tolerances first: the distance is the square root of the LP optimum, so an
        # optimality gap of 1e-8 (Clarabel's default) shows as ~1e-4 in MW2 between identical
        # mixtures.  When Clarabel cannot reach them ("optimal_inaccurate", seen on some
        # reduction steps of the Duffing campaign), it is re-solved at its defaults.
        attempts = [CLARABEL_TIGHT, {}] if solver == "CLARABEL" else [{}]
        for opts in attempts:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", UserWarning)  # "solution may be inaccurate": status checked below
                try:
                    lp.problem.solve(solver=solver, **opts)
                except cp.error.SolverError as exc:
                    raise SolverFailedError(f"{what}: solver {solver} failed: {exc}", "solver_error") from None
            if lp.problem.status == cp.OPTIMAL:
                break
        else:
            raise SolverFailedError(f"{what}: status {lp.problem.status!r}", str(lp.problem.status))
        return np.clip(lp.plan.value, 0.0, None)


def solve_coupling_lp(w: np.ndarray, M: np.ndarray, solver: str = "CLARABEL") -> tuple[np.ndarray, str]:
    r"""The ETPF's coupling (N, N) between weights w (rows) and uniform weights (columns) for costs M.

    The teaching form of :func:`~wasserstein_est.updates.ensemble.etpf.exact_coupling`
    (the same LP, solved by Clarabel instead of the network simplex); the status is
    ``"ok"`` (a failure raises).

    Raises
    ------
    ValueError
        Above :data:`~wasserstein_est.programs.transport_lp.LP_MAX_PAIRS` pairs (N > 50).
    SolverFailedError
        When the solver does not reach an optimal status.
    """
    N = w.shape[0]
    if N * N > LP_MAX_PAIRS:
        raise ValueError(f"method='cvxpy' is for small ensembles (N^2 <= {LP_MAX_PAIRS}, N <= 50; its compiled "
                         f"form grows as N^4); got N = {N}: use method='exact'")
    return solve_transport_lp(M, w, np.full(N, 1.0 / N), solver, what="ETPF coupling LP"), "ok"
