r"""The Lorenz benchmarks as data: DAPPER's hidden Markov models and the configured methods.

A :class:`Setting` is one of DAPPER's (1.7.1) hidden Markov models, field for field:

- ``sakov2012`` (``dapper.mods.Lorenz63.sakov2012``): Lorenz-63, :math:`dt = 0.01`,
  observed every ``dko = 25`` model steps, ``Ko = 1000`` (1001 analyses, :math:`T = 250.25`),
  burn-in :math:`4 T_{plot} = 16` time units, :math:`x_0 \sim \mathcal N(x_0, 2I)` with
  :math:`x_0 = (1.509, -1.531, 25.46)`, the full state observed with :math:`R = 2I`.
- ``sakov2008`` (``dapper.mods.Lorenz96.sakov2008``): Lorenz-96, 40 sites, :math:`F = 8`,
  :math:`dt = 0.05`, ``dko = 1``, ``Ko = 1000``, burn-in :math:`2 T_{plot} = 20`,
  :math:`x_0 \sim \mathcal N(e_1, 0.001 I)`, the full state observed with :math:`R = I`;
  localization geometry as DAPPER's ``nd_Id_localization((40,), (2,))``: sites and
  observations at :math:`0, \dots, 39` on a periodic ring of length 40.

The time layout is DAPPER's ``Chronology``: model steps :math:`k = 0, \dots, K` with
:math:`K = dko\,(Ko + 1)`, observations at :math:`k = dko\,(ko + 1)`, :math:`ko = 0, \dots, Ko`,
and the statistics averaged over the analyses with :math:`t = k\,dt >` burn-in (strict,
as ``Chronology.masko``).

A method is an entry ``name -> (update, options)``: ``update`` is a name of
:data:`~wasserstein_est.UPDATES`, the options are the update's keyword
arguments, plus ``radius`` (the Gaspari-Cohn localization radius, turned into a
:class:`~wasserstein_est.Localization` on the setting's
geometry).  :data:`TUNED` holds the default options per setting, method and ensemble
size N: chosen on three tuning truths and measured on held-out ones
(``benchmarks/lorenz_heldout.py``); an N not in the table takes the nearest one's.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: rmse.a above which a run has "lost track" (the issue's threshold; counted, and kept in the means).
LOST_TRACK = 2.0

#: Method names of ``wasserstein-est lorenz --methods``, and the update each one runs.
METHOD_UPDATES = {"enkf": "enkf", "pf": "pf", "etpf": "etpf", "hybrid_etpf": "hybrid_etpf"}


@dataclass(frozen=True)
class Setting:
    """One of DAPPER's hidden Markov models (module docstring).

    Attributes
    ----------
    name : str
    model : {"lorenz63", "lorenz96"}
    n : int
        State dimension (all of it observed, ``m = n``).
    dt : float
        Model time step.
    dko : int
        Model steps between observations.
    Ko : int
        Index of the last observation (``Ko + 1`` analyses).
    burn_in : float
        Analyses at times ``<= burn_in`` are left out of the statistics.
    x0 : tuple of float
        Mean of the initial state.
    x0_var : float
        The initial state's covariance is ``x0_var * I``.
    obs_var : float
        ``R = obs_var * I``.
    forcing : float
        Lorenz-96's F (unused for Lorenz-63).
    periodic : bool
        Localization distances on a ring of length ``n`` (Lorenz-96).
    """

    name: str
    model: str
    n: int
    dt: float
    dko: int
    Ko: int
    burn_in: float
    x0: tuple
    x0_var: float
    obs_var: float
    forcing: float = 8.0
    periodic: bool = False

    @property
    def K(self) -> int:
        """Last model step, ``dko * (Ko + 1)``."""
        return self.dko * (self.Ko + 1)

    def with_length(self, Ko: int | None = None, burn_in: float | None = None) -> "Setting":
        """The same model with another ``Ko`` or burn-in (short runs)."""
        from dataclasses import replace

        return replace(self, Ko=self.Ko if Ko is None else int(Ko),
                       burn_in=self.burn_in if burn_in is None else float(burn_in))

    def analysis_times(self) -> np.ndarray:
        """Times of the analyses, ``dt * dko * (ko + 1)`` for ko = 0..Ko (DAPPER's ``tto``)."""
        return (np.arange(self.dko, self.K + 1, self.dko)) * self.dt

    def scored(self) -> np.ndarray:
        """Boolean mask (Ko + 1,) of the analyses in the statistics: time > burn-in (DAPPER's ``masko``)."""
        return self.analysis_times() > self.burn_in

    def dynamics(self, steps: int | None = None):
        """The model as NonlinearDynamics: ``steps`` RK4 steps (default ``dko``: one forecast)."""
        from ...models.lorenz import lorenz63_dynamics, lorenz96_dynamics

        s = self.dko if steps is None else steps
        if self.model == "lorenz63":
            return lorenz63_dynamics(dt=self.dt, steps=s)
        return lorenz96_dynamics(n=self.n, forcing=self.forcing, dt=self.dt, steps=s)

    def tendency(self):
        """The model's time derivative on states (..., n)."""
        from ...models.lorenz import lorenz63_tendency, lorenz96_tendency

        if self.model == "lorenz63":
            return lorenz63_tendency
        return lambda X: lorenz96_tendency(X, self.forcing)

    def measurement(self):
        """The full-state sensor ``y = x + v``, ``v ~ N(0, obs_var I)``."""
        from ...models.measurement import LinearMeasurement

        return LinearMeasurement(np.eye(self.n), self.obs_var * np.eye(self.n))

    def localization(self, radius: float):
        """Gaspari-Cohn localization of the given radius on the setting's geometry (DAPPER's)."""
        from ...updates.ensemble.localization import Localization

        sites = np.arange(self.n, dtype=float)
        return Localization(radius, sites, sites, domain=(float(self.n),) if self.periodic else None)


SETTINGS = {
    "sakov2012": Setting("sakov2012", "lorenz63", 3, 0.01, 25, 1000, 16.0, (1.509, -1.531, 25.46), 2.0, 2.0),
    "sakov2008": Setting("sakov2008", "lorenz96", 40, 0.05, 1, 1000, 20.0, tuple([1.0] + [0.0] * 39), 0.001, 1.0,
                         forcing=8.0, periodic=True),
}

#: Default options per setting, method and N (module docstring; ``benchmarks/lorenz_heldout.py`` tunes them).
TUNED = {
    # sakov2012: enkf and pf at DAPPER's suggested tuning of this HMM (EnKF('Sqrt', N=10, infl=1.02,
    # rot=True); PartFilt(N=100, reg=2.4, NER=0.3)) at every N; etpf and hybrid_etpf chosen from the grids of
    # benchmarks/lorenz_heldout.py on tuning truths 100-102 at Ko = 500 (7 ETPF entries, 12 hybrid entries with
    # the second-order correction and the adaptive alpha among them; the adaptive alpha was chosen at no N)
    "sakov2012": {
        "enkf": {N: {"inflation": 1.02, "rotate": True} for N in (10, 20, 50, 100)},
        "pf": {N: {"threshold": 0.3, "regularization": 2.4} for N in (10, 20, 50, 100)},
        "etpf": {10: {"rejuvenation": 0.6}, 20: {"rejuvenation": 0.6}, 50: {"rejuvenation": 0.3},
                 100: {"rejuvenation": 0.15, "second_order": True}},
        "hybrid_etpf": {10: {"alpha": 0.05, "rejuvenation": 0.05, "inflation": 1.02, "rotate": True},
                        20: {"alpha": 0.05, "rejuvenation": 0.05, "inflation": 1.02, "rotate": True},
                        50: {"alpha": 0.3, "rejuvenation": 0.05, "second_order": True, "inflation": 1.02,
                             "rotate": True},
                        100: {"alpha": 0.3, "rejuvenation": 0.05, "second_order": True, "inflation": 1.02,
                              "rotate": True}},
    },
    # sakov2008: the LETKF and the localized hybrid chosen from grids of equal size (24 entries each at N = 20,
    # 12 at N = 40) on tuning truths 100-102 (Ko = 500, burn-in 5) by benchmarks/lorenz_heldout.py; the localized
    # ETPF alone by hand (it loses track); the PF is not expected to track at these N.
    "sakov2008": {
        "enkf": {20: {"inflation": 1.01, "rotate": True, "radius": 12.0},
                 40: {"inflation": 1.01, "rotate": True, "radius": 20.0}},
        "pf": {N: {"threshold": 0.5, "regularization": 1.0} for N in (20, 40)},
        "etpf": {N: {"rejuvenation": 0.2, "radius": 4.0} for N in (20, 40)},
        "hybrid_etpf": {20: {"alpha": 0.05, "rejuvenation": 0.05, "inflation": 1.04, "rotate": True, "radius": 8.0},
                        40: {"alpha": 0.02, "rejuvenation": 0.05, "inflation": 1.02, "rotate": True, "radius": 20.0}},
    },
}


def get_setting(name: str) -> Setting:
    """The setting called ``name``, else a ValueError listing them."""
    if name not in SETTINGS:
        raise ValueError(f"setting must be one of {', '.join(SETTINGS)}; got {name!r}")
    return SETTINGS[name]


def default_options(setting: str, method: str, N: int) -> dict:
    """The tuned options of ``method`` at ensemble size N (the nearest tabulated N; ties to the smaller)."""
    if method not in METHOD_UPDATES:
        raise ValueError(f"method must be one of {', '.join(METHOD_UPDATES)}; got {method!r}")
    table = TUNED[get_setting(setting).name][method]
    near = min(table, key=lambda k: (abs(np.log(k / N)), k))
    return dict(table[near])
