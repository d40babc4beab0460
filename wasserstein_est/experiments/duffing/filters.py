r"""The filters compared in the Duffing experiment, behind one small interface.

Each filter keeps its own belief and, per sample interval, propagates it
through the Duffing dynamics and updates it with the measurement:

- ``gsf``, ``ngsf``, ``ngsf_tr``: the paper's procedure.  The Monte Carlo
  prediction (:func:`~wasserstein_est.predict_monte_carlo`: sample
  the belief, propagate the cloud, fit a Gaussian mixture by EM: scikit-learn's
  algorithm batched in NumPy, or with ``em_backend="sklearn"`` scikit-learn itself),
  then the mixture update (GSF, nGSF, or nGSF with the trust region
  ``KL <= rho``).
- ``pf``: a regularized bootstrap particle filter (systematic resampling and a
  Gaussian kernel jitter of Silverman bandwidth scaled by the weighted
  covariance: the dynamics have no process noise, so plain resampling would
  collapse the cloud).
- ``ukf``: an unscented Kalman filter (:func:`~wasserstein_est.predict`
  with ``method="unscented"``); for a linear sensor its update is the Kalman update.

The dynamics are :func:`~.dynamics.duffing_dynamics`, a
:class:`~wasserstein_est.NonlinearDynamics`; the updates are the
entries of :data:`~wasserstein_est.UPDATES`.
- ``w2map``, ``enkf``, ``w2map_joint``: particle filters whose update is the
  W2-to-Dirac map (:func:`~wasserstein_est.w2map_update`) of class
  ``"gsf"`` (degree 2: quadratic in y per component), ``"affine"`` (the
  ensemble Kalman analysis with a y-dependent spread) and ``"joint"`` (weights
  fitted too, CasADi/Ipopt).  The cloud is propagated through the flow, a
  ``components``-mixture is fitted to it (the prior of the GSF weights, the
  shrinkage target and the fallback), the map is fitted on fresh joint draws
  from that mixture, and the propagated cloud itself is transported to the
  measurement and carried to the next step (no mixture is refitted to the
  posterior).  Their density (log score) is the kernel density of the cloud
  with kernel :math:`h^2\Sigma(y^*)`.  Under mixture noise they assume
  Gaussian noise with the moment-matched covariance, like the GSF.
- ``gsf_mix``: the GSF with the measurement noise modelled as a Gaussian
  mixture (:func:`~wasserstein_est.mixture_noise_update`),
  reduced back to ``components`` after each update.

Under mixture noise the particle filter uses the exact mixture likelihood;
the other filters assume Gaussian noise with the moment-matched covariance.

Every ``step`` returns the posterior mean and covariance (moment-matched for
mixtures) and filter-specific extras.  A filter that cannot continue raises
:class:`FilterFailure`.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field
from functools import partial

import numpy as np

from ...types.gaussian import Gaussian, GaussianMixture
from ...errors import NGSFFallbackWarning, SolverFailedError, W2MapFallbackWarning
from ...filtering.loop import UPDATES, apply_update
from ...updates.mixture_noise import mixture_noise_update
from ...models.nonlinear import NonlinearMeasurement
from ...filtering import prediction
from ...filtering.prediction import predict, predict_monte_carlo
from ...updates.w2map import w2map_update
from .dynamics import duffing_dynamics

FILTER_NAMES = ("gsf", "ngsf", "ngsf_tr", "pf", "ukf", "gsf_mix", "w2map", "enkf", "w2map_joint")
#: The options of :func:`~wasserstein_est.w2map_update` behind each W2-map filter.
W2MAP_CLASSES = {"w2map": {"map_class": "gsf", "degree": 2}, "enkf": {"map_class": "affine", "degree": 1},
                 "w2map_joint": {"map_class": "joint", "degree": 1}}


class FilterFailure(RuntimeError):
    """A filter could not produce a posterior (e.g. a singular mixture fit)."""


@dataclass
class Estimate:
    """One filter's posterior after one step."""

    mean: np.ndarray
    cov: np.ndarray
    extras: dict = field(default_factory=dict)
    seconds: float = 0.0
    belief: GaussianMixture | None = None  #: the posterior as a mixture (for distribution-level metrics)
    particles: np.ndarray | None = None  #: PF: the regularized posterior cloud (samples of its kernel density)
    centers: np.ndarray | None = None  #: PF: the kernel centres (resampled particles)
    kernel_cov: np.ndarray | None = None  #: PF: the kernel covariance h^2 (Sigma + 1e-12 I)


def fit_mixture(cloud: np.ndarray, n_components: int, seed: int, em_backend: str = "numpy") -> GaussianMixture:
    """:func:`wasserstein_est.filtering.prediction.fit_mixture` (full covariances, ``reg_covar`` 1e-6) for a cloud.

    Raises
    ------
    FilterFailure
        If EM breaks down (e.g. ill-defined covariances).
    """
    try:
        return prediction.fit_mixture(cloud, n_components, seed=seed, em_backend=em_backend).mixture
    except SolverFailedError as exc:
        raise FilterFailure(str(exc)) from None


def _ngsf_extras(r) -> dict:
    return {"ngsf_status": r.status, "ngsf_fallback": r.fallback, "ngsf_objective": r.objective,
            "gsf_objective": r.gsf_objective}


class MixtureCloudFilter:
    """The paper's loop: Monte Carlo prediction (sample, propagate, fit a mixture), then a mixture update.

    The prediction is :func:`~wasserstein_est.predict_monte_carlo` through
    :func:`~.dynamics.duffing_dynamics`, the update one of :data:`~wasserstein_est.UPDATES`
    (or the mixture-noise update for ``gsf_mix``): the same two calls as
    :func:`~wasserstein_est.run_filter` with ``predict_method="monte-carlo"``.
    """

    def __init__(self, name, meas, dt, rk4_step, n_particles, n_components, rho=None, linearization="unscented",
                 noise=None, noiseless=None, em_init="kmeans", em_backend="numpy"):
        self.name, self.meas, self.dynamics = name, meas, duffing_dynamics(dt, rk4_step)
        self.n_particles, self.n_components, self.em_init = n_particles, n_components, em_init
        self.em_backend = em_backend
        self.belief = None
        if name == "gsf":
            self.update, self.update_kwargs = UPDATES["gsf"], {"linearization": linearization}
        elif name == "gsf_mix":
            self.update = partial(_mixture_noise, noise=noise, noiseless=noiseless, max_components=n_components)
            self.update_kwargs = {"linearization": linearization}
        else:
            self.update = UPDATES["ngsf"]
            self.update_kwargs = {"linearization": linearization, "trust_region": rho if name == "ngsf_tr" else None}

    def init(self, prior: Gaussian, rng: np.random.Generator) -> None:
        self.belief = prior

    def step(self, y, rng: np.random.Generator) -> Estimate:
        t0 = time.perf_counter()
        try:
            prior = predict_monte_carlo(self.belief, self.dynamics, n_samples=self.n_particles,
                                        n_components=self.n_components, rng=rng, init_params=self.em_init,
                                        em_backend=self.em_backend).mixture
        except SolverFailedError as exc:
            raise FilterFailure(str(exc)) from None
        try:
            with warnings.catch_warnings():
                # the fallbacks are recorded in the extras
                warnings.simplefilter("ignore", NGSFFallbackWarning)
                warnings.simplefilter("ignore", W2MapFallbackWarning)
                out = apply_update(self.update, prior, self.meas, y, **self.update_kwargs)
        except (SolverFailedError, ValueError) as exc:  # e.g. a non-finite Jacobian, a singular innovation cov
            raise FilterFailure(f"{self.name} update failed: {exc}") from None
        if self.name == "gsf_mix":
            extras = {"reduction_w2": out.result.reduction_w2}
        elif self.name == "gsf":
            extras = {}
        else:
            extras = _ngsf_extras(out.result)
        post = self.belief = out.posterior
        return Estimate(post.mean, post.cov, extras, time.perf_counter() - t0, belief=post)


class W2MapParticleFilter:
    r"""A cloud carried through the flow and moved to each measurement by the fitted W2 map (module docstring).

    Per step: propagate the cloud, fit a ``components``-mixture to it (the map's
    prior), then :func:`~wasserstein_est.w2map_update` with the cloud as
    ``particles``; the transported cloud is the next step's.  The reported mean
    is :math:`T(y^*)`, the covariance :math:`\Sigma(y^*)`.
    """

    def __init__(self, name, meas, dt, rk4_step, n_particles, n_components, linearization="unscented"):
        self.name, self.meas, self.dynamics = name, meas, duffing_dynamics(dt, rk4_step)
        self.n, self.n_components = n_particles, n_components
        self.update_kwargs = {**W2MAP_CLASSES[name], "linearization": linearization}
        self.particles = None

    def init(self, prior: Gaussian, rng: np.random.Generator) -> None:
        self.particles = prior.sample(self.n, rng)

    def step(self, y, rng: np.random.Generator) -> Estimate:
        t0 = time.perf_counter()
        x = self.dynamics.f(self.particles)
        if not np.all(np.isfinite(x)):
            raise FilterFailure(f"{self.name}: the propagated cloud is not finite")
        prior = fit_mixture(x, self.n_components, int(rng.integers(2**31 - 1)))
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", W2MapFallbackWarning)  # recorded in the extras
                res = w2map_update(prior, self.meas, y, rng=rng, particles=x, **self.update_kwargs)
        except (SolverFailedError, ValueError) as exc:
            raise FilterFailure(f"{self.name} update failed: {exc}") from None
        self.particles = res.particles
        extras = {"w2map_status": res.status, "w2map_ridge": res.map.ridge, "w2map_samples": res.map.n_train,
                  "w2map_gsf_fallback": res.gsf_fallback, "w2map_particle_fallbacks": res.n_particle_fallbacks,
                  "w2map_clipped": res.n_clipped, "w2map_generalization_mse": res.generalization_mse}
        post = res.posterior
        return Estimate(post.mean, post.cov, extras, time.perf_counter() - t0,
                        belief=GaussianMixture._trusted(np.ones(1), post.mean[None], post.cov[None]),
                        particles=res.particles, centers=res.particles, kernel_cov=res.kernel_cov)


def _mixture_noise(prior, meas, y, *, noise, noiseless, max_components, linearization):
    """The GSF under mixture noise as an update of the protocol (``meas`` carries the moment-matched R; the
    update uses the noiseless sensor and the noise mixture)."""
    return mixture_noise_update(prior, noiseless, noise, y, max_components=max_components,
                                linearization=linearization)


class RegularizedParticleFilter:
    """Bootstrap particle filter with systematic resampling and Gaussian-kernel regularization."""

    name = "pf"

    def __init__(self, meas, dt, rk4_step, n_particles, noise: GaussianMixture | None = None,
                 belief_components: int = 0, em_backend: str = "numpy"):
        self.meas, self.dynamics, self.n = meas, duffing_dynamics(dt, rk4_step), n_particles
        self.particles = None
        self.belief_components = belief_components  #: > 0: also fit a mixture to the resampled cloud
        self.em_backend = em_backend  #: the EM of that fit
        self._belief_rng = np.random.default_rng(0)  # its own stream: the metric must not change the filter
        # the likelihood: the noise mixture when given (exact), else N(0, R) (R positive definite)
        self.noise = noise if noise is not None else GaussianMixture([1.0], np.zeros((1, meas.dim_meas)), meas.R[None])

    def init(self, prior: Gaussian, rng: np.random.Generator) -> None:
        self.particles = prior.sample(self.n, rng)

    def step(self, y, rng: np.random.Generator) -> Estimate:
        t0 = time.perf_counter()
        x = self.dynamics.f(self.particles)
        predicted = self.meas.g(x) if isinstance(self.meas, NonlinearMeasurement) else x @ self.meas.C.T
        logw = self.noise.logpdf(y - predicted)
        logw = logw - np.logaddexp.reduce(logw)
        w = np.exp(logw)
        w /= w.sum()
        mean = w @ x
        d = x - mean
        cov = (w[:, None] * d).T @ d
        ess = 1.0 / np.sum(w**2)
        # systematic resampling
        u = (rng.random() + np.arange(self.n)) / self.n
        idx = np.minimum(np.searchsorted(np.cumsum(w), u), self.n - 1)
        nx = x.shape[1]
        h = (4.0 / (self.n * (nx + 2))) ** (1.0 / (nx + 4))  # Silverman's rule for a Gaussian kernel
        # kernel shape: the weighted covariance (plus 1e-12 I so that a collapsed cloud still factors)
        jitter = rng.standard_normal((self.n, nx)) @ np.linalg.cholesky(cov + 1e-12 * np.eye(nx)).T
        self.particles = x[idx] + h * jitter
        seconds = time.perf_counter() - t0
        belief = None
        if self.belief_components:  # not timed: only for the distribution-level metric
            belief = fit_mixture(x[idx], self.belief_components, int(self._belief_rng.integers(2**31 - 1)),
                                 self.em_backend)
        return Estimate(mean, cov, {"ess": float(ess)}, seconds, belief=belief, particles=self.particles,
                        centers=x[idx], kernel_cov=h**2 * (cov + 1e-12 * np.eye(nx)))


class UnscentedKalmanFilter:
    """UKF: unscented prediction through the Duffing flow; Kalman update, or for a nonlinear
    sensor the unscented (statistical-linearization) update, which is the UKF's.  The same two
    calls as :func:`~wasserstein_est.run_filter` with ``update="kalman"`` and
    ``predict_method="unscented"``."""

    name = "ukf"

    def __init__(self, meas, dt, rk4_step):
        self.meas, self.dynamics = meas, duffing_dynamics(dt, rk4_step)
        self.belief: Gaussian | None = None

    def init(self, prior: Gaussian, rng: np.random.Generator) -> None:
        self.belief = prior

    def step(self, y, rng: np.random.Generator) -> Estimate:
        t0 = time.perf_counter()
        n = self.belief.dim  # Julier's kappa = 3 - n (the experiment's published setting), not the default 0
        try:
            pred = predict(self.belief, self.dynamics, method="unscented", unscented_params={"kappa": 3.0 - n})
            self.belief = apply_update(UPDATES["kalman"], pred, self.meas, y, linearization="unscented").posterior
        except ValueError as exc:
            raise FilterFailure(f"UKF update failed: {exc}") from None
        b = self.belief
        return Estimate(b.mean, b.cov, {}, time.perf_counter() - t0,
                        belief=GaussianMixture._trusted(np.ones(1), b.mean[None], b.cov[None]))


def make_filter(name: str, meas, *, dt, rk4_step, n_particles, n_components, rho, pf_particles,
                linearization="unscented", em_init="kmeans", em_backend="numpy", noise=None, noiseless=None,
                belief_components=0):
    """Build the filter called ``name`` (one of :data:`FILTER_NAMES`).

    ``noise`` is the measurement noise as a mixture (used by ``pf`` and
    ``gsf_mix``); ``noiseless`` the sensor with zero noise covariance (``gsf_mix``);
    ``em_init`` the ``init_params`` of the mixture filters' Monte Carlo prediction,
    ``em_backend`` the EM implementation of their fits (and of the PF's belief fit).
    """
    if name in W2MAP_CLASSES:
        return W2MapParticleFilter(name, meas, dt, rk4_step, n_particles, n_components, linearization)
    if name in ("gsf", "ngsf", "ngsf_tr", "gsf_mix"):
        return MixtureCloudFilter(name, meas, dt, rk4_step, n_particles, n_components, rho, linearization,
                                  noise, noiseless, em_init, em_backend)
    if name == "pf":
        return RegularizedParticleFilter(meas, dt, rk4_step, pf_particles, noise, belief_components, em_backend)
    if name == "ukf":
        return UnscentedKalmanFilter(meas, dt, rk4_step)
    raise ValueError(f"unknown filter {name!r}; choose from {', '.join(FILTER_NAMES)}")
