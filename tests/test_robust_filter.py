"""run_filter with the robust updates reproduces the experiment's own filters step by step.

The experiment's filters (experiments/robust/experiment.py: ``run_wkf``, ``run_kl``) are written
out by hand (their own prediction and the authors' predictor convention); ``run_filter`` composes
:func:`~wasserstein_est.filtering.prediction.predict` with the registered update.  Same system, same seed.
"""

import numpy as np
import pytest

import wasserstein_est as we
from wasserstein_est.experiments.robust.experiment import (
    A_NOMINAL, C_NOMINAL, Q_NOMINAL, R_NOMINAL, run_kf, run_kl, run_wkf, simulate,
)
from wasserstein_est.filtering.loop import UPDATES

T = 40


@pytest.fixture(scope="module")
def data():
    xs, ys, y0 = simulate(np.random.default_rng(7), T, 0.99, True)
    return ys, y0


def _model():
    return (we.Gaussian(np.zeros(2), np.eye(2)), we.LinearDynamics(A_NOMINAL, Q_NOMINAL),
            we.LinearMeasurement(C_NOMINAL, R_NOMINAL))


def test_robust_updates_are_registered():
    from wasserstein_est.updates.robust.update import kl_robust_update, wdr_update

    assert UPDATES["wdr"] is wdr_update and UPDATES["kl_robust"] is kl_robust_update


@pytest.mark.parametrize("rho", [0.1, 0.2])
def test_run_filter_wdr_equals_experiment_wkf(data, rho):
    ys, _ = data
    belief, dyn, meas = _model()
    # run_filter warm-starts each solve from the previous gain, run_wkf does not: different paths to the
    # same certified tolerance, so the means agree to the gains' accuracy ~ sqrt(tol) (measured 4e-7 at 1e-13)
    run = we.run_filter(belief, dyn, meas, ys, update="wdr", rho=rho, tol=1e-13)
    ref, meta = run_wkf(ys, rho, 1e-13)
    assert meta["statuses"] == {"optimal": T} and set(run.statuses) == {"optimal"}
    np.testing.assert_allclose(run.means, ref, rtol=0, atol=5e-6)
    assert max(r.extras["gap"] / r.extras["objective"] for r in run.results) <= 1e-13
    # the robust filter is not the Kalman filter on this trajectory (the test could tell them apart)
    assert np.max(np.abs(run.means - run_kf(ys))) > 1e-2


def test_run_filter_wdr_rho_zero_is_the_kalman_filter(data):
    ys, _ = data
    belief, dyn, meas = _model()
    run = we.run_filter(belief, dyn, meas, ys, update="wdr", rho=0.0)
    kal = we.run_filter(belief, dyn, meas, ys, update="kalman")
    np.testing.assert_allclose(run.means, kal.means, rtol=0, atol=1e-12)
    np.testing.assert_allclose(run.covs, kal.covs, rtol=0, atol=1e-12)
    np.testing.assert_allclose(run.log_likelihood, kal.log_likelihood, rtol=1e-12)


@pytest.mark.parametrize("c", [1e-4, 2e-3])
def test_run_filter_kl_robust_equals_experiment_kl(data, c):
    """The experiment's KL filter is rkalman.m's one-step predictor (its estimate of x_t uses y_0 .. y_t-1).

    In filter-loop terms: a plain Kalman update of N(0, I) with y_0 (rkalman.m does not inflate V_0 = I),
    then run_filter over y_1 .. y_T with predict-then-"kl_robust" update.  Its priors' means are the
    experiment's predictions, its posteriors' means the experiment's filtered estimates.
    """
    ys, y0 = data
    belief, dyn, meas = _model()
    start = we.kalman_update(belief, meas, y0)
    run = we.run_filter(start, dyn, meas, ys, update="kl_robust", c=c)
    pred, filt = run_kl(ys, y0, c)
    np.testing.assert_allclose(np.stack([p.mean for p in run.priors]), pred, rtol=0, atol=1e-12)
    np.testing.assert_allclose(run.means, filt, rtol=0, atol=1e-12)
    # the inflation is active: c = 0 (the Kalman filter) differs
    kal = we.run_filter(start, dyn, meas, ys, update="kalman")
    assert np.max(np.abs(run.means - kal.means)) > 1e-3


def test_run_filter_robust_bad_parameters_name_them(data):
    ys, _ = data
    belief, dyn, meas = _model()
    with pytest.raises(ValueError, match=r"rho must be a finite non-negative number"):
        we.run_filter(belief, dyn, meas, ys, update="wdr", rho=-1.0)
    with pytest.raises(ValueError, match=r"c must be a finite non-negative number"):
        we.run_filter(belief, dyn, meas, ys, update="kl_robust", c=float("nan"))
    with pytest.raises(ValueError, match=r"update='wdr' needs rho: pass rho=\.\.\. to run_filter"):
        we.run_filter(belief, dyn, meas, ys, update="wdr")


def test_the_docstring_examples_run():
    import doctest

    from wasserstein_est.suite import robust as problems
    from wasserstein_est.updates.robust import frank_wolfe, update

    for mod in (frank_wolfe, update, problems):
        failed, _ = doctest.testmod(mod, raise_on_error=False, verbose=False)
        assert failed == 0, mod.__name__
    assert "Examples" in frank_wolfe.wdr_frank_wolfe.__doc__ and "Examples" in update.wdr_update.__doc__
