r"""DAPPER's statistics of an ensemble run, and the energy score.

At analysis :math:`ko` with members :math:`x_j`, weights :math:`w_j` and truth :math:`x`:

.. math::

    \mathrm{rmse}_{ko} = \sqrt{\tfrac1n \textstyle\sum_i (\bar x_i - x_i)^2}, \qquad
    \mathrm{rmv}_{ko} = \sqrt{\tfrac1n \textstyle\sum_i \sigma_i^2}, \qquad
    \sigma_i^2 = \frac{\sum_j w_j (x_{ji} - \bar x_i)^2}{1 - \sum_j w_j^2},

with :math:`\bar x = \sum_j w_j x_j` (DAPPER's ``err.rms`` and ``spread.rms``:
``Stats.assess_ens``), and the energy score of the empirical measure
:math:`\sum_j w_j \delta_{x_j}` (Gneiting and Raftery 2007, :math:`\beta = 1`)

.. math::

    \mathrm{ES}_{ko} = \textstyle\sum_j w_j \|x_j - x\| - \tfrac12 \sum_{ij} w_i w_j \|x_i - x_j\| .

``rmse_a``, ``rmv_a`` and ``energy_a`` are their plain averages over the analyses after
the burn-in (DAPPER's ``rmse.a = avrgs.err.rms.a``, ``rmv.a``).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.distance import cdist

from .settings import LOST_TRACK


def analysis_rmse(means: np.ndarray, truths: np.ndarray) -> np.ndarray:
    """RMS over components of the mean's error at each analysis: means, truths (T, n) -> (T,)."""
    return np.sqrt(np.mean((np.asarray(means) - np.asarray(truths)) ** 2, axis=1))


def analysis_spread(members: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """rmv at each analysis (module docstring): members (T, N, n), weights (T, N) -> (T,)."""
    X = np.asarray(members)
    w = np.asarray(weights)
    mu = np.einsum("tj,tji->ti", w, X)
    var = np.einsum("tj,tji->ti", w, (X - mu[:, None, :]) ** 2)
    denom = 1.0 - np.sum(w * w, axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        var = np.where(denom[:, None] > 0, var / denom[:, None], 0.0)
    return np.sqrt(np.mean(var, axis=1))


def energy_score(members: np.ndarray, weights: np.ndarray, truth: np.ndarray) -> float:
    """Energy score of the weighted empirical measure at ``truth`` (module docstring); lower is better."""
    X = np.asarray(members)
    w = np.asarray(weights)
    first = float(w @ np.linalg.norm(X - truth, axis=1))
    second = float(w @ cdist(X, X) @ w)
    return first - 0.5 * second


def summarize_run(members: np.ndarray, weights: np.ndarray, truths: np.ndarray, scored: np.ndarray,
                  forecast_means: np.ndarray | None = None) -> dict:
    """rmse_a, rmv_a, energy_a (and rmse_f), lost_track of one run over the ``scored`` analyses.

    Parameters
    ----------
    members : ndarray (T, N, n)
        The analysis ensembles.
    weights : ndarray (T, N)
    truths : ndarray (T, n)
        The truth at the analysis times.
    scored : ndarray (T,) of bool
        The analyses after the burn-in.
    forecast_means : ndarray (T, n), optional
        The forecast means, for ``rmse_f``.
    """
    if not np.any(scored):
        raise ValueError("no analysis after the burn-in: lower the burn-in or run more analyses")
    mu = np.einsum("tj,tji->ti", weights, members)
    rmse = analysis_rmse(mu, truths)[scored]
    out = {
        "rmse_a": float(np.mean(rmse)),
        "rmv_a": float(np.mean(analysis_spread(members, weights)[scored])),
        "energy_a": float(np.mean([energy_score(members[t], weights[t], truths[t]) for t in np.flatnonzero(scored)])),
    }
    if forecast_means is not None:
        out["rmse_f"] = float(np.mean(analysis_rmse(forecast_means, truths)[scored]))
    out["lost_track"] = bool(out["rmse_a"] > LOST_TRACK)
    return out
