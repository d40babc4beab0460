"""The Duffing campaign's speed: the batched NumPy EM against scikit-learn's, side by side in one run.

Run:  python benchmarks/bench_duffing.py [--rounds 3] [--campaign] [--trials 100] [--workers 2]
                                         [--blocks 4] [--profile-steps 20] [--em-init kmeans]

Prints Markdown tables, each measured in this one process with the two EM
implementations of :func:`wasserstein_est.filtering.prediction.fit_mixture` interleaved
(``em_backend="sklearn"`` is the code before the batched EM: scikit-learn's
``GaussianMixture``, the reference; ``"numpy"`` the batched EM, the default):

1. the 60 mixture fits of one default trial (their own clouds, captured from
   the trial): time per fit (scikit-learn's k-means start alone, the NumPy fit,
   the scikit-learn fit) and how far the two fits differ (lower bound, weights,
   means, covariances, iterations);
2. whole default trials, the two backends alternating for ``--rounds`` rounds:
   the median ratio numpy / sklearn per trial;
3. with ``--campaign``: the ``--trials``-trial campaign on ``--workers`` workers
   for each backend, built up in ``--blocks`` alternating blocks (resumed), so
   that a change of the machine's load hits both; the wall times, their ratio, and
   the paired per-trial differences of the results
   (``benchmarks/compare_campaigns.py`` on the two folders);
4. a round-off control: nGSF's estimates with the NumPy EM and with the old
   path fed every cloud perturbed by one ulp, each against the old path (nGSF's
   solver and the filter amplify any round-off change alike);
5. a cProfile breakdown of one default trial with the NumPy EM.

BLAS and OpenMP run on one thread (``threadpoolctl``), as inside every trial.
The load average is printed with each table: the machine may be shared.
"""

from __future__ import annotations

import argparse
import cProfile
import os
import pstats
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from _timing import machine_line, print_table  # noqa: E402

from wasserstein_est import prediction  # noqa: E402
from wasserstein_est.experiments.duffing.campaign import run_campaign  # noqa: E402
from wasserstein_est.experiments.duffing.experiment import DuffingConfig, run_trial  # noqa: E402

BACKENDS = ("sklearn", "numpy")


def load() -> str:
    return "{:.1f} {:.1f} {:.1f}".format(*os.getloadavg())


def trial_clouds(cfg: DuffingConfig, trial: int) -> list:
    """The clouds (points, M, seed) every mixture fit of one trial gets."""
    clouds = []
    real = prediction.fit_mixture

    def spy(points, n_components, **kwargs):
        clouds.append((np.array(points), n_components, kwargs["seed"]))
        return real(points, n_components, **kwargs)

    prediction.fit_mixture = spy
    try:
        run_trial(cfg, trial)
    finally:
        prediction.fit_mixture = real
    return clouds


def fits_table(cfg: DuffingConfig, rounds: int) -> None:
    from sklearn.cluster import KMeans
    from threadpoolctl import threadpool_limits

    clouds = trial_clouds(cfg, 0)
    times = {"kmeans": [], "numpy": [], "sklearn": []}
    diff = {"lb": 0.0, "w": 0.0, "mu": 0.0, "P": 0.0}
    same_iter = 0
    with threadpool_limits(limits=1):
        for r in range(rounds):
            for X, M, seed in clouds:
                t0 = time.perf_counter()
                KMeans(n_clusters=M, n_init=1, random_state=np.random.RandomState(seed)).fit(X)
                t1 = time.perf_counter()
                a = prediction.fit_mixture(X, M, seed=seed, em_backend="numpy")
                t2 = time.perf_counter()
                b = prediction.fit_mixture(X, M, seed=seed, em_backend="sklearn")
                t3 = time.perf_counter()
                times["kmeans"].append(t1 - t0)
                times["numpy"].append(t2 - t1)
                times["sklearn"].append(t3 - t2)
                if r == 0:
                    same_iter += a.n_iter == b.n_iter
                    diff["lb"] = max(diff["lb"], abs(a.lower_bound - b.lower_bound))
                    diff["w"] = max(diff["w"], float(np.abs(a.mixture.weights - b.mixture.weights).max()))
                    diff["mu"] = max(diff["mu"], float(np.abs(a.mixture.means - b.mixture.means).max()))
                    size = np.abs(b.mixture.covs).max(axis=(1, 2))[:, None, None]
                    diff["P"] = max(diff["P"], float((np.abs(a.mixture.covs - b.mixture.covs) / size).max()))
    med = {k: float(np.median(v)) * 1e3 for k, v in times.items()}
    n = len(clouds)
    print(f"**The {n} mixture fits of one default trial (their own clouds: {clouds[0][0].shape[0]} points, "
          f"{clouds[0][1]} components), {rounds} interleaved rounds; load {load()}**\n")
    print_table(["fit", "median per fit", "per trial (x n fits)", "numpy / sklearn"], [
        ["scikit-learn GaussianMixture.fit (em_backend='sklearn', the old path)", f"{med['sklearn']:.1f} ms",
         f"{med['sklearn'] * n / 1e3:.2f} s", ""],
        ["batched NumPy EM (em_backend='numpy'), k-means start included", f"{med['numpy']:.1f} ms",
         f"{med['numpy'] * n / 1e3:.2f} s", f"{med['numpy'] / med['sklearn']:.3f}"],
        ["  of which scikit-learn's KMeans start (the same in both)", f"{med['kmeans']:.1f} ms",
         f"{med['kmeans'] * n / 1e3:.2f} s", ""],
        ["  EM iterations alone (numpy - kmeans vs sklearn - kmeans)", f"{med['numpy'] - med['kmeans']:.1f} ms",
         "", f"{(med['numpy'] - med['kmeans']) / (med['sklearn'] - med['kmeans']):.3f}"],
    ])
    print(f"\nnumpy vs sklearn on these fits: max |lower bound diff| {diff['lb']:.1e}, |weights| {diff['w']:.1e}, "
          f"|means| {diff['mu']:.1e}, covariances (relative to each component's size) {diff['P']:.1e}; "
          f"equal iteration counts in {same_iter}/{n} fits\n")


def trials_table(cfg: DuffingConfig, rounds: int) -> None:
    secs = {b: [] for b in BACKENDS}
    for r in range(rounds):
        for b in (BACKENDS if r % 2 == 0 else BACKENDS[::-1]):
            t0 = time.perf_counter()
            run_trial(replace(cfg, em_backend=b), r)
            secs[b].append(time.perf_counter() - t0)
    ratio = np.array(secs["numpy"]) / np.array(secs["sklearn"])
    print(f"**Whole default trials (trials 0..{rounds - 1}, backends alternating), load {load()}**\n")
    print_table(["em_backend", "median trial", "all rounds"], [
        [b, f"{np.median(secs[b]):.2f} s", ", ".join(f"{s:.2f}" for s in secs[b])] for b in BACKENDS
    ] + [["numpy / sklearn (median of per-round ratios)", f"{np.median(ratio):.3f}", ", ".join(f"{q:.3f}" for q in ratio)]])
    print()


def campaign_table(cfg: DuffingConfig, trials: int, workers: int, blocks: int, keep: Path | None) -> None:
    root = Path(tempfile.mkdtemp()) if keep is None else keep
    wall = {b: 0.0 for b in BACKENDS}
    loads = [load()]
    sizes = [int(round(trials * (k + 1) / blocks)) for k in range(blocks)]
    for k, n in enumerate(sizes):
        for b in (BACKENDS if k % 2 == 0 else BACKENDS[::-1]):
            c = replace(cfg, em_backend=b)
            t0 = time.perf_counter()
            run_campaign(c, root / b, trials=n, workers=workers, resume=k > 0)
            wall[b] += time.perf_counter() - t0
            print(f"  block {k + 1}/{blocks} {b}: {n} trials done, {wall[b]:.0f} s so far (load {load()})",
                  file=sys.stderr, flush=True)
        loads.append(load())
    print(f"**{trials}-trial default campaign, --workers {workers}, in {blocks} alternating blocks; load averages "
          f"(1, 5, 15 min) at the block boundaries: {' / '.join(loads)}**\n")
    print_table(["em_backend", "campaign wall time", "per trial x workers"], [
        [b, f"{wall[b]:.1f} s", f"{wall[b] * workers / trials:.2f} s"] for b in BACKENDS
    ] + [["numpy / sklearn", f"{wall['numpy'] / wall['sklearn']:.3f}", ""]])
    print(f"\nThe target: <= 60 s for 100 trials on 2 workers (the old code: 135 s idle, i.e. a ratio <= 0.44).\n")
    print("Paired per-trial differences of the results, numpy - sklearn (benchmarks/compare_campaigns.py):\n")
    sys.stdout.flush()
    subprocess.run([sys.executable, str(Path(__file__).parent / "compare_campaigns.py"), str(root / "sklearn"),
                    str(root / "numpy")], check=True)
    print(f"\n(campaign folders in {root})\n")


def control_table(cfg: DuffingConfig, trials: int) -> None:
    """nGSF's sensitivity: the old path with every cloud perturbed by one ulp, next to the NumPy EM."""
    real = prediction.fit_mixture

    def one_ulp(points, n_components, **kwargs):
        return real(points * (1.0 + 2.0**-52), n_components, **kwargs)

    rows = []
    for t in range(trials):
        ngsf = replace(cfg, filters=("ngsf",))
        old = np.array(run_trial(replace(ngsf, em_backend="sklearn"), t)["filters"]["ngsf"]["means"])
        new = np.array(run_trial(replace(ngsf, em_backend="numpy"), t)["filters"]["ngsf"]["means"])
        prediction.fit_mixture = one_ulp
        try:
            ulp = np.array(run_trial(replace(ngsf, em_backend="sklearn"), t)["filters"]["ngsf"]["means"])
        finally:
            prediction.fit_mixture = real
        rows.append([t, f"{np.abs(new - old).max():.1e}", f"{np.abs(ulp - old).max():.1e}"])
    print(f"**Round-off control, nGSF estimates of trials 0..{trials - 1}: max |difference| over the steps from "
          f"the old path (scikit-learn's EM); load {load()}**\n")
    print_table(["trial", "batched NumPy EM", "old path, each cloud times (1 + 2^-52)"], rows)
    print("\n(nGSF's Ipopt solution moves by its tolerance, ~1e-9..1e-7, under any round-off change of its "
          "prior, and the filter's later steps can grow that; the same happens to the old path perturbed by "
          "one ulp.)\n")


def profile_table(steps: int, em_init: str) -> None:
    pcfg = DuffingConfig(steps=steps, em_init=em_init)
    prof = cProfile.Profile()
    prof.enable()
    t0 = time.perf_counter()
    run_trial(pcfg, 0)
    t = time.perf_counter() - t0
    prof.disable()
    stats = pstats.Stats(prof)
    wanted = {
        "fit_mixture (batched NumPy EM, k-means start included)": ("fit_mixture", "wasserstein_est"),
        "  KMeans.fit (scikit-learn's start)": ("fit", "_kmeans"),
        "propagate (RK4, all clouds and sigma points)": ("propagate", "wasserstein_est"),
        "ngsf_update (CasADi/Ipopt)": ("ngsf_update", "wasserstein_est"),
        "gsf_step (GSF updates, incl. nGSF warm starts)": ("gsf_step", "wasserstein_est"),
        "belief_scores (energy and log score)": ("belief_scores", "wasserstein_est"),
    }
    rows = []
    for label, (fn_name, where) in wanted.items():
        cum = sum(v[3] for k, v in stats.stats.items() if k[2] == fn_name and where in k[0])
        rows.append([label, f"{cum:.2f} s", f"{100 * cum / t:.0f}%"])
    print(f"**Profile of one default trial (em_backend numpy), {steps} steps ({t:.1f} s under cProfile; "
          f"load {load()})**\n")
    print_table(["function (cumulative)", "time", "share"], rows)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rounds", type=int, default=3, help="interleaved rounds of the fit and trial tables")
    ap.add_argument("--campaign", action="store_true", help="also run the campaign with each backend")
    ap.add_argument("--trials", type=int, default=100)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--blocks", type=int, default=4, help="alternating blocks of the campaign comparison")
    ap.add_argument("--keep", type=Path, default=None, help="folder for the two campaigns (default: a temporary one)")
    ap.add_argument("--control-trials", type=int, default=4, help="trials of the round-off control (0: skip)")
    ap.add_argument("--profile-steps", type=int, default=20)
    ap.add_argument("--em-init", choices=["kmeans", "belief"], default="kmeans",
                    help="EM start of the mixture filters (the campaign's --em-init; default kmeans)")
    args = ap.parse_args()
    import scipy.linalg  # noqa: F401  -- load BLAS before threadpoolctl limits it (run_trial does the same)

    print(f"Machine: {machine_line()}\n")
    cfg = DuffingConfig(em_init=args.em_init)
    fits_table(cfg, args.rounds)
    trials_table(cfg, args.rounds)
    if args.campaign:
        campaign_table(cfg, args.trials, args.workers, args.blocks, args.keep)
    if args.control_trials:
        control_table(cfg, args.control_trials)
    profile_table(args.profile_steps, args.em_init)


if __name__ == "__main__":
    main()
