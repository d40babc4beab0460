r"""The ensemble transform particle filter (ETPF; Reich 2013): the forecast ensemble pushed
through the optimal coupling between the importance weights and the uniform weights.

The forecast members :math:`x_1, \dots, x_N` carry importance weights :math:`w_j`
(:func:`~wasserstein_est.updates.ensemble.common.bayes_weights`).  The coupling
:math:`T \in \mathbb R_{\ge 0}^{N \times N}` solves the linear program

.. math::

    \min_{T \ge 0} \sum_{ij} T_{ij} \|x_i - x_j\|^2
    \quad \text{s.t.} \quad T \mathbf 1 = w, \quad T^T \mathbf 1 = \tfrac1N \mathbf 1,

the discrete 2-Wasserstein problem between :math:`\sum_j w_j \delta_{x_j}` and the
uniform measure on the same members, and the analysis members are

.. math::

    x^a_j = N \sum_i T_{ij}\, x_i, \qquad \text{i.e.} \quad X^a = N\, T^T X .

Because the rows of :math:`T` sum to :math:`w`, the analysis mean
:math:`\tfrac1N \sum_j x^a_j = \sum_i w_i x_i` is the importance-weighted mean exactly
(to round-off), whatever the coupling's quality; the transform is deterministic and
shrinks the spread (each :math:`x^a_j` is a convex combination), so a filter needs
rejuvenation: :math:`x^a_j \mathrel{+}= h\, \xi_j` with :math:`\xi_j` drawn with the
forecast covariance and centred over members (the mean is kept).  With
``rejuvenation_cov="analysis"`` the noise has the importance-weighted (analysis)
covariance :math:`P_w = \sum_i w_i (x_i - \bar x_w)(x_i - \bar x_w)^T` instead, as the
regularized particle filter jitters (Musso, Oudjane and Le Gland 2001; DAPPER's
``PartFilt(reg)``): :math:`\xi = \Xi\, \mathrm{diag}(\sqrt w) (X - \mathbf 1 \bar x_w^T)`.

``method="exact"`` solves the LP by POT's network simplex (``ot.emd``);
``"sinkhorn"`` adds the entropy :math:`\varepsilon \sum T_{ij} \log T_{ij}` (cost scaled
to :math:`\max_{ij} \|x_i - x_j\|^2 = 1`, so :math:`\varepsilon` is unit-free) and solves
it in the log domain by POT's ``sinkhorn_log`` with :math:`\varepsilon`-scaling
(:math:`\varepsilon_k = \max(\varepsilon, 2^{-k})`, warm-started duals), which blurs the
transform towards the mean as :math:`\varepsilon` grows and converges to the exact
coupling as :math:`\varepsilon \to 0`; ``"cvxpy"`` states the same LP as a cvxpy program
(:func:`~wasserstein_est.programs.transport_lp.solve_coupling_lp`, the teaching form).

The second-order correction (Acevedo, de Wiljes and Reich 2017) replaces
:math:`N T` by :math:`N T + \Delta`, :math:`\Delta` symmetric, chosen so that the
analysis covariance equals the weighted covariance: :math:`(NT + \Delta)(NT + \Delta)^T
= N\, \mathrm{diag}(w)`, a continuous algebraic Riccati equation (SciPy's
``solve_continuous_are``).  Its members may leave the convex hull.

The localized ETPF (Cheng and Reich 2015) transports each state variable :math:`l`
with its own weights :math:`w^l_j \propto w_j^- \exp(-\tfrac12 \sum_k \rho_{lk} d_{jk}^2)`
(whitened innovations tapered by the localization) and its own cost
:math:`\sum_s \rho_{ls} (x_{is} - x_{js})^2`.
"""

from __future__ import annotations

import numpy as np
from scipy.special import logsumexp

from ...types.ensemble import Ensemble
from .common import (EnsembleStep, bayes_weights, check_pair, check_positive, generator, innovations, log_likelihoods,
                     noise_factor, observe, whiten)
from .localization import Localization

METHODS = ("exact", "sinkhorn", "cvxpy")

#: Sinkhorn's stopping threshold on the column-marginal violation (l2 norm; the marginals sum to one).
SINKHORN_TOL = 1e-9
SINKHORN_MAX_ITER = 5000


def squared_distances(X: np.ndarray) -> np.ndarray:
    r""":math:`\|x_i - x_j\|^2` for members X (N, n), exactly zero on the diagonal and symmetric."""
    sq = np.einsum("ij,ij->i", X, X)
    M = sq[:, None] + sq[None, :] - 2.0 * (X @ X.T)
    M = np.maximum(0.5 * (M + M.T), 0.0)
    np.fill_diagonal(M, 0.0)
    return M


def _scaled(M: np.ndarray) -> np.ndarray:
    top = M.max()
    return M / top if top > 0 else M


#: Total importance mass below which the smallest weights are left out of the exact LP (module docstring).
NEGLIGIBLE_MASS = 1e-15


def support(w: np.ndarray, mass: float = NEGLIGIBLE_MASS) -> np.ndarray:
    """Boolean mask of the members kept: all but the smallest weights whose total is <= ``mass``."""
    order = np.argsort(w, kind="stable")
    keep = np.ones(w.shape[0], dtype=bool)
    keep[order[np.cumsum(w[order]) <= mass]] = False
    return keep


def exact_coupling(w: np.ndarray, M: np.ndarray) -> tuple[np.ndarray, str]:
    r"""The LP's optimal coupling by POT's network simplex; status "ok" or POT's warning.

    The rows of members whose weights sum to at most
    :data:`~wasserstein_est.updates.ensemble.etpf.NEGLIGIBLE_MASS` in all are left out
    (their mass renormalized onto the others): the LP shrinks from
    :math:`N \times N` to :math:`K \times N`, :math:`K` the members that carry weight,
    and the analysis moves by at most that mass times the ensemble's diameter, round-off.
    At L63 weights this is 10-30x faster at N = 500-1000 (``benchmarks/bench_etpf.py``).
    """
    import ot

    N = w.shape[0]
    keep = support(w)
    a = w[keep] / w[keep].sum()
    # the marginals sum to one by construction (normalized just above): POT's check is skipped
    G, log = ot.emd(a, np.full(N, 1.0 / N), _scaled(M)[keep], log=True, center_dual=False, check_marginals=False)
    status = "ok" if log.get("result_code", 1) == 1 else f"emd: {log.get('warning')}"
    if keep.all():
        return G, status
    T = np.zeros((N, N))
    T[keep] = G
    return T, status


def sinkhorn_coupling(w: np.ndarray, M: np.ndarray, epsilon: float) -> tuple[np.ndarray, str]:
    r"""The entropic coupling in the log domain with :math:`\varepsilon`-scaling (module docstring)."""
    import ot

    N = w.shape[0]
    b = np.full(N, 1.0 / N)
    Ms = _scaled(M)
    pos = w > 0  # members with zero weight (underflow) take no mass: drop their rows
    a, Mp = w[pos] / w[pos].sum(), Ms[pos]
    eps_seq = [max(epsilon, 2.0 ** -k) for k in range(64)]
    eps_seq = sorted(set(eps_seq), reverse=True)
    u = v = None
    prev = None
    err = np.inf
    for eps in eps_seq:
        warm = None if u is None else (u * prev / eps, v * prev / eps)
        with np.errstate(over="ignore"):  # POT's marginal check may overflow on an early iterate; checked below
            G, log = ot.bregman.sinkhorn_log(a, b, Mp, eps, numItermax=SINKHORN_MAX_ITER, stopThr=SINKHORN_TOL,
                                             log=True, warn=False, warmstart=warm)
        u, v, prev = log["log_u"], log["log_v"], eps
        err = float(log["err"][-1]) if log["err"] else np.inf
    if not np.all(np.isfinite(G)):
        return None, "sinkhorn: not finite"
    T = np.zeros((N, N))
    T[pos] = G
    status = "ok" if err <= 10 * SINKHORN_TOL else f"sinkhorn: marginal error {err:.2g} after {SINKHORN_MAX_ITER} iterations"
    return T, status


def coupling(w: np.ndarray, M: np.ndarray, method: str, epsilon: float) -> tuple[np.ndarray, str]:
    """The coupling by ``method`` ("exact", "sinkhorn", "cvxpy")."""
    if method == "exact":
        return exact_coupling(w, M)
    if method == "sinkhorn":
        return sinkhorn_coupling(w, M, epsilon)
    from ...programs.transport_lp import solve_coupling_lp

    return solve_coupling_lp(w, _scaled(M))


def second_order_correction(T: np.ndarray, w: np.ndarray) -> np.ndarray | None:
    r"""Symmetric :math:`\Delta` with :math:`(NT + \Delta)(NT + \Delta)^T = N \operatorname{diag}(w)`, or None.

    Solved as the CARE :math:`A^T \Delta + \Delta A - \Delta^2 + Q = 0` with
    :math:`A = -N T^T`, :math:`Q = N\,\mathrm{diag}(w) - N^2 T T^T`; None when SciPy finds no
    stabilizing solution or the solution does not satisfy the equation to 1e-8.
    """
    from scipy.linalg import solve_continuous_are

    N = w.shape[0]
    P = N * T
    Q = N * np.diag(w) - P @ P.T
    try:
        D = solve_continuous_are(-P.T, np.eye(N), Q, np.eye(N))
    except (np.linalg.LinAlgError, ValueError):
        return None
    B = P + D
    if not np.all(np.isfinite(D)) or np.max(np.abs(B @ B.T - N * np.diag(w))) > 1e-8 * max(1.0, N * w.max()):
        return None
    return D


def rejuvenate(Xa: np.ndarray, A_f: np.ndarray, h: float, gen: np.random.Generator) -> np.ndarray:
    r""":math:`x^a_j + h \xi_j`, :math:`\xi = \Xi A_f / \sqrt{N-1}` centred over members (:math:`\Xi_{jk} \sim \mathcal N(0, 1)`)."""
    N = Xa.shape[0]
    xi = gen.standard_normal((N, N)) @ A_f / np.sqrt(N - 1)
    xi -= xi.mean(axis=0)
    return Xa + h * xi


#: Covariances of the rejuvenation noise (``rejuvenation_cov``): the forecast ensemble's or the weighted one.
REJUVENATION_COVS = ("forecast", "analysis")


def rejuvenation_anomalies(X: np.ndarray, w: np.ndarray, cov: str) -> np.ndarray:
    r"""Anomalies whose Gram matrix over :math:`N - 1` is the noise covariance: the forecast's
    :math:`X - \bar x`, or :math:`\sqrt{N-1}` times the weighted anomalies of
    :func:`~wasserstein_est.updates.ensemble.pf.weighted_anomalies` (the unbiased weighted
    covariance :math:`P_w`, uniform weights in place of degenerate ones: DAPPER's ``raw_C12``,
    the regularized PF's jitter)."""
    if cov == "forecast":
        return X - X.mean(axis=0)
    from .pf import weighted_anomalies

    return np.sqrt(X.shape[0] - 1) * weighted_anomalies(X, w)


def check_rejuvenation_cov(cov) -> str:
    """``rejuvenation_cov`` as one of
    :data:`~wasserstein_est.updates.ensemble.etpf.REJUVENATION_COVS`, else a ValueError."""
    if cov not in REJUVENATION_COVS:
        raise ValueError(f"rejuvenation_cov must be one of {', '.join(REJUVENATION_COVS)}; got {cov!r}")
    return cov


def check_etpf_options(method, epsilon, rejuvenation, second_order, localization, n, m, R):
    if method not in METHODS:
        raise ValueError(f"method must be one of {', '.join(METHODS)}; got {method!r}")
    eps = check_positive(epsilon, "epsilon")
    h = check_positive(rejuvenation, "rejuvenation", allow_zero=True)
    if not isinstance(second_order, bool):
        raise ValueError(f"second_order must be True or False; got {second_order!r}")
    if localization is not None:
        if not isinstance(localization, Localization):
            raise ValueError(f"localization must be a Localization; got {type(localization).__name__}")
        localization.check(n, m)
        if np.any(R != np.diag(np.diag(R))):
            raise ValueError("localization needs a diagonal R (observations tapered one by one)")
        if second_order:
            raise ValueError("second_order is for the global ETPF; it is not combined with localization here")
    return eps, h


def transport_analysis(prior: Ensemble, meas, yv: np.ndarray, L: np.ndarray, *, method: str, epsilon: float,
                       rejuvenation: float, second_order: bool, localization, gen,
                       rejuvenation_cov: str = "forecast") -> EnsembleStep:
    """The ETPF analysis for a validated y and the noise factor L (``etpf_update`` and the hybrid share it)."""
    X = prior.members
    N, n = X.shape
    Dw = whiten(L, innovations(meas, yv, observe(meas, X)))
    w, log_evidence, status = bayes_weights(prior, log_likelihoods(L, Dw))
    n_eff = float(1.0 / (w @ w))
    T = None
    if localization is None:
        T, st = coupling(w, squared_distances(X), method, epsilon)
        if T is None:
            raise ValueError(f"the ETPF coupling failed ({st}); use method='exact'")
        B = N * T
        if second_order:
            D = second_order_correction(T, w)
            if D is None:
                st = "second_order_failed" if st == "ok" else st
            else:
                B = B + D
        Xa = B.T @ X
    else:
        Xa, st = _localized(prior, X, Dw, localization, method, epsilon)
    if st != "ok":
        status = st
    if rejuvenation > 0:
        Xa = rejuvenate(Xa, rejuvenation_anomalies(X, w, rejuvenation_cov), rejuvenation, gen)
    return EnsembleStep(Ensemble._wrap(Xa), log_evidence, n_eff, status, coupling=T, weights=w)


def _localized(prior: Ensemble, X: np.ndarray, Dw: np.ndarray, loc: Localization, method: str, epsilon: float):
    """Each state variable transported with its tapered weights and cost (module docstring)."""
    N, n = X.shape
    logw0 = np.log(np.maximum(prior.weights, np.finfo(float).tiny))
    local_ll = -0.5 * (Dw**2) @ loc.obs_taper.T  # (N, n): sum_k rho_lk d_jk^2
    diff2 = (X[:, None, :] - X[None, :, :]) ** 2  # (N, N, n)
    costs = diff2 @ loc.state_taper  # (N, N, n): sum_s rho_ls (x_is - x_js)^2 (state_taper symmetric)
    lw = logw0[:, None] + local_ll
    W = np.exp(lw - logsumexp(lw, axis=0))  # (N, n): the local weights, one logsumexp for all variables
    W /= W.sum(axis=0)
    Xa = np.empty_like(X)
    status = "ok"
    for l in range(n):
        T, st = coupling(W[:, l], costs[:, :, l], method, epsilon)
        if T is None:
            raise ValueError(f"the localized ETPF coupling failed at variable {l} ({st}); use method='exact'")
        if st != "ok":
            status = st
        Xa[:, l] = N * (T.T @ X[:, l])
    return Xa, status


def etpf_update(prior: Ensemble, meas, y, *, method: str = "exact", epsilon: float = 0.01,
                rejuvenation: float = 0.0, second_order: bool = False, localization: Localization | None = None,
                rng=None, rejuvenation_cov: str = "forecast") -> EnsembleStep:
    r"""The ETPF analysis :math:`X^a = N T^T X` (module docstring).

    Parameters
    ----------
    prior : Ensemble
        The forecast; its weights (if not uniform) multiply the likelihood.
    meas : LinearMeasurement or NonlinearMeasurement
        The sensor; :math:`R` must be positive definite.
    y : array-like (m,)
    method : {"exact", "sinkhorn", "cvxpy"}, default "exact"
        The coupling's solver: POT's network simplex, POT's log-domain Sinkhorn
        with epsilon scaling, or the LP as a cvxpy program (small N).
    epsilon : float, default 0.01
        Sinkhorn's entropic regularization, relative to the largest squared
        distance between members.
    rejuvenation : float, default 0.0
        :math:`h`: centred noise with :math:`h^2` times the forecast covariance is
        added to the analysis members.
    second_order : bool, default False
        Apply the second-order correction (global ETPF only).
    localization : Localization, optional
        The localized ETPF (needs a diagonal R).
    rng : int, Generator or None
        For the rejuvenation noise.
    rejuvenation_cov : {"forecast", "analysis"}, default "forecast"
        The rejuvenation noise's covariance: the forecast ensemble's, or the
        importance-weighted one (the regularized particle filter's choice).

    Returns
    -------
    EnsembleStep
        ``.posterior`` (uniform weights), ``.coupling`` (N, N; None when
        localized), ``.weights``, ``.effective_size``, ``.log_likelihood``
        (:math:`\log \sum_j w_j^- \mathcal N(y; h(x_j), R)`) and ``.status``
        (``"ok"``, ``"degenerate"``, ``"second_order_failed"`` or the solver's).

    Raises
    ------
    ValueError
        On a bad prior, sensor or ``y``, an unknown ``method``, ``epsilon`` not
        positive, a negative ``rejuvenation``, or a failed coupling.

    Examples
    --------
    The analysis mean is the importance-weighted mean:

    >>> import numpy as np, wasserstein_est as we
    >>> ens = we.Ensemble(np.random.default_rng(1).normal(size=(40, 2)))
    >>> meas = we.LinearMeasurement([[1.0, 0.0]], [[0.3]])
    >>> step = we.etpf_update(ens, meas, [0.8])
    >>> bool(np.allclose(step.posterior.mean, step.weights @ ens.members))
    True
    >>> step.coupling.shape, bool(np.allclose(step.coupling.sum(axis=0), 1 / 40))
    ((40, 40), True)
    """
    yv = check_pair(prior, meas, y)
    R = meas.R
    eps, h = check_etpf_options(method, epsilon, rejuvenation, second_order, localization, prior.dim, R.shape[0], R)
    return transport_analysis(prior, meas, yv, noise_factor(R), method=method, epsilon=eps, rejuvenation=h,
                              second_order=second_order, localization=localization,
                              gen=generator(rng) if h > 0 else None,
                              rejuvenation_cov=check_rejuvenation_cov(rejuvenation_cov))
