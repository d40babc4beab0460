"""Summary (``summary.json``), table and figure of a Lorenz campaign.

``rmse.png`` draws rmse.a against N per method on log axes; with a single N it draws
one bar per method instead (its mean over trials, each trial a dot, the value and the
lost-track count written above the bar), which a log x-axis with one tick cannot show.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .experiment import LorenzConfig
from .settings import LOST_TRACK

FIGURE = "rmse.png"
STATS = ("rmse_a", "rmv_a", "energy_a", "rmse_f", "seconds")


def summarize(records: list[dict], config: LorenzConfig) -> dict:
    """``methods.<name>.<stat>.<N>``: means over trials, ``rmse_a_sd``, ``lost_track`` and ``failed`` counts.

    A failed run (no statistics) counts as lost track and is left out of the
    means; a run that lost track (rmse.a > 2) is kept in them.
    """
    methods = {}
    for name in config.methods:
        entry = {k: {} for k in STATS + ("rmse_a_sd", "rmse_a_min", "rmse_a_max", "rmse_a_trials", "lost_track",
                                         "failed", "runs")}
        for N in config.ensemble_sizes:
            key = str(N)
            runs = [rec["runs"][name][key] for rec in records]
            for stat in STATS:
                vals = [r[stat] for r in runs if r.get(stat) is not None]
                entry[stat][key] = float(np.mean(vals)) if vals else None
            ok = [r["rmse_a"] for r in runs if r["rmse_a"] is not None]
            entry["rmse_a_sd"][key] = float(np.std(ok, ddof=1)) if len(ok) > 1 else None
            entry["rmse_a_min"][key] = float(np.min(ok)) if ok else None
            entry["rmse_a_max"][key] = float(np.max(ok)) if ok else None
            entry["rmse_a_trials"][key] = [r["rmse_a"] for r in runs]  # trial order; None for a failed run
            entry["lost_track"][key] = int(sum(bool(r["lost_track"]) for r in runs))
            entry["failed"][key] = int(sum(r["failure"] is not None for r in runs))
            entry["runs"][key] = len(runs)
        entry["options"] = config.options[name]
        methods[name] = entry
    return {"setting": config.setting, "trials": len(records), "ensemble_sizes": list(config.ensemble_sizes),
            "lost_track_threshold": LOST_TRACK, "truth": config.truth, "methods": methods}


def format_summary(summary: dict) -> str:
    """The table: rmse.a mean +- sd [lost track] and rmv.a per method and N."""
    sizes = [str(N) for N in summary["ensemble_sizes"]]
    lines = [f"{summary['setting']}, {summary['trials']} trial(s): rmse.a mean +- sd [runs that lost track, "
             f"rmse.a > {summary['lost_track_threshold']:g}] / rmv.a",
             "| method | " + " | ".join(f"N={N}" for N in sizes) + " |", "|---|" + "---|" * len(sizes)]
    for name, e in summary["methods"].items():
        cells = []
        for N in sizes:
            m, sd, lost = e["rmse_a"][N], e["rmse_a_sd"][N], e["lost_track"][N]
            if m is None:
                cells.append(f"failed [{lost}]")
                continue
            cell = f"{m:.3f}" + (f" +- {sd:.3f}" if sd is not None else "") + (f" [{lost}]" if lost else "")
            cells.append(f"{cell} / {e['rmv_a'][N]:.3f}")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def figure_rmse(summary: dict, path: Path) -> None:
    """rmse.a per method: against N (log-log) for several N, bars for a single N (module docstring)."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    if len(summary["ensemble_sizes"]) == 1:
        _bars_single_size(summary, ax)
    else:
        _curves_over_sizes(summary, ax)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _curves_over_sizes(summary: dict, ax) -> None:
    """rmse.a (mean, bar from the smallest to the largest trial) against N per method, log-log; lost-track counts."""
    from matplotlib.ticker import NullFormatter, ScalarFormatter

    sizes = summary["ensemble_sizes"]
    k = len(summary["methods"])
    for i, (name, e) in enumerate(summary["methods"].items()):
        Ns = [N for N in sizes if e["rmse_a"][str(N)] is not None]
        xs = np.array(Ns, dtype=float) * 1.03 ** (i - (k - 1) / 2)  # methods side by side at each N
        m = np.array([e["rmse_a"][str(N)] for N in Ns])
        lo = m - np.array([e["rmse_a_min"][str(N)] for N in Ns])
        hi = np.array([e["rmse_a_max"][str(N)] for N in Ns]) - m
        line = ax.errorbar(xs, m, yerr=[lo, hi], marker="o", capsize=3, label=name)
        for N, x, v in zip(Ns, xs, m):
            lost = e["lost_track"][str(N)]
            if lost:
                ax.annotate(f"[{lost}]", (x, v), textcoords="offset points", xytext=(4, 4), fontsize=8,
                            color=line[0].get_color())
    ax.axhline(summary["lost_track_threshold"], color="grey", lw=0.8, ls=":", label="lost track")
    ax.set_xscale("log")
    ax.set_yscale("log")
    for axis in (ax.xaxis, ax.yaxis):
        axis.set_major_formatter(ScalarFormatter())
        axis.set_minor_formatter(NullFormatter())
    ax.set_xticks(sizes)
    top = max([v for e in summary["methods"].values() for v in e["rmse_a_max"].values() if v is not None] + [1.0])
    bottom = min([v for e in summary["methods"].values() for v in e["rmse_a_min"].values() if v is not None] + [1.0])
    ax.set_yticks([t for t in (0.1, 0.2, 0.3, 0.5, 1, 2, 5, 10, 20) if bottom / 1.5 <= t <= top * 1.5])
    ax.set_xlabel("ensemble size N")
    ax.set_ylabel("rmse.a (mean over trials; bar: min to max)")
    ax.set_title(f"{summary['setting']}: {summary['trials']} trial(s), [k] = runs lost track")


def _bars_single_size(summary: dict, ax) -> None:
    """One bar per method at the one N: the mean over trials, each trial a dot, value and [lost] above."""
    key = str(summary["ensemble_sizes"][0])
    names = list(summary["methods"])
    top = 0.0
    for i, name in enumerate(names):
        e = summary["methods"][name]
        mean = e["rmse_a"][key]
        color = f"C{i % 10}"
        trials = [v for v in e.get("rmse_a_trials", {}).get(key, []) if v is not None]
        if mean is not None:
            ax.bar(i, mean, width=0.6, color=color, alpha=0.35, edgecolor=color)
        if trials:
            offsets = np.linspace(-0.15, 0.15, len(trials)) if len(trials) > 1 else np.zeros(1)
            ax.plot(i + offsets, trials, "o", color=color, ms=4)
        lost = e["lost_track"][key]
        failed = e["failed"][key]
        label = "failed" if mean is None else f"{mean:.3f}"
        label += f" [{lost}]" if lost else ""
        label += f" ({failed} failed)" if failed and mean is not None else ""
        high = max([mean or 0.0] + trials)
        top = max(top, high)
        ax.annotate(label, (i, high), textcoords="offset points", xytext=(0, 4), ha="center", fontsize=9)
    ax.plot([], [], "o", color="0.4", ms=4, label="one trial")
    threshold = summary["lost_track_threshold"]
    if top >= 0.8 * threshold:
        ax.axhline(threshold, color="grey", lw=0.8, ls=":", label=f"lost track (rmse.a > {threshold:g})")
    ax.set_xticks(range(len(names)), names)
    ax.set_xlim(-0.6, len(names) - 0.4)
    ax.set_ylim(0, 1.15 * top if top > 0 else 1.0)
    ax.set_xlabel("method")
    ax.set_ylabel("rmse.a (bar: mean over trials)")
    ax.set_title(f"{summary['setting']}, N = {key}: {summary['trials']} trial(s), [k] = runs lost track")


def write_outputs(records: list[dict], config: LorenzConfig, out) -> dict:
    """Write summary.json and rmse.png into ``out``; return the summary."""
    import matplotlib

    matplotlib.use("Agg")
    out = Path(out)
    summary = summarize(records, config)
    (out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    figure_rmse(summary, out / FIGURE)
    return summary
