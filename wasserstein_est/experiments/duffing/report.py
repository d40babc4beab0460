r"""Metrics, summary and figures of a Duffing campaign.

Consistency: for a filter whose posterior covariance is right, the NEES
:math:`e^T P^{-1} e` of one step is :math:`\chi^2_2`, and the average over
:math:`T` trials (ANEES) lies in :math:`[\chi^2_{2T}(0.025), \chi^2_{2T}(0.975)]/T`
with probability 0.95.
"""

from __future__ import annotations

import csv
import json
from collections import Counter
from pathlib import Path

import numpy as np
from scipy.stats import chi2

from .experiment import DuffingConfig, step_metrics, trial_streams
from .filters import FILTER_NAMES, W2MAP_CLASSES, fit_mixture
from .scores import ENERGY_SAMPLES, paired_difference
from ... import __version__
from ...types.gaussian import Gaussian
from .dynamics import propagate

METRIC_COLUMNS = (
    "trial", "filter", "step", "status", "err_x1", "err_x2", "sq_err", "nees", "trace_P", "w2sq_to_truth",
    "std_x1", "std_x2", "ngsf_status", "ngsf_objective", "w2_to_reference", "energy_score", "log_score", "seconds",
)


#: Filter code (``--filters``, ``summary.json``, ``metrics.csv``) -> the name the console tables and the
#: figures show (one vocabulary).
DISPLAY_NAMES = {"gsf": "GSF", "ngsf": "nGSF (paper)", "ngsf_tr": "nGSF, trust region", "pf": "particle filter",
                 "ukf": "UKF", "gsf_mix": "GSF, mixture-noise model", "w2map": "W2 map (GSF class)",
                 "enkf": "EnKF (affine W2 map)", "w2map_joint": "W2 map (joint fit)"}


def display_name(code: str) -> str:
    """The display name of a filter code (the code itself for an unknown one)."""
    return DISPLAY_NAMES.get(code, code)


def nees_band(n_trials: int, dim: int = 2, level: float = 0.95) -> tuple[float, float]:
    """Two-sided chi-square band of the ANEES over ``n_trials`` trials."""
    a = (1 - level) / 2
    return float(chi2.ppf(a, dim * n_trials) / n_trials), float(chi2.ppf(1 - a, dim * n_trials) / n_trials)


def all_rows(records: list[dict]) -> list[dict]:
    return [row for rec in records for row in step_metrics(rec)]


def per_step_arrays(records: list[dict], config: DuffingConfig, rows: list[dict] | None = None) -> dict:
    """Arrays (trials, steps) of squared error and NEES per filter; NaN where a filter had failed.

    ``rows`` are the records' metric rows (:func:`all_rows`), computed here when not given.
    """
    rows = all_rows(records) if rows is None else rows
    position = {rec["trial"]: i for i, rec in enumerate(records)}
    keys = ("sq_err", "nees", "energy_score", "log_score")
    out = {name: {key: np.full((len(records), config.steps), np.nan) for key in keys} for name in config.filters}
    for row in rows:
        if row["status"] == "ok":
            a, i, k = out[row["filter"]], position[row["trial"]], row["step"] - 1
            for key in keys:
                if row.get(key, "") != "":
                    a[key][i, k] = row[key]
    return out


def per_trial_metrics(arrays: dict) -> dict:
    """Per filter, per trial: RMSE over the steps, mean energy score, mean log score (NaN for a failed trial)."""
    return {name: {"rmse": np.sqrt(np.mean(a["sq_err"], axis=1)),
                   "energy_score": np.mean(a["energy_score"], axis=1),
                   "log_score": np.mean(a["log_score"], axis=1)} for name, a in arrays.items()}


def summarize(records: list[dict], config: DuffingConfig) -> dict:
    """Per-filter summary over all trials and steps."""
    rows = all_rows(records)
    T = len(records)
    lo, hi = nees_band(T)
    arrays = per_step_arrays(records, config, rows)
    summary = {"trials": T, "seed": config.seed, "steps": config.steps, "anees_band_95": [lo, hi],
               "package_version": __version__, "filters": {}}
    for name in config.filters:
        ok = [r for r in rows if r["filter"] == name and r["status"] == "ok"]
        failed = [r for r in rows if r["filter"] == name and r["status"] != "ok"]
        anees_t = np.nanmean(arrays[name]["nees"], axis=0) if ok else np.array([np.nan])
        statuses = Counter(r["ngsf_status"] for r in ok if r["ngsf_status"])
        f = {
            "rmse_x1": float(np.sqrt(np.mean([r["err_x1"] ** 2 for r in ok]))) if ok else None,
            "rmse_x2": float(np.sqrt(np.mean([r["err_x2"] ** 2 for r in ok]))) if ok else None,
            "rmse": float(np.sqrt(np.mean([r["sq_err"] for r in ok]))) if ok else None,
            "anees": float(np.mean([r["nees"] for r in ok])) if ok else None,
            "anees_percent_steps_in_band": float(100 * np.mean((anees_t >= lo) & (anees_t <= hi))) if ok else None,
            "mean_trace_P": float(np.mean([r["trace_P"] for r in ok])) if ok else None,
            "mean_w2sq_to_truth": float(np.mean([r["w2sq_to_truth"] for r in ok])) if ok else None,
            "ms_per_step": float(1e3 * np.mean([r["seconds"] for r in ok])) if ok else None,
            "mean_energy_score": _mean_of(ok, "energy_score"),
            "mean_log_score": _mean_of(ok, "log_score"),
            "steps_ok": len(ok),
            "failed_trials": len(failed),
            "failures": [r["status"] for r in failed][:5],
        }
        if statuses:
            f["ngsf_status_counts"] = dict(statuses)
        ref = [r["w2_to_reference"] for r in ok if isinstance(r.get("w2_to_reference"), float)]
        if ref:
            f["mean_w2_to_reference"] = float(np.mean(ref))
        summary["filters"][name] = f
    per_trial = per_trial_metrics(arrays)
    if "gsf" in config.filters:
        summary["paired_vs_gsf"] = _paired(per_trial, "gsf", config.filters)
    if "pf" in config.filters and any(name in W2MAP_CLASSES for name in config.filters):
        summary["paired_vs_pf"] = _paired(per_trial, "pf", config.filters)
    return summary


def _paired(per_trial: dict, base: str, names) -> dict:
    """Per trial metric(filter) - metric(base) for every other filter: mean and 95% t interval."""
    return {
        "definition": f"per trial: metric(filter) - metric({base}) (RMSE over the steps; mean energy and log "
                      "score); mean over the trials where both completed, 95% Student t interval",
        "filters": {name: {key: paired_difference(per_trial[name][key], per_trial[base][key])
                           for key in ("rmse", "energy_score", "log_score")}
                    for name in names if name != base},
    }


def _mean_of(rows, key):
    v = [r[key] for r in rows if r.get(key, "") != ""]
    return float(np.mean(v)) if v else None


def _ci(d: dict, fmt: str = "{:+.4f}") -> str:
    if d["mean"] is None:
        return "-"
    if d["ci_low"] is None:
        return fmt.format(d["mean"])
    return f"{fmt.format(d['mean'])} [{fmt.format(d['ci_low'])}, {fmt.format(d['ci_high'])}]"


def format_paired(summary: dict, base: str = "gsf") -> str:
    """The paired-difference table (each filter minus ``base``: the GSF or the PF, mean and 95% CI over trials)."""
    paired = summary.get(f"paired_vs_{base}")
    if not paired:
        return ""
    lines = [[f"filter - {base}", "dRMSE [95% CI]", "dEnergy score [95% CI]", "dLog score [95% CI]", "trials"]]
    for name, d in paired["filters"].items():
        lines.append([display_name(name), _ci(d["rmse"]), _ci(d["energy_score"]), _ci(d["log_score"], "{:+.3g}"),
                      str(d["rmse"]["n"])])
    widths = [max(len(r[i]) for r in lines) for i in range(len(lines[0]))]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(r, widths)) for r in lines)


def format_summary(summary: dict) -> str:
    head = ["filter", "RMSE x1", "RMSE x2", "RMSE", "ANEES", "in band", "mean tr P", "mean W2^2", "energy",
            "log score", "ms/step", "failed"]
    with_ref = any("mean_w2_to_reference" in f for f in summary["filters"].values())
    if with_ref:
        head.insert(-1, "W2 to ref")
    lines = [head]
    for name, f in summary["filters"].items():
        def v(key, fmt="{:.4f}"):
            return "-" if f[key] is None else fmt.format(f[key])

        anees = "{:.2f}" if f["anees"] is None or abs(f["anees"]) < 1e4 else "{:.3g}"  # nGSF's reach 1e15
        row = [display_name(name), v("rmse_x1"), v("rmse_x2"), v("rmse"), v("anees", anees),
               v("anees_percent_steps_in_band", "{:.0f}%"), v("mean_trace_P"), v("mean_w2sq_to_truth"),
               v("mean_energy_score"), v("mean_log_score", "{:.3g}"), v("ms_per_step", "{:.1f}"),
               str(f["failed_trials"])]
        if with_ref:
            row.insert(-1, f"{f['mean_w2_to_reference']:.4f}" if "mean_w2_to_reference" in f else "-")
        lines.append(row)
    widths = [max(len(r[i]) for r in lines) for i in range(len(head))]
    txt = ["  ".join(c.ljust(w) for c, w in zip(r, widths)) for r in lines]
    lo, hi = summary["anees_band_95"]
    txt.append(f"({summary['trials']} trial(s), seed {summary['seed']}, {summary['steps']} steps; "
               f"ANEES 95% band for consistent filters [{lo:.2f}, {hi:.2f}]; 'in band' = percent of steps inside it; "
               "mean W2^2 = E|X - x_true|^2 under the posterior"
               + ("; W2 to ref = mixture-W2 to the reference particle filter's fitted posterior" if with_ref else "")
               + f"; energy = energy score from {ENERGY_SAMPLES} samples, log score = -log p(x_true); lower is better)")
    for base, label in (("gsf", "GSF"), ("pf", "PF")):
        paired = format_paired(summary, base)
        if paired:
            txt += ["", f"Paired differences to the {label} over {summary['trials']} trial(s) "
                    f"(negative = better than the {label}):", paired]
    return "\n".join(txt)


def write_metrics_csv(records: list[dict], path: Path) -> None:
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=METRIC_COLUMNS, restval="")
        w.writeheader()
        w.writerows(all_rows(records))


# ---------------------------------------------------------------- figures

_COLORS = {"gsf": "tab:blue", "ngsf": "tab:red", "ngsf_tr": "tab:orange", "pf": "tab:green", "ukf": "tab:purple",
           "gsf_mix": "tab:cyan", "w2map": "tab:brown", "enkf": "tab:olive", "w2map_joint": "tab:pink"}
_LABELS = DISPLAY_NAMES


def _ellipse_points(mean, cov, scale: float = 2.0) -> np.ndarray:
    """Points (2, 100) of the ``scale``-sigma ellipse of N(mean, cov)."""
    lam, U = np.linalg.eigh(cov)
    t = np.linspace(0, 2 * np.pi, 100)
    return mean[:, None] + (U * (scale * np.sqrt(np.clip(lam, 0, None)))) @ np.vstack([np.cos(t), np.sin(t)])


def _ellipse(ax, mean, cov, color, alpha=0.8):
    ax.plot(*_ellipse_points(mean, cov), color=color, lw=1.0, alpha=alpha)


def _legend_outside(fig, ax_or_handles, **kw):
    """One legend to the right of the axes, never over the data."""
    handles, labels = ax_or_handles.get_legend_handles_labels() if hasattr(ax_or_handles, "get_legend_handles_labels") \
        else ax_or_handles
    return fig.legend(handles, labels, loc="center left", bbox_to_anchor=(1.0, 0.5), fontsize=8, frameon=False, **kw)


def figure_clouds(config: DuffingConfig, path: Path) -> None:
    """The paper's Fig. 1: initial and propagated cloud, with the fitted mixture's 2-sigma ellipses."""
    import matplotlib.pyplot as plt

    rng = trial_streams(config.seed, 0)[1 + FILTER_NAMES.index("gsf")]
    cloud0 = Gaussian(np.asarray(config.x0, float), np.eye(2)).sample(config.particles, rng)
    cloud1 = propagate(cloud0, config.dt, step=config.rk4_step)
    mix = fit_mixture(cloud1, config.components, int(rng.integers(2**31 - 1)))
    fig, ax = plt.subplots(figsize=(6.5, 5.5))
    ax.scatter(*cloud0.T, s=2, color="0.6", alpha=0.5, label="initial cloud N(x0, I)")
    ax.scatter(*cloud1.T, s=2, color="tab:blue", alpha=0.5, label=f"propagated {config.dt:g} s")
    for i in range(mix.n_components):
        _ellipse(ax, mix.means[i], mix.covs[i], "tab:red")
    ax.plot([], [], color="tab:red", label=f"{mix.n_components}-component fit (2-sigma)")
    ax.set_xlabel("position x1")
    ax.set_ylabel("velocity x2")
    ax.set_title("Initial and propagated state uncertainty (paper's Fig. 1)")
    _legend_outside(fig, ax, markerscale=4)
    both = np.vstack([cloud0, cloud1])
    rings = np.hstack([_ellipse_points(mix.means[i], mix.covs[i]) for i in range(mix.n_components)])
    # every ellipse whole; the clouds to their 0.5-99.5% range (a few far particles may fall outside)
    lo = np.minimum(np.percentile(both, 0.5, axis=0), rings.min(axis=1))
    hi = np.maximum(np.percentile(both, 99.5, axis=0), rings.max(axis=1))
    pad = 0.08 * (hi - lo)
    ax.set_xlim(lo[0] - pad[0], hi[0] + pad[0])
    ax.set_ylim(lo[1] - pad[1], hi[1] + pad[1])
    outside = int(np.sum(np.any((both < lo - pad) | (both > hi + pad), axis=1)))
    ax.text(0.01, 0.01, f"every ellipse whole; {outside} of {len(both)} particles outside the axes",
            transform=ax.transAxes, fontsize=7, color="0.4")
    fig.tight_layout()
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)


def _trace_arrays(tr: dict, component: int):
    k = len(tr["means"])
    m = np.asarray(tr["means"]).reshape(k, 2)[:, component]
    s = 3 * np.sqrt(np.asarray(tr["covs"]).reshape(k, 2, 2)[:, component, component])
    return k, m, s


def figure_estimates(record: dict, config: DuffingConfig, component: int, path: Path) -> None:
    """Figs. 2-3: estimates of x1 (component 0) or x2 (component 1) against the truth with +-3 sigma.

    All panels share one y-scale, so band widths compare across filters; where a
    filter's band becomes narrower than its line, the panel says so.
    """
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    truth = np.asarray(record["truth"])
    t = config.dt * np.arange(config.steps + 1)
    names = list(record["filters"])
    fig, axes = plt.subplots(len(names), 1, figsize=(8.5, 1.7 * len(names) + 0.9), sharex=True, sharey=True,
                             squeeze=False)
    show_y = component == 0 or config.measure == "full"
    lo = [truth[:, component].min()]
    hi = [truth[:, component].max()]
    for name in names:  # every band whole, from the first step (the widest) on
        k, m, s = _trace_arrays(record["filters"][name], component)
        if k and np.all(np.isfinite(m + s)):
            lo.append(np.min(m - s))
            hi.append(np.max(m + s))
    if show_y:
        lo.append(np.min(np.asarray(record["measurements"])[:, component]))
        hi.append(np.max(np.asarray(record["measurements"])[:, component]))
    pad = 0.05 * (max(hi) - min(lo))
    ylim = (min(lo) - pad, max(hi) + pad)
    for ax, name in zip(axes[:, 0], names):
        tr = record["filters"][name]
        k, m, s = _trace_arrays(tr, component)
        ax.plot(t, truth[:, component], "k-", lw=1.2)
        ax.fill_between(t[1 : k + 1], m - s, m + s, color=_COLORS[name], alpha=0.25)
        ax.plot(t[1 : k + 1], m, ".-", color=_COLORS[name], lw=1, ms=3)
        if show_y:
            ys = np.asarray(record["measurements"])[:, component]
            ax.plot(t[1:], ys, "x", color="0.45", ms=3.5)
        thin = np.flatnonzero(2 * s < 0.01 * (ylim[1] - ylim[0]))
        if thin.size and np.all(2 * s[thin[0]:] < 0.01 * (ylim[1] - ylim[0])):
            t_thin = t[1 + thin[0]]  # from here on the band is thinner than the line that draws the mean
            ax.axvline(t_thin, color=_COLORS[name], lw=0.8, ls=":")
            ax.set_title(f"+-3 sigma band thinner than the line from t = {t_thin:g} s (dotted); "
                         f"reported std {s[-1] / 3:.1g} at the end", fontsize=8, loc="right", color=_COLORS[name],
                         pad=2)
        if tr["failure"]:
            ax.text(0.02, 0.85, f"failed at step {tr['failed_at'] + 1}", transform=ax.transAxes, color="red")
        ax.set_title(_LABELS[name], fontsize=9, loc="left", color=_COLORS[name], pad=2)
        ax.set_ylabel("x1" if component == 0 else "x2")
        ax.set_ylim(*ylim)
    axes[-1, 0].set_xlabel("time (s)")
    handles = [Line2D([], [], color="k", lw=1.2), Line2D([], [], color="0.3", marker=".", lw=1),
               Patch(color="0.3", alpha=0.25)]
    labels = ["truth", "posterior mean (panel colour)", "+-3 sigma"]
    if show_y:
        handles.append(Line2D([], [], color="0.45", marker="x", ls="none"))
        labels.append("measurement")
    _legend_outside(fig, (handles, labels))
    what = "Position (x1)" if component == 0 else "Velocity (x2)"
    fig.suptitle(f"{what} estimates, trial {record['trial']}, sample time {config.dt:g} s (same y-scale in every panel)",
                 fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)


#: Fewest trials for which :func:`figure_error_bands` draws a 5-95% band (below it, one line per trial:
#: with 8 trials the 5% and 95% points are little more than the minimum and the maximum).
BAND_MIN_TRIALS = 20


def figure_error_bands(records: list[dict], config: DuffingConfig, path: Path) -> None:
    """Across trials: the spread of each filter's error against its own reported +-3 sigma, per state and step.

    Band: 5-95% of the error (estimate - truth) over trials (with fewer than
    :data:`BAND_MIN_TRIALS` trials: each trial's error as a thin line); line: the
    median; dashed: the median of the filter's reported +-3 sigma.  A consistent
    filter's spread sits inside its dashed lines.
    """
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    names = list(config.filters)
    t = config.dt * np.arange(1, config.steps + 1)
    err = {n: np.full((len(records), config.steps, 2), np.nan) for n in names}
    std3 = {n: np.full((len(records), config.steps, 2), np.nan) for n in names}
    for i, rec in enumerate(records):
        truth = np.asarray(rec["truth"])[1:]
        for n in names:
            tr = rec["filters"][n]
            k = len(tr["means"])
            if k:
                err[n][i, :k] = np.asarray(tr["means"]).reshape(k, 2) - truth[:k]
                std3[n][i, :k] = 3 * np.sqrt(np.diagonal(np.asarray(tr["covs"]).reshape(k, 2, 2), axis1=1, axis2=2))
    fig, axes = plt.subplots(len(names), 2, figsize=(10, 1.6 * len(names) + 1.0), sharex=True, sharey="col",
                             squeeze=False)
    as_lines = len(records) < BAND_MIN_TRIALS
    for row, n in enumerate(names):
        for c in range(2):
            ax = axes[row, c]
            e = err[n][:, :, c]
            if np.all(np.isnan(e)):
                continue
            with np.errstate(all="ignore"):
                q5, q50, q95 = np.nanpercentile(e, [5, 50, 95], axis=0)
                s = np.nanmedian(std3[n][:, :, c], axis=0)
            if as_lines:  # too few trials for a percentile band: each trial's error
                ax.plot(t, e.T, color=_COLORS[n], lw=0.6, alpha=0.5)
            else:
                ax.fill_between(t, q5, q95, color=_COLORS[n], alpha=0.3)
            ax.plot(t, q50, color=_COLORS[n], lw=2.0)
            ax.plot(t, s, "--", color="k", lw=0.8)
            ax.plot(t, -s, "--", color="k", lw=0.8)
            ax.axhline(0, color="0.6", lw=0.5)
            if c == 0:
                ax.set_title(_LABELS[n], fontsize=9, loc="left", color=_COLORS[n], pad=2)
    axes[0, 0].set_ylabel("error x1")
    axes[0, 1].set_ylabel("error x2")
    for row in range(1, len(names)):
        axes[row, 0].set_ylabel("error x1")
        axes[row, 1].set_ylabel("error x2")
    axes[-1, 0].set_xlabel("time (s)")
    axes[-1, 1].set_xlabel("time (s)")
    spread = (Line2D([], [], color="0.55", lw=0.7) if as_lines else Patch(color="0.4", alpha=0.3))
    spread_label = (f"each trial's error ({len(records)} trials; a 5-95% band needs {BAND_MIN_TRIALS})"
                    if as_lines else f"5-95% of the error over the {len(records)} trials")
    _legend_outside(fig, ([spread, Line2D([], [], color="0.2", lw=2.0), Line2D([], [], color="k", ls="--", lw=0.8)],
                          [spread_label, "median error over trials", "median reported +-3 sigma"]))
    fig.suptitle(f"Error (estimate - truth) across {len(records)} trial(s) against each filter's own +-3 sigma",
                 fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)


def figure_rmse(records: list[dict], config: DuffingConfig, path: Path) -> None:
    """Joint-state RMSE of the posterior mean against the truth, per step, over trials."""
    import matplotlib.pyplot as plt

    arrays = per_step_arrays(records, config)
    t = config.dt * np.arange(1, config.steps + 1)
    fig, ax = plt.subplots(figsize=(7, 4))
    for name, a in arrays.items():
        with np.errstate(all="ignore"):
            ax.plot(t, np.sqrt(np.nanmean(a["sq_err"], axis=0)), ".-", color=_COLORS[name], label=_LABELS[name])
    ax.set_yscale("log")
    # plain decimals on the log axis (0.1, 0.2, 0.5) instead of 2x10^-1 style minor labels
    from matplotlib.ticker import FormatStrFormatter, LogLocator

    ax.yaxis.set_major_locator(LogLocator(base=10, subs=(1.0, 2.0, 5.0)))
    ax.yaxis.set_major_formatter(FormatStrFormatter("%g"))
    ax.yaxis.set_minor_formatter(FormatStrFormatter(""))
    ax.set_xlabel("time (s)")
    ax.set_ylabel("joint-state RMSE  sqrt(mean |x_hat - x|^2)")
    ax.set_title(f"RMSE of the posterior mean, both states (x1, x2), over {len(records)} trial(s)", fontsize=10)
    _legend_outside(fig, ax)
    fig.tight_layout()
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)


#: a filter whose ANEES exceeds this many times the band's upper edge is drawn in the off-scale panel
OFF_SCALE = 10.0


def figure_nees(records: list[dict], config: DuffingConfig, path: Path) -> None:
    """ANEES per step with the 95% chi-square band.

    Filters near consistency share a linear panel in which the band is readable;
    filters whose ANEES is off that scale (more than ``OFF_SCALE`` times the band's
    upper edge at some step, e.g. nGSF's ~1e5) get a log-scale panel of their own.
    """
    import matplotlib.pyplot as plt

    arrays = per_step_arrays(records, config)
    lo, hi = nees_band(len(records))
    t = config.dt * np.arange(1, config.steps + 1)
    with np.errstate(all="ignore"):
        anees = {name: np.nanmean(a["nees"], axis=0) for name, a in arrays.items()}
    off = [n for n, v in anees.items() if np.nanmax(np.where(np.isfinite(v), v, np.inf), initial=0) > OFF_SCALE * hi]
    near = [n for n in anees if n not in off]
    panels = [p for p in (near, off) if p]
    fig, axes = plt.subplots(len(panels), 1, figsize=(7.5, 3.2 * len(panels) + 0.4), sharex=True, squeeze=False)
    for ax, group in zip(axes[:, 0], panels):
        ax.axhspan(lo, hi, color="0.85", label=f"95% chi-square band [{lo:.2f}, {hi:.2f}]")
        ax.axhline(2.0, color="0.5", lw=0.8, ls="--", label="2 (consistent)")
        for name in group:
            ax.plot(t, anees[name], ".-", color=_COLORS[name], label=_LABELS[name])
        if group is off:
            ax.set_yscale("log")
            ax.set_title(f"filters whose ANEES exceeds {OFF_SCALE:g}x the band's top at some step (log y-axis)",
                         fontsize=9, loc="left")
        else:
            top = max([np.nanmax(anees[n]) for n in group] + [hi])
            ax.set_ylim(0, 1.1 * min(top, OFF_SCALE * hi))
            ax.set_title(f"filters whose ANEES stays below {OFF_SCALE:g}x the band's top ({OFF_SCALE * hi:.3g}; "
                         "linear y-axis)", fontsize=9, loc="left")
        ax.set_ylabel("ANEES")
    axes[-1, 0].set_xlabel("time (s)")
    handles, labels = [], []
    for ax in axes[:, 0]:
        for h, lab in zip(*ax.get_legend_handles_labels()):
            if lab not in labels:
                handles.append(h)
                labels.append(lab)
    _legend_outside(fig, (handles, labels))
    fig.suptitle(f"Average normalized estimation error squared over {len(records)} trial(s) (consistent: 2)",
                 fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)


FIGURES = ("fig1_clouds.png", "fig2_position.png", "fig3_velocity.png", "error_bands.png", "rmse.png", "nees.png")

RESULTS_README = """# Duffing campaign results

Written by `wasserstein-est duffing` (wasserstein_est {version}); see `config.json` for the settings.

| file | what it holds |
|---|---|
| `config.json` | the campaign's settings, number of trials and the package version (read back by `--resume`) |
| `trials.jsonl` | one JSON line per finished trial: truth, measurements, every filter's per-step means and covariances |
| `metrics.csv` | one row per trial, filter and step: `err_x1`, `err_x2`, `sq_err`, `nees`, `trace_P`, `w2sq_to_truth`, `std_x1`, `std_x2`, nGSF status and objective, `w2_to_reference`, `energy_score`, `log_score`, `seconds` |
| `summary.json` | per filter over all trials and steps: RMSE, ANEES, percent of steps with ANEES in its 95% band, mean tr P, mean E|X - x|^2, mean energy and log score, ms per step, failures; `paired_vs_gsf`: each filter minus the GSF per trial, mean and 95% t interval; `paired_vs_pf` (with the PF and a W2-map filter): the same against the PF |
| `fig1_clouds.png` | the paper's Fig. 1: initial and propagated cloud with the fitted mixture |
| `fig2_position.png`, `fig3_velocity.png` | the paper's Figs. 2-3 for trial {first}: estimates, +-3 sigma and truth, one panel per filter, same y-scale |
| `error_bands.png` | every trial: the spread of each filter's error against its own reported +-3 sigma |
| `rmse.png` | joint-state RMSE sqrt(mean(err_x1^2 + err_x2^2)) per step over trials |
| `nees.png` | ANEES per step with its 95% chi-square band; off-scale filters in their own log panel |

Sign convention: `err_x1 = x1_hat - x1_true` and `err_x2 = x2_hat - x2_true` (estimate minus truth);
`sq_err = err_x1^2 + err_x2^2`; `nees = err^T P^-1 err`; `w2sq_to_truth = tr P + sq_err`.
Percentages (`anees_percent_steps_in_band`) are in percent, as the console prints them.
`energy_score = mean|X_i - x| - mean_(i != j)|X_i - X_j| / 2` over 500 samples of the posterior,
`log_score = -log p(x_true)` (the particle filter: its regularized kernel density); lower is better.
"""


def write_outputs(records: list[dict], config: DuffingConfig, out: Path) -> dict:
    """Write metrics.csv, summary.json, the figures and a README of the folder; return the summary."""
    import matplotlib

    matplotlib.use("Agg")
    out = Path(out)
    write_metrics_csv(records, out / "metrics.csv")
    summary = summarize(records, config)
    (out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    figure_clouds(config, out / FIGURES[0])
    figure_estimates(records[0], config, 0, out / FIGURES[1])
    figure_estimates(records[0], config, 1, out / FIGURES[2])
    figure_error_bands(records, config, out / FIGURES[3])
    figure_rmse(records, config, out / FIGURES[4])
    figure_nees(records, config, out / FIGURES[5])
    (out / "README.md").write_text(RESULTS_README.format(version=__version__, first=records[0]["trial"]))
    return summary
