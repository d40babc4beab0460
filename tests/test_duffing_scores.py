"""Duffing proper scores, paired intervals, the W2-map filters, the stream layout, the CLI's default run."""

import json
import math

import numpy as np
import pytest
from scipy import stats
from scipy.special import logsumexp

from wasserstein_est.cli import main
from wasserstein_est.experiments.duffing.experiment import (
    REFERENCE_STREAM, DuffingConfig, filter_stream_index, run_trial, step_metrics, trial_streams,
)
from wasserstein_est.experiments.duffing.filters import FILTER_NAMES
from wasserstein_est.experiments.duffing.report import summarize
from wasserstein_est.experiments.duffing.scores import energy_score, kde_log_score, paired_difference

SMALL = dict(steps=2, particles=300, components=2, pf_particles=300)


def _crps_gaussian(mu, sigma, x):
    """Closed-form CRPS of N(mu, sigma^2) at x (= the energy score in 1-D)."""
    z = (x - mu) / sigma
    return sigma * (z * (2 * stats.norm.cdf(z) - 1) + 2 * stats.norm.pdf(z) - 1 / math.sqrt(math.pi))


@pytest.mark.parametrize("x", [0.3, -2.0])
def test_energy_score_matches_the_gaussian_closed_form_in_1d(x):
    rng = np.random.default_rng(1)
    mu, sigma = 0.5, 1.7
    S = 4000
    got = energy_score(mu + sigma * rng.standard_normal((S, 1)), np.array([x]))
    # Monte Carlo error of the estimate is below sigma / sqrt(S) ~ 0.027; allow 4 of those
    assert got == pytest.approx(_crps_gaussian(mu, sigma, x), abs=4 * sigma / math.sqrt(S))


def test_energy_score_equals_the_brute_force_double_sum():
    rng = np.random.default_rng(2)
    X, x = rng.standard_normal((40, 2)), np.array([0.2, -0.4])
    pair = sum(np.linalg.norm(a - b) for i, a in enumerate(X) for j, b in enumerate(X) if i != j)
    ref = np.mean([np.linalg.norm(a - x) for a in X]) - 0.5 * pair / (40 * 39)
    assert energy_score(X, x) == pytest.approx(ref, rel=1e-12)


def test_energy_score_errors():
    with pytest.raises(ValueError, match=r"samples must have shape \(S >= 2, 2\)"):
        energy_score(np.zeros((1, 2)), np.zeros(2))
    with pytest.raises(ValueError, match="samples and truth must be finite"):
        energy_score(np.array([[0.0, np.nan], [1.0, 1.0]]), np.zeros(2))


def test_kde_log_score_matches_scipy():
    rng = np.random.default_rng(3)
    C = rng.standard_normal((50, 2))
    K = np.array([[0.3, 0.1], [0.1, 0.2]])
    x = np.array([0.4, -1.0])
    ref = -(logsumexp([stats.multivariate_normal(c, K).logpdf(x) for c in C]) - math.log(50))
    assert kde_log_score(C, K, x) == pytest.approx(ref, rel=1e-12)
    with pytest.raises(ValueError, match="kernel_cov must be positive definite"):
        kde_log_score(C, -K, x)


def test_paired_difference_matches_scipy_t_interval():
    rng = np.random.default_rng(4)
    a, b = rng.standard_normal(12) + 0.3, rng.standard_normal(12)
    a[5] = np.nan  # dropped pair
    d = (a - b)[~np.isnan(a)]
    lo, hi = stats.t.interval(0.95, d.size - 1, loc=d.mean(), scale=stats.sem(d))
    got = paired_difference(a, b)
    assert got["n"] == 11 and got["mean"] == pytest.approx(d.mean())
    assert got["ci_low"] == pytest.approx(lo) and got["ci_high"] == pytest.approx(hi)
    assert paired_difference([1.0], [0.5]) == {"mean": 0.5, "ci_low": None, "ci_high": None, "n": 1}
    with pytest.raises(ValueError, match="values and baseline must be 1-D of equal length"):
        paired_difference([1.0, 2.0], [1.0])


def test_the_first_filters_and_the_reference_keep_their_streams():
    """The stream layout before the W2-map filters: spawn(8), filter k at 1 + k, the reference last (7)."""
    old = np.random.SeedSequence(5, spawn_key=(3,)).spawn(8)
    new = trial_streams(5, 3)
    for k, name in enumerate(FILTER_NAMES[:6]):
        assert filter_stream_index(name) == 1 + k
        assert new[1 + k].random() == np.random.default_rng(old[1 + k]).random()
    assert REFERENCE_STREAM == 7 and new[7].random() == np.random.default_rng(old[7]).random()
    assert sorted(filter_stream_index(n) for n in FILTER_NAMES) == [1, 2, 3, 4, 5, 6, 8, 9, 10]


def test_default_filters_do_not_depend_on_the_new_filters_or_the_scores():
    base = run_trial(DuffingConfig(**SMALL, filters=("gsf", "pf", "ukf")), 0)
    more = run_trial(DuffingConfig(**SMALL, filters=("gsf", "pf", "ukf", "w2map", "enkf")), 0)
    for name in ("gsf", "pf", "ukf"):
        assert base["filters"][name]["means"] == more["filters"][name]["means"]
        assert base["filters"][name]["covs"] == more["filters"][name]["covs"]


def test_w2map_and_enkf_run_and_are_scored():
    cfg = DuffingConfig(**SMALL, filters=("gsf", "w2map", "enkf", "pf", "ukf"), measure="cubic")
    rec = run_trial(cfg, 1)
    rows = [r for r in step_metrics(rec) if r["status"] == "ok"]
    assert len(rows) == 5 * cfg.steps
    truth = np.asarray(rec["truth"])
    for r in rows:
        assert np.isfinite(r["energy_score"]) and np.isfinite(r["log_score"])
        # the energy score is at most E|X - x| <= sqrt(E|X - x|^2) = sqrt(tr P + |e|^2) (Jensen), up to sampling
        assert r["energy_score"] <= 1.2 * math.sqrt(r["w2sq_to_truth"])
    assert rec["filters"]["w2map"]["extras"][0]["w2map_status"]
    assert truth.shape == (cfg.steps + 1, 2)
    s = summarize([rec, run_trial(cfg, 2)], cfg)
    assert set(s["paired_vs_gsf"]["filters"]) == {"w2map", "enkf", "pf", "ukf"}
    assert s["paired_vs_gsf"]["filters"]["enkf"]["rmse"]["n"] == 2


@pytest.mark.slow
def test_w2map_joint_runs():
    rec = run_trial(DuffingConfig(steps=1, particles=300, components=2, pf_particles=300,
                                  filters=("w2map_joint",), measure="position"), 0)
    tr = rec["filters"]["w2map_joint"]
    assert tr["failure"] is None and len(tr["means"]) == 1


def test_cli_log_file_progress_table_and_version(tmp_path, capsys):
    out = tmp_path / "res"
    rc = main(["duffing", "--out", str(out), "--steps", "2", "--particles", "300", "--components", "2",
               "--pf-particles", "300", "--trials", "2", "--workers", "1", "--filters", "gsf,ukf"])
    cap = capsys.readouterr()
    assert rc == 0
    # stderr is not a tty here: whole progress lines, no carriage returns, nothing on the table's line
    assert "\r" not in cap.err and "trials done 2/2" in cap.err
    assert cap.out.splitlines()[0].startswith("filter ")
    assert "Paired differences to the GSF over 2 trial(s)" in cap.out
    assert "documented campaign" not in cap.out  # another setting than the paper's: no pointer to its campaign
    import wasserstein_est

    saved = json.loads((out / "config.json").read_text())
    assert saved["package_version"] == wasserstein_est.__version__
    summary = json.loads((out / "summary.json").read_text())
    d = summary["paired_vs_gsf"]["filters"]["ukf"]["rmse"]
    assert d["ci_low"] <= d["mean"] <= d["ci_high"]


def test_the_pointer_to_the_documented_campaign_is_for_the_papers_setting_only():
    from wasserstein_est.cli import _documented_campaign_hint

    hint = _documented_campaign_hint(DuffingConfig(seed=3), 8)
    assert hint.endswith("is 100: wasserstein-est duffing --trials 100 --out results/duffing_100)")
    assert _documented_campaign_hint(DuffingConfig(), 100) is None
    assert _documented_campaign_hint(DuffingConfig(noise="mixture"), 50) is None
    assert _documented_campaign_hint(DuffingConfig(measure="range"), 8) is None
