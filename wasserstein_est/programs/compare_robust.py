r"""The robust instances (``problems/robust/``) in ``wasserstein-est compare``: Frank-Wolfe and every SDP solver.

Rows have the columns of :data:`~wasserstein_est.programs.compare.COLUMNS`:

- ``frank_wolfe``: :func:`~wasserstein_est.wdr_frank_wolfe`
  at its default tolerance (relative duality gap :math:`10^{-12}`);
- ``cvxpy/<SOLVER>``: :func:`~wasserstein_est.solve_wdr_sdp`
  with each chosen solver that handles PSD cones (:data:`SDP_SOLVERS`),
  Clarabel at :data:`~wasserstein_est.programs.wdr_sdp.CLARABEL_TIGHT`, the
  others at their defaults.

``objective`` is the method's optimal worst-case MSE :math:`f^\star`;
``reference`` is the file's certified value ``objective_lower`` (a feasible
point's value with a Frank-Wolfe duality-gap certificate,
``objective_upper - objective_lower <= 1e-12 objective_lower``), reference kind
``wdr_certified``; ``gap = objective - reference``; ``max_gain_error`` is the
largest entry of :math:`|G - G_\mathrm{ref}|` with :math:`G_\mathrm{ref}` from
Frank-Wolfe at tolerance :data:`REFERENCE_TOL` (the gains are accurate only to
about the square root of the objective's accuracy: the objective is flat at
the optimum); ``solve_time_s`` is the solver's time (Frank-Wolfe: the wall time
of the call), ``compile_time_s`` cvxpy's canonicalization.

Interior-point solvers are kept off large instances (:data:`IPM_MAX_DIM`):
their KKT system for the :math:`2d \times 2d` PSD cone is dense, and on this
machine Clarabel took 24-69 s at d = 50 and ran out of memory (> 24 GB) before
its first iteration at d = 100.  Such a row has status ``skipped`` and says why.
Where Clarabel ends "optimal_inaccurate" at its tight tolerances it is rerun at
its defaults (:data:`CLARABEL_FALLBACK`), and the status says so.
"""

from __future__ import annotations

import time
import warnings

import numpy as np

from ..updates.robust.frank_wolfe import wdr_frank_wolfe
from ..suite.robust import RobustProblem

#: cvxpy solvers that handle PSD cones, in the order they are tried.
SDP_SOLVERS = ("CLARABEL", "SCS", "CVXOPT", "MOSEK")
#: Interior-point solvers and the largest instance dimension d they are run on.
IPM_MAX_DIM = {"CLARABEL": 20, "CVXOPT": 20, "MOSEK": 20}
#: Robust instances larger than this are refused by size (measured at d = 100: 68 s for the
#: Frank-Wolfe reference and row alone, on the loaded 2-core machine).
MAX_DIM = 50
#: Frank-Wolfe tolerance of the reference gain.
REFERENCE_TOL = 1e-14
REFERENCE_KIND = "wdr_certified"
#: Clarabel's options when it ends "optimal_inaccurate" at CLARABEL_TIGHT (its default tolerances).
CLARABEL_FALLBACK = {"tol_gap_abs": 1e-8, "tol_gap_rel": 1e-8}
#: CVXOPT's tolerances: at its defaults (1e-7) it says "optimal" 2.5e-7 relative off on filter_d3_rho0.1.
CVXOPT_TIGHT = {"abstol": 1e-9, "reltol": 1e-9, "feastol": 1e-9}
#: SDP rows are skipped when rho^2 exceeds this multiple of tr(Sigma)/d (measured: at rho = 1e6, d = 10,
#: Clarabel and SCS failed after minutes).
SDP_MAX_SPREAD = 1e8
#: A row whose objective is farther than this (relative) from the certified reference says so in its status.
ACCURACY = 1e-7


def _row(prob: RobustProblem, method: str, status: str, objective=None, gain_error=None, compile_time=None,
         solve_time=None, error=None) -> dict:
    fin = lambda v: None if v is None or not np.isfinite(v) else float(v)  # noqa: E731
    objective = fin(objective)
    ref = prob.objective_lower
    return {
        "problem": prob.name, "method": method, "status": status, "objective": objective, "reference": ref,
        "reference_kind": REFERENCE_KIND, "gap": None if objective is None else objective - ref,
        "max_gain_error": fin(gain_error), "compile_time_s": fin(compile_time), "solve_time_s": fin(solve_time),
        "error": error,
    }


def reference_gain(prob: RobustProblem) -> np.ndarray:
    """The robust gain of ``prob`` from Frank-Wolfe at :data:`REFERENCE_TOL` (at most 10^5 iterations).

    Parameters
    ----------
    prob : RobustProblem

    Returns
    -------
    ndarray (n, d - n) or None
        None if Frank-Wolfe does not certify it (the rows then have no gain error).
    """
    r = wdr_frank_wolfe(prob.mu, prob.Sigma, prob.n, prob.rho, tol=REFERENCE_TOL, max_iter=100_000, backend="auto")
    return r.G if r.status in ("optimal", "bayes") else None


def run_frank_wolfe(prob: RobustProblem, G_ref: np.ndarray) -> dict:
    """One row: Frank-Wolfe at its default tolerance.

    Parameters
    ----------
    prob : RobustProblem
    G_ref : ndarray
        The reference gain (:func:`reference_gain`).

    Returns
    -------
    dict
        A comparison row.
    """
    t0 = time.perf_counter()
    r = wdr_frank_wolfe(prob.mu, prob.Sigma, prob.n, prob.rho, backend="auto")
    wall = time.perf_counter() - t0
    return _row(prob, "frank_wolfe", f"{r.status} ({r.iterations} it)" + _accuracy_note(r.objective, prob.objective_lower),
                r.objective, None if G_ref is None else float(np.max(np.abs(r.G - G_ref))), 0.0, wall)


def run_sdp(prob: RobustProblem, solver: str, G_ref: np.ndarray) -> dict:
    """One row: the SDP with ``solver``, or a ``skipped`` row above the solver's size cap (:data:`IPM_MAX_DIM`).

    Parameters
    ----------
    prob : RobustProblem
    solver : str
        An installed cvxpy solver name from :data:`SDP_SOLVERS`.
    G_ref : ndarray
        The reference gain.

    Returns
    -------
    dict
        A comparison row.

    Raises
    ------
    SolverFailedError
        If the solver fails (the caller turns it into an ``error`` row).
    """
    from .wdr_sdp import solve_wdr_sdp

    method = f"cvxpy/{solver}"
    d = prob.Sigma.shape[0]
    cap = IPM_MAX_DIM.get(solver)
    if cap is not None and d > cap:
        return _row(prob, method, "skipped",
                    error=f"not run: d = {d} > {cap} (interior-point KKT system too slow / too large; "
                    "see programs/compare_robust.py)")
    spread = prob.rho**2 / (np.trace(prob.Sigma) / d)
    if spread > SDP_MAX_SPREAD:
        return _row(prob, method, "skipped",
                    error=f"not run: rho^2 = {spread:.2g} x tr(Sigma)/d > {SDP_MAX_SPREAD:g} (the scaled SDP's data "
                    "span that many orders; the solvers end inaccurate after minutes)")
    from ..errors import SolverFailedError

    status_note = ""
    try:
        r = solve_wdr_sdp(prob.mu, prob.Sigma, prob.n, prob.rho, solver=solver)
    except SolverFailedError as exc:
        if solver != "CLARABEL" or exc.status != "optimal_inaccurate":
            raise
        # Clarabel stalls short of CLARABEL_TIGHT on some small instances (wdr_sdp's note): its defaults
        # (1e-8) then, and the row says so.
        r = solve_wdr_sdp(prob.mu, prob.Sigma, prob.n, prob.rho, solver=solver, **CLARABEL_FALLBACK)
        status_note = " (at 1e-8: inaccurate at 1e-9)"
    return _row(prob, method, r.status + status_note + _accuracy_note(r.objective, prob.objective_lower),
                r.objective, None if G_ref is None else float(np.max(np.abs(r.G - G_ref))),
                r.timings.get("compile"), r.timings.get("solve"))


def _accuracy_note(objective: float, reference: float) -> str:
    """'' or ' (off by X relative)' when ``objective`` misses the certified reference by more than :data:`ACCURACY`."""
    rel = abs(objective - reference) / reference
    return f" (off by {rel:.1e} relative)" if rel > ACCURACY else ""


def compare_robust(problems: list[RobustProblem], solvers, *, progress=None) -> list[dict]:
    """Run Frank-Wolfe and every SDP-capable solver of ``solvers`` on every robust instance.

    Parameters
    ----------
    problems : list of RobustProblem
    solvers : sequence of str
        Installed cvxpy solver names (upper case); those not in :data:`SDP_SOLVERS` are ignored.
    progress : callable, optional
        ``progress(problem)`` after each instance.

    Returns
    -------
    list of dict
        One row per (instance, method); a method that fails gives a row with status ``error``
        and the message, and the comparison goes on.
    """
    sdp = [s for s in SDP_SOLVERS if s in {str(x).upper() for x in solvers}]
    rows = []
    for prob in problems:
        d = prob.Sigma.shape[0]
        if d > MAX_DIM:
            for method in ["frank_wolfe"] + [f"cvxpy/{s}" for s in sdp]:
                rows.append(_row(prob, method, "skipped",
                                 error=f"not run: d = {d} > {MAX_DIM} (Frank-Wolfe's reference alone takes about a "
                                 "minute there; time it with benchmarks/bench_wdr.py)"))
            if progress is not None:
                progress(prob)
            continue
        G_ref = reference_gain(prob)
        calls = [("frank_wolfe", run_frank_wolfe, ())] + [(f"cvxpy/{s}", run_sdp, (s,)) for s in sdp]
        for method, fn, args in calls:
            try:
                with warnings.catch_warnings():
                    warnings.simplefilter("error", RuntimeWarning)
                    rows.append(fn(prob, *args, G_ref))
            except Exception as exc:  # noqa: BLE001 - one failure is a row, not the end of the table
                rows.append(_row(prob, method, "error", error=f"{type(exc).__name__}: {exc}"))
        if progress is not None:
            progress(prob)
    return rows
