"""Accuracy over seeds of the default W2-map fit on the cubic sensor (issue 18's first check).

The paper's Duffing prior (10 components), y = x1^3 + v, R = 0.1.  For each seed s:
``fit_w2_map(prior, meas, rng=s)`` with its defaults (ridge and N from the
data), then fresh test draws (their own stream) scored by the map and by the
unscented GSF.  Prints per seed the test MSEs, the map's ratio to the GSF, its
reported generalization MSE over its test MSE, the chosen ridge and N, and a
summary: the worst ratio, the median improvement, the worst |gen/test - 1|.

Run:  python benchmarks/w2map_seeds.py [--seeds 30] [--test 6000] [--degree 1]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

import wasserstein_est as we

ROOT = Path(__file__).resolve().parent.parent


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=30)
    ap.add_argument("--test", type=int, default=6000)
    ap.add_argument("--degree", type=int, default=1)
    args = ap.parse_args()
    prior = we.load_problem(ROOT / "problems" / "duffing_10_component.json").prior
    meas = we.NonlinearMeasurement(lambda x: x[0] ** 3, [[0.1]], 2)
    rows, t0 = [], time.perf_counter()
    print("| seed | N | ridge | GSF test MSE | map test MSE | map / GSF | gen MSE | gen / test | test y outside |")
    print("|---|---|---|---|---|---|---|---|---|")
    for s in range(args.seeds):
        fit = we.fit_w2_map(prior, meas, rng=s, degree=args.degree)
        X, Y = we.sample_joint(prior, meas, args.test, rng=10_000 + s)
        gsf = np.array([p.mean for p in we.gsf_update_batch(prior, meas, Y)])
        e_gsf = float(np.mean(np.sum((X - gsf) ** 2, axis=1)))
        e_map = fit.mse(X, Y)
        out = int(fit.outside_support(Y).sum())
        rows.append((e_map / e_gsf, fit.generalization_mse / e_map))
        print(f"| {s} | {fit.n_train} | {fit.ridge:.0e} | {e_gsf:.4f} | {e_map:.4f} | {e_map / e_gsf:.4f} | "
              f"{fit.generalization_mse:.4f} | {fit.generalization_mse / e_map:.3f} | {out} |")
    r = np.array(rows)
    print(f"\nworst map/GSF {r[:, 0].max():.4f}; median improvement {100 * (1 - np.median(r[:, 0])):.2f} %; "
          f"seeds worse than the GSF {int(np.sum(r[:, 0] > 1))} of {len(r)}; "
          f"gen/test in [{r[:, 1].min():.3f}, {r[:, 1].max():.3f}]; {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
