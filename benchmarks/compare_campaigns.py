"""Two Duffing campaign folders of the same seed, compared trial by trial (a speed change's check).

Run:  python benchmarks/compare_campaigns.py BEFORE_DIR AFTER_DIR

Both folders hold a finished ``wasserstein-est duffing`` campaign (same seed,
trials and filters; the implementation or an option differs).  For each
filter and per-trial metric (RMSE over the steps, mean energy score, mean log
score) it prints the paired difference after - before as a mean with a 95%
Student t interval, and the largest absolute difference of the estimates
(0 where the two runs are bit-identical).  A change that is round-off only
shows intervals that contain 0 and differences of the estimates near 1e-12
growing by chaos; a change of algorithm shows it plainly.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from _timing import print_table  # noqa: E402

from wasserstein_est.experiments.duffing.experiment import DuffingConfig  # noqa: E402
from wasserstein_est.experiments.duffing.report import per_step_arrays, per_trial_metrics  # noqa: E402
from wasserstein_est.experiments.duffing.scores import paired_difference  # noqa: E402


def _load(folder: Path) -> tuple[DuffingConfig, list[dict]]:
    cfg = json.loads((folder / "config.json").read_text())["config"]
    cfg["x0"] = tuple(cfg["x0"])
    records = [json.loads(line) for line in (folder / "trials.jsonl").read_text().splitlines() if line.strip()]
    return DuffingConfig(**cfg), sorted(records, key=lambda r: r["trial"])


def _ci(d: dict) -> str:
    return f"{d['mean']:+.4f} [{d['ci_low']:+.4f}, {d['ci_high']:+.4f}]"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("before", type=Path)
    ap.add_argument("after", type=Path)
    args = ap.parse_args()
    (cfg_a, rec_a), (cfg_b, rec_b) = _load(args.before), _load(args.after)
    if [r["trial"] for r in rec_a] != [r["trial"] for r in rec_b] or cfg_a.seed != cfg_b.seed:
        sys.exit("the two campaigns must hold the same trials of the same seed")
    common = [f for f in cfg_a.filters if f in cfg_b.filters]
    m_a = per_trial_metrics(per_step_arrays(rec_a, cfg_a))
    m_b = per_trial_metrics(per_step_arrays(rec_b, cfg_b))
    rows = []
    for name in common:
        diff = max(float(np.max(np.abs(np.subtract(a["filters"][name]["means"], b["filters"][name]["means"]))))
                   for a, b in zip(rec_a, rec_b)
                   if a["filters"][name]["failure"] is None and b["filters"][name]["failure"] is None)
        rows.append([name] + [_ci(paired_difference(m_b[name][k], m_a[name][k]))
                              for k in ("rmse", "energy_score", "log_score")] + [f"{diff:.1e}"])
    print(f"{len(rec_a)} trials, seed {cfg_a.seed}: after - before, paired per trial (95% t interval)\n")
    print_table(["filter", "dRMSE", "dEnergy score", "dLog score", "max |estimate diff|"], rows)


if __name__ == "__main__":
    main()
