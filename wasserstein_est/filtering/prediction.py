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
    (scikit-learn's ``GaussianMixture``).  The result is a mixture whatever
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
from ..types.gaussian import Gaussian, GaussianMixture, _check_n_samples
from ..models.dynamics import LinearDynamics, NonlinearDynamics
from ..errors import SolverFailedError
from ..linalg import cholesky_or_raise, psd_factor, symmetric_part
from ..models.unscented import check_unscented_params, unscented_transform

PREDICT_METHODS = ("exact", "first-order", "unscented", "monte-carlo")


@dataclass(frozen=True)
class MixtureFit:
    """A Gaussian mixture fitted by scikit-learn's EM, with its convergence record."""

    mixture: GaussianMixture  #: the fitted mixture
    converged: bool  #: EM met ``tol`` within ``max_iter`` (scikit-learn's ``converged_``)
    n_iter: int  #: EM iterations of the best initialization


@dataclass(frozen=True)
class MonteCarloPrediction:
    """The result of :func:`~wasserstein_est.predict_monte_carlo`."""

    mixture: GaussianMixture  #: the refitted M-component mixture (the predicted belief)
    particles: np.ndarray  #: the propagated samples, process noise included, (N, n), read-only
    converged: bool  #: EM converged (a non-converged fit is still returned; check this flag)
    n_iter: int  #: EM iterations
    init: str = "kmeans"  #: EM's initialization: ``init_params`` as used (``"belief"`` or scikit-learn's)


def fit_mixture(points, n_components: int, *, seed=None, reg_covar: float = 1e-6, max_iter: int = 100,
                tol: float = 1e-3, n_init: int = 1, init_params: str = "kmeans",
                init_mixture: GaussianMixture | None = None) -> MixtureFit:
    """Fit a full-covariance Gaussian mixture to points (N, n) with scikit-learn's EM.

    Parameters
    ----------
    points : ndarray (N, n)
    n_components : int
        M, at most N.
    seed : int or None
        ``random_state`` of the fit (initialization).
    reg_covar, max_iter, tol, n_init, init_params
        scikit-learn's ``GaussianMixture`` options, with its defaults.
    init_mixture : GaussianMixture, optional
        EM's starting point (scikit-learn's ``weights_init``, ``means_init``
        and ``precisions_init``; ``init_params`` is then not used, and
        ``n_init`` > 1 repeats the same start).  It must have
        ``n_components`` components of dimension n and positive definite
        covariances.

    Returns
    -------
    MixtureFit
        Non-convergence is recorded in ``converged`` (scikit-learn's
        ``ConvergenceWarning`` is not re-issued).

    Raises
    ------
    ValueError
        If ``n_components`` is not a positive integer at most N, or an EM
        option is invalid (scikit-learn's message).
    SolverFailedError
        With status ``"fit_failed"`` when EM breaks down (e.g. a component's
        covariance becomes ill-defined).
    """
    from sklearn.exceptions import ConvergenceWarning  # loaded on first use
    from sklearn.mixture import GaussianMixture as SkGaussianMixture

    N = points.shape[0]
    if isinstance(n_components, bool) or not isinstance(n_components, (int, np.integer)) or not 1 <= n_components <= N:
        raise ValueError(f"n_components must be an integer between 1 and the number of samples {N}; "
                         f"got {n_components!r}")
    check_em_options(reg_covar=reg_covar, max_iter=max_iter, tol=tol, n_init=n_init, init_params=init_params)
    start = {}
    if init_mixture is not None:
        if not isinstance(init_mixture, GaussianMixture) or init_mixture.n_components != n_components \
                or init_mixture.dim != points.shape[1]:
            raise ValueError(f"init_mixture must be a GaussianMixture of n_components = {n_components} components "
                             f"of dimension {points.shape[1]}; got {init_mixture!r}")
        L_inv = np.linalg.inv(cholesky_or_raise(init_mixture.covs, "init_mixture.covs"))
        start = {"weights_init": init_mixture.weights, "means_init": init_mixture.means,
                 "precisions_init": np.swapaxes(L_inv, -1, -2) @ L_inv}  # P^-1 = L^-T L^-1
    gmm = SkGaussianMixture(int(n_components), covariance_type="full", reg_covar=reg_covar, max_iter=max_iter,
                            tol=tol, n_init=n_init, init_params=init_params, random_state=seed, **start)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ConvergenceWarning)  # recorded in MixtureFit.converged instead
            gmm.fit(points)
    except ValueError as exc:
        if "ill-defined" not in str(exc) and "singleton" not in str(exc):
            raise  # a bad option: scikit-learn's own message
        raise SolverFailedError(f"mixture fit failed: {exc}", "fit_failed") from None
    return MixtureFit(GaussianMixture.from_sklearn(gmm), bool(gmm.converged_), int(gmm.n_iter_))


#: EM initializations of scikit-learn's GaussianMixture (``init_params``).
EM_INITS = ("kmeans", "k-means++", "random", "random_from_data")


def check_em_options(*, reg_covar, max_iter, tol, n_init, init_params, extra_inits: tuple = ()) -> None:
    """The EM options of :func:`fit_mixture`, checked here so that errors name our arguments.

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
    for name, v in (("max_iter", max_iter), ("n_init", n_init)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
            raise ValueError(f"{name} must be a positive integer; got {v!r}")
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
                        init_params: str = "kmeans") -> MonteCarloPrediction:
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
    N = _check_n_samples(n_samples)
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
                      init_mixture=start)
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
    out = [unscented_transform(flow, mu, P, alpha=alpha, beta=beta, kappa=kappa) for mu, P in zip(means, covs)]
    new_covs = symmetric_part(np.stack([P for _, P in out]) + Q)
    check_covariance(new_covs, "unscented predicted covariance (a negative sigma-point weight? check alpha, "
                               "beta, kappa)")
    return _like(belief, np.stack([mu for mu, _ in out]), new_covs)
