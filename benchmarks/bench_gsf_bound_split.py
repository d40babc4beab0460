"""Theorem 2's bound (``solve_gsf_bound``) as one joint cvxpy program against M one-component programs.

Run:  python benchmarks/bench_gsf_bound_split.py [M n m] [--rounds 2]   (default 100 50 5: ~2 min)
BLAS pinned to one thread; each round builds and solves the joint program (``LinearMapW2Program(M, n, m)``,
fresh, then a re-solve with new data) and the per-component route (``solve_per_component``: one
``(1, n, m)`` program, compiled once, re-solved per component), interleaved.  Prints build+compile and
solve seconds of each and the objectives (equal to the solver's tolerance: the bound is separable).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from _timing import machine_line, print_table  # noqa: E402

from wasserstein_est.linalg import psd_factor  # noqa: E402
from wasserstein_est.programs.linear_map import LinearMapW2Program, _cached_program, solve_per_component  # noqa: E402
import wasserstein_est as we  # noqa: E402


def data(M, n, m, seed):
    """Factors of the joint second moments and the sensor, per component (unit-size data)."""
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(M, n, n))
    covs = A @ np.swapaxes(A, 1, 2) / n + 0.1 * np.eye(n)
    C = rng.normal(size=(m, n))
    S = np.stack([we.joint_second_moment(we.Gaussian(rng.normal(size=n), covs[i]),
                                         we.LinearMeasurement(C, np.eye(m))) for i in range(M)])
    return psd_factor(S), np.repeat(C[None], M, 0)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("shape", nargs="*", type=int, default=[100, 50, 5])
    ap.add_argument("--rounds", type=int, default=2)
    args = ap.parse_args()
    M, n, m = args.shape
    from threadpoolctl import threadpool_limits

    rows = []
    with threadpool_limits(1):
        for r in range(args.rounds):
            F1, C1 = data(M, n, m, 2 * r)
            F2, C2 = data(M, n, m, 2 * r + 1)
            t0 = time.perf_counter()
            prog = LinearMapW2Program(M, n, m)
            prog.set_data(F1, C1)
            first = prog.solve()
            t1 = time.perf_counter()
            prog.set_data(F2, C2)
            again = prog.solve()
            t2 = time.perf_counter()
            _cached_program.cache_clear()
            s_first = solve_per_component(F1, C1)
            t3 = time.perf_counter()
            s_again = solve_per_component(F2, C2)
            t4 = time.perf_counter()
            rows.append([r, "joint", f"{t1 - t0:.2f}", f"{first['solve_time']:.2f}", f"{t2 - t1:.2f}",
                         f"{first['objective']:.10g}"])
            rows.append([r, "per component", f"{t3 - t2:.2f}", f"{s_first['solve_time']:.2f}", f"{t4 - t3:.2f}",
                         f"{s_first['objective']:.10g} (rel diff {abs(s_first['objective'] / first['objective'] - 1):.1e}, "
                         f"re-solve {abs(s_again['objective'] / again['objective'] - 1):.1e})"])
    load = os.getloadavg()
    print(f"machine: {machine_line()}; BLAS 1 thread; load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")
    print(f"\nsolve_gsf_bound's program at M = {M}, n = {n}, m = {m} (Clarabel, tight tolerances)\n")
    print_table(["round", "route", "first call (s)", "of which Clarabel (s)", "re-solve, new data (s)", "objective"],
                rows)


if __name__ == "__main__":
    main()
