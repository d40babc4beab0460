"""DAPPER (1.7.1, the bench extra) on a truth of ours: its HMMs, its methods, its statistics.

``dapper_run(setting, method, N, options, xx, yy, seed)`` runs one of DAPPER's
``EnKF('Sqrt')``, ``PartFilt`` or ``LETKF`` on the given ``xx``, ``yy`` (our layout is
DAPPER's) with DAPPER's own random stream seeded by ``seed`` and returns its
``rmse.a``, ``rmv.a`` and the wall time of ``assimilate`` (which includes DAPPER's
per-step statistics: that is what a DAPPER run costs).
"""

from __future__ import annotations

import copy
import time

import numpy as np


def dapper_hmm(setting):
    """DAPPER's own HMM of ``setting`` with its Ko and burn-in."""
    import dapper.mods as modelling

    if setting.name == "sakov2012":
        from dapper.mods.Lorenz63.sakov2012 import HMM
    else:
        from dapper.mods.Lorenz96.sakov2008 import HMM
    HMM = copy.deepcopy(HMM)
    HMM.tseq = modelling.Chronology(setting.dt, dko=setting.dko, Ko=setting.Ko, BurnIn=setting.burn_in)
    return HMM


def dapper_method(method: str, N: int, options: dict):
    """DAPPER's xp for our method name and options (enkf -> EnKF('Sqrt') or LETKF with radius; pf -> PartFilt)."""
    import dapper.da_methods as da

    if method == "enkf":
        if "radius" in options:
            return da.LETKF(N=N, infl=options.get("inflation", 1.0), rot=options.get("rotate", False),
                            loc_rad=options["radius"])
        return da.EnKF("Sqrt", N=N, infl=options.get("inflation", 1.0), rot=options.get("rotate", False))
    if method == "pf":
        return da.PartFilt(N=N, reg=options.get("regularization", 0.0), NER=options.get("threshold", 1.0))
    raise ValueError(f"DAPPER has no {method!r} here (enkf, pf)")


def dapper_run(setting, method: str, N: int, options: dict, xx: np.ndarray, yy: np.ndarray, seed: int) -> dict:
    """One DAPPER run on (xx, yy); rmse_a, rmv_a, seconds, failure."""
    import dapper.tools.progressbar as pb
    from dapper.tools.seeding import set_seed

    pb.disable_progbar = True
    HMM = dapper_hmm(setting)
    xp = dapper_method(method, N, options)
    set_seed(int(seed) % (2**31 - 1) + 1)
    t0 = time.perf_counter()
    try:
        xp.assimilate(HMM, xx, yy)
    except Exception as exc:  # DAPPER raises RuntimeError on a non-finite ensemble
        return {"rmse_a": None, "rmv_a": None, "seconds": time.perf_counter() - t0, "lost_track": True,
                "failure": f"{type(exc).__name__}: {exc}"}
    seconds = time.perf_counter() - t0
    xp.stats.average_in_time()
    rmse = float(xp.avrgs.err.rms.a.val)
    return {"rmse_a": rmse, "rmv_a": float(xp.avrgs.spread.rms.a.val), "seconds": seconds,
            "lost_track": bool(not np.isfinite(rmse) or rmse > 2.0), "failure": None}
