"""Solver comparison over the problem suite (the engine of ``wasserstein-est compare``).

Every problem goes through every method:

- ``closed_form``: the per-component Kalman gains (GSF / Kalman filter);
- ``cvxpy/<SOLVER>``: the Theorem 1 program (M = 1) or the Theorem 2 bound
  (M > 1) with each candidate cvxpy solver;
- ``ngsf/<method>``: problem (costmod) with Ipopt, CasADi's SQP method and
  scipy's SLSQP;
- the robust instances (``problems/robust``) through Frank-Wolfe and every
  SDP-capable solver: :mod:`wasserstein_est.programs.compare_robust`, same columns.

Columns (:data:`COLUMNS`): ``objective`` is the method's optimum of its own
problem (W2^2 of the linear map for M = 1, the bound (ubound) for M > 1,
(costmod) for nGSF); ``reference`` the independent reference value of that
problem and ``reference_kind`` what it is (:data:`REFERENCE_KINDS`);
``gap = objective - reference``; ``max_gain_error`` is the largest entry of
|gain - reference gain| (for nGSF over the components left with weight
> 1e-6); ``compile_time_s`` is cvxpy's canonicalization time, or for nGSF the
NLP build time (zero once built), in seconds; ``solve_time_s`` is the time the
solver reports, or the wall time of the call, in seconds; ``error`` the
message of a method that failed.

A method that fails on a problem (a solver crash, a singular second moment,
an overflow) yields a row with status ``error`` and the message; the
comparison goes on with the other methods and problems.  Unknown or
uninstalled cvxpy solvers are refused up front (:func:`check_cvxpy_solvers`).
"""

from __future__ import annotations

import csv
import json
import time
import warnings

import cvxpy as cp
import numpy as np

from ..updates.kalman import kalman_gains
from ..errors import NGSFFallbackWarning, SolverFailedError
from .linear_map import normal_equations_gains, solve_gsf_bound, solve_kalman_w2
from .ngsf import METHODS, get_ngsf_solver, ngsf_analytic_optimum, ngsf_update
from ..objectives.costs import component_costs, joint_second_moment, w2_squared_linear_map
from ..suite.problems import Problem

#: cvxpy solvers tried by default (conic or QP solvers that accept a sum of squares).
CANDIDATE_CVXPY_SOLVERS = ("CLARABEL", "SCS", "OSQP", "ECOS", "CVXOPT", "PIQP", "PROXQP")

COLUMNS = (
    "problem", "method", "status", "objective", "reference", "reference_kind", "gap", "max_gain_error",
    "compile_time_s", "solve_time_s", "error",
)

#: What the ``reference`` column holds, per kind.
REFERENCE_KINDS = {
    "kalman_closed_form": "closed-form optimum of Theorem 1: the Kalman gain, eqs. (H), (G)",
    "normal_equations": "optimum of tr(A S A^T) with a non-zero cross moment, by the normal equations (lstsq)",
    "per_component_kalman": "closed-form optimum of the bound (ubound): the per-component Kalman gains, eqs. (Hi), (Gi)",
    "analytic_vertex": "analytic optimum of (costmod): min_i tr P_i^+, all weight on that component",
    "wdr_certified": "robust instance (problems/robust): the file's certified optimal worst-case MSE (Frank-Wolfe "
                     "duality gap <= 1e-12 relative); gains against Frank-Wolfe at tol 1e-14 (programs/compare_robust.py)",
}


def check_cvxpy_solvers(names) -> tuple[list[str], list[str]]:
    """Split cvxpy solver names into (installed, not installed), in the given order.

    Names are matched case-insensitively against :data:`CANDIDATE_CVXPY_SOLVERS`.

    Raises
    ------
    ValueError
        If the list is empty, has an empty entry, or names a solver that is not a candidate.
    """
    names = list(names)
    if not names or any(not str(n).strip() for n in names):
        raise ValueError(f"cvxpy solvers must be a non-empty list of names from {', '.join(CANDIDATE_CVXPY_SOLVERS)}; "
                         f"got {names!r}")
    upper = [str(n).strip().upper() for n in names]
    unknown = [n for n, u in zip(names, upper) if u not in CANDIDATE_CVXPY_SOLVERS]
    if unknown:
        raise ValueError(f"unknown cvxpy solver(s) {', '.join(map(str, unknown))}; "
                         f"choose from {', '.join(CANDIDATE_CVXPY_SOLVERS)}")
    installed = set(cp.installed_solvers())
    chosen = list(dict.fromkeys(upper))
    return [n for n in chosen if n in installed], [n for n in chosen if n not in installed]


def _finite_or_none(v):
    return None if v is None or not np.isfinite(v) else float(v)


def _reference_kind(problem: Problem) -> str:
    if not problem.is_single_gaussian:
        return "per_component_kalman"
    return "kalman_closed_form" if problem.closed_form_applies else "normal_equations"


def _row(problem, method, status, objective=None, reference=None, gain_error=None, compile_time=None,
         solve_time=None, *, kind=None, error=None) -> dict:
    objective, reference = _finite_or_none(objective), _finite_or_none(reference)
    gain_error = _finite_or_none(gain_error)
    gap = None if objective is None or reference is None else objective - reference
    return {
        "problem": problem.name, "method": method, "status": status, "objective": objective,
        "reference": reference, "reference_kind": kind or _reference_kind(problem), "gap": gap,
        "max_gain_error": gain_error, "compile_time_s": _finite_or_none(compile_time),
        "solve_time_s": _finite_or_none(solve_time), "error": error,
    }


def _error_row(problem, method, exc: BaseException, kind=None) -> dict:
    return _row(problem, method, "error", kind=kind, error=f"{type(exc).__name__}: {exc}")


def _second_moment(problem: Problem) -> np.ndarray:
    return joint_second_moment(problem.prior_gaussian(), problem.meas, estimate_cov=problem.estimate_cov,
                               cross_moment=problem.cross_moment)


def _objective_of(problem: Problem, H: np.ndarray, G: np.ndarray | None = None, S=None) -> float:
    """The convex problem's objective at gains H (M, n, m): W2^2 of the map (M = 1) or the bound (M > 1).

    For M = 1, ``G`` defaults to I - H C and ``S`` to the problem's second moment.
    """
    meas, prior = problem.meas, problem.prior
    if problem.is_single_gaussian:
        G = np.eye(prior.dim) - H[0] @ meas.C if G is None else G
        return w2_squared_linear_map(G, H[0], meas, _second_moment(problem) if S is None else S)
    return float(np.sum(component_costs(H, prior.covs, meas)))


def _reference_objective(problem: Problem) -> tuple[float, np.ndarray]:
    """Reference optimum of the convex problem and its gains H (M, n, m)."""
    meas, prior = problem.meas, problem.prior
    if problem.is_single_gaussian and not problem.closed_form_applies:
        S = _second_moment(problem)
        G, H0 = normal_equations_gains(S, meas.C)
        return _objective_of(problem, H0[None], G, S), H0[None]
    H = kalman_gains(prior.covs, meas.C, meas.R)
    return _objective_of(problem, H), H


def run_closed_form(problem: Problem) -> dict:
    meas, prior = problem.meas, problem.prior
    ref, H_ref = _reference_objective(problem)
    t0 = time.perf_counter()
    H = kalman_gains(prior.covs, meas.C, meas.R)
    elapsed = time.perf_counter() - t0
    status = "closed_form" if problem.closed_form_applies else "closed_form_not_optimal_here"
    return _row(problem, "closed_form", status, _objective_of(problem, H), ref, float(np.max(np.abs(H - H_ref))),
                0.0, elapsed)


def run_cvxpy(problem: Problem, solver: str) -> dict:
    method = f"cvxpy/{solver}"
    try:
        if problem.is_single_gaussian:
            r = solve_kalman_w2(problem.prior_gaussian(), problem.meas, estimate_cov=problem.estimate_cov,
                                cross_moment=problem.cross_moment, solver=solver)
        else:
            r = solve_gsf_bound(problem.prior, problem.meas, solver=solver)
    except SolverFailedError as exc:
        return _row(problem, method, exc.status, error=str(exc))
    return _row(problem, method, r.status, r.objective, r.reference_objective, r.gain_error, r.compile_time,
                r.solve_time)


def run_ngsf(problem: Problem, method: str) -> dict:
    name = f"ngsf/{method}"
    prior, meas = problem.prior, problem.meas
    ref, i_star = ngsf_analytic_optimum(prior, meas)
    t0 = time.perf_counter()
    try:
        get_ngsf_solver(prior.n_components, prior.dim, meas.dim_meas, method)
    except Exception as exc:  # noqa: BLE001 - a missing plugin is a row
        return _row(problem, name, "build_error", reference=ref, kind="analytic_vertex",
                    error=f"{type(exc).__name__}: {exc}")
    build = time.perf_counter() - t0
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", NGSFFallbackWarning)
        r = ngsf_update(prior, meas, problem.y, method=method)
    status = r.status + (" (fallback to GSF)" if r.fallback or caught else "")
    K = kalman_gains(prior.covs, meas.C, meas.R)
    active = r.weights > 1e-6
    gain_err = float(np.max(np.abs(r.gains[active] - K[active]))) if np.any(active) else None
    return _row(problem, name, status, r.objective, ref, gain_err, build, r.solve_time, kind="analytic_vertex")


def _guarded(fn, problem: Problem, method: str, *args, kind=None) -> dict:
    """Run one method on one problem; any failure becomes a row with status ``error``.

    ``RuntimeWarning`` (numpy's overflow / invalid-value warnings) is raised as
    an error, so a number that overflowed is reported instead of tabulated.
    """
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", RuntimeWarning)
            return fn(problem, *args)
    except Exception as exc:  # noqa: BLE001 - one problem's failure is a row, not the end of the table
        return _error_row(problem, method, exc, kind)


def compare(problems: list[Problem], *, cvxpy_solvers=CANDIDATE_CVXPY_SOLVERS, ngsf_methods=METHODS,
            progress=None) -> list[dict]:
    """Run every method on every problem; returns one dict per (problem, method) with :data:`COLUMNS`.

    Raises
    ------
    ValueError
        If a cvxpy solver is unknown or not installed (see :func:`check_cvxpy_solvers`),
        or an nGSF method is unknown.
    """
    installed, missing = check_cvxpy_solvers(cvxpy_solvers)
    if missing:
        raise ValueError(f"cvxpy solver(s) {', '.join(missing)} not installed; installed: "
                         f"{', '.join(cp.installed_solvers())}")
    unknown = [m for m in ngsf_methods if m not in METHODS]
    if unknown:
        raise ValueError(f"unknown nGSF method(s) {', '.join(map(str, unknown))}; choose from {', '.join(METHODS)}")
    rows = []
    for prob in problems:
        rows.append(_guarded(run_closed_form, prob, "closed_form"))
        rows.extend(_guarded(run_cvxpy, prob, f"cvxpy/{s}", s) for s in installed)
        rows.extend(_guarded(run_ngsf, prob, f"ngsf/{m}", m, kind="analytic_vertex") for m in ngsf_methods)
        if progress is not None:
            progress(prob)
    return rows


def _fmt(v, kind: str) -> str:
    if v is None:
        return "-"
    if kind == "time":
        return f"{v * 1e3:.2f} ms"
    if kind == "err":
        return f"{v:.1e}"
    if kind == "num":
        return f"{v:.10g}"
    return str(v)


_KINDS = {"objective": "num", "reference": "num", "gap": "err", "max_gain_error": "err", "compile_time_s": "time",
          "solve_time_s": "time"}
#: Columns of the text table (the error messages go below it, see :func:`format_table`).
TABLE_COLUMNS = tuple(c for c in COLUMNS if c != "error")
_HEADINGS = {"compile_time_s": "compile_time", "solve_time_s": "solve_time"}


def format_table(rows: list[dict], not_installed=()) -> str:
    """A fixed-width text table of the comparison rows.

    Times are shown in ms.  Below the table: the error message of each failed
    row, and the solvers skipped as not installed (listed once).
    """
    heads = [_HEADINGS.get(c, c) for c in TABLE_COLUMNS]
    cells = [[_fmt(r[c], _KINDS.get(c, "str")) for c in TABLE_COLUMNS] for r in rows]
    widths = [max(len(h), *(len(row[i]) for row in cells)) if cells else len(h) for i, h in enumerate(heads)]
    line = lambda vals: "  ".join(v.ljust(w) for v, w in zip(vals, widths)).rstrip()  # noqa: E731
    out = [line(heads), line(["-" * w for w in widths]), *(line(r) for r in cells)]
    errors = [r for r in rows if r.get("error")]
    if errors:
        out.append("")
        out.append("errors:")
        out.extend(f"  {r['problem']} {r['method']}: {' '.join(str(r['error']).split())}" for r in errors)
    if not_installed:
        out.append("")
        out.append(f"not installed (skipped): {', '.join(not_installed)}")
    return "\n".join(out)


def write_json(rows: list[dict], path) -> None:
    """Write the rows as a JSON list (times in seconds)."""
    with open(path, "w") as fh:
        json.dump(rows, fh, indent=1)


def write_csv(rows: list[dict], path) -> None:
    """Write the rows as CSV with header :data:`COLUMNS` (times in seconds)."""
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=COLUMNS)
        w.writeheader()
        w.writerows(rows)
