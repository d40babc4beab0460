r"""A whole trajectory: :func:`~wasserstein_est.run_filter` alternates :func:`~wasserstein_est.predict` and an update.

For measurements :math:`y_0, \dots, y_{T-1}` the loop is (FilterPy's
``batch_filter`` order; ``update_first=True`` swaps the two lines)

.. math::

    p(x_k \mid y_{<k}) &= \textstyle\int p(x_k \mid x_{k-1})\, p(x_{k-1} \mid y_{<k})\, dx_{k-1}
        \quad \text{(predict, dynamics } k\text{)}, \\
    p(x_k \mid y_{\le k}) &= \mathcal U\big(p(x_k \mid y_{<k}), y_k\big)
        \quad \text{(update, sensor } k\text{)},

where the update :math:`\mathcal U` is the Kalman update (Theorem 1), the
Gaussian Sum Filter (Theorem 2, Algorithm 1), nGSF (Algorithm 2), or any
function with the same signature.  A step without a measurement (a ``None``
or all-NaN row of ``ys``) is a prediction only.  The log-likelihood of the
data is :math:`\sum_k \log p(y_k \mid y_{<k})`, each term the predictive
density of :math:`y_k` that the update computes (the innovation Gaussian
:math:`\mathcal N(y_k; C x, S)` of the Kalman update, the mixture
:math:`\sum_i \lambda_i \mathcal N(y_k; C x_i, S_i)` of the GSF).

The update protocol
-------------------
An update is a callable ``update(prior, meas, y, **kwargs)`` returning either

- the posterior itself (a ``Gaussian`` or ``GaussianMixture``), or
- an object with an attribute ``posterior`` and, optionally,
  ``log_likelihood`` (float, :math:`\log p(y \mid \text{past})`) and
  ``status`` (str, a solver's status).

:data:`UPDATES` maps the built-in names to such callables; a new estimator
plugs in with one entry there, or is passed to :func:`~wasserstein_est.run_filter` directly.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from typing import Callable

import numpy as np

from .._validation import as_real_array, check_array, check_rng, freeze
from ..types.ensemble import Ensemble
from ..types.gaussian import Gaussian, GaussianMixture
from ..errors import AngleWarning
from ..models.dynamics import LinearDynamics, NonlinearDynamics
from ..updates.gsf import gsf_result, gsf_step, update_from_part
from ..updates.kalman import (FAST_RANGE, KalmanStep, covariance_part_batch, fast_covariance_part, fast_mean_part,
                              fast_y, check_linearization, diffuse_start, kalman_step, run_diffuse_head)
from ..models.measurement import LinearMeasurement
from ..models.nonlinear import NonlinearMeasurement
from ..linalg import cholesky_or_raise, symmetric_part
from .prediction import predict
from ..updates.robust.update import kl_robust_update, wdr_update
from ..updates.ensemble.enkf import enkf_update
from ..updates.ensemble.etpf import etpf_update
from ..updates.ensemble.hybrid import hybrid_etpf_update
from ..updates.ensemble.pf import pf_update
from ..updates.w2map import w2map_update


def _ngsf(prior, meas, y, **kwargs):
    """:func:`~wasserstein_est.ngsf_update`, imported on first use (it loads CasADi)."""
    from ..programs.ngsf import ngsf_update

    return ngsf_update(prior, meas, y, **kwargs)


#: Update name -> ``update(prior, meas, y, **kwargs)`` (see the module docstring for the protocol).
UPDATES: dict[str, Callable] = {
    "kalman": kalman_step,  # Gaussian prior; .posterior, .log_likelihood
    "gsf": gsf_step,  # GaussianMixture prior; .posterior, .log_likelihood
    "ngsf": _ngsf,  # GaussianMixture prior; .posterior, .status (no likelihood)
    "wdr": wdr_update,  # Gaussian prior, rho=...; Wasserstein robust (WKF); .posterior, .status, nominal .log_likelihood
    "kl_robust": kl_robust_update,  # Gaussian prior, c=...; KL-robust (rkalman.m); .posterior, nominal .log_likelihood
    "w2map": w2map_update,  # W2-to-Dirac map fitted on joint samples (w2map.py); .posterior, .log_likelihood, .status
    # ensemble updates (Ensemble prior; rng=... is one stream for the whole run)
    "enkf": enkf_update,  # EnKF, variant="sqrt" (ETKF) or "pertobs", inflation, rotate, localization (LETKF)
    "pf": pf_update,  # bootstrap PF: threshold (NER), regularization (reg)
    "etpf": etpf_update,  # ensemble transform particle filter: method, epsilon, rejuvenation, second_order, localization
    "hybrid_etpf": hybrid_etpf_update,  # ETPF with R/alpha then ETKF with R/(1-alpha)
}

#: The updates that take an Ensemble prior (and an ``rng`` keyword).
ENSEMBLE_UPDATES = frozenset({enkf_update, pf_update, etpf_update, hybrid_etpf_update})


@dataclass(frozen=True)
class UpdateOutcome:
    """One update's result in the protocol's terms."""

    posterior: Gaussian | GaussianMixture | Ensemble
    log_likelihood: float | None  #: log p(y | past), when the update defines it
    status: str | None  #: the solver's status, when the update has a solver
    result: object  #: what the update returned


def resolve_update(update) -> Callable:
    """The update callable for a name in :data:`UPDATES` or a callable.

    Raises
    ------
    ValueError
        If ``update`` is neither a known name nor callable.
    """
    if isinstance(update, str):
        try:
            return UPDATES[update]
        except KeyError:
            raise ValueError(f"update must be one of {', '.join(sorted(UPDATES))} or a callable; "
                             f"got {update!r}") from None
    if not callable(update):
        raise ValueError(f"update must be one of {', '.join(sorted(UPDATES))} or a callable; "
                         f"got {type(update).__name__}")
    return update


#: The belief type each built-in update takes, and the update to suggest for the other type.
_BELIEF_OF_UPDATE = {"kalman": "Gaussian", "wdr": "Gaussian", "kl_robust": "Gaussian", "gsf": "GaussianMixture",
                     "ngsf": "GaussianMixture"}


def check_update_belief(update, belief) -> None:
    """Refuse a built-in update name given a prior of the other belief type, naming the update that takes it.

    Raises
    ------
    ValueError
        ``update="kalman"`` (``"wdr"``, ``"kl_robust"``) with a GaussianMixture belief (use ``"gsf"``
        or ``"ngsf"``), or ``update="gsf"`` (``"ngsf"``) with a Gaussian (use ``"kalman"``).
    """
    wanted = _BELIEF_OF_UPDATE.get(update) if isinstance(update, str) else None
    got = type(belief).__name__
    if wanted is None or isinstance(belief, GaussianMixture if wanted == "GaussianMixture" else Gaussian):
        return
    if wanted == "Gaussian":
        fix = "pass update='gsf' (or 'ngsf') for a mixture belief, or reduce it to one Gaussian first"
    else:
        fix = ("pass update='kalman' for a Gaussian belief, or make it a one-component mixture: "
               "GaussianMixture([1.0], [g.mean], [g.cov])")
    raise ValueError(f"update={update!r} takes a {wanted} belief; got a {got}: {fix}")


def required_keywords(update: Callable) -> list[str]:
    """The parameters of ``update(prior, meas, y, ...)`` beyond the first three that have no default."""
    import inspect

    try:
        params = list(inspect.signature(update).parameters.values())
    except (TypeError, ValueError):  # a builtin or C callable without a signature: nothing to check
        return []
    if any(p.kind is p.VAR_POSITIONAL for p in params[:3]):
        return []
    return [p.name for p in params[3:] if p.default is p.empty and p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)]


def check_update_kwargs(update, upd: Callable, update_kwargs: dict) -> None:
    """Refuse a call of ``run_filter`` that lacks an argument the update needs, naming the fix.

    Raises
    ------
    ValueError
        E.g. ``update="wdr"`` without ``rho``: "pass rho= to run_filter (it forwards its other
        keyword arguments to the update)".
    """
    missing = [k for k in required_keywords(upd) if k not in update_kwargs]
    if not missing:
        return
    name = repr(update) if isinstance(update, str) else getattr(upd, "__name__", type(upd).__name__)
    given = ", ".join(sorted(update_kwargs)) or "none"
    example = ", ".join(f"{k}=..." for k in missing)
    raise ValueError(f"update={name} needs {', '.join(missing)}: pass {example} to run_filter, which forwards "
                     f"its other keyword arguments to every update call (update keywords given: {given})")


def apply_update(update: Callable, prior, meas, y, **kwargs) -> UpdateOutcome:
    """Call ``update(prior, meas, y, **kwargs)`` and read its result by the protocol.

    Raises
    ------
    ValueError
        If the update returns neither a belief nor an object with a belief
        as ``.posterior``.
    """
    result = update(prior, meas, y, **kwargs)
    if isinstance(result, (Gaussian, GaussianMixture, Ensemble)):
        return UpdateOutcome(result, None, None, result)
    post = getattr(result, "posterior", None)
    if not isinstance(post, (Gaussian, GaussianMixture, Ensemble)):
        raise ValueError(f"update must return a Gaussian, a GaussianMixture, an Ensemble or an object whose "
                         f".posterior is one; got {type(result).__name__}")
    ll = getattr(result, "log_likelihood", None)
    status = getattr(result, "status", None)
    return UpdateOutcome(post, None if ll is None else float(ll), None if status is None else str(status), result)


@dataclass(frozen=True)
class FilterRun:
    """The result of :func:`~wasserstein_est.run_filter` over T steps (arrays read-only)."""

    posteriors: tuple  #: belief after step k (the prediction where there was no measurement)
    priors: tuple  #: belief before the update of step k
    means: np.ndarray  #: posterior means (T, n) (moment-matched for mixtures)
    covs: np.ndarray  #: posterior covariances (T, n, n) (moment-matched for mixtures)
    measured: np.ndarray  #: (T,) bool, whether step k had a measurement
    log_likelihoods: np.ndarray | None  #: (T,) log p(y_k | y_<k), 0 where unmeasured; None if the update has none
    log_likelihood: float | None  #: the sum of log_likelihoods (log p(y_0, ..., y_T-1)), or None
    statuses: tuple  #: per step the update's solver status, None where it has none or there was no update
    results: tuple  #: per step what the update returned, None where there was no measurement


def _schedule(model, name: str, T: int, kinds: tuple) -> Callable:
    """A function k -> model for a constant model, a sequence of T models or a callable of k."""
    label = " or ".join(k.__name__ for k in kinds)
    if isinstance(model, kinds):
        return lambda k: model
    if isinstance(model, (list, tuple)):
        if len(model) != T:
            raise ValueError(f"{name} as a sequence must hold one model per step of ys ({T}); got {len(model)}")
        seq = tuple(model)
    elif callable(model):
        seq = None
    else:
        raise ValueError(f"{name} must be a {label}, a sequence of them (one per step) or a callable k -> model; "
                         f"got {type(model).__name__}")

    def at(k: int):
        m = seq[k] if seq is not None else model(k)
        if not isinstance(m, kinds):
            where = f"{name}[{k}]" if seq is not None else f"{name}({k})"
            raise ValueError(f"{where} must be a {label}; got {type(m).__name__}")
        return m

    return at


def _rows(values, name: str) -> list:
    """Rows of ``ys`` (or controls): None for a missing one (None or all NaN), else a float array."""
    if isinstance(values, np.ndarray) and values.dtype != object:
        arr = as_real_array(values, name)
        if arr.ndim == 1:
            arr = arr[:, None]  # (T,): one scalar per step
        elif arr.ndim == 3 and arr.shape[2] == 1:
            arr = arr[:, :, 0]  # (T, m, 1): FilterPy's column vectors stacked
        if arr.ndim != 2:
            raise ValueError(f"{name} must have shape (T, m), (T, m, 1) (column vectors) or (T,) for scalars; "
                             f"got {values.shape}")
        nan = np.isnan(arr)  # vectorized: one pass over all rows
        missing = nan.all(axis=1)
        partly = np.flatnonzero(nan.any(axis=1) & ~missing)
        if partly.size:
            raise ValueError(f"{name}[{partly[0]}] is partly NaN; a row is all NaN (no measurement) or finite")
        if not len(arr):
            raise ValueError(f"{name} must have at least one row; got none")
        return [None if m else r for m, r in zip(missing.tolist(), arr)]
    else:
        try:
            seq = list(values)
        except TypeError:
            raise ValueError(f"{name} must be a (T, m) array or a sequence of rows (None for a missing one); "
                             f"got {type(values).__name__}") from None
        try:
            rows = [None if r is None else _column_as_row(np.atleast_1d(as_real_array(r, f"{name}[{k}]")))
                    for k, r in enumerate(seq)]
        except ValueError as exc:
            raise ValueError(f"{name} must be a (T, m) array or a sequence of rows (None for a missing one); "
                             f"{exc}") from None
    if not rows:
        raise ValueError(f"{name} must have at least one row; got none")
    out = []
    for k, r in enumerate(rows):
        if r is not None and np.all(np.isnan(r)):
            r = None
        elif r is not None and np.any(np.isnan(r)):
            raise ValueError(f"{name}[{k}] is partly NaN; a row is all NaN (no measurement) or finite")
        out.append(r)
    return out


def _column_as_row(r: np.ndarray) -> np.ndarray:
    """A column vector (m, 1) (FilterPy's measurement shape) as the row (m,); any other shape unchanged."""
    return r[:, 0] if r.ndim == 2 and r.shape[1] == 1 else r


#: :func:`angle_like_outputs`: an innovation farther than this many predicted standard deviations...
ANGLE_FAR_SIGMA = 5.0
#: ... that wrapping to [-pi, pi) brings within this many is taken for a forgotten angle.
ANGLE_NEAR_SIGMA = 3.0


def angle_like_outputs(meas, prior, y) -> list[tuple[int, float]]:
    r"""Outputs of a sensor without ``angles`` whose innovation looks like an angle past :math:`\pm\pi`.

    With the first-order prediction :math:`\hat y = g(\bar x)`, :math:`S = J P J^T + R`
    (:math:`\bar x, P` the prior's mean and covariance, :math:`J` the Jacobian at
    :math:`\bar x`), output :math:`j` is flagged when :math:`|\nu_j| > \pi` for
    :math:`\nu = y - \hat y`, :math:`|\nu_j| > 5 \sqrt{S_{jj}}` (implausible as it is) and
    :math:`|\operatorname{wrap}(\nu_j)| \le 3 \sqrt{S_{jj}}` (plausible once wrapped to
    :math:`[-\pi, \pi)`): a bearing crossing :math:`\pm 180^\circ` on a sensor that
    subtracts it as a plain number.

    Returns
    -------
    list of (int, float)
        ``(j, nu_j)`` per flagged output; empty for a linear sensor or one with
        ``angles`` (or a ``residual``).
    """
    if not isinstance(meas, NonlinearMeasurement) or meas.wraps:
        return []
    g, J = meas.evaluate(prior.mean[None])
    nu = y - g[0]
    far = np.abs(nu) > math.pi
    if not far.any():
        return []
    sd = np.sqrt(np.maximum(np.einsum("ij,jk,ik->i", J[0], prior.cov, J[0]) + np.diag(meas.R), 0.0))
    wrapped = np.mod(nu + math.pi, 2 * math.pi) - math.pi
    flag = far & (np.abs(nu) > ANGLE_FAR_SIGMA * sd) & (np.abs(wrapped) <= ANGLE_NEAR_SIGMA * sd)
    return [(int(j), float(nu[j])) for j in np.flatnonzero(flag)]


def _warn_angle(k: int, flagged: list) -> None:
    j, nu = flagged[0]
    warnings.warn(
        f"ys[{k}]: output {j} of the sensor differs from its prediction by {nu:.4g}, about {nu / (2 * math.pi):.2g} "
        f"turn(s), and is {abs(nu):.3g} > pi: if it is an angle in radians, declare it with "
        f"NonlinearMeasurement(..., angles=[{j}]) or use a ready sensor (we.BearingRange2D, we.BearingOnly2D, ...); "
        "without it the innovation is not wrapped and the filter can diverge (warned once per run)",
        AngleWarning, stacklevel=3)


def _predict_options(method, options: dict | None) -> dict:
    opts = dict(options or {})
    if method == "monte-carlo" or "rng" in opts:
        opts["rng"] = check_rng(opts.get("rng"))  # one stream for the whole run (an int would re-seed each step)
    return opts


def run_filter(belief, dynamics, meas, ys, *, update="kalman", predict_method: str | None = None,
               update_first: bool = False, controls=None, predict_options: dict | None = None,
               progress: Callable[[int, int], None] | None = None, **update_kwargs) -> FilterRun:
    r"""Run predict/update over the measurements ``ys``.

    .. math::

        p(x_k \mid y_{<k}) = \textstyle\int p(x_k \mid x_{k-1})\, p(x_{k-1} \mid y_{<k})\, dx_{k-1},
        \qquad p(x_k \mid y_{\le k}) = \mathcal U\big(p(x_k \mid y_{<k}), y_k\big),

    the prediction by :func:`~wasserstein_est.predict` and the update
    :math:`\mathcal U` by ``update``; the log-likelihood is
    :math:`\sum_k \log p(y_k \mid y_{<k})` over the measured steps.

    Parameters
    ----------
    belief : Gaussian, GaussianMixture, Ensemble, GaussianTrials or MixtureTrials
        The belief before step 0 (before its prediction; with
        ``update_first=True``, the prior of the first update).  An
        :class:`~wasserstein_est.Ensemble` is predicted member by
        member and goes with the ensemble updates (``"enkf"``, ``"pf"``,
        ``"etpf"``, ``"hybrid_etpf"``); pass ``rng=`` (one stream for the run)
        and ``predict_options={"rng": ...}`` for process noise.  Stacked
        trials (:mod:`wasserstein_est.filtering.trials`) run
        :func:`~wasserstein_est.run_filter_trials` and return its
        :class:`~wasserstein_est.TrialsRun`.
    dynamics : LinearDynamics, NonlinearDynamics, a sequence of T of them, or a callable k -> one
        Step k predicts with ``dynamics[k]`` (time-varying F and Q).  With
        ``update_first=True`` it moves the belief from step k to k + 1 (the
        last one is unused).
    meas : LinearMeasurement, NonlinearMeasurement, a sequence of T of them, or a callable k -> one
        Step k updates with ``meas[k]`` (time-varying C and R).
    ys : array-like (T, m), (T, m, 1), or (T,) for a scalar sensor, or a sequence of T rows
        ``None`` or an all-NaN row means no measurement at that step.  Column
        vectors (m, 1), FilterPy's measurement shape, are read as rows (m,).
    update : str or callable
        A name in :data:`UPDATES` (``"kalman"``, ``"gsf"``, ``"ngsf"``,
        ``"w2map"``, ``"wdr"``, ``"kl_robust"``; for ensembles ``"enkf"``,
        ``"pf"``, ``"etpf"``, ``"hybrid_etpf"``) or
        any ``update(prior, meas, y, **kwargs)`` (the update protocol).
    predict_method : str, optional
        ``method`` of :func:`~wasserstein_est.predict` (default:
        exact for linear, unscented for nonlinear dynamics).
    update_first : bool, default False
        Update with :math:`y_k` before predicting (the belief is then the
        prior at the time of the first measurement).
    controls : array-like (T, k) or a sequence of T rows, optional
        Control inputs :math:`u_k` of linear dynamics with ``B`` (``None``
        rows: no input).
    predict_options : dict, optional
        Further options of :func:`~wasserstein_est.predict` (``unscented_params``; for Monte Carlo
        ``n_samples``, ``n_components``, ``rng``, EM options).  ``rng`` is
        turned into one Generator for the whole run.
    progress : callable, optional
        ``progress(k, T)``, called after each step k = 1, ..., T of the general loop (every update
        but the Kalman fast path, which runs at ~10-40 us a step and does not call it): a way to watch a
        long run of a costly update (see Notes), e.g. ``progress=lambda k, T: k % 1000 or print(k, T)``.
        What it returns is ignored; an exception it raises stops the run.
    **update_kwargs
        Passed to every update call (e.g. ``linearization="first-order"``,
        ``covariance_form``, ``trust_region``; ``rho=`` for ``"wdr"``, ``c=``
        for ``"kl_robust"``, which require them).

    Returns
    -------
    FilterRun
        (:class:`~wasserstein_est.TrialsRun` for stacked trials.)

    Raises
    ------
    ValueError
        On a bad ``ys`` (no rows, partly-NaN rows, a row of the wrong width
        for its sensor, named ``ys[k]``), a schedule of the wrong length or
        type, an unknown update name, an update given the other belief type
        (the message names the update that takes it), a keyword the update
        requires and that is missing (e.g. ``rho`` of ``"wdr"``), or any error
        of predict or the update.

    Notes
    -----
    A Gaussian belief with :class:`~wasserstein_est.LinearDynamics`, :class:`~wasserstein_est.LinearMeasurement`
    (constant, or a schedule of them) and ``update="kalman"`` runs a fast loop on
    arrays validated once (equal to the general loop to round-off; any step
    outside its benign range runs the general, guarded functions).  So does a
    GaussianMixture with constant linear models and ``update="gsf"`` (Joseph
    form): the component covariances' recursion is data-free and is reused
    once it repeats (equal to the general loop bit for bit).

    Vague priors.  With the Kalman update, a Gaussian prior that is vague
    against the sensor (a whitened sensor row sees a variance 1e4 times its
    noise, or the prior's variances span 1e8:
    :func:`~wasserstein_est.updates.kalman.diffuse_start`), e.g. ``P0 = 1e16 * P``,
    starts in the exact two-part form :math:`\kappa A A^T + P_*`
    (:func:`~wasserstein_est.updates.kalman.run_diffuse_head`, Koopman and Durbin's
    univariate diffuse treatment with no :math:`1/\kappa` term dropped), so the
    filter equals the exact one at the finite prior (to ~1e-15 at
    :math:`10^{16}` to :math:`10^{100}`; the plain recursion was off by 2 at 1e16).
    Limit: a diffuse direction whose variance is below 1e-24 of the largest
    within a non-diagonal prior is taken for round-off.

    The update's ``log_likelihood`` must be a finite float or None: a NaN or
    inf from a user update is refused (ValueError naming the step).

    Cost per step (2-D state, scalar sensor, one core; ``benchmarks/bench_long_runs.py``, which prints the
    current numbers), as multiples of the Kalman fast path's (~20-60 us, by load): ``"gsf"`` (5
    components) ~2.3x, ``"wdr"`` ~3x, ``"kl_robust"`` ~5x, nonlinear dynamics (unscented prediction)
    ~9x; ``"ngsf"`` ~70x (an NLP per step, ~60 % of it in Ipopt) and ``"w2map"`` ~300x (a map fitted on
    joint samples per step).  So 1e5 steps take seconds to a minute for the first group and from
    several minutes (nGSF) to about an hour (W2 map) for the last two: pass ``progress`` to watch them.

    Examples
    --------
    >>> import numpy as np, wasserstein_est as we
    >>> dyn = we.LinearDynamics([[1.0, 1.0], [0.0, 1.0]], 0.01 * np.eye(2))
    >>> meas = we.LinearMeasurement([[1.0, 0.0]], [[0.5]])
    >>> run = we.run_filter(we.Gaussian([0.0, 1.0], np.eye(2)), dyn, meas, [[1.1], None, [2.9]])
    >>> run.means.shape, bool(run.measured[1])
    ((3, 2), False)
    >>> round(run.log_likelihood, 4) == round(float(np.sum(run.log_likelihoods)), 4)
    True
    """
    from .trials import GaussianTrials, MixtureTrials, run_filter_trials

    if isinstance(belief, (GaussianTrials, MixtureTrials)):
        wanted = "kalman" if isinstance(belief, GaussianTrials) else "gsf"
        if update != wanted or predict_method not in (None, "exact") or controls is not None or predict_options \
                or update_kwargs or progress is not None:
            raise ValueError(f"a {type(belief).__name__} belief runs the batched path: update={wanted!r}, linear "
                             "dynamics and sensor, no controls, predict or update options, no progress")
        return run_filter_trials(belief, dynamics, meas, ys, update_first=update_first)
    if not isinstance(belief, (Gaussian, GaussianMixture, Ensemble)):
        raise ValueError(f"belief must be a Gaussian, a GaussianMixture or an Ensemble; got {type(belief).__name__}")
    if not isinstance(update_first, bool):
        raise ValueError(f"update_first must be True or False; got {update_first!r}")
    if progress is not None and not callable(progress):
        raise ValueError(f"progress must be a callable progress(k, T) or None; got {type(progress).__name__}")
    upd = resolve_update(update)
    check_update_kwargs(update, upd, update_kwargs)
    rows = _rows(ys, "ys")
    T = len(rows)
    dyn_at = _schedule(dynamics, "dynamics", T, (LinearDynamics, NonlinearDynamics))
    meas_at = _schedule(meas, "meas", T, (LinearMeasurement, NonlinearMeasurement))
    us = [None] * T
    if controls is not None:
        us = _rows(controls, "controls")
        if len(us) != T:
            raise ValueError(f"controls must have one row per step of ys ({T}); got {len(us)}")
    opts = _predict_options(predict_method, predict_options)
    if upd in ENSEMBLE_UPDATES and "rng" in update_kwargs:
        update_kwargs["rng"] = check_rng(update_kwargs["rng"])  # one stream for the whole run
    head = None
    if upd is kalman_step and type(belief) is Gaussian and predict_method in (None, "exact") and not opts \
            and set(update_kwargs) <= {"covariance_form", "linearization", "unscented_params"} \
            and diffuse_start(belief, meas_at(0)):
        _check_kalman_options(**update_kwargs)
        head = run_diffuse_head(belief, dyn_at, meas_at, rows, us, update_first)
        belief = head.belief
        if head.start == T:
            return _filter_run(*head.lists, rows)
    start = 0 if head is None else head.start
    linear = None
    if (upd is kalman_step and type(belief) is Gaussian and controls is None and predict_method in (None, "exact")
            and not opts and set(update_kwargs) <= {"covariance_form", "linearization", "unscented_params"}):
        linear = _linear_schedule(belief.dim, dynamics, meas, dyn_at, meas_at, start, T, update_first)
    if linear is not None:
        run = _run_linear_kalman(belief, *linear, rows[start:], update_first, **update_kwargs)
        if head is None:
            return run
        return _filter_run([*head.lists[0], *run.priors], [*head.lists[1], *run.posteriors],
                           [*head.lists[2], *run.log_likelihoods.tolist()], [*head.lists[3], *run.statuses],
                           [*head.lists[4], *run.results], rows)
    if (head is None and upd is wdr_update and type(belief) is Gaussian and type(dynamics) is LinearDynamics
            and type(meas) is LinearMeasurement and controls is None and predict_method in (None, "exact")
            and belief.dim == dynamics.dim_state == meas.dim_state and not opts):
        return _run_linear_wdr(belief, dynamics, meas, rows, update_first, progress, **update_kwargs)
    if (head is None and upd is gsf_step and type(belief) is GaussianMixture and type(dynamics) is LinearDynamics
            and type(meas) is LinearMeasurement and controls is None and predict_method in (None, "exact")
            and belief.dim == dynamics.dim_state == meas.dim_state and not opts
            and update_kwargs.get("covariance_form", "joseph") == "joseph"
            and set(update_kwargs) <= {"covariance_form", "linearization", "unscented_params"}):
        check_linearization(meas, update_kwargs.get("linearization", "unscented"))
        return _run_linear_gsf(belief, dynamics, meas, rows, update_first, progress, **update_kwargs)

    def step_predict(b, k):
        return predict(b, dyn_at(k), method=predict_method, u=us[k], **opts)

    priors, posts, lls, statuses, results = ([], [], [], [], []) if head is None else head.lists
    angle_warned = False
    for k in range(start, T):
        prior = belief if update_first else step_predict(belief, k)
        m_k = meas_at(k)
        if rows[k] is None:
            post, ll, status, res = prior, 0.0, None, None
        else:
            try:
                y = m_k.check_y(rows[k])
            except ValueError as exc:
                raise ValueError(f"ys[{k}]: {exc}") from None
            check_update_belief(update, prior)  # the prior: a Monte Carlo prediction turns a Gaussian into a mixture
            if not angle_warned and (flagged := angle_like_outputs(m_k, prior, y)):
                _warn_angle(k, flagged)
                angle_warned = True
            out = apply_update(upd, prior, m_k, y, **update_kwargs)
            post, ll, status, res = out.posterior, out.log_likelihood, out.status, out.result
            if ll is not None and not math.isfinite(ll):
                raise ValueError(f"the update returned a log-likelihood of {ll} at step {k}; an update's "
                                 "log_likelihood must be a finite float (log p(y_k | y_<k)) or None")
        priors.append(prior)
        posts.append(post)
        lls.append(ll)
        statuses.append(status)
        results.append(res)
        belief = step_predict(post, k) if update_first and k < T - 1 else post
        if progress is not None:
            progress(k + 1, T)
    return _filter_run(priors, posts, lls, statuses, results, rows)


def _filter_run(priors, posts, lls, statuses, results, rows) -> FilterRun:
    """The :class:`FilterRun` of per-step lists."""
    T = len(rows)
    means = freeze(np.stack([p.mean for p in posts]))
    covs = freeze(np.stack([p.cov for p in posts]))
    measured = freeze(np.array([r is not None for r in rows]))
    if any(v is None for v in lls):
        ll_arr, total = None, None
    else:
        ll_arr = freeze(np.array(lls, dtype=float))
        total = float(np.sum(ll_arr))
    return FilterRun(tuple(posts), tuple(priors), means, covs, measured, ll_arr, total, tuple(statuses[:T]),
                     tuple(results))


def _check_kalman_options(covariance_form: str = "joseph", linearization: str = "unscented",
                          unscented_params: dict | None = None) -> None:
    if covariance_form not in ("joseph", "standard"):
        raise ValueError(f"covariance_form must be 'joseph' or 'standard'; got {covariance_form!r}")
    check_linearization(None, linearization)


def _run_linear_wdr(belief: Gaussian, dynamics: LinearDynamics, meas: LinearMeasurement, rows: list,
                    update_first: bool, progress=None, *, rho, method: str = "frank-wolfe", warm_start=None,
                    unconverged: str = "sdp", **options) -> FilterRun:
    """:func:`run_filter` for a Gaussian, constant linear dynamics and sensor and the Wasserstein update.

    The same recursion as the general loop with :func:`~wasserstein_est.wdr_update`, on arrays
    validated once (the options, ``rho``, the model); the nominal joint of each step is built here and not
    re-validated, and each Frank-Wolfe solve is warm-started from the previous step's gain (``warm_start``
    for the first).  A warm start changes only the path: each step meets the same certified tolerance, and
    an unconverged step falls back or raises as in ``wdr_update`` (its status says so).
    """
    from ..updates.robust.update import check_nonnegative, check_wdr_options, wdr_step

    n, m = belief.dim, meas.dim_meas
    rho_f = check_nonnegative(rho, "rho", "the W2 radius")
    opts = check_wdr_options(method, {**{k: None for k in ("tol", "max_iter", "step", "solver")}, **options,
                                      "warm_start": warm_start}, unconverged)
    unknown = set(options) - {"tol", "max_iter", "step", "solver"}
    if unknown:
        raise ValueError(f"unknown option(s) of the Wasserstein update: {', '.join(sorted(unknown))}")
    G = None if warm_start is None else check_array(warm_start, "warm_start", shape=(n, m))
    F, Q, C, R = dynamics.F, dynamics.Q, meas.C, meas.R
    T = len(rows)
    priors, posts, lls, statuses, results = [None] * T, [None] * T, [0.0] * T, [None] * T, [None] * T
    x, P = belief.mean, belief.cov
    P = 0.5 * (P + P.T)
    for k in range(T):
        if not update_first or k > 0:
            x, P = F @ x, F @ P @ F.T + Q
            P = 0.5 * (P + P.T)
            if not (np.isfinite(x).all() and np.isfinite(P).all()):
                raise ValueError(f"step {k}: the prediction is not finite (the dynamics diverge)")
        prior = Gaussian._wrap(x, P)
        priors[k] = prior
        if rows[k] is None:
            posts[k] = prior
            if progress is not None:
                progress(k + 1, T)
            continue
        try:
            y = meas.check_y(rows[k])
        except ValueError as exc:
            raise ValueError(f"ys[{k}]: {exc}") from None
        PCt = P @ C.T
        mu = np.concatenate([x, C @ x])
        Sigma = np.empty((n + m, n + m))
        Syy = C @ PCt + R
        Sigma[:n, :n], Sigma[:n, n:], Sigma[n:, :n], Sigma[n:, n:] = P, PCt, PCt.T, 0.5 * (Syy + Syy.T)
        _check_wdr_pd(Sigma, k)
        out = wdr_step(x, mu, Sigma, y, rho_f, method, opts, G if method == "frank-wolfe" else None, unconverged)
        G = out.gain
        posts[k], lls[k], statuses[k], results[k] = out.posterior, out.log_likelihood, out.status, out
        x, P = out.posterior.mean, out.posterior.cov
        if progress is not None:
            progress(k + 1, T)
    means = freeze(np.stack([p.mean for p in posts]))
    covs = freeze(np.stack([p.cov for p in posts]))
    measured = freeze(np.array([r is not None for r in rows]))
    ll_arr = freeze(np.array(lls, dtype=float))
    return FilterRun(tuple(posts), tuple(priors), means, covs, measured, ll_arr, float(np.sum(ll_arr)),
                     tuple(statuses), tuple(results))


def _run_linear_gsf(belief: GaussianMixture, dynamics: LinearDynamics, meas: LinearMeasurement, rows: list,
                    update_first: bool, progress=None, **update_kwargs) -> FilterRun:
    """:func:`run_filter` for a mixture, constant linear dynamics and sensor and the GSF update (Joseph form).

    The general loop's recursion, on arrays validated once: the prediction :math:`F x_i`,
    :math:`F P_i F^T + Q` as :func:`~wasserstein_est.predict` computes it, and the update by
    :func:`~wasserstein_est.updates.gsf.update_from_part`.  The covariance recursion of the components does
    not depend on the data, so each distinct stack of posterior covariances' prediction and each distinct
    stack of prior covariances' covariance part (:func:`~wasserstein_est.updates.kalman.covariance_part_batch`)
    is kept by its bytes (up to :data:`_REUSE_LIMIT` of each; the recursion reaches a floating-point fixed
    point or short cycle) and reused: the numbers are those of recomputing, bit for bit.  A step the kernel
    declines (a component out of its range, a measurement :data:`~wasserstein_est.updates.gsf.FAR_SIGMA`
    standard deviations from every component) runs :func:`~wasserstein_est.gsf_step`, guarded, and a
    prediction that is not finite runs :func:`~wasserstein_est.predict`, which raises.  Per-step records as
    the general loop's.
    """
    F, Q, C, R = dynamics.F, dynamics.Q, meas.C, meas.R
    T = len(rows)
    priors, posts, lls, statuses, results = [None] * T, [None] * T, [0.0] * T, [None] * T, [None] * T
    predicted: dict = {}  # posterior covs bytes -> predicted covs
    parts: dict = {}  # prior covs bytes -> covariance part
    b = belief
    for k in range(T):
        if not update_first or k > 0:
            src = b
            key = src.covs.tobytes()
            covs = predicted.get(key)
            if covs is None:
                with np.errstate(over="ignore", invalid="ignore"):
                    covs = symmetric_part(F @ src.covs @ F.T + Q)
                if len(predicted) < _REUSE_LIMIT:
                    predicted[key] = covs
            with np.errstate(over="ignore", invalid="ignore"):
                means = src.means @ F.T
            if not (np.isfinite(means).all() and np.isfinite(covs).all()):
                predict(src, dynamics)  # raises the general loop's error
            b = GaussianMixture._wrap(src.weights, means, covs)
        prior = b
        priors[k] = prior
        if rows[k] is not None:
            try:
                y = fast_y(rows[k], meas)
            except ValueError as exc:
                raise ValueError(f"ys[{k}]: {exc}") from None
            key = prior.covs.tobytes()
            part = parts.get(key)
            if part is None:
                with np.errstate(all="ignore"):
                    part = covariance_part_batch(prior.covs, C, R, meas.R_factor)
                if len(parts) < _REUSE_LIMIT:
                    parts[key] = part
            batch = update_from_part(prior.means, part, C, y)
            res = (gsf_step(prior, meas, y, **update_kwargs) if batch is None
                   else gsf_result(prior.weights, batch, True, C, R))
            b = res.posterior
            lls[k], results[k] = res.log_likelihood, res
        posts[k] = b
        if progress is not None:
            progress(k + 1, T)
    return _filter_run(priors, posts, lls, statuses, results, rows)


def _check_wdr_pd(Sigma: np.ndarray, k: int) -> None:
    """A ValueError naming step ``k`` unless the nominal joint covariance is finite and positive definite."""
    if np.all(np.isfinite(Sigma)):
        try:
            np.linalg.cholesky(Sigma)
            return
        except np.linalg.LinAlgError:
            pass
    else:
        raise ValueError(f"step {k}: the nominal joint covariance is not finite (the filter diverged)")
    try:
        cholesky_or_raise(Sigma, "the nominal joint covariance [P, PC^T; CP, CPC^T + R]", indexed=False)
    except ValueError as exc:
        raise ValueError(f"step {k}: {exc}") from None


#: How many distinct covariances (predictions and covariance parts, each) the linear Kalman loop of
#: :func:`~wasserstein_est.run_filter` keeps for reuse: the transient (tens of steps) plus a floating-point cycle.
_REUSE_LIMIT = 256


def _linear_schedule(n: int, dynamics, meas, dyn_at, meas_at, start: int, T: int, update_first: bool):
    """``(dynamics per step, sensors per step)`` from step ``start`` when every model is linear with state
    dimension ``n``, else None.

    Constant models give one-model lists repeated; sequences and callables are evaluated once here
    (validated by the schedules: the same errors as the general loop), and a callable's models are then
    handed to the general loop as they are if one is not linear.  With ``update_first`` the last step's
    dynamics are not used (nor asked for).
    """
    steps = range(start, T)
    if type(dynamics) is LinearDynamics:
        dyns = [dynamics] * len(steps)
    else:
        dyns = [dyn_at(k) if not (update_first and k == T - 1) else None for k in steps]
    sensors = [meas] * len(steps) if type(meas) is LinearMeasurement else [meas_at(k) for k in steps]
    if not all(d is None or (type(d) is LinearDynamics and d.dim_state == n) for d in dyns):
        return None
    if not all(type(m) is LinearMeasurement and m.dim_state == n for m in sensors):
        return None
    return dyns, sensors


#: Distinct models (a time-varying schedule's) whose predictions and covariance parts the linear Kalman
#: loop keeps for reuse; steps with further models are computed without reuse.
_MODEL_LIMIT = 64


#: Runs of at least this many steps with one linear model and sensor go to the compiled kernel
#: (:func:`~wasserstein_est.filtering.trials.compiled_kalman_run`, with Numba) once it pays: when it is loaded
#: in this process already, or once this process has run :data:`~wasserstein_est.filtering.loop.COMPILED_AFTER_STEPS` steps by the NumPy loop.
COMPILED_MIN_RUN = 200
#: The NumPy loop's steps after which a process loads the compiled kernel (its first use imports Numba and
#: loads the machine code, ~1 s; the NumPy loop costs ~25-60 us a step, so 20000 steps have spent about as much).
COMPILED_AFTER_STEPS = 20000
_numpy_kalman_steps = [0]  # steps run by the NumPy loop in this process (one-element list: a mutable counter)


def _compiled_kernel_pays(T: int):
    """The compiled kernel if a run of T steps should use it (see :data:`~wasserstein_est.filtering.loop.COMPILED_MIN_RUN`), else None."""
    from .trials import compiled_kalman_run

    if T < COMPILED_MIN_RUN:
        return None
    if compiled_kalman_run.cache_info().currsize == 0 and _numpy_kalman_steps[0] < COMPILED_AFTER_STEPS:
        return None
    return compiled_kalman_run()


def _measured_rows(rows: list, measured: np.ndarray, meas) -> np.ndarray:
    """The measured rows stacked (K, m), validated as :func:`~wasserstein_est.updates.kalman.fast_y` (errors name ``ys[k]``)."""
    idx = np.flatnonzero(measured)
    picked = [rows[k] for k in idx]
    if all(type(r) is np.ndarray and r.dtype == np.float64 and r.shape == (meas.dim_meas,) for r in picked):
        Ym = np.array(picked).reshape(len(idx), meas.dim_meas)
        if np.isfinite(Ym).all():
            return Ym
    out = np.empty((len(idx), meas.dim_meas))
    for i, k in enumerate(idx):  # one by one: the first bad row raises its own error
        try:
            out[i] = fast_y(rows[k], meas)
        except ValueError as exc:
            raise ValueError(f"ys[{k}]: {exc}") from None
    return out


def _run_compiled_kalman(belief: Gaussian, dyns: list, sensors: list, rows: list,
                         update_first: bool) -> FilterRun | None:
    """:func:`~wasserstein_est.run_filter` for one linear model and sensor (Joseph form) by the compiled kernel, or None.

    The kernel (:func:`~wasserstein_est.filtering.trials.compiled_kalman_run` with one trial) runs the
    recursion of the NumPy loop below and records the priors, gains,
    innovations and their covariances; here they are wrapped as the run's Gaussians and
    :class:`~wasserstein_est.KalmanStep` records (views of read-only arrays).  None -- the
    NumPy loop then runs -- when the models change over the run, the kernel does not pay
    (:data:`~wasserstein_est.filtering.loop.COMPILED_MIN_RUN`), or it declines a step (its guards are the NumPy kernel's; the NumPy loop then
    raises or repairs as documented).  The numbers equal the NumPy loop's to round-off.
    """
    T = len(rows)
    dyn, meas = dyns[0], sensors[0]
    used = dyns[:T - 1] if update_first else dyns  # with update_first the last step's dynamics are not used
    if dyn is None or any(d is not dyn for d in used) or any(m is not meas for m in sensors):
        return None
    run = _compiled_kernel_pays(T)
    if run is None:
        return None
    n, m = belief.dim, meas.dim_meas
    measured = np.array([r is not None for r in rows])
    Y = np.zeros((T, m, 1))
    Y[measured, :, 0] = _measured_rows(rows, measured, meas)
    out = [np.empty((T, n, 1)), np.empty((T, n, n, 1)), np.empty((T, 1))]
    rec = [np.empty((T, n, 1)), np.empty((T, n, n, 1)), np.empty((T, n, m, 1)), np.empty((T, m, 1)),
           np.empty((T, m, m, 1))]
    F, Q, C, R, LR = (np.array(a, dtype=float) for a in (dyn.F, dyn.Q, meas.C, meas.R, meas.R_factor))
    with np.errstate(all="ignore"):
        ok = run(np.array(belief.mean[:, None]), np.array(belief.cov[:, :, None]), F, Q, C, R, LR, Y,
                 measured[:, None].copy(), update_first, FAST_RANGE[0], FAST_RANGE[1], *out, True, *rec)
    if not ok[0]:
        return None
    means, covs, lls, pm, pc, gains, nus, Ss = (freeze(a[..., 0]) for a in (*out, *rec))
    priors, posts, results = [None] * T, [None] * T, [None] * T
    for k in range(T):
        prior = priors[k] = Gaussian._wrap(pm[k], pc[k])
        if measured[k]:
            post = posts[k] = Gaussian._wrap(means[k], covs[k])
            results[k] = KalmanStep(post, gains[k], nus[k], Ss[k], float(lls[k]))
        else:
            posts[k] = prior
    return FilterRun(tuple(posts), tuple(priors), means, covs, freeze(measured), lls, float(np.sum(lls)),
                     (None,) * T, tuple(results))


def _run_linear_kalman(belief: Gaussian, dyns: list, sensors: list, rows: list,
                       update_first: bool, *, covariance_form: str = "joseph", linearization: str = "unscented",
                       unscented_params: dict | None = None) -> FilterRun:
    """:func:`~wasserstein_est.run_filter` for a Gaussian, linear dynamics and sensors (per step) and the Kalman update.

    The same recursion as the general loop, on arrays validated once: the
    prediction :math:`F x`, :math:`F P F^T + Q` inline and the update by the
    LAPACK kernel of :func:`~wasserstein_est.kalman_step`.  Wherever
    the kernel declines (data outside its benign range) or a prediction is
    not finite, the step runs the general functions, which raise their own
    errors or return their guarded results; so the outcome equals the
    general loop's (to round-off).

    The covariance recursion does not depend on the data.  The Riccati
    recursion of a time-invariant model converges, and in floating point it
    ends on a fixed point or a short cycle of covariances (tens of steps in;
    cycles of 2 to ~100 were seen).  So each distinct posterior covariance's
    prediction and each distinct prior covariance's covariance part (gain,
    innovation and posterior covariances) are kept, by their bytes, up to
    :data:`_REUSE_LIMIT` of each, and a repeat reuses them: only the mean is
    updated, and the numbers are those of recomputing, bit for bit.  A
    time-varying schedule keeps them per model object (up to
    :data:`_MODEL_LIMIT` models): a schedule that returns the same few
    models reuses them too.
    """
    if any(r is not None for r in rows):  # the general loop checks these at its first update
        check_linearization(sensors[0], linearization)
        if covariance_form not in ("joseph", "standard"):
            raise ValueError(f"covariance_form must be 'joseph' or 'standard'; got {covariance_form!r}")
    if covariance_form == "joseph":
        compiled = _run_compiled_kalman(belief, dyns, sensors, rows, update_first)
        if compiled is not None:
            return compiled
    T = len(rows)
    _numpy_kalman_steps[0] += T
    priors, posts, lls, results = [None] * T, [None] * T, [0.0] * T, [None] * T
    caches: dict = {}  # id(model) -> (model, {covariance bytes -> prediction / covariance part (None: declined)})
    user_errstate = np.geterr()

    def cache_of(model) -> dict | None:
        entry = caches.get(id(model))
        if entry is not None and entry[0] is model:  # the model is held here, so its id is not reused
            return entry[1]
        if len(caches) >= _MODEL_LIMIT:
            return None
        caches[id(model)] = (model, {})
        return caches[id(model)][1]

    def step_predict(b: Gaussian, dyn: LinearDynamics) -> Gaussian:
        # not checked finite here: a non-finite prediction makes the kernel decline, and the step then
        # calls checked (the general prediction raises its own error); an unmeasured step checks too
        predicted = cache_of(dyn)
        key = b.cov.tobytes()
        P = None if predicted is None else predicted.get(key)
        F = dyn.F
        if P is None:
            P = F @ b.cov @ F.T
            P += P.T
            P *= 0.5
            P += dyn.Q
            if predicted is not None and len(predicted) < _REUSE_LIMIT:
                predicted[key] = P
        return Gaussian._wrap(b.mean @ F.T, P)

    def checked(prior: Gaussian, before: Gaussian, dyn: LinearDynamics) -> None:
        if not np.isfinite(prior.mean.sum() + prior.cov.sum()):
            with np.errstate(**user_errstate):
                predict(before, dyn)  # raises as the general loop does

    src = None  # the belief the current prior was predicted from (None: the validated initial belief)
    src_dyn = None
    with np.errstate(all="ignore"):  # the kernel declines on non-finite
        for k in range(T):
            meas = sensors[k]
            C, R = meas.C, meas.R
            if not update_first:
                src, src_dyn, belief = belief, dyns[k], step_predict(belief, dyns[k])
            prior = belief
            if rows[k] is None:
                if src is not None:
                    checked(prior, src, src_dyn)
                post = prior
            else:
                try:
                    y = fast_y(rows[k], meas)
                except ValueError as exc:
                    raise ValueError(f"ys[{k}]: {exc}") from None
                parts = cache_of(meas)
                key = prior.cov.tobytes()
                if parts is not None and key in parts:
                    part = parts[key]
                else:
                    part = fast_covariance_part(prior.cov, C, R, covariance_form, meas.R_factor)
                    if parts is not None and len(parts) < _REUSE_LIMIT:
                        parts[key] = part
                moved = None if part is None else fast_mean_part(prior.mean, y, C, part)
                if moved is None:  # outside the kernel's range: the guarded general update
                    if src is not None:
                        checked(prior, src, src_dyn)
                    with np.errstate(**user_errstate):
                        res = kalman_step(prior, meas, y, covariance_form=covariance_form,
                                          linearization=linearization, unscented_params=unscented_params)
                else:
                    mean, nu, ll = moved
                    res = KalmanStep(Gaussian._wrap(mean, part.post_cov), part.gain, nu, part.S, ll)
                post = res.posterior
                lls[k] = res.log_likelihood
                results[k] = res
            priors[k] = prior
            posts[k] = post
            belief = post
            if update_first and k < T - 1:
                src, src_dyn, belief = post, dyns[k], step_predict(post, dyns[k])
    means = freeze(np.stack([p.mean for p in posts]))
    covs = freeze(np.stack([p.cov for p in posts]))
    measured = freeze(np.array([r is not None for r in rows]))
    ll_arr = freeze(np.array(lls, dtype=float))
    return FilterRun(tuple(posts), tuple(priors), means, covs, measured, ll_arr, float(np.sum(ll_arr)),
                     (None,) * T, tuple(results))
