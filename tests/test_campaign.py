"""The generic campaign engine: fingerprints, refusals, validated resume, lock, clear errors (in process)."""

import errno
import hashlib
import json
import os
import time
from dataclasses import dataclass

import numpy as np
import pytest

from wasserstein_est.experiments import campaign as engine
from wasserstein_est.experiments.campaign import CampaignError, fingerprint, run_campaign, scan_trials


@dataclass(frozen=True)
class Toy:
    seed: int = 0
    steps: int = 3
    width: int = 1  #: floats per step (large values fill a small disk)


CALLS: list = []


def toy_trial(config: Toy, trial: int) -> dict:
    CALLS.append(trial)
    rng = np.random.default_rng([config.seed, trial])
    return {"values": rng.standard_normal((config.steps, config.width)).tolist()}


def toy_validate(config: Toy, rec: dict) -> None:
    if len(rec["values"]) != config.steps:
        raise ValueError(f"{len(rec['values'])} of {config.steps} steps")


def expected_values(config: Toy, trial: int):
    # independent of the engine: the same generator drawn directly
    return np.random.default_rng([config.seed, trial]).standard_normal((config.steps, config.width)).tolist()


def run(config, out, n=4, **kw):
    kw.setdefault("validate", toy_validate)
    kw.setdefault("notify", lambda m: None)
    return run_campaign(config, toy_trial, n, out, **kw)


def test_records_match_a_direct_computation_and_carry_the_fingerprint(tmp_path):
    cfg = Toy(seed=3)
    serial = run(cfg, tmp_path / "s")
    procs = run(cfg, tmp_path / "p", workers=2)
    # the fingerprint is the SHA-256 of the configuration's canonical JSON, computed here by hand
    fp = hashlib.sha256(b'{"seed":3,"steps":3,"width":1}').hexdigest()[:16]
    assert fingerprint(cfg) == fp and fingerprint(Toy(seed=4)) != fp
    for recs in (serial, procs):
        assert [r["trial"] for r in recs] == [0, 1, 2, 3]
        assert all(r["fingerprint"] == fp for r in recs)
        assert [r["values"] for r in recs] == [expected_values(cfg, t) for t in range(4)]
    saved = json.loads((tmp_path / "s" / "config.json").read_text())
    assert saved == {"config": {"seed": 3, "steps": 3, "width": 1}, "trials": 4, "fingerprint": fp}
    assert (tmp_path / "s" / "campaign.lock").read_text() == ""  # released


def test_a_rerun_into_a_finished_campaign_is_refused_unless_resume_or_force(tmp_path):
    run(Toy(seed=1), tmp_path)
    before = (tmp_path / "trials.jsonl").read_bytes()
    with pytest.raises(CampaignError, match=r"refusing to overwrite .*not empty \(config.json, trials.jsonl\); continue its campaign with --resume"):
        run(Toy(seed=1), tmp_path, n=1)
    with pytest.raises(CampaignError, match="refusing to overwrite"):
        run(Toy(seed=2), tmp_path)
    assert (tmp_path / "trials.jsonl").read_bytes() == before
    CALLS.clear()
    assert len(run(Toy(seed=1), tmp_path, resume=True)) == 4 and CALLS == []  # nothing recomputed
    recs = run(Toy(seed=2), tmp_path, force=True)
    assert [r["values"] for r in recs] == [expected_values(Toy(seed=2), t) for t in range(4)]
    with pytest.raises(CampaignError, match="resume and force exclude each other"):
        run(Toy(), tmp_path, resume=True, force=True)
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("not a campaign")
    with pytest.raises(CampaignError, match=r"not empty \(notes.txt\)"):
        run(Toy(), tmp_path / "other")


def test_continue_same_continues_only_the_same_configuration(tmp_path):
    run(Toy(seed=1), tmp_path)
    before = (tmp_path / "trials.jsonl").read_bytes()
    CALLS.clear()
    recs = run(Toy(seed=1), tmp_path, continue_same=True)  # finished: nothing runs, the records come back
    assert CALLS == [] and [r["values"] for r in recs] == [expected_values(Toy(seed=1), t) for t in range(4)]
    assert (tmp_path / "trials.jsonl").read_bytes() == before
    assert len(run(Toy(seed=1), tmp_path, n=6, continue_same=True)) == 6 and sorted(CALLS) == [4, 5]
    with pytest.raises(engine.CampaignConfigMismatch, match=r"refusing to overwrite .*: it holds a campaign of another "
                                                            r"configuration \(seed: saved 1, given 2; steps: saved 3, "
                                                            r"given 5\)") as exc:
        run(Toy(seed=2, steps=5), tmp_path, continue_same=True)
    assert exc.value.differences == {"seed": (1, 2), "steps": (3, 5)}
    with pytest.raises(CampaignError, match=r"cannot continue .* with 2 trial\(s\): it is a campaign of 6"):
        run(Toy(seed=1), tmp_path, n=2, continue_same=True)
    (tmp_path / "config.json").write_text("{")  # unreadable: not known to be the same campaign
    with pytest.raises(CampaignError, match=r"refusing to overwrite .*not empty"):
        run(Toy(seed=1), tmp_path, continue_same=True)


@pytest.mark.parametrize(
    "damage, pattern",
    [
        (lambda p: p.unlink(), "config.json is missing, so its trials cannot be checked; nothing was changed"),
        (lambda p: p.write_text(p.read_text()[:17]), r"config.json is damaged \(JSONDecodeError"),
        (lambda p: p.write_bytes(b"\xff\xfe{}"), r"config.json is damaged \(UnicodeDecodeError"),
        (lambda p: p.write_text('{"trials": 4}'), r"config.json is damaged \(KeyError"),
    ],
)
def test_resume_without_a_readable_config_refuses_and_keeps_the_trials(tmp_path, damage, pattern):
    run(Toy(), tmp_path)
    before = (tmp_path / "trials.jsonl").read_bytes()
    damage(tmp_path / "config.json")
    with pytest.raises(CampaignError, match=pattern):
        run(Toy(), tmp_path, resume=True)
    assert (tmp_path / "trials.jsonl").read_bytes() == before
    assert not (tmp_path / "trials.rejected.jsonl").exists()


def test_resume_rejects_every_bad_line_moves_it_aside_and_reruns_its_trial(tmp_path):
    cfg = Toy(seed=5)
    good = run(cfg, tmp_path, n=2)  # trials 0 and 1, valid
    fp = fingerprint(cfg)
    other = {"trial": 3, "fingerprint": fingerprint(Toy(seed=6)), "values": expected_values(Toy(seed=6), 3)}
    bad = [
        json.dumps({"trial": 2, "fingerprint": fp, "values": expected_values(cfg, 2)[:1]}).encode(),  # 1 of 3 steps
        json.dumps({**good[0], "values": [[9.0]] * 3}).encode(),  # a second record for trial 0
        json.dumps({"trial": -1, "fingerprint": fp, "values": [[0.0]] * 3}).encode(),  # out of range
        json.dumps(other).encode(),  # pasted from a campaign with another seed
        b'{"trial": 3}',  # bare
        b"\xff\xfe\x00\x9c random bytes",  # undecodable
        b"[1, 2, 3]",  # JSON, not an object
        b"",  # empty line
    ]
    torn = b'{"trial": 4, "fingerprint": "' + fp.encode() + b'", "val'
    with open(tmp_path / "trials.jsonl", "ab") as fh:
        fh.write(b"\n".join(bad) + b"\n" + torn)
    messages = []
    CALLS.clear()
    recs = run(cfg, tmp_path, n=5, resume=True, notify=messages.append)
    assert sorted(CALLS) == [2, 3, 4]  # the rejected trials, and only those, ran again
    assert [r["values"] for r in recs] == [expected_values(cfg, t) for t in range(5)]
    assert len(messages) == 1 and messages[0].startswith("9 bad line(s) of ")
    for reason in ("line 3: trial 2 is incomplete: 1 of 3 steps", "line 4: trial 0 fails its checksum",
                   "line 5: trial -1 is outside 0 .. 4", "line 6: trial 3 belongs to another campaign",
                   "line 7: trial 3 belongs to another campaign"):
        assert reason in messages[0], reason
    # every rejected line is kept verbatim, nothing is dropped
    assert (tmp_path / "trials.rejected.jsonl").read_bytes() == b"\n".join(bad + [torn]) + b"\n"
    scanned = scan_trials(tmp_path / "trials.jsonl", n_trials=5, fp=fp, validate=toy_validate, config=cfg)
    assert sorted(scanned.records) == [0, 1, 2, 3, 4] and scanned.rejected == []
    reasons = [why for _, _, why in scan_trials(tmp_path / "trials.rejected.jsonl", n_trials=5, fp=fp,
                                                validate=toy_validate, config=cfg).rejected]
    assert "not UTF-8 text" in reasons and "empty line" in reasons and "not a JSON object but list" in reasons


def test_resume_refuses_a_different_configuration_or_fewer_trials(tmp_path):
    run(Toy(), tmp_path, n=4)
    with pytest.raises(CampaignError, match=r"differs in steps \(saved steps=3\)"):
        run(Toy(steps=4), tmp_path, resume=True)
    with pytest.raises(CampaignError, match="with 2 trial\\(s\\): it is a campaign of 4; pass at least 4"):
        run(Toy(), tmp_path, n=2, resume=True)
    CALLS.clear()
    assert len(run(Toy(), tmp_path, n=6, resume=True)) == 6 and sorted(CALLS) == [4, 5]  # extending is fine


def test_a_locked_folder_is_refused_and_a_stale_lock_is_reported_and_taken_over(tmp_path):
    held = engine._FolderLock(tmp_path).acquire()  # a second open file description: flock conflicts
    try:
        with pytest.raises(CampaignError, match=rf"another campaign \(pid {os.getpid()}\) is running in"):
            run(Toy(), tmp_path)
    finally:
        held.release()
    out = tmp_path / "stale"
    out.mkdir()
    (out / "campaign.lock").write_text("4999999\n")  # above Linux's pid_max: that process cannot exist
    messages = []
    assert len(run(Toy(), out, notify=messages.append)) == 4
    assert messages == [f"took over a stale lock of {out} left by pid 4999999 (not running)"]
    assert (out / "campaign.lock").read_text() == ""


def test_folder_and_file_problems_are_one_line_errors(tmp_path):
    (tmp_path / "file").write_text("x")
    with pytest.raises(CampaignError, match=r"results folder .*file exists and is not a folder"):
        run(Toy(), tmp_path / "file")
    with pytest.raises(CampaignError, match=r"cannot create results folder .*: a part of its path is a file"):
        run(Toy(), tmp_path / "file" / "below")
    (tmp_path / "d" / "trials.jsonl").mkdir(parents=True)
    for resume in (False, True):
        with pytest.raises(CampaignError, match=r"trials.jsonl is not a file; move it away"):
            run(Toy(), tmp_path / "d", resume=resume)
    with pytest.raises(CampaignError, match="trials must be a positive integer; got 0"):
        run(Toy(), tmp_path / "e", n=0)
    with pytest.raises(CampaignError, match="config must be a dataclass instance; got dict"):
        run_campaign({"seed": 0}, toy_trial, 1, tmp_path / "e")
    assert not (tmp_path / "e").exists()


def test_a_full_disk_is_a_clear_error_and_keeps_the_finished_trials(tmp_path, monkeypatch):
    real_fsync = os.fsync
    count = {"n": 0}

    def fsync(fd):
        if os.readlink(f"/proc/self/fd/{fd}").endswith("trials.jsonl"):
            count["n"] += 1
            if count["n"] == 3:
                raise OSError(errno.ENOSPC, "No space left on device")
        real_fsync(fd)

    monkeypatch.setattr(engine.os, "fsync", fsync)
    with pytest.raises(CampaignError, match=r"cannot write .*trials.jsonl: no space left on the device"):
        run(Toy(), tmp_path)
    monkeypatch.setattr(engine.os, "fsync", real_fsync)
    CALLS.clear()
    recs = run(Toy(), tmp_path, resume=True)  # the written trials are kept, the rest run
    assert [r["values"] for r in recs] == [expected_values(Toy(), t) for t in range(4)]
    assert CALLS == [3]  # trial 2's line was written whole before its fsync failed: validated and kept


@pytest.mark.parametrize("address, pattern", [
    ("not-an-address", "--scheduler must be an address like tcp://host:8786; got 'not-an-address'"),
    ("tcp://", "--scheduler must be an address"),
    ("tcp://127.0.0.1:9", "cannot reach the Dask scheduler at 'tcp://127.0.0.1:9'"),
])
def test_a_bad_scheduler_fails_fast_before_the_folder_is_created(tmp_path, address, pattern):
    pytest.importorskip("dask.distributed")
    t0 = time.perf_counter()
    with pytest.raises(CampaignError, match=pattern):
        run(Toy(), tmp_path / "out", scheduler=address)
    assert time.perf_counter() - t0 < 5 and not (tmp_path / "out").exists()


def dying_trial(config: Toy, trial: int) -> dict:
    if trial == 2:
        os._exit(1)  # as the OOM killer would end it
    return toy_trial(config, trial)


def test_a_worker_that_dies_is_a_clear_error_and_the_finished_trials_stay_valid(tmp_path):
    cfg = Toy(seed=8)
    with pytest.raises(CampaignError, match=r"a worker process died \(killed, or out of memory\); the finished "
                                            "trials are kept: continue with --resume"):
        run_campaign(cfg, dying_trial, 4, tmp_path, workers=2, validate=toy_validate)
    scanned = scan_trials(tmp_path / "trials.jsonl", n_trials=4, fp=fingerprint(cfg), validate=toy_validate,
                          config=cfg)
    assert scanned.rejected == [] and 2 not in scanned.records
    recs = run(cfg, tmp_path, resume=True)
    assert [r["values"] for r in recs] == [expected_values(cfg, t) for t in range(4)]


def test_a_peer_that_never_answers_is_not_taken_for_a_scheduler(tmp_path):
    pytest.importorskip("dask.distributed")
    import socket

    with socket.socket() as silent:  # accepts connections, says nothing: a bare Client would hang
        silent.bind(("127.0.0.1", 0))
        silent.listen(4)
        address = f"tcp://127.0.0.1:{silent.getsockname()[1]}"
        t0 = time.perf_counter()
        with pytest.raises(CampaignError, match=f"cannot reach the Dask scheduler at '{address}': no answer"):
            run(Toy(), tmp_path / "out", scheduler=address)
    assert time.perf_counter() - t0 < 10 and not (tmp_path / "out").exists()


@pytest.mark.parametrize("target", ["process", "another thread"])
def test_ctrl_c_as_a_record_is_written_counts_that_record(tmp_path, monkeypatch, target):
    """A SIGINT that arrives while a record is written is handled after it is written *and* counted.

    "another thread": the operating system may hand a process's SIGINT to any thread that does not
    block it (here one is chosen on purpose); Python still runs the handler in the main thread.
    """
    import signal
    import threading

    stop = threading.Event()
    other = threading.Thread(target=stop.wait, daemon=True)
    other.start()
    real = engine.append_record

    def append_then_interrupt(path, record):
        with engine._sigint_deferred():  # the signal arrives while the record is written
            real(path, record)
            if target == "process":
                os.kill(os.getpid(), signal.SIGINT)
            else:
                signal.pthread_kill(other.ident, signal.SIGINT)
            time.sleep(0.05)  # let the handler run inside the block

    monkeypatch.setattr(engine, "append_record", append_then_interrupt)
    try:
        with pytest.raises(engine.CampaignInterrupted) as info:
            run_campaign(Toy(), toy_trial, 3, tmp_path / "out")
    finally:
        stop.set()
    lines = (tmp_path / "out" / engine.TRIALS_FILE).read_text().splitlines()
    assert info.value.done == len(lines) == 1


# -- record integrity (issue 19): checksums, bit rot, duplicates, records without checksum -----------------

def _lines_of(path):
    return path.read_bytes().split(b"\n")[:-1]


def test_every_record_carries_the_checksum_of_its_payload(tmp_path):
    recs = run(Toy(seed=9), tmp_path)
    for rec in recs:
        payload = {k: v for k, v in rec.items() if k != "checksum"}
        # by hand: SHA-256 of the canonical JSON of everything but the checksum
        want = hashlib.sha256(json.dumps(payload, sort_keys=True, separators=(",", ":")).encode()).hexdigest()[:16]
        assert rec["checksum"] == want
    assert [json.loads(line) for line in _lines_of(tmp_path / "trials.jsonl")] == recs


def test_a_bit_rotted_record_is_rejected_and_its_trial_rerun(tmp_path):
    cfg = Toy(seed=10)
    run(cfg, tmp_path)
    lines = _lines_of(tmp_path / "trials.jsonl")
    rec = json.loads(lines[2])
    text = json.dumps(rec["values"])
    digit = next(i for i, ch in enumerate(text) if ch in "123456789")
    rotted_values = json.loads(text[:digit] + str(int(text[digit]) % 9 + 1) + text[digit + 1:])
    assert rotted_values != rec["values"]  # one digit changed: still valid JSON, same structure
    lines[2] = json.dumps({**rec, "values": rotted_values}).encode()
    (tmp_path / "trials.jsonl").write_bytes(b"\n".join(lines) + b"\n")
    messages = []
    CALLS.clear()
    recs = run(cfg, tmp_path, resume=True, notify=messages.append)
    assert CALLS == [rec["trial"]]
    assert [r["values"] for r in recs] == [expected_values(cfg, t) for t in range(4)]
    assert f"line 3: trial {rec['trial']} fails its checksum" in messages[0]


def test_duplicates_of_a_trial_are_not_kept_blindly_the_rerun_decides(tmp_path):
    cfg = Toy(seed=11)
    run(cfg, tmp_path)
    lines = _lines_of(tmp_path / "trials.jsonl")
    original = json.loads(lines[0])
    forged = {k: v for k, v in original.items() if k != "checksum"}
    forged["values"] = [[0.5]] * cfg.steps
    forged["checksum"] = engine.record_checksum(forged)  # a valid record, but not trial 0's result
    (tmp_path / "trials.jsonl").write_bytes(b"\n".join([json.dumps(forged).encode(), *lines]) + b"\n")
    messages = []
    CALLS.clear()
    recs = run(cfg, tmp_path, resume=True, notify=messages.append)
    assert CALLS == [0]  # rerun, although both records of trial 0 were valid
    assert recs[0]["values"] == expected_values(cfg, 0) and recs[0]["checksum"] == original["checksum"]
    assert "trial 0 appears 2 times (lines 1, 2); none is kept" in messages[0]
    assert messages[1].startswith("trial 0 had 2 records in trials.jsonl (lines 1, 2); its rerun matches line 2")
    rejected = _lines_of(tmp_path / "trials.rejected.jsonl")
    assert sorted(json.loads(r)["values"] for r in rejected) == sorted([forged["values"], original["values"]])


def test_records_without_a_checksum_are_rerun_not_trusted(tmp_path):
    cfg = Toy(seed=12)
    run(cfg, tmp_path)
    lines = _lines_of(tmp_path / "trials.jsonl")
    old = [{k: v for k, v in json.loads(line).items() if k != "checksum"} for line in lines]
    old[1]["values"] = [[7.0]] * cfg.steps  # an old record that is wrong cannot be detected but by rerunning
    (tmp_path / "trials.jsonl").write_bytes(b"".join(json.dumps(r).encode() + b"\n" for r in old))
    messages = []
    CALLS.clear()
    recs = run(cfg, tmp_path, resume=True, notify=messages.append)
    assert sorted(CALLS) == [0, 1, 2, 3]
    assert [r["values"] for r in recs] == [expected_values(cfg, t) for t in range(4)]
    assert "line 1: trial 0 has no checksum" in messages[0]


def reporting_trial(config: Toy, trial: int) -> dict:
    for _ in range(config.steps):
        engine.report_work(0.5)
    return toy_trial(config, trial)


@pytest.mark.parametrize("workers", [1, 2])
def test_work_reported_inside_trials_reaches_the_work_callback(tmp_path, workers):
    seen = []
    recs = run_campaign(Toy(steps=3), reporting_trial, 4, tmp_path, workers=workers, validate=toy_validate,
                        notify=lambda m: None, work=lambda t, u: seen.append((t, u)))
    assert sorted(seen) == sorted([(t, 0.5) for t in range(4) for _ in range(3)])  # every report, by its trial
    assert [r["values"] for r in recs] == [expected_values(Toy(steps=3), t) for t in range(4)]
    engine.report_work(1.0)  # outside a campaign: nothing listens, nothing happens
    assert len(seen) == 12
