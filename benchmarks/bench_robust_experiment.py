"""The robust experiment's cost per trial, this tree against an older tree, side by side.

    python benchmarks/bench_robust_experiment.py --old /path/to/old/checkout   # e.g. a `git archive` of main

Each round runs, in fresh subprocesses (interleaved, BLAS pinned to one thread), one task of the
campaign as the engine runs it: the old tree's per-trial task (``campaign_trial`` for each trial: the
lockstep batching of ``trials_block`` never used) and this tree's block task (``campaign_block`` on
the same trials).  Reported: CPU seconds of the task (load-robust: ``time.process_time`` in the child,
imports excluded) and the ratio.  Without ``--old`` only this tree is timed.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from _timing import machine_line, print_table  # noqa: E402

CHILD = r"""
import json, sys, time
from threadpoolctl import threadpool_limits
from wasserstein_est.experiments.robust.experiment import RobustConfig
import wasserstein_est.experiments.robust.campaign as camp
cfg = RobustConfig(T={T}, rhos={rhos})
ids = list(range({trials}))
with threadpool_limits(1):
    t0 = time.process_time()
    if hasattr(camp, "campaign_block"):
        recs = camp.campaign_block(cfg, ids)
    else:
        recs = [camp.campaign_trial(cfg, t) for t in ids]
    cpu = time.process_time() - t0
print(json.dumps({{"cpu": cpu, "kf0": recs[0]["errors"]["large_tv"]["kf"][-1]}}))
"""


def run(tree: str | None, T: int, trials: int, rhos: tuple) -> dict:
    env = dict(os.environ)
    if tree:
        env["PYTHONPATH"] = tree
    code = CHILD.format(T=T, trials=trials, rhos=tuple(rhos))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd="/", check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--old", default=None, help="path of an older checkout (its package folder's parent)")
    ap.add_argument("--T", type=int, default=1000)
    ap.add_argument("--trials", type=int, default=3, help="trials per task (the default campaign: 3 per worker)")
    ap.add_argument("--rhos", default="0.15", help="comma-separated radii (default the CLI's 0.15)")
    ap.add_argument("--rounds", type=int, default=3)
    a = ap.parse_args(argv)
    rhos = tuple(float(r) for r in a.rhos.split(","))
    print(machine_line())
    print(f"load average before: {os.getloadavg()}")
    new, old = [], []
    for _ in range(a.rounds):
        new.append(run(str(Path(__file__).resolve().parents[1]), a.T, a.trials, rhos))
        if a.old:
            old.append(run(a.old, a.T, a.trials, rhos))
    cpu_new = float(np.median([r["cpu"] for r in new]))
    rows = [["this tree (blocks)", f"{cpu_new:.2f}", f"{cpu_new / a.trials:.2f}", "1"]]
    if old:
        cpu_old = float(np.median([r["cpu"] for r in old]))
        rows.insert(0, ["old tree (one trial a task)", f"{cpu_old:.2f}", f"{cpu_old / a.trials:.2f}",
                        f"{cpu_old / cpu_new:.1f}"])
        same = abs(old[0]["kf0"] - new[0]["kf0"]) <= 1e-12 * abs(new[0]["kf0"])
        print(f"same Kalman-filter record in both trees: {same}")
    print_table(["code", "CPU s per task", "CPU s per trial", "old / new"], rows)
    print(f"T = {a.T}, {a.trials} trials a task, rhos {list(rhos)}, all four settings and the 11-point c grid; "
          f"medians of {a.rounds} interleaved rounds; load average after: {os.getloadavg()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
