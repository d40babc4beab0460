r"""The prediction step: a Gaussian or Gaussian-mixture belief pushed through the dynamics.

For a belief :math:`\sum_i \lambda_i \mathcal N(x_i, P_i)` (one component for a
:class:`~wasserstein_est.Gaussian`) and the dynamics
:math:`x' = f(x) + w`, :math:`w \sim \mathcal N(0, Q)`:

``"exact"`` (linear dynamics :math:`f(x) = F x + B u`)
    per component, weights unchanged,

    .. math:: x_i' = F x_i + B u, \qquad P_i' = F P_i F^T + Q,

    which is exact: a linear map of a mixture is the mixture of the maps.
``"first-order"`` (extended Kalman filter)
    :math:`x_i' = f(x_i)`, :math:`P_i' = J_i P_i J_i^T + Q` with
    :math:`J_i = \partial f/\partial x\,(x_i)`.
``"unscented"`` (per component)
    the unscented transform (:func:`~wasserstein_est.unscented_transform`)
    of :math:`\mathcal N(x_i, P_i)` through :math:`f`, plus :math:`Q`.
``"monte-carlo"`` (the paper's scheme, Section IV)
    draw :math:`N` samples of the belief, propagate each through :math:`f`,
    add process noise when :math:`Q \ne 0`, and fit an :math:`M`-component
    full-covariance Gaussian mixture to the cloud by expectation-maximization
    (:func:`~wasserstein_est.filtering.prediction.fit_mixture`: scikit-learn's ``GaussianMixture`` algorithm, batched
    in NumPy, or scikit-learn itself).  The result is a mixture whatever
    the belief; :func:`~wasserstein_est.predict_monte_carlo` also returns the particles.
    This is the prediction the Duffing experiment uses.

EM's fixed point preserves the first two moments of the cloud: the fitted
mixture's mean is the particles' mean and its covariance their (biased)
covariance plus ``reg_covar`` times the identity -- in
:func:`~wasserstein_est.predict_monte_carlo`, the identity in units of each coordinate's
standard deviation (rounded to a power of two; :func:`~wasserstein_est.filtering.prediction.coordinate_scales`).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

from .._validation import check_covariance, check_rng, freeze
from ..types.ensemble import Ensemble
from ..types.gaussian import Gaussian, GaussianMixture, check_n_samples
from ..models.dynamics import LinearDynamics, NonlinearDynamics
from ..errors import SolverFailedError
from ..linalg import cholesky_or_raise, psd_factor, symmetric_part
from ..models.unscented import check_unscented_params, unscented_transform_stack

PREDICT_METHODS = ("exact", "first-order", "unscented", "monte-carlo")


@dataclass(frozen=True)
class MixtureFit:
    """A Gaussian mixture fitted by EM (:func:`~wasserstein_est.filtering.prediction.fit_mixture`), with its convergence record."""

    mixture: GaussianMixture  #: the fitted mixture
    converged: bool  #: EM met ``tol`` within ``max_iter`` (scikit-learn's ``converged_``)
    n_iter: int  #: EM iterations of the best initialization
    lower_bound: float  #: mean log-likelihood per point before the last M-step (scikit-learn's ``lower_bound_``)


@dataclass(frozen=True)
class MonteCarloPrediction:
    """The result of :func:`~wasserstein_est.predict_monte_carlo`."""

    mixture: GaussianMixture  #: the refitted M-component mixture (the predicted belief)
    particles: np.ndarray  #: the propagated samples, process noise included, (N, n), read-only
    converged: bool  #: EM converged (a non-converged fit is still returned; check this flag)
    n_iter: int  #: EM iterations
    init: str = "kmeans"  #: EM's initialization: ``init_params`` as used (``"belief"`` or scikit-learn's)


#: Implementations of :func:`~wasserstein_est.filtering.prediction.fit_mixture`'s EM: the batched NumPy one and scikit-learn's (the reference).
EM_BACKENDS = ("numpy", "sklearn")


def fit_mixture(points, n_components: int, *, seed=None, reg_covar: float = 1e-6, max_iter: int = 100,
                tol: float = 1e-3, n_init: int = 1, init_params: str = "kmeans",
                init_mixture: GaussianMixture | None = None, em_backend: str = "numpy") -> MixtureFit:
    r"""Fit a full-covariance Gaussian mixture to points (N, n) by EM, as scikit-learn's ``GaussianMixture``.

    Each iteration is an E-step and an M-step,

    .. math:: r_{ik} = \frac{\lambda_k \mathcal N(\xi_i; x_k, P_k)}{\sum_j \lambda_j \mathcal N(\xi_i; x_j, P_j)},
              \quad N_k = \textstyle\sum_i r_{ik}, \quad \lambda_k = N_k / N, \quad
              x_k = \frac{1}{N_k} \sum_i r_{ik} \xi_i, \quad
              P_k = \frac{1}{N_k} \sum_i r_{ik} (\xi_i - x_k)(\xi_i - x_k)^T + r I,

    with :math:`r` = ``reg_covar``, until the lower bound (the mean log-likelihood
    :math:`\frac1N \sum_i \log \sum_k \lambda_k \mathcal N(\xi_i; x_k, P_k)` of the
    E-step) changes by less than ``tol``, or ``max_iter`` iterations; of ``n_init``
    starts the one with the largest lower bound is kept.

    ``em_backend="numpy"`` (the default) runs scikit-learn's algorithm batched over
    the components (:func:`~wasserstein_est.filtering.prediction.em_fit`: two matrix products per iteration, points x
    components); ``"sklearn"`` runs ``sklearn.mixture.GaussianMixture`` itself, the
    reference.  Both take the same start from ``seed`` (scikit-learn's own k-means
    for ``"kmeans"``), the same stopping rule and ``reg_covar``, and agree to
    round-off (the tests compare them on the Duffing experiment's own clouds).

    Parameters
    ----------
    points : ndarray (N, n)
        Finite, N >= 2.
    n_components : int
        M, at most N.
    seed : int or None
        ``random_state`` of the start (scikit-learn's: an int seeds a
        ``numpy.random.RandomState``, shared by the ``n_init`` starts).
    reg_covar, max_iter, tol, n_init, init_params
        scikit-learn's ``GaussianMixture`` options, with its defaults
        (``init_params`` one of :data:`~wasserstein_est.filtering.prediction.EM_INITS`).
    init_mixture : GaussianMixture, optional
        EM's starting point (scikit-learn's ``weights_init``, ``means_init``
        and ``precisions_init``; ``init_params`` is then not used, and
        ``n_init`` > 1 repeats the same start).  It must have
        ``n_components`` components of dimension n and positive definite
        covariances.
    em_backend : {"numpy", "sklearn"}
        The implementation (see above).

    Returns
    -------
    MixtureFit
        Non-convergence is recorded in ``converged`` (scikit-learn's
        ``ConvergenceWarning`` is not re-issued).

    Raises
    ------
    ValueError
        If ``n_components`` is not a positive integer at most N, ``points``
        is not a finite (N, n) array, or an EM option is invalid
        (scikit-learn's message with ``em_backend="sklearn"``).
    SolverFailedError
        With status ``"fit_failed"`` when EM breaks down (a component's
        covariance is not positive definite, e.g. a collapsed cloud with
        ``reg_covar = 0``).
    """
    N = points.shape[0]
    if isinstance(n_components, bool) or not isinstance(n_components, (int, np.integer)) or not 1 <= n_components <= N:
        raise ValueError(f"n_components must be an integer between 1 and the number of samples {N}; "
                         f"got {n_components!r}")
    if em_backend not in EM_BACKENDS:
        raise ValueError(f"em_backend must be one of {', '.join(EM_BACKENDS)}; got {em_backend!r}")
    if init_mixture is not None and (not isinstance(init_mixture, GaussianMixture)
                                     or init_mixture.n_components != n_components
                                     or init_mixture.dim != points.shape[1]):
        raise ValueError(f"init_mixture must be a GaussianMixture of n_components = {n_components} components "
                         f"of dimension {points.shape[1]}; got {init_mixture!r}")
    if em_backend == "sklearn":
        return _fit_sklearn(points, int(n_components), seed, reg_covar, max_iter, tol, n_init, init_params,
                            init_mixture)
    X = _check_points(points)
    check_em_options(reg_covar=reg_covar, max_iter=max_iter, tol=tol, n_init=n_init, init_params=init_params)
    if init_mixture is not None:
        cholesky_or_raise(init_mixture.covs, "init_mixture.covs")
        starts = [(init_mixture.weights, init_mixture.means, init_mixture.covs)]  # n_init repeats it exactly
    else:
        from sklearn.utils import check_random_state  # loaded on first use

        random_state = check_random_state(seed)
        starts = (_sklearn_start(X, int(n_components), init_params, reg_covar, random_state)
                  for _ in range(n_init))
    best = None
    for weights, means, covs in starts:
        fit = em_fit(X, weights, means, covs, reg_covar=reg_covar, max_iter=max_iter, tol=tol)
        # scikit-learn's choice: the first of equal lower bounds, the last while all are -inf (max_iter = 0)
        if best is None or fit.lower_bound > best.lower_bound or best.lower_bound == -np.inf:
            best = fit
    return best


def _fit_sklearn(points, n_components, seed, reg_covar, max_iter, tol, n_init, init_params,
                 init_mixture) -> MixtureFit:
    """:func:`~wasserstein_est.filtering.prediction.fit_mixture` by ``sklearn.mixture.GaussianMixture`` (the reference implementation)."""
    from sklearn.exceptions import ConvergenceWarning  # loaded on first use
    from sklearn.mixture import GaussianMixture as SkGaussianMixture

    start = {}
    if init_mixture is not None:
        L_inv = np.linalg.inv(cholesky_or_raise(init_mixture.covs, "init_mixture.covs"))
        start = {"weights_init": init_mixture.weights, "means_init": init_mixture.means,
                 "precisions_init": np.swapaxes(L_inv, -1, -2) @ L_inv}  # P^-1 = L^-T L^-1
    gmm = SkGaussianMixture(n_components, covariance_type="full", reg_covar=reg_covar, max_iter=max_iter,
                            tol=tol, n_init=n_init, init_params=init_params, random_state=seed, **start)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ConvergenceWarning)  # recorded in MixtureFit.converged instead
            gmm.fit(points)
    except ValueError as exc:
        if "ill-defined" not in str(exc) and "singleton" not in str(exc):
            raise  # a bad option: scikit-learn's own message
        raise SolverFailedError(f"mixture fit failed: {exc}", "fit_failed") from None
    return MixtureFit(GaussianMixture.from_sklearn(gmm), bool(gmm.converged_), int(gmm.n_iter_),
                      float(gmm.lower_bound_))


def _check_points(points) -> np.ndarray:
    X = np.asarray(points, dtype=float)
    if X.ndim != 2 or X.shape[0] < 2 or X.shape[1] < 1:
        raise ValueError(f"points must be an (N, n) array with N >= 2; got shape {X.shape}")
    if not np.isfinite(X).all():
        raise ValueError(f"points must be finite; got {int(np.sum(~np.isfinite(X)))} non-finite entries "
                         f"(a propagated sample overflowed?)")
    return X


def _sklearn_start(X: np.ndarray, M: int, init_params: str, reg_covar: float, random_state):
    """EM's start as scikit-learn draws it: responsibilities from ``random_state``, then an M-step.

    ``"kmeans"`` runs scikit-learn's own ``KMeans(n_clusters=M, n_init=1)`` (k-means++ seeding,
    Lloyd iterations) on the same ``random_state``, so the start is the reference's.

    Returns
    -------
    weights (M,), means (M, n), covs (M, n, n)
        scikit-learn's ``_initialize``: the weights are :math:`N_k / N` (not renormalized).
    """
    N = X.shape[0]
    resp = np.zeros((N, M))
    if init_params == "kmeans":
        from sklearn.cluster import KMeans

        resp[np.arange(N), KMeans(n_clusters=M, n_init=1, random_state=random_state).fit(X).labels_] = 1.0
    elif init_params == "random":
        resp = random_state.uniform(size=(N, M))
        resp /= resp.sum(axis=1)[:, None]
    elif init_params == "random_from_data":
        resp[random_state.choice(N, size=M, replace=False), np.arange(M)] = 1.0
    else:  # "k-means++"
        from sklearn.cluster import kmeans_plusplus

        resp[kmeans_plusplus(X, M, random_state=random_state)[1], np.arange(M)] = 1.0
    center = X.mean(axis=0)
    Xc = X - center
    nk, means, covs = _moment_m_step(resp.T, Xc, _m_step_design(Xc), reg_covar)
    return nk / N, means + center, covs


def em_fit(points: np.ndarray, weights: np.ndarray, means: np.ndarray, covs: np.ndarray, *,
           reg_covar: float = 1e-6, max_iter: int = 100, tol: float = 1e-3) -> MixtureFit:
    r"""EM for a full-covariance Gaussian mixture from a given start, batched over the components.

    scikit-learn's ``GaussianMixture`` iteration (see :func:`~wasserstein_est.filtering.prediction.fit_mixture`) with
    the same stopping rule: at iteration :math:`t = 1, 2, \dots` the E-step's
    lower bound :math:`\ell_t` (the mean log-likelihood under the current
    parameters) is computed, then the M-step; stop when
    :math:`|\ell_t - \ell_{t-1}| <` ``tol`` (:math:`\ell_0 = -\infty`) or after
    ``max_iter`` iterations.  Per iteration two matrix products over all points
    and components: the E-step's whitened residuals
    :math:`[\xi_i^T\ 1]\,[U_k;\ -x_k^T U_k]` for every k at once
    (:math:`U_k = L_k^{-T}`, :math:`P_k = L_k L_k^T`), and the M-step's
    moments :math:`r^T [1\ \ \xi\ \ \xi \otimes \xi]` (the points centred at
    their mean first, so that :math:`P_k = E_k[\xi\xi^T] - x_k x_k^T` loses few
    digits).  The result is equivariant under translation and scaling of the
    points (with ``reg_covar`` scaled by the square).

    Parameters
    ----------
    points : ndarray (N, n)
    weights : ndarray (M,)
    means : ndarray (M, n)
    covs : ndarray (M, n, n)
        The start; positive definite.
    reg_covar, max_iter, tol
        As in :func:`~wasserstein_est.filtering.prediction.fit_mixture` (not validated here).

    Returns
    -------
    MixtureFit
        The parameters after the last M-step, as scikit-learn's (``max_iter = 0``:
        the start, ``lower_bound`` :math:`-\infty`).

    Raises
    ------
    SolverFailedError
        With status ``"fit_failed"`` when an M-step's covariance is not
        positive definite (scikit-learn's "ill-defined empirical covariance").
    """
    N, n = points.shape
    center = points.mean(axis=0)
    Xc = points - center
    design = _e_step_design(Xc)
    moments = _m_step_design(Xc)
    w, mu, P = np.asarray(weights, float), np.asarray(means, float) - center, np.asarray(covs, float)
    U, logdet = _precision_cholesky(P)
    lower_bound, converged, n_iter = -np.inf, False, 0
    for n_iter in range(1, max_iter + 1):
        previous = lower_bound
        resp, lower_bound = _e_step(design, w, mu, U, logdet)
        nk, mu, P = _moment_m_step(resp, Xc, moments, reg_covar)
        w = nk / nk.sum()
        U, logdet = _precision_cholesky(P)
        if abs(lower_bound - previous) < tol:
            converged = True
            break
    return MixtureFit(GaussianMixture._trusted(w, mu + center, P), converged, n_iter, float(lower_bound))


def _e_step_design(Xc: np.ndarray) -> np.ndarray:
    """``[Xc 1]^T`` (n + 1, N): the E-step's residuals of every component are one product with it."""
    return np.vstack([Xc.T, np.ones((1, Xc.shape[0]))])


def _m_step_design(Xc: np.ndarray) -> np.ndarray:
    """``[1  Xc  Xc_a Xc_b (a <= b)]`` (N, 1 + n + n(n+1)/2): the M-step's moments are one product with it."""
    a, b = np.triu_indices(Xc.shape[1])
    return np.hstack([np.ones((Xc.shape[0], 1)), Xc, Xc[:, a] * Xc[:, b]])


def _e_step(design: np.ndarray, w: np.ndarray, mu: np.ndarray, U: np.ndarray, logdet: np.ndarray):
    r"""Responsibilities (M, N) and the lower bound :math:`\frac1N\sum_i \log\sum_k \lambda_k\mathcal N(\xi_i; x_k, P_k)`.

    ``logdet`` is :math:`\log\det U_k = -\frac12 \log\det P_k`.  The arrays are
    components x points, so that every reduction runs over the short leading
    axis; the log-sum-exp is shifted by each point's maximum, and the
    responsibilities are the shifted exponentials over their sum (one ``exp``
    of the M x N array).
    """
    M, n = mu.shape
    A = np.concatenate([np.swapaxes(U, 1, 2), -(mu[:, None, :] @ U).transpose(0, 2, 1)], axis=2)  # [U_k^T, -U_k^T x_k]
    Y = A.reshape(M * n, n + 1) @ design  # whitened residuals, (M n, N)
    Y *= Y
    sq = Y.reshape(M, n, -1).sum(axis=1)
    log_wp = (np.log(w) + logdet - 0.5 * n * np.log(2 * np.pi))[:, None] - 0.5 * sq
    top = log_wp.max(axis=0)
    log_wp -= top
    e = np.exp(log_wp, out=log_wp)
    total = e.sum(axis=0)
    lower_bound = float(np.mean(np.log(total) + top))
    e /= total
    return e, lower_bound


#: Recompute a component's covariance about its own mean when the moment form
#: :math:`E_k[\xi\xi^T] - x_k x_k^T` cancels more than this factor (:math:`\max_a x_{ka}^2 / P_{k,aa}`):
#: its error is ~eps times the factor relative to the variances (a far, tight component: a singleton).
MOMENT_CANCELLATION = 1e3


def _moment_m_step(resp: np.ndarray, Xc: np.ndarray, moments: np.ndarray, reg_covar: float):
    r"""scikit-learn's M-step from the moments :math:`r^T[1\ \xi\ \xi\otimes\xi]` of centred points.

    Returns :math:`N_k` (plus scikit-learn's 10 eps), the means and the
    covariances plus ``reg_covar`` I.  A component whose moment form cancels
    more than :data:`MOMENT_CANCELLATION` gets the centred sum
    :math:`\frac1{N_k}\sum_i r_{ik}(\xi_i - x_k)(\xi_i - x_k)^T` instead.
    """
    n = Xc.shape[1]
    S = resp @ moments  # (M, 1 + n + n(n+1)/2)
    nk = S[:, 0] + 10 * np.finfo(float).eps  # scikit-learn's guard against empty components
    mu = S[:, 1:1 + n] / nk[:, None]
    a, b = np.triu_indices(n)
    second = S[:, 1 + n:] / nk[:, None] - mu[:, a] * mu[:, b]
    with np.errstate(divide="ignore", invalid="ignore"):
        cancels = ~(np.max(mu * mu / second[:, a == b], axis=1) <= MOMENT_CANCELLATION)  # NaN: recompute too
    for k in np.flatnonzero(cancels):
        d = Xc - mu[k]
        second[k] = (resp[k] @ (d[:, a] * d[:, b])) / nk[k]
    P = np.empty((mu.shape[0], n, n))
    P[:, a, b] = second
    P[:, b, a] = second
    diag = np.arange(n)
    P[:, diag, diag] += reg_covar
    return nk, mu, P


def _precision_cholesky(P: np.ndarray):
    r"""scikit-learn's precision factors :math:`U_k = L_k^{-T}` (upper triangular) and :math:`\log\det U_k`.

    The inverse of each Cholesky factor by forward substitution over the
    rows, batched over the components (exactly triangular, diagonal
    :math:`1/L_{jj}`, as LAPACK's triangular solve).

    Raises
    ------
    SolverFailedError
        ``"fit_failed"`` if a covariance is not positive definite (or not finite).
    """
    try:
        L = np.linalg.cholesky(P)
    except np.linalg.LinAlgError:
        L = None
    if L is None or not np.isfinite(L).all():
        raise SolverFailedError("mixture fit failed: some components have ill-defined empirical covariance "
                                "(for instance caused by singleton or collapsed samples); decrease the number "
                                "of components, increase reg_covar, or scale the input data", "fit_failed")
    M, n, _ = L.shape
    Linv = np.zeros_like(L)
    for j in range(n):
        row = -(L[:, j, None, :j] @ Linv[:, :j, :j + 1])[:, 0] if j else np.zeros((M, 1))
        row[:, j] += 1.0
        Linv[:, j, :j + 1] = row / L[:, j, j, None]
    diag = np.einsum("mjj->mj", L)
    return np.swapaxes(Linv, 1, 2), -np.log(diag).sum(axis=1)


#: EM initializations of scikit-learn's GaussianMixture (``init_params``).
EM_INITS = ("kmeans", "k-means++", "random", "random_from_data")


def check_em_options(*, reg_covar, max_iter, tol, n_init, init_params, extra_inits: tuple = ()) -> None:
    """The EM options of :func:`~wasserstein_est.filtering.prediction.fit_mixture`, checked here so that errors name our arguments.

    Raises
    ------
    ValueError
        On a negative or non-finite ``reg_covar`` or ``tol``, a ``max_iter``
        or ``n_init`` that is not a positive integer, or an unknown
        ``init_params``.
    """
    for name, v in (("reg_covar", reg_covar), ("tol", tol)):
        if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not np.isfinite(v) \
                or v < 0:
            raise ValueError(f"{name} must be a finite number >= 0; got {v!r}")
    for name, v, low in (("max_iter", max_iter, 0), ("n_init", n_init, 1)):  # scikit-learn's ranges
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < low:
            raise ValueError(f"{name} must be an integer >= {low}; got {v!r}")
    inits = (*extra_inits, *EM_INITS)
    if not isinstance(init_params, str) or init_params not in inits:
        raise ValueError(f"init_params must be one of {', '.join(map(repr, inits))}; got {init_params!r}")


def _components(belief) -> tuple[np.ndarray, np.ndarray]:
    if isinstance(belief, Gaussian):
        return belief.mean[None], belief.cov[None]
    if isinstance(belief, GaussianMixture):
        return belief.means, belief.covs
    raise ValueError(f"belief must be a Gaussian, a GaussianMixture or an Ensemble; got {type(belief).__name__}")


def _check_dynamics(belief, dynamics) -> None:
    if not isinstance(dynamics, (LinearDynamics, NonlinearDynamics)):
        raise ValueError(f"dynamics must be a LinearDynamics or NonlinearDynamics; got {type(dynamics).__name__}")
    dynamics.check_state_dim(belief.dim)


def _flow(dynamics, u):
    """The deterministic part of the dynamics as a batch map (N, n) -> (N, n)."""
    dynamics.check_u(u)  # validates u (NonlinearDynamics take none)
    if isinstance(dynamics, LinearDynamics):
        return lambda X: dynamics.f(X, u)
    return dynamics.f


def _like(belief, means: np.ndarray, covs: np.ndarray):
    """A belief of the same type as ``belief`` (weights unchanged) from component stacks.

    Raises
    ------
    FloatingPointError
        If the predicted means or covariances overflowed float64.
    """
    if not (np.isfinite(means).all() and np.isfinite(covs).all()):
        raise FloatingPointError("the predicted belief overflows float64 (its mean or covariance is not finite): "
                                 "the dynamics grow the belief beyond ~1e308")
    if isinstance(belief, Gaussian):
        return Gaussian._trusted(means[0], covs[0])
    return GaussianMixture._trusted(belief.weights, means, covs)


def predict_monte_carlo(belief, dynamics, *, n_samples: int, n_components: int, rng=None, u=None,
                        reg_covar: float = 1e-6, max_iter: int = 100, tol: float = 1e-3, n_init: int = 1,
                        init_params: str = "kmeans", em_backend: str = "numpy") -> MonteCarloPrediction:
    r"""The paper's Monte Carlo prediction: sample, propagate, refit a mixture.

    .. math:: \xi_k \sim p(x), \quad \xi_k' = f(\xi_k) + w_k, \quad
              p(x') \approx \textstyle\sum_{j=1}^M \lambda_j \mathcal N(x_j', P_j')
              \text{ fitted to } \{\xi_k'\}_{k=1}^N \text{ by EM}.

    Parameters
    ----------
    belief : Gaussian or GaussianMixture
    dynamics : LinearDynamics or NonlinearDynamics
    n_samples : int
        N, the cloud size.
    n_components : int
        M, the components of the refitted mixture (at most N).
    rng : None, int or numpy.random.Generator
        Draws, in order: the N samples, the process noise (only when
        :math:`Q \ne 0`), then the seed of the EM initialization.  Pass the
        same Generator across steps of a filter (an int re-seeds each call).
    u : array-like (k,), optional
        Control input (linear dynamics with ``B`` only).
    reg_covar, max_iter, tol, n_init
        EM options of scikit-learn's ``GaussianMixture`` (its defaults).
        EM runs on the particles divided per coordinate by a power of two
        near their standard deviation (:func:`~wasserstein_est.filtering.prediction.coordinate_scales`), so
        ``reg_covar`` is relative: :math:`r s_i^2` is added to coordinate
        i's variance, and the prediction does not depend on the units.
    init_params : {"kmeans", "belief", "k-means++", "random", "random_from_data"}
        EM's initialization.  ``"belief"`` warm-starts EM at the propagated
        belief: each sample is drawn from one component of a mixture belief
        with ``n_components`` components, and EM starts from the moments of
        each component's propagated samples (its Monte Carlo prediction;
        weights ``(N_i + 1) / (N + M)``, so that no start weight is zero; a
        component with at most n samples starts at the whole cloud's mean and
        covariance), with no k-means.  For any other belief (a Gaussian, a
        mixture of another size) ``"belief"`` runs k-means, recorded in
        ``init``.  The others are scikit-learn's; the draws are the same for
        all of them.
    em_backend : {"numpy", "sklearn"}
        The EM implementation of :func:`~wasserstein_est.filtering.prediction.fit_mixture`: the batched NumPy one
        (default) or scikit-learn's ``GaussianMixture`` (the reference); they
        agree to round-off.

    Returns
    -------
    MonteCarloPrediction
        The fitted mixture, the propagated particles, EM's convergence flag and
        the initialization used.

    Raises
    ------
    ValueError
        On a wrong belief or dynamics type, mismatched dimensions, bad
        ``n_samples``/``n_components``, or a non-finite propagated sample.
    SolverFailedError
        If the mixture fit breaks down (status ``"fit_failed"``).
    """
    _components(belief)
    _check_dynamics(belief, dynamics)
    check_em_options(reg_covar=reg_covar, max_iter=max_iter, tol=tol, n_init=n_init, init_params=init_params,
                     extra_inits=("belief",))
    gen = check_rng(rng)
    N = check_n_samples(n_samples)
    flow = _flow(dynamics, u)
    warm = init_params == "belief"
    if warm and isinstance(belief, GaussianMixture) and belief.n_components == n_components:
        samples, labels = belief._sample_labelled(N, gen)  # the draws of belief.sample
    else:
        samples, labels = belief.sample(N, gen), None
    particles = flow(samples)
    if np.any(dynamics.Q != 0):
        particles = particles + Gaussian._trusted(np.zeros(dynamics.dim_state), dynamics.Q).sample(N, gen)
    scale = coordinate_scales(particles)
    scaled = particles / scale  # exact: powers of two
    start = None if labels is None else _labelled_start(scaled, labels, n_components, reg_covar)
    used = "belief" if start is not None else ("kmeans" if warm else init_params)
    fit = fit_mixture(scaled, n_components, seed=int(gen.integers(2**31 - 1)), reg_covar=reg_covar,
                      max_iter=max_iter, tol=tol, n_init=n_init, init_params="kmeans" if warm else init_params,
                      init_mixture=start, em_backend=em_backend)
    mix = fit.mixture
    if np.any(scale != 1.0):
        mix = GaussianMixture._trusted(mix.weights, mix.means * scale, mix.covs * np.multiply.outer(scale, scale))
    return MonteCarloPrediction(mix, freeze(particles), fit.converged, fit.n_iter, used)


def coordinate_scales(points: np.ndarray) -> np.ndarray:
    r"""Per coordinate the power of two nearest the cloud's standard deviation (1 where it is 0).

    :func:`~wasserstein_est.predict_monte_carlo` fits EM to ``points / scales`` and scales the
    fit back (both exact), so that scikit-learn's absolute ``reg_covar`` acts
    as a relative one, :math:`r\, s_i^2` on coordinate i: the prediction does
    not depend on the units.  A cloud whose standard deviations are within
    :math:`2^{\pm 1/2}` of 1 is fitted unscaled (the scales are exactly 1).
    """
    with np.errstate(over="ignore", invalid="ignore"):
        std = np.std(points, axis=0)
    ok = np.isfinite(std) & (std > 0)
    exps = np.where(ok, np.round(np.log2(np.where(ok, std, 1.0))), 0.0)
    return np.ldexp(1.0, np.clip(exps, -1022, 1023).astype(int))


def _labelled_start(points: np.ndarray, labels: np.ndarray, M: int, reg_covar: float) -> GaussianMixture:
    r"""EM's start from each propagated sample's source component (``init_params="belief"``).

    .. math:: \lambda_i^0 = \frac{N_i + 1}{N + M}, \quad x_i^0 = \bar\xi_i, \quad
              P_i^0 = \widehat{\mathrm{Cov}}(\xi_i) + r I,

    the sample moments of the :math:`N_i` samples drawn from component i (the
    whole cloud's when :math:`N_i \le n`), :math:`r` = ``reg_covar`` as in EM.

    Raises
    ------
    SolverFailedError
        With status ``"fit_failed"`` if a start covariance is singular (a
        degenerate cloud and ``reg_covar = 0``), as EM's own breakdown.
    """
    N, n = points.shape
    counts = np.bincount(labels, minlength=M)
    mean = points.mean(axis=0)
    d = points - mean
    cloud_cov = d.T @ d / N
    means = np.empty((M, n))
    covs = np.empty((M, n, n))
    for i in range(M):
        if counts[i] > n:
            own = points[labels == i]
            means[i] = own.mean(axis=0)
            d = own - means[i]
            covs[i] = d.T @ d / counts[i]
        else:
            means[i], covs[i] = mean, cloud_cov
    covs = symmetric_part(covs) + reg_covar * np.eye(n)
    try:
        np.linalg.cholesky(covs)
    except np.linalg.LinAlgError:
        raise SolverFailedError("mixture fit failed: a start covariance of the belief's propagated components "
                                "is singular (raise reg_covar)", "fit_failed") from None
    return GaussianMixture._trusted((counts + 1.0) / (N + M), means, covs)


def predict_ensemble(ensemble: Ensemble, dynamics, *, u=None, rng=None) -> Ensemble:
    r"""Each member through the dynamics: :math:`x_j' = f(x_j) + w_j`, :math:`w_j \sim \mathcal N(0, Q)`.

    The weights are kept.  The members go through the dynamics' batch map
    (``dynamics.f`` on the (N, n) stack: one vectorized call); process noise
    is drawn only when :math:`Q \ne 0`, from ``rng``.

    Raises
    ------
    ValueError
        On a dimension mismatch, or dynamics that are not finite at a member.
    FloatingPointError
        If the propagated members overflow float64.
    """
    _check_dynamics(ensemble, dynamics)
    X = _flow(dynamics, u)(ensemble.members)
    Q = dynamics.Q
    if np.any(Q):
        noise = check_rng(rng).standard_normal(X.shape) @ psd_factor(Q).T
        X = X + noise
    return Ensemble._wrap(X, None if ensemble.uniform else np.array(ensemble.weights))


def predict(belief, dynamics, *, method: str | None = None, u=None, unscented_params: dict | None = None,
            **monte_carlo):
    r"""Predicted belief :math:`p(x') = \int p(x' \mid x)\, p(x)\, dx` (see the module docstring).

    Parameters
    ----------
    belief : Gaussian, GaussianMixture or Ensemble
        An :class:`~wasserstein_est.Ensemble` moves member by
        member (:func:`~wasserstein_est.filtering.prediction.predict_ensemble`; ``method`` must be None, ``rng``
        draws the process noise).
    dynamics : LinearDynamics or NonlinearDynamics
    method : {"exact", "first-order", "unscented", "monte-carlo"}, optional
        Default: ``"exact"`` for :class:`LinearDynamics`, ``"unscented"``
        for :class:`NonlinearDynamics` (``"exact"`` needs linear dynamics;
        the others work for both).
    u : array-like (k,), optional
        Control input of linear dynamics with ``B``.
    unscented_params : dict, optional
        Keyword options of :func:`~wasserstein_est.unscented_transform`
        (sigma-point parameters) for ``"unscented"``.
    **monte_carlo
        For ``"monte-carlo"``: ``n_samples``, ``n_components``, ``rng`` and
        the EM options of :func:`~wasserstein_est.predict_monte_carlo`.

    Returns
    -------
    Gaussian or GaussianMixture
        Of the belief's type, weights unchanged; ``"monte-carlo"`` always
        returns a GaussianMixture of ``n_components`` components.

    Raises
    ------
    ValueError
        On a wrong belief or dynamics type, mismatched dimensions, an unknown
        method or options given to a method that takes none, a Jacobian that
        is unavailable or not finite, or an unscented covariance that is not
        PSD (a negative sigma-point weight).
    FloatingPointError
        If the predicted belief overflows float64.

    Examples
    --------
    >>> import numpy as np, wasserstein_est as we
    >>> dyn = we.LinearDynamics([[1.0, 1.0], [0.0, 1.0]], 0.1 * np.eye(2))
    >>> pred = we.predict(we.Gaussian([0.0, 1.0], np.eye(2)), dyn)  # F x, F P F^T + Q
    >>> pred.mean
    array([1., 1.])
    >>> pred.cov
    array([[2.1, 1. ],
           [1. , 1.1]])
    """
    if isinstance(belief, Ensemble):
        if method is not None or unscented_params is not None or set(monte_carlo) - {"rng"}:
            raise ValueError("an Ensemble belief is predicted member by member: pass no method or options "
                             "but rng (the process noise's random stream)")
        return predict_ensemble(belief, dynamics, u=u, rng=monte_carlo.get("rng"))
    means, covs = _components(belief)
    _check_dynamics(belief, dynamics)
    if method is None:
        method = "exact" if isinstance(dynamics, LinearDynamics) else "unscented"
    if method not in PREDICT_METHODS:
        raise ValueError(f"method must be one of {', '.join(PREDICT_METHODS)}; got {method!r}")
    if method == "monte-carlo":
        if unscented_params is not None:
            raise ValueError("unscented_params is for method='unscented'; the monte-carlo prediction takes none")
        return predict_monte_carlo(belief, dynamics, u=u, **monte_carlo).mixture
    if monte_carlo:
        raise ValueError(f"{', '.join(sorted(monte_carlo))}: options of method='monte-carlo', not {method!r}")
    if unscented_params is not None and method != "unscented":
        raise ValueError(f"unscented_params is for method='unscented', not {method!r}")
    Q = dynamics.Q
    if method == "exact":
        if not isinstance(dynamics, LinearDynamics):
            raise ValueError("method 'exact' needs LinearDynamics; for NonlinearDynamics choose first-order, "
                             "unscented or monte-carlo")
        F = dynamics.F
        b = dynamics.offset(u)
        with np.errstate(over="ignore", invalid="ignore"):  # an overflow is reported by _like
            new_means = means @ F.T if b is None else means @ F.T + b
            new_covs = symmetric_part(F @ covs @ F.T + Q)
        return _like(belief, new_means, new_covs)
    flow = _flow(dynamics, u)
    if method == "first-order":
        J = dynamics.jacobian(means)
        with np.errstate(over="ignore", invalid="ignore"):
            new_covs = symmetric_part(J @ covs @ np.swapaxes(J, -1, -2) + Q)
        return _like(belief, flow(means), new_covs)
    alpha, beta, kappa = check_unscented_params(unscented_params, belief.dim)
    new_means, ut_covs = unscented_transform_stack(flow, means, covs, alpha=alpha, beta=beta, kappa=kappa)
    new_covs = symmetric_part(ut_covs + Q)
    if not _cholesky_ok(new_covs):  # the full check decides (PSD to round-off) and names the cause
        check_covariance(new_covs, "unscented predicted covariance (a negative sigma-point weight? check alpha, "
                                   "beta, kappa)")
    return _like(belief, new_means, new_covs)


def _cholesky_ok(covs: np.ndarray) -> bool:
    """True when every matrix of ``covs`` is finite and Cholesky-factorizable (so positive definite).

    The cheap test before the eigenvalues of ``check_covariance``, which only the
    matrices it fails need (singular, indefinite or not finite ones).
    """
    if not np.isfinite(covs).all():
        return False
    try:
        np.linalg.cholesky(covs)
    except np.linalg.LinAlgError:
        return False
    return True
