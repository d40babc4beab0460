"""One filter step against FilterPy, side by side in one run.

Run:  python benchmarks/bench_filter_step.py [--rounds 7]
Needs FilterPy (the ``test`` extra).  BLAS is pinned to one thread (threadpoolctl).  Prints a
Markdown table of median times per step (interleaved rounds, one process) and the median of the
per-round ratios to FilterPy, with the state dimension n, the sensor dimension m and the share of
missing measurement rows of each case:

- ``run_filter`` with the Kalman update over 1000 steps against FilterPy's ``predict`` + ``update``
  (``update(None)`` on a missing row, FilterPy's convention): a 2-state constant-velocity model with
  a scalar sensor (after ~70 steps the covariance recursion reaches its floating-point fixed point
  and ``run_filter`` reuses it), a model whose covariance ends on a floating-point 2-cycle, the
  first 50 steps alone (every step computes the covariance), and a 4-state constant-velocity model
  with a 2-D position sensor with 0 %, 5 % and 20 % of the rows missing (after a gap the covariance
  does not return to its fixed point bit for bit, so nearly every step computes it);
- ``kalman_update`` alone against ``KalmanFilter.update`` (both models);
- ``gsf_update`` at M = 10, n = 2, scalar sensor, against a loop of 10 FilterPy updates and their
  likelihoods (the weights); ``bench_gsf_update.py`` has more sizes.

With Numba installed, runs of >= 200 steps with one linear model and sensor go to the compiled kernel
(:func:`wasserstein_est.filtering.trials.compiled_kalman_run`) once a process has loaded it or run 20000 steps
of the NumPy loop; it is loaded here before the rounds (its one-time cost, ~1 s, is not timed), and the rows
marked "NumPy loop" time the same call with the compiled kernel switched off, in the same rounds.
"""

from __future__ import annotations

import argparse
import os
import sys
import timeit
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from _timing import machine_line, print_table  # noqa: E402

import wasserstein_est as we  # noqa: E402
from wasserstein_est.filtering import loop as loop_module  # noqa: E402

T = 1000


def _cv4():
    """4-state constant velocity (x, y, vx, vy), unit step, 2-D position sensor."""
    I2, Z2 = np.eye(2), np.zeros((2, 2))
    F = np.block([[I2, I2], [Z2, I2]])
    Q = 0.01 * np.block([[I2 / 3, I2 / 2], [I2 / 2, I2]])
    return we.LinearDynamics(F, Q), we.LinearMeasurement(np.hstack([I2, Z2]), 0.5 * I2)


def _missing(ys: np.ndarray, share: float, seed: int) -> np.ndarray:
    """ys with a share of its rows set to NaN (no measurement), at random."""
    out = ys.copy()
    out[np.random.default_rng(seed).random(len(ys)) < share] = np.nan
    return out


def _filterpy_run(dyn, meas, x0, P0, ys, steps=None):
    from filterpy.kalman import KalmanFilter

    kf = KalmanFilter(dim_x=dyn.dim_state, dim_z=meas.dim_meas)
    kf.F, kf.Q, kf.H, kf.R = dyn.F, dyn.Q, meas.C, meas.R
    rows = [None if np.isnan(r).all() else r for r in ys[:steps]]

    def run():
        kf.x, kf.P = x0, P0
        for z in rows:
            kf.predict()
            kf.update(z)

    return run


def _filterpy_update(meas, x0, P0, y):
    from filterpy.kalman import KalmanFilter

    kf = KalmanFilter(dim_x=len(x0), dim_z=meas.dim_meas)
    kf.H, kf.R = meas.C, meas.R

    def update():
        kf.x, kf.P = x0, P0
        kf.update(y)

    return update


def _numpy_loop(fn):
    """fn with run_filter's compiled kernel switched off (its NumPy loop)."""
    def run():
        saved = loop_module.COMPILED_MIN_RUN
        loop_module.COMPILED_MIN_RUN = float("inf")
        try:
            fn()
        finally:
            loop_module.COMPILED_MIN_RUN = saved

    return run


def cases():
    """name -> (ours, FilterPy's, calls per timing, n, m, missing share, target)."""
    dyn = we.LinearDynamics([[1.0, 1.0], [0.0, 1.0]], 0.01 * np.eye(2))
    meas = we.LinearMeasurement([[1.0, 0.0]], [[0.5]])
    g = we.Gaussian([0.0, 1.0], np.eye(2))
    ys = np.random.default_rng(0).standard_normal((T, 1))
    x0, P0 = g.mean.copy(), g.cov.copy()
    # a model whose covariance recursion ends on a floating-point 2-cycle, not a fixed point
    dyn_c = we.LinearDynamics([[0.396, -0.777], [1.384, -0.438]], np.diag([0.22, 0.34]))
    meas_c = we.LinearMeasurement([[0.45, -0.1]], [[0.5]])
    dyn4, meas4 = _cv4()
    g4 = we.Gaussian(np.zeros(4), np.eye(4))
    ys4 = np.random.default_rng(1).standard_normal((T, 2))
    out = {
        "run_filter, Kalman, 1000 steps, per step": (
            lambda: we.run_filter(g, dyn, meas, ys), _filterpy_run(dyn, meas, x0, P0, ys), T, 2, 1, 0.0, "<= 1"),
        "the same, a model whose covariance ends on a 2-cycle": (
            lambda: we.run_filter(g, dyn_c, meas_c, ys), _filterpy_run(dyn_c, meas_c, x0, P0, ys), T, 2, 1, 0.0,
            "<= 1"),
        "the same, first 50 steps (covariance not yet converged)": (
            lambda: we.run_filter(g, dyn, meas, ys[:50]), _filterpy_run(dyn, meas, x0, P0, ys, 50), 50, 2, 1, 0.0,
            "(none)"),
    }
    for share in (0.0, 0.05, 0.2):
        ysm = _missing(ys4, share, 2)
        out[f"run_filter, Kalman, 4-state CV, 1000 steps, {share:.0%} missing, per step"] = (
            lambda ysm=ysm: we.run_filter(g4, dyn4, meas4, ysm),
            _filterpy_run(dyn4, meas4, g4.mean.copy(), g4.cov.copy(), ysm), T, 4, 2, share, "<= 1")
    for share in (0.0, 0.2):
        ysm = _missing(ys4, share, 2)
        out[f"the same, {share:.0%} missing, NumPy loop"] = (
            _numpy_loop(lambda ysm=ysm: we.run_filter(g4, dyn4, meas4, ysm)),
            _filterpy_run(dyn4, meas4, g4.mean.copy(), g4.cov.copy(), ysm), T, 4, 2, share, "(none)")
    y, y4 = np.array([0.3]), np.array([0.3, -0.2])
    out["kalman_update vs KalmanFilter.update"] = (
        lambda: we.kalman_update(g, meas, y), _filterpy_update(meas, x0, P0, y), 1, 2, 1, 0.0, "<= 1.2")
    out["the same, 4-state, 2-D sensor"] = (
        lambda: we.kalman_update(g4, meas4, y4), _filterpy_update(meas4, g4.mean.copy(), g4.cov.copy(), y4), 1, 4,
        2, 0.0, "<= 1.2")
    M = 10
    rng = np.random.default_rng(1)
    mix = we.GaussianMixture(rng.dirichlet(np.ones(M)), rng.standard_normal((M, 2)),
                             np.repeat(np.eye(2)[None], M, 0))
    from filterpy.kalman import KalmanFilter

    kfs = [KalmanFilter(dim_x=2, dim_z=1) for _ in range(M)]

    def fp_gsf():  # the GSF by FilterPy: each component's update and its likelihood for the weights
        w = np.empty(M)
        for i, f in enumerate(kfs):
            f.x, f.P, f.H, f.R = mix.means[i].copy(), mix.covs[i].copy(), meas.C, meas.R
            f.update(y)
            w[i] = mix.weights[i] * f.likelihood
        return w / w.sum()

    out["gsf_update M=10 vs 10 FilterPy updates"] = (lambda: we.gsf_update(mix, meas, y), fp_gsf, 1, 2, 1, 0.0,
                                                     ">= 10x faster (ratio <= 0.1)")
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rounds", type=int, default=7)
    args = ap.parse_args()
    from threadpoolctl import threadpool_limits

    from wasserstein_est.filtering.trials import compiled_kalman_run

    compiled = compiled_kalman_run() is not None  # loaded before the rounds: its one-time cost is not timed
    table = cases()
    times = {k: ([], []) for k in table}
    with threadpool_limits(1):
        for _ in range(args.rounds):  # interleaved, so that load changes hit every case alike
            for k, (ours, peer, per, *_rest) in table.items():
                number = max(3, 3000 // per)
                for side, fn in zip(times[k], (ours, peer)):
                    side.append(min(timeit.repeat(fn, number=number, repeat=3)) / number / per)
    load = os.getloadavg()
    print(f"machine: {machine_line()}; BLAS 1 thread; load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")
    print(f"compiled Kalman kernel (Numba): {'loaded' if compiled else 'not available'}")
    rows = []
    for k, (_, _, _, n, m, share, target) in table.items():
        a, b = (np.array(v) for v in times[k])
        rows.append([k, n, m, f"{share:.0%}", f"{np.median(a) * 1e6:.1f}", f"{np.median(b) * 1e6:.1f}",
                     f"{np.median(a / b):.2f}", target])
    print_table(["case", "n", "sensor dim m", "missing rows", "ours (us)", "FilterPy (us)", "ratio ours / FilterPy",
                 "target"], rows)


if __name__ == "__main__":
    main()
