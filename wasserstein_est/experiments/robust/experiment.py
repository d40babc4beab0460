r"""The Kalman-filter experiment of Shafieezadeh-Abadeh et al. (NeurIPS 2018, Fig. 4).

The authors' ``plots/main paper/figure5_code.m`` and ``utils/generate_data.m``:
the system of Sayed (2001),

.. math::

    x_t = (A + \Delta_t)\, x_{t-1} + w_t, \quad y_t = C x_t + v_t, \quad
    A = \begin{bmatrix} 0.9802 & 0.0196 \\ 0 & 0.9802 \end{bmatrix}, \quad
    \Delta_t = \begin{bmatrix} 0 & c_\Delta \delta_t \\ 0 & 0 \end{bmatrix},\;
    \delta_t \sim U[-1, 1],

:math:`C = [1, -1]`, :math:`w_t \sim \mathcal N(0, Q)`, :math:`v_t \sim \mathcal N(0, 1)`,
:math:`x_0 = 0`; :math:`\delta` drawn once ("fixed") or every step
("time-varying"), :math:`c_\Delta = 0.099` ("small") or :math:`0.99`
("large").  The filters know only the nominal :math:`(A, C, Q, R)` and start
from :math:`\mathcal N(0, I)`:

- ``kf``: the Kalman filter (the WKF with :math:`\rho = 0`);
- ``wkf``: the Wasserstein filter, :func:`~wasserstein_est.wdr_update`
  after the nominal prediction, for each :math:`\rho` of the grid;
- ``kl``: the KL-robust filter (``rkalman.m``, :math:`\tau = 0`) for each
  tolerance :math:`c` of the grid.  As in the authors' script it is run as
  the one-step *predictor* ``rkalman`` is: its estimate of :math:`x_t` uses
  :math:`y_0, \dots, y_{t-1}` (``y_delay = [y0, y(:, 1:end-1)]``), while the
  KF and the WKF use :math:`y_1, \dots, y_t`.  ``kl_filtered`` is the same
  recursion's filtered estimate (using :math:`y_t`), reported alongside.

Each filter's error at step t is :math:`\|x_t - \hat x_t\|^2`; the figures show
:math:`10 \log_{10}` of its mean over trials, with :math:`\rho` and :math:`c`
chosen from the grids as in the authors' script (the smallest error averaged
over all steps and trials).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from ...types.gaussian import Gaussian
from ...models.measurement import LinearMeasurement
from ...updates.robust.frank_wolfe import DEFAULT_MAX_ITER
from ...updates.robust.update import wdr_update

A_NOMINAL = np.array([[0.9802, 0.0196], [0.0, 0.9802]])
C_NOMINAL = np.array([[1.0, -1.0]])
Q_NOMINAL = np.array([[1.9608, 0.0195], [0.0195, 1.9605]])
R_NOMINAL = np.array([[1.0]])

#: (name, perturbation coefficient, time-varying): the paper's four panels.
SETTINGS = (("small_fix", 0.099, False), ("small_tv", 0.099, True),
            ("large_fix", 0.99, False), ("large_tv", 0.99, True))
FILTERS = ("kf", "kl", "kl_filtered", "wkf")


@dataclass(frozen=True)
class RobustConfig:
    """Configuration of the experiment (the paper: T = 1000, 500 trials, rho and c over 11-point grids).

    The number of trials is not part of it: a campaign of more trials continues (``--resume``) one of fewer.
    """

    T: int = 1000
    seed: int = 2018
    rhos: tuple = (0.15,)  #: the paper's grid is 0.10, 0.11, ..., 0.20; 0.15 was best of 0.1, 0.15, 0.2 on large_tv (100 trials)
    cs: tuple = tuple(float(c) for c in np.round(np.arange(1.0, 2.01, 0.1) * 1e-4, 10))  #: the paper's grid 1e-4 ... 2e-4
    settings: tuple = tuple(s[0] for s in SETTINGS)
    fw_tol: float = 1e-10

    def __post_init__(self):
        if isinstance(self.T, bool) or not isinstance(self.T, int) or self.T < 1:
            raise ValueError(f"T must be a positive integer (time steps); got {self.T!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed must be a non-negative integer; got {self.seed!r}")
        for name, lo in (("rhos", "W2 radii"), ("cs", "relative-entropy tolerances")):
            vals = tuple(getattr(self, name))
            if not vals or not all(isinstance(v, (int, float)) and np.isfinite(v) and v >= 0 for v in vals):
                raise ValueError(f"{name} must be a non-empty list of finite non-negative numbers ({lo}); got {vals!r}")
            if len(set(float(v) for v in vals)) != len(vals):
                raise ValueError(f"{name} must not repeat a value; got {vals!r}")
            object.__setattr__(self, name, tuple(float(v) for v in vals))
        known = tuple(s[0] for s in SETTINGS)
        settings = tuple(self.settings)
        bad = [s for s in settings if s not in known]
        if not settings or bad or len(set(settings)) != len(settings):
            raise ValueError(f"settings must be distinct names from {', '.join(known)}; got {', '.join(map(str, settings)) or 'none'}")
        object.__setattr__(self, "settings", settings)
        if not isinstance(self.fw_tol, (int, float)) or not 0 < self.fw_tol < 1:
            raise ValueError(f"fw_tol must be a number in (0, 1) (Frank-Wolfe's relative duality gap); got {self.fw_tol!r}")

    def to_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}


def simulate(rng: np.random.Generator, T: int, coeff: float, time_varying: bool):
    """``generate_data.m``: states (T, 2), measurements (T, 1) and ``y0`` (the measurement of x_0 = 0)."""
    Lq = np.linalg.cholesky(Q_NOMINAL)
    x_prev = np.zeros(2)
    y0 = C_NOMINAL @ x_prev + rng.standard_normal(1)
    xs, ys = np.empty((T, 2)), np.empty((T, 1))
    delta = rng.uniform(-1.0, 1.0)
    for t in range(T):
        A = A_NOMINAL + np.array([[0.0, coeff * delta], [0.0, 0.0]])
        xs[t] = A @ x_prev + Lq @ rng.standard_normal(2)
        ys[t] = C_NOMINAL @ xs[t] + rng.standard_normal(1)
        x_prev = xs[t]
        if time_varying:
            delta = rng.uniform(-1.0, 1.0)
    return xs, ys, y0


def _predict(x, P):
    return A_NOMINAL @ x, A_NOMINAL @ P @ A_NOMINAL.T + Q_NOMINAL


def run_kf(ys: np.ndarray) -> np.ndarray:
    """The Kalman filter from N(0, I) (WKF.m with rho = 0): estimates (T, 2)."""
    x, P = np.zeros(2), np.eye(2)
    out = np.empty((ys.shape[0], 2))
    C, R = C_NOMINAL, R_NOMINAL
    for t, y in enumerate(ys):
        x, P = _predict(x, P)
        S = C @ P @ C.T + R
        K = np.linalg.solve(S, C @ P).T
        x = x + K @ (y - C @ x)
        P = P - K @ S @ K.T
        out[t] = x
    return out


def run_wkf(ys: np.ndarray, rho: float, tol: float) -> tuple[np.ndarray, dict]:
    """The Wasserstein filter (WKF.m): nominal prediction, then :func:`wdr_update`; estimates (T, 2) and statuses."""
    meas = LinearMeasurement(C_NOMINAL, R_NOMINAL)
    x, P = np.zeros(2), np.eye(2)
    out = np.empty((ys.shape[0], 2))
    statuses: dict = {}
    iters = 0
    for t, y in enumerate(ys):
        x, P = _predict(x, P)
        step = wdr_update(Gaussian._trusted(x, 0.5 * (P + P.T)), meas, y, rho, tol=tol)
        statuses[step.status] = statuses.get(step.status, 0) + 1
        iters += step.extras.get("iterations", 0)
        x, P = step.posterior.mean, step.posterior.cov
        out[t] = x
    return out, {"statuses": statuses, "fw_iterations": iters}


def run_kl(ys: np.ndarray, y0: np.ndarray, c: float) -> tuple[np.ndarray, np.ndarray]:
    r"""``rkalman.m`` (tau = 0) from N(0, I): its predictions of x_t from y_0..y_{t-1}, and the filtered estimates.

    Step t: Kalman update of :math:`\mathcal N(\hat x_t, V_t)` with :math:`y_t` (filtered estimate),
    nominal prediction to :math:`\mathcal N(\hat x_{t+1}, P_{t+1})`, inflation
    :math:`V_{t+1} = (P_{t+1}^{-1} - \theta I)^{-1}` (:func:`kl_inflation`).  ``V_0 = I`` is not inflated.
    """
    pred, filt = run_kl_batch(ys[None], y0[None], np.array([c]))
    return pred[0], filt[0]


def run_kf_batch(ys: np.ndarray) -> np.ndarray:
    """:func:`run_kf` for B trajectories at once: ys (B, T, 1) -> estimates (B, T, 2)."""
    B, T, _ = ys.shape
    x, P = np.zeros((B, 2)), np.broadcast_to(np.eye(2), (B, 2, 2)).copy()
    C, R = C_NOMINAL, R_NOMINAL
    out = np.empty((B, T, 2))
    for t in range(T):
        x, P = x @ A_NOMINAL.T, A_NOMINAL @ P @ A_NOMINAL.T + Q_NOMINAL
        S = C @ P @ C.T + R
        K = np.swapaxes(np.linalg.solve(S, C @ P), 1, 2)
        x = x + np.einsum("bij,bj->bi", K, ys[:, t] - x @ C.T)
        P = P - K @ S @ np.swapaxes(K, 1, 2)
        out[:, t] = x
    return out


def run_kl_batch(ys: np.ndarray, y0: np.ndarray, c, cache: dict | None = None) -> tuple[np.ndarray, np.ndarray]:
    """:func:`run_kl` for B trajectories (ys (B, T, 1), y0 (B, 1)) and tolerances c (B,): (B, T, 2) twice.

    As in :func:`run_wkf_batch`, the covariance recursion (the inflation and the gains) depends on the
    tolerance alone: it runs once per distinct ``c`` (``cache`` keeps it across calls), then the means
    per trajectory.
    """
    B, T, _ = ys.shape
    c = np.broadcast_to(np.asarray(c, dtype=float), (B,))
    tols, which = np.unique(c, return_inverse=True)
    key = ("kl", tuple(tols.tolist()), T)
    if cache is not None and key in cache:
        gains = cache[key]
    else:
        gains = _kl_gains(tols, T)
        if cache is not None:
            cache[key] = gains
    C = C_NOMINAL
    seq = np.concatenate([y0[:, None, :], ys], axis=1)
    x = np.zeros((B, 2))
    pred, filt = np.empty((B, T, 2)), np.empty((B, T, 2))
    for t in range(T + 1):
        K = gains[t][which]
        xf = x + np.einsum("bij,bj->bi", K, seq[:, t] - x @ C.T)
        if t >= 1:
            filt[:, t - 1] = xf
        if t == T:
            break
        x = xf @ A_NOMINAL.T
        pred[:, t] = x
    return pred, filt


def _kl_gains(tols: np.ndarray, T: int) -> list:
    """The KL filter's Kalman gains of the inflated priors, per step (T + 1) and tolerance (``rkalman.m``'s recursion)."""
    from ...updates.robust.update import kl_inflation_batch

    K_ = tols.shape[0]
    C, R = C_NOMINAL, R_NOMINAL
    V = np.broadcast_to(np.eye(2), (K_, 2, 2)).copy()
    gains = []
    for t in range(T + 1):
        S = C @ V @ C.T + R
        K = np.swapaxes(np.linalg.solve(S, C @ V), 1, 2)
        gains.append(K)
        if t == T:
            break
        Pf = V - K @ S @ np.swapaxes(K, 1, 2)
        P = A_NOMINAL @ Pf @ A_NOMINAL.T + Q_NOMINAL
        V, _ = kl_inflation_batch(0.5 * (P + np.swapaxes(P, 1, 2)), tols)
    return gains


def run_wkf_batch(ys: np.ndarray, rho, tol: float, cache: dict | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`run_wkf` for B trajectories and radii rho (B,) in lockstep.

    The covariance recursion of the Wasserstein filter does not depend on the data (the gain and the
    least-favorable covariance are functions of the predicted covariance alone), so at each step the
    problems with the same radius and the same predicted covariance, bit for bit, are one problem:
    :func:`~wasserstein_est.updates.robust.frank_wolfe.solve_batch_checked` solves the distinct ones (in this
    experiment one per radius) warm-started from the previous step's gains, and only the means are
    updated per trajectory.  The numbers are those of solving every problem, bit for bit.  ``cache``
    (a dict) carries the solved sequences across calls with the same radii (the settings of a block).

    Returns the estimates (B, T, 2), the Frank-Wolfe iterations per trajectory (B,) (of the shared
    solves) and the count of steps that did not converge (B,): always 0, since an unconverged step
    raises.

    Raises
    ------
    ValueError
        If a Frank-Wolfe solve ends above its tolerance (e.g. a radius far beyond the covariance's
        scale): its answer is not used.
    """
    from ...updates.robust.frank_wolfe import solve_batch_checked

    B, T, _ = ys.shape
    rho = np.broadcast_to(np.asarray(rho, dtype=float), (B,))
    radii, which = np.unique(rho, return_inverse=True)
    key = (tuple(radii.tolist()), T, tol)
    if cache is not None and key in cache:
        gains, fw_iters = cache[key]
    else:
        gains, fw_iters = _wkf_gains(radii, T, tol, solve_batch_checked)
        if cache is not None:
            cache[key] = (gains, fw_iters)
    C = C_NOMINAL
    x = np.zeros((B, 2))
    out = np.empty((B, T, 2))
    for t in range(T):
        x = x @ A_NOMINAL.T
        G = gains[t][which]  # (B, 2, 1)
        x = x + np.einsum("bij,bj->bi", G, ys[:, t] - x @ C.T)
        out[:, t] = x
    return out, fw_iters[which], np.zeros(B, dtype=int)


def _wkf_gains(radii: np.ndarray, T: int, tol: float, solve) -> tuple[list, np.ndarray]:
    """The WKF's gains per step for each radius (the data-free covariance recursion from N(0, I))."""
    K = radii.shape[0]
    C, R = C_NOMINAL, R_NOMINAL
    P = np.broadcast_to(np.eye(2), (K, 2, 2)).copy()
    G = None
    gains, iters = [], np.zeros(K, dtype=int)
    for t in range(T):
        P = A_NOMINAL @ P @ A_NOMINAL.T + Q_NOMINAL
        PCt = P @ C.T
        Sigma = np.concatenate([np.concatenate([P, PCt], axis=2),
                                np.concatenate([np.swapaxes(PCt, 1, 2), C @ PCt + R], axis=2)], axis=1)
        Sigma = 0.5 * (Sigma + np.swapaxes(Sigma, 1, 2))
        res = solve(Sigma, 2, radii, tol, DEFAULT_MAX_ITER, G)
        if not res["converged"].all():
            j = int(np.argmin(res["converged"]))
            rel = res["gap"][j] / res["objective"][j]
            raise ValueError(f"the Wasserstein filter's Frank-Wolfe solve did not converge at step {t} for rho = "
                             f"{radii[j]:g} (relative gap {rel:.3g} > fw_tol = {tol:g} after "
                             f"{res['iterations'][j]} iterations): its answer is not used; use radii nearer the "
                             "covariance's scale (the paper's are 0.1 ... 0.2)")
        S, G = res["S"], res["G"]
        iters += res["iterations"]
        P = S[:, :2, :2] - G @ S[:, 2:, :2]
        P = 0.5 * (P + np.swapaxes(P, 1, 2))
        gains.append(G)
    return gains, iters


def trials_block(config: RobustConfig, trial_ids, on_setting=None) -> list[dict]:
    """:func:`trial` for several trials at once (the filters run in lockstep); the same records, each
    seed-deterministic by its own trial id and independent of which block it runs in.

    ``on_setting(name)``, if given, is called after each setting (progress of a long trial).
    """
    from threadpoolctl import threadpool_limits

    ids = [int(i) for i in trial_ids]
    B = len(ids)
    streams = [np.random.SeedSequence([config.seed, i]).spawn(len(SETTINGS)) for i in ids]
    records = [{"trial_id": i, "errors": {}, "wkf_info": {}} for i in ids]
    rhos, cs = [float(r) for r in config.rhos], [float(c) for c in config.cs]
    cache: dict = {}  # the data-free covariance recursions, shared by the settings
    with threadpool_limits(1):
        for k, (name, coeff, tv) in enumerate(SETTINGS):
            if name not in config.settings:
                continue
            sims = [simulate(np.random.default_rng(st[k]), config.T, coeff, tv) for st in streams]
            xs = np.stack([s[0] for s in sims])
            ys = np.stack([s[1] for s in sims])
            y0 = np.stack([s[2] for s in sims])

            def err(est):  # (B', T, 2) -> (B', T)
                return np.sum((np.tile(xs, (est.shape[0] // B, 1, 1)) - est) ** 2, axis=2)

            e_kf = err(run_kf_batch(ys))
            est, iters, unconv = run_wkf_batch(np.tile(ys, (len(rhos), 1, 1)), np.repeat(rhos, B), config.fw_tol,
                                               cache)
            e_w = err(est).reshape(len(rhos), B, -1)
            iters, unconv = iters.reshape(len(rhos), B), unconv.reshape(len(rhos), B)
            pred, filt = run_kl_batch(np.tile(ys, (len(cs), 1, 1)), np.tile(y0, (len(cs), 1)), np.repeat(cs, B),
                                      cache)
            e_kl, e_klf = err(pred).reshape(len(cs), B, -1), err(filt).reshape(len(cs), B, -1)
            for b, rec in enumerate(records):
                rec["errors"][name] = {
                    "kf": e_kf[b].tolist(),
                    "wkf": {repr(r): e_w[j, b].tolist() for j, r in enumerate(rhos)},
                    "kl": {repr(c): e_kl[j, b].tolist() for j, c in enumerate(cs)},
                    "kl_filtered": {repr(c): e_klf[j, b].tolist() for j, c in enumerate(cs)},
                }
                rec["wkf_info"][name] = {
                    repr(r): {"fw_iterations": int(iters[j, b]), "fw_max_iter_steps": int(unconv[j, b])}
                    for j, r in enumerate(rhos)
                }
            if on_setting is not None:
                on_setting(name)
    return records


def trial(config: RobustConfig, trial_id: int, on_setting=None) -> dict:
    """One trial: every setting, filter and grid value on its own simulated trajectory (seed-deterministic).

    ``on_setting(name)``, if given, is called after each setting.

    Returns
    -------
    dict
        ``{"trial_id", "errors": {setting: {"kf": [T], "wkf": {rho: [T]}, "kl": {c: [T]},
        "kl_filtered": {c: [T]}}}, "wkf_info": {setting: {rho: {"fw_iterations"}}}}`` (JSON-ready).
    """
    return trials_block(config, [trial_id], on_setting)[0]


def _db(a):
    return 10.0 * np.log10(a)


def summarize(records: list[dict]) -> dict:
    """Mean error per step over trials, the best grid value per filter (as the paper picks it), and dB averages.

    Returns
    -------
    dict
        ``{setting: {filter: {"param", "curve_db" (T,), "mean_db", "mean"}}}`` and ``"trials"``.
    """
    out: dict = {"trials": len(records)}
    settings = records[0]["errors"].keys()
    for name in settings:
        per = {}
        kf = np.mean([r["errors"][name]["kf"] for r in records], axis=0)
        per["kf"] = {"param": None, "curve": kf}
        for filt in ("wkf", "kl", "kl_filtered"):
            keys = records[0]["errors"][name][filt].keys()
            curves = {k: np.mean([r["errors"][name][filt][k] for r in records], axis=0) for k in keys}
            best = min(curves, key=lambda k: curves[k].mean())
            per[filt] = {"param": float(best), "curve": curves[best],
                         "grid_mean_db": {k: float(_db(v.mean())) for k, v in curves.items()}}
        for v in per.values():
            v["mean"] = float(v["curve"].mean())
            v["mean_db"] = float(_db(v["mean"]))
            v["curve_db"] = _db(v.pop("curve")).tolist()
        out[name] = per
    return out


def ordering_reproduced(summary: dict, setting: str = "large_tv") -> bool:
    """The paper's claim under large time-varying perturbation: Wasserstein < KL < Kalman (time-averaged error)."""
    s = summary[setting]
    return s["wkf"]["mean"] < s["kl"]["mean"] < s["kf"]["mean"]


#: Filter code -> the name the console table, the README table and the figures show (one vocabulary).
DISPLAY_NAMES = {"kf": "Kalman filter", "kl": "KL filter", "kl_filtered": "KL filter, filtered estimate",
                 "wkf": "Wasserstein filter"}


def report_table(summary: dict) -> str:
    """A Markdown table of time-averaged errors in dB per setting and filter (KL tolerance c, W2 radius rho)."""
    names = DISPLAY_NAMES
    lines = [f"| setting | {names['kf']} (dB) | {names['kl']} (dB), tolerance c | {names['kl_filtered']} (dB), c | "
             f"{names['wkf']} (dB), radius rho |", "|---|---|---|---|---|"]
    for name, _, _ in SETTINGS:
        if name not in summary:
            continue
        s = summary[name]
        lines.append(
            f"| {name} | {s['kf']['mean_db']:.3f} | {s['kl']['mean_db']:.3f}, {s['kl']['param']:.2g} | "
            f"{s['kl_filtered']['mean_db']:.3f}, {s['kl_filtered']['param']:.2g} | "
            f"{s['wkf']['mean_db']:.3f}, {s['wkf']['param']:.3g} |"
        )
    return "\n".join(lines)


def run(config: RobustConfig, trials: int, *, workers: int = 1, block: int = 50) -> tuple[list[dict], dict]:
    """Run trials ``0 .. trials-1`` in lockstep blocks of ``block`` (in ``workers`` processes), in memory, and summarize.

    The ``wasserstein-est robust`` command runs the same trials through the campaign engine instead
    (:mod:`.campaign`: results folder, resume, Dask).
    """
    blocks = [list(range(i, min(i + block, trials))) for i in range(0, trials, block)]
    if workers > 1:
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(workers) as ex:
            records = [r for rs in ex.map(trials_block, [config] * len(blocks), blocks) for r in rs]
    else:
        records = [r for b in blocks for r in trials_block(config, b)]
    return records, summarize(records)
