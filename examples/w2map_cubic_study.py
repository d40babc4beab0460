"""
The map-level W2 estimator against the GSF and Bayes on the cubic sensor
========================================================================

The map-level objective :math:`\\min_T \\mathbb E\\|x - T(y)\\|^2` (the squared W2 distance
from the posterior to a Dirac at :math:`T(y)`, averaged over the measurement) is
minimized by the posterior mean :math:`\\mathbb E[x \\mid y]`, and the GSF is one map
of the "gsf" class.  So fitting the class's coefficients by least squares on joint
draws :math:`(x_j, y_j)` can only do as well as the GSF or better, up to sampling
error.  This story fits the map on the paper's Duffing prior with a cubic sensor
:math:`y = x_1^3 + v`, :math:`R = 0.1`, draws the estimates :math:`T(y)` against
:math:`y` beside the affine map (the ensemble Kalman analysis), the unscented and
first-order GSF and importance-sampling Bayes (the posterior mean under prior draws
weighted by the likelihood, an independent reference), then scores each by its MSE
on fresh test draws with the paired 95 % CI of its difference to the unscented GSF.

Run:

- ``python examples/w2map_cubic_study.py``: 10k training and 5k test draws, a few seconds;
- ``python examples/w2map_cubic_study.py --full``: the README's study, 50k training and
  20k test draws and the joint map class on Ipopt; a few minutes.
"""

import argparse
import sys
import time

import matplotlib.pyplot as plt
import numpy as np

import wasserstein_est as we

# sphinx-gallery runs the script with its own argv and no __doc__: parse only ours.
parser = argparse.ArgumentParser(
    description="the map-level W2 estimator on the cubic sensor"
)
parser.add_argument(
    "--full",
    action="store_true",
    help="50k training, 20k test draws and the joint class (the README's study)",
)
parser.add_argument("--seed", type=int, default=0)
parser.add_argument(
    "--problems",
    default=None,
    metavar="DIR",
    help="folder of problem files (default: the installed suite)",
)
args, _ = parser.parse_known_args()
n_train, n_test, n_is = (50000, 20000, 20000) if args.full else (10000, 5000, 10000)
R = 0.1
try:
    prior = we.load_suite(args.problems, names=["duffing_10_component"])[0].prior
except we.ProblemFileError as exc:
    print(f"{__file__}: {exc}", file=sys.stderr)
    raise SystemExit(2) from None
meas = we.NonlinearMeasurement(lambda x: x[0] ** 3, [[R]], 2)
rng = np.random.default_rng(args.seed)
t_start = time.perf_counter()


def importance_bayes(Y, n_draws, chunk=500):
    """Posterior means E[x | y] by self-normalized importance sampling from the prior."""
    Xp = prior.sample(n_draws, rng)
    g = Xp[:, 0] ** 3
    out = np.empty((Y.shape[0], 2))
    for s in range(0, Y.shape[0], chunk):
        lw = -0.5 * (Y[s : s + chunk, :1] - g[None]) ** 2 / R  # log-domain weights
        w = np.exp(lw - lw.max(axis=1, keepdims=True))
        out[s : s + chunk] = (w @ Xp) / w.sum(axis=1, keepdims=True)
    return out


def gsf_means(Y, linearization):
    posteriors = we.gsf_update_batch(prior, meas, Y, linearization=linearization)
    return np.array([p.mean for p in posteriors])


# %%
# Fit the maps
# ------------
# :func:`~wasserstein_est.fit_w2_map` draws N joint samples and solves the ridge regression of its class
# toward the GSF's own map, the ridge chosen by 5-fold cross-validation (whose MSE is
# the reported generalization MSE).  The "gsf" class is :math:`T(y) = \sum_i
# \lambda_i(y)\,(\mu_i + K_i (y - \hat y_i))` with the GSF's weights :math:`\lambda_i(y)`
# and free offsets and gains; the "affine" class is :math:`T(y) = a + K y`.  Outside the
# range of the training measurements both return the GSF update.
maps = {
    "w2map, gsf class": we.fit_w2_map(
        prior, meas, map_class="gsf", n_samples=n_train, rng=rng
    ),
    "w2map, affine": we.fit_w2_map(
        prior, meas, map_class="affine", n_samples=n_train, rng=rng
    ),
}
if args.full:  # the joint class's Ipopt calls are O(N) each: only in the full study
    maps["w2map, joint"] = we.fit_w2_map(
        prior, meas, map_class="joint", n_samples=10000, rng=rng
    )
for name, fit in maps.items():
    gen = "-" if fit.generalization_mse is None else f"{fit.generalization_mse:.4f}"
    print(f"{name}: cross-validated MSE {gen}, ridge {fit.ridge:g}, status {fit.status}")

# %%
# The estimates against the measurement
# -------------------------------------
# Each estimator is a function of the scalar measurement.  Between the prior's modes
# the GSF's per-component linearizations of :math:`x_1^3` bend the estimate away
# from Bayes; the fitted gsf-class map follows the Bayes curve.
y_grid = np.linspace(-4.0, 4.0, 161)[:, None]
curves = {name: fit(y_grid) for name, fit in maps.items()}
curves["GSF, unscented"] = gsf_means(y_grid, "unscented")
curves["GSF, first-order"] = gsf_means(y_grid, "first-order")
curves["IS Bayes"] = importance_bayes(y_grid, 50000)
style = {
    "w2map, gsf class": dict(color="C3", lw=2.2),
    "w2map, affine": dict(color="C2", lw=1.5),
    "w2map, joint": dict(color="C4", lw=1.2, ls="-."),
    "GSF, unscented": dict(color="C0", lw=1.5, ls="--"),
    "GSF, first-order": dict(color="C1", lw=1.2, ls=":"),
    "IS Bayes": dict(color="k", lw=1.2, ls=(0, (4, 2)), zorder=5),
}
fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), sharex=True)
for k, ax in enumerate(axes):
    for name, T in curves.items():
        ax.plot(y_grid[:, 0], T[:, k], label=name, **style[name])
    ax.set_xlabel("measurement $y = x_1^3 + v$")
    ax.set_ylabel(f"estimate $T(y)_{k + 1}$ ({'position' if k == 0 else 'velocity'})")
    ax.grid(alpha=0.3)
axes[0].set_title("position estimate")
axes[1].set_title("velocity estimate")
fig.legend(
    *axes[0].get_legend_handles_labels(),
    loc="lower center",
    ncol=6,
    fontsize=9,
    frameon=False,
)
fig.suptitle("Duffing 10-component prior, cubic sensor, R = 0.1")
fig.tight_layout(rect=(0, 0.07, 1, 1))

# %%
# Mean-square error on fresh draws
# --------------------------------
# Test draws independent of the training draws; the CI is of the paired difference
# to the unscented GSF (the same test draws for every estimator).
X, Y = we.sample_joint(prior, meas, n_test, rng=rng)
est = {name: fit(Y) for name, fit in maps.items()}
est["GSF, unscented"] = gsf_means(Y, "unscented")
est["GSF, first-order"] = gsf_means(Y, "first-order")
est["IS Bayes"] = importance_bayes(Y, n_is)
err = {k: np.sum((X - v) ** 2, axis=1) for k, v in est.items()}


def paired(a, b):
    """Mean and 95 % half-width of the paired MSE difference a - b."""
    d = err[a] - err[b]
    return d.mean(), 1.96 * d.std(ddof=1) / np.sqrt(d.size)


print(f"\n{n_train} training, {n_test} test, {n_is} IS prior draws, seed {args.seed}")
print(f"{'estimator':<18} {'MSE':>7}  minus GSF unscented (95 % CI)")
for name in err:
    m, h = paired(name, "GSF, unscented")
    print(f"{name:<18} {err[name].mean():7.4f}  {m:+.4f} +- {h:.4f}")

fig2, ax2 = plt.subplots(figsize=(7, 3.2))
names = list(err)
for i, name in enumerate(names):
    m, h = paired(name, "GSF, unscented")
    ax2.errorbar(m, i, xerr=h, fmt="o", color=style[name]["color"], capsize=4)
ax2.axvline(0, color="C0", ls="--", lw=1)
ax2.set_yticks(range(len(names)), names)
ax2.invert_yaxis()
ax2.set_xlabel("test MSE minus the unscented GSF's (paired 95 % CI)")
ax2.grid(axis="x", alpha=0.3)
fig2.tight_layout()

# %%
# Checks
# ------
# The gsf-class map beats the unscented GSF, the first-order GSF and the affine map
# by more than the CI.  Bayes is the floor, but importance sampling only approximates
# it (the weights of 10k-20k prior draws): no map may beat IS Bayes by more than the CI
# plus 1 % of its MSE.  (In the ``--full`` run the gsf-class map is 0.1 % *below* IS
# Bayes: the two are equal within IS's own error.)


def below(a, b, margin=0.0):
    m, h = paired(a, b)
    return m + h < -margin


gsf_map = "w2map, gsf class"
checks = {
    "gsf-class map below the unscented GSF (paired 95 % CI)": below(
        gsf_map, "GSF, unscented"
    ),
    "gsf-class map below the first-order GSF (paired 95 % CI)": below(
        gsf_map, "GSF, first-order"
    ),
    "gsf-class map below the affine map (paired 95 % CI)": below(
        gsf_map, "w2map, affine"
    ),
    "no map below IS Bayes (paired 95 % CI + 1 %)": not any(
        below(k, "IS Bayes", margin=0.01 * err["IS Bayes"].mean()) for k in maps
    ),
    "gsf-class map within 2 % of IS Bayes": err[gsf_map].mean()
    <= 1.02 * err["IS Bayes"].mean(),
}
for text, ok in checks.items():
    print(("PASS " if ok else "FAIL ") + text)
print(f"total {time.perf_counter() - t_start:.1f} s")
if not all(checks.values()):
    raise SystemExit(1)
