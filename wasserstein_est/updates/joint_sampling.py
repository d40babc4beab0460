r"""Joint draws :math:`(x_j, y_j)` from a belief and a sensor model, and the GSF's weight functions.

The W2-to-Dirac objective of the paper, taken over the estimator's true error,
is an expectation over the **joint** distribution of state and measurement,

.. math:: W_2^2(p_{e^+}, \delta_0) = \mathbb E_{(x, y)}\, \|x - T(y)\|^2,
    \qquad x \sim p^-, \quad y = g(x) + n_0 + n_1,

with :math:`n_0 \sim \mathcal N(0, R)` the sensor's own noise (``R = 0`` is
allowed) and :math:`n_1` an optional Gaussian-mixture noise
:math:`\sum_k \pi_k \mathcal N(m_k, R_k)`, represented as in
:mod:`~wasserstein_est.updates.mixture_noise` (a :class:`GaussianMixture` of dimension m).
:func:`sample_joint` draws from it; :class:`~wasserstein_est.updates.joint_sampling.GSFLogits` evaluates the
Gaussian Sum Filter's unnormalized log weights
:math:`\log\lambda_i^- + \log p_i(y)` at a batch of measurements, with
:math:`p_i(y) = \sum_k \pi_k \mathcal N(y;\ C_i x_i + b_i + m_k,\ C_i P_i C_i^T + R_i + R_k)`
the (linearized) component likelihood of eq. (lamu).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.special import logsumexp

from .._validation import check_rng
from ..types.gaussian import Gaussian, GaussianMixture, gaussian_logpdf
from .gsf import check_mixture_pair
from .w2map_features import softmax
from .kalman import innovation_covariance
from ..linalg import psd_factor
from ..models.nonlinear import NonlinearMeasurement, component_models, per_component


def as_mixture(prior, name: str = "prior") -> GaussianMixture:
    """A :class:`Gaussian` as a one-component mixture; a mixture unchanged."""
    if isinstance(prior, Gaussian):
        return GaussianMixture._trusted(np.ones(1), prior.mean[None], prior.cov[None])
    if not isinstance(prior, GaussianMixture):
        raise ValueError(f"{name} must be a Gaussian or GaussianMixture; got {type(prior).__name__}")
    return prior


def check_noise(noise, m: int) -> GaussianMixture | None:
    """Validate an optional mixture noise of dimension ``m``."""
    if noise is None:
        return None
    if not isinstance(noise, GaussianMixture):
        raise ValueError(f"noise must be None or a GaussianMixture; got {type(noise).__name__}")
    if noise.dim != m:
        raise ValueError(f"noise has dimension {noise.dim} but the measurement has {m}")
    return noise


def check_sensor(prior: GaussianMixture, meas, noise=None) -> GaussianMixture | None:
    """Check the (prior, meas, noise) triple; returns the validated noise."""
    check_mixture_pair(prior, meas)
    return check_noise(noise, meas.dim_meas)


def predict_measurement(meas, X: np.ndarray) -> np.ndarray:
    """Noise-free predicted measurements g(x_j) (or C x_j), (N, m)."""
    return meas.g(X) if isinstance(meas, NonlinearMeasurement) else X @ meas.C.T


def sample_joint(prior, meas, n_samples: int, *, noise: GaussianMixture | None = None, rng=None):
    r"""Draw :math:`N` joint samples :math:`x_j \sim p^-`, :math:`y_j = g(x_j) + n_{0j} + n_{1j}`.

    Parameters
    ----------
    prior : Gaussian or GaussianMixture
    meas : LinearMeasurement or NonlinearMeasurement
    n_samples : int
    noise : GaussianMixture, optional
        Extra additive mixture noise of dimension m (on top of ``meas.R``).
    rng : None, int or numpy.random.Generator

    Returns
    -------
    X : ndarray (N, n)
    Y : ndarray (N, m)

    Raises
    ------
    ValueError
        On mismatched dimensions or a bad ``n_samples``/``rng``.

    Examples
    --------
    >>> import numpy as np
    >>> import wasserstein_est as we
    >>> prior = we.Gaussian([0.0, 1.0], [[2.0, 0.5], [0.5, 1.0]])
    >>> meas = we.LinearMeasurement([[1.0, 0.0]], [[0.5]])
    >>> X, Y = we.sample_joint(prior, meas, 100000, rng=0)
    >>> X.shape, Y.shape
    ((100000, 2), (100000, 1))
    >>> bool(abs(np.var(Y) - 2.5) < 0.05)   # C P C^T + R
    True
    """
    prior = as_mixture(prior)
    noise = check_sensor(prior, meas, noise)
    check_sample_size(n_samples, prior.dim + 2 * meas.dim_meas, "n_samples")
    X, Y, _ = draw_joint(prior, meas, n_samples, noise, check_rng(rng))
    return X, Y


#: The largest array of draws (bytes) the samplers allocate; larger requests are refused with their size.
MAX_SAMPLE_BYTES = 2**33  # 8 GiB


def check_sample_size(n_samples, width: int, name: str = "n_samples") -> int:
    """``n_samples`` draws of ``width`` float64 values each must fit in :data:`MAX_SAMPLE_BYTES`.

    Raises
    ------
    ValueError
        If ``n_samples`` is not a positive integer or the draws would need
        more memory than :data:`MAX_SAMPLE_BYTES`, with the size they need.
    """
    if isinstance(n_samples, bool) or not isinstance(n_samples, (int, np.integer)) or n_samples < 1:
        raise ValueError(f"{name} must be a positive integer; got {n_samples!r}")
    need = int(n_samples) * int(width) * 8
    if need > MAX_SAMPLE_BYTES:
        raise ValueError(f"{name} = {int(n_samples)} draws of {width} values need {need / 2**30:.3g} GiB "
                         f"(more than the {MAX_SAMPLE_BYTES / 2**30:.3g} GiB limit, MAX_SAMPLE_BYTES); "
                         f"draw at most {MAX_SAMPLE_BYTES // (8 * width)} at a time")
    return int(n_samples)


def draw_joint(prior: GaussianMixture, meas, n_samples: int, noise, gen: np.random.Generator):
    """:func:`sample_joint` on validated input, also returning the noise-free g(x_j) (N, m)."""
    X = prior.sample(n_samples, gen)
    G = predict_measurement(meas, X)
    return X, _add_noise(meas, G, noise, gen), G


def simulate_measurements(meas, X: np.ndarray, noise, gen: np.random.Generator) -> np.ndarray:
    """Measurements y_j = g(x_j) + n_0j + n_1j (N, m) of given states X (N, n)."""
    return _add_noise(meas, predict_measurement(meas, X), noise, gen)


def _add_noise(meas, G, noise, gen):
    Y = G + gen.standard_normal(G.shape) @ psd_factor(meas.R).T
    if noise is not None:
        Y = Y + noise.sample(G.shape[0], gen)
    return Y


def linearized_prediction(prior: GaussianMixture, meas, linearization: str = "unscented"):
    """Per component the sensor's (linearized) C_i (M, m, n), R_i (M, m, m) and predicted measurement C_i x_i + b_i (M, m)."""
    M = prior.n_components
    C, R, offsets = component_models(prior.means, prior.covs, meas, linearization)
    C, R = per_component(M, C, R)
    pred = np.einsum("imn,in->im", C, prior.means)
    if offsets is not None:
        pred = pred + offsets
    return C, R, pred


@dataclass(frozen=True)
class GSFLogits:
    r"""The GSF's unnormalized log weights :math:`\ell_i(y) = \log\lambda_i^- + \log p_i(y)` (eq. (lamu)).

    Component :math:`(i, k)` of the predictive stack has mean
    :math:`C_i x_i + b_i + m_k` and covariance :math:`S_i + R_k`; without mixture
    noise :math:`K = 1`, :math:`m_1 = 0`, :math:`R_1 = 0`.
    """

    log_prior: np.ndarray  #: log lambda_i^-, (M,); -inf where a weight is 0
    means: np.ndarray  #: predictive means, (M K, m), component (i, k) at index i K + k
    covs: np.ndarray  #: predictive covariances, (M K, m, m)
    log_noise_weights: np.ndarray  #: log pi_k, (K,)

    @classmethod
    def build(cls, prior: GaussianMixture, meas, noise=None, linearization: str = "unscented") -> "GSFLogits":
        """The GSF weight model of ``prior`` under ``meas`` (linearized per component) and ``noise``.

        Raises
        ------
        ValueError
            If an innovation covariance is not positive definite.
        """
        return cls.from_prediction(prior, *linearized_prediction(prior, meas, linearization), noise)

    @classmethod
    def from_prediction(cls, prior: GaussianMixture, C: np.ndarray, R: np.ndarray, pred: np.ndarray,
                        noise=None) -> "GSFLogits":
        """:meth:`build` from the per-component models and predicted measurements (:func:`linearized_prediction`)."""
        M = prior.n_components
        S = innovation_covariance(prior.covs, C, R)  # (M, m, m)
        if noise is None:
            nm, nc, nw = np.zeros((1, pred.shape[1])), np.zeros((1, *S.shape[1:])), np.ones(1)
        else:
            nm, nc, nw = noise.means, noise.covs, noise.weights
        K = nw.shape[0]
        means = (pred[:, None, :] + nm[None]).reshape(M * K, -1)
        covs = (S[:, None] + nc[None]).reshape(M * K, *S.shape[1:])
        with np.errstate(divide="ignore"):
            log_prior, log_nw = np.log(prior.weights), np.log(nw)
        obj = cls(log_prior, means, covs, log_nw)
        obj(means[:1])  # fail now, naming the component, if a covariance is not positive definite
        return obj

    def __call__(self, Y: np.ndarray) -> np.ndarray:
        """Log weights (T, M) at measurements Y (T, m)."""
        M, K = self.log_prior.shape[0], self.log_noise_weights.shape[0]
        ll = gaussian_logpdf(Y, self.means, self.covs, "innovation covariance C_i P_i C_i^T + R_i")
        if K == 1:  # Gaussian noise: nothing to sum over (log pi_1 = 0)
            return ll.reshape(-1, M) + self.log_prior
        ll = logsumexp(ll.reshape(-1, M, K) + self.log_noise_weights, axis=2)
        return ll + self.log_prior


@dataclass(frozen=True)
class GSFMap:
    r"""The GSF's own map :math:`T_\mathrm{GSF}(y) = \sum_i \lambda_i(y)\,(x_i + H_i (y - \hat y_i))` (eqs. (Hi), (lamu)).

    Per component of the prior: :math:`\hat y_i = C_i x_i + b_i + \bar m` the
    (linearized) predicted measurement, :math:`S_i = C_i P_i C_i^T + R_i + \bar R`
    its covariance, :math:`H_i = P_i C_i^T S_i^{-1}` the gain and
    :math:`P_i^+ = (I - H_i C_i) P_i (I - H_i C_i)^T + H_i (R_i + \bar R) H_i^T`
    the posterior covariance (Joseph form), with :math:`(\bar m, \bar R)` the
    moments of the optional mixture noise (zero without it).  The weights
    :math:`\lambda_i(y)` are :class:`~wasserstein_est.updates.joint_sampling.GSFLogits` (the exact mixture likelihood of
    the noise).  It is the shrinkage target and the fallback of the fitted W2 maps.
    """

    means: np.ndarray  #: x_i, (M, n)
    gains: np.ndarray  #: H_i, (M, n, m)
    predicted: np.ndarray  #: yhat_i, (M, m)
    post_covs: np.ndarray  #: P_i^+, (M, n, n)
    logits: GSFLogits  #: lambda_i(y) up to normalization

    @classmethod
    def build(cls, prior: GaussianMixture, meas, noise=None, linearization: str = "unscented") -> "GSFMap":
        """The GSF map of ``prior`` under ``meas`` (linearized per component) and ``noise``.

        Raises
        ------
        ValueError
            If an innovation covariance is not positive definite.
        """
        from .kalman import joseph_covariance

        C, R, pred = linearized_prediction(prior, meas, linearization)
        logits = GSFLogits.from_prediction(prior, C, R, pred, noise)  # checks S_i first, naming the component
        if noise is not None:
            pred = pred + noise.mean
            R = R + noise.cov
        S = innovation_covariance(prior.covs, C, R)
        PCt = prior.covs @ np.swapaxes(C, 1, 2)  # (M, n, m)
        gains = np.swapaxes(np.linalg.solve(S, np.swapaxes(PCt, 1, 2)), 1, 2)  # P C^T S^-1 (S symmetric)
        post = joseph_covariance(prior.covs, gains, C, R)
        return cls(prior.means, gains, pred, post, logits)

    def weights(self, Y: np.ndarray) -> np.ndarray:
        """Normalized GSF weights (T, M) at measurements Y (T, m)."""
        return softmax(self.logits(Y))  # the largest logit is finite

    def __call__(self, Y: np.ndarray) -> np.ndarray:
        """The GSF posterior means (T, n) at measurements Y (T, m)."""
        comp = self.means[None] + np.einsum("inm,tim->tin", self.gains, Y[:, None, :] - self.predicted[None])
        return np.einsum("ti,tin->tn", self.weights(Y), comp)

    def covariance(self, Y: np.ndarray) -> np.ndarray:
        r"""The GSF posterior covariances (T, n, n), moment-matched: :math:`\sum_i \lambda_i (P_i^+ + d_i d_i^T)`."""
        W = self.weights(Y)
        comp = self.means[None] + np.einsum("inm,tim->tin", self.gains, Y[:, None, :] - self.predicted[None])
        d = comp - np.einsum("ti,tin->tn", W, comp)[:, None]
        return np.einsum("ti,ink->tnk", W, self.post_covs) + np.einsum("ti,tin,tik->tnk", W, d, d)
