"""Many trials at once: run_filter_trials against per-trial loops (FilterPy for Kalman, gsf_update for the GSF).

Run:  python benchmarks/bench_trials.py [--trials 1000] [--steps 100]
Needs FilterPy (the ``test`` extra).  Prints a Markdown table of the time per
trial-step (median of interleaved rounds) and the speed-up (median of the per-round ratios); the loops are timed on a
subset of trials (their cost per trial-step does not depend on B).  The Kalman
filter runs twice: every trial from one prior (``GaussianTrials.repeat``, as
in a Monte Carlo study: the covariance part is then the same for all trials
and computed once per step) and from B distinct priors (computed B times).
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


def _seconds(fn) -> float:
    """Wall time of one call (the rounds, interleaved, give the median)."""
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--trials", type=int, default=1000)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    from filterpy.kalman import KalmanFilter

    B, T = args.trials, args.steps
    rng = np.random.default_rng(0)
    F = np.array([[1.0, 1.0], [0.0, 1.0]])
    Q, C, R = 0.01 * np.eye(2), np.array([[1.0, 0.0]]), np.array([[0.5]])
    dyn, meas = we.LinearDynamics(F, Q), we.LinearMeasurement(C, R)
    ys = rng.standard_normal((B, T, 1))
    g = we.Gaussian([0.0, 1.0], np.eye(2))
    gt = we.GaussianTrials.repeat(g, B)  # one prior for all trials: the covariance part is computed once
    A = rng.standard_normal((B, 2, 2))
    gd = we.GaussianTrials(rng.standard_normal((B, 2)), A @ np.swapaxes(A, 1, 2) + 0.5 * np.eye(2))  # distinct
    sub = max(1, min(B, 20))  # trials of the loops

    def fp_loop(belief=gt):
        for b in range(sub):
            kf = KalmanFilter(dim_x=2, dim_z=1)
            kf.x, kf.P, kf.F, kf.Q, kf.H, kf.R = belief.means[b].copy(), belief.covs[b].copy(), F, Q, C, R
            for k in range(T):
                kf.predict()
                kf.update(ys[b, k])

    M = 10
    mix = we.GaussianMixture(rng.dirichlet(np.ones(M)), rng.standard_normal((M, 2)),
                             np.repeat(np.eye(2)[None], M, 0))
    mt = we.MixtureTrials.repeat(mix, B)

    def gsf_loop():
        for b in range(sub):
            belief = mix
            for k in range(T):
                belief = we.gsf_update(we.predict(belief, dyn), meas, ys[b, k])

    cases = {"kalman": (lambda: we.run_filter_trials(gt, dyn, meas, ys), fp_loop),
             "kalman_distinct": (lambda: we.run_filter_trials(gd, dyn, meas, ys), lambda: fp_loop(gd)),
             "gsf": (lambda: we.run_filter_trials(mt, dyn, meas, ys), gsf_loop)}
    per = {name: ([], []) for name in cases}
    for _ in range(args.repeats):  # interleaved rounds: a change of machine speed hits both sides of a ratio
        for name, (batched, loop) in cases.items():
            per[name][0].append(_seconds(batched) / (B * T))
            per[name][1].append(_seconds(loop) / (sub * T))
    (t_batch, t_fp), (t_dbatch, t_dfp), (t_gbatch, t_gloop) = ((float(np.median(a)), float(np.median(b)))
                                                               for a, b in per.values())
    ratio = {name: float(np.median(np.divide(b, a))) for name, (a, b) in per.items()}
    load = os.getloadavg()
    print(f"machine: {machine_line()}; load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")
    print(f"B = {B} trials, T = {T} steps, 2-state constant velocity, scalar sensor; loops over {sub} trials")
    print_table(
        ["filter", "batched (us / trial-step)", "per-trial loop (us / trial-step)", "speed-up", "target"],
        [["Kalman, one prior: run_filter_trials vs FilterPy predict+update", f"{t_batch * 1e6:.2f}",
          f"{t_fp * 1e6:.1f}", f"{ratio['kalman']:.0f}x", ">= 50x"],
         ["Kalman, B distinct priors: the same", f"{t_dbatch * 1e6:.2f}", f"{t_dfp * 1e6:.1f}",
          f"{ratio['kalman_distinct']:.0f}x", ">= 50x"],
         [f"GSF M={M}: run_filter_trials vs predict+gsf_update loop", f"{t_gbatch * 1e6:.2f}",
          f"{t_gloop * 1e6:.1f}", f"{ratio['gsf']:.0f}x", ">= 30x"]],
    )


if __name__ == "__main__":
    main()
