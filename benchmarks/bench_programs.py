"""Build-once versus rebuild-per-call, and scaling, for the formulation programs.

Run:  python benchmarks/bench_programs.py
Prints three Markdown tables:
1. cvxpy: re-solve of the compiled DPP problem (new Parameter values) vs building
   and compiling the problem on every call (target >= 3x);
2. nGSF: the prebuilt CasADi/Ipopt solver vs building the NLP per call, both as
   our nlpsol formulation and as a casadi.Opti formulation (target >= 10x, and a
   median <= 5 ms per update at M = 10, n = m = 2);
3. per-update time of each method for M in {2, 10, 50} and n in {2, 6}.
"""

from __future__ import annotations

import sys
import time
import warnings
from pathlib import Path

import casadi as ca
import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from _timing import machine_line, median_seconds, print_table  # noqa: E402

import wasserstein_est as we  # noqa: E402
from wasserstein_est.programs.linear_map import solve_gsf_bound, solve_kalman_w2  # noqa: E402
from wasserstein_est.programs.ngsf import NGSFSolver, check_problem_size, ngsf_update  # noqa: E402


def instance(M, n, m, rng):
    w = rng.dirichlet(np.ones(M))
    means = rng.standard_normal((M, n))
    A = rng.standard_normal((M, n, n))
    covs = A @ np.swapaxes(A, 1, 2) + 0.5 * np.eye(n)
    meas = we.LinearMeasurement(np.eye(m, n), 0.1 * np.eye(m))
    return we.GaussianMixture(w, means, covs), meas, rng.standard_normal(m)


def opti_ngsf(prior, meas, y):
    """The naive per-call formulation: casadi.Opti built, solved, discarded."""
    M, n, m = prior.n_components, prior.dim, meas.dim_meas
    gsf = we.gsf_step(prior, meas, y)
    opti = ca.Opti()
    Hs = [opti.variable(n, m) for _ in range(M)]
    lam = opti.variable(M)
    f = 0
    for i in range(M):
        A = Hs[i] @ meas.C - np.eye(n)
        f += lam[i] * (ca.trace(A @ prior.covs[i] @ A.T) + ca.trace(Hs[i] @ meas.R @ Hs[i].T))
        opti.set_initial(Hs[i], gsf.gains[i])
    opti.set_initial(lam, gsf.posterior.weights)
    opti.minimize(f)
    opti.subject_to(ca.sum1(lam) == 1)
    opti.subject_to(opti.bounded(0, lam, 1))
    opti.solver("ipopt", {"print_time": False}, {"print_level": 0, "sb": "yes", "tol": 1e-10})
    sol = opti.solve()
    return sol.value(f)


def table_cvxpy(rng):
    rows = []
    for M, n, m in [(1, 2, 2), (1, 6, 3), (10, 2, 2), (50, 2, 2)]:
        prior, meas, _ = instance(M, n, m, rng)
        if M == 1:
            g = prior.component(0)
            warm = lambda: solve_kalman_w2(g, meas)  # noqa: E731
            cold = lambda: solve_kalman_w2(g, meas, rebuild=True)  # noqa: E731
        else:
            warm = lambda: solve_gsf_bound(prior, meas)  # noqa: E731
            cold = lambda: solve_gsf_bound(prior, meas, rebuild=True)  # noqa: E731
        tw, tc = median_seconds(warm, repeats=9), median_seconds(cold, repeats=5, min_time=0.0)
        rows.append([M, n, m, f"{tw * 1e3:.2f}", f"{tc * 1e3:.2f}", f"{tc / tw:.1f}x"])
    print("\n**cvxpy + Clarabel: DPP re-solve vs build per call** (Theorem 1 for M = 1, the bound for M > 1)\n")
    print_table(["M", "n", "m", "re-solve (ms)", "build + solve (ms)", "ratio"], rows)


def table_ngsf(rng):
    rows = []
    for M, n, m in [(10, 2, 2), (10, 2, 1), (50, 2, 2)]:
        prior, meas, y = instance(M, n, m, rng)
        ngsf_update(prior, meas, y)  # build the cached solver
        pre = median_seconds(lambda: ngsf_update(prior, meas, y), repeats=15)
        rebuilt = median_seconds(lambda: ngsf_update(prior, meas, y, solver=NGSFSolver(M, n, m)), repeats=5,
                                 min_time=0.0)
        opti = median_seconds(lambda: opti_ngsf(prior, meas, y), repeats=5, min_time=0.0)
        rows.append([M, n, m, f"{pre * 1e3:.2f}", f"{rebuilt * 1e3:.1f}", f"{rebuilt / pre:.1f}x",
                     f"{opti * 1e3:.1f}", f"{opti / pre:.1f}x"])
    print("\n**nGSF (Ipopt): prebuilt solver vs building the NLP per call**\n")
    print_table(["M", "n", "m", "prebuilt (ms)", "nlpsol rebuilt (ms)", "ratio", "Opti per call (ms)", "ratio"], rows)


def _solver_with(M, n, m, extra: dict) -> NGSFSolver:
    """An NGSFSolver whose Ipopt has ``extra`` options on top of the library's defaults."""
    solver = NGSFSolver(M, n, m)
    s = solver.sym
    opts = {"print_time": False, "ipopt.print_level": 0, "ipopt.sb": "yes", "ipopt.max_iter": solver.max_iter,
            "ipopt.tol": solver.tol, **extra}
    solver._nlp = ca.nlpsol("ngsf_ipopt_opts", "ipopt", {"x": s.x, "p": s.p, "f": s.f, "g": s.g}, opts)
    return solver


#: Ipopt options tried for the small dense nGSF problem (the library default is the first row).
IPOPT_VARIANTS = {
    "default (print_level 0, tol 1e-10)": {},
    "mu_strategy adaptive": {"ipopt.mu_strategy": "adaptive"},
    "mu_init 1e-3 + warm_start_init_point": {"ipopt.mu_init": 1e-3, "ipopt.warm_start_init_point": "yes",
                                              "ipopt.warm_start_bound_push": 1e-9,
                                              "ipopt.warm_start_mult_bound_push": 1e-9},
    "hessian_constant (wrong: f is not quadratic)": {"ipopt.hessian_constant": "yes"},
    "limited-memory Hessian": {"ipopt.hessian_approximation": "limited-memory"},
    "nlp_scaling_method none": {"ipopt.nlp_scaling_method": "none"},
    "adaptive + warm start": {"ipopt.mu_strategy": "adaptive", "ipopt.warm_start_init_point": "yes",
                              "ipopt.warm_start_bound_push": 1e-9, "ipopt.warm_start_mult_bound_push": 1e-9},
}


def table_ipopt_options(rng, M=10, n=2, m=2):
    """nGSF at M = 10 under each Ipopt option set: time, iterations, Ipopt vs CasADi-evaluation split, objective."""
    prior, meas, y = instance(M, n, m, rng)
    ref = ngsf_update(prior, meas, y)
    opti = median_seconds(lambda: opti_ngsf(prior, meas, y), repeats=5, min_time=0.0)
    rows = []
    for name, extra in IPOPT_VARIANTS.items():
        solver = _solver_with(M, n, m, extra)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the failing variants fall back to the GSF (the status column says)
            res = ngsf_update(prior, meas, y, solver=solver)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            t = median_seconds(lambda: ngsf_update(prior, meas, y, solver=solver), repeats=9)
        st = solver._nlp.stats()
        evals = sum(v for k, v in st.items() if k.startswith("t_wall_nlp_"))  # CasADi's f, g, derivatives
        rows.append([name, f"{t * 1e3:.2f}", f"{opti / t:.1f}x", st.get("iter_count"), str(st["return_status"]),
                     f"{(t - evals) * 1e3:.2f}", f"{evals * 1e3:.2f}", f"{res.objective - ref.objective:.1e}"])
    print(f"\n**nGSF Ipopt options at M = {M}, n = {n}, m = {m}** (Opti per call: {opti * 1e3:.1f} ms)\n")
    print_table(["options", "ngsf_update (ms)", "Opti / ours", "iterations", "status", "Ipopt + Python (ms)",
                 "CasADi evaluations (ms)", "objective - default"], rows)


def table_scaling(rng):
    rows = []
    for n in (2, 6):
        for M in (2, 10, 50):
            prior, meas, y = instance(M, n, n, rng)
            cells = [M, n]
            cells.append(f"{median_seconds(lambda: we.gsf_update(prior, meas, y), repeats=9) * 1e3:.3f}")
            cells.append(f"{median_seconds(lambda: solve_gsf_bound(prior, meas), repeats=5) * 1e3:.2f}")
            for method in ("ipopt", "sqpmethod", "slsqp"):
                if method == "sqpmethod" and M * n * n + M > 1000:
                    cells.append("skipped (dense QP: minutes)")
                    continue
                try:
                    check_problem_size(M, n, n, method)
                except ValueError:  # SLSQP's dense problem is refused beyond 250 variables (its message names it)
                    cells.append(f"refused ({M * (n * n + 1)} variables)")
                    continue
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    ngsf_update(prior, meas, y, method=method)
                    t = median_seconds(lambda: ngsf_update(prior, meas, y, method=method), repeats=5,
                                       min_time=0.0)
                cells.append(f"{t * 1e3:.2f}")
            rows.append(cells)
    print("\n**Per-update time (ms) by method** (m = n; solvers prebuilt)\n")
    print_table(["M", "n", "gsf_update", "cvxpy bound (Clarabel)", "nGSF ipopt", "nGSF sqpmethod", "nGSF slsqp"], rows)


def main() -> None:
    if "--ipopt-options" in sys.argv:  # only the Ipopt options table
        table_ipopt_options(np.random.default_rng(0))
        return
    rng = np.random.default_rng(0)
    print(f"Machine: {machine_line()}")
    t0 = time.perf_counter()
    table_cvxpy(rng)
    table_ngsf(rng)
    table_ipopt_options(rng)
    table_scaling(rng)
    print(f"\n(total {time.perf_counter() - t0:.0f} s)")


if __name__ == "__main__":
    main()
