"""The figures' leftovers of issue 21, checked on the drawn axes: nothing clipped, labels that say what they show."""

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from wasserstein_est.experiments.duffing import report  # noqa: E402
from wasserstein_est.experiments.duffing.experiment import DuffingConfig, run_trial  # noqa: E402

CFG = DuffingConfig(steps=3, particles=300, components=3, pf_particles=300, filters=("gsf", "ukf"))


@pytest.fixture
def kept(monkeypatch):
    """The figures a report function draws, kept open instead of closed."""
    figs = []
    close = plt.close
    monkeypatch.setattr(plt, "close", lambda fig=None: figs.append(fig))
    yield figs
    for f in list(figs):
        close(f)


@pytest.fixture(scope="module")
def records():
    return [run_trial(CFG, t) for t in range(2)]


def test_fig1_shows_every_ellipse_whole(tmp_path, kept):
    report.figure_clouds(CFG, tmp_path / "f.png")
    ax = kept[0].axes[0]
    (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
    rings = [ln.get_xydata() for ln in ax.lines if len(ln.get_xydata()) == 100]
    assert len(rings) == CFG.components
    for pts in rings:
        assert x0 <= pts[:, 0].min() and pts[:, 0].max() <= x1 and y0 <= pts[:, 1].min() and pts[:, 1].max() <= y1
    assert "every ellipse whole" in ax.texts[0].get_text()


def _record_with_a_wide_first_band(steps: int = 20) -> dict:
    """A trial record as the engine stores it: the GSF's first band (+-3 sigma = 4.5) far wider than the rest,
    as after the first update of a real run; the percentile limits of old clipped it at t = dt."""
    t = np.arange(steps + 1) * 0.5
    truth = np.c_[np.sin(t), np.cos(t)]
    rng = np.random.default_rng(0)

    def trace(sd):
        means = truth[1:] + rng.normal(scale=0.05, size=(steps, 2))
        return {"means": means.tolist(), "covs": [np.diag([v**2, v**2]).tolist() for v in sd],
                "seconds": [0.0] * steps, "extras": [{}] * steps, "failure": None, "failed_at": None}

    return {"trial": 0, "truth": truth.tolist(), "measurements": (truth[1:] + 0.1).tolist(),
            "filters": {"gsf": trace(np.r_[1.5, np.full(steps - 1, 0.05)]), "ukf": trace(np.full(steps, 0.05))}}


@pytest.mark.parametrize("component", [0, 1])
def test_fig2_fig3_show_every_band_whole_from_the_first_step(tmp_path, kept, component):
    rec = _record_with_a_wide_first_band()
    cfg = DuffingConfig(steps=20, filters=("gsf", "ukf"))
    report.figure_estimates(rec, cfg, component, tmp_path / "f.png")
    for ax, name in zip(kept[0].axes, rec["filters"]):
        means = np.asarray(rec["filters"][name]["means"])[:, component]
        sd3 = 3 * np.sqrt(np.asarray(rec["filters"][name]["covs"])[:, component, component])
        lo, hi = ax.get_ylim()
        assert lo <= (means - sd3).min() and (means + sd3).max() <= hi, name  # t = dt included


def test_error_bands_with_few_trials_draw_each_trial_and_say_so(tmp_path, kept, records):
    report.figure_error_bands(records, CFG, tmp_path / "f.png")
    fig = kept[0]
    labels = [t.get_text() for t in fig.legends[0].get_texts()]
    assert labels[0] == f"each trial's error (2 trials; a 5-95% band needs {report.BAND_MIN_TRIALS})"
    ax = fig.axes[0]
    err = np.asarray(records[1]["filters"]["gsf"]["means"])[:, 0] - np.asarray(records[1]["truth"])[1:, 0]
    assert any(np.allclose(ln.get_ydata(), err) for ln in ax.lines)  # trial 1's own error is a line


def test_nees_panels_say_their_rule(tmp_path, kept, records):
    report.figure_nees(records, CFG, tmp_path / "f.png")
    lo, hi = report.nees_band(len(records))
    title = kept[0].axes[0].get_title(loc="left")
    assert title == (f"filters whose ANEES stays below {report.OFF_SCALE:g}x the band's top "
                     f"({report.OFF_SCALE * hi:.3g}; linear y-axis)")


def test_robust_figure_legend_sits_below_the_axes_and_names_c_delta_apart_from_c(tmp_path, kept):
    from wasserstein_est.experiments.robust import report as rreport
    from wasserstein_est.experiments.robust.experiment import RobustConfig, summarize, trial

    cfg = RobustConfig(T=30, rhos=(0.1,), cs=(1e-4,), settings=("large_tv",))
    rreport.figure_setting(summarize([trial(cfg, 0)]), "large_tv", tmp_path / "f.png")
    fig = kept[0]
    ax = fig.axes[0]
    fig.canvas.draw()
    legend_box = ax.get_legend().get_window_extent()
    assert legend_box.y1 < ax.get_window_extent().y0  # wholly below the axes: no curve under it
    texts = [t.get_text() for t in ax.get_legend().get_texts()]
    assert texts[1] == "KL filter, tolerance c = 0.0001" and texts[2].startswith("Wasserstein filter, radius")
    assert "perturbation $c_\\Delta$ = 0.99" in ax.get_title()
