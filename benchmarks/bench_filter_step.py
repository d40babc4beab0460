"""One filter step against FilterPy, side by side in one run.

Run:  python benchmarks/bench_filter_step.py
Needs FilterPy (the ``test`` extra).  Prints a Markdown table of median times
(interleaved repeats, one process) and the ratios to FilterPy:

- ``run_filter`` with the Kalman update, 2-state constant velocity, scalar
  sensor, 1000 steps, per step, against FilterPy's ``predict`` + ``update``
  (after ~70 steps the covariance recursion reaches its floating-point fixed
  point and ``run_filter`` reuses it), and the first 50 steps alone (every
  step computes the covariance);
- ``kalman_update`` alone against ``KalmanFilter.update``;
- ``gsf_update`` at M = 10, n = 2 against a loop of 10 FilterPy updates.
"""

from __future__ import annotations

import os
import sys
import timeit
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from _timing import machine_line, print_table  # noqa: E402

import wasserstein_est as we  # noqa: E402


def main(rounds: int = 7) -> None:
    from filterpy.kalman import KalmanFilter

    F = np.array([[1.0, 1.0], [0.0, 1.0]])
    Q, C, R = 0.01 * np.eye(2), np.array([[1.0, 0.0]]), np.array([[0.5]])
    dyn, meas = we.LinearDynamics(F, Q), we.LinearMeasurement(C, R)
    g = we.Gaussian([0.0, 1.0], np.eye(2))
    T = 1000
    ys = np.random.default_rng(0).standard_normal((T, 1))
    y = np.array([0.3])
    x0, P0 = g.mean.copy(), g.cov.copy()

    kf = KalmanFilter(dim_x=2, dim_z=1)
    kf.F, kf.Q, kf.H, kf.R = F, Q, C, R

    def fp_update():
        kf.x, kf.P = x0, P0
        kf.update(y)

    def fp_run(steps=T):
        kf.x, kf.P = x0, P0
        for k in range(steps):
            kf.predict()
            kf.update(ys[k])

    # a model whose covariance recursion ends on a floating-point 2-cycle, not a fixed point
    dyn_c, meas_c = we.LinearDynamics([[0.396, -0.777], [1.384, -0.438]], np.diag([0.22, 0.34])), \
        we.LinearMeasurement([[0.45, -0.1]], [[0.5]])
    kfc = KalmanFilter(dim_x=2, dim_z=1)
    kfc.F, kfc.Q, kfc.H, kfc.R = dyn_c.F, dyn_c.Q, meas_c.C, meas_c.R

    def fp_cycle():
        kfc.x, kfc.P = x0, P0
        for k in range(T):
            kfc.predict()
            kfc.update(ys[k])

    M = 10
    rng = np.random.default_rng(1)
    mix = we.GaussianMixture(rng.dirichlet(np.ones(M)), rng.standard_normal((M, 2)),
                             np.repeat(np.eye(2)[None], M, 0))
    kfs = [KalmanFilter(dim_x=2, dim_z=1) for _ in range(M)]

    def fp_gsf():
        w = np.empty(M)
        for i, f in enumerate(kfs):
            f.x, f.P, f.H, f.R = mix.means[i].copy(), mix.covs[i].copy(), C, R
            f.update(y)
            w[i] = mix.weights[i] * f.likelihood
        return w / w.sum()

    cases = {
        "run_filter (per step)": (lambda: we.run_filter(g, dyn, meas, ys), T),
        "FilterPy predict+update (per step)": (fp_run, T),
        # the first 50 steps: the covariance has not reached its fixed point, every step computes it
        "run_filter cycle (per step)": (lambda: we.run_filter(g, dyn_c, meas_c, ys), T),
        "FilterPy cycle (per step)": (fp_cycle, T),
        "run_filter 50 steps (per step)": (lambda: we.run_filter(g, dyn, meas, ys[:50]), 50),
        "FilterPy 50 steps (per step)": (lambda: fp_run(50), 50),
        "kalman_update": (lambda: we.kalman_update(g, meas, y), 1),
        "FilterPy update": (fp_update, 1),
        "gsf_update M=10": (lambda: we.gsf_update(mix, meas, y), 1),
        "FilterPy update loop M=10": (fp_gsf, 1),
    }
    number = {k: max(3, 3000 // per) for k, (_, per) in cases.items()}
    times = {k: [] for k in cases}
    for _ in range(rounds):  # interleaved, so that load changes hit every case alike
        for k, (fn, per) in cases.items():
            times[k].append(min(timeit.repeat(fn, number=number[k], repeat=3)) / number[k] / per)
    med = {k: float(np.median(v)) * 1e6 for k, v in times.items()}
    ratio = {  # per-round ratios, then their median (robust to the load of a shared machine)
        a: float(np.median(np.array(times[a]) / np.array(times[b])))
        for a, b in [("run_filter (per step)", "FilterPy predict+update (per step)"),
                     ("run_filter cycle (per step)", "FilterPy cycle (per step)"),
                     ("run_filter 50 steps (per step)", "FilterPy 50 steps (per step)"),
                     ("kalman_update", "FilterPy update"), ("gsf_update M=10", "FilterPy update loop M=10")]
    }
    load = os.getloadavg()
    print(f"machine: {machine_line()}; load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")
    print_table(
        ["case", "ours (us)", "FilterPy (us)", "ratio ours / FilterPy", "target"],
        [["run_filter, Kalman, 1000 steps, per step", f"{med['run_filter (per step)']:.1f}",
          f"{med['FilterPy predict+update (per step)']:.1f}", f"{ratio['run_filter (per step)']:.2f}", "<= 1"],
         ["run_filter, 1000 steps of a model whose covariance ends on a 2-cycle, per step",
          f"{med['run_filter cycle (per step)']:.1f}", f"{med['FilterPy cycle (per step)']:.1f}",
          f"{ratio['run_filter cycle (per step)']:.2f}", "<= 1"],
         ["run_filter, first 50 steps (covariance not yet converged), per step",
          f"{med['run_filter 50 steps (per step)']:.1f}", f"{med['FilterPy 50 steps (per step)']:.1f}",
          f"{ratio['run_filter 50 steps (per step)']:.2f}", "(no target)"],
         ["kalman_update vs KalmanFilter.update", f"{med['kalman_update']:.1f}", f"{med['FilterPy update']:.1f}",
          f"{ratio['kalman_update']:.2f}", "<= 1.5"],
         ["gsf_update M=10, n=2 vs 10 FilterPy updates", f"{med['gsf_update M=10']:.1f}",
          f"{med['FilterPy update loop M=10']:.1f}", f"{ratio['gsf_update M=10']:.2f}", "no regression"]],
    )


if __name__ == "__main__":
    main()
