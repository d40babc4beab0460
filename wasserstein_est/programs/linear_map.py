r"""Theorems 1 and 2 as convex programs in cvxpy, solved by Clarabel by default.

Each component :math:`i` contributes the W2 cost of its linear map
(eq. (cost), eq. (eim)):

.. math::

    J_i(G_i, H_i) = \mathrm{tr}(A_i S_i A_i^T) = \|A_i F_i\|_F^2, \qquad
    A_i = [\,G_i + H_iC - I,\; -(H_iC - I),\; H_i\,], \quad F_i F_i^T = S_i,

with :math:`F_i` an eigendecomposition factor of the joint second moment
:math:`S_i` (so a singular :math:`S_i` works).  Writing
:math:`A_i F_i = G_i (E_1F_i) + H_i (E_2F_i) + (DF_i)` with
:math:`E_1 = [I, 0, 0]`, :math:`E_2 = [C, -C, I]`, :math:`D = [-I, I, 0]`,
the three products are precomputed in NumPy and enter as ``cp.Parameter``\ s,
so the problem is DPP: it is compiled once per shape ``(M, n, m)`` and new
data only re-solves.

- ``M = 1``: Theorem 1, the Kalman filter as a W2 program (:func:`solve_kalman_w2`).
- ``M > 1``: Theorem 2, the convex upper bound (ubound)/(rlxmin) summed over
  components (:func:`solve_gsf_bound`); its minimizer is the per-component
  Kalman gains (Hi), (Gi).  The sum is separable, so :func:`solve_gsf_bound` solves it as M programs of
  one component (:func:`~wasserstein_est.programs.linear_map.solve_per_component`); the joint program (shape ``(M, n, m)``) is kept and tested equal.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field
from functools import lru_cache

import cvxpy as cp
import numpy as np

from .._validation import PSD_RTOL, check_array, check_covariance
from ..types.gaussian import Gaussian, GaussianMixture
from ..errors import SolverFailedError
from ..updates.gsf import check_mixture_pair
from ..updates.kalman import kalman_gains
from ..linalg import psd_factor
from ..models.measurement import LinearMeasurement
from ..models.nonlinear import NonlinearMeasurement, component_models, per_component
from ..objectives.costs import joint_second_moment, linear_map_cost
from ..objectives.wasserstein import power_of_two_scale

DEFAULT_SOLVER = "CLARABEL"

#: Clarabel's tolerances for these confirmation programs.  The defaults (1e-8)
#: leave gain errors of ~1e-5 on the ill-conditioned instances; 1e-11 brings
#: every instance of problems/ to gain errors below 1e-7.
CLARABEL_TIGHT = {"tol_gap_abs": 1e-11, "tol_gap_rel": 1e-11, "tol_feas": 1e-11, "tol_ktratio": 1e-9}

#: Only a fully optimal status counts: SCS stopped after one iteration reports
#: "optimal_inaccurate" with gain errors of order one.
_OPTIMAL = {cp.OPTIMAL}


class LinearMapW2Program:
    r"""The DPP program :math:`\min \sum_i \|G_i P^{(1)}_i + H_i P^{(2)}_i + P^{(3)}_i\|_F^2`.

    Build once per shape ``(M, n, m)``; :meth:`solve` sets the parameters and
    re-solves without recompiling.  The cached programs are shared: :meth:`solve_with`
    sets the data and solves under the program's lock, so threads do not overwrite each
    other's parameters between the two.
    """

    def __init__(self, M: int, n: int, m: int):
        import threading

        self.lock = threading.RLock()
        self.shape = (M, n, m)
        N = 2 * n + m
        self.G = [cp.Variable((n, n), name=f"G{i}") for i in range(M)]
        self.H = [cp.Variable((n, m), name=f"H{i}") for i in range(M)]
        self.P1 = [cp.Parameter((n, N), name=f"E1F{i}") for i in range(M)]
        self.P2 = [cp.Parameter((m, N), name=f"E2F{i}") for i in range(M)]
        self.P3 = [cp.Parameter((n, N), name=f"DF{i}") for i in range(M)]
        terms = [
            cp.sum_squares(self.G[i] @ self.P1[i] + self.H[i] @ self.P2[i] + self.P3[i]) for i in range(M)
        ]
        self.problem = cp.Problem(cp.Minimize(cp.sum(terms)))
        if not self.problem.is_dpp():  # a programming error, not a user error
            raise AssertionError("LinearMapW2Program must be DPP")

    def set_data(self, factors: np.ndarray, C: np.ndarray) -> None:
        """Set the parameters from factors ``F_i`` (M, N, N) and C (m, n) or per component (M, m, n)."""
        M, n, m = self.shape
        for i in range(M):
            F = factors[i]
            Ci = C[i] if C.ndim == 3 else C
            Fx, Fe, Fn = F[:n], F[n : 2 * n], F[2 * n :]
            self.P1[i].value = Fx
            self.P2[i].value = Ci @ Fx - Ci @ Fe + Fn
            self.P3[i].value = Fe - Fx

    def solve_with(self, factors: np.ndarray, C: np.ndarray, solver: str = DEFAULT_SOLVER, **solver_options) -> dict:
        """:meth:`set_data` then :meth:`solve`, as one step under the program's lock."""
        with self.lock:
            self.set_data(factors, C)
            return self.solve(solver, **solver_options)

    def solve(self, solver: str = DEFAULT_SOLVER, **solver_options) -> dict:
        """Solve with the current data; returns status, objective, gains and timings."""
        opts = dict(CLARABEL_TIGHT) if solver == "CLARABEL" and not solver_options else dict(solver_options)
        t0 = time.perf_counter()
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            try:
                self.problem.solve(solver=solver, **opts)
            except cp.error.SolverError as exc:
                raise SolverFailedError(f"solver {solver} failed: {exc}", "solver_error") from None
        wall = time.perf_counter() - t0
        status = self.problem.status
        if status not in _OPTIMAL:
            # cvxpy's "solution may be inaccurate" warning is subsumed by this error
            raise SolverFailedError(f"solver {solver} returned status {status!r}", str(status))
        for w in caught:
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
        stats = self.problem.solver_stats
        solve_time = float(stats.solve_time) if stats and stats.solve_time is not None else float("nan")
        return {
            "status": str(status),
            "objective": float(self.problem.value),
            "G": np.stack([g.value for g in self.G]),
            "H": np.stack([h.value for h in self.H]),
            "solve_time": solve_time,
            "compile_time": max(wall - solve_time, 0.0) if np.isfinite(solve_time) else wall,
            "iterations": getattr(stats, "num_iters", None),
        }


@lru_cache(maxsize=32)
def _cached_program(M: int, n: int, m: int) -> LinearMapW2Program:
    return LinearMapW2Program(M, n, m)


def get_program(M: int, n: int, m: int, *, rebuild: bool = False) -> LinearMapW2Program:
    """The program for shape (M, n, m), built once and cached (``rebuild=True`` builds a fresh one)."""
    return LinearMapW2Program(M, n, m) if rebuild else _cached_program(M, n, m)


@dataclass(frozen=True)
class LinearMapResult:
    """Solution of a W2 linear-map program (Theorem 1 or the Theorem 2 bound)."""

    G: np.ndarray  #: (M, n, n) for the bound, (n, n) for Kalman
    H: np.ndarray  #: (M, n, m) for the bound, (n, m) for Kalman
    objective: float  #: the program's optimum, W2^2 (summed over components for the bound)
    status: str  #: the solver's status
    solver: str
    compile_time: float  #: seconds spent in cvxpy (canonicalization; small on DPP re-solves)
    solve_time: float  #: seconds reported by the solver
    reference_objective: float | None = None  #: closed-form objective, where the closed form applies
    objective_gap: float | None = None  #: objective - reference_objective
    gain_error: float | None = None  #: max |gain - closed-form gain| over G and H
    extras: dict = field(default_factory=dict)


def kalman_maps_closed_form(covs: np.ndarray, C: np.ndarray, R: np.ndarray):
    """Per-component closed-form maps (eqs. (Hi), (Gi)): G_i = I - H_i C (M, n, n) and H_i (M, n, m)."""
    H = kalman_gains(covs, C, R)
    return np.eye(covs.shape[-1]) - H @ C, H


def normal_equations_gains(S: np.ndarray, C: np.ndarray):
    r"""Best linear map for a general second moment ``S`` (any cross moment), by the normal equations.

    With :math:`\Theta = [G\; H]`, :math:`E = [E_1; E_2]` the stationarity of
    :math:`\mathrm{tr}((\Theta E + D) S (\Theta E + D)^T)` is
    :math:`\Theta (E S E^T) = -D S E^T`, solved by least squares (minimum-norm
    when :math:`E S E^T` is singular).  An independent NumPy reference for the
    program when the paper's closed form does not apply.
    """
    m, n = C.shape
    E1 = np.hstack([np.eye(n), np.zeros((n, n + m))])
    E2 = np.hstack([C, -C, np.eye(m)])
    D = np.hstack([-np.eye(n), np.eye(n), np.zeros((n, m))])
    E = np.vstack([E1, E2])
    lhs = E @ S @ E.T
    rhs = -(D @ S @ E.T)
    theta = np.linalg.lstsq(lhs, rhs.T, rcond=None)[0].T  # theta lhs = rhs, lhs symmetric
    return theta[:, :n], theta[:, n:]


def _result(out: dict, G, H, G_ref, H_ref, ref_obj: float, solver: str, extras: dict) -> LinearMapResult:
    return LinearMapResult(
        G=G,
        H=H,
        objective=out["objective"],
        status=out["status"],
        solver=solver,
        compile_time=out["compile_time"],
        solve_time=out["solve_time"],
        reference_objective=ref_obj,
        objective_gap=out["objective"] - ref_obj,
        gain_error=float(max(np.max(np.abs(G - G_ref)), np.max(np.abs(H - H_ref)))),
        extras={**extras, "iterations": out["iterations"]},
    )


def _check_kalman_w2_args(prior, meas) -> None:
    """solve_kalman_w2 takes a Gaussian and a LinearMeasurement; say what to use instead of anything else."""
    if isinstance(prior, GaussianMixture):
        raise ValueError(
            "prior must be a Gaussian; got a GaussianMixture: use solve_gsf_bound(prior_mixture, meas) "
            "for Theorem 2's program, or prior.component(i) for one component"
        )
    if not isinstance(prior, Gaussian):
        raise ValueError(f"prior must be a Gaussian (wasserstein_est.Gaussian); got {type(prior).__name__}")
    if isinstance(meas, NonlinearMeasurement):
        raise ValueError(
            "meas must be a LinearMeasurement; got a NonlinearMeasurement: use "
            "solve_gsf_bound(GaussianMixture([1.0], prior.mean[None], prior.cov[None]), meas, linearization=...), "
            "which linearizes it first"
        )
    if not isinstance(meas, LinearMeasurement):
        raise ValueError(f"meas must be a LinearMeasurement; got {type(meas).__name__}")
    meas.check_state_dim(prior.dim)


def _check_solver_name(solver) -> None:
    if not isinstance(solver, str):
        raise ValueError(f"solver must be a cvxpy solver name such as 'CLARABEL'; got {type(solver).__name__}")


def _unit(*magnitudes) -> float:
    """A power of two of the size of the data: scaling by it is exact."""
    return power_of_two_scale(*magnitudes)


#: The prior-mean term x x^T is dropped (the program solved about the origin) when it exceeds the
#: spread by this factor: its rounding would then swamp eight digits of the spread (and at
#: ``|x| ~ 1e154`` overflow); below it the program keeps the paper's moments as they are.
MEAN_SWAMP_RATIO = 1e8


def _mean_swamps(means: np.ndarray, spreads: np.ndarray) -> bool:
    """True when every spread is positive definite (unique minimizer) and some |x_i|^2 > ratio * |spread_i|."""
    eig = np.linalg.eigvalsh(spreads)
    top = np.max(np.abs(eig), axis=-1)
    if not np.all(eig[..., 0] > PSD_RTOL * top):
        return False
    ratio = np.max(np.abs(means), axis=-1) / np.sqrt(top)  # no squares: means may be 1e200
    return bool(np.any(ratio > np.sqrt(MEAN_SWAMP_RATIO)))


def solve_kalman_w2(
    prior: Gaussian,
    meas: LinearMeasurement,
    *,
    estimate_cov=None,
    cross_moment=None,
    solver: str = DEFAULT_SOLVER,
    rebuild: bool = False,
    **solver_options,
) -> LinearMapResult:
    r"""Theorem 1 as a program: :math:`\min_{G,H} \mathrm{tr}(A S A^T)` (eq. (cost)).

    Parameters
    ----------
    prior : Gaussian
        Prior mean and error covariance.
    meas : LinearMeasurement
    estimate_cov, cross_moment : array-like (n, n), optional
        See :func:`~wasserstein_est.joint_second_moment`.  With a
        non-zero ``cross_moment`` the paper's closed form no longer applies;
        the program still returns the best linear map, and the reference is
        the normal equations (:func:`~wasserstein_est.programs.linear_map.normal_equations_gains`).
    solver : str
        Any installed cvxpy solver name; Clarabel by default (with the tight
        tolerances :data:`~wasserstein_est.programs.linear_map.CLARABEL_TIGHT` unless ``solver_options`` are given).
    rebuild : bool
        Build a fresh problem instead of re-using the cached, compiled one.

    Returns
    -------
    LinearMapResult
        ``reference_objective``, ``objective_gap`` and ``gain_error`` compare
        with the closed form (eqs. (H), (G)) when ``cross_moment`` is zero
        and with the normal equations otherwise (``extras["reference"]``).

    Notes
    -----
    Units.  The program is solved on data divided by a power of two
    :math:`s` (exact) of the size of the data, :math:`x/s`, :math:`P/s^2`,
    :math:`R/s^2`: the gains are unchanged by this and the objective is
    multiplied back by :math:`s^2`, so the answer does not depend on the units
    (solver tolerances are absolute).  Origin.  Without a cross moment the
    optimum has :math:`G = I - HC`, which cancels the prior-estimate term
    whatever its mean; when that term's covariance is positive definite the
    minimizer is unique, and when the mean swamps it
    (:math:`\|\bar x\|^2 > 10^8 \|\Sigma\|`, :data:`~wasserstein_est.programs.linear_map.MEAN_SWAMP_RATIO`) the program is
    solved about the origin :math:`\bar x = 0` (a prior mean of 1e200 would
    otherwise overflow :math:`\bar x \bar x^T`).  The reported objective is the same.

    Raises
    ------
    ValueError
        If ``prior`` is not a :class:`~wasserstein_est.Gaussian` or ``meas``
        not a :class:`~wasserstein_est.LinearMeasurement` (the message names
        the function to use instead), or on mismatched dimensions.
    SolverFailedError
        If the solver errors or returns a non-optimal status.

    Examples
    --------
    >>> import wasserstein_est as we
    >>> prior = we.Gaussian([0.0, 1.0], [[2.0, 0.5], [0.5, 1.0]])
    >>> meas = we.LinearMeasurement([[1.0, 0.0]], [[0.5]])
    >>> res = we.solve_kalman_w2(prior, meas)
    >>> res.status, res.H.round(6).tolist()
    ('optimal', [[0.8], [0.2]])
    >>> bool(res.gain_error < 1e-6)   # against the closed form, eq. (H)
    True
    """
    _check_kalman_w2_args(prior, meas)
    _check_solver_name(solver)
    n, m = prior.dim, meas.dim_meas
    spread = None if estimate_cov is None else check_covariance(estimate_cov, "estimate_cov", dim=n)
    if spread is not None and spread.shape != (n, n):
        raise ValueError(f"estimate_cov must have shape ({n}, {n}); got {spread.shape}")
    X = None if cross_moment is None else check_array(cross_moment, "cross_moment", shape=(n, n))
    orthogonal = X is None or not np.any(X)
    spread_eff = prior.cov if spread is None else spread
    centre = orthogonal and _mean_swamps(prior.mean[None], spread_eff[None])
    mean = np.zeros(n) if centre else prior.mean
    s = _unit(float(np.max(np.abs(mean))), *(np.sqrt(float(np.max(np.abs(a)))) for a in
              (prior.cov, spread_eff, np.zeros(1) if X is None else X)))
    u = _measurement_unit(meas.C[None], prior.cov[None], meas.R[None])
    Cs = meas.C * (s / u)  # y / u = (C s / u)(x / s) + n / u: exact (powers of two)
    try:
        prior_s = Gaussian(mean / s, prior.cov / s / s)
        meas_s = LinearMeasurement(Cs, meas.R / u / u)
        S = joint_second_moment(prior_s, meas_s, estimate_cov=None if spread is None else spread / s / s,
                                cross_moment=None if X is None else X / s / s)
    except ValueError as exc:
        if not np.all(np.isfinite(np.outer(mean / s, mean / s))):
            raise ValueError(f"prior mean is too large for float64 in this program (max |x| = "
                             f"{np.max(np.abs(prior.mean)):.3g})") from None
        raise exc
    prog = get_program(1, n, m, rebuild=rebuild)
    out = prog.solve_with(psd_factor(S)[None], Cs, solver, **solver_options)
    if orthogonal:
        G_ref, H_ref = (a[0] for a in kalman_maps_closed_form(prior_s.cov[None], Cs, meas_s.R))
        ref_name = "closed form, eqs. (H), (G)"
    else:
        G_ref, H_ref = normal_equations_gains(S, Cs)
        ref_name = "normal equations"
    ref_obj = linear_map_cost(G_ref, H_ref, Cs, S)
    _check_accuracy(out, ref_obj, solver)
    out["objective"] = out["objective"] * s * s
    H, H_ref = out["H"][0] * (s / u), H_ref * (s / u)  # gains back in the user's units
    extras = {"reference": ref_name, "G_reference": G_ref, "H_reference": H_ref, "scale": s,
              "measurement_scale": u, "centred": bool(centre)}
    return _result(out, out["G"][0], H, G_ref, H_ref, ref_obj * s * s, solver, extras)


#: The solver's objective must be within this relative distance of the reference (closed form or normal
#: equations, on the same scaled data): Clarabel's tight tolerances give ~1e-12; a status "optimal" with an
#: objective 15 % or 57 % off (seen at C = 1e-150 before the measurement was scaled) is refused.
OBJECTIVE_RTOL = 1e-6


def _check_accuracy(out: dict, ref_obj: float, solver: str) -> None:
    """SolverFailedError (status "inaccurate") when an "optimal" objective is not the reference's."""
    gap = abs(out["objective"] - ref_obj)
    if not gap <= OBJECTIVE_RTOL * max(abs(ref_obj), 1e-300):
        raise SolverFailedError(
            f"solver {solver} returned status {out['status']!r} with objective {out['objective']:.10g} on the scaled "
            f"data, but the reference optimum is {ref_obj:.10g} (relative gap {gap / max(abs(ref_obj), 1e-300):.2g} "
            f"> {OBJECTIVE_RTOL:g}); the answer is not used", "inaccurate")


def _measurement_unit(C: np.ndarray, covs: np.ndarray, R: np.ndarray) -> float:
    r"""A power of two of the measurement's size, :math:`\sqrt{\max(|C P C^T|, |R|)}` over the components."""
    with np.errstate(over="ignore", invalid="ignore"):
        CPC = np.einsum("kij,kjl,kml->kim", C, covs, C)
    size = float(np.max(np.abs(CPC))) if np.all(np.isfinite(CPC)) else np.inf
    if not np.isfinite(size):  # C P C^T overflows: the size from the factors' magnitudes
        return _unit(float(np.max(np.abs(C))) * np.sqrt(float(np.max(np.abs(covs)))), np.sqrt(float(np.max(np.abs(R)))))
    return _unit(np.sqrt(size), np.sqrt(float(np.max(np.abs(R)))))


def solve_per_component(factors: np.ndarray, C: np.ndarray, solver: str = DEFAULT_SOLVER, rebuild: bool = False,
                        **solver_options) -> dict:
    r"""The bound :math:`\min \sum_i J_i(G_i, H_i)` as M programs of one component each.

    The bound is separable: component :math:`i`'s term depends on :math:`(G_i, H_i)` alone, so its minimum is
    the sum of the M minima of Theorem 1's program (``LinearMapW2Program`` of shape ``(1, n, m)``, compiled
    once and re-solved with each component's parameters).  At M = 100, n = 50, m = 5 the joint program took
    ~30 s to compile and ~24 s to solve (Clarabel), the M solves ~0.2 s each and one compile of 0.3 s
    (``benchmarks/bench_gsf_bound_split.py``); the joint program is tested equal.

    Parameters
    ----------
    factors : ndarray (M, N, N)
        Factors :math:`F_i` of the joint second moments (``N = 2n + m``).
    C : ndarray (M, m, n)
        Per-component sensor matrices.

    Returns
    -------
    dict
        As the ``solve`` method of ``LinearMapW2Program``, with the objectives, times and iterations summed over the
        components and the gains stacked (M, ...); the status is "optimal" only when every component's is.

    Raises
    ------
    SolverFailedError
        If any component's solve fails (the message names the component).
    """
    M = factors.shape[0]
    n, m = C.shape[-1], C.shape[-2]
    prog = get_program(1, n, m, rebuild=rebuild)
    outs = []
    for i in range(M):
        try:
            outs.append(prog.solve_with(factors[i : i + 1], C[i : i + 1], solver, **solver_options))
        except SolverFailedError as exc:
            raise SolverFailedError(f"component {i}: {exc}", exc.status) from None
    its = [o["iterations"] for o in outs]
    return {
        "status": outs[0]["status"],
        "objective": float(sum(o["objective"] for o in outs)),
        "G": np.concatenate([o["G"] for o in outs]),
        "H": np.concatenate([o["H"] for o in outs]),
        "solve_time": float(sum(o["solve_time"] for o in outs)),
        "compile_time": float(sum(o["compile_time"] for o in outs)),
        "iterations": None if any(k is None for k in its) else int(sum(its)),
    }


def solve_gsf_bound(
    prior_mixture: GaussianMixture,
    meas,
    *,
    linearization: str = "unscented",
    unscented_params: dict | None = None,
    solver: str = DEFAULT_SOLVER,
    rebuild: bool = False,
    **solver_options,
) -> LinearMapResult:
    r"""Theorem 2's convex bound: :math:`\min \sum_i \mathrm{tr}(A_i S_i A_i^T)`, solved component by component.

    Each component's joint second moment uses the latent variable
    :math:`z_i^- \sim \mathcal N(x_i, P_i)` and the orthogonality condition
    (eq. (Exe3)).  The minimizer is the per-component Kalman gains,
    eqs. (Hi), (Gi); the result compares with them.  A nonlinear sensor is
    linearized per component first (``linearization``), so that component
    :math:`i` uses its own :math:`C_i` and :math:`R_i` (sigma points set by
    ``unscented_params``, as in :func:`~wasserstein_est.gsf_update`).

    The bound is separable (term :math:`i` depends on :math:`(G_i, H_i)` alone), so it is solved as M
    one-component programs (:func:`~wasserstein_est.programs.linear_map.solve_per_component`; equal to the
    joint program, 3x faster at M = 100, n = 50, m = 5).

    Like :func:`solve_kalman_w2`, the program is solved on data divided by a
    power of two of its size (objective multiplied back), and about the
    origin when every :math:`P_i` is positive definite (the minimizer is then
    unique and does not depend on the means).

    Parameters
    ----------
    prior_mixture : GaussianMixture
        M components of dimension n.
    meas : LinearMeasurement or NonlinearMeasurement
    linearization : {"unscented", "first-order"}
        For a nonlinear sensor (see :func:`~wasserstein_est.linearize`).
    unscented_params : dict, optional
        Sigma-point parameters ``alpha``, ``beta``, ``kappa``.
    solver : str
        Any installed cvxpy solver name; Clarabel by default.
    rebuild : bool
        Build a fresh problem instead of re-using the cached, compiled one.
    **solver_options
        Passed to the cvxpy solver.

    Returns
    -------
    LinearMapResult
        ``G`` (M, n, n), ``H`` (M, n, m), ``objective`` (the bound (ubound));
        ``reference_objective``, ``objective_gap`` and ``gain_error`` compare
        with the per-component Kalman maps, eqs. (Hi), (Gi).

    Raises
    ------
    ValueError
        On malformed input (a prior that is not a GaussianMixture, a sensor of
        the wrong dimension, bad ``linearization`` or ``unscented_params``).
    SolverFailedError
        If the solver errors or returns a non-optimal status.

    Examples
    --------
    >>> import numpy as np
    >>> import wasserstein_est as we
    >>> mix = we.GaussianMixture([0.5, 0.5], [[-1.0, 0.0], [1.0, 0.0]], [np.eye(2), 2 * np.eye(2)])
    >>> meas = we.LinearMeasurement([[1.0, 0.0]], [[0.5]])
    >>> res = we.solve_gsf_bound(mix, meas)
    >>> res.status, res.H.shape, round(res.objective, 6)
    ('optimal', (2, 2, 1), 3.733333)
    >>> bool(np.isclose(res.objective, we.gsf_bound_objective(res.H, mix, meas)))
    True
    """
    check_mixture_pair(prior_mixture, meas)
    _check_solver_name(solver)
    M, n, m = prior_mixture.n_components, prior_mixture.dim, meas.dim_meas
    C, R = per_component(M, *component_models(prior_mixture.means, prior_mixture.covs, meas, linearization,
                                               unscented_params)[:2])
    covs = prior_mixture.covs
    centre = _mean_swamps(prior_mixture.means, covs)
    means = np.zeros_like(prior_mixture.means) if centre else prior_mixture.means
    s = _unit(float(np.max(np.abs(means))), np.sqrt(float(np.max(np.abs(covs)))))
    u = _measurement_unit(C, covs, R)
    Cs, Rs, covs_s = C * (s / u), R / u / u, covs / s / s  # exact (powers of two)
    S = np.stack([joint_second_moment(Gaussian(means[i] / s, covs_s[i]), LinearMeasurement(Cs[i], Rs[i]))
                  for i in range(M)])
    out = solve_per_component(psd_factor(S), Cs, solver, rebuild, **solver_options)
    G_ref, H_ref = kalman_maps_closed_form(covs_s, Cs, Rs)
    ref_obj = float(sum(linear_map_cost(G_ref[i], H_ref[i], Cs[i], S[i]) for i in range(M)))
    _check_accuracy(out, ref_obj, solver)
    out["objective"] = out["objective"] * s * s
    return _result(out, out["G"], out["H"] * (s / u), G_ref, H_ref * (s / u), ref_obj * s * s, solver,
                   {"reference": "closed form, eqs. (Hi), (Gi)", "scale": s, "measurement_scale": u,
                    "centred": centre})
