"""Cost per step of ``run_filter`` for each update, the long runs of issue 19, side by side in one run.

Run:  python benchmarks/bench_long_runs.py [--rounds 3] [--steps 2000]
BLAS is pinned to one thread (threadpoolctl).  Each round runs every case once (interleaved, so that
a change of machine load hits every case alike) and the table gives the median microseconds per step
and the time that a run of 1e5 steps would take at that rate.  The cases, all with a 2-D state
(x' = F x + w, F = [[1, 0.1], [0, 1]], Q = 0.01 I) and a scalar position sensor (R = 0.5):

- ``kalman``: the Kalman fast path (the reference: arrays validated once, covariance reuse);
- ``gsf``: the Gaussian sum filter, a 5-component mixture prior;
- ``nonlinear dynamics``: a pendulum-like ``NonlinearDynamics`` (traced by CasADi), unscented prediction,
  Kalman update;
- ``callable k -> new LinearDynamics``: a time-varying model built by the user each step (its
  validation, ~40 us, is part of the cost);
- ``kl_robust`` (c = 0.01) and ``wdr`` (rho = 0.1, Frank-Wolfe);
- ``ngsf`` (5 components, an Ipopt NLP per step) and ``w2map`` (a map fitted on joint samples per
  step) over a tenth of the steps: their per-step cost is the algorithm's (see the profile notes in
  their docstrings).

``--case NAME --steps T`` times one case once and prints its microseconds per step (for comparing
two checkouts in alternating processes).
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

import wasserstein_est as we  # noqa: E402

#: Cases whose per-step cost is an optimization per step: run over steps // SLOW_SHARE steps.
SLOW = {"ngsf": 10, "w2map": 10}


def case(name: str, T: int):
    """A zero-argument function running ``run_filter`` over T steps for the case ``name``."""
    rng = np.random.default_rng(0)
    F, Q = np.array([[1.0, 0.1], [0.0, 1.0]]), 0.01 * np.eye(2)
    dyn, meas = we.LinearDynamics(F, Q), we.LinearMeasurement([[1.0, 0.0]], [[0.5]])
    ys = rng.normal(size=(T, 1))
    g = we.Gaussian([0.0, 0.0], np.eye(2))
    M = 5
    mix = we.GaussianMixture(np.full(M, 1.0 / M), rng.normal(size=(M, 2)), np.repeat(np.eye(2)[None], M, 0))
    if name == "kalman":
        return lambda: we.run_filter(g, dyn, meas, ys)
    if name == "gsf":
        return lambda: we.run_filter(mix, dyn, meas, ys, update="gsf")
    if name == "nonlinear dynamics":
        nd = we.NonlinearDynamics(lambda x: np.array([x[0] + 0.1 * x[1], x[1] - 0.1 * np.sin(x[0])]), Q, 2)
        return lambda: we.run_filter(g, nd, meas, ys)
    if name == "callable k -> new LinearDynamics":
        return lambda: we.run_filter(g, lambda k: we.LinearDynamics(F * (1 + 1e-3 * np.sin(k)), Q), meas, ys)
    if name == "kl_robust":
        return lambda: we.run_filter(g, dyn, meas, ys, update="kl_robust", c=0.01)
    if name == "wdr":
        return lambda: we.run_filter(g, dyn, meas, ys, update="wdr", rho=0.1)
    if name == "ngsf":
        return lambda: we.run_filter(mix, dyn, meas, ys, update="ngsf")
    if name == "w2map":
        return lambda: we.run_filter(g, dyn, meas, ys, update="w2map")
    raise ValueError(f"unknown case {name!r}")


CASES = ("kalman", "gsf", "nonlinear dynamics", "callable k -> new LinearDynamics", "kl_robust", "wdr", "ngsf",
         "w2map")


def per_step(name: str, steps: int) -> float:
    """Seconds per step of one run of ``name`` (after a short warm-up run)."""
    T = max(steps // SLOW.get(name, 1), 20)
    case(name, 20)()  # imports, compilation, caches
    fn = case(name, T)
    t0 = time.perf_counter()
    fn()
    return (time.perf_counter() - t0) / T


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--case", choices=CASES)
    args = ap.parse_args()
    from threadpoolctl import threadpool_limits

    with threadpool_limits(1):
        if args.case:
            print(f"{per_step(args.case, args.steps) * 1e6:.1f}")
            return
        times = {k: [] for k in CASES}
        for _ in range(args.rounds):  # interleaved
            for k in CASES:
                times[k].append(per_step(k, args.steps))
    load = os.getloadavg()
    print(f"machine: {machine_line()}; BLAS 1 thread; load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")
    base = float(np.median(times["kalman"]))
    rows = []
    for k, v in times.items():
        med = float(np.median(v))
        rows.append([k, max(args.steps // SLOW.get(k, 1), 20), f"{med * 1e6:.0f}", f"{med * 1e5:.1f}",
                     f"{med / base:.1f}x"])
    print_table(["run_filter case", "steps timed", "us / step", "1e5 steps (s)", "vs kalman"], rows)


if __name__ == "__main__":
    main()
