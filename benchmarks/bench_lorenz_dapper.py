"""DAPPER's EnKF('Sqrt') / LETKF and PartFilt against ours on the same truth: rmse.a, rmv.a and wall time per run.

The truth is DAPPER's own ``HMM.simulate()`` with a fixed seed (checked equal, to the bit, to
our RK4 trajectory from its initial state), given to both.  For each N and each of
``--seeds`` filter seeds, the runs are interleaved (DAPPER's EnKF, ours, DAPPER's PF, ours),
BLAS pinned to one thread.  The options are the tuned table's
(``wasserstein_est.experiments.lorenz.settings.TUNED``), the same for both.  The check:
our mean rmse.a is within sampling error of DAPPER's, |diff| <= 3 sqrt(sd_D^2 + sd_ours^2) / sqrt(seeds).

With ``--etpf``, our ETPF (exact coupling, TUNED options) runs on the same truth and seeds
right after each DAPPER PartFilt run, for the speed target "a whole L63 run no slower than
DAPPER's PartFilt at the same N" (its rmse.a is another filter's: no agreement check).

    python benchmarks/bench_lorenz_dapper.py                        # sakov2012, N = 10 and 100
    python benchmarks/bench_lorenz_dapper.py --setting sakov2008 --sizes 20
    python benchmarks/bench_lorenz_dapper.py --sizes 20,100,500 --seeds 2 --etpf
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))


def dapper_truth(setting, seed: int):
    """DAPPER's HMM.simulate() of ``setting`` seeded by ``seed``: xx (K + 1, n), yy (Ko + 1, n)."""
    import dapper.tools.progressbar as pb
    from dapper.tools.seeding import set_seed

    from _lorenz_dapper import dapper_hmm

    pb.disable_progbar = True
    HMM = dapper_hmm(setting)
    set_seed(seed)
    xx, yy = HMM.simulate()
    return xx, np.stack(yy)


def main(argv=None) -> int:
    from threadpoolctl import threadpool_limits

    from _lorenz_dapper import dapper_run
    from _timing import machine_line, print_table
    from wasserstein_est.experiments.lorenz.experiment import method_seed, run_method, warm_imports
    from wasserstein_est.experiments.lorenz.settings import default_options, get_setting
    from wasserstein_est.experiments.lorenz.truth import check_truth, trajectory

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--setting", default="sakov2012", choices=("sakov2012", "sakov2008"))
    p.add_argument("--sizes", default=None, help="comma-separated N (default 10,100; sakov2008: 20)")
    p.add_argument("--seeds", type=int, default=3, help="filter seeds per method and N (default 3)")
    p.add_argument("--ko", type=int, default=1000, help="last observation index (default 1000, DAPPER's)")
    p.add_argument("--burn-in", type=float, default=None, help="default the setting's (16 / 20)")
    p.add_argument("--truth-seed", type=int, default=3000)
    p.add_argument("--etpf", action="store_true", help="also time our ETPF against DAPPER's PartFilt")
    args = p.parse_args(argv)
    warm_imports()
    setting = get_setting(args.setting).with_length(Ko=args.ko, burn_in=args.burn_in)
    sizes = [int(v) for v in (args.sizes or ("10,100" if args.setting == "sakov2012" else "20")).split(",")]
    xx, yy = dapper_truth(setting, args.truth_seed)
    check_truth(setting, xx, yy, source="DAPPER's truth")
    same = np.array_equal(trajectory(setting, xx[0]), xx)
    print(f"# {args.setting}, Ko = {args.ko}, DAPPER truth seed {args.truth_seed}; our RK4 trajectory from its x0 "
          f"equals DAPPER's xx to the bit: {same}")
    print(f"# {machine_line()}; load average {os.getloadavg()[0]:.1f} at start")
    results = {}
    with threadpool_limits(1):
        for N in sizes:
            for s in range(args.seeds):
                for method in ("enkf", "pf"):
                    opts = default_options(args.setting, method, N)
                    ss = method_seed(args.truth_seed, s, method, N)
                    d = dapper_run(setting, method, N, opts, xx, yy, int(ss.generate_state(1)[0]))
                    o = run_method(setting, method, opts, N, xx, yy, np.random.default_rng(ss))
                    results.setdefault((method, N), []).append((d, o))
                    if method == "pf" and args.etpf:
                        eo = run_method(setting, "etpf", default_options(args.setting, "etpf", N), N, xx, yy,
                                        np.random.default_rng(method_seed(args.truth_seed, s, "etpf", N)))
                        results.setdefault(("etpf", N), []).append((d, eo))
    rows = []
    for (method, N), pairs in results.items():
        d = np.array([np.inf if a["rmse_a"] is None else a["rmse_a"] for a, _ in pairs])
        o = np.array([np.inf if b["rmse_a"] is None else b["rmse_a"] for _, b in pairs])
        dv = np.mean([a["rmv_a"] or np.nan for a, _ in pairs])
        ov = np.mean([b["rmv_a"] or np.nan for _, b in pairs])
        sd_d, sd_o = (np.std(d, ddof=1), np.std(o, ddof=1)) if len(d) > 1 else (0.0, 0.0)
        tol = 3 * np.sqrt(sd_d**2 + sd_o**2) / np.sqrt(len(d))
        agree = bool(np.all(np.isfinite(d)) and np.all(np.isfinite(o)) and abs(d.mean() - o.mean()) <= tol)
        check = "yes" if agree else f"NO (tol {tol:.3f})"
        td = np.median([a["seconds"] for a, _ in pairs])
        to = np.median([b["seconds"] for _, b in pairs])
        ratio = np.median([b["seconds"] / a["seconds"] for a, b in pairs])
        name = {"enkf": "LETKF" if "radius" in default_options(args.setting, method, N) else "EnKF-Sqrt",
                "pf": "PartFilt", "etpf": "our ETPF vs DAPPER PartFilt"}[method]
        if method == "etpf":
            check = "n/a (other filters)"
        rows.append([name, N, f"{d.mean():.3f} +- {sd_d:.3f}", f"{o.mean():.3f} +- {sd_o:.3f}",
                     check, f"{dv:.3f}", f"{ov:.3f}", f"{td:.1f}", f"{to:.1f}",
                     f"{ratio:.2f}"])
    print_table(["method", "N", "DAPPER rmse.a", "ours rmse.a", "within sampling error", "DAPPER rmv.a",
                 "ours rmv.a", "DAPPER s/run", "ours s/run", "time ours/DAPPER"], rows)
    print(f"# {args.seeds} filter seeds each; load average {os.getloadavg()[0]:.1f} at end; "
          f"finished {time.strftime('%H:%M:%S')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
