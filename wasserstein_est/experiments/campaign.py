"""Monte Carlo campaigns that lose nothing: a generic engine for independent trials.

An experiment supplies a configuration (a dataclass), a picklable trial
function ``trial_fn(config, trial) -> dict`` and, optionally, a record
validator; :func:`run_campaign` runs trials ``0 .. n_trials - 1`` serially, on
local worker processes or on a Dask scheduler and appends each finished record
to ``trials.jsonl`` in the results folder (one JSON line, flushed and fsynced).

What is guaranteed
------------------
- *Nothing finished is overwritten or dropped.*  A non-empty folder is refused
  unless ``resume`` (continue it) or ``force`` (discard it) is given, or
  ``continue_same`` and it holds a campaign of the same configuration (then it
  is continued; a different configuration is refused with the fields named,
  :class:`~wasserstein_est.experiments.campaign.CampaignConfigMismatch`); ``resume`` without a readable
  ``config.json`` is refused and leaves every file as it is.
- *Nothing foreign is mixed in.*  Every record carries the campaign's
  ``fingerprint`` (:func:`~wasserstein_est.experiments.campaign.fingerprint`: a hash of the configuration, seed
  included).  On resume each line is validated: UTF-8 JSON object, ``trial`` an
  integer in range, one record per trial, matching fingerprint, and the
  experiment's own ``validate(config, record)`` (e.g. all steps present).  A
  line that fails -- torn by a kill, undecodable bytes, another seed -- is
  reported, moved verbatim to ``trials.rejected.jsonl`` and its trial is run
  again.
- *Nothing changed after it was written is trusted.*  Every record carries a
  ``checksum`` next to its ``fingerprint`` (:func:`record_checksum`: a hash of
  its payload, trial and fingerprint included).  A record whose content no
  longer matches it (one digit changed by bit rot or an edit, still valid
  JSON) is rejected and its trial rerun.  Records written before records
  carried checksums (no ``checksum`` field) cannot be verified: they are
  rejected the same way and their trials rerun (the old lines are kept
  verbatim in ``trials.rejected.jsonl``).
- *No duplicate is kept blindly.*  When a trial has more than one valid
  record, none is kept: all go to ``trials.rejected.jsonl``, the trial is
  rerun, and ``notify`` names the line its result matches (or says that none
  does); the rerun's record is kept.
- *One campaign per folder.*  An exclusive ``fcntl.flock`` on ``campaign.lock``
  (which holds the owner's pid) refuses a second concurrent campaign; a lock
  left by a dead process is reported and taken over.
- *Ctrl-C stops, and records nothing half done.*  Each trial runs under an
  :class:`~wasserstein_est._interrupt.InterruptGuard` (native solvers such as
  CasADi's Ipopt swallow SIGINT), the write of a record is not interruptible,
  and :class:`CampaignInterrupted` (a ``KeyboardInterrupt``) is raised with the
  count of complete trials kept.
- *No orphans.*  Local workers die with the main process, even on SIGKILL
  (``PR_SET_PDEATHSIG`` on Linux, and a parent watchdog thread elsewhere).
- *Clear errors.*  Every folder or file problem (not a folder, read-only, disk
  full, truncated ``config.json``, ``trials.jsonl`` that is a folder) and an
  unreachable scheduler raise :class:`CampaignError` with one line; the
  scheduler is checked before anything is written.

Trial ``t`` must depend only on ``(config, t)`` (e.g. its random streams are
``SeedSequence(seed, spawn_key=(t,))``), so the engine and the worker count do
not change any number.  Serial runs and worker processes use one BLAS thread
(threadpoolctl) so that they compute identically.

Interface
---------
``run_campaign(config, trial_fn, n_trials, out, *, workers=1, scheduler=None,
resume=False, force=False, continue_same=False, validate=None, progress=None,
notify=None, work=None)``
returns the records sorted by trial.  ``progress(done, total)`` is called at the
start and after each trial; ``notify(message)`` receives one-line reports
(rejected records, a stale lock taken over); without it they are issued as
:class:`~wasserstein_est.experiments.campaign.CampaignWarning`; ``work(trial, units)`` receives what a running trial
reports with :func:`~wasserstein_est.experiments.campaign.report_work` (progress inside a long trial).  The library
never prints.
"""

from __future__ import annotations

import ctypes
import dataclasses
import errno
import fcntl
import hashlib
import json
import os
import re
import signal
import socket
import sys
import threading
import time
import warnings
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from typing import Callable

from .._interrupt import InterruptGuard

TRIALS_FILE = "trials.jsonl"
CONFIG_FILE = "config.json"
REJECTED_FILE = "trials.rejected.jsonl"
LOCK_FILE = "campaign.lock"

#: Workers ask Linux to kill them when the parent dies (prctl PR_SET_PDEATHSIG); the
#: parent watchdog thread is the fallback elsewhere.
USE_PDEATHSIG = sys.platform.startswith("linux")

#: Seconds allowed to reach a Dask scheduler before the campaign is refused.
SCHEDULER_TIMEOUT = 2.0

_ADDRESS = re.compile(r"^(?:(tcp|tls|ws|wss|inproc|ucx)://)?(\[[0-9a-fA-F:]+\]|[A-Za-z0-9._-]+)(?::(\d{1,5}))?(/.*)?$")


class CampaignError(ValueError):
    """A campaign cannot start or go on (bad options, folder or file problems, unreachable scheduler)."""


class CampaignConfigMismatch(CampaignError):
    """The results folder holds a campaign of another configuration.

    ``differences`` maps each differing configuration field to ``(saved, given)``
    (JSON values), so that a command line can name its own options.
    """

    def __init__(self, message: str, path: Path, differences: dict):
        super().__init__(message)
        self.path, self.differences = path, differences


class CampaignWarning(UserWarning):
    """A report about a campaign folder (rejected records, a stale lock taken over)."""


class CampaignInterrupted(KeyboardInterrupt):
    """Ctrl-C stopped the campaign; ``done`` complete trials are kept in ``trials.jsonl``."""

    def __init__(self, done: int, path: Path):
        super().__init__(f"interrupted; {done} complete trial(s) kept in {path}")
        self.done, self.path = done, path


def config_dict(config) -> dict:
    """The configuration as plain JSON data (tuples become lists)."""
    if not dataclasses.is_dataclass(config) or isinstance(config, type):
        raise CampaignError(f"config must be a dataclass instance; got {type(config).__name__}")
    return json.loads(json.dumps(dataclasses.asdict(config)))


def fingerprint(config) -> str:
    """Hash identifying a campaign: SHA-256 of the configuration's canonical JSON (seed included)."""
    text = json.dumps(config_dict(config), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def record_checksum(record: dict) -> str:
    """SHA-256 (16 hex digits) of a record's payload: its canonical JSON without the ``checksum`` field.

    The payload includes ``trial`` and ``fingerprint``, so a record cannot be
    moved to another trial or campaign either; floats are written by their
    shortest round-trip repr, so a record read back gives the same checksum.
    """
    payload = {k: v for k, v in record.items() if k != "checksum"}
    text = json.dumps(payload, sort_keys=True, separators=(",", ":"), allow_nan=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


# --------------------------------------------------------------------------- reading and validating records


@dataclasses.dataclass
class TrialsFile:
    """The outcome of reading a ``trials.jsonl``: valid records and rejected lines."""

    records: dict  #: trial -> record, the valid ones
    rejected: list  #: (line number, raw bytes, reason) of every other line
    #: trial -> [(line number, record)] of trials with more than one valid record (none of them is kept)
    duplicates: dict = dataclasses.field(default_factory=dict)


def _check_record(rec, n_trials: int, fp: str | None, validate, config) -> str | None:
    if not isinstance(rec, dict):
        return f"not a JSON object but {type(rec).__name__}"
    t = rec.get("trial")
    if isinstance(t, bool) or not isinstance(t, int):
        return f"'trial' must be an integer; got {t!r}"
    if n_trials is not None and not 0 <= t < n_trials:
        return f"trial {t} is outside 0 .. {n_trials - 1}"
    if fp is not None and rec.get("fingerprint") != fp:
        return f"trial {t} belongs to another campaign (fingerprint {rec.get('fingerprint')!r}, expected {fp!r})"
    if validate is not None:
        try:
            validate(config, rec)
        except (ValueError, KeyError, TypeError, IndexError) as exc:
            return f"trial {t} is incomplete: {exc}"
    if fp is not None:
        if "checksum" not in rec:
            return (f"trial {t} has no checksum (written before records carried one, or edited); it is rerun "
                    "rather than trusted")
        if rec["checksum"] != record_checksum(rec):
            return (f"trial {t} fails its checksum (stored {rec['checksum']!r}, content gives "
                    f"{record_checksum(rec)!r}): the line was changed after it was written")
    return None


def scan_trials(path, *, n_trials: int | None = None, fp: str | None = None, validate=None,
                config=None) -> TrialsFile:
    """Read ``trials.jsonl`` without changing it; every line is either a valid record or rejected with a reason.

    Parameters
    ----------
    path : path
    n_trials : int, optional
        Trials ``0 .. n_trials - 1`` are in range.
    fp : str, optional
        The campaign's :func:`~wasserstein_est.experiments.campaign.fingerprint`; records with another one are rejected.
    validate : callable, optional
        ``validate(config, record)`` raising ValueError (KeyError, TypeError, IndexError) if incomplete.
    config : optional
        Passed to ``validate``.

    Raises
    ------
    CampaignError
        If the file cannot be read (e.g. it is a folder).
    """
    path = Path(path)
    try:
        data = path.read_bytes() if path.exists() else b""
    except OSError as exc:
        raise CampaignError(f"cannot read {path}: {exc.strerror or exc}") from None
    records, rejected, valid = {}, [], {}
    lines = data.split(b"\n")
    for no, raw in enumerate(lines, 1):
        if no == len(lines):  # after the final newline: empty, or a line torn by a kill
            if raw:
                rejected.append((no, raw, "torn line (no newline at the end of the file)"))
            break
        if not raw.strip():
            rejected.append((no, raw, "empty line"))
            continue
        try:
            rec = json.loads(raw.decode("utf-8"))
        except UnicodeDecodeError:
            rejected.append((no, raw, "not UTF-8 text"))
            continue
        except (json.JSONDecodeError, RecursionError) as exc:
            rejected.append((no, raw, f"not JSON ({exc})"))
            continue
        reason = _check_record(rec, n_trials, fp, validate, config)
        if reason is None:
            valid.setdefault(rec["trial"], []).append((no, raw, rec))
        else:
            rejected.append((no, raw, reason))
    duplicates = {}
    for t, found in valid.items():
        if len(found) == 1:
            records[t] = found[0][2]
            continue
        lines_ = ", ".join(str(no) for no, _, _ in found)
        for no, raw, _ in found:
            rejected.append((no, raw, f"trial {t} appears {len(found)} times (lines {lines_}); none is kept: the "
                                      "trial is rerun and the record that matches is named"))
        duplicates[t] = [(no, rec) for no, _, rec in found]
    rejected.sort(key=lambda item: item[0])
    return TrialsFile(records, rejected, duplicates)


def read_trials(path) -> dict[int, dict]:
    """The decodable records of a ``trials.jsonl`` by trial (no campaign checks; the file is not changed)."""
    return scan_trials(path).records


# --------------------------------------------------------------------------- durable writes


def _fsync_dir(folder: Path) -> None:
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _io_error(action: str, path: Path, exc: OSError) -> CampaignError:
    reason = exc.strerror or str(exc)
    if exc.errno == errno.ENOSPC:
        reason = "no space left on the device"
    elif exc.errno == errno.EROFS:
        reason = "read-only file system"
    return CampaignError(f"cannot {action} {path}: {reason}")


def _write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "w") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
        _fsync_dir(path.parent)
    except OSError as exc:
        try:
            tmp.unlink(missing_ok=True)
        except OSError:
            pass
        raise _io_error("write", path, exc) from None


def _sigint_deferred() -> InterruptGuard:
    """Ctrl-C is handled when the block ends: a record is written (and counted) whole or not at all."""
    return InterruptGuard(defer=True)


def append_record(path: Path, record: dict) -> None:
    """Append one record as a JSON line, flushed and fsynced.

    Raises
    ------
    CampaignError
        If the write fails (disk full, read-only file system, ...).
    """
    line = json.dumps(record, allow_nan=True) + "\n"
    with _sigint_deferred():
        try:
            with open(path, "a") as fh:
                fh.write(line)
                fh.flush()
                os.fsync(fh.fileno())
        except OSError as exc:
            raise _io_error("write", path, exc) from None


def _quarantine(folder: Path, scanned: TrialsFile) -> None:
    """Move rejected lines verbatim to trials.rejected.jsonl, then rewrite trials.jsonl without them."""
    rejected_path = folder / REJECTED_FILE
    try:
        with open(rejected_path, "ab") as fh:
            for _, raw, _ in scanned.rejected:
                fh.write(raw + b"\n")
            fh.flush()
            os.fsync(fh.fileno())
    except OSError as exc:
        raise _io_error("write", rejected_path, exc) from None
    good = "".join(json.dumps(scanned.records[t]) + "\n" for t in sorted(scanned.records))
    _write_atomic(folder / TRIALS_FILE, good)


# --------------------------------------------------------------------------- the folder lock


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class _FolderLock:
    """Exclusive ``flock`` on ``campaign.lock`` holding the owner's pid; released on exit (or death)."""

    def __init__(self, folder: Path):
        self.path = folder / LOCK_FILE
        self.fd = None
        self.stale_pid = None

    def acquire(self) -> "_FolderLock":
        try:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise _io_error("write to", self.path.parent, exc) from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 64, 0).decode(errors="replace").strip()
            os.close(fd)
            raise CampaignError(
                f"another campaign (pid {holder or 'unknown'}) is running in {self.path.parent}; "
                "wait for it to finish or choose another folder"
            ) from None
        old = os.pread(fd, 64, 0).decode(errors="replace").strip()
        if old:  # the previous owner died without releasing: flock is gone with it, the pid stayed
            self.stale_pid = old
        try:
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
            os.fsync(fd)
        except OSError as exc:
            os.close(fd)
            raise _io_error("write", self.path, exc) from None
        self.fd = fd
        return self

    def release(self) -> None:
        if self.fd is None:
            return
        try:
            os.ftruncate(self.fd, 0)  # empty: released cleanly (never unlinked: see flock races)
        except OSError:
            pass
        fcntl.flock(self.fd, fcntl.LOCK_UN)
        os.close(self.fd)
        self.fd = None


# --------------------------------------------------------------------------- preparing the folder


def _campaign_files(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name != LOCK_FILE)


def _make_folder(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise CampaignError(f"results folder {out} exists and is not a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise CampaignError(f"cannot create results folder {out}: a part of its path is a file") from None
    except NotADirectoryError:
        raise CampaignError(f"cannot create results folder {out}: a part of its path is a file") from None
    except OSError as exc:
        raise _io_error("create results folder", out, exc) from None


def _read_saved_config(out: Path) -> tuple[dict, int | None]:
    path = out / CONFIG_FILE
    try:
        saved = json.loads(path.read_text())
        return saved["config"], saved.get("trials")
    except FileNotFoundError:
        raise CampaignError(
            f"cannot resume {out}: {CONFIG_FILE} is missing, so its trials cannot be checked; nothing was "
            f"changed (restore {CONFIG_FILE}, or start over with --force, which discards the trials)"
        ) from None
    except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError) as exc:
        raise CampaignError(
            f"cannot resume {out}: {CONFIG_FILE} is damaged ({type(exc).__name__}: {exc}); nothing was changed"
        ) from None
    except OSError as exc:
        raise CampaignError(f"cannot resume {out}: cannot read {CONFIG_FILE}: {exc.strerror or exc}") from None


def _differences(old: dict, new: dict) -> dict:
    """Configuration fields whose saved and given values differ: field -> (saved, given)."""
    return {k: (old.get(k), new.get(k)) for k in sorted(set(old) | set(new)) if old.get(k) != new.get(k)}


def _check_trial_count(out: Path, n_trials: int, old_trials) -> None:
    if isinstance(old_trials, int) and n_trials < old_trials:
        raise CampaignError(
            f"cannot continue {out} with {n_trials} trial(s): it is a campaign of {old_trials}; "
            f"pass at least {old_trials} (--trials {old_trials}), choose another --out, or pass --force to "
            "discard it"
        )


def _same_campaign(out: Path, new: dict, n_trials: int) -> bool:
    """Whether ``out`` holds a campaign of configuration ``new`` (for ``continue_same``).

    False when its ``config.json`` is missing or unreadable (then the folder is
    refused as any other non-empty folder).

    Raises
    ------
    CampaignConfigMismatch
        If it holds a campaign of another configuration (the fields named).
    CampaignError
        If it is a campaign of more trials than ``n_trials``.
    """
    if not (out / CONFIG_FILE).is_file():
        return False
    try:
        old, old_trials = _read_saved_config(out)
    except CampaignError:
        return False
    if not isinstance(old, dict):
        return False
    diff = _differences(old, new)
    if diff:
        raise CampaignConfigMismatch(
            f"refusing to overwrite {out}: it holds a campaign of another configuration ("
            + "; ".join(f"{k}: saved {a!r}, given {b!r}" for k, (a, b) in diff.items())
            + "); rerun with its configuration to continue it, choose another folder, or discard it with "
            "--force (force=True from Python)", out, diff)
    _check_trial_count(out, n_trials, old_trials)
    return True


def _prepare(config, out: Path, n_trials: int, resume: bool, force: bool, validate, fp: str, notify,
             duplicates: dict, continue_same: bool = False):
    trials_path = out / TRIALS_FILE
    for name in (TRIALS_FILE, CONFIG_FILE):
        p = out / name
        if p.exists() and not p.is_file():
            raise CampaignError(f"{p} is not a file; move it away to use this folder")
    existing = _campaign_files(out)
    new = config_dict(config)
    if existing and not resume and not force:
        resume = continue_same and _same_campaign(out, new, n_trials)
    if existing and not resume and not force:
        raise CampaignError(
            f"refusing to overwrite {out}: it is not empty ({', '.join(existing[:5])}"
            f"{', ...' if len(existing) > 5 else ''}); continue its campaign with --resume or "
            "discard it with --force (resume=True / force=True from Python)"
        )
    done: dict = {}
    if resume and existing:
        old, old_trials = _read_saved_config(out)
        diff = _differences(old, new)
        if diff:
            raise CampaignConfigMismatch(
                f"cannot resume {out}: its configuration differs in {', '.join(diff)} "
                f"(saved {', '.join(f'{k}={old.get(k)!r}' for k in diff)})", out, diff
            )
        _check_trial_count(out, n_trials, old_trials)
        scanned = scan_trials(trials_path, n_trials=n_trials, fp=fp, validate=validate, config=config)
        if scanned.rejected:
            _quarantine(out, scanned)
            reasons = "; ".join(f"line {no}: {why}" for no, _, why in scanned.rejected[:5])
            more = f"; and {len(scanned.rejected) - 5} more" if len(scanned.rejected) > 5 else ""
            notify(f"{len(scanned.rejected)} bad line(s) of {trials_path} moved to {REJECTED_FILE} and their "
                   f"trials will be rerun: {reasons}{more}")
        done = scanned.records
        duplicates.update(scanned.duplicates)
    elif force:
        for name in (TRIALS_FILE, CONFIG_FILE, REJECTED_FILE):
            try:
                (out / name).unlink(missing_ok=True)
            except OSError as exc:
                raise _io_error("remove", out / name, exc) from None
    _write_atomic(out / CONFIG_FILE,
                  json.dumps({"config": new, "trials": n_trials, "fingerprint": fp}, indent=1) + "\n")
    if not trials_path.exists():
        _write_atomic(trials_path, "")
    return done


# --------------------------------------------------------------------------- workers


def _parent_watchdog(parent: int) -> None:
    while True:
        time.sleep(0.25)
        if os.getppid() != parent:
            os.kill(os.getpid(), signal.SIGKILL)


# --------------------------------------------------------------------------- progress inside a trial

#: In this process: where :func:`report_work` sends its units (None: nobody listens), and the trial running.
_WORK_SINK: Callable | None = None
_CURRENT_TRIAL: int | None = None


def report_work(units: float = 1.0, trial: int | None = None) -> None:
    """Called from inside a trial function: ``units`` more of the current trial's work are done.

    The engine forwards it to the ``work(trial, units)`` callback of
    :func:`run_campaign` in the main process (serial runs and local workers; on
    a Dask scheduler it is a no-op), so that a long trial shows progress before
    it finishes.  Outside a campaign it does nothing.

    Parameters
    ----------
    units : float
        Amount of work done since the last report, in the caller's units (e.g. one setting).
    trial : int, optional
        The trial the units belong to (default: the running trial); a block of
        trials run in lockstep reports for each of its trials.
    """
    who = _CURRENT_TRIAL if trial is None else trial
    if _WORK_SINK is not None and who is not None:
        _WORK_SINK(who, float(units))


def _drain(queue, work: Callable) -> None:
    """Parent thread: forward the workers' (trial, units) reports to ``work`` until the None sentinel."""
    while (item := queue.get()) is not None:
        work(*item)


def _worker_init(parent: int, queue=None) -> None:
    """Worker process setup: die with the parent, ignore Ctrl-C (the parent handles it), one BLAS thread."""
    global _WORK_SINK
    if queue is not None:
        _WORK_SINK = lambda trial, units: queue.put((trial, units))  # noqa: E731
    if USE_PDEATHSIG:
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(1, signal.SIGKILL, 0, 0, 0)  # PR_SET_PDEATHSIG = 1
        except (OSError, AttributeError):
            pass
    if os.getppid() != parent:  # the parent died before prctl took effect
        os._exit(1)
    threading.Thread(target=_parent_watchdog, args=(parent,), daemon=True, name="parent-watchdog").start()
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    from threadpoolctl import threadpool_limits

    # One BLAS/OpenMP thread per worker: the workers already use the cores, and
    # small matrices gain nothing from threaded BLAS.
    threadpool_limits(1)


def _run_guarded(trial_fn, config, trial: int) -> dict:
    global _CURRENT_TRIAL
    _CURRENT_TRIAL = trial
    try:
        with InterruptGuard():
            rec = trial_fn(config, trial)
    finally:
        _CURRENT_TRIAL = None
    return rec


def _run_guarded_block(block_fn, config, trials: list) -> list:
    with InterruptGuard():
        recs = block_fn(config, trials)
    if not isinstance(recs, list) or len(recs) != len(trials):
        raise CampaignError(f"the block function must return one record per trial ({len(trials)}); got "
                            f"{len(recs) if isinstance(recs, list) else type(recs).__name__}")
    return recs


def _blocks(todo: list, size: int, workers: int) -> list[list]:
    """``todo`` in consecutive blocks of at most ``size``, at least one block per worker where there are enough."""
    size = max(1, min(size, -(-len(todo) // max(workers, 1))))
    return [todo[i:i + size] for i in range(0, len(todo), size)]


def _stamp(rec, trial: int, fp: str) -> dict:
    if not isinstance(rec, dict):
        raise CampaignError(f"the trial function must return a dict; trial {trial} returned {type(rec).__name__}")
    if rec.get("trial", trial) != trial:
        raise CampaignError(f"the trial function returned trial {rec.get('trial')!r} for trial {trial}")
    stamped = {k: v for k, v in rec.items() if k != "checksum"}
    stamped.update(trial=trial, fingerprint=fp)
    # the checksum of the record as it will be read back (JSON round trip: tuples become lists)
    stamped = json.loads(json.dumps(stamped, allow_nan=True))
    return {**stamped, "checksum": record_checksum(stamped)}


def _duplicate_verdict(t: int, rec: dict, found: list, trials_path: Path) -> str:
    """The one-line report on a trial that had several valid records, once it has been rerun."""
    match = [no for no, old in found if old.get("checksum") == rec["checksum"]]
    lines_ = ", ".join(str(no) for no, _ in found)
    if match:
        return (f"trial {t} had {len(found)} records in {trials_path.name} (lines {lines_}); its rerun matches "
                f"line {match[0]}, which is kept (the others are in {REJECTED_FILE})")
    return (f"trial {t} had {len(found)} records in {trials_path.name} (lines {lines_}); its rerun matches none "
            f"of them and is kept (they are in {REJECTED_FILE})")


# --------------------------------------------------------------------------- Dask


async def _identity(address: str, timeout: float):
    from distributed.comm import connect

    comm = await connect(address, timeout=timeout)
    try:
        await comm.write({"op": "identity"})
        return await comm.read()
    finally:
        comm.abort()


def _scheduler_identity(address: str, timeout: float):
    """The scheduler's ``identity`` reply, within a deadline (a silent peer makes ``Client`` hang)."""
    import asyncio
    from concurrent.futures import ThreadPoolExecutor, TimeoutError as FutureTimeout

    def ask():
        return asyncio.run(asyncio.wait_for(_identity(address, timeout), timeout + 1))

    pool = ThreadPoolExecutor(1)  # a thread of its own: the caller may be inside an event loop
    try:
        return pool.submit(ask).result(timeout=3 * timeout + 2)
    except (Exception, FutureTimeout) as exc:
        reason = "no answer" if isinstance(exc, (TimeoutError, FutureTimeout)) else f"{type(exc).__name__}: {exc}"
        raise CampaignError(f"cannot reach the Dask scheduler at {address!r}: {reason}") from None
    finally:
        pool.shutdown(wait=False)


def connect_scheduler(address: str, timeout: float = SCHEDULER_TIMEOUT):
    """A ``dask.distributed.Client`` for ``address``, or :class:`CampaignError` within about ``timeout`` s."""
    m = _ADDRESS.match(address or "")
    if not m or (m.group(1) in (None, "tcp", "tls", "ws", "wss") and m.group(3) is None):
        raise CampaignError(f"--scheduler must be an address like tcp://host:8786; got {address!r}")
    try:
        from dask.distributed import Client
    except ImportError as exc:
        raise CampaignError(
            f"--scheduler needs dask.distributed ({exc}); install the 'dist' extra: pip install '.[dist]'"
        ) from None
    scheme, host, port = m.group(1) or "tcp", m.group(2).strip("[]"), m.group(3)
    if scheme in ("tcp", "tls", "ws", "wss"):
        try:  # a plain socket first: a failed Client prints a traceback from its __del__
            socket.create_connection((host, int(port)), timeout=timeout).close()
        except OSError as exc:
            raise CampaignError(f"cannot reach the Dask scheduler at {address!r}: {exc.strerror or exc}") from None
    identity = _scheduler_identity(address, timeout)
    if not isinstance(identity, dict) or identity.get("type") != "Scheduler":
        raise CampaignError(f"{address!r} answered, but is not a Dask scheduler")
    hook = sys.unraisablehook
    sys.unraisablehook = lambda _unraisable: None  # a half-built Client's __del__ noise
    try:
        return Client(address, timeout=f"{max(timeout, 1.0) * 2.5}s", set_as_default=False)
    except (OSError, TimeoutError, ValueError) as exc:
        raise CampaignError(f"cannot reach the Dask scheduler at {address!r}: {exc}") from None
    finally:
        import gc

        gc.collect()
        sys.unraisablehook = hook


# --------------------------------------------------------------------------- the engine


def _check_count(name: str, v) -> None:
    if isinstance(v, bool) or not isinstance(v, int) or v < 1:
        raise CampaignError(f"{name} must be a positive integer; got {v!r}")


def run_campaign(
    config,
    trial_fn: Callable,
    n_trials: int,
    out,
    *,
    workers: int = 1,
    scheduler: str | None = None,
    resume: bool = False,
    force: bool = False,
    continue_same: bool = False,
    validate: Callable | None = None,
    progress: Callable | None = None,
    notify: Callable | None = None,
    work: Callable | None = None,
    block_fn: Callable | None = None,
    block_size: int = 1,
) -> list[dict]:
    """Run trials ``0 .. n_trials - 1`` of ``trial_fn`` and return their records, sorted by trial.

    Parameters
    ----------
    config : dataclass instance
        Saved as ``config.json``; its hash is the campaign's :func:`~wasserstein_est.experiments.campaign.fingerprint`.
    trial_fn : callable
        ``trial_fn(config, trial) -> dict`` of JSON data; module-level (picklable) for workers.
        The engine adds ``"trial"``, ``"fingerprint"`` and ``"checksum"`` to each record.
    n_trials : int
        Number of trials.
    out : path
        Results folder: ``config.json``, ``trials.jsonl``, ``campaign.lock`` (and
        ``trials.rejected.jsonl`` if lines were rejected).
    workers : int
        Local worker processes (1: run in this process).
    scheduler : str, optional
        Address of a running Dask scheduler (``tcp://host:port``); overrides ``workers``.
    resume : bool
        Continue the campaign in ``out``: validated records are kept, the rest rerun.
    force : bool
        Discard the campaign in ``out`` (its ``config.json`` and trials) and start over.
    continue_same : bool
        A folder that holds a campaign of this very configuration (the same
        :func:`fingerprint`) is continued as with ``resume`` (a finished one
        runs nothing); a folder holding another configuration raises
        :class:`~wasserstein_est.experiments.campaign.CampaignConfigMismatch`, any other non-empty folder the usual
        refusal.  (The command line passes True: rerunning a command is safe.)
    validate : callable, optional
        ``validate(config, record)`` raising ValueError if a stored record is incomplete.
    progress : callable, optional
        ``progress(done, total)``, at the start and after each finished trial.
    notify : callable, optional
        ``notify(message)`` for one-line reports; default: a :class:`~wasserstein_est.experiments.campaign.CampaignWarning`.
    work : callable, optional
        ``work(trial, units)``, in this process, for each :func:`~wasserstein_est.experiments.campaign.report_work` call of a
        running trial (serial and local workers; not on Dask): progress inside long trials.
    block_fn : callable, optional
        ``block_fn(config, trials) -> list of records``, equal to ``[trial_fn(config, t) for t in trials]``
        but faster (trials in lockstep).  With it each task is a block of at most ``block_size``
        consecutive trials (at least one block per worker); each record is still written and validated
        on its own.  A Ctrl-C loses the blocks in flight, not the finished ones.
    block_size : int
        Trials per block (with ``block_fn``).

    Returns
    -------
    list of dict

    Raises
    ------
    CampaignError
        Invalid options; a folder that is not empty (without ``resume`` or
        ``force``), locked by another campaign, not writable, full, or whose
        ``config.json`` is missing, damaged or different on resume; an
        unreachable scheduler.
    CampaignInterrupted
        On Ctrl-C; the trials finished before it are kept.
    """
    _check_count("trials", n_trials)
    _check_count("workers", workers)
    if resume and force:
        raise CampaignError("resume and force exclude each other: --resume keeps the trials, --force discards them")
    if notify is None:
        notify = lambda msg: warnings.warn(msg, CampaignWarning, stacklevel=3)  # noqa: E731
    fp = fingerprint(config)
    client = connect_scheduler(scheduler) if scheduler is not None else None  # before anything is written
    try:
        out = Path(out)
        _make_folder(out)
        lock = _FolderLock(out).acquire()
        try:
            if lock.stale_pid is not None:
                state = "not running" if not lock.stale_pid.isdigit() or not _pid_alive(int(lock.stale_pid)) \
                    else "running but not holding the lock"
                notify(f"took over a stale lock of {out} left by pid {lock.stale_pid} ({state})")
            duplicates: dict = {}
            done = _prepare(config, out, n_trials, resume, force, validate, fp, notify, duplicates, continue_same)
            todo = [t for t in range(n_trials) if t not in done]
            trials_path = out / TRIALS_FILE
            if progress is not None:
                progress(len(done), n_trials)

            def finish(rec, t):
                rec = _stamp(rec, t, fp)
                if t in duplicates:
                    notify(_duplicate_verdict(t, rec, duplicates.pop(t), trials_path))
                # written and counted under one SIGINT block: a Ctrl-C delivered as the block ends
                # must find the trial both on disk and in the count the interrupt message reports
                with _sigint_deferred():
                    append_record(trials_path, rec)
                    done[t] = rec
                if progress is not None:
                    progress(len(done), n_trials)

            try:
                if block_fn is not None:
                    n_workers = 1 if client is None and workers == 1 else (workers if client is None else 2)
                    blocks = _blocks(todo, block_size, n_workers)

                    def finish_block(recs, trials):
                        for rec, t in zip(recs, trials):
                            finish(rec, t)

                    run, fn, units, fin = _run_guarded_block, block_fn, blocks, finish_block
                else:
                    run, fn, units, fin = _run_guarded, trial_fn, todo, finish
                if client is not None:
                    _run_dask(client, fn, config, units, fin, run)
                elif workers == 1:
                    _run_serial(fn, config, units, fin, run, work)
                else:
                    _run_processes(fn, config, units, workers, fin, run, work)
            except KeyboardInterrupt:
                raise CampaignInterrupted(len(done), trials_path) from None
            return [done[t] for t in sorted(done)]
        finally:
            lock.release()
    finally:
        if client is not None:
            client.close()


def _run_serial(trial_fn, config, todo, finish, run=_run_guarded, work=None) -> None:
    global _WORK_SINK
    from threadpoolctl import threadpool_limits

    _WORK_SINK = work
    try:
        with threadpool_limits(1):  # the same single-threaded BLAS as the worker processes
            for t in todo:
                finish(run(trial_fn, config, t), t)
    finally:
        _WORK_SINK = None


def _run_processes(trial_fn, config, todo, workers, finish, run=_run_guarded, work=None) -> None:
    import multiprocessing

    ctx = multiprocessing.get_context()
    queue = ctx.SimpleQueue() if work is not None else None
    drain = None
    if queue is not None:
        drain = threading.Thread(target=_drain, args=(queue, work), daemon=True, name="campaign-work")
        drain.start()
    pool = ProcessPoolExecutor(max_workers=min(workers, max(len(todo), 1)), initializer=_worker_init,
                               initargs=(os.getpid(), queue), mp_context=ctx)
    ok = False
    try:
        futures = {pool.submit(run, trial_fn, config, t): i for i, t in enumerate(todo)}
        try:
            for fut in as_completed(futures):
                finish(fut.result(), todo[futures[fut]])
        except BrokenProcessPool:
            raise CampaignError("a worker process died (killed, or out of memory); the finished trials are "
                                "kept: continue with --resume") from None
        ok = True
    finally:
        if not ok:  # interrupted or failed: stop the workers now, do not wait for their trials
            procs = list((getattr(pool, "_processes", None) or {}).values())
            pool.shutdown(wait=False, cancel_futures=True)
            for p in procs:
                p.kill()
            for p in procs:
                p.join(5)
        pool.shutdown(wait=True)
        if drain is not None:
            queue.put(None)
            drain.join(5)


def _run_dask(client, trial_fn, config, todo, finish, run=_run_guarded) -> None:
    from dask.distributed import as_completed as dask_as_completed

    futures = [client.submit(run, trial_fn, config, t, pure=False) for t in todo]
    trial_of = {fut.key: t for fut, t in zip(futures, todo)}
    ok = False
    try:
        for fut in dask_as_completed(futures, loop=client.loop):
            finish(fut.result(), trial_of[fut.key])
        ok = True
    finally:
        if not ok:
            client.cancel(futures)
