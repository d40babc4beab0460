"""One ETPF analysis (Lorenz-63-sized, d = 3) by coupling solver and ensemble size, with the
EnKF and the PF analyses beside it; interleaved rounds, BLAS on one thread, medians.

    python benchmarks/bench_etpf.py [--sizes 100,500,1000] [--rounds 7]

Prints a table of milliseconds per analysis and the share of it spent in the coupling
solver (POT's network simplex / Sinkhorn).  The issue's targets for the exact coupling:
1.5 / 40 / 185 ms at N = 100 / 500 / 1000.
"""

import argparse
import platform
import time

import numpy as np
from threadpoolctl import threadpool_limits

import wasserstein_est as we
from wasserstein_est.updates.ensemble.etpf import exact_coupling, sinkhorn_coupling, squared_distances


def forecast(N: int, seed: int = 0) -> we.Ensemble:
    """An L63 forecast ensemble: members spun onto the attractor, 0.25 time units apart from the truth."""
    rng = np.random.default_rng(seed)
    dyn = we.lorenz63_dynamics(dt=0.01, steps=25)
    X = np.array([1.509, -1.531, 25.46]) + rng.normal(size=(N, 3))
    for _ in range(8):
        X = dyn.f(X)
    return we.Ensemble(X)


def seconds(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="100,500,1000")
    ap.add_argument("--rounds", type=int, default=7)
    args = ap.parse_args(argv)
    sizes = [int(s) for s in args.sizes.split(",")]
    meas = we.LinearMeasurement(np.eye(3), 2.0 * np.eye(3))
    cases = {
        "etpf exact": lambda ens, y: we.etpf_update(ens, meas, y),
        "etpf sinkhorn eps=0.05": lambda ens, y: we.etpf_update(ens, meas, y, method="sinkhorn", epsilon=0.05),
        "enkf sqrt": lambda ens, y: we.enkf_update(ens, meas, y),
        "pf (resample, reg)": lambda ens, y: we.pf_update(ens, meas, y, regularization=1.0, rng=0),
    }
    solvers = {"etpf exact": lambda w, M: exact_coupling(w, M),
               "etpf sinkhorn eps=0.05": lambda w, M: sinkhorn_coupling(w, M, 0.05)}
    times = {(c, N): [] for c in cases for N in sizes}
    solver_times = {(c, N): [] for c in solvers for N in sizes}
    with threadpool_limits(1):
        data = {N: forecast(N) for N in sizes}
        ys = {N: data[N].mean + np.array([0.7, -0.5, 0.3]) for N in sizes}
        for _ in range(args.rounds):  # interleaved: every case and size once per round
            for N in sizes:
                ens, y = data[N], ys[N]
                for c, fn in cases.items():
                    times[(c, N)].append(seconds(lambda: fn(ens, y)))
                w = we.etpf_update(ens, meas, y).weights
                M = squared_distances(ens.members)
                for c, fn in solvers.items():
                    solver_times[(c, N)].append(seconds(lambda: fn(w, M)))
    print(f"machine: {platform.processor() or platform.machine()}, {platform.python_version()}, numpy "
          f"{np.__version__}, BLAS 1 thread; d = 3, m = 3 (full observation), medians of {args.rounds} rounds")
    print(f"{'analysis':26s}" + "".join(f"{'N=' + str(N):>16s}" for N in sizes))
    for c in cases:
        row = ""
        for N in sizes:
            ms = 1e3 * np.median(times[(c, N)])
            share = f" ({np.median(solver_times[(c, N)]) / np.median(times[(c, N)]):.0%})" if c in solvers else ""
            row += f"{ms:10.2f} ms{share:>5s}" if share else f"{ms:13.2f} ms"
        print(f"{c:26s}{row}")
    print("(%) = share of the analysis spent in the coupling solver")


if __name__ == "__main__":
    main()
