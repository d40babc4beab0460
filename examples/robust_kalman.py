"""
The Wasserstein robust Kalman filter against the KF and the KL filter under model error
=======================================================================================

The filters know a nominal linear model, but the true transition matrix is perturbed
at every step, :math:`A_t = A + \\Delta_t` (Shafieezadeh-Abadeh et al., NeurIPS 2018,
Fig. 4, the "large time-varying" setting of Sayed's system).  The Wasserstein filter
replaces the Kalman update by the minimax estimator over all Gaussians within W2
distance :math:`\\rho` of the nominal joint distribution of state and measurement
(:func:`~wasserstein_est.wdr_update`, Frank-Wolfe); the KL filter
(Levy and Nikoukhah) inflates the predicted covariance to a KL ball of radius
:math:`c`.  This story is a small version of the paper's experiment (T = 200 steps,
12 trials instead of 1000 and 500), run with the functions of
``wasserstein_est.experiments.robust``: the error of each filter in dB against time,
and the time-averaged ordering the paper reports.

Run:  ``python examples/robust_kalman.py``; the paper's size (500 trials of 1000 steps)::

    python -m wasserstein_est.experiments.robust --trials 500 --rhos 0.1 0.15 0.2 --out results/robust
"""

import matplotlib.pyplot as plt
import numpy as np

import wasserstein_est as we
from wasserstein_est.experiments.robust import experiment as ex

# %%
# The experiment, small
# ---------------------
# Each trial simulates its own trajectory (seed-deterministic per trial id) and runs
# the KF, the KL filter for each tolerance c of the paper's grid and the Wasserstein
# filter for each radius :math:`\rho`; ``summarize`` averages the squared errors over
# trials and picks the best grid value of each robust filter, as the authors' script does.
n_trials = 12
config = ex.RobustConfig(T=200, settings=("large_tv",), rhos=(0.1, 0.15, 0.2))
records = ex.trials_block(config, range(n_trials))
summary = ex.summarize(records)


def aligned(markdown: str) -> str:
    """The report's Markdown table as plain columns (the gallery prints text as is)."""
    lines = [line for line in markdown.splitlines() if set(line) - set("|-: ")]
    rows = [[c.strip() for c in line.strip("|").split("|")] for line in lines]
    widths = [max(len(c) for c in column) for column in zip(*rows)]
    return "\n".join(
        "  ".join(c.ljust(w) for c, w in zip(row, widths)).rstrip() for row in rows
    )


print(aligned(ex.report_table(summary)))
s = summary["large_tv"]

# %%
# An independent check of the Kalman filter
# -----------------------------------------
# The experiment's KF is a hand-written loop; the library's :func:`~wasserstein_est.run_filter` (predict
# with the nominal dynamics, then the Kalman update) must give the same estimates, and
# the Wasserstein filter with :math:`\rho = 0` must be the Kalman filter.
xs, ys, _ = ex.simulate(np.random.default_rng(7), config.T, 0.99, True)
kf_loop = ex.run_kf(ys)
run = we.run_filter(
    we.Gaussian(np.zeros(2), np.eye(2)),
    we.LinearDynamics(ex.A_NOMINAL, ex.Q_NOMINAL),
    we.LinearMeasurement(ex.C_NOMINAL, ex.R_NOMINAL),
    ys,
)
wkf0, _ = ex.run_wkf(ys, 0.0, 1e-10)
d_run = np.abs(run.means - kf_loop).max() / np.abs(kf_loop).max()
d_rho0 = np.abs(wkf0 - kf_loop).max() / np.abs(kf_loop).max()
print(
    f"experiment KF vs run_filter: {d_run:.1e} relative; "
    f"WKF(rho = 0) vs KF: {d_rho0:.1e}"
)

# %%
# Error against time
# ------------------
# :math:`10 \log_{10}` of the mean squared error over trials at each step, smoothed
# over 10 steps, log time axis as in the paper's figure.  The Kalman filter trusts
# the wrong model and pays for it once the state has grown (after ~30 steps).  The KL
# filter is, as in the authors' script, a one-step predictor (its estimate of
# :math:`x_t` does not use :math:`y_t`), hence its higher error over the first steps.
labels = {
    "kf": "Kalman filter",
    "kl": f"KL filter (c = {s['kl']['param']:.2g})",
    "wkf": f"Wasserstein filter (rho = {s['wkf']['param']:.2g})",
}
smooth = 10
kernel = np.ones(smooth) / smooth
fig, (ax1, ax2) = plt.subplots(
    1, 2, figsize=(11, 4), gridspec_kw={"width_ratios": [2, 1]}
)
for filt, label in labels.items():
    curve = np.convolve(np.asarray(s[filt]["curve_db"]), kernel, mode="valid")
    ax1.semilogx(np.arange(smooth, smooth + curve.size), curve, label=label, lw=1.6)
ax1.set_xlabel("time step t")
ax1.set_ylabel(r"error $10\log_{10}\,\overline{\|x_t - \hat x_t\|^2}$ (dB)")
ax1.set_title(f"large time-varying perturbation, {n_trials} trials")
ax1.legend(fontsize=8, loc="lower right")
ax1.grid(alpha=0.3, which="both")

# Time-averaged error per trial: the paired difference to the KF across trials.
per_trial = {
    "kf": np.array([np.mean(r["errors"]["large_tv"]["kf"]) for r in records]),
    "kl": np.array(
        [
            np.mean(r["errors"]["large_tv"]["kl"][repr(s["kl"]["param"])])
            for r in records
        ]
    ),
    "wkf": np.array(
        [
            np.mean(r["errors"]["large_tv"]["wkf"][repr(s["wkf"]["param"])])
            for r in records
        ]
    ),
}
gain_db = {k: 10 * np.log10(per_trial[k] / per_trial["kf"]) for k in ("kl", "wkf")}
for i, k in enumerate(("kl", "wkf")):
    g = gain_db[k]
    h = 1.96 * g.std(ddof=1) / np.sqrt(g.size)
    ax2.errorbar(g.mean(), i, xerr=h, fmt="o", color=f"C{i + 1}", capsize=4)
    ax2.plot(g, np.full(g.size, i) + 0.15, "|", color=f"C{i + 1}", alpha=0.6)
ax2.axvline(0, color="C0", lw=1, label="Kalman filter")
ax2.set_yticks([0, 1], ["KL", "Wasserstein"])
ax2.set_ylim(-0.6, 1.6)
ax2.set_xlabel("time-averaged error minus the KF's (dB)")
ax2.set_title("per trial (ticks) and mean, 95 % CI")
ax2.grid(axis="x", alpha=0.3)
fig.tight_layout()

# %%
# Checks
# ------
# The paper's ordering (Wasserstein < KL < Kalman, of the errors averaged over time and
# trials) and the two cross-checks of the Kalman filter above.  What 12 trials do *not*
# show: the per-trial differences (right panel) scatter on both sides of zero, and the
# 95 % CI of their mean may touch it; the README's 100-trial run (T = 1000) has
# Wasserstein 19.89 dB < KL 20.70 dB < Kalman 22.65 dB.
checks = {
    "ordering reproduced: Wasserstein < KL < Kalman": ex.ordering_reproduced(summary),
    "experiment KF equals run_filter (1e-10 relative)": d_run < 1e-10,
    "WKF with rho = 0 equals the KF (1e-10 relative)": d_rho0 < 1e-10,
}
for text, ok in checks.items():
    print(("PASS " if ok else "FAIL ") + text)
if not all(checks.values()):
    raise SystemExit(1)
