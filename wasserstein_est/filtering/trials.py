r"""Many trials at once: the Kalman and GSF filters over a leading trial axis B.

A Monte Carlo study runs the same filter over B independent trials.  Here the
beliefs of all trials are stacked -- a Gaussian per trial as means (B, n) and
covariances (B, n, n), a mixture per trial as weights (B, M), means (B, M, n)
and covariances (B, M, n, n) -- and every step is one batched NumPy call over
all B (times M) components instead of a Python loop over trials.  The
formulas are those of the per-trial functions (the paper's eqs. (update),
(sigmae+) and Algorithm 1):

.. math::

    x_b' = F x_b, \quad P_b' = F P_b F^T + Q, \qquad
    S_{bi} = C P_{bi} C^T + R, \quad K_{bi} = P_{bi} C^T S_{bi}^{-1}, \\
    x_{bi}^+ = x_{bi} + K_{bi}(y_b - C x_{bi}), \quad
    P_{bi}^+ = (I - K_{bi} C) P_{bi} (I - K_{bi} C)^T + K_{bi} R K_{bi}^T, \quad
    \lambda_{bi}^+ \propto \lambda_{bi} \mathcal N(y_b; C x_{bi}, S_{bi}).

Guards.  A trial whose data leave the batched kernel's benign range (an
innovation covariance that is not positive definite or needs rescaling, a
result that is not finite, or -- for mixtures -- a measurement farther than
:data:`~wasserstein_est.updates.gsf.FAR_SIGMA` standard deviations from every component, where the
weights need :func:`~wasserstein_est.updates.kalman.relative_mahalanobis`) is
recomputed by the per-trial function, which returns its guarded result or
raises its documented error, prefixed with ``trial b:``.  So the batched
results equal the per-trial loop to round-off.

A row of measurements that is all NaN is a missing measurement (prediction
only) for that trial, as in :func:`~wasserstein_est.run_filter`; the
update then runs on the measured trials only.

Sharing.  The covariance part of the update (gains, innovation and posterior
covariances) does not see the data, so trials whose covariances are equal bit
for bit share it: trials from one prior form one group, a missing measurement
splits a group into the trials with and without one (``_Groups``), and the
part is computed once per group.  The kernels are those of
:mod:`wasserstein_est.updates.kalman` (:func:`~wasserstein_est.updates.kalman.covariance_part_batch`):
closed-form factors and solves, entries-first, for long stacks of small matrices.

Compiled.  With Numba installed, Gaussian trials of at least :data:`~wasserstein_est.filtering.trials.COMPILED_MIN_STEPS`
trial-steps run by one compiled call over the whole run, once its one-time cost pays
(:func:`~wasserstein_est.filtering.trials.compiled_kalman_run`, :mod:`wasserstein_est.filtering._trials_numba`): the same formulas
and guards, in the same entries-first layout, without NumPy's per-call cost (~3x the NumPy
recursion at n = 4, m = 2).  A trial it declines sends the run back to the NumPy recursion above,
so the results and errors are those documented here (to round-off).
"""

from __future__ import annotations

import functools
import os
from dataclasses import dataclass

import numpy as np

from .._validation import check_array, check_covariance, check_weights, freeze
from ..types.gaussian import Gaussian, GaussianMixture, Frozen
from ..models.dynamics import LinearDynamics
from ..updates.gsf import FAR_SIGMA, bayes_log_weights, gsf_step
from ..updates.kalman import (DIFFUSE_RATIO, FAST_RANGE, CovariancePartBatch, covariance_part_batch, kalman_step,
                              mean_part_batch, run_diffuse_head, stack_right, whitened_sensor)
from ..linalg import symmetric_part
from ..models.measurement import LinearMeasurement
from .prediction import predict


class GaussianTrials(Frozen):
    r"""B Gaussians :math:`\mathcal N(x_b, P_b)`, one per trial (arrays read-only copies).

    Parameters
    ----------
    means : array-like (B, n)
    covs : array-like (B, n, n)
        Each symmetric positive semi-definite.

    Raises
    ------
    ValueError
        On non-finite values, mismatched shapes, or a covariance that is not
        symmetric PSD (naming the trial).
    """

    __slots__ = ("_means", "_covs")

    def __init__(self, means, covs):
        mu = check_array(means, "means", ndim=2)
        P = check_covariance(covs, "covs", dim=mu.shape[1])
        if P.shape != (*mu.shape, mu.shape[1]):
            raise ValueError(f"covs must have shape ({mu.shape[0]}, {mu.shape[1]}, {mu.shape[1]}) to match means; "
                             f"got {P.shape}")
        object.__setattr__(self, "_means", freeze(mu))
        object.__setattr__(self, "_covs", freeze(P))

    @classmethod
    def _trusted(cls, means: np.ndarray, covs: np.ndarray) -> "GaussianTrials":
        obj = object.__new__(cls)
        object.__setattr__(obj, "_means", freeze(means))
        object.__setattr__(obj, "_covs", freeze(covs))
        return obj

    @classmethod
    def repeat(cls, belief: Gaussian, n_trials: int) -> "GaussianTrials":
        """The same Gaussian for ``n_trials`` trials.

        Raises
        ------
        ValueError
            If ``belief`` is not a Gaussian or ``n_trials`` is not a positive integer.
        """
        if not isinstance(belief, Gaussian):
            raise ValueError(f"belief must be a Gaussian; got {type(belief).__name__}")
        B = _check_trials(n_trials)
        return cls._trusted(np.repeat(belief.mean[None], B, 0), np.repeat(belief.cov[None], B, 0))

    @property
    def means(self) -> np.ndarray:
        """Means, shape (B, n)."""
        return self._means

    @property
    def covs(self) -> np.ndarray:
        """Covariances, shape (B, n, n)."""
        return self._covs

    @property
    def n_trials(self) -> int:
        """Number of trials B."""
        return self._means.shape[0]

    @property
    def dim(self) -> int:
        """State dimension n."""
        return self._means.shape[1]

    def trial(self, b: int) -> Gaussian:
        """Trial ``b`` as a :class:`~wasserstein_est.Gaussian`."""
        return Gaussian._trusted(self._means[b], self._covs[b])

    def __repr__(self) -> str:
        return f"GaussianTrials(n_trials={self.n_trials}, dim={self.dim})"


class MixtureTrials(Frozen):
    r"""B Gaussian mixtures :math:`\sum_i \lambda_{bi} \mathcal N(x_{bi}, P_{bi})`, one per trial.

    Parameters
    ----------
    weights : array-like (B, M)
        Each row non-negative and summing to one within 1e-8.
    means : array-like (B, M, n)
    covs : array-like (B, M, n, n)

    Raises
    ------
    ValueError
        On non-finite values, mismatched shapes, bad weights or a covariance
        that is not symmetric PSD.
    """

    __slots__ = ("_weights", "_means", "_covs")

    def __init__(self, weights, means, covs):
        mu = check_array(means, "means", ndim=3)
        B, M, n = mu.shape
        w = check_array(weights, "weights", shape=(B, M))
        for b in range(B):
            check_weights(w[b], f"weights[{b}]", size=M)
        P = check_covariance(covs, "covs", dim=n)
        if P.shape != (B, M, n, n):
            raise ValueError(f"covs must have shape ({B}, {M}, {n}, {n}) to match means; got {P.shape}")
        for key, val in (("_weights", w), ("_means", mu), ("_covs", P)):
            object.__setattr__(self, key, freeze(val))

    @classmethod
    def _trusted(cls, weights, means, covs) -> "MixtureTrials":
        obj = object.__new__(cls)
        for key, val in (("_weights", weights), ("_means", means), ("_covs", covs)):
            object.__setattr__(obj, key, freeze(val))
        return obj

    @classmethod
    def repeat(cls, belief: GaussianMixture, n_trials: int) -> "MixtureTrials":
        """The same mixture for ``n_trials`` trials.

        Raises
        ------
        ValueError
            If ``belief`` is not a GaussianMixture or ``n_trials`` is not a positive integer.
        """
        if not isinstance(belief, GaussianMixture):
            raise ValueError(f"belief must be a GaussianMixture; got {type(belief).__name__}")
        B = _check_trials(n_trials)
        return cls._trusted(*(np.repeat(a[None], B, 0) for a in (belief.weights, belief.means, belief.covs)))

    @property
    def weights(self) -> np.ndarray:
        """Weights, shape (B, M)."""
        return self._weights

    @property
    def means(self) -> np.ndarray:
        """Component means, shape (B, M, n)."""
        return self._means

    @property
    def covs(self) -> np.ndarray:
        """Component covariances, shape (B, M, n, n)."""
        return self._covs

    @property
    def n_trials(self) -> int:
        """Number of trials B."""
        return self._means.shape[0]

    @property
    def n_components(self) -> int:
        """Components per trial M."""
        return self._means.shape[1]

    @property
    def dim(self) -> int:
        """State dimension n."""
        return self._means.shape[2]

    def trial(self, b: int) -> GaussianMixture:
        """Trial ``b`` as a :class:`~wasserstein_est.GaussianMixture`."""
        return GaussianMixture._trusted(self._weights[b], self._means[b], self._covs[b])

    def moments(self) -> tuple[np.ndarray, np.ndarray]:
        r"""Moment-matched means (B, n) and covariances (B, n, n) of every trial's mixture."""
        return _mixture_moments(self._weights, self._means, self._covs)

    def __repr__(self) -> str:
        return f"MixtureTrials(n_trials={self.n_trials}, n_components={self.n_components}, dim={self.dim})"


def _check_trials(n) -> int:
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"n_trials must be a positive integer; got {n!r}")
    return int(n)


def _mixture_moments(w, means, covs):
    mean = (w[..., None] * means).sum(axis=1)
    d = means - mean[:, None]
    wd = w[..., None] * d
    cov = (w[..., None, None] * covs).sum(axis=1) + (wd[..., :, None] * d[..., None, :]).sum(axis=1)
    return mean, cov


def _check_models(belief, dynamics=None, meas=None, *, name: str = "belief", check_dynamics: bool = False,
                  check_meas: bool = False) -> None:
    """The batched path's argument checks; ``name`` is the belief argument's name (``prior`` for updates)."""
    if not isinstance(belief, (GaussianTrials, MixtureTrials)):
        raise ValueError(f"{name} must be a GaussianTrials or MixtureTrials; got {type(belief).__name__}")
    if dynamics is not None or check_dynamics:
        if not isinstance(dynamics, LinearDynamics):
            raise ValueError(f"dynamics must be a LinearDynamics (the batched path is linear); "
                             f"got {type(dynamics).__name__}")
        dynamics.check_state_dim(belief.dim)
    if meas is not None or check_meas:
        if not isinstance(meas, LinearMeasurement):
            raise ValueError(f"meas must be a LinearMeasurement (the batched path is linear); "
                             f"got {type(meas).__name__}")
        meas.check_state_dim(belief.dim)


def _float_array(a, name: str) -> np.ndarray:
    """``a`` as a new float64 array (NaN allowed: missing measurements); non-numeric input refused."""
    try:
        raw = np.asarray(a)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a numeric array; got {type(a).__name__} ({exc})") from None
    if raw.dtype.kind not in "iuf":
        raise ValueError(f"{name} must be a real numeric array; got dtype {raw.dtype}")
    return np.array(raw, dtype=float)


def _measurement_rows(Y, B: int, m: int, name: str = "Y") -> tuple[np.ndarray, np.ndarray]:
    """Y (B, m) (or (B,) for m = 1) with NaN rows -> (Y with NaN rows zeroed, measured (B,) bool)."""
    arr = _float_array(Y, name)
    if arr.ndim == 1 and m == 1:
        arr = arr[:, None]
    if arr.shape != (B, m):
        raise ValueError(f"{name} must have shape ({B}, {m}) (one measurement per trial); got {arr.shape}")
    nan = np.isnan(arr)
    measured = ~nan.all(axis=1)
    partly = nan.any(axis=1) & measured
    if partly.any():
        raise ValueError(f"{name}[{int(np.argmax(partly))}] is partly NaN; a row is all NaN (no measurement) or finite")
    if not np.isfinite(arr[measured]).all():
        b = int(np.argwhere(~np.isfinite(arr) & measured[:, None])[0, 0])
        raise ValueError(f"{name}[{b}] must be finite; got {arr[b]}")
    arr[~measured] = 0.0
    return arr, measured


@dataclass(frozen=True)
class TrialsStep:
    """One batched update (arrays over the trial axis B)."""

    posterior: GaussianTrials | MixtureTrials  #: the posteriors (the prior where unmeasured)
    log_likelihoods: np.ndarray  #: (B,) log p(y_b | past); 0 where unmeasured
    measured: np.ndarray  #: (B,) bool


class _Groups:
    """Trials whose covariances are equal bit for bit, tracked from step to step, so that their
    covariance part is computed once per group (the part does not see the data).

    Trials started from one prior (:meth:`GaussianTrials.repeat`) form one group; a missing
    measurement splits a group into the trials that had one and those that had none.  Before a
    group's part is reused, its members' covariances are compared bit for bit with the group's
    first member, and any member that differs leaves the group, so the sharing never assumes what
    it has not checked.  A ``period`` of M counts the M components of a mixture trial as one
    covariance of the group.  Once every trial is its own group (or the groups are more than half
    the trials), nothing is tracked.

    The shared numbers equal those of computing every trial to round-off (a product on a stack of
    one group may round differently from one on the whole stack).  The last computed part is also
    kept with its covariances' bits: when they repeat from one step to the next (the Riccati
    recursion's floating-point fixed point) it is reused, bit for bit.
    """

    def __init__(self, covs: np.ndarray, period: int, *, find: bool = False):
        B = covs.shape[0] // period
        bits = _trial_bits(covs, period)
        self.period = period
        self.last_bits = self.last_part = None
        if (bits == bits[:1]).all():  # one prior for all trials, as GaussianTrials.repeat gives
            self._renumber(np.zeros(B, dtype=np.intp))
        elif find:  # groups of equal covariances by sorting the rows of bits (once per run)
            self._renumber(np.unique(bits, axis=0, return_inverse=True)[1])
        else:  # a single update: not worth the sort
            self._renumber(np.arange(B))

    def part(self, covs: np.ndarray, meas, trials: np.ndarray | None) -> CovariancePartBatch:
        """The covariance part of the components of ``trials`` (trial indices; None: all)."""
        flat = covs if trials is None else covs[_components(trials, self.period)]
        if self.n_groups == self.labels.shape[0]:  # all distinct
            return self._compute(flat, meas)
        sel = np.arange(self.labels.shape[0]) if trials is None else trials
        bits = _trial_bits(flat, self.period)
        if self.n_groups == 1 and (bits == bits[:1]).all():  # one group, as trials from one prior start
            return self._compute(flat[:self.period], meas).repeat(len(sel))
        first, inverse = self._groups_of(sel)
        same = (bits == bits[first][inverse]).all(axis=1)
        if not same.all():  # a member whose covariances differ from its group's first: its own group
            self._detach(sel[~same])
            first, inverse = self._groups_of(sel)
        part = self._compute(flat[_components(first, self.period)], meas)
        return part.take(_components(inverse, self.period)) if len(first) < len(sel) else part

    def _groups_of(self, sel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """For the trials ``sel``: the position in ``sel`` of each group's first trial, and each trial's group."""
        _, first, inverse = np.unique(self.labels[sel], return_index=True, return_inverse=True)
        return first, inverse.reshape(-1)

    def _detach(self, trials: np.ndarray) -> None:
        self.labels[trials] = self.labels.max() + 1 + np.arange(len(trials))
        self._renumber(self.labels)

    def _renumber(self, labels: np.ndarray) -> None:
        self.labels = np.unique(labels, return_inverse=True)[1].reshape(-1)
        self.n_groups = int(self.labels.max()) + 1

    def _compute(self, covs: np.ndarray, meas) -> CovariancePartBatch:
        bits = np.ascontiguousarray(covs).view(np.uint64)
        if self.last_bits is not None and np.array_equal(self.last_bits, bits):
            return self.last_part
        with np.errstate(all="ignore"):
            part = covariance_part_batch(covs, meas.C, meas.R, meas.R_factor)
        self.last_bits, self.last_part = bits.copy(), part
        return part

    def split(self, measured: np.ndarray) -> None:
        """After a step: trials of a group with and without a measurement now differ.

        Once the groups are more than half the trials, sharing no longer pays for its bookkeeping:
        every trial becomes its own group (and stays so).
        """
        B = self.labels.shape[0]
        if self.n_groups < B and measured.any() and not measured.all():
            self._renumber(2 * self.labels + measured)
            if self.n_groups > B // 2:
                self._renumber(np.arange(B))


def _trial_bits(covs: np.ndarray, period: int) -> np.ndarray:
    """The bits of a stack of K = B x period covariances as (B, period n n) uint64 rows, one per trial."""
    return np.ascontiguousarray(covs).view(np.uint64).reshape(covs.shape[0] // period, -1)


def _components(trials: np.ndarray, period: int) -> np.ndarray:
    """Indices into a stack of B x period components of the components of ``trials``."""
    if period == 1:
        return trials
    return (trials[:, None] * period + np.arange(period)).reshape(-1)


def _linear_kernel(means, covs, meas, Y, part: CovariancePartBatch):
    """Batched Kalman update of K components (K, n), (K, n, n) with measurements (K, m), given the
    covariance part (:func:`~wasserstein_est.updates.kalman.covariance_part_batch`).

    Returns post means, post covs, log-likelihoods (K,), squared Mahalanobis (K,), and a bool
    mask (K,) of the components the kernel handled (False: send to the per-trial function).
    """
    K = means.shape[0]
    with np.errstate(all="ignore"):
        post_means, loglik, maha, _ = mean_part_batch(means, Y, meas.C, part)
        post_covs, ok = part.post_covs.copy(), part.ok.copy()  # the caller may write into its results
        if not np.isfinite(loglik.sum() + post_means.sum() + post_covs.sum()):  # O(1) test where all is finite
            ok &= np.isfinite(loglik + post_means.sum(axis=-1) + post_covs.sum(axis=(-2, -1)))
    if K and not ok.all():
        post_means[~ok] = 0.0
        post_covs = np.where(ok[:, None, None], post_covs, 0.0)
        loglik[~ok] = 0.0
    return post_means, post_covs, loglik, maha, ok


def _sandwich(F: np.ndarray, P: np.ndarray) -> np.ndarray:
    """F P_k F^T for a stack P (K, n, n), as two BLAS products (P_k symmetric up to round-off)."""
    Z = stack_right(P, F.T)  # P_k F^T
    return np.swapaxes(stack_right(np.swapaxes(Z, -1, -2), F.T), -1, -2)  # (Z_k^T F^T)^T = F Z_k


def _retry(b: int, fn):
    try:
        return fn()
    except ValueError as exc:
        raise ValueError(f"trial {b}: {exc}") from None


def kalman_update_trials(prior: GaussianTrials, meas: LinearMeasurement, Y) -> TrialsStep:
    r"""The Kalman update (:func:`~wasserstein_est.kalman_update`) of B trials at once.

    .. math:: x_b^+ = x_b + K_b(y_b - C x_b), \quad
              P_b^+ = (I - K_b C) P_b (I - K_b C)^T + K_b R K_b^T, \quad
              K_b = P_b C^T (C P_b C^T + R)^{-1}.

    Parameters
    ----------
    prior : GaussianTrials
        B priors of dimension n.
    meas : LinearMeasurement
        The sensor shared by the trials.
    Y : array-like (B, m), or (B,) for m = 1
        One measurement per trial; an all-NaN row means no measurement.

    Returns
    -------
    TrialsStep
        The posteriors, per-trial log-likelihoods :math:`\log \mathcal N(y_b; C x_b, S_b)`
        (0 where unmeasured) and the measured mask.

    Raises
    ------
    ValueError
        On a wrong prior or sensor type, mismatched dimensions, a partly-NaN
        or non-finite row of ``Y``, or any error of :func:`~wasserstein_est.kalman_update` for a
        trial (prefixed ``trial b:``).
    """
    _check_models(prior, meas=meas, name="prior", check_meas=True)
    if not isinstance(prior, GaussianTrials):
        raise ValueError(f"prior must be a GaussianTrials; got {type(prior).__name__}")
    Yv, measured = _measurement_rows(Y, prior.n_trials, meas.dim_meas)
    return _kalman_trials(prior.means, prior.covs, meas, Yv, measured)


def _kalman_trials(means, covs, meas, Yv, measured, groups: _Groups | None = None) -> TrialsStep:
    groups = _Groups(covs, 1) if groups is None else groups
    if measured.all():
        pm, pc, ll, _, ok = _linear_kernel(means, covs, meas, Yv, groups.part(covs, meas, None))
    else:  # the kernel runs on the measured trials only; the others keep their prior
        idx = np.flatnonzero(measured)
        pm, pc, ll = means.copy(), covs.copy(), np.zeros(len(measured))
        ok = np.ones(len(measured), dtype=bool)
        if len(idx):
            pm[idx], pc[idx], ll[idx], _, ok[idx] = _linear_kernel(means[idx], covs[idx], meas, Yv[idx],
                                                                   groups.part(covs, meas, idx))
    for b in np.flatnonzero(~ok):
        step = _retry(int(b), lambda b=b: kalman_step(Gaussian._trusted(means[b], covs[b]), meas, Yv[b]))
        pm[b], pc[b], ll[b] = step.posterior.mean, step.posterior.cov, step.log_likelihood
    groups.split(measured)
    return TrialsStep(GaussianTrials._trusted(pm, pc), freeze(ll), freeze(measured))


def gsf_update_trials(prior: MixtureTrials, meas: LinearMeasurement, Y) -> TrialsStep:
    r"""The Gaussian Sum Filter update (:func:`~wasserstein_est.gsf_update`) of B trials at once.

    Every component of every trial gets its Kalman update; the weights are
    reweighted in the log domain per trial (the paper's eq. (lamu)):

    .. math:: \lambda_{bi}^+ = \frac{\lambda_{bi} \mathcal N(y_b; C x_{bi}, S_{bi})}
              {\sum_j \lambda_{bj} \mathcal N(y_b; C x_{bj}, S_{bj})}.

    Parameters
    ----------
    prior : MixtureTrials
        B prior mixtures of M components.
    meas : LinearMeasurement
        The sensor shared by the trials.
    Y : array-like (B, m), or (B,) for m = 1
        One measurement per trial; an all-NaN row means no measurement.

    Returns
    -------
    TrialsStep
        The posterior mixtures, the log evidence :math:`\log p(y_b)` per trial
        (0 where unmeasured) and the measured mask.

    Raises
    ------
    ValueError
        On a wrong prior or sensor type, mismatched dimensions, a partly-NaN
        or non-finite row of ``Y``, or any error of :func:`~wasserstein_est.gsf_update` for a
        trial (prefixed ``trial b:``).
    """
    _check_models(prior, meas=meas, name="prior", check_meas=True)
    if not isinstance(prior, MixtureTrials):
        raise ValueError(f"prior must be a MixtureTrials; got {type(prior).__name__}")
    Yv, measured = _measurement_rows(Y, prior.n_trials, meas.dim_meas)
    return _gsf_trials(prior.weights, prior.means, prior.covs, meas, Yv, measured)


def _gsf_trials(w, means, covs, meas, Yv, measured, groups: _Groups | None = None) -> TrialsStep:
    B, M, n = means.shape
    flat_means, flat_covs = means.reshape(B * M, n), covs.reshape(B * M, n, n)
    groups = _Groups(flat_covs, M) if groups is None else groups
    part = groups.part(flat_covs, meas, None)
    pm, pc, ll, maha, ok = _linear_kernel(flat_means, flat_covs, meas, np.repeat(Yv, M, axis=0), part)
    pm, pc, ll = pm.reshape(B, M, n), pc.reshape(B, M, n, n), ll.reshape(B, M)
    trial_ok = ok.reshape(B, M).all(axis=1) & (maha.reshape(B, M).min(axis=1) < FAR_SIGMA**2)
    with np.errstate(divide="ignore"):
        logw, evidence = bayes_log_weights(w, ll)
    post_w = np.exp(logw)
    post_w /= post_w.sum(axis=1, keepdims=True)
    for b in np.flatnonzero(~trial_ok & measured):
        step = _retry(int(b), lambda b=b: gsf_step(GaussianMixture._trusted(w[b], means[b], covs[b]), meas, Yv[b]))
        post_w[b], pm[b], pc[b] = step.posterior.weights, step.posterior.means, step.posterior.covs
        evidence[b] = step.log_likelihood
    post_w = np.where(measured[:, None], post_w, w)
    pm = np.where(measured[:, None, None], pm, means)
    pc = np.where(measured[:, None, None, None], pc, covs)
    evidence = np.where(measured, evidence, 0.0)
    groups.split(measured)
    return TrialsStep(MixtureTrials._trusted(post_w, pm, pc), freeze(evidence), freeze(measured))


def predict_trials(belief, dynamics: LinearDynamics):
    r"""The exact linear prediction (:func:`~wasserstein_est.predict`) of B trials at once.

    .. math:: x_{bi}' = F x_{bi}, \qquad P_{bi}' = F P_{bi} F^T + Q, \quad \text{weights unchanged.}

    Parameters
    ----------
    belief : GaussianTrials or MixtureTrials
    dynamics : LinearDynamics
        Without control input (a ``B`` matrix is allowed; no ``u`` is applied).

    Returns
    -------
    GaussianTrials or MixtureTrials
        Of the belief's type.

    Raises
    ------
    ValueError
        On a wrong belief or dynamics type or mismatched dimensions.
    FloatingPointError
        If a predicted belief overflows float64 (as :func:`~wasserstein_est.predict`).
    """
    _check_models(belief, dynamics=dynamics, check_dynamics=True)
    if isinstance(belief, GaussianTrials):
        m, P = _predict_arrays(belief.means, belief.covs, dynamics)
        return GaussianTrials._trusted(m, P)
    m, P = _predict_arrays(belief.means, belief.covs, dynamics)
    return MixtureTrials._trusted(belief.weights, m, P)


def _predict_arrays(means, covs, dynamics):
    F, Q = dynamics.F, dynamics.Q
    n = F.shape[0]
    with np.errstate(over="ignore", invalid="ignore"):
        m = means @ F.T
        P = symmetric_part(_sandwich(F, covs.reshape(-1, n, n)) + Q).reshape(covs.shape)
    if not np.isfinite(m.sum() + P.sum()):
        flat_m, flat_P = m.reshape(-1, m.shape[-1]), P.reshape(-1, *P.shape[-2:])
        for k in range(flat_m.shape[0]):  # the per-trial prediction raises its own error
            predict(Gaussian._trusted(means.reshape(flat_m.shape)[k], covs.reshape(flat_P.shape)[k]), dynamics)
    return m, P


@dataclass(frozen=True)
class TrialsRun:
    """The result of :func:`run_filter_trials` (arrays read-only, trial axis first)."""

    means: np.ndarray  #: posterior means (B, T, n) (moment-matched for mixtures)
    covs: np.ndarray  #: posterior covariances (B, T, n, n) (moment-matched for mixtures)
    log_likelihoods: np.ndarray  #: (B, T) log p(y_bk | y_b,<k), 0 where unmeasured
    log_likelihood: np.ndarray  #: (B,) the per-trial sums
    measured: np.ndarray  #: (B, T) bool
    weights: np.ndarray | None = None  #: mixtures: posterior weights (B, T, M)
    component_means: np.ndarray | None = None  #: mixtures: (B, T, M, n)
    component_covs: np.ndarray | None = None  #: mixtures: (B, T, M, n, n)


def run_filter_trials(belief, dynamics: LinearDynamics, meas: LinearMeasurement, ys, *,
                      update_first: bool = False) -> TrialsRun:
    r""":func:`~wasserstein_est.run_filter` for B trials at once (Kalman or GSF).

    Each step predicts every trial with :func:`predict_trials` and updates
    with :func:`kalman_update_trials` (a :class:`GaussianTrials` belief) or
    :func:`gsf_update_trials` (a :class:`MixtureTrials` belief).

    Parameters
    ----------
    belief : GaussianTrials or MixtureTrials
        The beliefs before step 0 (before its prediction; with
        ``update_first=True`` the priors of the first update).
    dynamics : LinearDynamics
    meas : LinearMeasurement
    ys : array-like (B, T, m), or (B, T) for m = 1
        All-NaN rows are missing measurements.
    update_first : bool, default False
        Update with :math:`y_k` before predicting.

    Returns
    -------
    TrialsRun
        Per-step means, covariances and log-likelihoods with the trial axis first.

    Raises
    ------
    ValueError
        On wrong types or dimensions, a badly shaped ``ys``, a partly-NaN or
        non-finite row (named ``ys[b, k]``), or an error of an update
        (prefixed ``trial b:``).
    """
    _check_models(belief, dynamics=dynamics, meas=meas, check_dynamics=True, check_meas=True)
    if not isinstance(update_first, bool):
        raise ValueError(f"update_first must be True or False; got {update_first!r}")
    B, m = belief.n_trials, meas.dim_meas
    Yall = _float_array(ys, "ys")
    if Yall.ndim == 2 and m == 1:
        Yall = Yall[..., None]
    if Yall.ndim != 3 or Yall.shape[0] != B or Yall.shape[2] != m or Yall.shape[1] < 1:
        raise ValueError(f"ys must have shape ({B}, T, {m}) (trials, steps, measurement); got {Yall.shape}")
    T = Yall.shape[1]
    rows = []
    for k in range(T):
        try:
            rows.append(_measurement_rows(Yall[:, k], B, m))
        except ValueError as exc:
            msg = str(exc).replace("Y[", "ys[").replace("]", f", {k}]", 1)
            raise ValueError(msg) from None
    mix = isinstance(belief, MixtureTrials)
    if not mix:
        diffuse = _diffuse_trials(belief, meas)
        if diffuse.any():
            return _run_diffuse_trials(belief, dynamics, meas, Yall, diffuse, update_first)
    n = belief.dim
    if not mix:
        compiled = _compiled_kalman_trials(belief, dynamics, meas, Yall, rows, update_first)
        if compiled is not None:
            return compiled
    means, covs = np.empty((B, T, n)), np.empty((B, T, n, n))
    lls, measured = np.empty((B, T)), np.empty((B, T), dtype=bool)
    if mix:
        Mc = belief.n_components
        W, CM, CC = np.empty((B, T, Mc)), np.empty((B, T, Mc, n)), np.empty((B, T, Mc, n, n))
    w = belief.weights if mix else None
    x, P = belief.means, belief.covs
    groups = _Groups(P.reshape(-1, n, n), belief.n_components if mix else 1, find=True)  # trials sharing covariances
    for k in range(T):
        if not update_first:
            x, P = _predict_arrays(x, P, dynamics)
        Yk, meas_k = rows[k]
        step = (_gsf_trials(w, x, P, meas, Yk, meas_k, groups) if mix
                else _kalman_trials(x, P, meas, Yk, meas_k, groups))
        post = step.posterior
        x, P = post.means, post.covs
        lls[:, k], measured[:, k] = step.log_likelihoods, meas_k
        if mix:
            w = post.weights
            W[:, k], CM[:, k], CC[:, k] = w, x, P
            means[:, k], covs[:, k] = _mixture_moments(w, x, P)
        else:
            means[:, k], covs[:, k] = x, P
        if update_first and k < T - 1:
            x, P = _predict_arrays(x, P, dynamics)
    extra = (freeze(W), freeze(CM), freeze(CC)) if mix else (None, None, None)
    return TrialsRun(freeze(means), freeze(covs), freeze(lls), freeze(lls.sum(axis=1)), freeze(measured), *extra)


#: :func:`~wasserstein_est.run_filter_trials` runs Gaussian trials of at least this many trial-steps (B T) by the
#: compiled kernel (:func:`~wasserstein_est.filtering.trials.compiled_kalman_run`) once it pays: when it is loaded
#: in this process already, or once this process has run
#: :data:`~wasserstein_est.filtering.trials.COMPILED_AFTER_STEPS` trial-steps by the NumPy recursion (this call's
#: included).
COMPILED_MIN_STEPS = 20000
#: The first use of the compiled kernel in a process imports Numba and loads its machine code from Numba's cache
#: (~1 s here; the very first use after installation compiles it, 20-60 s); the NumPy recursion costs ~1-2.5 us a
#: trial-step, so this many trial-steps have spent about as much.
COMPILED_AFTER_STEPS = 400000
_numpy_trial_steps = [0]  # trial-steps of Gaussian trials run by the NumPy recursion in this process


def _compiled_kernel_pays(steps: int):
    """The compiled kernel if a run of ``steps`` trial-steps should use it (:data:`~wasserstein_est.filtering.trials.COMPILED_MIN_STEPS`), else None."""
    if steps < COMPILED_MIN_STEPS:
        return None
    if compiled_kalman_run.cache_info().currsize == 0 and _numpy_trial_steps[0] + steps < COMPILED_AFTER_STEPS:
        return None
    return compiled_kalman_run()


@functools.lru_cache(maxsize=1)
def compiled_kalman_run():
    """The Numba-compiled Kalman recursion over trials (:func:`~wasserstein_est.filtering._trials_numba.kalman_trials_run`), or None.

    None without Numba or with ``WASSERSTEIN_EST_NUMBA=0`` in the environment (as the robust filter's
    compiled backend, ``updates.robust.frank_wolfe.compiled_kernel``).  Imported on
    first use, so that ``import wasserstein_est`` does not load Numba.
    """
    if os.environ.get("WASSERSTEIN_EST_NUMBA", "1") == "0":
        return None
    try:
        from ._trials_numba import kalman_trials_run
    except ImportError:
        return None
    return kalman_trials_run


def _no_records(n: int, m: int) -> tuple:
    """Empty record arrays for :func:`~wasserstein_est.filtering.trials.compiled_kalman_run` without ``record`` (the dimensions its signature has)."""
    return (np.empty((0, n, 1)), np.empty((0, n, n, 1)), np.empty((0, n, m, 1)), np.empty((0, m, 1)),
            np.empty((0, m, m, 1)))


def _compiled_kalman_trials(belief: GaussianTrials, dynamics, meas, Yall: np.ndarray, rows: list,
                            update_first: bool) -> TrialsRun | None:
    """:func:`~wasserstein_est.run_filter_trials` for Gaussian trials by the compiled kernel, or None (the NumPy recursion then runs).

    None without the kernel, when it does not pay (:data:`~wasserstein_est.filtering.trials.COMPILED_MIN_STEPS`), or when a trial leaves the
    kernel's range (its guards are the NumPy kernel's; the NumPy recursion then recomputes the run and raises
    or repairs as documented).  The numbers equal the NumPy recursion's to round-off (the sums run in another
    order).
    """
    B, T, m = Yall.shape
    run = _compiled_kernel_pays(B * T)
    if run is None:
        _numpy_trial_steps[0] += B * T
        return None
    n = belief.dim
    measured = np.stack([r[1] for r in rows])  # (T, B)
    Yt = np.ascontiguousarray(np.stack([r[0] for r in rows]).transpose(0, 2, 1))  # (T, m, B), zeros where unmeasured
    means, covs, lls = np.empty((T, n, B)), np.empty((T, n, n, B)), np.empty((T, B))
    F, Q, C, R, LR = (np.array(a, dtype=float) for a in (dynamics.F, dynamics.Q, meas.C, meas.R, meas.R_factor))
    with np.errstate(all="ignore"):
        ok = run(np.array(belief.means.T, order="C"), np.array(belief.covs.transpose(1, 2, 0), order="C"),
                 F, Q, C, R, LR, Yt, measured, update_first, FAST_RANGE[0], FAST_RANGE[1], means, covs, lls,
                 False, *_no_records(n, m))
    if not ok.all():
        return None
    means = np.ascontiguousarray(means.transpose(2, 0, 1))
    covs = np.ascontiguousarray(covs.transpose(3, 0, 1, 2))
    lls, measured = np.ascontiguousarray(lls.T), np.ascontiguousarray(measured.T)
    return TrialsRun(freeze(means), freeze(covs), freeze(lls), freeze(lls.sum(axis=1)), freeze(measured))


def _diffuse_trials(belief: GaussianTrials, meas: LinearMeasurement) -> np.ndarray:
    """(B,) bool: the trials whose prior starts diffuse (:func:`~wasserstein_est.updates.kalman.diffuse_start`, batched)."""
    try:
        L = np.linalg.cholesky(meas.R)
    except np.linalg.LinAlgError:  # a singular R: no whitening; the plain recursion (as diffuse_start)
        return np.zeros(belief.n_trials, dtype=bool)
    Cw = whitened_sensor(L, meas.C)
    seen = np.einsum("ij,bjk,ik->bi", Cw, belief.covs, Cw).max(axis=1)
    d = np.diagonal(belief.covs, axis1=-2, axis2=-1)
    top = d.max(axis=1)
    low = np.where(d > 0, d, np.inf).min(axis=1)
    return (seen >= DIFFUSE_RATIO) | (np.isfinite(low) & (top >= DIFFUSE_RATIO**2 * low))


def _run_diffuse_trials(belief: GaussianTrials, dynamics, meas, Yall: np.ndarray, diffuse: np.ndarray,
                        update_first: bool) -> TrialsRun:
    """:func:`run_filter_trials` where some trials start from a vague prior.

    Each of those runs its first steps in the exact two-part form
    (:func:`~wasserstein_est.updates.kalman.run_diffuse_head`, as
    :func:`~wasserstein_est.run_filter` does) and the rest in the
    batched loop as a trial of its own; the other trials run batched
    together.  The results are put back in trial order.
    """
    B, T = Yall.shape[:2]
    n = belief.dim
    means, covs = np.empty((B, T, n)), np.empty((B, T, n, n))
    lls, measured = np.empty((B, T)), np.empty((B, T), dtype=bool)
    measured[:] = ~np.isnan(Yall).all(axis=2)
    rest = np.flatnonzero(~diffuse)
    if rest.size:
        sub = run_filter_trials(GaussianTrials._trusted(belief.means[rest], belief.covs[rest]), dynamics, meas,
                                Yall[rest], update_first=update_first)
        means[rest], covs[rest], lls[rest] = sub.means, sub.covs, sub.log_likelihoods
    for b in np.flatnonzero(diffuse):
        rows = [None if not measured[b, k] else Yall[b, k] for k in range(T)]
        head = _retry(int(b), lambda b=b, rows=rows: run_diffuse_head(
            belief.trial(b), lambda k: dynamics, lambda k: meas, rows, [None] * T, update_first))
        k0 = head.start
        posts = head.lists[1]
        means[b, :k0] = [p.mean for p in posts]
        covs[b, :k0] = [p.cov for p in posts]
        lls[b, :k0] = head.lists[2]
        if k0 < T:
            tail = run_filter_trials(GaussianTrials._trusted(head.belief.mean[None], head.belief.cov[None]),
                                     dynamics, meas, Yall[b:b + 1, k0:], update_first=update_first)
            means[b, k0:], covs[b, k0:], lls[b, k0:] = tail.means[0], tail.covs[0], tail.log_likelihoods[0]
    return TrialsRun(freeze(means), freeze(covs), freeze(lls), freeze(lls.sum(axis=1)), freeze(measured))
