"""Our PF and DAPPER's PartFilt on the same truths with several filter seeds each: sampling or algorithm?

Both filters run ``--seeds`` filter streams on each held-out truth of
``benchmarks/lorenz_heldout.py`` (the same truth files, seed 2012) at one N with the same
``reg`` and ``NER``; a seed is one initial ensemble and one resampling/jitter stream
(ours: ``SeedSequence(2012, spawn_key=(trial, 7, rep))``; DAPPER's: its global seed set
from the same sequence).  If the algorithms are the same, the lost-track rate and the
rmse.a of the runs that kept track agree within their binomial / sampling error, truth by
truth.  Two worker processes, BLAS one thread; one line per run in ``--out``/runs.jsonl
(a rerun skips the runs already there).

    python benchmarks/lorenz_pf_seeds.py --N 20 --seeds 8 --out results/lorenz_pf_seeds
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


def run_one(job: dict) -> dict:
    from threadpoolctl import threadpool_limits

    from _lorenz_dapper import dapper_run
    from lorenz_heldout import _truth
    from wasserstein_est.experiments.lorenz.experiment import run_method, warm_imports

    warm_imports()
    with threadpool_limits(1):
        setting, xx, yy = _truth(job["setting"], job["trial"], job["Ko"], Path(job["folder"]))
        ss = np.random.SeedSequence(2012, spawn_key=(job["trial"], 7, job["rep"]))
        opts = {"threshold": job["NER"], "regularization": job["reg"]}
        if job["family"] == "ours":
            res = run_method(setting, "pf", opts, job["N"], xx, yy, np.random.default_rng(ss))
        else:
            res = dapper_run(setting, "pf", job["N"], opts, xx, yy, int(ss.generate_state(1)[0]))
    out = {k: v for k, v in job.items() if k != "folder"}
    out.update({k: res[k] for k in ("rmse_a", "lost_track", "seconds", "failure")})
    return out


def _key(j) -> str:
    return json.dumps([j[k] for k in ("family", "trial", "rep", "N", "reg", "NER", "Ko")])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--N", type=int, default=20)
    p.add_argument("--reg", type=float, default=2.4)
    p.add_argument("--NER", type=float, default=0.3)
    p.add_argument("--seeds", type=int, default=8)
    p.add_argument("--truths", default="0,1,2,3")
    p.add_argument("--ko", type=int, default=1000)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--out", default="results/lorenz_pf_seeds")
    a = p.parse_args(argv)
    folder = Path(a.out)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "runs.jsonl"
    done = {}
    if path.exists():
        for line in path.read_text().splitlines():
            r = json.loads(line)
            done[_key(r)] = r
    truths = [int(t) for t in a.truths.split(",")]
    jobs = [dict(setting="sakov2012", folder=str(folder), family=f, trial=t, rep=r, N=a.N, reg=a.reg, NER=a.NER,
                 Ko=a.ko) for r in range(a.seeds) for t in truths for f in ("ours", "dapper")]
    todo = [j for j in jobs if _key(j) not in done]
    from lorenz_heldout import _truth

    for t in truths:  # write the truth files once, before the workers race for them
        _truth("sakov2012", t, a.ko, folder)
    print(f"{len(jobs) - len(todo)} of {len(jobs)} runs in {path}; running {len(todo)}", file=sys.stderr)
    with open(path, "a") as fh, Pool(a.workers) as pool:
        for r in pool.imap_unordered(run_one, todo):
            fh.write(json.dumps(r) + "\n")
            fh.flush()
            done[_key(r)] = r
    print(f"sakov2012, N = {a.N}, reg = {a.reg}, NER = {a.NER}, Ko = {a.ko}; {a.seeds} filter seeds per truth; "
          "lost = rmse.a > 2 or failed; rmse.a median over all seeds / mean over the seeds that kept track")
    print("| truth | ours lost | DAPPER lost | ours median | DAPPER median | ours kept mean | DAPPER kept mean |")
    print("|---|---|---|---|---|---|---|")
    tot = {"ours": [0, 0], "dapper": [0, 0]}
    for t in truths:
        cells = {}
        for f in ("ours", "dapper"):
            rs = [done[_key(j)] for j in jobs if j["trial"] == t and j["family"] == f]
            v = np.array([np.inf if r["rmse_a"] is None else r["rmse_a"] for r in rs])
            lost = int(np.sum(~(v <= 2.0)))
            tot[f][0] += lost
            tot[f][1] += len(v)
            kept = v[v <= 2.0]
            cells[f] = (f"{lost}/{len(v)}", f"{np.median(v):.3f}", f"{kept.mean():.3f}" if kept.size else "-")
        print(f"| {t} | {cells['ours'][0]} | {cells['dapper'][0]} | {cells['ours'][1]} | {cells['dapper'][1]} | "
              f"{cells['ours'][2]} | {cells['dapper'][2]} |")
    print(f"| all | {tot['ours'][0]}/{tot['ours'][1]} | {tot['dapper'][0]}/{tot['dapper'][1]} | | | | |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
