"""The Lorenz benchmark (``wasserstein-est lorenz``): truth, statistics, truth files, CLI and resume.

References: DAPPER's own integrator (if the bench extra is installed), SciPy's
``solve_ivp`` at tight tolerance (RK4's fourth-order error), hand computations of
DAPPER's statistics, and byte comparisons of the campaign files.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from wasserstein_est.cli import main
from wasserstein_est.experiments.lorenz import campaign as lorenz_campaign
from wasserstein_est.experiments.lorenz.experiment import LorenzConfig, run_trial
from wasserstein_est.experiments.lorenz.settings import TUNED, default_options, get_setting
from wasserstein_est.experiments.lorenz.stats import analysis_spread, energy_score, summarize_run
from wasserstein_est.experiments.lorenz.truth import (check_truth, load_truth, observation_steps, simulate_truth,
                                                      trajectory)

L63 = get_setting("sakov2012")
L96 = get_setting("sakov2008")


@pytest.mark.parametrize("name", ["sakov2012", "sakov2008"])
def test_truth_equals_dapper_rk4(name):
    """Our trajectory from DAPPER's initial state is DAPPER's HMM.simulate truth, to the bit (no model noise)."""
    pytest.importorskip("dapper")
    import dapper.mods as modelling
    import dapper.tools.progressbar as pb
    from dapper.tools.seeding import set_seed

    pb.disable_progbar = True
    if name == "sakov2012":
        from dapper.mods.Lorenz63.sakov2012 import HMM
    else:
        from dapper.mods.Lorenz96.sakov2008 import HMM
    setting = get_setting(name).with_length(Ko=20)
    HMM.tseq = modelling.Chronology(setting.dt, dko=setting.dko, Ko=setting.Ko, BurnIn=0)
    set_seed(3)
    xx_d, yy_d = HMM.simulate()
    assert xx_d.shape == (setting.K + 1, setting.n) and len(yy_d) == setting.Ko + 1
    np.testing.assert_array_equal(trajectory(setting, xx_d[0]), xx_d)
    # DAPPER's yy minus the truth at our observation steps is the noise: bounded by 6 sigma
    noise = np.stack(yy_d) - xx_d[observation_steps(setting)]
    assert np.max(np.abs(noise)) < 6 * np.sqrt(setting.obs_var)


def _solve_ivp_truth(setting, x0, steps):
    f = setting.tendency()
    t = setting.dt * np.arange(steps + 1)
    sol = solve_ivp(lambda _t, x: f(x), (0.0, t[-1]), x0, t_eval=t, rtol=1e-12, atol=1e-12, method="DOP853")
    return sol.y.T


def test_truth_equals_solve_ivp_to_rk4_error():
    """Against DOP853 at 1e-12: error below 1e-3 over one time unit and shrinking ~16x when dt halves (order 4)."""
    x0 = np.array(L63.x0)
    steps = 100  # t = 1
    ref = _solve_ivp_truth(L63, x0, steps)
    ours = trajectory(L63.with_length(Ko=3), x0)[: steps + 1]
    err = np.max(np.abs(ours - ref))
    assert 1e-9 < err < 1e-3  # RK4 at dt = 0.01 on states of size ~30: ~2e-4 over one time unit
    half = dataclasses.replace(L63, dt=L63.dt / 2, Ko=7)
    err_half = np.max(np.abs(trajectory(half, x0)[: 2 * steps + 1: 2] - ref))
    assert 10 < err / err_half < 22


def test_l96_truth_equals_solve_ivp():
    """Lorenz-96 at dt = 0.05: ~1e-3 from DOP853 over one time unit, ~16x less at dt / 2."""
    x0 = np.array(L96.x0) + 0.01 * np.arange(40)
    ref = _solve_ivp_truth(L96, x0, 20)  # t = 1
    err = np.max(np.abs(trajectory(L96.with_length(Ko=19), x0) - ref))
    half = dataclasses.replace(L96, dt=L96.dt / 2, Ko=39)
    err_half = np.max(np.abs(trajectory(half, x0)[::2] - ref))
    assert err < 1e-2 and 10 < err / err_half < 22


def test_simulated_layout():
    """xx at every model step, yy at k = dko (ko + 1), the noise of variance R."""
    setting = L63.with_length(Ko=999)
    xx, yy = simulate_truth(setting, np.random.default_rng(1))
    assert xx.shape == (25 * 1000 + 1, 3) and yy.shape == (1000, 3)
    noise = yy - xx[25::25]
    # sample variance of 3000 N(0, 2) draws: sd of the estimate 2 * sqrt(2 / 3000) = 0.05
    assert abs(noise.var() - 2.0) < 0.2
    np.testing.assert_array_equal(trajectory(setting, xx[0]), xx)


def test_statistics_by_hand():
    """rmse, DAPPER's weighted unbiased spread and the energy score from explicit sums."""
    rng = np.random.default_rng(0)
    T, N, n = 4, 5, 3
    X = rng.normal(size=(T, N, n))
    W = rng.random((T, N))
    W /= W.sum(axis=1, keepdims=True)
    x = rng.normal(size=(T, n))
    scored = np.array([False, True, True, True])
    rm, sp, es = [], [], []
    for t in range(T):
        mu = sum(W[t, j] * X[t, j] for j in range(N))
        rm.append(np.sqrt(np.mean((mu - x[t]) ** 2)))
        var = sum(W[t, j] * (X[t, j] - mu) ** 2 for j in range(N)) / (1 - np.sum(W[t] ** 2))
        sp.append(np.sqrt(np.mean(var)))
        first = sum(W[t, j] * np.sqrt(np.sum((X[t, j] - x[t]) ** 2)) for j in range(N))
        second = sum(W[t, i] * W[t, j] * np.sqrt(np.sum((X[t, i] - X[t, j]) ** 2)) for i in range(N) for j in range(N))
        es.append(first - 0.5 * second)
    np.testing.assert_allclose(analysis_spread(X, W), sp, rtol=1e-13)
    assert energy_score(X[0], W[0], x[0]) == pytest.approx(es[0], rel=1e-13)
    out = summarize_run(X, W, x, scored)
    assert out["rmse_a"] == pytest.approx(np.mean(rm[1:]), rel=1e-13)
    assert out["rmv_a"] == pytest.approx(np.mean(sp[1:]), rel=1e-13)
    assert out["energy_a"] == pytest.approx(np.mean(es[1:]), rel=1e-13)
    assert out["lost_track"] is bool(np.mean(rm[1:]) > 2.0)
    with pytest.raises(ValueError, match="no analysis after the burn-in"):
        summarize_run(X, W, x, np.zeros(T, dtype=bool))


def test_burn_in_mask_is_dapper_strict():
    """Analyses scored when t > burn-in: sakov2012 scores ko = 64..1000 (t = 0.25 (ko + 1) > 16)."""
    mask = L63.scored()
    assert mask.shape == (1001,) and np.flatnonzero(mask)[0] == 64 and mask.sum() == 937


@pytest.fixture
def truth_file(tmp_path):
    setting = L63.with_length(Ko=5)
    xx, yy = simulate_truth(setting, np.random.default_rng(4))
    path = tmp_path / "truth.npz"
    np.savez(path, xx=xx, yy=yy)
    return path, xx, yy


def test_truth_file_round_trip(truth_file):
    path, xx, yy = truth_file
    got_xx, got_yy = load_truth(path, L63)
    np.testing.assert_array_equal(got_xx, xx)
    np.testing.assert_array_equal(got_yy, yy)


def test_truth_file_errors(truth_file, tmp_path):
    path, xx, yy = truth_file
    cases = [
        ({"xx": xx}, "no yy array"),
        ({"xx": xx[:-1], "yy": yy}, r"xx must have shape \(151, 3\)"),
        ({"xx": xx, "yy": yy[:, :2]}, r"yy must have shape \(Ko \+ 1, 3\)"),
        ({"xx": np.where(np.arange(151)[:, None] == 7, np.nan, xx), "yy": yy}, r"xx must be finite; xx\[7, 0\]"),
        ({"xx": 2 * xx, "yy": yy}, "not a trajectory of sakov2012"),
        ({"xx": xx.astype(str), "yy": yy}, "xx must be a real numeric array"),
    ]
    for i, (arrays, match) in enumerate(cases):
        p = tmp_path / f"bad{i}.npz"
        np.savez(p, **arrays)
        with pytest.raises(ValueError, match=match):
            load_truth(p, L63)
    obj = tmp_path / "obj.npz"
    yo = np.empty(len(yy), dtype=object)
    yo[:] = list(yy)
    np.savez(obj, xx=xx, yy=yo)
    with pytest.raises(ValueError, match=r"object array .*np\.stack\(yy\)\)"):
        load_truth(obj, L63)
    with pytest.raises(ValueError, match="does not exist"):
        load_truth(tmp_path / "missing.npz", L63)
    junk = tmp_path / "junk.npz"
    junk.write_text("not a zip")
    with pytest.raises(ValueError, match="not a readable .npz"):
        load_truth(junk, L63)
    with pytest.raises(ValueError, match=r"xx must have shape \(151, 40\)|yy must have shape"):
        check_truth(L96, xx, yy)


def test_default_options_nearest_size():
    assert default_options("sakov2012", "pf", 100) == TUNED["sakov2012"]["pf"][100]
    assert default_options("sakov2012", "etpf", 30) == TUNED["sakov2012"]["etpf"][20]  # |log 30/20| < |log 50/30|
    assert default_options("sakov2012", "etpf", 1000) == TUNED["sakov2012"]["etpf"][100]
    with pytest.raises(ValueError, match="method must be one of"):
        default_options("sakov2012", "letkf", 20)
    with pytest.raises(ValueError, match="setting must be one of"):
        get_setting("sakov2013")


def _cli(tmp_path, *extra):
    out = tmp_path / "run"
    argv = ["lorenz", "--ko", "8", "--burn-in", "0.5", "--ensemble-size", "4,6", "--methods", "enkf,etpf",
            "--out", str(out), "--quiet", *extra]
    return out, main(argv)


def test_cli_tiny_run_writes_summary(tmp_path, capsys):
    """The summary's rmse_a is the mean over trials of the records, and a record is run_trial's, recomputed."""
    out, rc = _cli(tmp_path, "--trials", "2")
    assert rc == 0
    summary = json.loads((out / "summary.json").read_text())
    records = [json.loads(line) for line in (out / "trials.jsonl").read_text().splitlines()]
    assert (out / "rmse.png").stat().st_size > 0
    for name in ("enkf", "etpf"):
        for N in ("4", "6"):
            vals = [r["runs"][name][N]["rmse_a"] for r in sorted(records, key=lambda r: r["trial"])]
            assert summary["methods"][name]["rmse_a"][N] == pytest.approx(np.mean(vals), rel=1e-12)
            assert summary["methods"][name]["rmse_a_sd"][N] == pytest.approx(np.std(vals, ddof=1), rel=1e-12)
    config = LorenzConfig(methods=("enkf", "etpf"), ensemble_sizes=(4, 6), Ko=8, burn_in=0.5)
    again = run_trial(config, 1)
    rec1 = next(r for r in records if r["trial"] == 1)
    for name in ("enkf", "etpf"):
        assert again["runs"][name]["6"]["rmse_a"] == rec1["runs"][name]["6"]["rmse_a"]
    assert "| enkf |" in capsys.readouterr().out


def test_cli_progress_is_per_run_inside_a_trial(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr("wasserstein_est.cli._CampaignProgress.LOG_INTERVAL", 0.0)  # every change a line
    # a log (not a terminal): one line per finished run of a method at one N, 2 methods x 2 sizes
    out = tmp_path / "run"
    assert main(["lorenz", "--ko", "8", "--burn-in", "0.5", "--ensemble-size", "4,6", "--methods", "enkf,etpf",
                 "--out", str(out)]) == 0
    err = capsys.readouterr().err.splitlines()
    runs = [ln for ln in err if "runs done " in ln]
    assert [ln.split("runs done ")[1].split(",")[0] for ln in runs][:5] == ["0/4", "1/4", "2/4", "3/4", "4/4"]
    assert err[-1] == "wasserstein-est lorenz: runs done 4/4, trials done 1/1"


def test_cli_truth_file_and_errors(tmp_path, truth_file, capsys):
    path, xx, yy = truth_file
    out, rc = _cli(tmp_path, "--truth", str(path), "--ko", "5")
    assert rc == 0
    rec = json.loads((out / "trials.jsonl").read_text().splitlines()[0])
    np.testing.assert_array_equal(rec["truth"]["x0"], xx[0])
    bad = tmp_path / "bad.npz"
    np.savez(bad, xx=xx)
    assert main(["lorenz", "--truth", str(bad), "--out", str(tmp_path / "x"), "--quiet"]) == 2
    assert "no yy array" in capsys.readouterr().err
    assert main(["lorenz", "--methods", "enkf,kalman", "--out", str(tmp_path / "y"), "--quiet"]) == 2
    assert "unknown method(s) kalman" in capsys.readouterr().err


def test_resume_changes_no_finished_trial(tmp_path, monkeypatch):
    out, rc = _cli(tmp_path, "--trials", "1")
    assert rc == 0
    first = (out / "trials.jsonl").read_bytes()
    calls = []
    real = lorenz_campaign.run_trial
    monkeypatch.setattr(lorenz_campaign, "run_trial", lambda c, t: calls.append(t) or real(c, t))
    _, rc = _cli(tmp_path, "--trials", "2", "--resume", "--workers", "1")  # in this process: calls are seen
    assert rc == 0
    assert calls == [1]
    assert (out / "trials.jsonl").read_bytes().startswith(first)
    assert len((out / "trials.jsonl").read_text().splitlines()) == 2


def test_adaptive_hybrid_options_reach_the_update_and_the_fingerprint():
    """alpha='adaptive' passes through the experiment's options: the run's alpha_mean is the mean of the
    per-step alphas of the same filter run by hand (run_filter, same stream), and the option is fingerprinted."""
    import wasserstein_est as we
    from wasserstein_est.experiments.campaign import fingerprint
    from wasserstein_est.experiments.lorenz.experiment import run_method

    setting = L63.with_length(Ko=12, burn_in=0.5)
    xx, yy = simulate_truth(setting, np.random.default_rng(3))
    opts = {"alpha": "adaptive", "ess_target": 0.6, "rejuvenation": 0.1, "inflation": 1.02, "rotate": True}
    out = run_method(setting, "hybrid_etpf", opts, 8, xx, yy, np.random.default_rng(4))
    rng = np.random.default_rng(4)
    E0 = np.asarray(setting.x0) + np.sqrt(setting.x0_var) * rng.standard_normal((8, 3))
    run = we.run_filter(we.Ensemble(E0), setting.dynamics(), setting.measurement(), yy, update="hybrid_etpf",
                        rng=rng, **opts)
    alphas = [r.alpha for r in run.results]
    assert all(0.0 <= a <= 1.0 for a in alphas) and len(set(alphas)) > 1  # chosen per step
    assert out["alpha_mean"] == pytest.approx(np.mean(alphas), rel=1e-12)
    base = dict(methods=("hybrid_etpf",), ensemble_sizes=(8,), Ko=12, burn_in=0.5)
    fixed = LorenzConfig(options={"hybrid_etpf": {"8": dict(opts, alpha=0.3)}}, **base)
    adaptive = LorenzConfig(options={"hybrid_etpf": {"8": opts}}, **base)
    assert adaptive.options["hybrid_etpf"]["8"]["alpha"] == "adaptive"
    assert fingerprint(adaptive) != fingerprint(fixed)


def test_cli_length_errors_name_the_flags(tmp_path, capsys):
    """--ko 10 with the default burn-in (16) scores nothing: the message names --burn-in and --ko, not burn_in."""
    out = tmp_path / "none"
    assert main(["lorenz", "--ko", "10", "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    last = L63.with_length(Ko=10).analysis_times()[-1]  # 11 analyses x 25 steps x 0.01 = 2.75
    assert last == pytest.approx(2.75)
    assert f"--burn-in 16 (the sakov2012 default) leaves no analysis to score: with --ko 10 the last analysis is " \
           f"at t = 2.75; pass --burn-in below 2.75" in err
    assert "burn_in" not in err and not out.exists()
    assert main(["lorenz", "--ko", "-1", "--out", str(out), "--quiet"]) == 2
    assert "--ko must be a whole number >= 0" in capsys.readouterr().err
    assert main(["lorenz", "--ko", "5", "--burn-in", "-1", "--out", str(out), "--quiet"]) == 2
    assert "--burn-in must be a non-negative time; got -1" in capsys.readouterr().err


def test_cli_refusal_names_real_flags(tmp_path, capsys, monkeypatch):
    """Another N, or TUNED changed since the campaign ran: the refusal names --ensemble-size and the tuned
    defaults (no flag), never the config fields --ensemble-sizes / --options that the parser does not have."""
    from wasserstein_est.cli import build_parser

    out, rc = _cli(tmp_path)
    assert rc == 0
    capsys.readouterr()
    argv = ["lorenz", "--ko", "8", "--burn-in", "0.5", "--ensemble-size", "4", "--methods", "enkf,etpf",
            "--out", str(out), "--quiet"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "--ensemble-size 4,6 (saved) vs 4 (given)" in err
    flags = {o for a in build_parser()._subparsers._group_actions[0].choices["lorenz"]._actions
             for o in a.option_strings}
    assert "--ensemble-size" in flags and "--ensemble-sizes" not in flags and "--options" not in flags
    assert "--ensemble-sizes" not in err and "--options" not in err
    changed = {**TUNED["sakov2012"], "etpf": {N: {"rejuvenation": 0.77} for N in TUNED["sakov2012"]["etpf"]}}
    monkeypatch.setitem(TUNED, "sakov2012", changed)
    _, rc = _cli(tmp_path)
    assert rc == 2
    err = capsys.readouterr().err
    assert "the default options per method and N (TUNED in wasserstein_est.experiments.lorenz.settings, changed " \
           "since that campaign ran) differ for etpf;" in err
    assert "--options" not in err


def test_single_size_figure_draws_the_summary(tmp_path):
    """With one N, rmse.png is one bar per method at its mean over trials and one dot per trial (the records')."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from wasserstein_est.experiments.lorenz.report import _bars_single_size, summarize

    config = LorenzConfig(methods=("enkf", "etpf"), ensemble_sizes=(5,), Ko=8, burn_in=0.5)
    records = [run_trial(config, t) for t in range(2)]
    summary = summarize(records, config)
    fig, ax = plt.subplots()
    _bars_single_size(summary, ax)
    heights = [p.get_height() for p in ax.patches]
    dots = [list(np.asarray(line.get_ydata(), dtype=float)) for line in ax.lines if len(line.get_ydata())]
    plt.close(fig)
    for i, name in enumerate(("enkf", "etpf")):
        trials = [r["runs"][name]["5"]["rmse_a"] for r in records]
        assert summary["methods"][name]["rmse_a_trials"]["5"] == trials
        assert heights[i] == pytest.approx(np.mean(trials), rel=1e-12)
        assert dots[i] == pytest.approx(trials, rel=1e-12)
    assert [t.get_text() for t in ax.get_xticklabels()] == ["enkf", "etpf"]
