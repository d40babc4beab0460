"""Wall time of the Duffing campaign (all default filters) and where the time goes.

Run:  python benchmarks/bench_duffing.py [--trials 100] [--workers 2] [--profile-steps 10] [--em-init belief]
Prints Markdown tables: the campaign's wall time against the 60 s target for
100 trials on 2 workers (with a progress line per finished trial on stderr
and the machine's load before and after, since the machine may be shared),
and a cProfile breakdown of one default trial run in this process.
"""

from __future__ import annotations

import argparse
import cProfile
import os
import pstats
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from _timing import machine_line, print_table  # noqa: E402

from wasserstein_est.experiments.duffing.campaign import run_campaign  # noqa: E402
from wasserstein_est.experiments.duffing.experiment import DuffingConfig, run_trial  # noqa: E402


def load() -> str:
    return "{:.2f} {:.2f} {:.2f}".format(*os.getloadavg())


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--trials", type=int, default=100)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--profile-steps", type=int, default=20)
    ap.add_argument("--em-init", choices=["kmeans", "belief"], default="kmeans",
                    help="EM start of the mixture filters (the campaign's --em-init; default kmeans)")
    args = ap.parse_args()
    print(f"Machine: {machine_line()}\n")
    cfg = DuffingConfig(em_init=args.em_init)
    t_start = time.perf_counter()

    def progress(done, total):
        print(f"  {done}/{total} trials, {time.perf_counter() - t_start:.0f} s", file=sys.stderr, flush=True)

    load_before = load()
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        run_campaign(cfg, Path(d) / "c", trials=args.trials, workers=args.workers, progress=progress)
        wall = time.perf_counter() - t0
    load_after = load()
    print(f"**Default campaign ({', '.join(cfg.filters)}; --em-init {cfg.em_init}), {args.trials} trials, "
          f"{args.workers} workers**\n")
    print_table(
        ["measurement", "value", "target"],
        [
            [f"{args.trials} trials, --workers {args.workers}", f"{wall:.1f} s",
             "<= 60 s for 100 trials on 2 workers"],
            ["per trial (wall / trials x workers)", f"{wall * args.workers / args.trials:.2f} s", ""],
            ["load average (1, 5, 15 min) before / after", f"{load_before} / {load_after}", ""],
        ],
    )
    pcfg = DuffingConfig(steps=args.profile_steps, em_init=args.em_init)
    prof = cProfile.Profile()
    prof.enable()
    t0 = time.perf_counter()
    run_trial(pcfg, 0)
    t = time.perf_counter() - t0
    prof.disable()
    stats = pstats.Stats(prof)
    wanted = {
        "fit_mixture (scikit-learn GaussianMixture.fit)": "fit_mixture",
        "propagate (RK4, all clouds and sigma points)": "propagate",
        "ngsf_update (CasADi/Ipopt)": "ngsf_update",
        "gsf_step (GSF updates, incl. nGSF warm starts)": "gsf_step",
        "belief_scores (energy and log score)": "belief_scores",
    }
    rows = []
    for label, fn_name in wanted.items():
        cum = sum(v[3] for k, v in stats.stats.items() if k[2] == fn_name and "wasserstein_est" in k[0])
        rows.append([label, f"{cum:.2f} s", f"{100 * cum / t:.0f}%"])
    print(f"\n**Profile of one default trial, {args.profile_steps} steps ({t:.1f} s under cProfile; "
          f"load {load()})**\n")
    print_table(["function (cumulative)", "time", "share"], rows)


if __name__ == "__main__":
    main()
