"""run_filter's Kalman loop with time-varying linear models, against constant ones, side by side.

Run:  python benchmarks/bench_time_varying.py [T]
Interleaved rounds in one process, BLAS pinned to one thread; prints a Markdown table of the median
seconds per run of T steps (default 20000) for

- constant ``LinearDynamics`` and ``LinearMeasurement`` (the fast loop with reuse);
- a callable ``k -> dyn`` returning the same object each step (issue 19: it ran the general
  loop, ~0.7 ms a step; it now runs the fast loop and reuses per model);
- a sequence of T distinct models (no reuse possible: every step computes its covariance).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

sys.path.insert(0, str(Path(__file__).parent))
from _timing import machine_line  # noqa: E402

import wasserstein_est as we  # noqa: E402


def main(T: int = 20000, rounds: int = 3) -> None:
    rng = np.random.default_rng(0)
    F, Q = np.array([[1.0, 0.1], [0.0, 1.0]]), 0.01 * np.eye(2)
    dyn, meas = we.LinearDynamics(F, Q), we.LinearMeasurement([[1.0, 0.0]], [[0.5]])
    ys = rng.normal(size=(T, 1))
    g = we.Gaussian([0.0, 0.0], np.eye(2))
    seq = [we.LinearDynamics(F * (1 + 1e-3 * np.sin(k)), Q) for k in range(T)]
    cases = {
        "constant models": lambda: we.run_filter(g, dyn, meas, ys),
        "callable k -> the same model": lambda: we.run_filter(g, lambda k: dyn, meas, ys),
        "sequence of T distinct models": lambda: we.run_filter(g, seq, meas, ys),
    }
    times = {name: [] for name in cases}
    with threadpool_limits(1):
        for _ in range(rounds):  # interleaved: the load moves every case alike
            for name, fn in cases.items():
                t0 = time.perf_counter()
                fn()
                times[name].append(time.perf_counter() - t0)
    print(machine_line())
    print(f"\n| run_filter, Kalman, {T} steps | median s | per step (us) | vs constant |")
    print("|---|---|---|---|")
    base = float(np.median(times["constant models"]))
    for name, v in times.items():
        med = float(np.median(v))
        print(f"| {name} | {med:.2f} | {1e6 * med / T:.0f} | {med / base:.2f}x |")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 20000)
