"""Many trials at once: run_filter_trials against per-trial loops (FilterPy for Kalman, gsf_update for the GSF).

Run:  python benchmarks/bench_trials.py [--trials 1000] [--steps 100] [--repeats 5]
Needs FilterPy (the ``test`` extra).  BLAS is pinned to one thread (threadpoolctl).  Prints a
Markdown table of the time per trial-step (median of interleaved rounds) and the speed-up (median
of the per-round ratios), with the state dimension n, the sensor dimension m and the share of
missing measurement rows; the loops are timed on a subset of trials (their cost per trial-step does
not depend on B).  The Kalman filter runs on a 2-state constant-velocity model with a scalar sensor
and on a 4-state one with a 2-D position sensor: every trial from one prior
(``GaussianTrials.repeat``, as in a Monte Carlo study: the covariance part is then the same for all
trials and computed once per step), from B distinct priors (computed B times), and from one prior
with 20 % of the rows missing at random (a missing row splits the trials into groups that share
their covariances; after ~10 steps nearly every trial is its own group).  FilterPy's loop calls
``update(None)`` on a missing row.

Gaussian trials run by the compiled lockstep kernel when Numba is installed
(:mod:`wasserstein_est.filtering._trials_numba`), loaded here before the rounds (a process loads it by itself
once it has run 400000 trial-steps by NumPy); the column "NumPy recursion" times the same call with the
compiled kernel switched off (``COMPILED_MIN_STEPS`` raised above B T), interleaved in the same rounds.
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
from wasserstein_est.filtering import trials as trials_module  # noqa: E402


def _seconds(fn) -> float:
    """Wall time of one call (the rounds, interleaved, give the median)."""
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def _numpy_recursion(fn):
    """fn with the compiled Kalman kernel of run_filter_trials switched off (the NumPy recursion)."""
    def run():
        saved = trials_module.COMPILED_MIN_STEPS
        trials_module.COMPILED_MIN_STEPS = float("inf")
        try:
            fn()
        finally:
            trials_module.COMPILED_MIN_STEPS = saved

    return run


def _models(n: int):
    """The 2-state model with a scalar sensor, or the 4-state one with a 2-D position sensor."""
    if n == 2:
        return (we.LinearDynamics([[1.0, 1.0], [0.0, 1.0]], 0.01 * np.eye(2)),
                we.LinearMeasurement([[1.0, 0.0]], [[0.5]]))
    I2, Z2 = np.eye(2), np.zeros((2, 2))
    return (we.LinearDynamics(np.block([[I2, I2], [Z2, I2]]), 0.01 * np.block([[I2 / 3, I2 / 2], [I2 / 2, I2]])),
            we.LinearMeasurement(np.hstack([I2, Z2]), 0.5 * I2))


def _fp_loop(belief, dyn, meas, ys, sub: int):
    from filterpy.kalman import KalmanFilter

    rows = [[None if np.isnan(r).all() else r for r in ys[b]] for b in range(sub)]

    def run():
        for b in range(sub):
            kf = KalmanFilter(dim_x=dyn.dim_state, dim_z=meas.dim_meas)
            kf.x, kf.P, kf.F, kf.Q, kf.H, kf.R = belief.means[b].copy(), belief.covs[b].copy(), dyn.F, dyn.Q, \
                meas.C, meas.R
            for z in rows[b]:
                kf.predict()
                kf.update(z)

    return run


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--trials", type=int, default=1000)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    from threadpoolctl import threadpool_limits

    B, T = args.trials, args.steps
    rng = np.random.default_rng(0)
    sub = max(1, min(B, 20))  # trials of the loops
    cases = {}  # name -> (batched, loop, n, m, missing share, target)
    for n in (2, 4):
        dyn, meas = _models(n)
        m = meas.dim_meas
        ys = rng.standard_normal((B, T, m))
        ysm = ys.copy()
        ysm[rng.random((B, T)) < 0.2] = np.nan
        gt = we.GaussianTrials.repeat(we.Gaussian(np.r_[0.0, 1.0, np.zeros(n - 2)], np.eye(n)), B)
        A = rng.standard_normal((B, n, n))
        gd = we.GaussianTrials(rng.standard_normal((B, n)), A @ np.swapaxes(A, 1, 2) + 0.5 * np.eye(n))
        for label, belief, data, share in (("one prior", gt, ys, 0.0), ("B distinct priors", gd, ys, 0.0),
                                           ("one prior, 20 % rows missing", gt, ysm, 0.2)):
            cases[f"Kalman, {label}: run_filter_trials vs FilterPy predict+update"] = None  # placeholder order
            cases[(n, label)] = (lambda b=belief, d=data, dy=dyn, me=meas: we.run_filter_trials(b, dy, me, d),
                                 _fp_loop(belief, dyn, meas, data, sub), n, m, share, ">= 50x")
    cases = {k: v for k, v in cases.items() if v is not None}
    dyn, meas = _models(2)
    M = 10
    mix = we.GaussianMixture(rng.dirichlet(np.ones(M)), rng.standard_normal((M, 2)),
                             np.repeat(np.eye(2)[None], M, 0))
    mt = we.MixtureTrials.repeat(mix, B)
    ys = rng.standard_normal((B, T, 1))

    def gsf_loop():
        for b in range(sub):
            belief = mix
            for k in range(T):
                belief = we.gsf_update(we.predict(belief, dyn), meas, ys[b, k])

    cases[(2, f"GSF M={M}, one prior")] = (lambda: we.run_filter_trials(mt, dyn, meas, ys), gsf_loop, 2, 1, 0.0,
                                          ">= 30x (loop: predict + gsf_update)")
    per = {name: ([], [], []) for name in cases}
    from wasserstein_est.filtering.trials import compiled_kalman_run

    compiled = compiled_kalman_run() is not None  # loaded before the rounds: its one-time cost (~1 s) is not timed
    print(f"compiled Kalman kernel (Numba): {'loaded' if compiled else 'not available'}")
    with threadpool_limits(1):
        for name, (batched, *_rest) in cases.items():
            batched()  # warm-up
        for _ in range(args.repeats):  # interleaved rounds: a change of machine speed hits both sides of a ratio
            for name, (batched, loop, *_rest) in cases.items():
                per[name][0].append(_seconds(batched) / (B * T))
                per[name][1].append(_seconds(loop) / (sub * T))
                if "GSF" not in name[1]:
                    per[name][2].append(_seconds(_numpy_recursion(batched)) / (B * T))
    load = os.getloadavg()
    print(f"machine: {machine_line()}; BLAS 1 thread; load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")
    print(f"B = {B} trials, T = {T} steps; loops over {sub} trials")
    rows = []
    for (n, label), (_, _, n_, m, share, target) in cases.items():
        a, b, c = (np.array(v) for v in per[(n, label)])
        numpy_cols = [f"{np.median(c) * 1e6:.2f}", f"{np.median(b / c):.0f}x"] if len(c) else ["", ""]
        rows.append([label, n_, m, f"{share:.0%}", f"{np.median(a) * 1e6:.2f}", f"{np.median(b) * 1e6:.1f}",
                     f"{np.median(b / a):.0f}x", *numpy_cols, target])
    print_table(["filter (Kalman: run_filter_trials vs FilterPy predict + update)", "n", "sensor dim m",
                 "missing rows", "batched (us / trial-step)", "per-trial loop (us / trial-step)", "speed-up",
                 "NumPy recursion (us / trial-step)", "its speed-up", "target"], rows)


if __name__ == "__main__":
    main()
