"""The Duffing experiment: dynamics, the UKF's transform, configuration, seeding, campaigns, failures."""

import json
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from filterpy.kalman import MerweScaledSigmaPoints, unscented_transform as fp_unscented_transform
from scipy.integrate import solve_ivp

import wasserstein_est
from wasserstein_est.experiments.duffing import filters as duffing_filters
from wasserstein_est.experiments.duffing.campaign import CampaignError, read_trials, run_campaign
from wasserstein_est.cli import main
from wasserstein_est.experiments.duffing.dynamics import duffing_rhs, propagate
from wasserstein_est.experiments.duffing.experiment import DuffingConfig, run_trial, step_metrics
from wasserstein_est.experiments.duffing.report import FIGURES, summarize
from wasserstein_est.models.unscented import unscented_transform

SMALL = dict(steps=3, particles=300, components=3, pf_particles=300)


def test_rk4_propagation_matches_solve_ivp():
    rng = np.random.default_rng(0)
    x0 = 1.5 * rng.standard_normal((60, 2))
    ref = np.array([solve_ivp(lambda t, x: duffing_rhs(x), (0, 0.5), x, rtol=1e-12, atol=1e-12,
                              method="DOP853").y[:, -1] for x in x0])
    err = np.abs(propagate(x0, 0.5) - ref).max(axis=1)
    small = np.linalg.norm(x0, axis=1) <= 2
    assert err[small].max() < 1e-8 and err.max() < 1e-6  # the accuracy the module documents
    # fourth order: halving the step divides the error by ~16
    err_half = np.abs(propagate(x0, 0.5, step=0.005) - ref).max()
    assert 10 < err.max() / err_half < 20
    np.testing.assert_array_equal(propagate(x0[0], 0.0), x0[0])


def test_propagation_input_validation():
    with pytest.raises(ValueError, match=r"x must have shape \(2,\) or \(N, 2\)"):
        propagate(np.zeros(3), 0.5)
    with pytest.raises(ValueError, match="duration must be a finite non-negative number"):
        propagate(np.zeros(2), -1.0)
    with pytest.raises(ValueError, match="step must be a positive number"):
        propagate(np.zeros(2), 0.5, step=0.0)


def test_unscented_transform_matches_filterpy():
    mean, cov = np.array([0.3, -0.2]), np.array([[0.5, 0.1], [0.1, 0.3]])
    fn = lambda p: propagate(p, 0.5)  # noqa: E731
    mu, P = unscented_transform(fn, mean, cov, kappa=1.0)
    pts = MerweScaledSigmaPoints(2, alpha=1.0, beta=2.0, kappa=1.0)
    sig = fn(pts.sigma_points(mean, cov))
    mu_ref, P_ref = fp_unscented_transform(sig, pts.Wm, pts.Wc)
    np.testing.assert_allclose(mu, mu_ref, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(P, P_ref, rtol=1e-10, atol=1e-13)


@pytest.mark.parametrize(
    "kwargs, pattern",
    [
        (dict(steps=0), "steps must be an integer >= 1; got 0"),
        (dict(particles=-5), "particles must be an integer >= 1"),
        (dict(components=20, particles=10), r"components \(20\) must not exceed particles \(10\)"),
        (dict(filters=("gsf", "kalman")), "unknown filter\\(s\\) kalman; choose from gsf, ngsf, ngsf_tr, pf, ukf"),
        (dict(filters=()), "filters must name at least one filter"),
        (dict(filters=("gsf", "gsf")), "filters must not repeat a name"),
        (dict(dt=0.0), "dt must be a positive number"),
        (dict(noise_var=float("nan")), "noise_var must be a positive number"),
        (dict(measure="bearing"), "measure must be one of full, position, range, cubic"),
        (dict(rho=-1.0), "rho must be a finite number >= 0"),
        (dict(x0=(0.0, float("inf"))), "x0 must be two finite numbers"),
        (dict(steps=2.5), "steps must be an integer"),
        (dict(linearization="second-order"), "linearization must be one of unscented, first-order"),
        (dict(em_init="random"), "em_init must be one of belief, kmeans; got 'random'"),
    ],
)
def test_config_validation(kwargs, pattern):
    with pytest.raises(ValueError, match=pattern):
        DuffingConfig(**kwargs)


def _numbers(records):
    return [(r["trial"], name, tr["means"], tr["covs"]) for r in records for name, tr in sorted(r["filters"].items())]


def test_trial_is_deterministic_and_independent_of_filter_subset():
    cfg = DuffingConfig(**SMALL, seed=3)
    a = run_trial(cfg, 1)
    b = run_trial(cfg, 1)
    assert _numbers([a]) == _numbers([b])
    sub = run_trial(DuffingConfig(**SMALL, seed=3, filters=("pf",)), 1)
    assert sub["filters"]["pf"]["means"] == a["filters"]["pf"]["means"]
    assert a["truth"] == sub["truth"]
    other = run_trial(DuffingConfig(**SMALL, seed=4), 1)
    assert other["truth"] != a["truth"]


def test_em_init_changes_only_the_mixture_filters_prediction(monkeypatch):
    """--em-init belief reaches predict_monte_carlo of the mixture filters; PF and UKF are untouched."""
    from wasserstein_est.filtering import prediction
    inits = []
    real = prediction.predict_monte_carlo
    monkeypatch.setattr("wasserstein_est.experiments.duffing.filters.predict_monte_carlo",
                        lambda *a, **k: inits.append(k["init_params"]) or real(*a, **k))
    cold = run_trial(DuffingConfig(**SMALL, seed=6), 0)
    assert set(inits) == {"kmeans"}
    inits.clear()
    warm = run_trial(DuffingConfig(**SMALL, seed=6, em_init="belief"), 0)
    assert set(inits) == {"belief"} and len(inits) == 3 * SMALL["steps"]  # gsf, ngsf, ngsf_tr at every step
    for name in ("pf", "ukf"):
        assert warm["filters"][name]["means"] == cold["filters"][name]["means"]
    assert warm["filters"]["gsf"]["means"][0] == cold["filters"]["gsf"]["means"][0]  # step 0: a Gaussian belief
    assert warm["filters"]["gsf"]["means"][-1] != cold["filters"]["gsf"]["means"][-1]


def test_same_seed_same_numbers_serial_processes_and_dask(tmp_path):
    distributed = pytest.importorskip("dask.distributed")
    cfg = DuffingConfig(**SMALL, filters=("gsf", "pf", "ukf"), seed=11)
    serial = run_campaign(cfg, tmp_path / "s", trials=3, workers=1)
    procs = run_campaign(cfg, tmp_path / "p", trials=3, workers=2)
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None) as cl:
        dask_recs = run_campaign(cfg, tmp_path / "d", trials=3, scheduler=cl.scheduler_address)
    assert _numbers(serial) == _numbers(procs) == _numbers(dask_recs)
    assert len(read_trials(tmp_path / "d" / "trials.jsonl")) == 3


def test_unreachable_scheduler_is_a_clear_error(tmp_path):
    pytest.importorskip("dask.distributed")
    cfg = DuffingConfig(**SMALL, filters=("ukf",))
    t0 = time.perf_counter()
    with pytest.raises(CampaignError, match=r"cannot reach the Dask scheduler at 'tcp://127.0.0.1:9'"):
        run_campaign(cfg, tmp_path, trials=1, scheduler="tcp://127.0.0.1:9")
    assert time.perf_counter() - t0 < 30


def test_campaign_option_validation(tmp_path):
    cfg = DuffingConfig(**SMALL, filters=("ukf",))
    with pytest.raises(CampaignError, match="trials must be a positive integer; got 0"):
        run_campaign(cfg, tmp_path, trials=0)
    with pytest.raises(CampaignError, match="workers must be a positive integer"):
        run_campaign(cfg, tmp_path, trials=1, workers=0)
    run_campaign(cfg, tmp_path, trials=1)
    with pytest.raises(CampaignError, match=r"cannot resume .*differs in steps"):
        run_campaign(DuffingConfig(**{**SMALL, "steps": 4}, filters=("ukf",)), tmp_path, trials=1, resume=True)


def test_resume_after_interruption_recomputes_nothing_and_loses_nothing(tmp_path):
    out = tmp_path / "camp"
    args = [sys.executable, "-m", "wasserstein_est.cli", "duffing", "--out", str(out), "--trials", "6", "--workers", "1",
            "--steps", "3", "--particles", "300", "--components", "3", "--pf-particles", "300", "--filters", "gsf,pf",
            "--seed", "5", "--quiet"]
    proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=tmp_path)
    trials_file = out / "trials.jsonl"
    deadline = time.time() + 120
    while time.time() < deadline:
        if trials_file.exists() and len(trials_file.read_text().splitlines()) >= 2:
            break
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    before = read_trials(trials_file)
    assert 2 <= len(before) < 6, "the run was not interrupted mid-campaign"
    with open(trials_file, "a") as fh:
        fh.write('{"trial": 99, "trunc')  # a torn write, as an interrupt mid-line leaves it
    cfg = DuffingConfig(**SMALL, filters=("gsf", "pf"), seed=5)
    calls = []
    real = run_trial

    def counting(config, trial, progress=None):
        calls.append(trial)
        return real(config, trial, progress)

    import wasserstein_est.experiments.duffing.campaign as campaign

    campaign_run = campaign.run_trial
    campaign.run_trial = counting
    try:
        resumed = run_campaign(cfg, out, trials=6, resume=True)
    finally:
        campaign.run_trial = campaign_run
    assert sorted(calls) == sorted(set(range(6)) - set(before))
    fresh = run_campaign(cfg, tmp_path / "fresh", trials=6)
    assert _numbers(resumed) == _numbers(fresh)
    assert len(trials_file.read_text().splitlines()) == 6


def test_failing_filter_is_recorded_and_the_campaign_goes_on(tmp_path, monkeypatch):
    from wasserstein_est.filtering import prediction
    from wasserstein_est.errors import SolverFailedError

    real = prediction.fit_mixture
    calls = {"n": 0}

    def flaky(cloud, n_components, **kwargs):  # the fit of the Monte Carlo prediction
        calls["n"] += 1
        if calls["n"] == 2:
            raise SolverFailedError("mixture fit failed: injected singular fit", "fit_failed")
        return real(cloud, n_components, **kwargs)

    monkeypatch.setattr(prediction, "fit_mixture", flaky)
    cfg = DuffingConfig(**SMALL, filters=("gsf", "ukf"))
    recs = run_campaign(cfg, tmp_path, trials=2)
    tr = recs[0]["filters"]["gsf"]
    assert tr["failure"] == "mixture fit failed: injected singular fit" and tr["failed_at"] == 1
    assert len(recs[0]["filters"]["ukf"]["means"]) == 3
    assert len(recs[1]["filters"]["gsf"]["means"]) == 3  # the next trial ran normally
    rows = step_metrics(recs[0])
    assert any(r["status"].startswith("failed: mixture fit failed") for r in rows)
    s = summarize(recs, cfg)
    assert s["filters"]["gsf"]["failed_trials"] == 1 and s["filters"]["ukf"]["failed_trials"] == 0


def test_cli_duffing_writes_the_results_folder(tmp_path, capsys):
    out = tmp_path / "res"
    rc = main(["duffing", "--out", str(out), "--steps", "3", "--particles", "300", "--components", "3",
               "--pf-particles", "300", "--trials", "2", "--quiet", "--measure", "position"])
    text = capsys.readouterr().out
    assert rc == 0
    for name in ("config.json", "trials.jsonl", "metrics.csv", "summary.json", *FIGURES):
        assert (out / name).stat().st_size > 0, name
    assert (out / "fig1_clouds.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary["filters"]) == {"gsf", "ngsf", "ngsf_tr", "pf", "ukf"}
    assert summary["trials"] == 2
    assert "ANEES 95% band" in text and "nGSF, trust region" in text  # the figures' names (one vocabulary)
    assert "ngsf_tr" not in text.split("(this is")[0]
    # the metrics' RMSE is recomputed independently from the raw trial records
    recs = [json.loads(line) for line in (out / "trials.jsonl").read_text().splitlines()]
    errs = [np.asarray(r["filters"]["ukf"]["means"])[:, 0] - np.asarray(r["truth"])[1:, 0] for r in recs]
    assert summary["filters"]["ukf"]["rmse_x1"] == pytest.approx(np.sqrt(np.mean(np.concatenate(errs) ** 2)))
    # one convention for the in-band share: percent, in summary.json as on the console
    nees = np.array([[e @ np.linalg.solve(P, e) for e, P in zip(np.asarray(r["filters"]["ukf"]["means"])
                                                                 - np.asarray(r["truth"])[1:],
                                                                 np.asarray(r["filters"]["ukf"]["covs"]))]
                     for r in recs])
    lo, hi = summary["anees_band_95"]
    percent = 100 * np.mean((nees.mean(axis=0) >= lo) & (nees.mean(axis=0) <= hi))
    assert summary["filters"]["ukf"]["anees_percent_steps_in_band"] == pytest.approx(percent)
    ukf_line = next(line for line in text.splitlines() if line.startswith("UKF "))
    assert f"{percent:.0f}%" in ukf_line.split()
    assert summary["package_version"] == wasserstein_est.__version__
    readme = (out / "README.md").read_text()
    assert "err_x1 = x1_hat - x1_true" in readme and all(f"`{name}`" in readme for name in FIGURES)


@pytest.mark.parametrize(
    "argv, pattern",
    [
        (["--steps", "0"], "argument --steps: must be a whole number >= 1; got 0"),
        (["--components", "50", "--particles", "20"], "must not exceed particles"),
        (["--filters", "gsf,ekf"], "unknown filter\\(s\\) ekf"),
        (["--trials", "0"], "argument --trials: must be a whole number >= 1; got 0"),
    ],
)
def test_cli_duffing_rejects_bad_options(tmp_path, capsys, argv, pattern):
    import re

    try:
        rc = main(["duffing", "--out", str(tmp_path), "--quiet", *argv])
    except SystemExit as exc:  # argparse's own refusal of a malformed option value
        rc = exc.code
    assert rc == 2
    assert re.search(pattern, capsys.readouterr().err)


def test_cli_bad_x0_is_an_argparse_error(capsys):
    with pytest.raises(SystemExit):
        main(["duffing", "--x0", "1,2,3"])
    assert "--x0 must be two numbers" in capsys.readouterr().err


@pytest.mark.parametrize("measure", ["range", "cubic"])
@pytest.mark.parametrize("linearization", ["unscented", "first-order"])
def test_nonlinear_measurements_run_every_filter(measure, linearization):
    cfg = DuffingConfig(**SMALL, measure=measure, linearization=linearization, seed=2)
    rec = run_trial(cfg, 0)
    truth = np.asarray(rec["truth"])
    g = np.sqrt(truth[1:, 0] ** 2 + truth[1:, 1] ** 2) if measure == "range" else truth[1:, 0] ** 3
    # the measurements are g(truth) plus noise of variance 0.1 (5 sigma bound per sample)
    assert np.all(np.abs(np.asarray(rec["measurements"])[:, 0] - g) < 5 * np.sqrt(0.1))
    for name, tr in rec["filters"].items():
        assert tr["failure"] is None, (name, tr["failure"])
        assert np.all(np.isfinite(tr["means"])) and len(tr["means"]) == 3


def test_mixture_noise_campaign_adds_the_mixture_noise_gsf():
    cfg = DuffingConfig(**SMALL, noise="mixture", seed=1)
    assert cfg.filters[-1] == "gsf_mix"
    rec = run_trial(cfg, 0)
    for name, tr in rec["filters"].items():
        assert tr["failure"] is None, (name, tr["failure"])
    # noise of the measurements: a 90/10 mixture, so the sample has heavier tails than N(0, 0.1)
    np.testing.assert_allclose(cfg.noise_covariance(), (0.9 * 0.1 + 0.1 * 2.0) * np.eye(2))
    with pytest.raises(ValueError, match="noise must be one of gaussian, mixture"):
        DuffingConfig(noise="laplace")
    with pytest.raises(ValueError, match=r"outlier_prob must be in \(0, 1\)"):
        DuffingConfig(noise="mixture", outlier_prob=1.5)


def test_reference_particle_filter_metric():
    cfg = DuffingConfig(**SMALL, filters=("gsf", "pf", "ukf"), reference_particles=2000, seed=3)
    rec = run_trial(cfg, 0)
    rows = [r for r in step_metrics(rec) if r["status"] == "ok"]
    vals = [r["w2_to_reference"] for r in rows]
    assert len(vals) == 9 and all(isinstance(v, float) and 0 <= v < 5 for v in vals)
    s = summarize([rec], cfg)
    assert all("mean_w2_to_reference" in f for f in s["filters"].values())
    # the metric does not change the filters' own numbers
    plain = run_trial(DuffingConfig(**SMALL, filters=("gsf", "pf", "ukf"), seed=3), 0)
    for name in ("gsf", "pf", "ukf"):
        assert plain["filters"][name]["means"] == rec["filters"][name]["means"]
    with pytest.raises(ValueError, match="reference_particles"):
        DuffingConfig(reference_particles=5)


def test_unexpected_filter_errors_are_recorded_and_solver_errors_pickle(monkeypatch):
    import pickle

    from wasserstein_est.errors import SolverFailedError

    err = pickle.loads(pickle.dumps(SolverFailedError("transport LP: status 'x'", "x")))
    assert str(err) == "transport LP: status 'x'" and err.status == "x"

    def boom(self, y, rng):
        raise SolverFailedError("transport LP: status 'optimal_inaccurate'", "optimal_inaccurate")

    monkeypatch.setattr(duffing_filters.UnscentedKalmanFilter, "step", boom)
    rec = run_trial(DuffingConfig(**SMALL, filters=("ukf", "pf")), 0)
    assert rec["filters"]["ukf"]["failure"] == "SolverFailedError: transport LP: status 'optimal_inaccurate'"
    assert len(rec["filters"]["pf"]["means"]) == 3


def test_the_console_table_writes_huge_anees_in_exponent_form():
    # nGSF's ANEES reaches 1e15: "1304343945402024.50" is unreadable; small values keep two decimals
    from wasserstein_est.experiments.duffing.report import format_summary

    row = {k: 0.1 for k in ("rmse_x1", "rmse_x2", "rmse", "anees_percent_steps_in_band", "mean_trace_P",
                            "mean_w2sq_to_truth", "mean_energy_score", "mean_log_score", "ms_per_step")}
    summary = {"trials": 1, "seed": 0, "steps": 2, "anees_band_95": [1.0, 2.0],
               "filters": {"ngsf": {**row, "anees": 1304343945402024.5, "failed_trials": 0},
                           "gsf": {**row, "anees": 2.3456, "failed_trials": 0}}}
    text = format_summary(summary)
    assert "1.3e+15" in text and "1304343945402024" not in text and " 2.35 " in text
