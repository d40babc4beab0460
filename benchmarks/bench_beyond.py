"""Costs of the beyond-the-paper features, side by side in one run.

Run:  python benchmarks/bench_beyond.py
1. per-update cost of the linearizations of a range sensor vs the linear sensor (M = 10, n = 2);
2. a mixture-noise update (K = 2) with reduction back to 10 components;
3. w2_mixture (its default: the Gaussian W2 costs, then POT's network simplex on the weights) vs POT's gmm_ot_loss at M = 10 and 100;
4. gsf_update_batch over T = 1000 measurements vs a loop of gsf_update.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import ot

sys.path.insert(0, str(Path(__file__).parent))
from _timing import machine_line, median_seconds, print_table  # noqa: E402

import wasserstein_est as we  # noqa: E402


def mixture(M, n, rng):
    A = rng.standard_normal((M, n, n))
    return we.GaussianMixture(rng.dirichlet(np.ones(M)), 2 * rng.standard_normal((M, n)),
                              A @ np.swapaxes(A, 1, 2) + 0.3 * np.eye(n))


def main() -> None:
    rng = np.random.default_rng(0)
    print(f"Machine: {machine_line()}\n")
    prior = mixture(10, 2, rng)
    lin = we.LinearMeasurement([[1.0, 0.0]], [[0.1]])
    rng_meas = we.NonlinearMeasurement(lambda x: np.sqrt(x[0] ** 2 + x[1] ** 2), [[0.1]], 2)
    t_lin = median_seconds(lambda: we.gsf_update(prior, lin, [1.0]))
    rows = [["linear C = [1, 0]", f"{t_lin * 1e6:.0f}", "1.0x"]]
    for method in ("first-order", "unscented"):
        t = median_seconds(lambda: we.gsf_update(prior, rng_meas, [2.0], linearization=method))
        rows.append([f"range sensor, {method}", f"{t * 1e6:.0f}", f"{t / t_lin:.1f}x"])
    noise = we.GaussianMixture([0.9, 0.1], np.zeros((2, 1)), np.array([[[0.1]], [[2.0]]]))
    lin0 = we.LinearMeasurement([[1.0, 0.0]], [[0.0]])
    t_mix = median_seconds(lambda: we.mixture_noise_update(prior, lin0, noise, [1.0]))
    t_red = median_seconds(lambda: we.mixture_noise_update(prior, lin0, noise, [1.0], max_components=10), repeats=7)
    rows.append(["mixture noise K = 2 (20 components, exact)", f"{t_mix * 1e6:.0f}", f"{t_mix / t_lin:.1f}x"])
    rows.append(["mixture noise K = 2, reduced to 10 (Runnalls + MW2 cost)", f"{t_red * 1e6:.0f}",
                 f"{t_red / t_lin:.1f}x"])
    print("**GSF update cost by sensor model** (M = 10, n = 2)\n")
    print_table(["update", "median (us)", "vs linear"], rows)

    rows = []
    for M in (10, 100):
        a, b = mixture(M, 2, rng), mixture(M, 2, rng)
        ours = median_seconds(lambda: we.w2_mixture(a, b), repeats=7)
        pot = median_seconds(lambda: ot.gmm.gmm_ot_loss(a.means, b.means, a.covs, b.covs, a.weights, b.weights),
                             repeats=7)
        err = abs(we.w2_mixture(a, b) ** 2 / ot.gmm.gmm_ot_loss(a.means, b.means, a.covs, b.covs, a.weights,
                                                                 b.weights) - 1)
        rows.append([M, f"{ours * 1e3:.2f}", f"{pot * 1e3:.2f}", f"{ours / pot:.1f}x", f"{err:.1e}"])
    print("\n**w2_mixture (default method) vs POT gmm_ot_loss**\n")
    print_table(["M", "ours (ms)", "POT (ms)", "ours / POT", "relative difference of MW2^2"], rows)

    meas = we.LinearMeasurement(np.eye(2), 0.1 * np.eye(2))
    Y = rng.standard_normal((1000, 2))
    t_batch = median_seconds(lambda: we.gsf_update_batch(prior, meas, Y), repeats=7)
    t_loop = median_seconds(lambda: [we.gsf_update(prior, meas, y) for y in Y], repeats=5)
    print("\n**1000 measurements, same prior (M = 10, n = 2)**\n")
    print_table(["gsf_update_batch (ms)", "loop of gsf_update (ms)", "speed-up"],
                [[f"{t_batch * 1e3:.1f}", f"{t_loop * 1e3:.1f}", f"{t_loop / t_batch:.1f}x"]])


if __name__ == "__main__":
    main()
