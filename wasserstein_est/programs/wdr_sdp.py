r"""The Wasserstein minimax MSE problem as an SDP in cvxpy (Clarabel by default, any SDP solver).

The convex program of Shafieezadeh-Abadeh et al. (NeurIPS 2018, Section 3;
see :mod:`wasserstein_est.updates.robust.frank_wolfe`) becomes an SDP with two
standard liftings:

- the Gelbrich term: :math:`\mathrm{tr}(\Sigma^{1/2} S \Sigma^{1/2})^{1/2}
  = \max \{\mathrm{tr}\,C : [S, C; C^T, \Sigma] \succeq 0\}`
  (the cross-covariance of a coupling), and
- the Schur complement: :math:`T \preceq S_{xx} - S_{xy} S_{yy}^{-1} S_{yx}
  \iff S - \mathrm{blkdiag}(T, 0) \succeq 0` (for :math:`S_{yy} \succ 0`),

.. math::

    \max_{S, C, T} \; \mathrm{tr}\,T \quad\text{s.t.}\quad
    Z = \begin{bmatrix} S & C \\ C^T & \Sigma \end{bmatrix} \succeq 0,\;
    S - \begin{bmatrix} T & 0 \\ 0 & 0 \end{bmatrix} \succeq 0,\;
    \mathrm{tr}\,S + \mathrm{tr}\,\Sigma - 2\,\mathrm{tr}\,C \le \rho^2 .

:math:`\Sigma` and :math:`\rho^2` are ``cp.Parameter``\ s (the problem is DPP:
built once per shape ``(d, n)``, re-solved without recompiling).  The data
are scaled by :math:`s = \mathrm{tr}\,\Sigma / d` before the solve
(:math:`\Sigma/s`, :math:`\rho^2/s`) and the answer unscaled after
(:math:`S^\star = s S'`, worst-case MSE :math:`s f'`, the gain unchanged): the
problem is homogeneous under this scaling, so the answer does not depend on
the units.  (Only a common scale is possible: the W2 ball itself mixes the
units of x and y, so a per-coordinate rescaling changes the problem.)

:func:`worst_case_mse_sdp` is the inner maximization for a fixed estimator
:math:`\psi(y) = G (y - \mu_y) + \mu_x` over the whole ball, mean shifts
included: with :math:`A = [I, -G]`, a least-favorable
:math:`\mathcal N(\mu + e, S)` gives :math:`E\|x - \psi(y)\|^2 = \mathrm{tr}(A S A^T) + \|A e\|^2`,
whose maximum over :math:`\|e\|^2 = t` is :math:`\sigma_{\max}(A)^2 t`, so

.. math::

    \max_{S, C, t \ge 0} \; \mathrm{tr}(A^T A\, S) + \sigma_{\max}(A)^2\, t
    \quad\text{s.t.}\quad Z \succeq 0,\;
    t + \mathrm{tr}\,S + \mathrm{tr}\,\Sigma - 2\,\mathrm{tr}\,C \le \rho^2 .

At the Nash equilibrium its value equals the minimax value (the saddle point)
and :math:`t = 0` (the least-favorable mean is the nominal one).
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field
import threading
from functools import lru_cache

import cvxpy as cp
import numpy as np

from .._validation import check_array
from ..errors import SolverFailedError
from ..linalg import symmetric_part
from ..updates.robust.frank_wolfe import bayes_gain, check_wdr_inputs

DEFAULT_SOLVER = "CLARABEL"

#: Clarabel's tolerances.  Its defaults (1e-8) leave relative objective errors
#: of ~1e-8 here; 1e-9 brings them to ~4e-9 on problems/robust.  Tighter
#: settings end in "optimal_inaccurate" on the small instances (d = 3, 6):
#: Clarabel stalls near 4e-9 there, where Frank-Wolfe certifies 1e-12.
CLARABEL_TIGHT = {"tol_gap_abs": 1e-9, "tol_gap_rel": 1e-9, "tol_feas": 1e-9, "tol_ktratio": 1e-7}

#: Only a fully optimal status counts ("optimal_inaccurate" raises).
_OPTIMAL = {cp.OPTIMAL}


@dataclass(frozen=True)
class WDRSDPResult:
    """Solution of the SDP: the least-favorable covariance and the robust estimator."""

    S: np.ndarray  #: least-favorable covariance S*, (d, d)
    G: np.ndarray  #: gain S*_xy S*_yy^{-1}, (n, m)
    g: np.ndarray  #: intercept mu_x - G mu_y, (n,)
    objective: float  #: the optimal worst-case MSE (the SDP's optimum, unscaled)
    gain_objective: float  #: tr(S*_xx - G S*_yx) evaluated from S* in NumPy
    status: str
    solver: str
    timings: dict = field(default_factory=dict)  #: "compile", "solve", "total" seconds
    iterations: int | None = None
    scale: float = 1.0  #: s = tr(Sigma)/d used to scale the data


def _coupling_block(d: int):
    """Z = [[S, C], [C^T, Sigma]] >= 0 with Sigma a parameter; returns (Z, S, C, Sigma, constraints)."""
    Z = cp.Variable((2 * d, 2 * d), PSD=True, name="Z")
    Sig = cp.Parameter((d, d), symmetric=True, name="Sigma")
    return Z, Z[:d, :d], Z[:d, d:], Sig, [Z[d:, d:] == Sig]


class WDRProgram:
    r"""The DPP SDP of the minimax MSE problem for shape ``(d, n)`` (see the module docstring)."""

    def __init__(self, d: int, n: int):
        self.shape = (d, n)
        Z, S, C, self.Sigma, cons = _coupling_block(d)
        self.rho2 = cp.Parameter(nonneg=True, name="rho2")
        self.T = cp.Variable((n, n), symmetric=True, name="T")
        E1 = np.vstack([np.eye(n), np.zeros((d - n, n))])
        cons += [
            S - E1 @ self.T @ E1.T >> 0,
            cp.trace(S) + cp.trace(self.Sigma) - 2 * cp.trace(C) <= self.rho2,
        ]
        self.S = S
        self.problem = cp.Problem(cp.Maximize(cp.trace(self.T)), cons)
        if not self.problem.is_dpp():  # a programming error, not a user error
            raise AssertionError("WDRProgram must be DPP")


class WorstCaseProgram:
    r"""The DPP SDP of the worst-case MSE of a fixed estimator for shape ``d``."""

    def __init__(self, d: int):
        self.shape = (d,)
        Z, S, C, self.Sigma, cons = _coupling_block(d)
        self.rho2 = cp.Parameter(nonneg=True, name="rho2")
        self.D = cp.Parameter((d, d), symmetric=True, name="D")
        self.sigma2 = cp.Parameter(nonneg=True, name="sigma_max2")
        self.t = cp.Variable(nonneg=True, name="t")
        cons += [self.t + cp.trace(S) + cp.trace(self.Sigma) - 2 * cp.trace(C) <= self.rho2]
        self.S = S
        self.problem = cp.Problem(cp.Maximize(cp.trace(self.D @ S) + self.sigma2 * self.t), cons)
        if not self.problem.is_dpp():
            raise AssertionError("WorstCaseProgram must be DPP")


#: Held while a cached program's parameters are set, it is solved and its solution read (threads share them).
_LOCK = threading.RLock()


@lru_cache(maxsize=16)
def _wdr_program(d: int, n: int) -> WDRProgram:
    return WDRProgram(d, n)


@lru_cache(maxsize=16)
def _worst_case_program(d: int) -> WorstCaseProgram:
    return WorstCaseProgram(d)


#: The worst-case program gets Clarabel's defaults: at CLARABEL_TIGHT it ends
#: "optimal_inaccurate" on some small instances (measured: d = 3, rho = 0.1).
CLARABEL_DEFAULT: dict = {}


def _solve(problem: cp.Problem, solver: str, solver_options: dict, tight: dict = CLARABEL_TIGHT) -> dict:
    if not isinstance(solver, str):
        raise ValueError(f"solver must be a cvxpy solver name such as 'CLARABEL' or 'SCS'; got {solver!r}")
    name = solver.upper()
    if name not in cp.installed_solvers():
        raise ValueError(f"solver {solver!r} is not installed; installed: {', '.join(cp.installed_solvers())}")
    opts = dict(tight) if name == "CLARABEL" and not solver_options else dict(solver_options)
    # cvxpy warm-starts SCS from the previous solve of the cached program by default: the answer
    # would depend on the call history.  Cold unless asked for.
    opts.setdefault("warm_start", False)
    t0 = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            problem.solve(solver=name, **opts)
        except cp.error.SolverError as exc:
            raise SolverFailedError(f"solver {name} failed: {exc}", "solver_error") from None
    wall = time.perf_counter() - t0
    status = problem.status
    if status not in _OPTIMAL:
        raise SolverFailedError(f"solver {name} returned status {status!r}", str(status))
    for w in caught:
        warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    stats = problem.solver_stats
    solve_time = float(stats.solve_time) if stats and stats.solve_time is not None else float("nan")
    compile_time = max(wall - solve_time, 0.0) if np.isfinite(solve_time) else wall
    return {
        "status": str(status),
        "value": float(problem.value),
        "timings": {"compile": compile_time, "solve": solve_time, "total": wall},
        "iterations": getattr(stats, "num_iters", None),
    }


def solve_wdr_sdp(mu, Sigma, n: int, rho: float, *, solver: str = DEFAULT_SOLVER, **solver_options) -> WDRSDPResult:
    r"""Solve the Wasserstein minimax MSE problem as an SDP (see the module docstring).

    Parameters
    ----------
    mu : array-like (d,)
        Nominal mean of :math:`w = (x, y)`, x first.
    Sigma : array-like (d, d)
        Nominal covariance, symmetric positive definite.
    n : int
        Dimension of x, ``1 <= n < d``.
    rho : float
        W2 radius, ``>= 0``.
    solver : str
        Any installed cvxpy solver that handles PSD cones ("CLARABEL", "SCS",
        "CVXOPT", ...).  Clarabel gets :data:`~wasserstein_est.programs.wdr_sdp.CLARABEL_TIGHT` unless
        ``solver_options`` are given; other solvers get their defaults.
    **solver_options
        Passed to the solver (e.g. ``eps_abs=1e-6`` for SCS).

    Returns
    -------
    WDRSDPResult
        ``objective`` is the SDP's optimum; ``gain_objective`` re-evaluates
        :math:`\mathrm{tr}(S_{xx} - G S_{yx})` at the returned :math:`S^\star`
        (the two agree to the solver's accuracy).

    Raises
    ------
    ValueError
        On bad inputs (as :func:`~wasserstein_est.wdr_frank_wolfe`)
        or a solver that is not installed.
    SolverFailedError
        If the solver errors or returns a status other than optimal.
    """
    muv, Sig, n, rho = check_wdr_inputs(mu, Sigma, n, rho)
    d = muv.shape[0]
    s = float(np.trace(Sig)) / d
    prog = _wdr_program(d, n)
    with _LOCK:  # the cached program is shared: data, solve and the solution in one step
        prog.Sigma.value = Sig / s
        prog.rho2.value = rho**2 / s
        out = _solve(prog.problem, solver, solver_options)
        S = s * symmetric_part(prog.S.value)
    G, f_gain = bayes_gain(S, n)
    return WDRSDPResult(
        S=S,
        G=G,
        g=muv[:n] - G @ muv[n:],
        objective=s * out["value"],
        gain_objective=f_gain,
        status=out["status"],
        solver=solver.upper(),
        timings=out["timings"],
        iterations=out["iterations"],
        scale=s,
    )


@dataclass(frozen=True)
class WorstCaseResult:
    """The worst case of a fixed estimator over the W2 ball."""

    value: float  #: max over the ball of E||x - G(y - mu_y) - mu_x||^2
    S: np.ndarray  #: the maximizing covariance, (d, d)
    mean_shift2: float  #: t = ||m - mu||^2 spent on shifting the mean
    status: str
    solver: str
    timings: dict = field(default_factory=dict)


def worst_case_mse_sdp(G, mu, Sigma, n: int, rho: float, *, solver: str = DEFAULT_SOLVER,
                       **solver_options) -> WorstCaseResult:
    r"""Worst-case MSE of :math:`\psi(y) = G(y - \mu_y) + \mu_x` over the W2 ball (an SDP).

    Parameters
    ----------
    G : array-like (n, m)
        The estimator's gain.
    mu, Sigma, n, rho, solver, **solver_options
        As :func:`solve_wdr_sdp`, except that Clarabel runs at its default tolerances
        (1e-8; relative error ~1e-8) unless ``solver_options`` are given.

    Returns
    -------
    WorstCaseResult

    Raises
    ------
    ValueError
        On bad inputs or a mis-shaped ``G``.
    SolverFailedError
        If the solver fails.
    """
    muv, Sig, n, rho = check_wdr_inputs(mu, Sigma, n, rho)
    d = muv.shape[0]
    Gm = check_array(G, "G", shape=(n, d - n))
    A = np.hstack([np.eye(n), -Gm])
    s = float(np.trace(Sig)) / d
    prog = _worst_case_program(d)
    with _LOCK:  # the cached program is shared: data, solve and the solution in one step
        prog.Sigma.value = Sig / s
        prog.rho2.value = rho**2 / s
        prog.D.value = symmetric_part(A.T @ A)
        prog.sigma2.value = float(np.linalg.norm(A, 2) ** 2)
        out = _solve(prog.problem, solver, solver_options, CLARABEL_DEFAULT)
        S_worst, shift2 = s * symmetric_part(prog.S.value), s * float(prog.t.value)
    return WorstCaseResult(
        value=s * out["value"],
        S=S_worst,
        mean_shift2=shift2,
        status=out["status"],
        solver=solver.upper(),
        timings=out["timings"],
    )
