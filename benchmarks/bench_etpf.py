"""One ETPF analysis (Lorenz-63-sized, d = 3) by coupling solver and ensemble size, with the
EnKF and the PF analyses beside it; interleaved rounds, BLAS on one thread, medians.

    python benchmarks/bench_etpf.py [--sizes 100,500,1000] [--rounds 7] [--cases spun,filter]

Two forecast ensembles per N:

- ``spun``: N members drawn around DAPPER's x0 and spun 8 forecasts (2 time units) onto
  the attractor, observed at their mean plus a fixed offset.  Their spread is that of
  the attractor (tens), so the weights are far more degenerate than in a filter.
- ``filter``: the forecast ensemble and the observation of analysis ko = 100 of an
  actual run of our ETPF (sakov2012, exact coupling, rejuvenation 0.3: TUNED at N >= 50)
  on the truth of trial 0 of ``benchmarks/lorenz_heldout.py``: the weights as a running
  filter sees them.

Prints, per case, N_eff and K (members left in the LP, the rest carrying <= 1e-15 of the
mass), then milliseconds per analysis and the share of it spent in the coupling solver
(POT's network simplex / Sinkhorn).  The issue's targets for the exact coupling: 1.5 / 40
/ 185 ms at N = 100 / 500 / 1000.
"""

import argparse
import os
import platform
import time

import numpy as np
from threadpoolctl import threadpool_limits

import wasserstein_est as we
from wasserstein_est.updates.ensemble.etpf import exact_coupling, sinkhorn_coupling, squared_distances, support

FILTER_KO = 100


def forecast(N: int, seed: int = 0) -> tuple[we.Ensemble, np.ndarray]:
    """The ``spun`` case: members spun onto the attractor (8 forecasts), observed at their mean + an offset."""
    rng = np.random.default_rng(seed)
    dyn = we.lorenz63_dynamics(dt=0.01, steps=25)
    X = np.array([1.509, -1.531, 25.46]) + rng.normal(size=(N, 3))
    for _ in range(8):
        X = dyn.f(X)
    return we.Ensemble(X), X.mean(axis=0) + np.array([0.7, -0.5, 0.3])


def filter_forecast(N: int) -> tuple[we.Ensemble, np.ndarray]:
    """The ``filter`` case: the forecast and observation of analysis FILTER_KO of our ETPF on truth 0."""
    from wasserstein_est.experiments.lorenz.experiment import truth_seed
    from wasserstein_est.experiments.lorenz.settings import get_setting
    from wasserstein_est.experiments.lorenz.truth import simulate_truth

    setting = get_setting("sakov2012")
    _, yy = simulate_truth(setting, np.random.default_rng(truth_seed(2012, 0)))
    rng = np.random.default_rng(N)
    E0 = np.asarray(setting.x0) + np.sqrt(setting.x0_var) * rng.standard_normal((N, 3))
    run = we.run_filter(we.Ensemble(E0), setting.dynamics(), setting.measurement(), yy[:FILTER_KO + 1],
                        update="etpf", rejuvenation=0.3, rng=rng)
    return run.priors[FILTER_KO], yy[FILTER_KO]


def seconds(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="100,500,1000")
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--cases", default="spun,filter", help="forecast ensembles: spun, filter (module docstring)")
    args = ap.parse_args(argv)
    sizes = [int(s) for s in args.sizes.split(",")]
    makers = {"spun": forecast, "filter": filter_forecast}
    kinds = args.cases.split(",")
    meas = we.LinearMeasurement(np.eye(3), 2.0 * np.eye(3))
    cases = {
        "etpf exact": lambda ens, y: we.etpf_update(ens, meas, y),
        "etpf sinkhorn eps=0.05": lambda ens, y: we.etpf_update(ens, meas, y, method="sinkhorn", epsilon=0.05),
        "enkf sqrt": lambda ens, y: we.enkf_update(ens, meas, y),
        "pf (resample, reg)": lambda ens, y: we.pf_update(ens, meas, y, regularization=1.0, rng=0),
    }
    solvers = {"etpf exact": lambda w, M: exact_coupling(w, M),
               "etpf sinkhorn eps=0.05": lambda w, M: sinkhorn_coupling(w, M, 0.05)}
    times = {(k, c, N): [] for k in kinds for c in cases for N in sizes}
    solver_times = {(k, c, N): [] for k in kinds for c in solvers for N in sizes}
    with threadpool_limits(1):
        data = {(k, N): makers[k](N) for k in kinds for N in sizes}
        inputs = {}
        for (k, N), (ens, y) in data.items():
            w = we.etpf_update(ens, meas, y).weights
            inputs[k, N] = (w, squared_distances(ens.members))
        for _ in range(args.rounds):  # interleaved: every case, ensemble and size once per round
            for k in kinds:
                for N in sizes:
                    (ens, y), (w, M) = data[k, N], inputs[k, N]
                    for c, fn in cases.items():
                        times[(k, c, N)].append(seconds(lambda: fn(ens, y)))
                    for c, fn in solvers.items():
                        solver_times[(k, c, N)].append(seconds(lambda: fn(w, M)))
    print(f"machine: {platform.processor() or platform.machine()}, {platform.python_version()}, numpy "
          f"{np.__version__}, BLAS 1 thread; d = 3, m = 3 (full observation), medians of {args.rounds} rounds; "
          f"load {os.getloadavg()[0]:.1f}")
    for k in kinds:
        print(f"\nforecast ensemble: {k}")
        print(f"{'N_eff / K in the LP':26s}" + "".join(
            f"{f'{1 / (inputs[k, N][0] @ inputs[k, N][0]):.1f} / {int(support(inputs[k, N][0]).sum())}':>16s}"
            for N in sizes))
        print(f"{'analysis':26s}" + "".join(f"{'N=' + str(N):>16s}" for N in sizes))
        for c in cases:
            row = ""
            for N in sizes:
                ms = 1e3 * np.median(times[(k, c, N)])
                share = (f" ({np.median(solver_times[(k, c, N)]) / np.median(times[(k, c, N)]):.0%})"
                         if c in solvers else "")
                row += f"{ms:10.2f} ms{share:>5s}" if share else f"{ms:13.2f} ms"
            print(f"{c:26s}{row}")
    print("(%) = share of the analysis spent in the coupling solver")


if __name__ == "__main__":
    main()
