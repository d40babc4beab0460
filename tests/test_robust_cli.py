"""``wasserstein-est robust``: the campaign engine's guarantees, seed determinism, the results folder."""

import csv
import json
import re
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from wasserstein_est.cli import main
from wasserstein_est.experiments.campaign import fingerprint, scan_trials
from wasserstein_est.experiments.robust.campaign import campaign_trial, validate_record
from wasserstein_est.experiments.robust.experiment import RobustConfig, run_kf, simulate, summarize, trial
from wasserstein_est.experiments.robust.report import FIGURES


def _sigint_default():
    """The child takes Ctrl-C even when this run inherited SIGINT ignored (a background job, some CI)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


TINY = ["--T", "25", "--rhos", "0.1,0.2", "--cs", "1e-4,2e-3", "--quiet"]
TINY_CFG = RobustConfig(T=25, rhos=(0.1, 0.2), cs=(1e-4, 2e-3))
PROG = "wasserstein-est robust: "


def robust(out, *argv):
    return main(["robust", "--out", str(out), *TINY, *argv])


def one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(PROG), err
    return err[0][len(PROG):]


def test_serial_and_two_workers_give_identical_records_and_outputs(tmp_path, capsys):
    assert robust(tmp_path / "a", "--trials", "3", "--workers", "1") == 0
    assert robust(tmp_path / "b", "--trials", "3", "--workers", "2") == 0
    out = capsys.readouterr().out
    assert "paper's ordering (Wasserstein < KL < KF, large time-varying):" in out

    def records(d):
        recs = [json.loads(line) for line in (d / "trials.jsonl").read_text().splitlines()]
        return sorted(recs, key=lambda r: r["trial"])

    a, b = records(tmp_path / "a"), records(tmp_path / "b")
    assert [r["trial"] for r in a] == [0, 1, 2] and a == b
    assert (tmp_path / "a" / "curves.csv").read_bytes() == (tmp_path / "b" / "curves.csv").read_bytes()
    for name in ("config.json", "summary.json", "curves.csv", "README.md", *FIGURES):
        assert (tmp_path / "a" / name).is_file(), name


def test_records_are_the_trial_function_rounded_and_the_kf_is_recomputed(tmp_path):
    assert robust(tmp_path, "--trials", "2", "--settings", "large_tv") == 0
    cfg = RobustConfig(T=25, rhos=(0.1, 0.2), cs=(1e-4, 2e-3), settings=("large_tv",))
    recs = {r["trial"]: r for r in map(json.loads, (tmp_path / "trials.jsonl").read_text().splitlines())}
    rec = recs[1]  # lines are in completion order (2 workers)
    assert sorted(recs) == [0, 1] and rec["fingerprint"] == fingerprint(cfg)
    exact = trial(cfg, 1)["errors"]["large_tv"]
    np.testing.assert_allclose(rec["errors"]["large_tv"]["wkf"]["0.2"], exact["wkf"]["0.2"], rtol=5e-7, atol=0)
    # independent recomputation of the Kalman filter's error from the trial's own random stream
    st = np.random.SeedSequence([cfg.seed, 1]).spawn(4)[3]
    xs, ys, _ = simulate(np.random.default_rng(st), cfg.T, 0.99, True)
    np.testing.assert_allclose(rec["errors"]["large_tv"]["kf"], np.sum((xs - run_kf(ys)) ** 2, axis=1), rtol=5e-7)
    # the CSV is the summary of the stored records: 10 log10 of the per-step mean over trials
    recs = [json.loads(line) for line in (tmp_path / "trials.jsonl").read_text().splitlines()]
    kf_mean = np.mean([r["errors"]["large_tv"]["kf"] for r in recs], axis=0)
    rows = list(csv.DictReader(open(tmp_path / "curves.csv")))
    assert len(rows) == 25
    np.testing.assert_allclose([float(r["large_tv_kf_db"]) for r in rows], 10 * np.log10(kf_mean), atol=1e-6)
    summary = json.loads((tmp_path / "summary.json").read_text())["summary"]
    assert summary["trials"] == 2 and summary["ordering_large_tv"] == (
        summary["large_tv"]["wkf"]["mean"] < summary["large_tv"]["kl"]["mean"] < summary["large_tv"]["kf"]["mean"])
    assert summary["large_tv"]["wkf"]["mean"] == pytest.approx(
        min(np.mean([r["errors"]["large_tv"]["wkf"][k] for r in recs]) for k in ("0.1", "0.2")), rel=1e-12)


def test_resume_extends_the_campaign_and_keeps_the_finished_trials(tmp_path, capsys):
    assert robust(tmp_path, "--trials", "1", "--settings", "small_tv") == 0
    first = (tmp_path / "trials.jsonl").read_bytes()
    assert robust(tmp_path, "--trials", "2", "--settings", "small_tv") == 0  # the same options: continued
    lines = (tmp_path / "trials.jsonl").read_bytes()
    assert lines.startswith(first) and len(lines.splitlines()) == 2
    assert robust(tmp_path, "--trials", "2", "--settings", "small_tv", "--resume") == 0  # --resume: the same
    assert (tmp_path / "trials.jsonl").read_bytes() == lines
    capsys.readouterr()
    assert robust(tmp_path, "--trials", "2", "--settings", "small_tv", "--seed", "5") == 2
    assert one_error_line(capsys).startswith(f"refusing to overwrite {tmp_path}: it holds a campaign run with other "
                                             "options, --seed 2018 (saved) vs 5 (given); ")
    assert robust(tmp_path, "--trials", "2", "--settings", "small_tv", "--resume", "--seed", "5") == 2
    assert one_error_line(capsys).startswith(f"cannot resume {tmp_path}: it holds a campaign run with other options, "
                                             "--seed 2018 (saved) vs 5 (given)")
    assert robust(tmp_path, "--trials", "2", "--settings", "small_tv", "--rhos", "0.1", "0.3") == 2
    assert "--rhos 0.1,0.2 (saved) vs 0.1,0.3 (given)" in one_error_line(capsys)
    assert robust(tmp_path, "--trials", "1", "--settings", "small_tv", "--force", "--seed", "5") == 0
    assert len((tmp_path / "trials.jsonl").read_bytes().splitlines()) == 1


def test_resume_reruns_an_incomplete_record(tmp_path, capsys):
    assert robust(tmp_path, "--trials", "2", "--settings", "small_fix") == 0
    lines = (tmp_path / "trials.jsonl").read_text().splitlines()
    bad = json.loads(lines[1])
    bad["errors"]["small_fix"]["kf"] = bad["errors"]["small_fix"]["kf"][:-1]
    (tmp_path / "trials.jsonl").write_text(lines[0] + "\n" + json.dumps(bad) + "\n")
    assert robust(tmp_path, "--trials", "2", "--settings", "small_fix", "--resume") == 0
    assert "small_fix, kf: must be 25 non-negative numbers" in capsys.readouterr().err
    recs = [json.loads(line) for line in (tmp_path / "trials.jsonl").read_text().splitlines()]
    assert sorted(r["trial"] for r in recs) == [0, 1] and len(recs[-1]["errors"]["small_fix"]["kf"]) == 25


@pytest.mark.parametrize("argv, message", [
    (["--T", "0"], "T must be a positive integer"),
    (["--rhos", "-0.1"], "rhos must be a non-empty list of finite non-negative numbers"),
    (["--cs", "1e-4,1e-4"], "cs must not repeat a value"),
    (["--settings", "large_tv,huge"], "settings must be distinct names from small_fix, small_tv, large_fix, large_tv"),
    (["--settings", ","], "--settings must be a comma-separated list of names"),
    (["--fw-tol", "0"], r"fw_tol must be a number in (0, 1)"),
    (["--trials", "0"], "trials must be a positive integer; got 0"),
    (["--workers", "0"], "workers must be a positive integer; got 0"),
    (["--scheduler", "nonsense address"], "--scheduler must be an address like tcp://host:8786"),
    (["--resume", "--force"], "resume and force exclude each other"),
])
def test_bad_options_are_one_line_errors_with_exit_2(tmp_path, capsys, argv, message):
    assert robust(tmp_path / "out", *argv) == 2
    assert message in one_error_line(capsys)


def test_a_file_as_results_folder_is_a_one_line_error(tmp_path, capsys):
    (tmp_path / "f").write_text("x")
    assert robust(tmp_path / "f", "--trials", "1") == 2
    assert "f" in one_error_line(capsys)


@pytest.mark.parametrize("argv", [["0.1", "0.15", "0.2"], ["0.1,0.15,0.2"], ["0.1,0.15", "0.2"], ["0.1,", "0.15", "0.2"]])
def test_rhos_and_cs_take_spaces_or_commas(argv):
    from wasserstein_est.cli import build_parser

    args = build_parser().parse_args(["robust", "--rhos", *argv, "--cs", *argv])
    assert args.rhos == args.cs == (0.1, 0.15, 0.2)
    assert build_parser().parse_args(["robust"]).rhos == RobustConfig().rhos  # the default unchanged


def test_bad_float_list_is_an_argparse_error(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        robust(tmp_path, "--rhos", "0.1,x")
    assert exc.value.code == 2
    assert "--rhos must be numbers like 0.1 0.15 or 0.1,0.15; got '0.1,x'" in capsys.readouterr().err


def test_validate_record_names_what_is_wrong():
    rec = campaign_trial(TINY_CFG, 0)
    validate_record(TINY_CFG, rec)
    broken = json.loads(json.dumps(rec))
    del broken["errors"]["large_fix"]
    with pytest.raises(ValueError, match=r"'errors' must hold the settings small_fix, small_tv, large_fix, large_tv"):
        validate_record(TINY_CFG, broken)
    broken = json.loads(json.dumps(rec))
    del broken["errors"]["small_tv"]["kl"]["0.002"]
    with pytest.raises(ValueError, match=r"setting small_tv, filter kl: must hold the grid values 0.0001, 0.002"):
        validate_record(TINY_CFG, broken)
    assert summarize([rec])["trials"] == 1


@pytest.mark.slow
@pytest.mark.parametrize("workers", [1, 2])
def test_ctrl_c_exits_130_and_keeps_only_complete_trials(tmp_path, workers):
    out = tmp_path / "camp"
    args = [sys.executable, "-m", "wasserstein_est.cli", "robust", "--out", str(out), "--trials", "40",
            "--T", "150", "--cs", "1e-4", "--quiet", "--workers", str(workers)]
    with subprocess.Popen(args, preexec_fn=_sigint_default, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path) as proc:
        try:
            deadline = time.monotonic() + 120
            path = out / "trials.jsonl"
            while not (path.is_file() and path.read_bytes().count(b"\n") >= 1):
                assert time.monotonic() < deadline and proc.poll() is None, "no trial finished"
                time.sleep(0.1)
            proc.send_signal(signal.SIGINT)
            _, err = proc.communicate(timeout=60)
        finally:
            proc.kill()
    assert proc.returncode == 130, err
    cfg = RobustConfig(T=150, cs=(1e-4,))
    scanned = scan_trials(out / "trials.jsonl", n_trials=40, fp=fingerprint(cfg), validate=validate_record, config=cfg)
    kept = len(scanned.records)
    assert scanned.rejected == [] and 1 <= kept < 40
    assert err.strip().splitlines() == [
        f"wasserstein-est robust: interrupted; {kept} complete trial(s) kept in {out / 'trials.jsonl'} "
        "(continue with --resume)"]


def test_progress_per_setting_and_trial_with_a_time_estimate_in_a_log_file(tmp_path, capsys, monkeypatch):
    """Not a terminal: one whole line per finished setting (of any trial) and trial, with the time left."""
    monkeypatch.setattr("wasserstein_est.cli._CampaignProgress.LOG_INTERVAL", 0.0)  # every change a line
    argv = ["robust", "--out", str(tmp_path), "--T", "25", "--rhos", "0.1", "--cs", "1e-4", "--trials", "2",
            "--settings", "small_fix,large_tv"]
    for workers in ("1", "2"):  # in this process, and reported back from the worker processes
        assert main([*argv, "--workers", workers, "--force"]) == 0
        lines = [ln for ln in capsys.readouterr().err.splitlines() if "settings done" in ln]
        counts = [int(ln.split("settings done ")[1].split("/")[0]) for ln in lines]
        assert counts == sorted(counts) and counts[0] == 0 and counts[-1] == 4 and set(counts) == {0, 1, 2, 3, 4}
        assert all(ln.startswith(PROG + "settings done ") and "/4, trials done " in ln for ln in lines)
        assert lines[-1] == f"{PROG}settings done 4/4, trials done 2/2"
        assert any(" left" in ln for ln in lines[1:-1])  # a time estimate once something has run


def test_progress_on_a_terminal_is_one_bar_of_settings_with_the_trials_and_an_eta(tmp_path, monkeypatch):
    import io

    class Terminal(io.StringIO):
        def isatty(self):
            return True

    err = Terminal()
    monkeypatch.setattr(sys, "stderr", err)
    assert main(["robust", "--out", str(tmp_path), "--T", "25", "--rhos", "0.1", "--cs", "1e-4", "--trials", "2",
                 "--settings", "small_fix,large_tv", "--workers", "2"]) == 0
    text = err.getvalue()
    assert "settings done:" in text and "4/4" in text and "trials 2/2" in text
    assert "s/setting" in text or "setting/s" in text  # tqdm's rate, either way round
    assert re.search(r"\| [1-4]/4 \[\d\d:\d\d<\d\d:\d\d", text)  # elapsed<remaining: the time estimate
    assert "\n" not in text.replace("\r", "")  # a bar redrawn in place, no lines


def test_log_progress_lines_are_at_most_one_per_interval_with_the_last_always(capsys):
    from wasserstein_est.cli import _CampaignProgress

    now = [0.0]
    shown = _CampaignProgress("prog", trials=2, units_per_trial=10, unit="setting", tty=False)
    shown.clock = lambda: now[0]
    shown.trial_done(0, 2)  # the first line, at t = 0
    for k in range(20):  # a unit every second: lines at t = 0, 5, 10, 15, 20 and the final state
        now[0] += 1.0
        shown.work(k // 10, 1.0)
        if k in (9, 19):
            shown.trial_done(k // 10 + 1, 2)
    lines = capsys.readouterr().err.splitlines()
    assert [ln.split(", about")[0] for ln in lines] == [
        "prog: settings done 0/20, trials done 0/2", "prog: settings done 5/20, trials done 0/2",
        "prog: settings done 10/20, trials done 0/2",
        "prog: settings done 10/20, trials done 1/2",  # the finished trial at t = 10, not held back
        "prog: settings done 15/20, trials done 1/2",
        "prog: settings done 20/20, trials done 1/2", "prog: settings done 20/20, trials done 2/2"]
