"""``wasserstein-est duffing`` on bad folders and options: one line on stderr and exit 2, the data kept."""

import json
import shutil
import subprocess
import sys
from contextlib import contextmanager

import pytest

from wasserstein_est.cli import main
from wasserstein_est.experiments.duffing.campaign import run_campaign
from wasserstein_est.experiments.duffing.experiment import DuffingConfig

TINY = ["--trials", "1", "--steps", "3", "--particles", "300", "--components", "3", "--pf-particles", "300",
        "--filters", "ukf",
        "--quiet"]
PROG = "wasserstein-est duffing: "


def finished_campaign(out):
    """A finished one-trial campaign, made without the CLI's figures (the same as ``duffing(out)``)."""
    run_campaign(DuffingConfig(steps=3, particles=300, components=3, pf_particles=300, filters=("ukf",)), out)


def duffing(out, *argv):
    return main(["duffing", "--out", str(out), *TINY, *argv])


def one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(PROG), err
    return err[0][len(PROG):]


def test_a_rerun_with_the_same_options_reprints_the_summary_and_changes_no_trial(tmp_path, capsys):
    finished_campaign(tmp_path)
    before = (tmp_path / "trials.jsonl").read_bytes()
    assert duffing(tmp_path) == 0
    out, err = capsys.readouterr()
    assert (tmp_path / "trials.jsonl").read_bytes() == before  # nothing rerun, nothing rewritten
    assert "UKF" in out and "(1 trial(s), seed 0, 3 steps" in out  # the summary, with the figures' names
    # the summary printed is the one of the stored trial, recomputed from it
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert f"{summary['filters']['ukf']['rmse']:.4f}" in out
    assert err == (f"{PROG}{tmp_path} holds this campaign (the same options): 1 of 1 trial(s) done; nothing to run, "
                   "its summary follows\n")


def test_a_rerun_with_more_trials_finishes_the_missing_ones_only(tmp_path, capsys, monkeypatch):
    finished_campaign(tmp_path)
    before = (tmp_path / "trials.jsonl").read_bytes()
    from wasserstein_est.experiments.duffing import campaign as duffing_campaign

    calls = []
    real = duffing_campaign.run_trial
    monkeypatch.setattr(duffing_campaign, "run_trial", lambda cfg, t: calls.append(t) or real(cfg, t))
    assert duffing(tmp_path, "--trials", "2", "--workers", "1") == 0
    assert calls == [1]  # trial 0 was finished: only trial 1 ran
    lines = (tmp_path / "trials.jsonl").read_bytes()
    assert lines.startswith(before) and len(lines.splitlines()) == 2


def test_a_different_configuration_is_refused_naming_the_flags(tmp_path, capsys):
    finished_campaign(tmp_path)
    before = (tmp_path / "trials.jsonl").read_bytes()
    assert duffing(tmp_path, "--seed", "9", "--steps", "4") == 2
    assert one_error_line(capsys) == (
        f"refusing to overwrite {tmp_path}: it holds a campaign run with other options, --seed 0 (saved) vs 9 "
        "(given); --steps 3 (saved) vs 4 (given); rerun with its options to continue it, choose another --out, "
        "or pass --force to discard it")
    assert (tmp_path / "trials.jsonl").read_bytes() == before
    assert duffing(tmp_path, "--force", "--seed", "9") == 0
    recs = [json.loads(line) for line in (tmp_path / "trials.jsonl").read_text().splitlines()]
    assert len(recs) == 1 and json.loads((tmp_path / "config.json").read_text())["config"]["seed"] == 9


def test_fewer_trials_than_the_campaign_holds_is_refused_naming_trials(tmp_path, capsys):
    assert duffing(tmp_path, "--trials", "2", "--workers", "1") == 0
    capsys.readouterr()
    assert duffing(tmp_path, "--trials", "1") == 2
    assert one_error_line(capsys) == (f"cannot continue {tmp_path} with 1 trial(s): it is a campaign of 2; "
                                      "pass at least 2 (--trials 2), choose another --out, or pass --force to "
                                      "discard it")


def test_a_folder_that_holds_no_campaign_is_refused(tmp_path, capsys):
    (tmp_path / "notes.txt").write_text("mine")
    assert duffing(tmp_path) == 2
    assert one_error_line(capsys).startswith(f"refusing to overwrite {tmp_path}: it is not empty (notes.txt); ")


@pytest.mark.parametrize("damage, message", [
    (lambda out: (out / "config.json").unlink(), "config.json is missing"),
    (lambda out: (out / "config.json").write_text('{"config": {"steps": 3, "dt"'), "config.json is damaged"),
])
def test_resume_with_a_missing_or_truncated_config_refuses_and_keeps_the_trials(tmp_path, capsys, damage, message):
    finished_campaign(tmp_path)
    before = (tmp_path / "trials.jsonl").read_bytes()
    damage(tmp_path)
    capsys.readouterr()
    assert duffing(tmp_path, "--resume") == 2
    assert message in one_error_line(capsys)
    assert (tmp_path / "trials.jsonl").read_bytes() == before


def test_bad_results_folders_are_one_line_errors(tmp_path, capsys):
    (tmp_path / "f").write_text("a file")
    assert duffing(tmp_path / "f") == 2
    assert one_error_line(capsys) == f"results folder {tmp_path / 'f'} exists and is not a folder"
    assert duffing(tmp_path / "f" / "sub") == 2
    assert one_error_line(capsys) == f"cannot create results folder {tmp_path / 'f' / 'sub'}: a part of its path is a file"
    (tmp_path / "d" / "trials.jsonl").mkdir(parents=True)
    assert duffing(tmp_path / "d", "--resume") == 2
    assert one_error_line(capsys) == f"{tmp_path / 'd' / 'trials.jsonl'} is not a file; move it away to use this folder"


def test_empty_filters_are_refused(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["duffing", "--out", str(tmp_path / "o"), "--filters", ""])
    assert exc.value.code == 2
    assert "--filters must be comma-separated filter names like gsf,pf; got ''" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["duffing", "--out", str(tmp_path / "o"), "--filters", "gsf,"])
    assert not (tmp_path / "o").exists()


def test_em_init_reaches_the_config_and_a_bad_one_is_refused(tmp_path, capsys):
    assert duffing(tmp_path / "w", "--em-init", "belief") == 0
    assert json.loads((tmp_path / "w" / "config.json").read_text())["config"]["em_init"] == "belief"
    with pytest.raises(SystemExit) as exc:
        duffing(tmp_path / "o", "--em-init", "random")
    assert exc.value.code == 2 and "--em-init: invalid choice: 'random'" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_a_scheduler_that_is_not_an_address_is_refused_before_the_folder(tmp_path, capsys):
    assert duffing(tmp_path / "out", "--scheduler", "not-an-address") == 2
    assert one_error_line(capsys) == "--scheduler must be an address like tcp://host:8786; got 'not-an-address'"
    assert not (tmp_path / "out").exists()


@pytest.mark.slow
def test_an_unreachable_scheduler_fails_fast_without_traceback_and_before_the_folder(tmp_path):
    pytest.importorskip("dask.distributed")
    address, message = "tcp://127.0.0.1:9", "cannot reach the Dask scheduler at 'tcp://127.0.0.1:9': Connection refused"
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "wasserstein_est.cli", "duffing", "--out", str(out), *TINY,
                           "--scheduler", address], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [PROG + message]  # no Client.__del__ traceback
    assert not out.exists()


@contextmanager
def _tmpfs(path, size="64k"):
    path.mkdir()
    if shutil.which("mount") is None:
        pytest.skip("no mount command: cannot make a small or read-only file system")
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)], capture_output=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here (not root, or no CAP_SYS_ADMIN): {r.stderr.decode().strip()}")
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], capture_output=True)


def test_a_full_disk_is_a_one_line_error(tmp_path, capsys):
    with _tmpfs(tmp_path / "small", size="32k") as disk:
        # one trial of 200 steps is a ~50 KB record: it cannot fit on a 32 KB file system
        rc = main(["duffing", "--out", str(disk / "out"), *TINY, "--steps", "200"])
        assert rc == 2
        line = one_error_line(capsys)
        assert line.startswith("cannot write ") and line.endswith(": no space left on the device"), line


def test_a_read_only_folder_is_a_one_line_error_and_its_campaign_is_kept(tmp_path, capsys):
    with _tmpfs(tmp_path / "ro", size="4m") as disk:
        finished_campaign(disk / "out")
        before = (disk / "out" / "trials.jsonl").read_bytes()
        r = subprocess.run(["mount", "-o", "remount,ro", str(disk)], capture_output=True)
        if r.returncode != 0:
            pytest.skip(f"cannot remount read-only: {r.stderr.decode().strip()}")
        capsys.readouterr()
        assert duffing(disk / "out", "--resume") == 2
        assert one_error_line(capsys) == f"cannot write to {disk / 'out'}: read-only file system"
        assert duffing(disk / "new") == 2
        assert one_error_line(capsys) == f"cannot create results folder {disk / 'new'}: read-only file system"
        assert (disk / "out" / "trials.jsonl").read_bytes() == before


def test_ctrl_c_while_the_summary_and_figures_are_written_is_one_line(tmp_path, capsys, monkeypatch):
    import wasserstein_est.experiments.duffing.report as report

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(report, "write_outputs", interrupted)
    assert duffing(tmp_path) == 130
    assert one_error_line(capsys) == (f"interrupted; the finished trials are kept in {tmp_path} "
                                      "(rerun with --resume to write the summary and figures)")
    assert len((tmp_path / "trials.jsonl").read_text().splitlines()) == 1


def test_ctrl_c_before_a_campaign_starts_is_one_line(capsys, monkeypatch):
    import wasserstein_est.cli as cli

    def interrupted_parser():  # as a SIGINT while the command line is parsed (before any handler)
        raise KeyboardInterrupt

    monkeypatch.setattr(cli, "build_parser", interrupted_parser)
    assert cli.main(["duffing"]) == 130
    assert capsys.readouterr().err == "wasserstein-est: interrupted\n"


def test_the_parser_states_the_experiments_defaults_without_importing_them():
    """``--help`` builds the parser from defaults written in cli.py: they must be the configurations' own."""
    from wasserstein_est import cli
    from wasserstein_est.experiments.duffing.filters import FILTER_NAMES
    from wasserstein_est.experiments.robust.experiment import RobustConfig

    d, r = DuffingConfig(), RobustConfig()
    assert {k: getattr(d, k) for k in cli.DUFFING_DEFAULTS} == cli.DUFFING_DEFAULTS
    assert {k: getattr(r, k) for k in cli.ROBUST_DEFAULTS} == cli.ROBUST_DEFAULTS
    assert cli.DUFFING_FILTERS == FILTER_NAMES
    # the parser's defaults make the default configurations
    duf = cli.build_parser().parse_args(["duffing"])
    assert all(getattr(duf, k) == v for k, v in cli.DUFFING_DEFAULTS.items() if k != "filters") and duf.filters is None
    rob = cli.build_parser().parse_args(["robust"])
    assert all(getattr(rob, k) == v for k, v in cli.ROBUST_DEFAULTS.items())
    # and building it imports no experiment, scikit-learn, SciPy or NumPy (a fresh interpreter)
    code = ("import sys; from wasserstein_est.cli import build_parser; build_parser(); "
            "print(sorted({m.split('.')[0] for m in sys.modules} & {'numpy', 'scipy', 'sklearn', 'casadi'}), "
            "[m for m in sys.modules if m.startswith('wasserstein_est.experiments')])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[] []"


def test_em_backend_reaches_the_config(tmp_path, capsys):
    assert duffing(tmp_path / "s", "--em-backend", "sklearn") == 0
    assert json.loads((tmp_path / "s" / "config.json").read_text())["config"]["em_backend"] == "sklearn"
    with pytest.raises(SystemExit):
        duffing(tmp_path / "t", "--em-backend", "torch")
    assert "invalid choice: 'torch'" in capsys.readouterr().err


def test_a_finished_rerun_prints_one_line_and_no_progress(tmp_path, capsys):
    # without --quiet: the "holds this campaign" line only, no "trials done 1/1" progress after it
    finished_campaign(tmp_path)
    argv = [a for a in TINY if a != "--quiet"]
    assert main(["duffing", "--out", str(tmp_path), *argv]) == 0
    err = capsys.readouterr().err
    assert err == (f"{PROG}{tmp_path} holds this campaign (the same options): 1 of 1 trial(s) done; nothing to run, "
                   "its summary follows\n")


def test_a_misspelled_flag_gets_the_subcommands_usage_and_the_closest_flag(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["duffing", "--n-trials", "2"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("usage: wasserstein-est duffing ")
    assert err.strip().endswith("wasserstein-est duffing: error: unrecognized arguments: --n-trials 2 "
                                "(did you mean --trials?)")


def test_results_that_cannot_be_written_are_one_line_and_the_trials_kept(tmp_path, capsys, monkeypatch):
    from wasserstein_est.experiments.duffing import report

    def refuse(records, config, out):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(report, "write_outputs", refuse)
    assert duffing(tmp_path) == 2
    assert one_error_line(capsys) == (f"cannot write the results to {tmp_path}: Permission denied "
                                      f"(the trials are kept in {tmp_path}/trials.jsonl)")
    assert len((tmp_path / "trials.jsonl").read_text().splitlines()) == 1
