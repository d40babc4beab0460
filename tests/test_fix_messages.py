"""Errors that name their fix (issue 21): run_filter's update keywords, the belief type an update takes,
FilterPy's column-vector measurements."""

import numpy as np
import pytest

import wasserstein_est as we

DYN = we.LinearDynamics([[1.0, 0.1], [0.0, 1.0]], 0.01 * np.eye(2))
MEAS = we.LinearMeasurement([[1.0, 0.0]], [[0.25]])
PRIOR = we.Gaussian([0.0, 1.0], np.eye(2))
MIX = we.GaussianMixture([0.5, 0.5], [[0.0, 1.0], [1.0, 0.0]], np.stack([np.eye(2)] * 2))
YS = np.array([[0.1], [0.3], [0.2]])


@pytest.mark.parametrize("update, keyword", [("wdr", "rho"), ("kl_robust", "c")])
def test_a_missing_update_keyword_says_to_pass_it_to_run_filter(update, keyword):
    with pytest.raises(ValueError, match=rf"update='{update}' needs {keyword}: pass {keyword}=\.\.\. to run_filter"):
        we.run_filter(PRIOR, DYN, MEAS, YS, update=update)
    # and with it, the run goes through (the keyword reaches the update)
    run = we.run_filter(PRIOR, DYN, MEAS, YS, update=update, **{keyword: 0.0})
    kalman = we.run_filter(PRIOR, DYN, MEAS, YS)
    np.testing.assert_allclose(run.means, kalman.means, atol=1e-6)  # radius / tolerance 0: the Kalman filter


def test_a_custom_update_with_a_required_keyword_is_named_too():
    def shrink(prior, meas, y, *, factor):
        return we.Gaussian(prior.mean, factor * prior.cov)

    with pytest.raises(ValueError, match=r"update=shrink needs factor: pass factor=\.\.\. to run_filter, .*"
                                         r"\(update keywords given: none\)"):
        we.run_filter(PRIOR, DYN, MEAS, YS, update=shrink)
    run = we.run_filter(PRIOR, DYN, MEAS, YS, update=shrink, factor=0.5)
    # independent: the prediction alone, with the covariance halved after each step
    P = np.eye(2)
    F, Q = DYN.F, DYN.Q
    for _ in range(3):
        P = 0.5 * (F @ P @ F.T + Q)
    np.testing.assert_allclose(run.covs[-1], P, rtol=1e-12)


@pytest.mark.parametrize("belief, update, pattern", [
    (MIX, "kalman", r"update='kalman' takes a Gaussian belief; got a GaussianMixture: pass update='gsf'"),
    (MIX, "wdr", r"update='wdr' takes a Gaussian belief; got a GaussianMixture: pass update='gsf'"),
    (PRIOR, "gsf", r"update='gsf' takes a GaussianMixture belief; got a Gaussian: pass update='kalman'"),
    (PRIOR, "ngsf", r"update='ngsf' takes a GaussianMixture belief; got a Gaussian: pass update='kalman'"),
])
def test_the_wrong_belief_type_names_the_update_that_takes_it(belief, update, pattern):
    with pytest.raises(ValueError, match=pattern):
        we.run_filter(belief, DYN, MEAS, YS, update=update, rho=0.1)


def test_the_function_level_updates_suggest_the_other_family():
    with pytest.raises(ValueError, match=r"prior must be a Gaussian; got GaussianMixture: a mixture prior takes .*gsf_step"):
        we.kalman_step(MIX, MEAS, [0.1])
    with pytest.raises(ValueError, match=r"prior_mixture must be a GaussianMixture; got Gaussian: .*kalman_step"):
        we.gsf_step(PRIOR, MEAS, [0.1])
    # the suggested one-component mixture is the Kalman filter (Theorem 1 and 2 agree for M = 1)
    one = we.GaussianMixture([1.0], [PRIOR.mean], [PRIOR.cov])
    np.testing.assert_allclose(we.gsf_step(one, MEAS, [0.1]).posterior.means[0],
                               we.kalman_step(PRIOR, MEAS, [0.1]).posterior.mean, rtol=1e-12)


def test_column_vector_measurements_run_as_filterpy_runs_them():
    """ys of shape (T, m, 1), FilterPy's list of column vectors, gives FilterPy's batch_filter estimates."""
    from filterpy.kalman import KalmanFilter

    rng = np.random.default_rng(4)
    C = np.array([[1.0, 0.0], [0.5, 1.0]])
    meas = we.LinearMeasurement(C, 0.3 * np.eye(2))
    zs = [rng.standard_normal((2, 1)) for _ in range(12)]  # FilterPy's measurement shape
    kf = KalmanFilter(dim_x=2, dim_z=2)
    kf.x, kf.P, kf.F, kf.Q, kf.H, kf.R = np.array([[0.0], [1.0]]), np.eye(2), DYN.F, DYN.Q, C, 0.3 * np.eye(2)
    means, covs, _, _ = kf.batch_filter(zs)
    for ys in (np.stack(zs), zs):  # the stacked array (T, 2, 1) and the list of (2, 1) columns
        run = we.run_filter(PRIOR, DYN, meas, ys)
        np.testing.assert_allclose(run.means, means[:, :, 0], rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(run.covs, covs, rtol=1e-10, atol=1e-12)
    # the general loop (a mixture prior through the GSF, one component) reads them the same way
    one = we.GaussianMixture([1.0], [PRIOR.mean], [PRIOR.cov])
    run = we.run_filter(one, DYN, meas, np.stack(zs), update="gsf")
    np.testing.assert_allclose(run.means, means[:, :, 0], rtol=1e-9, atol=1e-12)


def test_other_three_dimensional_ys_are_still_refused_with_the_shapes_named():
    with pytest.raises(ValueError, match=r"ys must have shape \(T, m\), \(T, m, 1\) \(column vectors\) or \(T,\) "
                                         r"for scalars; got \(3, 1, 2\)"):
        we.run_filter(PRIOR, DYN, MEAS, np.zeros((3, 1, 2)))
