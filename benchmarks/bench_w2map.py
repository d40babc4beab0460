"""Cost of one w2map_update against one GSF update and a bootstrap-PF update of equal accuracy.

Duffing size: the paper's 10-component prior (n = 2), cubic sensor y = x1^3 + v, R = 0.1.

"Equal accuracy": the PF update is the self-normalized importance-sampling
posterior mean of N_pf prior particles (weights, mean, systematic resampling).
Its MSE E||x - xhat||^2 over the same (x, y) test draws is measured for
N_pf = 250, 500, ..., 32000; the table times the smallest N_pf whose MSE is
within 0.5 % of the gsf-class map's (the PF approaches Bayes as N_pf grows and
the map sits within ~1 % of Bayes on this problem).

Timed per update (defaults: ridge by 5-fold CV, N by the learning curve): the
joint draws, the GSF map, the cross-validation and final least squares, the
conditional covariance and the transport of the draws.  The ``particles`` row
is the Duffing filter's call (degree 2, a 2000-particle cloud transported).
Rounds are interleaved (one call of every row per round, so a change of machine
load hits every row alike); the table gives the median per row and the median
of the per-round ratios to the GSF; BLAS/OpenMP pinned to one thread.

Run:  python benchmarks/bench_w2map.py [--rounds 15] [--joint]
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

ROOT = Path(__file__).resolve().parent.parent
R = 0.1


def pf_update(particles, y, rng):
    """One bootstrap-PF measurement update: weights, posterior mean, systematic resampling."""
    lw = -0.5 * (y[0] - particles[:, 0] ** 3) ** 2 / R
    w = np.exp(lw - lw.max())
    w /= w.sum()
    mean = w @ particles
    n = particles.shape[0]
    idx = np.minimum(np.searchsorted(np.cumsum(w), (rng.random() + np.arange(n)) / n), n - 1)
    return mean, particles[idx]


def pf_mse(prior, X, Y, n_pf, rng):
    est = np.array([pf_update(prior.sample(n_pf, rng), y, rng)[0] for y in Y])
    return float(np.mean(np.sum((X - est) ** 2, axis=1)))


def _seconds(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def main() -> None:
    from threadpoolctl import threadpool_limits

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=15)
    ap.add_argument("--joint", action="store_true", help="also time the joint class (~10 s a call)")
    args = ap.parse_args()
    prior = we.load_problem(ROOT / "problems" / "duffing_10_component.json").prior
    meas = we.NonlinearMeasurement(lambda x: x[0] ** 3, [[R]], 2)
    rng = np.random.default_rng(0)
    with threadpool_limits(limits=1):
        X, Y = we.sample_joint(prior, meas, 2000, rng=rng)
        fit = we.fit_w2_map(prior, meas, rng=rng)  # the defaults
        target = fit.mse(X, Y)
        n_pf, mses = None, {}
        for n in (250, 500, 1000, 2000, 4000, 8000, 16000, 32000):
            mses[n] = pf_mse(prior, X, Y, n, rng)
            if mses[n] <= 1.005 * target:
                n_pf = n
                break
        n_pf = n_pf or 32000
        y = Y[0]
        cloud = prior.sample(2000, rng)
        pf_parts = prior.sample(n_pf, rng)
        rows = {
            "gsf_update (unscented)": lambda: we.gsf_update(prior, meas, y),
            f"bootstrap PF update, N_pf = {n_pf}": lambda: pf_update(pf_parts, y, rng),
            "w2map_update (gsf, degree 1)": lambda: we.w2map_update(prior, meas, y, rng=rng),
            "w2map_update (gsf, degree 2, particles=2000)": lambda: we.w2map_update(
                prior, meas, y, rng=rng, degree=2, particles=cloud),
            "w2map_update (affine)": lambda: we.w2map_update(prior, meas, y, map_class="affine", rng=rng),
        }
        if args.joint:
            rows["w2map_update (joint)"] = lambda: we.w2map_update(prior, meas, y, map_class="joint", rng=rng)
        for fn in rows.values():  # warm-up (imports, caches)
            fn()
        times = {k: [] for k in rows}
        for _ in range(args.rounds):
            for k, fn in rows.items():
                times[k].append(_seconds(fn))
    base = np.array(times["gsf_update (unscented)"])
    table = []
    for k, t in times.items():
        t = np.array(t)
        table.append([k, f"{1e3 * np.median(t):.2f}", f"{np.median(t / base):.3g}"])
    print(machine_line())
    print(f"load average {os.getloadavg()[0]:.1f}; {args.rounds} interleaved rounds; default fit: N = {fit.n_train}, "
          f"ridge {fit.ridge:g}; its test MSE {target:.4f} on 2000 draws; PF MSE by N_pf: "
          + ", ".join(f"{k}: {v:.4f}" for k, v in mses.items()))
    print_table(["update", "ms per update (median)", "x GSF (median of round ratios)"], table)


if __name__ == "__main__":
    main()
