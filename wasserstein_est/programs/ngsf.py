r"""The nGSF update: the paper's Algorithm 2, problem (costmod), with CasADi.

.. math::

    \hat J = \min_{\{\lambda_i, H_i\}} \sum_{i=1}^M \lambda_i\,
        \mathrm{tr}\{(H_iC - I) P_i (H_iC - I)^T + H_i R H_i^T\}
    \quad \text{s.t.} \quad \sum_i \lambda_i = 1,\; \lambda_i \ge 0,

warm-started at the GSF (Kalman gains, Bayes weights).  The posterior has
means :math:`x_i + H_i(y - Cx_i)`, Joseph-form covariances and the optimized
weights.

A structural fact
-----------------
For fixed gains the objective is linear in :math:`\lambda`, and
:math:`J_i(H_i) \ge J_i(K_i) = \mathrm{tr} P_i^+` with :math:`K_i` the Kalman
gain.  Hence the global optimum of (costmod) puts **all weight on the single
component whose Kalman posterior covariance has the smallest trace**:
:math:`\hat J = \min_i \mathrm{tr} P_i^+` (:func:`ngsf_analytic_optimum`).
The optimum does not depend on the measurement ``y`` or on the prior
weights: (costmod) measures the spread of each component's error about its
own mean, not the mixture's error about the truth.  The paper calls nGSF "a
local search in the vicinity" of the GSF; the ``trust_region`` option
:math:`\mathrm{KL}(\lambda \,\|\, \lambda^{GSF}) \le \rho` makes that explicit:
``rho = 0`` gives the GSF, ``rho = None`` the paper's problem.

Build once
----------
The NLP is built once per ``(M, n, m, method, trust region, options)`` with
the data as parameters ``p`` and re-used; a call only passes ``x0``, ``p``
and bounds.  Bounds on :math:`\lambda` are variable bounds (``lbx/ubx``): as
general constraints Ipopt may relax them and the bilinear problem becomes
unbounded below.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass
from functools import lru_cache

import casadi as ca
import numpy as np
from scipy.optimize import minimize

from .._interrupt import InterruptGuard
from ..types.gaussian import GaussianMixture
from ..errors import NGSFFallbackWarning
from ..updates.gsf import check_mixture_pair, gsf_step
from ..updates.kalman import joseph_covariance, kalman_gains
from ..models.nonlinear import component_models, per_component
from ..objectives.costs import costs_per_component
from ..objectives.wasserstein import power_of_two_scale

METHODS = ("ipopt", "sqpmethod", "slsqp")

#: Added inside the logarithm of the KL constraint so that a weight at its bound 0
#: evaluates to 0 * log(1e-300) = 0; the KL it reports differs from the exact one by
#: less than 1e-300 per component.
_KL_FLOOR = 1e-300

#: Largest ``|sum(lambda) - 1|`` accepted from a solver before the result counts as failed.
WEIGHT_SUM_TOL = 1e-6

#: Size limits per method (measured on the 2-core machine; beyond them :func:`~wasserstein_est.ngsf_update`
#: refuses rather than run for minutes).  N = M (nm + 1) variables.  ``"ipopt"``: the exact
#: Hessian has M dense blocks of (nm + 1)^2 entries; M (nm + 1)^2 <= 1e5 and N <= 3000
#: (M = 1000 at n = 2, m = 1: ~3 s; M = 5 at n = m = 10: ~1.5 s; n = m = 20, M = 2: 7 s,
#: refused).  ``"sqpmethod"`` (limited-memory) and ``"slsqp"``: dense quasi-Newton QPs in
#: all N variables, O(N^3) per iteration: N <= 500 (sqpmethod; M = 100 at n = m = 2) and
#: N <= 250 (slsqp; N = 150 ~3 s, N = 300 took 13 s).
SIZE_LIMITS = {
    "ipopt": {"M (n m + 1)^2": 100_000, "M (n m + 1) variables": 3_000},
    "sqpmethod": {"M (n m + 1) variables": 500},
    "slsqp": {"M (n m + 1) variables": 250},
}


def problem_size(M: int, n: int, m: int) -> dict:
    """The size measures :data:`~wasserstein_est.programs.ngsf.SIZE_LIMITS` bounds: the variables M (nm+1) and the Hessian's M (nm+1)^2."""
    return {"M (n m + 1) variables": M * (n * m + 1), "M (n m + 1)^2": M * (n * m + 1) ** 2}


def check_problem_size(M: int, n: int, m: int, method: str) -> None:
    """Raise ValueError when (M, n, m) exceeds :data:`~wasserstein_est.programs.ngsf.SIZE_LIMITS` for ``method``."""
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}; got {method!r}")
    sizes = problem_size(M, n, m)
    for measure, limit in SIZE_LIMITS[method].items():
        if sizes[measure] > limit:
            raise ValueError(
                f"nGSF with method={method!r} is limited to {measure} <= {limit}; (M, n, m) = ({M}, {n}, {m}) "
                f"gives {sizes[measure]}: reduce the mixture first (reduce_mixture) or use method='ipopt'"
            )


@dataclass(frozen=True)
class NGSFResult:
    """Outcome of one nGSF update."""

    posterior: GaussianMixture  #: the nGSF posterior (the GSF posterior when ``fallback``)
    weights: np.ndarray  #: optimized weights lambda_i (M,)
    gains: np.ndarray  #: optimized gains H_i (M, n, m)
    objective: float  #: (costmod) at the returned weights and gains
    gsf_objective: float  #: (costmod) at the warm start (GSF weights, Kalman gains)
    status: str  #: the solver's return status
    iterations: int  #: solver iterations
    success: bool  #: the solver reported success
    fallback: bool  #: True when the GSF posterior was returned because the solver failed
    method: str
    solve_time: float  #: seconds in the solver call
    weight_sum_error: float  #: ``|sum(lambda) - 1|`` as the solver returned it, before normalization


def ngsf_analytic_optimum(prior_mixture: GaussianMixture, meas, linearization: str = "unscented",
                          unscented_params: dict | None = None) -> tuple[float, int]:
    r"""Global optimum of (costmod): :math:`(\min_i \mathrm{tr} P_i^+,\ \arg\min_i)` with Kalman gains.

    Problem (costmod) is linear in the weights for fixed gains and each
    :math:`J_i` is smallest at the Kalman gain, so the optimum puts all weight
    on the component with the smallest posterior trace, whatever ``y``.

    Parameters
    ----------
    prior_mixture : GaussianMixture
    meas : LinearMeasurement or NonlinearMeasurement
    linearization, unscented_params
        For a nonlinear sensor, as in :func:`~wasserstein_est.gsf_update`.

    Returns
    -------
    value : float
        :math:`\min_i \mathrm{tr} P_i^+`, the optimal objective.
    index : int
        The component carrying all the weight.

    Raises
    ------
    ValueError
        If the prior is not a GaussianMixture or the sensor does not match it.

    Examples
    --------
    >>> import numpy as np
    >>> import wasserstein_est as we
    >>> mix = we.GaussianMixture([0.5, 0.5], [[-1.0, 0.0], [1.0, 0.0]], [np.eye(2), 2 * np.eye(2)])
    >>> meas = we.LinearMeasurement([[1.0, 0.0]], [[0.5]])
    >>> value, i = we.ngsf_analytic_optimum(mix, meas)
    >>> round(value, 6), i
    (1.333333, 0)
    """
    check_mixture_pair(prior_mixture, meas)
    C, R, _ = component_models(prior_mixture.means, prior_mixture.covs, meas, linearization, unscented_params)
    K = kalman_gains(prior_mixture.covs, C, R)
    J = costs_per_component(K, prior_mixture.covs, C, R)
    i = int(np.argmin(J))
    return float(J[i]), i


class _SymbolicNGSF:
    """Symbolic (costmod) with data as parameters; shared by all methods."""

    def __init__(self, M: int, n: int, m: int, trust_region: bool):
        self.M, self.n, self.m, self.trust_region = M, n, m, trust_region
        nh = n * m
        x = ca.SX.sym("x", M * nh + M)
        p = ca.SX.sym("p", M * (n * n + m * n + m * m) + M + 1)
        oc, orr = M * n * n, M * (n * n + m * n)  # offsets of the C_i and R_i blocks
        logw_ref = p[M * (n * n + m * n + m * m) : M * (n * n + m * n + m * m) + M]
        rho = p[-1]
        lam = x[M * nh :]
        eye = ca.SX.eye(n)
        f = 0
        for i in range(M):
            H = ca.reshape(x[i * nh : (i + 1) * nh], n, m)
            P = ca.reshape(p[i * n * n : (i + 1) * n * n], n, n)
            C = ca.reshape(p[oc + i * m * n : oc + (i + 1) * m * n], m, n)
            R = ca.reshape(p[orr + i * m * m : orr + (i + 1) * m * m], m, m)
            A = ca.mtimes(H, C) - eye
            J = ca.trace(ca.mtimes([A, P, A.T])) + ca.trace(ca.mtimes([H, R, H.T]))
            f += lam[i] * J
        g = [ca.sum1(lam) - 1]
        if trust_region:
            kl = ca.sum1(lam * (ca.log(lam + _KL_FLOOR) - logw_ref))
            g.append(kl - rho)
        self.x, self.p, self.f, self.g = x, p, f, ca.vertcat(*g)
        self.n_g = len(g)

    def pack_p(self, covs, C, R, logw_ref, rho) -> np.ndarray:
        """Parameters in CasADi's column-major layout; C (M, m, n) and R (M, m, m) per component."""
        cm = lambda a: np.transpose(a, (0, 2, 1)).ravel()  # noqa: E731  (column-major per matrix)
        return np.concatenate([cm(covs), cm(C), cm(R), logw_ref, [rho]])

    def pack_x(self, gains, lam) -> np.ndarray:
        return np.concatenate([np.transpose(gains, (0, 2, 1)).ravel(), lam])

    def unpack_x(self, x):
        M, n, m = self.M, self.n, self.m
        x = np.asarray(x, dtype=float).ravel()
        gains = np.transpose(x[: M * n * m].reshape(M, m, n), (0, 2, 1))
        return gains, x[M * n * m :]


class NGSFSolver:
    r"""A prebuilt nGSF solver for one shape ``(M, n, m)`` and one method.

    Parameters
    ----------
    M, n, m : int
        Components, state and measurement dimensions.
    method : {"ipopt", "sqpmethod", "slsqp"}
        CasADi's Ipopt interface (default), CasADi's SQP method (``qrqp`` QP
        solver, limited-memory Hessian), or scipy's SLSQP with CasADi
        gradients.
    trust_region : bool
        Include the constraint :math:`KL(\lambda \| \lambda^{GSF}) \le \rho`.
    max_iter : int
        Iteration limit.
    tol : float
        Convergence tolerance passed to the method.
    """

    def __init__(
        self, M: int, n: int, m: int, *, method: str = "ipopt", trust_region: bool = False,
        max_iter: int = 500, tol: float = 1e-10,
    ):
        check_problem_size(M, n, m, method)
        max_iter, tol = _check_limits(max_iter, tol)
        self.method = method
        self.sym = _SymbolicNGSF(M, n, m, trust_region)
        self.max_iter, self.tol = max_iter, tol
        s = self.sym
        nlp = {"x": s.x, "p": s.p, "f": s.f, "g": s.g}
        if method == "ipopt":
            opts = {
                "print_time": False,
                "ipopt.print_level": 0,
                "ipopt.sb": "yes",
                "ipopt.max_iter": max_iter,
                "ipopt.tol": tol,
            }
            if trust_region:
                opts["ipopt.bound_relax_factor"] = 0.0  # keep iterates inside lambda >= 0 for the log
            self._nlp = ca.nlpsol("ngsf_ipopt", "ipopt", nlp, opts)
        elif method == "sqpmethod":
            opts = {
                "print_time": False,
                "print_header": False,
                "print_iteration": False,
                "print_status": False,
                "qpsol": "qrqp",
                "qpsol_options": {"print_iter": False, "print_header": False, "print_info": False, "error_on_fail": False},
                "hessian_approximation": "limited-memory",
                "max_iter": max_iter,
                "tol_pr": tol,
                "tol_du": tol,
                "error_on_fail": False,
            }
            self._nlp = ca.nlpsol("ngsf_sqp", "sqpmethod", nlp, opts)
        else:
            self._f = ca.Function("f", [s.x, s.p], [s.f, ca.gradient(s.f, s.x)])
            self._g = ca.Function("g", [s.x, s.p], [s.g, ca.jacobian(s.g, s.x)])

    def solve(self, x0, p, lbx, ubx) -> tuple[np.ndarray, str, int, bool]:
        """Run the method; returns (x, status, iterations, success)."""
        n_g = self.sym.n_g
        lbg = np.concatenate([[0.0], [-np.inf] * (n_g - 1)])
        ubg = np.zeros(n_g)
        if self.method in ("ipopt", "sqpmethod"):
            sol = self._nlp(x0=x0, p=p, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
            st = self._nlp.stats()
            return np.array(sol["x"]).ravel(), str(st["return_status"]), int(st.get("iter_count", -1)), bool(st["success"])
        fun = lambda x: tuple(np.array(v, dtype=float) for v in self._f(x, p))  # noqa: E731
        cons = [
            {"type": "eq", "fun": lambda x: float(self._g(x, p)[0][0]),
             "jac": lambda x: np.array(self._g(x, p)[1], dtype=float)[0]},
        ]
        if n_g > 1:
            cons.append({"type": "ineq", "fun": lambda x: -float(self._g(x, p)[0][1]),
                         "jac": lambda x: -np.array(self._g(x, p)[1], dtype=float)[1]})
        bounds = list(zip(np.where(np.isfinite(lbx), lbx, None), np.where(np.isfinite(ubx), ubx, None)))
        res = minimize(
            lambda x: fun(x)[0].item(), x0, jac=lambda x: fun(x)[1].ravel(), method="SLSQP",
            bounds=bounds, constraints=cons, options={"maxiter": self.max_iter, "ftol": self.tol},
        )
        return np.asarray(res.x, dtype=float), str(res.message), int(res.nit), bool(res.success)


def _check_limits(max_iter, tol) -> tuple[int, float]:
    """Validate the iteration limit and tolerance (CasADi would print its option list and raise)."""
    if isinstance(max_iter, bool) or not isinstance(max_iter, (int, np.integer)) or max_iter < 1:
        raise ValueError(f"max_iter must be a positive integer; got {max_iter!r}")
    if (isinstance(tol, bool) or not isinstance(tol, (int, float, np.integer, np.floating))
            or not np.isfinite(tol) or tol <= 0):
        raise ValueError(f"tol must be a finite number > 0; got {tol!r}")
    return int(max_iter), float(tol)


@lru_cache(maxsize=64)
def _cached_solver(M: int, n: int, m: int, method: str, trust_region: bool, max_iter: int, tol: float) -> NGSFSolver:
    return NGSFSolver(M, n, m, method=method, trust_region=trust_region, max_iter=max_iter, tol=tol)


def get_ngsf_solver(
    M: int, n: int, m: int, method: str = "ipopt", trust_region: bool = False, max_iter: int = 500,
    tol: float = 1e-10,
) -> NGSFSolver:
    """The prebuilt solver for this shape and configuration (built on first use, then cached)."""
    return _cached_solver(int(M), int(n), int(m), str(method), bool(trust_region), int(max_iter), float(tol))


get_ngsf_solver.cache_clear = _cached_solver.cache_clear


def ngsf_update(
    prior_mixture: GaussianMixture,
    meas,
    y,
    *,
    trust_region: float | None = None,
    linearization: str = "unscented",
    unscented_params: dict | None = None,
    method: str = "ipopt",
    max_iter: int = 500,
    tol: float = 1e-10,
    solver: NGSFSolver | None = None,
) -> NGSFResult:
    r"""nGSF measurement update (the paper's Algorithm 2, problem (costmod)).

    Parameters
    ----------
    prior_mixture : GaussianMixture
    meas : LinearMeasurement or NonlinearMeasurement
        A nonlinear sensor is linearized per component (``linearization``);
        (costmod) then uses each component's :math:`C_i` and :math:`R_i`.
    y : array-like (m,)
        Also a column (m, 1), or a scalar when m = 1.
    trust_region : float or None
        ``None`` (default): the paper's problem, no bound on the weights.
        ``rho >= 0``: add :math:`\sum_i \lambda_i \log(\lambda_i/\lambda_i^{GSF}) \le \rho`;
        ``rho = 0`` fixes the weights at the GSF's (and the gains then
        converge to the Kalman gains: the GSF).
    linearization, unscented_params
        For a nonlinear sensor, as in :func:`~wasserstein_est.gsf_update`.
    method : {"ipopt", "sqpmethod", "slsqp"}
    max_iter : int
        Iteration limit, a positive integer.
    tol : float
        Convergence tolerance (> 0), applied to the problem with the
        covariances divided by a power of two of their size, so it means the
        same in any units.
    solver : NGSFSolver, optional
        A prebuilt solver to use instead of the cached one.

    Returns
    -------
    NGSFResult
        If the solver fails (or returns weights off the simplex by more
        than :data:`~wasserstein_est.programs.ngsf.WEIGHT_SUM_TOL`), ``fallback`` is True, the posterior is
        the GSF posterior, the status is recorded and an
        :class:`NGSFFallbackWarning` is issued; this function does not raise
        on solver failure and never returns NaN.

        Cost: an NLP per call.  Profiled over 150 filter steps (M = 5, n = 2, scalar sensor): ~60 % of
        the time is Ipopt inside CasADi's ``nlpsol`` call, the rest packing the parameters and the GSF
        start; ~70 times a Kalman step (1.5-4 ms by load; ``benchmarks/bench_long_runs.py``), so 1e5 steps of
        :func:`~wasserstein_est.run_filter` take minutes (its ``progress`` option reports them).

    Raises
    ------
    ValueError
        On malformed input, a ``solver`` that is not an :class:`~wasserstein_est.programs.ngsf.NGSFSolver`,
        invalid ``max_iter`` / ``tol``, or a problem beyond
        :data:`~wasserstein_est.programs.ngsf.SIZE_LIMITS` for ``method`` (Ipopt: M (nm+1)^2 <= 1e5 and
        M (nm+1) <= 3000, e.g. M = 1000 components of a 2-state,
        1-measurement model in about 3 s per update; sqpmethod: M (nm+1) <= 500;
        slsqp: M (nm+1) <= 250).
    KeyboardInterrupt
        On Ctrl-C (SIGINT) during the solve, even though CasADi swallows it
        inside Ipopt: an interrupted solve is never returned as a result.

    Notes
    -----
    The solver's weights are clipped at 0 and divided by their sum (the
    deviation is recorded in ``weight_sum_error``).  See the module
    docstring for where the optimum of (costmod) lies.

    Examples
    --------
    The weights collapse onto the component of smallest posterior trace (here 0),
    whatever the measurement:

    >>> import numpy as np
    >>> import wasserstein_est as we
    >>> mix = we.GaussianMixture([0.5, 0.5], [[-1.0, 0.0], [1.0, 0.0]], [np.eye(2), 2 * np.eye(2)])
    >>> meas = we.LinearMeasurement([[1.0, 0.0]], [[0.5]])
    >>> res = we.ngsf_update(mix, meas, [0.3])
    >>> res.weights.round(6).tolist(), res.fallback
    ([1.0, 0.0], False)
    """
    if solver is not None and not isinstance(solver, NGSFSolver):
        raise ValueError(
            f"solver must be a prebuilt NGSFSolver or None; got {type(solver).__name__} {solver!r} "
            "(to choose the algorithm pass method='ipopt', 'sqpmethod' or 'slsqp')"
        )
    max_iter, tol = _check_limits(max_iter, tol)
    gsf = gsf_step(prior_mixture, meas, y, linearization=linearization, unscented_params=unscented_params)
    if trust_region is not None and (
        isinstance(trust_region, bool) or not isinstance(trust_region, (int, float, np.floating))
        or not np.isfinite(trust_region) or trust_region < 0
    ):
        raise ValueError(f"trust_region must be None or a finite rho >= 0; got {trust_region!r}")
    M, n, m = prior_mixture.n_components, prior_mixture.dim, meas.dim_meas
    use_kl = trust_region is not None and trust_region > 0
    if solver is None:
        check_problem_size(M, n, m, method)
        solver = get_ngsf_solver(M, n, m, method, use_kl, max_iter, tol)
    sym = solver.sym
    if (sym.M, sym.n, sym.m, sym.trust_region) != (M, n, m, use_kl):
        raise ValueError(
            f"solver was built for (M, n, m, trust_region) = {(sym.M, sym.n, sym.m, sym.trust_region)}; "
            f"this update needs {(M, n, m, use_kl)}"
        )
    lam0 = gsf.posterior.weights
    K = gsf.gains
    logw_ref = np.maximum(gsf.log_weights, np.log(_KL_FLOOR))
    # Units: the solver sees the state in units s (P_i / s^2, s^2 a power of two of the size of P) and the
    # measurement in units u (C_i s / u, R_i / u^2, u^2 a power of two of the size of C P C^T and R), all
    # exact; its gains are H_i u / s, and the tolerances, which are absolute, mean the same at any scale.
    C_i, R_i = per_component(M, gsf.C, gsf.R)
    s = power_of_two_scale(np.sqrt(float(np.max(np.abs(prior_mixture.covs)))))
    with np.errstate(over="ignore", invalid="ignore"):
        CPC = np.einsum("kij,kjl,kml->kim", C_i, prior_mixture.covs, C_i)
    size = float(np.max(np.abs(CPC))) if np.all(np.isfinite(CPC)) else np.finfo(float).max
    u = power_of_two_scale(np.sqrt(size), np.sqrt(float(np.max(np.abs(R_i)))))
    ratio = s / u
    p = sym.pack_p(prior_mixture.covs / s / s, C_i * ratio, R_i / u / u, logw_ref, float(trust_region or 0.0))
    x0 = sym.pack_x(K / ratio, lam0)
    lbx = np.concatenate([np.full(M * n * m, -np.inf), np.zeros(M)])
    ubx = np.concatenate([np.full(M * n * m, np.inf), np.ones(M)])
    if trust_region == 0:
        lbx[M * n * m :] = lam0
        ubx[M * n * m :] = lam0
    gsf_obj = float(lam0 @ costs_per_component(K, prior_mixture.covs, gsf.C, gsf.R))
    t0 = time.perf_counter()
    # CasADi swallows a Ctrl-C inside Ipopt (the solve goes on, or fails with
    # NonIpopt_Exception_Thrown); the guard raises KeyboardInterrupt instead of a fallback.
    with InterruptGuard():
        try:
            x, status, iters, success = solver.solve(x0, p, lbx, ubx)
        except Exception as exc:  # CasADi raises RuntimeError, scipy ValueError: recorded, never raised mid-run
            x, status, iters, success = x0, f"error: {type(exc).__name__}: {exc}", 0, False
    elapsed = time.perf_counter() - t0
    gains, lam = sym.unpack_x(x)
    gains = gains * ratio  # back in the user's units
    finite = bool(np.all(np.isfinite(gains)) and np.all(np.isfinite(lam)))
    sum_err = float(abs(np.sum(lam) - 1.0)) if finite else float("inf")
    if success and finite and sum_err <= WEIGHT_SUM_TOL:
        lam = np.clip(lam, 0.0, None)
        lam = lam / lam.sum()
        means = prior_mixture.means + np.einsum("ijk,ik->ij", gains, gsf.batch.innovations)
        covs = joseph_covariance(prior_mixture.covs, gains, gsf.C, gsf.R)
        post = GaussianMixture._trusted(lam, means, covs)
        obj = float(lam @ costs_per_component(gains, prior_mixture.covs, gsf.C, gsf.R))
        return NGSFResult(post, lam, gains, obj, gsf_obj, status, iters, True, False, method, elapsed, sum_err)
    warnings.warn(
        f"nGSF ({method}) failed with status {status!r} (weight-sum error {sum_err:.3g}); "
        "returning the GSF posterior",
        NGSFFallbackWarning,
        stacklevel=2,
    )
    return NGSFResult(gsf.posterior, lam0, K, gsf_obj, gsf_obj, status, iters, success, True, method, elapsed, sum_err)
