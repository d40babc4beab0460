"""Tune on three truths, report on held-out truths: the issue-17 table, ours and DAPPER's on the same truths.

Stage ``tune``: every method of ours runs each grid entry on the tuning truths
(trials 100, 101, 102 of the campaign seed; ``--tune-ko`` analyses) and the entry
with the lowest mean rmse.a over them is chosen per method and N.  Stage
``heldout``: the chosen entries run on the held-out truths (trials 0..3, Ko = 1000),
with DAPPER's EnKF('Sqrt') / LETKF and PartFilt at the options chosen for our
enkf and pf (the same algorithms), each with its own filter seed.  Every run is
one line of ``runs.jsonl`` in ``--out`` (a rerun skips the lines already there),
two worker processes, BLAS one thread.  Prints the table: rmse.a mean +- sd over
the held-out truths, [k] = runs that lost track (rmse.a > 2), kept in the mean.

    python benchmarks/lorenz_heldout.py --setting sakov2012 --sizes 10,100,20,50 --out results/lorenz_heldout63
    python benchmarks/lorenz_heldout.py --setting sakov2008 --sizes 20 --heldout 0,1 --methods enkf,etpf,hybrid_etpf --out results/lorenz_heldout96
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from multiprocessing import Pool
from pathlib import Path

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))

GRIDS = {
    "sakov2012": {
        # DAPPER's suggested tuning of sakov2012 (EnKF('Sqrt', N=10, infl=1.02, rot=True): 0.60;
        # PartFilt(N=100, reg=2.4, NER=0.3): 0.38), not re-tuned here (CPU budget; one entry = no tuning runs)
        "enkf": [{"inflation": 1.02, "rotate": True}],
        "pf": [{"threshold": 0.3, "regularization": 2.4}],
        # ETPF and hybrid tuned at Ko = 500 on truths 100-102 (issue 17); the second-order correction
        # (Acevedo, de Wiljes and Reich 2017) and the adaptive alpha (largest alpha with N_eff >= ess_target N)
        # are grid entries
        "etpf": [{"rejuvenation": h} for h in (0.1, 0.2, 0.3, 0.45, 0.6)]
        + [{"rejuvenation": h, "second_order": True} for h in (0.05, 0.15)],
        # the hybrid's ETKF stage needs inflation (with 1.0 its spread collapsed to 0.13 and it lost track)
        "hybrid_etpf": [dict(o, inflation=1.02, rotate=True) for o in (
            {"alpha": 0.05, "rejuvenation": 0.05}, {"alpha": 0.1, "rejuvenation": 0.1},
            {"alpha": 0.2, "rejuvenation": 0.1}, {"alpha": 0.3, "rejuvenation": 0.1},
            {"alpha": 0.3, "rejuvenation": 0.2}, {"alpha": 0.5, "rejuvenation": 0.2},
            {"alpha": 0.3, "rejuvenation": 0.05, "second_order": True},
            {"alpha": "adaptive", "ess_target": 0.5, "rejuvenation": 0.1},
            {"alpha": "adaptive", "ess_target": 0.7, "rejuvenation": 0.1},
            {"alpha": "adaptive", "ess_target": 0.9, "rejuvenation": 0.1},
            {"alpha": "adaptive", "ess_target": 0.9, "rejuvenation": 0.2})]
        + [{"alpha": 0.3, "rejuvenation": 0.1, "inflation": 1.05, "rotate": True}],
    },
    "sakov2008": {
        # the LETKF and the localized hybrid get the same grid effort: 24 entries each, every entry on the three
        # tuning truths (Ko = 500, burn-in 5: 400 scored analyses); the LETKF's inflation x radius, the hybrid's
        # alpha x rejuvenation x radius x inflation (rotate on both, as DAPPER's LETKF suggestion).  A first grid
        # (radius 3-8 / 4-6, hybrid inflation 1.02-1.04) had both optima on its edge (largest radius; the hybrid's
        # largest inflation, its 1.02 lost track): both grids moved outwards, to 24 entries each.
        "enkf": [{"inflation": i, "rotate": True, "radius": r} for r in (4.0, 6.0, 8.0, 12.0)
                 for i in (1.01, 1.02, 1.03, 1.04, 1.06, 1.08)],
        "etpf": [{"rejuvenation": 0.2, "radius": 4.0}],
        "hybrid_etpf": [{"alpha": a, "rejuvenation": h, "inflation": i, "rotate": True, "radius": r}
                        for a in (0.05, 0.1, 0.2) for h in (0.05, 0.15) for r in (6.0, 8.0) for i in (1.04, 1.06)],
    },
}
#: Grids for one N in place of the setting's (CPU budget): sakov2008 at N = 40 gets 12 entries per method, both
#: placed around the N = 20 optima (LETKF radius 12 / inflation 1.01-1.02; hybrid alpha 0.05 / radius 8 /
#: inflation 1.04, larger alpha lost track) and reaching out to an unlocalized radius 20.
GRIDS_AT = {
    ("sakov2008", 40): {
        "enkf": [{"inflation": i, "rotate": True, "radius": r} for r in (8.0, 12.0, 20.0)
                 for i in (1.01, 1.02, 1.03, 1.04)],
        "etpf": [{"rejuvenation": 0.2, "radius": 4.0}],
        "hybrid_etpf": [{"alpha": a, "rejuvenation": 0.05, "inflation": i, "rotate": True, "radius": r}
                        for a in (0.02, 0.05) for r in (8.0, 12.0, 20.0) for i in (1.02, 1.04)],
    },
}
TUNE_TRIALS = (100, 101, 102)
TUNE_KO = {"sakov2012": 500, "sakov2008": 200}


def grid_of(setting: str, N: int) -> dict:
    """The tuning grid of ``setting`` at ensemble size N (GRIDS_AT's if it has one)."""
    return GRIDS_AT.get((setting, N), GRIDS[setting])
HELDOUT_TRIALS = (0, 1, 2, 3)
SEED = 2012


def _key(job) -> str:
    fields = ("stage", "setting", "trial", "family", "method", "N", "options", "Ko")
    extra = [job["burn_in"]] if job.get("burn_in") is not None else []  # older runs files have no burn_in
    return json.dumps([job[k] for k in fields] + extra, sort_keys=True)


def _truth(setting_name: str, trial: int, Ko: int, folder: Path, burn_in: float | None = None):
    from wasserstein_est.experiments.lorenz.experiment import truth_seed
    from wasserstein_est.experiments.lorenz.settings import get_setting
    from wasserstein_est.experiments.lorenz.truth import load_truth, simulate_truth

    setting = get_setting(setting_name)
    path = folder / f"truth_{setting_name}_{trial}.npz"
    if not path.exists():
        xx, yy = simulate_truth(setting, np.random.default_rng(truth_seed(SEED, trial)))
        tmp = folder / f".tmp_{os.getpid()}_{path.name}"
        np.savez(tmp, xx=xx, yy=yy)
        os.replace(tmp, path)
    xx, yy = load_truth(path, setting)
    return setting.with_length(Ko=Ko, burn_in=burn_in), xx[:setting.dko * (Ko + 1) + 1], yy[:Ko + 1]


def run_job(job: dict) -> dict:
    from threadpoolctl import threadpool_limits

    from _lorenz_dapper import dapper_run
    from wasserstein_est.experiments.lorenz.experiment import method_seed, run_method, warm_imports
    from wasserstein_est.experiments.lorenz.settings import METHOD_UPDATES
    warm_imports()  # POT's import (~10 s under load) must not land in the first run's wall time
    with threadpool_limits(1):
        setting, xx, yy = _truth(job["setting"], job["trial"], job["Ko"], Path(job["folder"]), job.get("burn_in"))
        ss = method_seed(SEED, job["trial"], job["family"] + job["method"], job["N"])
        if job["family"] == "ours":
            res = run_method(setting, METHOD_UPDATES[job["method"]], job["options"], job["N"], xx, yy,
                             np.random.default_rng(ss))
        else:
            res = dapper_run(setting, job["method"], job["N"], job["options"], xx, yy,
                             int(ss.generate_state(1)[0]))
    out = {k: v for k, v in job.items() if k != "folder"}
    out["key"] = _key(job)
    out.update(res)
    return out


def _done(path: Path) -> dict:
    runs = {}
    if path.exists():
        for line in path.read_text().splitlines():
            try:
                r = json.loads(line)
            except json.JSONDecodeError:
                continue
            runs[r["key"]] = r
    return runs


def _execute(jobs, path: Path, workers: int) -> dict:
    done = _done(path)
    todo = [j for j in jobs if _key(j) not in done]
    print(f"{len(jobs) - len(todo)} of {len(jobs)} runs already in {path}; running {len(todo)}", file=sys.stderr)
    with open(path, "a") as fh, Pool(workers) as pool:
        for i, r in enumerate(pool.imap_unordered(run_job, todo), 1):
            fh.write(json.dumps(r) + "\n")
            fh.flush()
            done[r["key"]] = r
            print(f"  {i}/{len(todo)} {r['stage']} {r['family']} {r['method']} N={r['N']} trial {r['trial']}: "
                  f"rmse.a {r['rmse_a']} ({r['seconds']:.1f} s)", file=sys.stderr, flush=True)
    return done


def _score(vals):
    v = [np.inf if x is None else x for x in vals]
    return float(np.mean(v))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--setting", default="sakov2012", choices=("sakov2012", "sakov2008"))
    p.add_argument("--sizes", default=None, help="comma-separated N (default 10,20,50,100 for L63, 20,40 for L96)")
    p.add_argument("--methods", default=None, help="comma-separated subset of our methods (default: the grid's)")
    p.add_argument("--tune-ko", type=int, default=None,
                   help="Ko of the tuning runs (default 500 for sakov2012, 200 (the issue's T) for sakov2008)")
    p.add_argument("--tune-burn-in", type=float, default=None,
                   help="burn-in of the tuning runs in time units (default the setting's; sakov2008's 20 is 400 "
                   "analyses)")
    p.add_argument("--heldout", default=None, help="comma-separated held-out trials (default 0,1,2,3)")
    p.add_argument("--ko", type=int, default=1000, help="Ko of the held-out runs (default 1000)")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--out", default="results/lorenz_heldout")
    p.add_argument("--json", default=None, metavar="FILE",
                   help="also write the held-out rmse.a per method, N and truth here (the gallery's data)")
    args = p.parse_args(argv)
    if args.tune_ko is None:
        args.tune_ko = TUNE_KO[args.setting]
    methods = list(GRIDS[args.setting]) if args.methods is None else args.methods.split(",")
    sizes = [int(s) for s in (args.sizes or ("10,20,50,100" if args.setting == "sakov2012" else "20,40")).split(",")]
    folder = Path(args.out)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "runs.jsonl"
    base = {"setting": args.setting, "folder": str(folder)}
    if args.tune_burn_in is not None:
        base_tune = dict(base, burn_in=args.tune_burn_in)
    else:
        base_tune = base
    tune = [dict(base_tune, stage="tune", trial=t, family="ours", method=m, N=N, options=o, Ko=args.tune_ko)
            for N in sizes for m in methods if len(grid_of(args.setting, N)[m]) > 1 for o in grid_of(args.setting, N)[m]
            for t in TUNE_TRIALS]
    done = _execute(tune, path, args.workers)
    chosen = {}
    for m in methods:
        for N in sizes:
            grid = grid_of(args.setting, N)
            if len(grid[m]) == 1:
                chosen[m, N] = grid[m][0]
                continue
            scores = [(_score([done[_key(dict(base_tune, stage="tune", trial=t, family="ours", method=m, N=N, options=o,
                                                Ko=args.tune_ko))]["rmse_a"] for t in TUNE_TRIALS]), i)
                      for i, o in enumerate(grid[m])]
            chosen[m, N] = grid[m][min(scores)[1]]
            print(f"tuned {m} N={N}: {chosen[m, N]} (tuning rmse.a {min(scores)[0]:.3f}; grid "
                  f"{', '.join(f'{s:.3f}' for s, _ in scores)})")
    heldout = HELDOUT_TRIALS if args.heldout is None else tuple(int(t) for t in args.heldout.split(","))
    held = []
    for N in sizes:
        for t in heldout:
            for m in methods:
                held.append(dict(base, stage="heldout", trial=t, family="ours", method=m, N=N, options=chosen[m, N],
                                 Ko=args.ko))
            for m in ("enkf", "pf"):
                if m in methods:
                    held.append(dict(base, stage="heldout", trial=t, family="dapper", method=m, N=N,
                                     options=chosen[m, N], Ko=args.ko))
    done = _execute(held, path, args.workers)
    rows = {}
    for j in held:
        r = done[_key(j)]
        rows.setdefault((j["family"], j["method"]), {}).setdefault(j["N"], []).append(r)
    print(f"\n{args.setting}: held-out truths {heldout} (seed {SEED}), Ko = {args.ko}; rmse.a mean +- sd [lost track]; "
          "mean wall time per run")
    print("| method | " + " | ".join(f"N={N}" for N in sizes) + " |")
    print("|---|" + "---|" * len(sizes))
    for (fam, m), byN in rows.items():
        cells = []
        for N in sizes:
            rs = byN.get(N, [])
            if not rs:
                cells.append("-")
                continue
            v = np.array([np.inf if r["rmse_a"] is None else r["rmse_a"] for r in rs])
            lost = sum(bool(r["lost_track"]) for r in rs)
            sec = np.mean([r["seconds"] for r in rs])
            fin = v[np.isfinite(v)]
            cell = f"{np.mean(fin):.3f} +- {np.std(fin, ddof=1) if fin.size > 1 else 0:.3f}" if fin.size else "failed"
            if fin.size < v.size:
                cell += f" ({v.size - fin.size} failed)"
            cells.append(cell + (f" [{lost}]" if lost else "") + f" ({sec:.0f} s)")
        name = ("DAPPER " + {"enkf": "EnKF-Sqrt/LETKF", "pf": "PartFilt"}[m]) if fam == "dapper" else m
        print(f"| {name} | " + " | ".join(cells) + " |")
    print("\nper truth (trials " + ", ".join(map(str, heldout)) + "): rmse.a; mean alpha of the adaptive hybrid")
    for (fam, m), byN in rows.items():
        if fam != "ours" or m not in ("etpf", "hybrid_etpf"):
            continue
        for N in sizes:
            rs = sorted(byN.get(N, []), key=lambda r: r["trial"])
            vals = " / ".join("failed" if r["rmse_a"] is None else f"{r['rmse_a']:.3f}" for r in rs)
            al = [r.get("alpha_mean") for r in rs]
            extra = (" (alpha " + " / ".join(f"{a:.2f}" for a in al) + ")") if chosen[m, N].get("alpha") == "adaptive" \
                and all(a is not None for a in al) else ""
            print(f"  {m} N={N} {chosen[m, N]}: {vals}{extra}")
    (folder / "chosen.json").write_text(json.dumps({f"{m},{N}": o for (m, N), o in chosen.items()}, indent=1))
    if args.json:
        from wasserstein_est.experiments.lorenz.settings import LOST_TRACK

        table = {"setting": args.setting, "ko": args.ko, "truths": list(heldout), "sizes": list(sizes),
                 "lost_track": LOST_TRACK, "command": "python benchmarks/lorenz_heldout.py " + " ".join(argv or sys.argv[1:]),
                 "methods": {(("dapper " if fam == "dapper" else "") + m): {
                     str(N): [r["rmse_a"] for r in sorted(byN.get(N, []), key=lambda r: r["trial"])] for N in sizes}
                     for (fam, m), byN in rows.items()},
                 "options": {m: {str(N): chosen[m, N] for N in sizes} for m in methods}}
        Path(args.json).write_text(json.dumps(table, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
