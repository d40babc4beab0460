"""
The mixture-W2 transport plan between two mixtures
==================================================

Between Gaussian mixtures :func:`wasserstein_est.w2_mixture` computes the
mixture-Wasserstein distance: an optimal-transport linear program over the
components, whose costs are the Bures distances (eq. (wassdef)) between component
pairs.  The plan says which component goes where, and how much.  The check solves the
same LP independently with scipy's HiGHS.

Run:  ``python examples/mixture_w2_plan.py``
"""

import matplotlib.pyplot as plt
import numpy as np
from scipy.optimize import linprog

import wasserstein_est as we

# %%
# Two 2-D mixtures
# ----------------
a = we.GaussianMixture(
    [0.5, 0.3, 0.2],
    [[-2.0, 0.0], [0.0, 2.0], [1.0, -1.5]],
    np.stack([np.diag([0.4, 0.2]), np.diag([0.2, 0.5]), [[0.3, 0.1], [0.1, 0.3]]]),
)
b = we.GaussianMixture(
    [0.4, 0.4, 0.2],
    [[3.0, 1.0], [2.5, -1.0], [4.5, 2.5]],
    np.stack([np.diag([0.3, 0.3]), [[0.5, -0.2], [-0.2, 0.3]], np.diag([0.1, 0.4])]),
)
mw2, plan = we.w2_mixture(a, b, return_plan=True)


def ellipse(ax, m, c, color, lw):
    lam, U = np.linalg.eigh(c)
    s = np.linspace(0, 2 * np.pi, 100)
    ax.plot(
        *(m[:, None] + U @ (2 * np.sqrt(lam)[:, None] * np.vstack([np.cos(s), np.sin(s)]))),
        color=color,
        lw=lw,
    )


# %%
# The plan: line width is the mass moved between two components
# -------------------------------------------------------------
fig, ax = plt.subplots(figsize=(8, 5))
for i in range(a.n_components):
    for j in range(b.n_components):
        if plan[i, j] > 1e-6:
            ax.plot(
                *np.c_[a.means[i], b.means[j]],
                color="0.3",
                lw=25 * plan[i, j],
                alpha=0.35,
                solid_capstyle="round",
            )
            mid = 0.5 * (a.means[i] + b.means[j])
            ax.text(
                *mid,
                f"{plan[i, j]:.2f}",
                fontsize=8,
                ha="center",
                va="center",
                bbox=dict(boxstyle="round", fc="white", ec="none", alpha=0.8),
            )
for mix, color, name in ((a, "tab:blue", "mixture a"), (b, "tab:orange", "mixture b")):
    for w, m, c in zip(mix.weights, mix.means, mix.covs):
        ellipse(ax, m, c, color, 1 + 4 * w)
    ax.plot([], [], color=color, lw=2, label=f"{name} (2 sigma; thicker = heavier)")
ax.set_aspect("equal")
ax.set_title(f"Mixture-W2 transport plan: MW2 = {mw2:.4f}")
ax.legend(loc="lower right", fontsize=8)
fig.tight_layout()

# %%
# The check: the same LP by scipy (HiGHS), with the Bures costs from :func:`~wasserstein_est.bures_w2_squared`
cost = we.bures_w2_squared(a.means[:, None], a.covs[:, None], b.means[None], b.covs[None])
Ma, Mb = cost.shape
A_eq = np.vstack([np.kron(np.eye(Ma), np.ones(Mb)), np.kron(np.ones(Ma), np.eye(Mb))])
lp = linprog(
    cost.ravel(), A_eq=A_eq, b_eq=np.r_[a.weights, b.weights], bounds=(0, None), method="highs"
)
print(f"MW2 (cvxpy + Clarabel) {mw2:.10f}; scipy HiGHS {np.sqrt(lp.fun):.10f}")
print("plan (rows: a's components, columns: b's):")
print(np.array2string(plan, precision=3, suppress_small=True))
ok = (
    lp.status == 0
    and abs(mw2 - np.sqrt(lp.fun)) < 1e-6 * mw2
    and np.allclose(plan.sum(1), a.weights, atol=1e-7)
)
print("PASS: the plan is an optimal coupling of the component weights" if ok else "FAIL")
if not ok:
    raise SystemExit(1)
