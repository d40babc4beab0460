r"""Monte Carlo campaigns of the robust-filter experiment on the generic engine.

:func:`run_campaign` runs :func:`campaign_trial` (one trial of
:func:`~.experiment.trial`, every setting, filter and grid value) through
:func:`wasserstein_est.experiments.campaign.run_campaign`, in lockstep blocks of up to :data:`BLOCK`
trials per task (:func:`campaign_block`; at least one block per worker): serial, local worker
processes or a Dask scheduler, a results folder that is never overwritten,
validated ``--resume``, Ctrl-C without a half-done trial (see that module).
Trial ``t`` draws its trajectories from ``SeedSequence([seed, t])`` only, so the
engine and the worker count change no number.

Each stored error is rounded to :data:`SIGNIFICANT` significant digits (a
relative change below :math:`5 \cdot 10^{-7}`, i.e. below :math:`2.2 \cdot
10^{-6}` dB): a trial of the default configuration is then about 0.9 MB of
JSON, and the paper's 500 trials with both 11-point grids about 0.8 GB.
"""

from __future__ import annotations

from ..campaign import CampaignError, CampaignInterrupted, read_trials, report_work, run_campaign as _run_campaign
from .experiment import SETTINGS, RobustConfig, trials_block

#: Trials per task: each worker runs its trials in lockstep blocks of at most this many (the covariance
#: recursions are shared by the block; a block's records take ~1.6 MB each in memory at the paper's grids).
BLOCK = 50

__all__ = ["BLOCK", "CampaignError", "CampaignInterrupted", "SIGNIFICANT", "campaign_block", "campaign_trial",
           "read_trials", "run_campaign", "validate_record"]

#: Significant digits of the stored per-step errors.
SIGNIFICANT = 7


def _round(values: list) -> list:
    return [float(f"{v:.{SIGNIFICANT}g}") for v in values]


def _rounded(rec: dict) -> dict:
    for per in rec["errors"].values():
        per["kf"] = _round(per["kf"])
        for filt in ("wkf", "kl", "kl_filtered"):
            per[filt] = {k: _round(v) for k, v in per[filt].items()}
    return rec


def campaign_block(config: RobustConfig, trial_ids: list) -> list[dict]:
    """:func:`~.experiment.trials_block` with the errors rounded to :data:`SIGNIFICANT` digits (JSON-ready).

    Parameters
    ----------
    config : RobustConfig
    trial_ids : list of int

    Returns
    -------
    list of dict
        One record per trial, as :func:`campaign_trial`'s.

    Raises
    ------
    CampaignError
        If a filter cannot be run as configured (e.g. a Frank-Wolfe solve that does not converge).
    """
    try:
        # one unit of progress per setting and trial (the block runs its trials in lockstep, setting by setting)
        def setting_done(_name):
            for t in trial_ids:
                report_work(1, trial=t)

        return [_rounded(r) for r in trials_block(config, trial_ids, setting_done)]
    except ValueError as exc:
        raise CampaignError(str(exc)) from None


def campaign_trial(config: RobustConfig, t: int) -> dict:
    """:func:`~.experiment.trial` with the errors rounded to :data:`SIGNIFICANT` digits (JSON-ready).

    Reports one unit of work per finished setting to the campaign engine
    (:func:`~wasserstein_est.experiments.campaign.report_work`).

    Parameters
    ----------
    config : RobustConfig
    t : int
        Trial index.

    Returns
    -------
    dict
        ``{"trial_id", "errors": {setting: {"kf": [T], "wkf": {rho: [T]}, "kl": {c: [T]},
        "kl_filtered": {c: [T]}}}, "wkf_info": {...}}``.
    """
    return campaign_block(config, [t])[0]


def validate_record(config: RobustConfig, rec: dict) -> None:
    """Check that a stored record is complete for ``config``.

    Parameters
    ----------
    config : RobustConfig
    rec : dict
        One line of ``trials.jsonl``.

    Raises
    ------
    ValueError
        Naming what is missing or wrong: a setting, a filter, a grid value,
        or a curve that is not ``T`` positive numbers.
    """
    errors = rec.get("errors")
    if not isinstance(errors, dict) or set(errors) != set(config.settings):
        got = sorted(errors) if isinstance(errors, dict) else errors
        raise ValueError(f"'errors' must hold the settings {', '.join(config.settings)}; got {got!r}")
    grids = {"wkf": [repr(float(r)) for r in config.rhos], "kl": [repr(float(c)) for c in config.cs]}
    grids["kl_filtered"] = grids["kl"]
    for name, per in errors.items():
        if not isinstance(per, dict) or set(per) != {"kf", *grids}:
            raise ValueError(f"setting {name}: must hold the filters kf, kl, kl_filtered, wkf")
        curves = [("kf", per["kf"])]
        for filt, keys in grids.items():
            if not isinstance(per[filt], dict) or set(per[filt]) != set(keys):
                raise ValueError(f"setting {name}, filter {filt}: must hold the grid values {', '.join(keys)}")
            curves.extend((f"{filt} {k}", per[filt][k]) for k in keys)
        for label, curve in curves:
            if (not isinstance(curve, list) or len(curve) != config.T
                    or not all(isinstance(v, (int, float)) and v >= 0 for v in curve)):
                raise ValueError(f"setting {name}, {label}: must be {config.T} non-negative numbers")


def run_campaign(config: RobustConfig, out, *, trials: int = 1, workers: int = 1, scheduler: str | None = None,
                 resume: bool = False, force: bool = False, continue_same: bool = False, progress=None,
                 notify=None, work=None) -> list[dict]:
    """Run robust-experiment trials ``0 .. trials-1`` into the folder ``out``; their records, sorted by trial.

    Parameters
    ----------
    config : RobustConfig
    out : path
        Results folder (``config.json``, ``trials.jsonl``).
    trials : int
        Number of independent trials (each runs all of ``config.settings``).
    workers : int
        Local worker processes (1 = this process).
    scheduler : str, optional
        Address of a running Dask scheduler, ``tcp://host:port``; overrides ``workers``.
    resume, force : bool
        Continue the campaign in ``out`` / discard it and start over.
    continue_same : bool
        Continue ``out`` if it holds a campaign of this configuration (see the engine).
    progress : callable, optional
        ``progress(done, total)``.
    notify : callable, optional
        ``notify(message)`` for one-line reports.
    work : callable, optional
        ``work(trial, 1)`` after each finished setting of a running trial (not on Dask).

    Returns
    -------
    list of dict

    Raises
    ------
    CampaignError
        See :func:`wasserstein_est.experiments.campaign.run_campaign`; also an
        unknown setting name in ``config.settings``.
    CampaignInterrupted
        On Ctrl-C, with the complete trials kept.
    """
    known = [s[0] for s in SETTINGS]
    bad = [s for s in config.settings if s not in known]
    if bad or not config.settings:
        raise CampaignError(f"settings must be a non-empty subset of {', '.join(known)}; got {', '.join(bad) or 'none'}")
    return _run_campaign(config, campaign_trial, trials, out, workers=workers, scheduler=scheduler, resume=resume,
                         force=force, continue_same=continue_same, validate=validate_record, progress=progress,
                         notify=notify, work=work, block_fn=campaign_block, block_size=BLOCK)
