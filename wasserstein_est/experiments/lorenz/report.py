"""Summary (``summary.json``), table and figure (``rmse.png``: rmse.a against N per method) of a Lorenz campaign."""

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
        entry = {k: {} for k in STATS + ("rmse_a_sd", "rmse_a_min", "rmse_a_max", "lost_track", "failed", "runs")}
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
    """rmse.a (mean, bar from the smallest to the largest trial) against N per method, log-log; lost-track counts."""
    import matplotlib.pyplot as plt
    from matplotlib.ticker import NullFormatter, ScalarFormatter

    fig, ax = plt.subplots(figsize=(6, 4))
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
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_outputs(records: list[dict], config: LorenzConfig, out) -> dict:
    """Write summary.json and rmse.png into ``out``; return the summary."""
    import matplotlib

    matplotlib.use("Agg")
    out = Path(out)
    summary = summarize(records, config)
    (out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    figure_rmse(summary, out / FIGURE)
    return summary
