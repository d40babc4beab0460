"""The paper's scaling study (figure4ab_code.m): Frank-Wolfe vs Clarabel vs SCS on the Wasserstein minimax MSE SDP.

    python benchmarks/bench_wdr.py                 # d = 10 20 50 100, 5 instances each
    python benchmarks/bench_wdr.py --d 10 20 --instances 3

Instances: d = 10 ... 100, n = d/5, rho = sqrt(d), Sigma = R diag(lambda) R^T with lambda ~ U[0.1, 10]
(the authors' script).  Reference: our Frank-Wolfe (exact line search) to a relative duality gap of 1e-13.
For each target accuracy (1e-4, 1e-6, 1e-8) the table gives the median time to reach it and the median
relative error actually reached, |f - f_ref| / f_ref:

- FW: stops on its own certificate gap/f <= target (so its error is <= target by construction);
- Clarabel: tol_gap_abs = tol_gap_rel = tol_feas = target; solver time only (the DPP program is compiled
  once per shape, before timing).  Capped at d <= 50: its KKT system for the 2d x 2d PSD cone is dense,
  and at d = 100 it needs more than 24 GB before its first iteration on this class of machine;
- SCS: eps_abs = eps_rel = target (max 10^5 iterations), cold (cvxpy warm-starts SCS on a re-solve
  by default, which would time a restart from the answer);
- the authors' step rule 2/(k+2) (our implementation; iterations equal theirs, see tests) at 1e-4.

Everything single-threaded (threadpoolctl limits BLAS to one thread; Clarabel and SCS run single-threaded).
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

TARGETS = (1e-4, 1e-6, 1e-8)
CLARABEL_MAX_D = 50


def instance(d: int, seed: int):
    rng = np.random.default_rng(seed)
    _, R = np.linalg.eigh((lambda A: A + A.T)(rng.standard_normal((d, d))))
    lam = 0.1 + 9.9 * rng.random(d)
    S = (R * lam) @ R.T
    return np.zeros(d), 0.5 * (S + S.T), d // 5, float(np.sqrt(d))


REPEATS = 3  # each timing is the best of REPEATS runs: robust to load spikes on a shared machine


def timed(fn):
    best, out = np.inf, None
    for _ in range(REPEATS):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def solver_timed(fn):
    outs = [fn() for _ in range(REPEATS)]
    return min(o.timings["solve"] for o in outs), outs[-1]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--d", type=int, nargs="+", default=[10, 20, 50, 100])
    ap.add_argument("--instances", type=int, default=5)
    a = ap.parse_args(argv)

    from threadpoolctl import threadpool_limits

    from wasserstein_est.errors import SolverFailedError
    from wasserstein_est.programs.wdr_sdp import _wdr_program, solve_wdr_sdp
    from wasserstein_est.updates.robust.frank_wolfe import wdr_frank_wolfe

    print(machine_line())
    print(f"load average before: {os.getloadavg()}")
    rows = []
    with threadpool_limits(1):
        for d in a.d:
            res = {k: [] for k in ["fw", "clarabel", "scs"]}
            authors = []
            for i in range(a.instances):
                mu, Sigma, n, rho = instance(d, 12345 + 100 * d + i)
                ref = wdr_frank_wolfe(mu, Sigma, n, rho, tol=1e-13)
                f_ref = ref.objective
                err = lambda f: abs(f - f_ref) / f_ref  # noqa: E731
                per = {"fw": [], "clarabel": [], "scs": []}
                for tgt in TARGETS:
                    t, fw = timed(lambda: wdr_frank_wolfe(mu, Sigma, n, rho, tol=tgt))
                    per["fw"].append((t, err(fw.objective), fw.iterations))
                    if d <= CLARABEL_MAX_D:
                        _wdr_program(d, n)  # compile once, outside the timing
                        try:
                            t, out = solver_timed(lambda: solve_wdr_sdp(mu, Sigma, n, rho, tol_gap_abs=tgt,
                                                                        tol_gap_rel=tgt, tol_feas=tgt))
                            per["clarabel"].append((t, err(out.objective), out.iterations))
                        except SolverFailedError as exc:
                            per["clarabel"].append((np.nan, np.nan, exc.status))
                    try:
                        t, out = solver_timed(lambda: solve_wdr_sdp(mu, Sigma, n, rho, solver="SCS", eps_abs=tgt,
                                                                    eps_rel=tgt, max_iters=100_000,
                                                                    warm_start=False))
                        per["scs"].append((t, err(out.objective), out.iterations))
                    except SolverFailedError as exc:
                        per["scs"].append((np.nan, np.nan, exc.status))
                t, au = timed(lambda: wdr_frank_wolfe(mu, Sigma, n, rho, tol=1e-4, step="authors", max_iter=50_000))
                authors.append((t, err(au.objective), au.iterations))
                for k in res:
                    if per[k]:
                        res[k].append(per[k])
            def med(k, j, col):
                vals = [r[j][col] for r in res[k]]
                return float(np.nanmedian(np.array(vals, dtype=float))) if vals else np.nan
            def cell(k, j):
                if not res[k]:
                    return "not run (memory)"
                return f"{med(k, j, 0):.3g} s ({med(k, j, 1):.1e})"
            row = [d, f"{np.median([x[0] for x in authors]):.3g} s ({int(np.median([x[2] for x in authors]))} it)"]
            for j, _ in enumerate(TARGETS):
                fw_it = int(med("fw", j, 2))
                row += [f"{cell('fw', j)} [{fw_it} it]", cell("clarabel", j), cell("scs", j)]
            rows.append(row)
    headers = ["d", "authors' step, 1e-4"]
    for tgt in TARGETS:
        headers += [f"FW {tgt:g}", f"Clarabel {tgt:g}", f"SCS {tgt:g}"]
    print_table(headers, rows)
    print(f"medians of {a.instances} instances, each timing the best of {REPEATS} runs; in parentheses the relative error reached; load average after: {os.getloadavg()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
