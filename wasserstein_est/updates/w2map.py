r"""The W2-to-Dirac objective taken at the level of the map: a measurement update fitted to joint samples.

The paper's problem (aopt) minimizes :math:`W_2^2(p_{e^+}, \delta_0)` over maps
:math:`T`.  Taken over the estimator's true error :math:`e^+ = T(y) - x`, with
:math:`(x, y)` drawn from the prior and the sensor model, this is

.. math:: W_2^2(p_{e^+}, \delta_0) = \mathbb E\,\|x - T(y)\|^2
    \approx \frac1N \sum_{j=1}^N \|x_j - T(y_j)\|^2,

whose minimizer over all maps is :math:`\mathbb E[x \mid y]`.  For a mixture
prior and a linear Gaussian sensor that is exactly the GSF (eqs. (Hi), (lamu));
for a nonlinear sensor or non-Gaussian noise the GSF is an approximation and a
map fitted to this objective can do better.  The map classes:

``"affine"``
    :math:`T(y) = a + B y`, the linear MMSE estimator (Theorem 1 in its
    joint-distribution form; on a linear Gaussian model, the Kalman update).
``"gsf"`` (default)
    :math:`T(y) = \sum_i w_i(y)\,(a_i + B_i y)` with :math:`w_i(y)` the GSF's
    weights from the (linearized) component likelihoods.  The GSF's own map,
    :math:`a_i = x_i - H_i (C_i x_i + b_i)`, :math:`B_i = H_i`, is in the
    class, so the fit can only improve on it (up to sampling error).  For
    fixed weights the fit is linear least squares, solved by
    ``scipy.linalg.lstsq`` on whitened features (its cvxpy statement is
    :func:`~wasserstein_est.programs.w2map_programs.gsf_class_program`).
``"joint"``
    also fits the weights, :math:`w_i(y) = \mathrm{softmax}_i(\log\lambda_i +
    d_i^T y + y^T Q_i y)`, jointly with :math:`(a_i, B_i)`: the non-convex
    problem over gains and weights that the nGSF's (costmod) meant to pose,
    now over the true error; CasADi/Ipopt, warm-started from the GSF-class
    fit (for a Gaussian linearized likelihood the GSF's log weights are
    exactly quadratic in :math:`y`).  See
    :mod:`~wasserstein_est.programs.w2map_programs`.

Units: the fit works in centred coordinates with :math:`x` divided by one
scalar (the RMS prior spread) and each :math:`y_k` by its own spread, and
unscales after; the classes are invariant to these changes, so the fitted map
does not depend on units.

Fits that generalize
--------------------
The "gsf" and "affine" classes are fitted as ridge regressions **toward the
GSF's own map** (:class:`~wasserstein_est.updates.joint_sampling.GSFMap`; for
"affine", the linearized Kalman map of the moment-matched prior), in the
scaled coordinates below and with the per-component features centred at the
predicted measurements :math:`\hat y_i`:

.. math:: \min_\Theta \frac1N \sum_j \|x_j - \Theta^T\phi(y_j)\|^2
    + \rho\,\|\Theta - \Theta_\mathrm{GSF}\|_F^2, \qquad
    \phi(y) = [w_i(y)\,u(y - \hat y_i)]_i,

with :math:`u(d) = [1, d]` (``degree=1``) or :math:`[1, d, d_k d_l]`
(``degree=2``, a quadratic-in-y correction per component).  A component the
data barely see keeps the GSF's gain; :math:`\rho = \infty` is the GSF map.
``ridge="cv"`` (default) chooses :math:`\rho` from :data:`~wasserstein_est.updates.w2map.RIDGES` by
:data:`N_FOLDS`-fold cross-validation; the cross-validated MSE at the chosen
:math:`\rho` is reported as ``generalization_mse`` (out-of-fold predictions,
each fold's own support and fallback).

Sample size (``n_samples=None``): start at :func:`~wasserstein_est.updates.w2map.default_n_samples` and grow
(a learning curve) while the estimated sampling excess, the cross-validated
optimism :math:`(\mathrm{MSE}_\mathrm{cv} - \mathrm{MSE}_\mathrm{train})/(1 + K/(K-1))`
(for least squares with :math:`p` coefficients the training MSE is low by
:math:`p/N` and a fold fit high by :math:`p/(N(K-1)/K)` of the noise), exceeds
:data:`EXCESS_TOL` of the cross-validated MSE, up to :data:`~wasserstein_est.updates.w2map.MAX_GROWTH` times
the default.  Least squares over-fits by :math:`\approx p/N`; the default
``N = 200 p`` keeps that at 0.5 %, ten times below the GSF-to-Bayes gaps this
estimator is built to close (7.5 % on the cubic Duffing case).

Outside the training support of :math:`y` (any coordinate beyond the
training draws' range) the map does not extrapolate: it returns the GSF
update there (:meth:`W2Map.outside_support`; counted in the results).

A posterior that depends on y
-----------------------------
The conditional covariance map :math:`\Sigma(y)` is the local covariance of the
out-of-fold residuals :math:`r_j = x_j - T(y_j)` of the :math:`k` training
draws nearest to :math:`y` (scaled coordinates; :math:`k = \max(30, \lceil\sqrt N\rceil)`),

.. math:: \Sigma(y) = \frac1k \sum_{j \in \mathcal N_k(y)} r_j r_j^T,
    \quad \text{then } \Sigma \leftarrow L\,\max(\Lambda, c)\,L^T,

its eigenvalues relative to the GSF's moment-matched posterior covariance
:math:`L L^T = P_\mathrm{GSF}(y)` floored at ``cov_floor`` :math:`c`; outside
the support, :math:`P_\mathrm{GSF}(y)`.  (The per-component form
:math:`\sum_i w_i(y) S_i`, :math:`S_i` the :math:`w_i`-weighted residual
covariance, was measured first: on the cubic Duffing case its position
standard deviation is 6.3 times the quadrature posterior's at :math:`y = 3`
and 12 times at :math:`y = 8`, as constant over a component as the GSF's own
covariance; the local form is within 30 % there.)  :func:`w2map_update`
transports draws by

.. math:: x_j^+ = T(y^*) + L(y^*)\,\mathrm{clip}\big(L(y_j)^{-1} r_j\big),
    \qquad L L^T = \Sigma,

with the whitened residual's norm clipped at :func:`~wasserstein_est.updates.w2map.clip_norm` (the
:math:`1 - 10^{-4}` quantile of a :math:`\chi_n` variable); the transported
draws are the posterior's particles (no mixture is refitted to them).
"""


from __future__ import annotations

import warnings
from dataclasses import dataclass, field, replace

import numpy as np
import scipy.linalg
from scipy.special import gammaincinv

from .._validation import check_array, check_rng
from ..types.gaussian import Gaussian, GaussianMixture
from ..errors import W2MapFallbackWarning
from .w2map_features import map_features, quadratic_features, quadratic_size, softmax
from .joint_sampling import (GSFMap, as_mixture, check_sensor, draw_joint, predict_measurement,
                             simulate_measurements)

MAP_CLASSES = ("gsf", "affine", "joint")
SOLVERS = ("lstsq", "cvxpy")
#: Samples per fitted coefficient of the default N (see the module docstring).
SAMPLES_PER_COEFFICIENT = 200
MIN_SAMPLES = 1000
#: Candidate ridges of ``ridge="cv"`` (scaled coordinates); ``inf`` is the GSF map itself.
RIDGES = (1e-6, 1e-5, 1e-4, 1e-3, 1e-2, 1e-1, 1.0, 10.0, np.inf)
#: Folds of the cross-validation.
N_FOLDS = 5
#: The learning curve stops when the estimated sampling excess is below this fraction of the MSE.
EXCESS_TOL = 0.01
#: The learning curve's cap: at most this many times :func:`~wasserstein_est.updates.w2map.default_n_samples`.
MAX_GROWTH = 8
#: Default eigenvalue floor of the conditional covariance relative to the GSF's posterior covariance.
COV_FLOOR = 1e-3
#: Fewest neighbours of the local residual covariance (k = max(MIN_NEIGHBOURS, ceil(sqrt(N)))).
MIN_NEIGHBOURS = 30
#: Tail probability of the whitened-residual clip (see :func:`~wasserstein_est.updates.w2map.clip_norm`).
CLIP_TAIL = 1e-4


def feature_size(m: int, degree: int) -> int:
    """Length of the per-component feature vector u(d): 1 + m (degree 1) or 1 + m + m(m+1)/2 (degree 2)."""
    return 1 + m if degree == 1 else quadratic_size(m)


def n_coefficients(map_class: str, M: int, m: int, degree: int = 1) -> int:
    r"""Fitted coefficients per state coordinate: gains :math:`K\,|u|`, plus :math:`M(1+m+m(m+1)/2)` weights for "joint"."""
    K = 1 if map_class == "affine" else M
    p = K * feature_size(m, degree)
    if map_class == "joint":
        p += M * quadratic_size(m)
    return p


def default_n_samples(map_class: str, M: int, m: int, degree: int = 1) -> int:
    """``max(MIN_SAMPLES, SAMPLES_PER_COEFFICIENT * n_coefficients)``, the documented default N."""
    return max(MIN_SAMPLES, SAMPLES_PER_COEFFICIENT * n_coefficients(map_class, M, m, degree))


def clip_norm(n: int) -> float:
    r"""Norm at which whitened residuals are clipped: :math:`\sqrt{F^{-1}_{\chi^2_n}(1 - 10^{-4})}` (4.29 for n = 2)."""
    return float(np.sqrt(2.0 * gammaincinv(0.5 * n, 1.0 - CLIP_TAIL)))  # chi2.ppf(q, n) = 2 P^-1(n/2, q)


@dataclass(frozen=True)
class _Scaling:
    """x = xc + xs * x_s (one scalar xs), y = yc + ys * y_s (per coordinate)."""

    xc: np.ndarray
    xs: float
    yc: np.ndarray
    ys: np.ndarray

    @classmethod
    def of(cls, X: np.ndarray, Y: np.ndarray) -> "_Scaling":
        xs = float(np.sqrt(np.mean(np.var(X, axis=0))))
        ys = np.std(Y, axis=0)
        ys = np.where(ys > 0, ys, 1.0)
        return cls(X.mean(axis=0), xs if xs > 0 else 1.0, Y.mean(axis=0), ys)

    def y(self, Y):
        return (Y - self.yc) / self.ys

    def x(self, X):
        return (X - self.xc) / self.xs


@dataclass(frozen=True)
class _QuadraticLogits:
    """Logits Q(y_s) @ W of the "joint" class, W (1 + m + m(m+1)/2, M)."""

    W: np.ndarray
    scaling: _Scaling

    def __call__(self, Y):
        return quadratic_features(self.scaling.y(Y)) @ self.W


@dataclass(frozen=True)
class W2Map:
    r"""A fitted map :math:`T(y) = \sum_i w_i(y)\,\Theta_i^T u(y - \hat y_i)`, evaluable at any ``y``.

    ``T(y)`` for y (m,) gives (n,); for a batch (T, m), (T, n).  Outside the
    training support of y it returns the GSF update (:meth:`outside_support`).
    Made by :func:`fit_w2_map`; the attributes below are its fields.
    """

    map_class: str  #: "gsf", "affine" or "joint"
    coef: np.ndarray  #: Theta_i in scaled coordinates, ``(K, |u|, n)``
    centres: np.ndarray  #: scaled centres c_i of the features, (K, m) (zero for "joint")
    degree: int  #: 1 or 2, the degree of u
    scaling: _Scaling = field(repr=False)  #: the fit's coordinates
    gsf: GSFMap = field(repr=False)  #: the GSF map: the fallback outside the support
    support: tuple = field(repr=False)  #: (low, high), each (m,): the training draws' range of y
    residuals: "LocalCovariance" = field(repr=False)  #: the conditional covariance map's residuals
    train_mse: float  #: (1/N) sum ||x_j - T(y_j)||^2 over the training samples
    generalization_mse: float | None  #: K-fold cross-validated MSE at the chosen ridge (None for "joint")
    holdout_mse: float | None  #: the MSE over the held-out samples; None when holdout = 0
    status: str  #: "lstsq" / "cvxpy: optimal" / Ipopt's return status / "fallback to gsf class: ..."
    n_train: int  #: training draws
    n_holdout: int  #: held-out draws
    ridge: float  #: the ridge the map was fitted with (inf: the GSF map)
    cv_fallback_fraction: float = 0.0  #: out-of-fold draws outside their fold's support (GSF used)
    fallback: bool = False  #: "joint" only: Ipopt failed and the GSF-class fit was returned
    iterations: int = 0  #: "joint" only: Ipopt iterations
    warm_start_objective: float | None = None  #: "joint" only: training objective (state units squared) at the warm start
    objective: float | None = None  #: "joint" only: training objective at the returned map
    logits: object = field(default=None, repr=False)  #: y (T, m) -> unnormalized log weights (T, K)

    def weights(self, y) -> np.ndarray:
        """Weights :math:`w_i(y)`, (T, K) for y (T, m) (K = 1 for "affine")."""
        Y, _ = self._points(y)
        return self._weights(Y)

    def _weights(self, Y):
        if self.logits is None:
            return np.ones((Y.shape[0], 1))
        return softmax(self.logits(Y))

    def _points(self, y):
        m = self.centres.shape[1]
        Y = check_array(y, "y")
        single = Y.ndim <= 1
        if Y.ndim == 0 and m == 1:
            Y = Y.reshape(1)
        Y = np.atleast_2d(Y)
        if Y.ndim != 2 or Y.shape[1] != m:
            raise ValueError(f"y must have shape ({m},) or (T, {m}); got {np.shape(y)}")
        return Y, single

    def _fitted(self, Y):
        Phi = map_features(self._weights(Y), self.scaling.y(Y), self.centres, self.degree)
        return self.scaling.xc + self.scaling.xs * (Phi @ self.coef.reshape(Phi.shape[1], -1))

    def _outside(self, Y):
        low, high = self.support
        return np.any((Y < low) | (Y > high), axis=1)

    def _evaluate(self, Y):
        out = self._outside(Y)
        T = self._fitted(Y)
        if np.any(out):
            T[out] = self.gsf(Y[out])
        return T

    def __call__(self, y) -> np.ndarray:
        Y, single = self._points(y)
        out = self._evaluate(Y)
        return out[0] if single else out

    def outside_support(self, y) -> np.ndarray:
        """(T,) bool: y outside the training draws' range in some coordinate (there T is the GSF update)."""
        return self._outside(self._points(y)[0])

    def covariance(self, y) -> np.ndarray:
        r"""The conditional covariance map :math:`\Sigma(y)` (module docstring), (n, n) or (T, n, n).

        Outside the support, the GSF's moment-matched posterior covariance.
        """
        Y, single = self._points(y)
        P = self.gsf.covariance(Y)
        S = self.residuals(self.scaling.y(Y), P)
        out = self._outside(Y)
        S[out] = P[out]
        return S[0] if single else S

    def mse(self, X, Y) -> float:
        r""":math:`\frac1N\sum_j \|x_j - T(y_j)\|^2` over samples X (N, n), Y (N, m)."""
        return float(np.mean(np.sum((X - self._evaluate(Y)) ** 2, axis=1)))

    @property
    def gains(self) -> np.ndarray:
        """B_i (K, n, m) of the degree-1 form T(y) = sum_i w_i(y) (a_i + B_i y)."""
        self._check_affine_parts()
        sc = self.scaling
        return sc.xs * np.swapaxes(self.coef[:, 1:, :], 1, 2) / sc.ys

    @property
    def offsets(self) -> np.ndarray:
        """a_i (K, n) of the degree-1 form T(y) = sum_i w_i(y) (a_i + B_i y)."""
        self._check_affine_parts()
        sc, B = self.scaling, self.gains
        th0, th1 = self.coef[:, 0, :], self.coef[:, 1:, :]
        return sc.xc + sc.xs * (th0 - np.einsum("kmn,km->kn", th1, self.centres)) - B @ sc.yc

    def _check_affine_parts(self):
        if self.degree != 1:
            raise ValueError("a degree-2 map has no offsets/gains form; read .coef (scaled coordinates)")


def lstsq_fit(Phi: np.ndarray, Xs: np.ndarray, ridge: float, target: np.ndarray | None = None) -> np.ndarray:
    r"""Coefficients :math:`\Theta` minimizing :math:`\frac1N\|\Phi\Theta - X\|_F^2 + \rho\|\Theta - \Theta_0\|_F^2`.

    Solved for :math:`\Theta - \Theta_0` by ``scipy.linalg.lstsq`` with the
    columns of :math:`\Phi` scaled to unit RMS (an all-zero column keeps
    :math:`\Theta_0`); :math:`\rho = \infty` returns :math:`\Theta_0`
    (``target``, default zero).
    """
    N, p = Phi.shape
    target = np.zeros((p, Xs.shape[1])) if target is None else target
    if np.isinf(ridge):
        return target.copy()
    norm = np.sqrt(np.mean(Phi**2, axis=0))
    norm = np.where(norm > 0, norm, 1.0)
    A, B = Phi / norm, Xs - Phi @ target
    if ridge > 0:
        A = np.vstack([A, np.sqrt(N * ridge) * np.diag(1.0 / norm)])
        B = np.vstack([B, np.zeros((p, Xs.shape[1]))])
    coef = scipy.linalg.lstsq(A, B, lapack_driver="gelsd")[0]
    return target + coef / norm[:, None]


@dataclass(frozen=True)
class _Problem:
    """The regression of one fit in scaled coordinates (see :func:`cross_validate`)."""

    Phi: np.ndarray  #: features (N, p)
    Xs: np.ndarray  #: scaled states (N, n)
    target: np.ndarray  #: Theta_GSF (p, n)
    fallback: np.ndarray  #: the GSF update at each draw, scaled (N, n)
    Y: np.ndarray  #: measurements (N, m), for the folds' supports


@dataclass(frozen=True)
class CrossValidation:
    """Outcome of :func:`cross_validate` (scaled coordinates)."""

    ridge: float  #: the chosen ridge
    mse: float  #: its cross-validated MSE (scaled units)
    residuals: np.ndarray  #: out-of-fold residuals x_j - T_{-k}(y_j) at the chosen ridge (N, n)
    fallback_fraction: float  #: out-of-fold draws outside their fold's training support
    path: dict  #: ridge -> cross-validated MSE


def _fold_solutions(G: np.ndarray, b: np.ndarray, ridges) -> list:
    """(G + rho I)^-1 b for each rho (inf -> 0), from one eigendecomposition of the symmetric G."""
    lam, V = np.linalg.eigh(G)
    lam = np.maximum(lam, 0.0)
    Vb = V.T @ b
    tiny = lam <= lam.max() * G.shape[0] * np.finfo(float).eps  # rho = 0: the pseudo-inverse (min-norm Delta)
    out = []
    for r in ridges:
        if np.isinf(r):
            out.append(np.zeros_like(b))
            continue
        inv = np.divide(1.0, lam + r, out=np.zeros_like(lam), where=~tiny | (r > 0))
        out.append(V @ (Vb * inv[:, None]))
    return out


def cross_validate(prob: _Problem, ridges=RIDGES, n_folds: int = N_FOLDS) -> CrossValidation:
    r"""K-fold cross-validation of the ridge toward :math:`\Theta_\mathrm{GSF}` (module docstring).

    The folds are consecutive blocks of the (i.i.d.) draws.  Each fold's fit
    solves the normal equations :math:`(\Phi^T\Phi/N + \rho I)\Delta = \Phi^T(X - \Phi\Theta_0)/N`
    for every :math:`\rho` from one eigendecomposition; its out-of-fold points
    outside the fold's training range of y get the GSF update, as the fitted map does.
    """
    Phi, Xs = prob.Phi, prob.Xs
    N = Phi.shape[0]
    R0 = Xs - Phi @ prob.target
    G_all, b_all = Phi.T @ Phi, Phi.T @ R0
    folds = np.array_split(np.arange(N), n_folds)
    lows = np.array([prob.Y[f].min(axis=0) for f in folds])
    highs = np.array([prob.Y[f].max(axis=0) for f in folds])
    pred = np.empty((len(ridges), *Xs.shape))
    n_out = 0
    for k, te in enumerate(folds):
        others = np.arange(n_folds) != k
        G = (G_all - Phi[te].T @ Phi[te]) / (N - te.size)
        b = (b_all - Phi[te].T @ R0[te]) / (N - te.size)
        out = np.any((prob.Y[te] < lows[others].min(axis=0)) | (prob.Y[te] > highs[others].max(axis=0)), axis=1)
        n_out += int(out.sum())
        for l, delta in enumerate(_fold_solutions(G, b, ridges)):
            p = Phi[te] @ (prob.target + delta)
            p[out] = prob.fallback[te][out]
            pred[l, te] = p
    mses = np.mean(np.sum((Xs[None] - pred) ** 2, axis=2), axis=1)
    best = int(np.argmin(mses))
    return CrossValidation(float(ridges[best]), float(mses[best]), Xs - pred[best], n_out / N,
                           {float(r): float(v) for r, v in zip(ridges, mses)})


def _check_options(map_class, n_samples, holdout, ridge, solver, degree, M, m):
    if map_class not in MAP_CLASSES:
        raise ValueError(f"map_class must be one of {', '.join(MAP_CLASSES)}; got {map_class!r}")
    if solver not in SOLVERS:
        raise ValueError(f"solver must be one of {', '.join(SOLVERS)}; got {solver!r}")
    if solver == "cvxpy" and map_class == "joint":
        raise ValueError("solver='cvxpy' fits the convex classes 'gsf' and 'affine' only; map_class='joint' uses Ipopt")
    if isinstance(degree, bool) or degree not in (1, 2):
        raise ValueError(f"degree must be 1 or 2; got {degree!r}")
    if map_class == "joint" and degree != 1:
        raise ValueError("map_class='joint' fits degree-1 gains only; pass degree=1")
    if isinstance(holdout, bool) or not isinstance(holdout, (int, float)) or not 0 <= holdout < 1:
        raise ValueError(f"holdout must be a fraction in [0, 1); got {holdout!r}")
    if not (isinstance(ridge, str) and ridge == "cv") and (
            isinstance(ridge, bool) or not isinstance(ridge, (int, float)) or np.isnan(ridge) or ridge < 0):
        raise ValueError(f"ridge must be 'cv' or a number >= 0 (inf: the GSF map); got {ridge!r}")
    if solver == "cvxpy" and not (isinstance(ridge, str) or np.isfinite(ridge)):
        raise ValueError("solver='cvxpy' needs a finite ridge; ridge=inf is the GSF map (use solver='lstsq')")
    p = n_coefficients(map_class, M, m, degree)
    if n_samples is None:
        return default_n_samples(map_class, M, m, degree)
    if isinstance(n_samples, bool) or not isinstance(n_samples, (int, np.integer)):
        raise ValueError(f"n_samples must be None or a positive integer; got {n_samples!r}")
    n_train = int(n_samples) - int(round(holdout * n_samples))
    if n_train < max(2 * p, 2 * N_FOLDS):
        raise ValueError(
            f"n_samples = {n_samples} leaves {n_train} training samples for {p} coefficients per state "
            f"coordinate; pass at least {int(np.ceil(2 * p / (1 - holdout)))} "
            f"(default: {default_n_samples(map_class, M, m, degree)})"
        )
    return int(n_samples)


def _moment_matched(prior: GaussianMixture) -> GaussianMixture:
    return GaussianMixture._trusted(np.ones(1), prior.mean[None], prior.cov[None])


def _target(gsf: GSFMap, sc: _Scaling):
    """The GSF map's coefficients Theta_GSF (K, 1 + m, n) and centres c_i (K, m) in scaled coordinates."""
    centres = sc.y(gsf.predicted)
    th0 = sc.x(gsf.means)[:, None, :]
    th1 = np.swapaxes(gsf.gains * sc.ys, 1, 2) / sc.xs  # (K, m, n)
    return np.concatenate([th0, th1], axis=1), centres


def _pad_degree(theta: np.ndarray, m: int, degree: int) -> np.ndarray:
    """Degree-1 coefficients (K, 1 + m, n) padded with zero quadratic terms to (K, |u|, n)."""
    extra = feature_size(m, degree) - (1 + m)
    return np.concatenate([theta, np.zeros((theta.shape[0], extra, theta.shape[2]))], axis=1)


@dataclass(frozen=True)
class LocalCovariance:
    r"""Local residual covariance :math:`\Sigma(y)`: the mean of :math:`r_j r_j^T` over the k nearest y_j (module docstring).

    The k nearest in the scaled Euclidean metric (``scipy.spatial.cKDTree``).
    (A window of k consecutive sorted y_j around y's rank, tried for m = 1, was
    5 times too wide at y = 8 on the cubic case: the window reaches into the sparse tail.)
    """

    tree: object  #: scipy.spatial.cKDTree of the scaled training measurements
    outer: np.ndarray  #: r_j r_j^T, (N, n, n)
    k: int  #: neighbours
    floor: float  #: eigenvalue floor relative to the GSF covariance

    @classmethod
    def build(cls, Ys: np.ndarray, Rr: np.ndarray, floor: float) -> "LocalCovariance":
        """From scaled measurements Ys (N, m) and residuals Rr (N, n)."""
        from scipy.spatial import cKDTree

        k = min(Ys.shape[0], max(MIN_NEIGHBOURS, int(np.ceil(np.sqrt(Ys.shape[0])))))
        return cls(cKDTree(Ys), np.einsum("jn,jl->jnl", Rr, Rr), k, float(floor))

    def __call__(self, Ys: np.ndarray, P: np.ndarray) -> np.ndarray:
        """Sigma at scaled measurements Ys (T, m), floored against the GSF covariances P (T, n, n)."""
        _, idx = self.tree.query(Ys, k=self.k)
        idx = np.asarray(idx).reshape(Ys.shape[0], self.k)
        return floor_relative(np.mean(self.outer[idx], axis=1), P, self.floor)


def floor_relative(S: np.ndarray, P: np.ndarray, floor: float) -> np.ndarray:
    r""":math:`L\,\max(\Lambda, c)\,L^T` with :math:`L^{-1} S L^{-T} = V\Lambda V^T`, :math:`L L^T = P` (batched (T, n, n))."""
    L = np.linalg.cholesky(P)
    A = np.linalg.solve(L, np.swapaxes(np.linalg.solve(L, S), 1, 2))  # L^-1 S L^-T
    lam, V = np.linalg.eigh(0.5 * (A + np.swapaxes(A, 1, 2)))
    A = np.einsum("tnl,tl,tml->tnm", V, np.maximum(lam, floor), V)
    return L @ A @ np.swapaxes(L, 1, 2)


def fit_w2_map(
    prior,
    meas,
    *,
    map_class: str = "gsf",
    n_samples: int | None = None,
    ridge="cv",
    degree: int = 1,
    holdout: float = 0.0,
    noise: GaussianMixture | None = None,
    rng=None,
    linearization: str = "unscented",
    solver: str = "lstsq",
    samples: tuple[np.ndarray, np.ndarray] | None = None,
    cov_floor: float = COV_FLOOR,
) -> W2Map:
    r"""Fit the map minimizing the empirical W2-to-Dirac objective (aopt) over a map class.

    .. math:: \min_{T \in \mathcal T} \frac{1}{N_\text{train}} \sum_j \|x_j - T(y_j)\|^2
        + \rho\,\|\Theta - \Theta_\mathrm{GSF}\|_F^2,

    with :math:`(x_j, y_j)` joint draws (:func:`~wasserstein_est.sample_joint`)
    and :math:`\Theta` the coefficients in scaled coordinates (module docstring:
    the ridge and N from the data, the GSF fallback outside the support, the
    conditional covariance map).

    Parameters
    ----------
    prior : Gaussian or GaussianMixture
        The belief, M components of dimension n.
    meas : LinearMeasurement or NonlinearMeasurement
    map_class : {"gsf", "affine", "joint"}
        See the module docstring.
    n_samples : int, optional
        Joint draws N (training plus held out); default: the learning curve
        from :func:`~wasserstein_est.updates.w2map.default_n_samples` up to :data:`~wasserstein_est.updates.w2map.MAX_GROWTH` times it.
    ridge : "cv" or float
        :math:`\rho \ge 0`, the pull toward the GSF map (``inf``: the GSF map);
        ``"cv"`` (default) picks it from :data:`~wasserstein_est.updates.w2map.RIDGES` by K-fold cross-validation.
        For "joint", the Ipopt phase penalizes :math:`\rho\|\Theta\|^2` (0 under "cv").
    degree : {1, 2}
        Degree of the per-component features in :math:`y - \hat y_i` ("gsf", "affine").
    holdout : float
        Fraction of the draws held out to report ``holdout_mse`` (default 0:
        the cross-validated ``generalization_mse`` is the estimate).
    noise : GaussianMixture, optional
        Additive Gaussian-mixture measurement noise of dimension m, on top of ``meas.R``.
    rng : None, int or numpy.random.Generator
    linearization : {"unscented", "first-order"}
        How a nonlinear sensor is linearized for the GSF weights and map.
    solver : {"lstsq", "cvxpy"}
        For "gsf"/"affine": ``scipy.linalg.lstsq`` (default) or the cvxpy
        program solved by Clarabel (the teaching form, slower).
    samples : (X, Y), optional
        Use these joint draws (N, n), (N, m) instead of drawing; ``n_samples``
        and ``rng`` are then ignored.
    cov_floor : float
        Eigenvalue floor of :math:`\Sigma(y)` relative to the GSF's posterior
        covariance (module docstring), in (0, 1].

    Returns
    -------
    W2Map

    Raises
    ------
    ValueError
        On an unknown ``map_class``/``solver``, ``n_samples`` too small for
        the class's coefficients, ``holdout`` outside [0, 1), a negative
        ``ridge``, a bad ``degree``/``cov_floor``, or mismatched prior/sensor/noise.

    Warns
    -----
    W2MapFallbackWarning
        "joint" only: Ipopt failed; the GSF-class fit is returned with
        ``fallback=True`` and the status recorded.

    Examples
    --------
    On a linear Gaussian model the affine map is the Kalman update, so its gain
    is the Kalman gain up to sampling error:

    >>> import numpy as np
    >>> import wasserstein_est as we
    >>> prior = we.Gaussian([0.0, 1.0], [[2.0, 0.5], [0.5, 1.0]])
    >>> meas = we.LinearMeasurement([[1.0, 0.0]], [[0.5]])
    >>> fit = we.fit_w2_map(prior, meas, map_class="affine", n_samples=20000, rng=0)
    >>> bool(np.allclose(fit.gains[0], we.kalman_gain(prior, meas), atol=0.03))
    True
    >>> fit(np.array([[0.3], [1.0]])).shape   # T(y) at a batch of measurements
    (2, 2)
    """
    fit, _ = _fit(prior, meas, map_class=map_class, n_samples=n_samples, ridge=ridge, degree=degree,
                  holdout=holdout, noise=noise, gen=None if samples is not None else check_rng(rng),
                  linearization=linearization, solver=solver, samples=samples, cov_floor=cov_floor)
    return fit


def _check_floor(cov_floor):
    if isinstance(cov_floor, bool) or not isinstance(cov_floor, (int, float)) or not 0 < cov_floor <= 1:
        raise ValueError(f"cov_floor must be a number in (0, 1]; got {cov_floor!r}")


def _fit(prior, meas, *, map_class, n_samples, ridge, degree, holdout, noise, gen, linearization, solver, samples,
         cov_floor):
    """:func:`fit_w2_map`, also returning the training draws (X, Y)."""
    prior = as_mixture(prior)
    noise = check_sensor(prior, meas, noise)
    _check_floor(cov_floor)
    M, n, m = prior.n_components, prior.dim, meas.dim_meas
    if samples is None:
        N = _check_options(map_class, n_samples, holdout, ridge, solver, degree, M, m)
        X, Y, _ = draw_joint(prior, meas, N, noise, gen)
    else:
        if not isinstance(samples, (tuple, list)) or len(samples) != 2:
            raise ValueError(f"samples must be a pair (X, Y) of arrays (N, {n}) and (N, {m}); got "
                             f"{type(samples).__name__}" + (f" of length {len(samples)}" if hasattr(samples, '__len__')
                                                            else ""))
        X = check_array(samples[0], "samples[0]", shape=(None, n))
        Y = check_array(samples[1], "samples[1]", shape=(X.shape[0], m))
        N = _check_options(map_class, X.shape[0], holdout, ridge, solver, degree, M, m)
    n_hold = int(round(holdout * N))
    Xt, Yt, Xh, Yh = X[: N - n_hold], Y[: N - n_hold], X[N - n_hold :], Y[N - n_hold :]
    gsf = GSFMap.build(prior, meas, noise, linearization)
    target = GSFMap.build(_moment_matched(prior), meas, noise, linearization) if map_class == "affine" else gsf
    cap = MAX_GROWTH * default_n_samples(map_class, M, m, degree)
    while True:
        sc = _Scaling.of(Xt, Yt)
        W = np.ones((Yt.shape[0], 1)) if map_class == "affine" else gsf.weights(Yt)
        theta0, centres = _target(target, sc)
        theta0 = _pad_degree(theta0, m, degree)
        Phi = map_features(W, sc.y(Yt), centres, degree)
        prob = _Problem(Phi, sc.x(Xt), theta0.reshape(Phi.shape[1], n), sc.x(gsf(Yt)), Yt)
        cv = cross_validate(prob, RIDGES if ridge == "cv" else (float(ridge),))
        coef = _solve(prob, cv.ridge, solver)
        train = float(np.mean(np.sum((prob.Xs - Phi @ coef) ** 2, axis=1)))
        excess = (cv.mse - train) / (1.0 + N_FOLDS / (N_FOLDS - 1))
        if samples is not None or n_samples is not None or excess <= EXCESS_TOL * cv.mse or Xt.shape[0] >= cap:
            break
        need = np.ceil(Xt.shape[0] * excess / (EXCESS_TOL * cv.mse)) if EXCESS_TOL > 0 else cap  # excess ~ 1/N
        grow = int(min(cap, max(2 * Xt.shape[0], need)))
        Xn, Yn, _ = draw_joint(prior, meas, grow - Xt.shape[0], noise, gen)
        Xt, Yt = np.vstack([Xt, Xn]), np.vstack([Yt, Yn])
    status = "lstsq"
    if solver == "cvxpy":
        status = "cvxpy: optimal"  # _solve raised otherwise
    K = W.shape[1]
    Rr = cv.residuals * sc.xs
    logits = None if map_class == "affine" else gsf.logits
    common = dict(scaling=sc, gsf=gsf, support=(Yt.min(axis=0), Yt.max(axis=0)), n_train=Xt.shape[0],
                  n_holdout=n_hold, cv_fallback_fraction=cv.fallback_fraction)
    fit = W2Map(map_class, coef.reshape(K, -1, n), centres, degree, residuals=LocalCovariance.build(sc.y(Yt), Rr, cov_floor),
                train_mse=0.0, generalization_mse=cv.mse * sc.xs**2, holdout_mse=None, status=status,
                ridge=cv.ridge, logits=logits, **common)
    if map_class == "joint":
        fit = _fit_joint(fit, Xt, Yt, sc, W, gsf, 0.0 if ridge == "cv" else float(ridge), cov_floor)
    return _with_mse(fit, Xt, Yt, Xh, Yh), (Xt, Yt)


def _solve(prob: _Problem, ridge: float, solver: str) -> np.ndarray:
    """The coefficients (p, n) at ``ridge`` by lstsq or the cvxpy program."""
    if solver == "cvxpy":
        from ..programs.w2map_programs import gsf_class_program

        delta, _ = gsf_class_program(prob.Phi, prob.Xs - prob.Phi @ prob.target, ridge)
        return prob.target + delta
    return lstsq_fit(prob.Phi, prob.Xs, ridge, prob.target)


def _uncentred(coef: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """Degree-1 coefficients (K, 1 + m, n) on u(y_s - c_i) -> on u(y_s): theta_0 - theta_1^T c_i."""
    out = coef.copy()
    out[:, 0, :] -= np.einsum("kmn,km->kn", coef[:, 1:, :], centres)
    return out


def _fit_joint(fit: W2Map, Xt, Yt, sc, W, gsf, ridge, cov_floor) -> W2Map:
    """The "joint" class warm-started from the GSF-class ``fit`` (CasADi/Ipopt)."""
    from ..programs.w2map_programs import fit_joint

    K, _, n = fit.coef.shape
    Ys, Xs = sc.y(Yt), sc.x(Xt)
    coef0 = _uncentred(fit.coef, fit.centres).reshape(-1, n)
    res = fit_joint(Xs, Ys, W, gsf.logits(Yt), coef0, ridge)
    zero = np.zeros_like(fit.centres)
    if res.fallback:
        warnings.warn(
            f"joint W2 map: Ipopt failed with status {res.status!r}; returning the GSF-class fit",
            W2MapFallbackWarning,
            stacklevel=3,
        )
        extra = dict(status=f"fallback to gsf class: {res.status}", fallback=True)
    else:
        extra = dict(status=res.status, logits=_QuadraticLogits(res.W, sc), coef=res.coef.reshape(K, -1, n),
                     centres=zero)
    out = replace(fit, map_class="joint", generalization_mse=None, ridge=float(ridge), iterations=res.iterations,
                  warm_start_objective=res.warm_objective * sc.xs**2, objective=res.objective * sc.xs**2, **extra)
    if res.fallback:
        return out
    return replace(out, residuals=LocalCovariance.build(Ys, Xt - out._fitted(Yt), cov_floor))


def _with_mse(fit: W2Map, Xt, Yt, Xh, Yh) -> W2Map:
    hold = fit.mse(Xh, Yh) if Xh.shape[0] else None
    return replace(fit, train_mse=fit.mse(Xt, Yt), holdout_mse=hold)


@dataclass(frozen=True)
class W2MapResult:
    """Outcome of one :func:`w2map_update` (the attributes below are its fields)."""

    estimate: np.ndarray  #: T(y*), (n,)
    posterior: Gaussian  #: N(T(y*), Sigma(y*)): the conditional covariance map at y*
    particles: np.ndarray  #: transported draws T(y*) + L(y*) clip(L(y_j)^-1 r_j), (N, n)
    kernel_cov: np.ndarray  #: h^2 Sigma(y*) (Silverman's h), the kernel of the particles' density
    map: W2Map  #: the fitted map (evaluable at any y)
    train_mse: float  #: the map's training MSE, as :attr:`W2Map.train_mse`
    generalization_mse: float | None  #: the map's cross-validated MSE, as :attr:`W2Map.generalization_mse`
    holdout_mse: float | None  #: the map's held-out MSE; None when holdout = 0
    status: str  #: the fit's status, as :attr:`W2Map.status`
    log_likelihood: float | None  #: Monte Carlo log p(y*) = log mean_j p(y* | x_j); None if the noise is singular
    gsf_fallback: bool  #: y* is outside the training support: the estimate is the GSF update's
    n_particle_fallbacks: int  #: transported draws whose y_j was outside the support (GSF residuals)
    n_clipped: int  #: transported draws whose whitened residual was clipped at :func:`~wasserstein_est.updates.w2map.clip_norm`

    @property
    def fallback(self) -> bool:
        """The "joint" fit fell back to the GSF class (Ipopt failed)."""
        return self.map.fallback

    def log_score(self, x) -> float:
        r""":math:`-\log \frac1N\sum_j \mathcal N(x;\ x_j^+, h^2\Sigma(y^*))`, the particles' kernel density at x (n,)."""
        from scipy.special import logsumexp

        post = GaussianMixture._trusted(np.ones(1), np.zeros((1, self.estimate.size)), self.kernel_cov[None])
        lp = post.logpdf(np.asarray(x, float) - self.particles)
        return float(-(logsumexp(lp) - np.log(self.particles.shape[0])))


def _log_evidence(meas, noise, G: np.ndarray, y: np.ndarray) -> float | None:
    """log (1/N) sum_j p(y | x_j) for predicted measurements G (N, m); None if the noise is singular."""
    m = meas.dim_meas
    if noise is None:
        nz = GaussianMixture._trusted(np.ones(1), np.zeros((1, m)), np.asarray(meas.R)[None])
    else:
        nz = GaussianMixture._trusted(noise.weights, noise.means, noise.covs + meas.R)
    try:
        lp = nz.logpdf(y - G)
    except ValueError:  # a singular noise covariance has no density
        return None
    return float(np.logaddexp.reduce(lp) - np.log(G.shape[0]))


def transport(fit: W2Map, X: np.ndarray, Y: np.ndarray, y: np.ndarray, clip: float):
    r"""Draws moved to :math:`y^*`: :math:`T(y^*) + L(y^*)\,\mathrm{clip}(L(y_j)^{-1}(x_j - T(y_j)))`.

    Returns the moved draws (N, n) and the number clipped (whitened norm above ``clip``).
    """
    L = np.linalg.cholesky(fit.covariance(Y))  # (N, n, n)
    z = np.linalg.solve(L, (X - fit(Y))[:, :, None])[:, :, 0]
    norm = np.linalg.norm(z, axis=1)
    over = norm > clip
    z[over] *= (clip / norm[over])[:, None]
    return fit(y) + z @ np.linalg.cholesky(fit.covariance(y)).T, int(over.sum())


def silverman_factor(N: int, n: int) -> float:
    """Silverman's bandwidth factor (4 / (N (n + 2)))^(1 / (n + 4)) of a Gaussian kernel."""
    return (4.0 / (N * (n + 2))) ** (1.0 / (n + 4))


def w2map_update(
    prior,
    meas,
    y,
    *,
    map_class: str = "gsf",
    n_samples: int | None = None,
    rng=None,
    holdout: float = 0.0,
    ridge="cv",
    degree: int = 1,
    noise: GaussianMixture | None = None,
    linearization: str = "unscented",
    particles: np.ndarray | None = None,
    clip: float | None = None,
    cov_floor: float = COV_FLOOR,
) -> W2MapResult:
    r"""Measurement update by the W2-to-Dirac map fitted to joint samples (see the module docstring).

    The estimate is :math:`T(y^*)`, the posterior :math:`\mathcal N(T(y^*), \Sigma(y^*))`
    (the conditional covariance map), and the particles are draws transported to
    :math:`y^*` by :math:`x_j^+ = T(y^*) + L(y^*)\,\mathrm{clip}(L(y_j)^{-1} r_j)`:
    the fitting draws, or ``particles`` (prior draws, e.g. a filter's
    propagated cloud) with simulated measurements.  Usable as
    ``update(prior, meas, y, **kw)``.

    Parameters
    ----------
    prior : Gaussian or GaussianMixture
    meas : LinearMeasurement or NonlinearMeasurement
    y : array-like (m,)
        The measurement :math:`y^*`.
    map_class, n_samples, holdout, ridge, degree, noise, linearization, cov_floor
        As in :func:`fit_w2_map`.
    rng : None, int or numpy.random.Generator
        Draws the joint samples (and the measurements of ``particles``).
    particles : ndarray (N, n), optional
        Prior draws to transport instead of the fitting draws.
    clip : float, optional
        Norm of the whitened-residual clip; default :func:`~wasserstein_est.updates.w2map.clip_norm` (n).

    Returns
    -------
    W2MapResult
        Cost: a map fitted per call (joint samples drawn, features, the cross-validated ridge fits).
        Profiled over 60 filter steps (n = 2, scalar sensor, defaults): the fit and its cross-validation
        are ~75 % of the time; ~300 times a Kalman step (6-20 ms by load; ``benchmarks/bench_long_runs.py``), so 1e5 steps of
        :func:`~wasserstein_est.run_filter` take about an hour (its ``progress`` option reports them).

    Raises
    ------
    ValueError
        As :func:`fit_w2_map`, and on a bad ``y``, ``particles`` or ``clip``.

    Examples
    --------
    >>> import numpy as np
    >>> import wasserstein_est as we
    >>> prior = we.Gaussian([0.0, 1.0], [[2.0, 0.5], [0.5, 1.0]])
    >>> meas = we.LinearMeasurement([[1.0, 0.0]], [[0.5]])
    >>> res = we.w2map_update(prior, meas, [0.3], n_samples=20000, rng=0)
    >>> bool(np.allclose(res.estimate, we.kalman_update(prior, meas, [0.3]).mean, atol=0.05))
    True
    """
    pm = as_mixture(prior)
    noise = check_sensor(pm, meas, noise)
    yv = meas.check_y(y)
    n = pm.dim
    clip = clip_norm(n) if clip is None else clip
    if isinstance(clip, bool) or not isinstance(clip, (int, float)) or not clip > 0:
        raise ValueError(f"clip must be None or a positive number; got {clip!r}")
    if particles is not None:
        particles = check_array(particles, "particles", shape=(None, n))
        if particles.shape[0] < 2:
            raise ValueError(f"particles must hold at least 2 draws; got {particles.shape[0]}")
    gen = check_rng(rng)
    fit, (X, Y) = _fit(pm, meas, map_class=map_class, n_samples=n_samples, ridge=ridge, degree=degree,
                       holdout=holdout, noise=noise, gen=gen, linearization=linearization, solver="lstsq",
                       samples=None, cov_floor=cov_floor)
    G = predict_measurement(meas, X)
    if particles is not None:
        X = particles
        Y = simulate_measurements(meas, X, noise, gen)
    moved, n_clipped = transport(fit, X, Y, yv, clip)
    Sigma = fit.covariance(yv)
    h = silverman_factor(X.shape[0], n)
    return W2MapResult(fit(yv), Gaussian(fit(yv), Sigma), moved, h**2 * Sigma, fit, fit.train_mse,
                       fit.generalization_mse, fit.holdout_mse, fit.status, _log_evidence(meas, noise, G, yv),
                       bool(fit.outside_support(yv)[0]), int(fit.outside_support(Y).sum()), n_clipped)
