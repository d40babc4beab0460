"""
The ensemble transform particle filter: one analysis drawn, then a short Lorenz-63 run
======================================================================================

The ETPF replaces the particle filter's resampling by optimal transport: the forecast
members, reweighted by Bayes' rule, are moved onto an equally weighted ensemble through
the coupling of least squared distance, :math:`X^a = N T^T X`.  This story draws that
coupling for one analysis of a Lorenz-63 forecast (the weights, the plan, and where each
analysis member comes from), checks that the analysis mean is the importance-weighted
mean, and then runs the EnKF, the particle filter, the ETPF and its hybrid with the ETKF
on a short stretch of DAPPER's ``sakov2012`` setting (observations every 0.25 time units,
R = 2 I).  The full benchmark, side by side with DAPPER on held-out truths, is
``wasserstein-est lorenz`` (see the findings page).

Run:  ``python examples/etpf_coupling.py``
"""

import matplotlib.pyplot as plt
import numpy as np

import wasserstein_est as we

rng = np.random.default_rng(3)
dyn = we.lorenz63_dynamics(dt=0.01, steps=25)  # one prediction = 25 RK4 steps = 0.25 time units
meas = we.LinearMeasurement(np.eye(3), 2.0 * np.eye(3))

# A forecast ensemble: 40 members spun up on the attractor, one step ahead of an observation.
x_true = np.array([1.509, -1.531, 25.46])
for _ in range(40):
    x_true = dyn.f(x_true[None])[0]
members = x_true + 2.0 * rng.normal(size=(40, 3))
for _ in range(2):
    members = dyn.f(members)
    x_true = dyn.f(x_true[None])[0]
y = x_true + rng.normal(scale=np.sqrt(2.0), size=3)

step = we.etpf_update(we.Ensemble(members), meas, y)
print(f"effective sample size {step.effective_size:.1f} of 40")
# Checks against the LP's definition: the plan's marginals, and the mean it implies.
gap = np.abs(step.posterior.mean - step.weights @ members).max()
marginals = max(np.abs(step.coupling.sum(axis=1) - step.weights).max(), np.abs(step.coupling.sum(axis=0) - 1 / 40).max())
print(("PASS" if gap < 1e-10 * np.abs(members).max() else "FAIL")
      + f": analysis mean - importance-weighted mean = {gap:.1e}")
print(("PASS" if marginals < 1e-12 else "FAIL") + f": the plan's rows sum to the weights, its columns to 1/N "
      f"(largest error {marginals:.1e})")

# %%
# The plan: row i is forecast member i (sorted by weight), column j analysis member j.
# Each column sums to 1/N and each row to the member's weight; most members are split
# between a few neighbours.
order = np.argsort(step.weights)[::-1]
fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(10, 4.2))
ax0.imshow(step.coupling[order] * 40, aspect="auto", cmap="viridis")
ax0.set_xlabel("analysis member j")
ax0.set_ylabel("forecast member i (by weight)")
ax0.set_title("N T (columns sum to one)")
ax1.scatter(members[:, 0], members[:, 2], s=400 * step.weights + 4, c="tab:blue", label="forecast (size = weight)")
ax1.scatter(*step.posterior.members[:, [0, 2]].T, s=12, c="tab:red", label="analysis")
ax1.scatter(x_true[0], x_true[2], marker="*", s=160, c="k", label="truth")
for i, j in zip(*np.nonzero(step.coupling > 0.2 / 40)):
    ax1.plot([members[i, 0], step.posterior.members[j, 0]], [members[i, 2], step.posterior.members[j, 2]],
             lw=0.4, c="0.6")
ax1.set_xlabel("x")
ax1.set_ylabel("z")
ax1.legend(fontsize=8, loc="best")
ax1.set_title("where each analysis member comes from")
fig.tight_layout()

# %%
# A short run (150 analyses, the first 50 discarded) with 20 members, every filter from
# the same initial ensemble and the same observations.  rmse is DAPPER's rmse.a: the RMS
# over components of the analysis-mean error, averaged over the analysis times.
T = 150
truth, ys = [], []
x = np.array([1.509, -1.531, 25.46])
for _ in range(T):
    x = dyn.f(x[None])[0]
    truth.append(x)
    ys.append(x + rng.normal(scale=np.sqrt(2.0), size=3))
truth, ys = np.array(truth), np.array(ys)
prior = we.Ensemble(np.array([1.509, -1.531, 25.46]) + np.sqrt(2.0) * rng.normal(size=(20, 3)))
# The options are the benchmark's defaults at N = 20 (wasserstein_est.experiments.lorenz.settings.TUNED).
from wasserstein_est.experiments.lorenz.settings import TUNED  # noqa: E402

tuned = {name: TUNED["sakov2012"][name][20] for name in ("enkf", "pf", "etpf", "hybrid_etpf")}
methods = {
    "EnKF (square root)": dict(update="enkf", **tuned["enkf"]),
    "PF (bootstrap, regularized)": dict(update="pf", **tuned["pf"]),
    "ETPF (+ rejuvenation)": dict(update="etpf", **tuned["etpf"]),
    "hybrid ETPF -> ETKF": dict(update="hybrid_etpf", **tuned["hybrid_etpf"]),
}
print({k: v for k, v in tuned.items()})
print(f"{'method':32s} rmse.a   spread")
for name, opts in methods.items():
    run = we.run_filter(prior, dyn, meas, ys, rng=7, **opts)
    err = np.sqrt(np.mean((run.means[50:] - truth[50:]) ** 2, axis=1)).mean()
    spread = np.sqrt(np.mean(np.diagonal(run.covs[50:], axis1=1, axis2=2), axis=1)).mean()
    print(f"{name:32s} {err:6.3f}  {spread:6.3f}")

# %%
# The benchmark against DAPPER on held-out truths
# -----------------------------------------------
# rmse.a against N from the full benchmark: 4 held-out truths of ``sakov2012``, 1001
# analyses each, options tuned on other truths, DAPPER 1.7.1's EnKF('Sqrt') and PartFilt
# on the same truths (written by the command stored in the file; DAPPER is not needed to
# draw it).  A point above the dotted line is a mean over truths some of which lost track.
import json  # noqa: E402
from pathlib import Path  # noqa: E402

# the data folder next to this file (sphinx-gallery runs it from its own folder, without __file__)
here = Path(__file__).resolve().parent if "__file__" in globals() else Path.cwd()
data = next(p for p in (here / "data", here / "examples" / "data") if (p / "lorenz_heldout_sakov2012.json").is_file())
table = json.loads((data / "lorenz_heldout_sakov2012.json").read_text())
sizes = sorted(int(N) for N in table["sizes"])
labels = {"enkf": "our EnKF (sqrt)", "pf": "our PF", "etpf": "ETPF", "hybrid_etpf": "hybrid ETPF -> ETKF",
          "dapper enkf": "DAPPER EnKF('Sqrt')", "dapper pf": "DAPPER PartFilt"}
fig, ax = plt.subplots(figsize=(6.5, 4))
for name, byN in table["methods"].items():
    means = [np.mean([v for v in byN[str(N)] if v is not None]) for N in sizes]
    ax.plot(sizes, means, "s--" if name.startswith("dapper") else "o-", label=labels.get(name, name))
ax.axhline(table["lost_track"], color="grey", ls=":", lw=0.8, label="lost track (rmse.a > 2)")
ax.set_xscale("log")
ax.set_yscale("log")
ax.set_xticks(sizes, [str(N) for N in sizes])
ax.set_xlabel("ensemble size N")
ax.set_ylabel("rmse.a (mean over 4 held-out truths)")
ax.set_title("Lorenz-63 sakov2012: ours and DAPPER's on the same truths", fontsize=10)
ax.legend(fontsize=7, loc="upper right")
fig.tight_layout()
best_ot = {N: min(np.mean(table["methods"][m][str(N)]) for m in ("etpf", "hybrid_etpf")) for N in sizes}
best_dapper = {N: min(np.mean(table["methods"][m][str(N)]) for m in ("dapper enkf", "dapper pf")) for N in sizes}
for N in sizes:
    print(f"N = {N:3d}: best OT filter {best_ot[N]:.3f}, better of DAPPER's {best_dapper[N]:.3f}")
# The check: the file's numbers are the findings page's (hybrid at N = 20: 0.473; PartFilt at N = 100: 0.369).
assert abs(np.mean(table["methods"]["hybrid_etpf"]["20"]) - 0.473) < 5e-4
assert abs(np.mean(table["methods"]["dapper pf"]["100"]) - 0.369) < 5e-4
print("PASS: the held-out table read back as published")
