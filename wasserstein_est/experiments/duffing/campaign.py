"""Monte Carlo campaigns of the Duffing experiment on the generic engine.

:func:`run_campaign` runs :func:`~.experiment.run_trial` through
:func:`wasserstein_est.experiments.campaign.run_campaign` (serial, local
processes or a Dask cluster; see that module for what is guaranteed: no
overwrite, validated resume, a folder lock, Ctrl-C without a half-done trial,
no orphan workers) and checks on resume that each stored record is complete:
:func:`validate_record`.  Trial ``t`` always uses the same random streams
(:func:`~.experiment.trial_streams`), so the engine and the worker count do not
change any number.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from ... import __version__
from ..campaign import (
    CONFIG_FILE,
    CampaignError,
    CampaignInterrupted,
    CampaignWarning,
    read_trials,
    run_campaign as _run_campaign,
)
from .experiment import DuffingConfig, run_trial

__all__ = ["CampaignError", "CampaignInterrupted", "CampaignWarning", "read_trials", "run_campaign",
           "validate_record"]

_TRACE_KEYS = ("means", "covs", "seconds", "extras", "failure", "failed_at")


def validate_record(config: DuffingConfig, rec: dict) -> None:
    """Check that a stored trial record is complete for ``config``.

    Raises
    ------
    ValueError
        Naming what is missing: the truth or measurements of every step, each
        configured filter, each filter's ``steps`` estimates (or fewer with a
        recorded failure at the step where they stop).
    """
    steps = config.steps
    for key, n in (("truth", steps + 1), ("measurements", steps)):
        v = rec.get(key)
        if not isinstance(v, list) or len(v) != n:
            raise ValueError(f"{key!r} must hold {n} entries; got {len(v) if isinstance(v, list) else v!r}")
    filters = rec.get("filters")
    if not isinstance(filters, dict) or set(filters) != set(config.filters):
        got = sorted(filters) if isinstance(filters, dict) else filters
        raise ValueError(f"'filters' must be {', '.join(config.filters)}; got {got!r}")
    for name, tr in filters.items():
        if not isinstance(tr, dict) or any(k not in tr for k in _TRACE_KEYS):
            raise ValueError(f"filter {name} lacks {', '.join(k for k in _TRACE_KEYS if k not in (tr or {}))}")
        n = len(tr["means"])
        if any(not isinstance(tr[k], list) or len(tr[k]) != n for k in ("covs", "seconds", "extras")):
            raise ValueError(f"filter {name} has lists of different lengths")
        if tr["failure"] is None and n != steps:
            raise ValueError(f"filter {name} has {n} of {steps} steps")
        if tr["failure"] is not None and tr["failed_at"] != n:
            raise ValueError(f"filter {name} failed at step {tr['failed_at']!r} but has {n} estimates")


def _trial(config: DuffingConfig, trial: int) -> dict:
    return run_trial(config, trial)  # looked up at call time (tests count the calls)


def run_campaign(
    config: DuffingConfig,
    out,
    *,
    trials: int = 1,
    workers: int = 1,
    scheduler: str | None = None,
    resume: bool = False,
    force: bool = False,
    continue_same: bool = False,
    progress=None,
    notify=None,
) -> list[dict]:
    """Run Duffing trials ``0 .. trials-1`` and return their records, sorted by trial.

    Parameters
    ----------
    config : DuffingConfig
    out : path
        Results folder; ``config.json`` and ``trials.jsonl`` are written there.
    trials : int
        Number of independent trials.
    workers : int
        Local worker processes (1 = run in this process).
    scheduler : str, optional
        Address of an existing Dask distributed scheduler (``tcp://host:port``);
        overrides ``workers``.
    resume : bool
        Continue the campaign in ``out`` (validated records kept, the rest rerun).
    force : bool
        Discard the campaign in ``out`` and start over.
    continue_same : bool
        Continue ``out`` if it holds a campaign of this configuration (see the engine).
    progress : callable, optional
        ``progress(done, total)`` in trials.
    notify : callable, optional
        ``notify(message)`` for one-line reports (rejected records, stale lock).

    Raises
    ------
    CampaignError
        See :func:`wasserstein_est.experiments.campaign.run_campaign`.
    CampaignInterrupted
        On Ctrl-C, with the complete trials kept.
    """
    records = _run_campaign(config, _trial, trials, out, workers=workers, scheduler=scheduler, resume=resume,
                            force=force, continue_same=continue_same, validate=validate_record, progress=progress,
                            notify=notify)
    _record_version(Path(out) / CONFIG_FILE)
    return records


def _record_version(path: Path) -> None:
    """Add ``package_version`` (the version that ran the campaign) to the engine's ``config.json``.

    Written after the run, atomically (a temporary file renamed over it); the
    resume check reads only its ``config`` entry, so the version never blocks a resume.
    """
    saved = json.loads(path.read_text())
    saved["package_version"] = __version__
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(saved, indent=1) + "\n")
    os.replace(tmp, path)
