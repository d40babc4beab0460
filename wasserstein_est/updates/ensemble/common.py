r"""What every ensemble update shares: the sensor applied to members, the whitened
innovations, importance weights in the log domain, and the step record.

With :math:`R = L L^T` and :math:`h` the sensor (``C x`` or ``g(x)``), the whitened
innovation of member :math:`j` is :math:`d_j = L^{-1} (y - h(x_j))` and its
log-likelihood :math:`\ell_j = -\tfrac12 \|d_j\|^2 - \tfrac12 \log\det(2\pi R)`.
Importance weights :math:`w_j \propto w_j^- e^{\ell_j}` are formed as
:math:`\log w_j = \log w_j^- + \ell_j - \operatorname{logsumexp}(\cdot)`, so they never
underflow to all zeros (the largest is at least :math:`1/N`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.special import logsumexp

from ..._validation import check_rng
from ...linalg import cholesky_or_raise
from ...models.measurement import LinearMeasurement
from ...models.nonlinear import NonlinearMeasurement
from ...types.ensemble import Ensemble
from ...types.gaussian import LOG_2PI


#: Effective sample size below which (in units of N_eff = 1 + DEGENERATE_TOL) a weight vector is
#: recorded as degenerate: all but round-off of the weight sits on one member.
DEGENERATE_TOL = 1e-9


@dataclass(frozen=True)
class EnsembleStep:
    """The result of an ensemble update (the update protocol's ``.posterior``, ``.log_likelihood``, ``.status``)."""

    posterior: Ensemble  #: the analysis ensemble
    log_likelihood: float  #: log p(y | past): the particle estimate log sum_j w_j N(y; h(x_j), R) (Gaussian for EnKF)
    effective_size: float  #: N_eff = 1 / sum w_j^2 of the importance weights (N for the EnKF)
    status: str  #: "ok", "degenerate" (N_eff ~ 1), or a solver's status
    coupling: np.ndarray | None = None  #: the (N, N) transport plan of an OT update, rows = forecast members
    weights: np.ndarray | None = None  #: the importance weights (N,) the update transported or resampled
    alpha: float | None = None  #: the hybrid's bridging parameter used at this step (chosen per step when adaptive)


def check_pair(prior, meas, y):
    """Validate an ensemble prior, a sensor and a measurement; return y as an array.

    Raises
    ------
    ValueError
        If ``prior`` is not an Ensemble, the sensor's type or state dimension
        does not match, or ``y`` has the wrong shape or is not finite.
    """
    if not isinstance(prior, Ensemble):
        raise ValueError(f"prior must be an Ensemble for an ensemble update; got {type(prior).__name__} "
                         "(the Gaussian updates are update='kalman' and 'gsf')")
    if not isinstance(meas, (LinearMeasurement, NonlinearMeasurement)):
        raise ValueError(f"meas must be a LinearMeasurement or NonlinearMeasurement; got {type(meas).__name__}")
    try:
        meas.check_state_dim(prior.dim)
    except ValueError as exc:
        if prior.size == meas.dim_state:  # (n, N) passed for (N, n)
            raise ValueError(f"{exc}; the ensemble's members are its rows, shape (N, n) = {prior.members.shape}: "
                             "pass the members transposed (members.T)") from None
        raise
    return meas.check_y(y)


def observe(meas, X: np.ndarray) -> np.ndarray:
    """The noise-free predicted measurements h(x_j) of members X (N, n) -> (N, m)."""
    return meas.g(X) if isinstance(meas, NonlinearMeasurement) else X @ meas.C.T


def innovations(meas, y: np.ndarray, HX: np.ndarray) -> np.ndarray:
    """y - h(x_j) for predicted measurements HX (N, m), angles wrapped for a sensor with ``angles``."""
    if isinstance(meas, NonlinearMeasurement) and meas.wraps:
        return meas.residual(y[None, :], HX)
    return y[None, :] - HX


def noise_factor(R: np.ndarray, scale: float = 1.0) -> np.ndarray:
    """Lower Cholesky factor of ``scale * R``; R must be positive definite for an ensemble update."""
    return cholesky_or_raise(scale * R, "R (an ensemble update needs a positive definite R)", indexed=False)


def whiten(L: np.ndarray, D: np.ndarray) -> np.ndarray:
    """Rows of D (N, m) mapped by L^{-1}: the innovations in units of the noise.

    NumPy's LAPACK solve on the small triangular factor: SciPy's ``solve_triangular``
    (its own OpenBLAS) costs ~30 ms a call when its threads contend with other work on the
    machine, against ~35 us here.
    """
    return np.linalg.solve(L, D.T).T


def log_likelihoods(L: np.ndarray, Dw: np.ndarray) -> np.ndarray:
    r"""Per-member :math:`\log \mathcal N(y; h(x_j), L L^T)` from whitened innovations Dw (N, m)."""
    m = Dw.shape[1]
    logdet = 2.0 * np.sum(np.log(np.diag(L)))
    return -0.5 * (np.einsum("ij,ij->i", Dw, Dw) + logdet + m * LOG_2PI)


def bayes_weights(prior: Ensemble, loglik: np.ndarray) -> tuple[np.ndarray, float, str]:
    r"""Posterior weights :math:`w_j \propto w_j^- e^{\ell_j}` in the log domain, with :math:`\log p(y)`.

    Returns
    -------
    weights : ndarray (N,)
        Non-negative, summing to one; never all zero.
    log_evidence : float
        :math:`\log \sum_j w_j^- e^{\ell_j}`.
    status : str
        ``"degenerate"`` when all but round-off of the weight sits on one
        member, else ``"ok"``.
    """
    with np.errstate(divide="ignore"):
        logw = np.log(prior.weights) + loglik
    log_evidence = float(logsumexp(logw))
    if not np.isfinite(log_evidence):
        raise ValueError("the measurement has zero likelihood under every member (log-likelihoods are not finite)")
    w = np.exp(logw - log_evidence)
    w /= w.sum()
    status = "degenerate" if 1.0 / (w @ w) < 1.0 + DEGENERATE_TOL else "ok"
    return w, log_evidence, status


def check_positive(value, name: str, *, allow_zero: bool = False) -> float:
    """A finite positive (or non-negative) float, else a ValueError naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name} must be a number; got {type(value).__name__}")
    v = float(value)
    if not np.isfinite(v) or v < 0 or (v == 0 and not allow_zero):
        raise ValueError(f"{name} must be {'non-negative' if allow_zero else 'positive'} and finite; got {value!r}")
    return v


def generator(rng) -> np.random.Generator:
    """``rng`` as a Generator (an int seeds a new one: pass a Generator to keep one stream across steps)."""
    return check_rng(rng)


def inflate(X: np.ndarray, inflation: float) -> np.ndarray:
    r"""Multiplicative inflation of the anomalies about the (unweighted) mean: :math:`\bar x + \gamma (x_j - \bar x)`."""
    if inflation == 1.0:
        return X
    mu = X.mean(axis=0)
    return mu + inflation * (X - mu)


def mean_preserving_rotation(N: int, gen: np.random.Generator) -> np.ndarray:
    r"""A random orthogonal N x N matrix :math:`\Omega` with :math:`\Omega \mathbf 1 = \mathbf 1` (Sakov-Bocquet's
    ``genOG_1``): it mixes the anomalies without moving the mean or the covariance."""
    from scipy.stats import ortho_group

    ones = np.full((N, 1), 1.0 / np.sqrt(N))
    V, _ = np.linalg.qr(np.hstack([ones, gen.standard_normal((N, N - 1))]))
    V[:, 0] = ones[:, 0]  # QR may flip the first column's sign
    Q = ortho_group.rvs(N - 1, random_state=gen) if N > 2 else np.eye(1) * np.sign(gen.standard_normal())
    B = np.eye(N)
    B[1:, 1:] = Q
    return V @ B @ V.T
