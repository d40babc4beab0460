"""gsf_update (vectorized) against per-component loops of FilterPy and pyest.

Run:  python benchmarks/bench_gsf_update.py
Needs the ``bench`` extra (``pip install ".[bench]"``: filterpy, pyest).
Prints a Markdown table of median times per update and the speed-up ratios (the median of
interleaved per-round ratios; BLAS pinned to one thread).  The sensor measures the full state
(m = n), as in the paper's example.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from _timing import machine_line, median_seconds, print_table  # noqa: E402

import wasserstein_est as we  # noqa: E402


def _instance(M: int, n: int, rng):
    w = rng.dirichlet(np.ones(M))
    means = rng.standard_normal((M, n))
    A = rng.standard_normal((M, n, n))
    covs = A @ np.swapaxes(A, 1, 2) + n * np.eye(n)
    m = n  # full-state measurement, as in the paper's example
    C, R = np.eye(m, n), 0.1 * np.eye(m)
    y = rng.standard_normal(m)
    return w, means, covs, C, R, y


def _filterpy_loop(w, means, covs, C, R, y):
    from filterpy.kalman import KalmanFilter

    n, m = means.shape[1], C.shape[0]
    kfs = [KalmanFilter(dim_x=n, dim_z=m) for _ in range(len(w))]

    def run():
        out_w = np.empty(len(w))
        out_m = np.empty_like(means)
        out_P = np.empty_like(covs)
        for i, kf in enumerate(kfs):
            kf.x, kf.P, kf.H, kf.R = means[i].copy(), covs[i].copy(), C, R
            kf.update(y)
            out_w[i], out_m[i], out_P[i] = w[i] * kf.likelihood, kf.x, kf.P
        return out_w / out_w.sum(), out_m, out_P

    return run


def _pyest_update(w, means, covs, C, R, y):
    import pyest.gm as pygm
    from pyest.filters.Gmkf import GmkfUpdate

    upd = GmkfUpdate(R=R, H=C)
    prior = pygm.GaussianMixture(w, means, covs)
    return lambda: upd.update(prior, y)


def _interleaved_ratio(ours, peer, rounds: int = 7) -> tuple[float, float, float]:
    """Median times of ``ours`` and ``peer`` and the median of their per-round ratios (peer / ours)."""
    a, b = [], []
    for _ in range(rounds):  # interleaved: a change of machine speed hits both sides of a ratio
        a.append(median_seconds(ours, repeats=5))
        b.append(median_seconds(peer, repeats=5))
    a, b = np.array(a), np.array(b)
    return float(np.median(a)), float(np.median(b)), float(np.median(b / a))


def main() -> None:
    from threadpoolctl import threadpool_limits

    rng = np.random.default_rng(0)
    rows = []
    with threadpool_limits(1):
        for n in (2, 6):
            for M in (1, 10, 100):
                w, means, covs, C, R, y = _instance(M, n, rng)
                prior, meas = we.GaussianMixture(w, means, covs), we.LinearMeasurement(C, R)
                ours = lambda: we.gsf_update(prior, meas, y)  # noqa: E731
                fp_run = _filterpy_loop(w, means, covs, C, R, y)
                # cross-check before timing: the three implementations agree
                np.testing.assert_allclose(fp_run()[1], ours().means, rtol=1e-9, atol=1e-12)
                t_ours, fp, ratio = _interleaved_ratio(ours, fp_run)
                try:
                    pe_run = _pyest_update(w, means, covs, C, R, y)
                    np.testing.assert_allclose(pe_run().m, ours().means, rtol=1e-9, atol=1e-12)
                    _, pe, pe_ratio = _interleaved_ratio(ours, pe_run, rounds=3)
                    pe_cells = [f"{pe * 1e6:.0f}", f"{pe_ratio:.1f}x"]
                except ImportError:
                    pe_cells = ["not installed", "-"]
                rows.append([M, n, n, f"{t_ours * 1e6:.1f}", f"{fp * 1e6:.0f}", f"{ratio:.1f}x", *pe_cells])
    load = os.getloadavg()
    print(f"Machine: {machine_line()}; BLAS 1 thread; load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")
    print_table(
        ["M", "n", "sensor dim m", "gsf_update (us)", "FilterPy loop (us)", "speed-up vs FilterPy",
         "pyest GmkfUpdate (us)", "speed-up vs pyest"],
        rows,
    )


if __name__ == "__main__":
    main()
