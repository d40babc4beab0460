"""The results folder of ``wasserstein-est robust``: summary, CSV, the four dB-vs-time figures, a README.

:func:`write_outputs` turns the campaign's records into

- ``summary.json``: the configuration, the trial count, per setting and filter
  the chosen grid value, the time-averaged error (linear and dB), the dB
  curve, every grid value's dB, and whether the paper's ordering holds;
- ``curves.csv``: mean error in dB per time step, one column per setting and filter;
- ``fig_<setting>.png``: the paper's Fig. 4 panels (error in dB against time);
- ``README.md``: what each file holds.

(``config.json`` and ``trials.jsonl`` are the campaign engine's.)
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np

from .experiment import DISPLAY_NAMES, FILTERS, SETTINGS, RobustConfig, ordering_reproduced, report_table, summarize

FIGURES = tuple(f"fig_{name}.png" for name, _, _ in SETTINGS)
#: The filters the figures draw, in order (names from :data:`~.experiment.DISPLAY_NAMES`).
PLOTTED = ("kf", "kl", "wkf")


def figure_setting(summary: dict, name: str, path, smooth: int = 20) -> None:
    r"""One panel of the paper's Fig. 4: error (dB) against time step, log axis, moving average over ``smooth``.

    The legend sits below the axes (never over a curve); the perturbation's size is
    :math:`c_\Delta` and the KL filter's tolerance :math:`c`, as in the module docstring of
    :mod:`.experiment`.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.0, 4.2))
    kernel = np.ones(smooth) / smooth
    for filt in PLOTTED:
        curve = np.asarray(summary[name][filt]["curve_db"])
        sm = np.convolve(curve, kernel, mode="valid") if curve.size >= smooth else curve
        param = summary[name][filt]["param"]
        extra = "" if param is None else (rf", radius $\rho$ = {param:g}" if filt == "wkf"
                                          else f", tolerance c = {param:g}")
        ax.semilogx(np.arange(1, sm.size + 1), sm, label=DISPLAY_NAMES[filt] + extra, lw=1.5)
    coeff, tv = next((c, t) for n, c, t in SETTINGS if n == name)
    ax.set_title(rf"{name}: perturbation $c_\Delta$ = {coeff}, {'time-varying' if tv else 'fixed'} "
                 f"({summary['trials']} trial{'' if summary['trials'] == 1 else 's'})", fontsize=10)
    ax.set_xlabel(f"time step (error: {smooth}-step moving average)" if sm.size < curve.size else "time step")
    ax.set_ylabel("empirical error (dB)")
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.2), fontsize=8, frameon=False, ncol=1)
    fig.tight_layout()
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)


def _readme(config: RobustConfig, names: list[str]) -> str:
    figs = "\n".join(f"- `fig_{n}.png`: error (dB, 20-step moving average) against time, setting {n}" for n in names)
    return f"""# wasserstein-est robust: results

The Kalman-filter experiment of Shafieezadeh-Abadeh et al. (NeurIPS 2018, Fig. 4): Kalman (KF),
Kullback-Leibler (KL, rkalman.m's one-step predictor) and Wasserstein (WKF) filters on the system of
Sayed (2001), T = {config.T} steps, rho in {list(config.rhos)}, c in {list(config.cs)}.

- `config.json`: the configuration, the trial count and the campaign fingerprint (campaign engine)
- `trials.jsonl`: one JSON line per finished trial: per setting the squared error per step of each
  filter and grid value (7 significant digits), and the Frank-Wolfe iteration counts
- `summary.json`: per setting and filter the chosen grid value (smallest time-averaged error, as the
  authors pick it), `mean` and `mean_db` (time-averaged error), `curve_db` (mean over trials per step),
  `grid_mean_db` for every grid value; `ordering_large_tv` (Wasserstein < KL < KF under large
  time-varying perturbation)
- `curves.csv`: `step` and, per setting and filter, the mean error in dB at that step
{figs}

Continue or extend the campaign with `--resume` (e.g. a larger `--trials`); `--force` starts over.
"""


def write_outputs(records: list[dict], config: RobustConfig, out) -> dict:
    """Write summary.json, curves.csv, the figures and README.md into ``out``; returns the summary.

    Parameters
    ----------
    records : list of dict
        The campaign's records (one per trial).
    config : RobustConfig
    out : path
        The results folder.

    Returns
    -------
    dict
        :func:`~.experiment.summarize` of the records, with ``"ordering_large_tv"`` (bool, or None
        when ``large_tv`` was not run).

    Raises
    ------
    OSError
        If a file cannot be written.
    """
    d = Path(out)
    summary = summarize(records)
    summary["ordering_large_tv"] = ordering_reproduced(summary) if "large_tv" in summary else None
    names = [s[0] for s in SETTINGS if s[0] in summary]
    (d / "summary.json").write_text(json.dumps({"config": config.to_dict(), "summary": summary}, indent=1) + "\n")
    with open(d / "curves.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["step"] + [f"{n}_{f}_db" for n in names for f in FILTERS])
        for t in range(config.T):
            w.writerow([t + 1] + [f"{summary[n][f]['curve_db'][t]:.6f}" for n in names for f in FILTERS])
    for n in names:
        figure_setting(summary, n, d / f"fig_{n}.png")
    (d / "README.md").write_text(_readme(config, names))
    return summary


def format_summary(summary: dict) -> str:
    """The dB table and one line on the paper's ordering."""
    lines = [f"{summary['trials']} trial(s); time-averaged empirical error, best grid value after it:", "",
             report_table(summary), ""]
    flag = summary.get("ordering_large_tv")
    if flag is None:
        lines.append("paper's ordering (Wasserstein < KL < KF, large time-varying): not run (large_tv not in --settings)")
    else:
        s = summary["large_tv"]
        lines.append(f"paper's ordering (Wasserstein < KL < KF, large time-varying): "
                     f"{'reproduced' if flag else 'NOT reproduced'} on this run "
                     f"(W {s['wkf']['mean_db']:.3f} dB, KL {s['kl']['mean_db']:.3f} dB, KF {s['kf']['mean_db']:.3f} dB)")
    return "\n".join(lines)
