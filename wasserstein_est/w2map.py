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

Default sample size
-------------------
Least squares with :math:`p` coefficients per state coordinate over-fits by
:math:`\approx p/N` of the residual variance (the held-out MSE exceeds the
population optimum by that fraction), and the GSF-to-Bayes gaps this
estimator is built to close are a few per cent (e.g. 5 % for the cubic sensor
on the Duffing prior).  The default ``N = 200 p`` (at least 1000) keeps the
sampling excess at 0.5 %, ten times below that gap.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg

from ._validation import check_array, check_rng
from .distributions import GaussianMixture
from .errors import W2MapFallbackWarning
from .joint_sampling import GSFLogits, as_mixture, check_sensor, draw_joint, sample_joint

MAP_CLASSES = ("gsf", "affine", "joint")
SOLVERS = ("lstsq", "cvxpy")
#: Samples per fitted coefficient of the default N (see the module docstring).
SAMPLES_PER_COEFFICIENT = 200
MIN_SAMPLES = 1000


def n_coefficients(map_class: str, M: int, m: int) -> int:
    r"""Fitted coefficients per state coordinate: gains :math:`M(1+m)`, plus :math:`M(1+m+m(m+1)/2)` weights for "joint"."""
    K = 1 if map_class == "affine" else M
    p = K * (1 + m)
    if map_class == "joint":
        p += M * quadratic_size(m)
    return p


def default_n_samples(map_class: str, M: int, m: int) -> int:
    """``max(MIN_SAMPLES, SAMPLES_PER_COEFFICIENT * n_coefficients)``, the documented default N."""
    return max(MIN_SAMPLES, SAMPLES_PER_COEFFICIENT * n_coefficients(map_class, M, m))


def quadratic_size(m: int) -> int:
    """Length of the quadratic feature vector [1, y, y_k y_l (k <= l)]."""
    return 1 + m + m * (m + 1) // 2


def quadratic_features(Ys: np.ndarray) -> np.ndarray:
    """[1, y, y_k y_l (k <= l)] of scaled measurements Ys (T, m) -> (T, 1 + m + m(m+1)/2)."""
    k, l = np.triu_indices(Ys.shape[1])
    return np.hstack([np.ones((Ys.shape[0], 1)), Ys, Ys[:, k] * Ys[:, l]])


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


def _softmax(logits: np.ndarray) -> np.ndarray:
    z = logits - np.max(logits, axis=1, keepdims=True)
    w = np.exp(z)
    return w / w.sum(axis=1, keepdims=True)


@dataclass(frozen=True)
class W2Map:
    r"""A fitted map :math:`T(y) = \sum_i w_i(y)\,(a_i + B_i y)`, evaluable at any ``y``.

    ``T(y)`` for y (m,) gives (n,); for a batch (T, m), (T, n).  Made by
    :func:`fit_w2_map`; the attributes below are its fields.
    """

    map_class: str  #: "gsf", "affine" or "joint"
    offsets: np.ndarray  #: a_i, (K, n)
    gains: np.ndarray  #: B_i, (K, n, m)
    train_mse: float  #: (1/N) sum ||x_j - T(y_j)||^2 over the training samples
    holdout_mse: float | None  #: the same over the held-out samples; None when holdout = 0
    status: str  #: "lstsq" / "cvxpy: optimal" / Ipopt's return status / "fallback to gsf class: ..."
    n_train: int  #: training draws
    n_holdout: int  #: held-out draws
    ridge: float  #: the ridge penalty the map was fitted with
    fallback: bool = False  #: "joint" only: Ipopt failed and the GSF-class fit was returned
    iterations: int = 0  #: "joint" only: Ipopt iterations
    warm_start_objective: float | None = None  #: "joint" only: training objective (state units squared; = MSE at ridge 0) at the warm start
    objective: float | None = None  #: "joint" only: training objective at the returned map
    logits: object = field(default=None, repr=False)  #: y (T, m) -> unnormalized log weights (T, K)

    def weights(self, y) -> np.ndarray:
        """Weights :math:`w_i(y)`, (T, K) for y (T, m) (K = 1 for "affine")."""
        Y, _ = self._points(y)
        return self._weights(Y)

    def _weights(self, Y):
        if self.logits is None:
            return np.ones((Y.shape[0], 1))
        return _softmax(self.logits(Y))

    def _points(self, y):
        m = self.gains.shape[2]
        Y = check_array(y, "y")
        single = Y.ndim <= 1
        if Y.ndim == 0 and m == 1:
            Y = Y.reshape(1)
        Y = np.atleast_2d(Y)
        if Y.ndim != 2 or Y.shape[1] != m:
            raise ValueError(f"y must have shape ({m},) or (T, {m}); got {np.shape(y)}")
        return Y, single

    def _evaluate(self, Y):
        W = self._weights(Y)
        comp = self.offsets[None] + np.einsum("knm,tm->tkn", self.gains, Y)
        return np.einsum("tk,tkn->tn", W, comp)

    def __call__(self, y) -> np.ndarray:
        Y, single = self._points(y)
        out = self._evaluate(Y)
        return out[0] if single else out

    def mse(self, X, Y) -> float:
        r""":math:`\frac1N\sum_j \|x_j - T(y_j)\|^2` over samples X (N, n), Y (N, m)."""
        return float(np.mean(np.sum((X - self._evaluate(Y)) ** 2, axis=1)))


def _unscale(coef: np.ndarray, K: int, m: int, sc: _Scaling):
    """Scaled-coordinate coefficients (K (1+m), n) -> offsets a_i (K, n), gains B_i (K, n, m)."""
    G = coef.reshape(K, 1 + m, -1)
    a_s, B_s = G[:, 0, :], np.swapaxes(G[:, 1:, :], 1, 2)  # (K, n), (K, n, m)
    B = sc.xs * B_s / sc.ys
    a = sc.xc + sc.xs * (a_s - np.einsum("knm,m->kn", B_s, sc.yc / sc.ys))
    return a, B


def gain_features(W: np.ndarray, Ys: np.ndarray) -> np.ndarray:
    r"""Features :math:`\phi(y) = [w_i(y)\,[1, y_s]]_i` (T, K (1 + m)) of the least-squares fit."""
    Y1 = np.hstack([np.ones((Ys.shape[0], 1)), Ys])
    return (W[:, :, None] * Y1[:, None, :]).reshape(Ys.shape[0], -1)


def lstsq_fit(Phi: np.ndarray, Xs: np.ndarray, ridge: float) -> np.ndarray:
    r"""Coefficients :math:`\Theta` minimizing :math:`\frac1N\|\Phi\Theta - X\|_F^2 + \rho\|\Theta\|_F^2`.

    The columns of :math:`\Phi` are scaled to unit RMS before
    ``scipy.linalg.lstsq`` (an all-zero column gets coefficient 0).
    """
    N = Phi.shape[0]
    norm = np.sqrt(np.mean(Phi**2, axis=0))
    norm = np.where(norm > 0, norm, 1.0)
    A, B = Phi / norm, Xs
    if ridge > 0:
        A = np.vstack([A, np.sqrt(N * ridge) * np.diag(1.0 / norm)])
        B = np.vstack([Xs, np.zeros((Phi.shape[1], Xs.shape[1]))])
    coef = scipy.linalg.lstsq(A, B, lapack_driver="gelsd")[0]
    return coef / norm[:, None]


def _check_options(map_class, n_samples, holdout, ridge, solver, M, m):
    if map_class not in MAP_CLASSES:
        raise ValueError(f"map_class must be one of {', '.join(MAP_CLASSES)}; got {map_class!r}")
    if solver not in SOLVERS:
        raise ValueError(f"solver must be one of {', '.join(SOLVERS)}; got {solver!r}")
    if solver == "cvxpy" and map_class == "joint":
        raise ValueError("solver='cvxpy' fits the convex classes 'gsf' and 'affine' only; map_class='joint' uses Ipopt")
    if isinstance(holdout, bool) or not isinstance(holdout, (int, float)) or not 0 <= holdout < 1:
        raise ValueError(f"holdout must be a fraction in [0, 1); got {holdout!r}")
    if isinstance(ridge, bool) or not isinstance(ridge, (int, float)) or not np.isfinite(ridge) or ridge < 0:
        raise ValueError(f"ridge must be a finite number >= 0; got {ridge!r}")
    p = n_coefficients(map_class, M, m)
    if n_samples is None:
        return default_n_samples(map_class, M, m)
    if isinstance(n_samples, bool) or not isinstance(n_samples, (int, np.integer)):
        raise ValueError(f"n_samples must be None or a positive integer; got {n_samples!r}")
    n_train = int(n_samples) - int(round(holdout * n_samples))
    if n_train < 2 * p:
        raise ValueError(
            f"n_samples = {n_samples} leaves {n_train} training samples for {p} coefficients per state "
            f"coordinate; pass at least {int(np.ceil(2 * p / (1 - holdout)))} (default: {default_n_samples(map_class, M, m)})"
        )
    return int(n_samples)


def fit_w2_map(
    prior,
    meas,
    *,
    map_class: str = "gsf",
    n_samples: int | None = None,
    holdout: float = 0.2,
    ridge: float = 0.0,
    noise: GaussianMixture | None = None,
    rng=None,
    linearization: str = "unscented",
    solver: str = "lstsq",
    samples: tuple[np.ndarray, np.ndarray] | None = None,
) -> W2Map:
    r"""Fit the map minimizing the empirical W2-to-Dirac objective (aopt) over a map class.

    .. math:: \min_{T \in \mathcal T} \frac{1}{N_\text{train}} \sum_j \|x_j - T(y_j)\|^2
        + \rho\,\|\Theta\|_F^2,

    with :math:`(x_j, y_j)` joint draws (:func:`~wasserstein_est.joint_sampling.sample_joint`)
    and :math:`\Theta` the gain coefficients in scaled coordinates.

    Parameters
    ----------
    prior : Gaussian or GaussianMixture
        The belief, M components of dimension n.
    meas : LinearMeasurement or NonlinearMeasurement
    map_class : {"gsf", "affine", "joint"}
        See the module docstring.
    n_samples : int, optional
        Joint draws N (training plus held out); default :func:`default_n_samples`.
    holdout : float
        Fraction of the draws held out to report ``holdout_mse``.
    ridge : float
        :math:`\rho \ge 0`, penalty on the coefficients of the whitened features.
    noise : GaussianMixture, optional
        Additive Gaussian-mixture measurement noise of dimension m, on top of ``meas.R``.
    rng : None, int or numpy.random.Generator
    linearization : {"unscented", "first-order"}
        How a nonlinear sensor is linearized for the GSF weights.
    solver : {"lstsq", "cvxpy"}
        For "gsf"/"affine": ``scipy.linalg.lstsq`` (default) or the cvxpy
        program solved by Clarabel (the teaching form, slower).
    samples : (X, Y), optional
        Use these joint draws (N, n), (N, m) instead of drawing; ``n_samples``
        and ``rng`` are then ignored.

    Returns
    -------
    W2Map

    Raises
    ------
    ValueError
        On an unknown ``map_class``/``solver``, ``n_samples`` too small for
        the class's coefficients, ``holdout`` outside [0, 1), a negative
        ``ridge``, or mismatched prior/sensor/noise.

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
    prior = as_mixture(prior)
    noise = check_sensor(prior, meas, noise)
    M, n, m = prior.n_components, prior.dim, meas.dim_meas
    if samples is None:
        N = _check_options(map_class, n_samples, holdout, ridge, solver, M, m)
        X, Y = sample_joint(prior, meas, N, noise=noise, rng=rng)
    else:
        if not isinstance(samples, (tuple, list)) or len(samples) != 2:
            raise ValueError(f"samples must be a pair (X, Y) of arrays (N, {n}) and (N, {m}); got "
                             f"{type(samples).__name__}" + (f" of length {len(samples)}" if hasattr(samples, '__len__')
                                                            else ""))
        X = check_array(samples[0], "samples[0]", shape=(None, n))
        Y = check_array(samples[1], "samples[1]", shape=(X.shape[0], m))
        _check_options(map_class, X.shape[0], holdout, ridge, solver, M, m)
    N = X.shape[0]
    n_hold = int(round(holdout * N))
    Xt, Yt, Xh, Yh = X[: N - n_hold], Y[: N - n_hold], X[N - n_hold :], Y[N - n_hold :]
    sc = _Scaling.of(Xt, Yt)
    Ys, Xs = sc.y(Yt), sc.x(Xt)
    logits = None if map_class == "affine" else GSFLogits.build(prior, meas, noise, linearization)
    W = np.ones((Yt.shape[0], 1)) if logits is None else _softmax(logits(Yt))
    K = W.shape[1]
    Phi = gain_features(W, Ys)
    if solver == "cvxpy":
        from .programs.w2map_programs import gsf_class_program

        coef, status = gsf_class_program(Phi, Xs, ridge)
        status = f"cvxpy: {status}"
    else:
        coef, status = lstsq_fit(Phi, Xs, ridge), "lstsq"
    a, B = _unscale(coef, K, m, sc)
    common = dict(n_train=Xt.shape[0], n_holdout=n_hold, ridge=float(ridge))
    fit = W2Map(map_class, a, B, 0.0, None, status, **common, logits=logits)
    if map_class == "joint":
        from .programs.w2map_programs import fit_joint

        res = fit_joint(Xs, Ys, W, logits(Yt), coef, ridge)
        if res.fallback:
            warnings.warn(
                f"joint W2 map: Ipopt failed with status {res.status!r}; returning the GSF-class fit",
                W2MapFallbackWarning,
                stacklevel=2,
            )
            extra = dict(status=f"fallback to gsf class: {res.status}", fallback=True)
        else:
            a, B = _unscale(res.coef, K, m, sc)
            extra = dict(status=res.status, logits=_QuadraticLogits(res.W, sc))
        fit = W2Map("joint", a, B, 0.0, None, **{**common, "logits": logits, **extra},
                    iterations=res.iterations, warm_start_objective=res.warm_objective * sc.xs**2,
                    objective=res.objective * sc.xs**2)
    return _with_mse(fit, Xt, Yt, Xh, Yh)


def _with_mse(fit: W2Map, Xt, Yt, Xh, Yh) -> W2Map:
    from dataclasses import replace

    hold = fit.mse(Xh, Yh) if Xh.shape[0] else None
    return replace(fit, train_mse=fit.mse(Xt, Yt), holdout_mse=hold)


@dataclass(frozen=True)
class W2MapResult:
    """Outcome of one :func:`w2map_update` (the attributes below are its fields)."""

    estimate: np.ndarray  #: T(y*), (n,)
    posterior: GaussianMixture  #: mixture refitted (scikit-learn) to the transported particles
    particles: np.ndarray  #: x_j + T(y*) - T(y_j), (N, n)
    map: W2Map  #: the fitted map (evaluable at any y)
    train_mse: float  #: the map's training MSE, as :attr:`W2Map.train_mse`
    holdout_mse: float | None  #: the map's held-out MSE; None when holdout = 0
    status: str  #: the fit's status, as :attr:`W2Map.status`
    log_likelihood: float | None  #: Monte Carlo log p(y*) = log mean_j p(y* | x_j); None if the noise is singular

    @property
    def fallback(self) -> bool:
        return self.map.fallback


def fit_posterior_mixture(particles: np.ndarray, n_components: int, rng) -> GaussianMixture:
    """Refit an ``n_components`` full-covariance mixture to particles (scikit-learn), on standardized data.

    Standardizing first makes scikit-learn's absolute ``reg_covar`` (1e-6) relative to the spread.
    """
    from sklearn.exceptions import ConvergenceWarning
    from sklearn.mixture import GaussianMixture as SkGaussianMixture

    c, s = particles.mean(axis=0), particles.std(axis=0)
    s = np.where(s > 0, s, 1.0)
    gmm = SkGaussianMixture(n_components, covariance_type="full", reg_covar=1e-6,
                            random_state=int(rng.integers(2**31 - 1)))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        gmm.fit((particles - c) / s)
    covs = gmm.covariances_ * np.outer(s, s)
    return GaussianMixture(gmm.weights_ / gmm.weights_.sum(), c + gmm.means_ * s, covs, symmetrize=True)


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


def w2map_update(
    prior,
    meas,
    y,
    *,
    map_class: str = "gsf",
    n_samples: int | None = None,
    rng=None,
    n_components: int | None = None,
    holdout: float = 0.2,
    ridge: float = 0.0,
    noise: GaussianMixture | None = None,
    linearization: str = "unscented",
) -> W2MapResult:
    r"""Measurement update by the W2-to-Dirac map fitted to joint samples (see the module docstring).

    The estimate is :math:`T(y^*)`; the posterior transports the joint
    samples, :math:`x_j^+ = x_j + T(y^*) - T(y_j)` (for the affine class the
    stochastic ensemble Kalman analysis), and refits an ``n_components``
    mixture to them with scikit-learn.  Usable as ``update(prior, meas, y, **kw)``.

    Parameters
    ----------
    prior : Gaussian or GaussianMixture
    meas : LinearMeasurement or NonlinearMeasurement
    y : array-like (m,)
        The measurement :math:`y^*`.
    map_class, n_samples, holdout, ridge, noise, linearization
        As in :func:`fit_w2_map`.
    rng : None, int or numpy.random.Generator
        Draws the joint samples and seeds the mixture refit.
    n_components : int, optional
        Components of the refitted posterior; default the prior's M.

    Returns
    -------
    W2MapResult

    Raises
    ------
    ValueError
        As :func:`fit_w2_map`, and on a bad ``y`` or ``n_components``.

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
    if n_components is None:
        n_components = pm.n_components
    if isinstance(n_components, bool) or not isinstance(n_components, (int, np.integer)) or n_components < 1:
        raise ValueError(f"n_components must be None or a positive integer; got {n_components!r}")
    gen = check_rng(rng)
    N = _check_options(map_class, n_samples, holdout, ridge, "lstsq", pm.n_components, meas.dim_meas)
    if n_components > N:
        raise ValueError(f"n_components ({n_components}) must not exceed n_samples ({N})")
    X, Y, G = draw_joint(pm, meas, N, noise, gen)
    fit = fit_w2_map(pm, meas, map_class=map_class, holdout=holdout, ridge=ridge, noise=noise,
                     linearization=linearization, samples=(X, Y))
    est = fit(yv)
    particles = X + est - fit(Y)
    post = fit_posterior_mixture(particles, int(n_components), gen)
    return W2MapResult(est, post, particles, fit, fit.train_mse, fit.holdout_mse, fit.status,
                       _log_evidence(meas, noise, G, yv))

