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
print("analysis mean - importance-weighted mean:",
      np.abs(step.posterior.mean - step.weights @ members).max())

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
methods = {
    "EnKF (sqrt, infl 1.02)": dict(update="enkf", inflation=1.02),
    "PF (reg 2.4, NER 0.3)": dict(update="pf", regularization=2.4, threshold=0.3),
    "ETPF (rejuvenation 0.3)": dict(update="etpf", rejuvenation=0.3),
    "hybrid ETPF-ETKF (alpha 0.3)": dict(update="hybrid_etpf", alpha=0.3, inflation=1.02, rejuvenation=0.1),
}
print(f"{'method':32s} rmse.a   spread")
for name, opts in methods.items():
    run = we.run_filter(prior, dyn, meas, ys, rng=7, **opts)
    err = np.sqrt(np.mean((run.means[50:] - truth[50:]) ** 2, axis=1)).mean()
    spread = np.sqrt(np.mean(np.diagonal(run.covs[50:], axis1=1, axis2=2), axis=1)).mean()
    print(f"{name:32s} {err:6.3f}  {spread:6.3f}")
