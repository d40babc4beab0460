"""Lorenz campaigns on the generic engine (:mod:`wasserstein_est.experiments.campaign`).

One trial is one truth (or, with a truth file, one set of filter streams on it) running
every configured method at every ensemble size (:func:`~.experiment.run_trial`); the
engine appends each finished record to ``trials.jsonl`` and, on resume, keeps the
records that pass :func:`validate_record` and reruns the rest.
"""

from __future__ import annotations

from ..campaign import CampaignError, CampaignInterrupted, read_trials, run_campaign as _run_campaign
from .experiment import LorenzConfig, run_trial

__all__ = ["CampaignError", "CampaignInterrupted", "read_trials", "run_campaign", "validate_record"]

_STAT_KEYS = ("rmse_a", "rmv_a", "energy_a", "rmse_f", "lost_track", "seconds", "failure")


def validate_record(config: LorenzConfig, rec: dict) -> None:
    """Check that a stored record holds every method at every N with its statistics.

    Raises
    ------
    ValueError
        Naming the missing method, size or statistic.
    """
    runs = rec.get("runs")
    if not isinstance(runs, dict) or set(runs) != set(config.methods):
        got = sorted(runs) if isinstance(runs, dict) else runs
        raise ValueError(f"'runs' must hold the methods {', '.join(config.methods)}; got {got!r}")
    for name, byN in runs.items():
        want = {str(N) for N in config.ensemble_sizes}
        if not isinstance(byN, dict) or set(byN) != want:
            raise ValueError(f"method {name} must hold the sizes {', '.join(sorted(want))}")
        for N, st in byN.items():
            missing = [k for k in _STAT_KEYS if not isinstance(st, dict) or k not in st]
            if missing:
                raise ValueError(f"method {name} at N={N} lacks {', '.join(missing)}")


def _trial(config: LorenzConfig, trial: int) -> dict:
    return run_trial(config, trial)


def run_campaign(config: LorenzConfig, out, *, trials: int = 1, workers: int = 1, scheduler: str | None = None,
                 resume: bool = False, force: bool = False, continue_same: bool = False, progress=None,
                 notify=None, work=None) -> list[dict]:
    """Run Lorenz trials ``0 .. trials-1``; their records sorted by trial.

    Parameters and errors as :func:`wasserstein_est.experiments.campaign.run_campaign`
    (``out`` the results folder; ``resume`` keeps the valid records, ``force``
    discards the folder's campaign, ``continue_same`` continues a campaign of the
    same configuration, as a rerun of the command does); ``work(trial, 1)`` after each
    finished run of a method at one N inside a running trial (not on Dask).
    """
    return _run_campaign(config, _trial, trials, out, workers=workers, scheduler=scheduler, resume=resume,
                         force=force, continue_same=continue_same, validate=validate_record, progress=progress,
                         notify=notify, work=work)
