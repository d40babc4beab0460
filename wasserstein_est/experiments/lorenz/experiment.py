r"""One trial of the Lorenz benchmark: one truth, every configured method at every ensemble size.

A trial draws (or reads) the truth and observations in DAPPER's layout
(:mod:`.truth`), then runs each method as DAPPER runs a ``da_method``: the initial
ensemble drawn from the setting's :math:`\mathcal N(x_0, \sigma_0^2 I)`, one forecast of
``dko`` RK4 steps and one analysis per observation
(:func:`~wasserstein_est.run_filter` with an
:class:`~wasserstein_est.Ensemble`), and scores the analyses after the
burn-in (:mod:`.stats`); the particle filter's analysis is scored before resampling (its
importance-weighted forecast), as DAPPER's ``PartFilt`` assesses it.  A run that raises is recorded with its error and counted as
lost track.

Random streams: trial ``t`` draws its truth from ``SeedSequence(seed, spawn_key=(t, 0))``
and method ``name`` at size N its initial ensemble and filter noise from
``SeedSequence(seed, spawn_key=(t, 1, crc32(name), N))``, so adding a method or a size
changes no other number.
"""

from __future__ import annotations

import time
import zlib
from dataclasses import dataclass, field

import numpy as np

from ..campaign import report_work
from .settings import METHOD_UPDATES, default_options, get_setting
from .stats import summarize_run
from .truth import load_truth, observation_steps, simulate_truth


@dataclass(frozen=True)
class LorenzConfig:
    """A Lorenz campaign: setting, methods with their options per N, sizes, seed and truth.

    Attributes
    ----------
    setting : str
        ``"sakov2012"`` or ``"sakov2008"``.
    methods : tuple of str
        Names from :data:`~.settings.METHOD_UPDATES`.
    ensemble_sizes : tuple of int
        Every method runs at every N (N >= 2).
    seed : int
    truth : str, optional
        A ``.npz`` truth file; then every trial runs on it (trials differ in the
        filters' streams only).  ``truth_sha256`` identifies its bytes.
    Ko, burn_in : optional
        Shorter runs than the setting's (``Ko`` is read from a truth file).
    options : dict, optional
        ``{method: {str(N): options}}``; default :data:`~.settings.TUNED`'s.
    """

    setting: str = "sakov2012"
    methods: tuple = ("enkf", "pf", "etpf", "hybrid_etpf")
    ensemble_sizes: tuple = (20,)
    seed: int = 2012
    truth: str | None = None
    truth_sha256: str | None = None
    Ko: int | None = None
    burn_in: float | None = None
    options: dict = field(default_factory=dict)

    def __post_init__(self):
        get_setting(self.setting)
        if not self.methods:
            raise ValueError("methods must name at least one method")
        unknown = [m for m in self.methods if m not in METHOD_UPDATES]
        if unknown:
            raise ValueError(f"unknown method(s) {', '.join(unknown)}; choose from {', '.join(METHOD_UPDATES)}")
        if len(set(self.methods)) != len(self.methods):
            raise ValueError(f"methods must not repeat a name; got {','.join(self.methods)}")
        if not self.ensemble_sizes or any(isinstance(N, bool) or not isinstance(N, (int, np.integer)) or N < 2
                                          for N in self.ensemble_sizes):
            raise ValueError(f"ensemble_sizes must be whole numbers >= 2; got {self.ensemble_sizes!r}")
        if self.Ko is not None and (not isinstance(self.Ko, (int, np.integer)) or self.Ko < 0):
            raise ValueError(f"Ko must be a whole number >= 0 (the last observation's index); got {self.Ko!r}")
        if self.burn_in is not None and not (np.isfinite(self.burn_in) and self.burn_in >= 0):
            raise ValueError(f"burn_in must be a non-negative time; got {self.burn_in!r}")
        if self.truth is None and not np.any(self.resolved_setting().scored()):
            st = self.resolved_setting()
            raise ValueError(f"burn_in {st.burn_in:g} leaves no analysis to score (the last is at t = "
                             f"{st.analysis_times()[-1]:g}); lower the burn-in or raise Ko")
        opts = {m: {str(N): dict(self.options.get(m, {}).get(str(N), default_options(self.setting, m, N)))
                    for N in self.ensemble_sizes} for m in self.methods}
        object.__setattr__(self, "options", opts)
        object.__setattr__(self, "methods", tuple(self.methods))
        object.__setattr__(self, "ensemble_sizes", tuple(int(N) for N in self.ensemble_sizes))

    def resolved_setting(self):
        """The setting with this campaign's ``Ko`` and burn-in."""
        return get_setting(self.setting).with_length(self.Ko, self.burn_in)


def method_seed(seed: int, trial: int, name: str, N: int) -> np.random.SeedSequence:
    """The stream of method ``name`` at size N in trial ``trial`` (module docstring)."""
    return np.random.SeedSequence(seed, spawn_key=(trial, 1, zlib.crc32(name.encode()), N))


def truth_seed(seed: int, trial: int) -> np.random.SeedSequence:
    """The stream of trial ``trial``'s truth (module docstring)."""
    return np.random.SeedSequence(seed, spawn_key=(trial, 0))


def update_options(setting, options: dict) -> dict:
    """The update's keyword arguments: ``radius`` becomes the setting's Localization."""
    opts = dict(options)
    radius = opts.pop("radius", None)
    if radius is not None:
        opts["localization"] = setting.localization(radius)
    return opts


def run_method(setting, update: str, options: dict, N: int, xx: np.ndarray, yy: np.ndarray,
               rng: np.random.Generator) -> dict:
    """One filter run on a truth; its statistics, wall time, and ``failure`` (None or the error).

    The initial ensemble is ``N`` draws of the setting's initial distribution
    from ``rng``, which then drives the update's noise (one stream).
    """
    from ...filtering.loop import run_filter
    from ...types.ensemble import Ensemble

    n = setting.n
    E0 = np.asarray(setting.x0) + np.sqrt(setting.x0_var) * rng.standard_normal((N, n))
    kw = update_options(setting, options)
    t0 = time.perf_counter()
    try:
        run = run_filter(Ensemble(E0), setting.dynamics(), setting.measurement(), yy, update=update, rng=rng, **kw)
    except (ValueError, FloatingPointError, np.linalg.LinAlgError) as exc:
        return {"rmse_a": None, "rmv_a": None, "energy_a": None, "rmse_f": None, "lost_track": True,
                "seconds": time.perf_counter() - t0, "failure": f"{type(exc).__name__}: {exc}", "degenerate": None,
                "alpha_mean": None}
    seconds = time.perf_counter() - t0
    if update == "pf":  # DAPPER's PartFilt assesses the analysis before resampling: the weighted forecast
        members = np.stack([p.members for p in run.priors])
        weights = np.stack([r.weights for r in run.results])
    else:
        members = np.stack([p.members for p in run.posteriors])
        weights = np.stack([p.weights for p in run.posteriors])
    fmeans = np.stack([p.mean for p in run.priors])
    out = summarize_run(members, weights, xx[observation_steps(setting)], setting.scored(), fmeans)
    out["seconds"] = seconds
    out["failure"] = None
    out["degenerate"] = int(sum(s == "degenerate" for s in run.statuses))
    alphas = [r.alpha for r in run.results if getattr(r, "alpha", None) is not None]
    out["alpha_mean"] = float(np.mean(alphas)) if alphas else None  # the hybrid's bridging parameter, per step
    return out


def trial_truth(config: LorenzConfig, trial: int) -> tuple[np.ndarray, np.ndarray]:
    """The truth of trial ``trial``: the configured file's, or a fresh simulation."""
    setting = config.resolved_setting()
    if config.truth is not None:
        xx, yy = load_truth(config.truth, setting)
        if config.Ko is None:
            return xx, yy
        if config.Ko + 1 > yy.shape[0]:
            raise ValueError(f"Ko = {config.Ko} needs {config.Ko + 1} observations; the truth file "
                             f"{config.truth} holds {yy.shape[0]}")
        return xx[:setting.dko * (config.Ko + 1) + 1], yy[:config.Ko + 1]
    return simulate_truth(setting, np.random.default_rng(truth_seed(config.seed, trial)))


def warm_imports() -> None:
    """Import what the updates import lazily (POT, scipy.stats), so that no run's wall time holds an import."""
    import ot  # noqa: F401
    import scipy.stats  # noqa: F401


def run_trial(config: LorenzConfig, trial: int) -> dict:
    """Run every method at every N on trial ``trial``'s truth; the campaign record.

    Reports one unit of work per finished run (method and N) to the campaign engine
    (:func:`~wasserstein_est.experiments.campaign.report_work`).

    Returns
    -------
    dict
        ``{"trial", "truth": {"source", "x0"}, "runs": {method: {str(N): stats}}}``
        with the stats of :func:`run_method`.
    """
    warm_imports()
    setting = config.resolved_setting()
    xx, yy = trial_truth(config, trial)
    if config.truth is not None:
        setting = setting.with_length(Ko=yy.shape[0] - 1)
    runs = {}
    for name in config.methods:
        runs[name] = {}
        for N in config.ensemble_sizes:
            rng = np.random.default_rng(method_seed(config.seed, trial, name, N))
            runs[name][str(N)] = run_method(setting, METHOD_UPDATES[name], config.options[name][str(N)], N, xx, yy,
                                            rng)
            report_work(1)  # one unit of progress per finished run (a long trial is not a silence)
    source = config.truth if config.truth is not None else "simulated"
    return {"trial": trial, "truth": {"source": source, "x0": xx[0].tolist()}, "runs": runs}
