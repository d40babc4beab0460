"""
A whole filter: run_filter on a constant-velocity target, checked against FilterPy
==================================================================================

:func:`~wasserstein_est.run_filter` alternates the prediction through the
dynamics and a measurement update (here the Kalman update of Theorem 1) over a whole
measurement record.  This story tracks a target moving in the plane with a
constant-velocity model, position-only measurements and a gap of 15 steps without
measurements (a prediction only: the band widens), and checks every step's mean,
covariance and log-likelihood against FilterPy's ``KalmanFilter.batch_filter``, an
independent implementation of the same recursion.

Run:  ``python examples/run_filter_tracking.py``
"""

import matplotlib.pyplot as plt
import numpy as np
from filterpy.kalman import KalmanFilter

import wasserstein_est as we

# %%
# The model and a simulated track
# -------------------------------
# State :math:`x = (p_1, v_1, p_2, v_2)`, step :math:`\Delta t = 1`, white-acceleration
# process noise of intensity q; the sensor measures both positions with noise
# :math:`R = \sigma^2 I`.  Steps 40-54 have no measurement (``None`` rows).
rng = np.random.default_rng(1)
T, dt, q, sigma = 80, 1.0, 0.05, 1.0
F1 = np.array([[1.0, dt], [0.0, 1.0]])
Q1 = q * np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]])
F, Q = np.kron(np.eye(2), F1), np.kron(np.eye(2), Q1)
C = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]])
R = sigma**2 * np.eye(2)
dynamics = we.LinearDynamics(F, Q)
sensor = we.LinearMeasurement(C, R)

x = np.array([0.0, 1.0, 0.0, 0.3])
truth, ys = [], []
for k in range(T):
    x = F @ x + rng.multivariate_normal(np.zeros(4), Q)
    truth.append(x)
    ys.append(None if 40 <= k < 55 else C @ x + sigma * rng.standard_normal(2))
truth = np.array(truth)
belief0 = we.Gaussian([0.0, 0.0, 0.0, 0.0], np.diag([4.0, 1.0, 4.0, 1.0]))

# %%
# The filter
# ----------
# One call; the result holds the priors and posteriors of every step, their moments
# as arrays, and the log-likelihood :math:`\sum_k \log p(y_k \mid y_{<k})`.
run = we.run_filter(belief0, dynamics, sensor, ys, update="kalman")
print(
    f"{int(run.measured.sum())} of {T} steps measured; "
    f"log-likelihood {run.log_likelihood:.3f}"
)

# %%
# The same recursion in FilterPy
# ------------------------------
# ``batch_filter`` predicts, then updates (``None``: predict only), as :func:`~wasserstein_est.run_filter` does.
kf = KalmanFilter(dim_x=4, dim_z=2)
kf.F, kf.Q, kf.H, kf.R = F, Q, C, R
kf.x, kf.P = belief0.mean[:, None].copy(), belief0.cov.copy()
fp_means, fp_covs, _, _ = kf.batch_filter(
    [None if y is None else y[:, None] for y in ys]
)
kf.x, kf.P = belief0.mean[:, None].copy(), belief0.cov.copy()
fp_ll = []
for y in ys:
    kf.predict()
    kf.update(None if y is None else y[:, None])
    fp_ll.append(0.0 if y is None else kf.log_likelihood)
d_mean = np.abs(run.means - fp_means[:, :, 0]).max()
d_cov = np.abs(run.covs - fp_covs).max()
d_ll = np.abs(run.log_likelihoods - np.array(fp_ll)).max()
print(
    f"largest difference to FilterPy: means {d_mean:.1e}, "
    f"covariances {d_cov:.1e}, log-likelihoods {d_ll:.1e}"
)

# %%
# Track, estimates and the 3-sigma band
# -------------------------------------
# Left: the plane, with the measurements and the estimated path.  Right: the error of
# the first position coordinate against time with the :math:`\pm 3\sigma` band of the
# posterior (the measurement noise for comparison);
# in the gap the band widens with the prediction, and the first measurement after it
# shrinks it again.
steps = np.arange(T)
sd = np.sqrt(run.covs[:, 0, 0])
Ym = np.array([y for y in ys if y is not None])
fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4.2))
ax1.plot(truth[:, 0], truth[:, 2], "k-", lw=1.2, label="true track")
ax1.plot(Ym[:, 0], Ym[:, 1], ".", color="0.6", ms=4, label="measurements")
ax1.plot(run.means[:, 0], run.means[:, 2], "C3-", lw=1.5, label="run_filter estimate")
gap = slice(40, 55)
ax1.plot(
    run.means[gap, 0],
    run.means[gap, 2],
    "C1-",
    lw=2.5,
    label="no measurements (steps 40-54)",
)
ax1.set_xlabel("position $p_1$")
ax1.set_ylabel("position $p_2$")
ax1.set_title("the plane")
ax1.legend(fontsize=8, loc="upper left")
ax1.set_aspect("equal", adjustable="datalim")

err = truth[:, 0] - run.means[:, 0]
ax2.fill_between(
    steps,
    -3 * sd,
    3 * sd,
    color="C3",
    alpha=0.2,
    label=r"$\pm 3\sigma$ of the posterior",
)
ax2.plot(steps, err, "C3-", lw=1.2, label="error: truth minus estimate")
ax2.plot(
    steps[run.measured],
    Ym[:, 0] - truth[run.measured, 0],
    ".",
    color="0.6",
    ms=4,
    label="measurement minus truth",
)
ax2.axhline(0, color="k", lw=0.8)
ax2.axvspan(39.5, 54.5, color="C1", alpha=0.12, label="no measurements")
ax2.set_xlabel("step k")
ax2.set_ylabel("position $p_1$ error")
ax2.set_title("first coordinate: error and 3-sigma band")
fig.legend(
    *ax2.get_legend_handles_labels(),
    loc="lower right",
    fontsize=8,
    ncol=4,
    frameon=False,
)
fig.tight_layout(rect=(0, 0.06, 1, 1))

# %%
# Checks
# ------
# Agreement with FilterPy to round-off, the truth inside the 3-sigma band at (nearly)
# every step, and the band wider at the end of the gap than before it.
z = np.abs(err) / sd
checks = {
    "means equal FilterPy's to 1e-9": d_mean < 1e-9,
    "covariances equal FilterPy's to 1e-9": d_cov < 1e-9,
    "log-likelihoods equal FilterPy's to 1e-9": d_ll < 1e-9,
    "truth inside the 3-sigma band at >= 97 % of steps": np.mean(z < 3) >= 0.97,
    "the band widens over the gap": sd[54] > 2 * sd[39],
}
for text, ok in checks.items():
    print(("PASS " if ok else "FAIL ") + text)
if not all(checks.values()):
    raise SystemExit(1)
