"""Angular measurements: a bearing-range sensor across the +-180 degree wrap.

Reference: Stone Soup's ``UnscentedKalmanUpdater`` / ``ExtendedKalmanUpdater`` with
``CartesianToBearingRange`` (its ``Bearing`` type wraps differences and takes circular means of
the sigma points).  Stone Soup's sigma points are FilterPy's (``gauss2sigma``: Cholesky, the same
weights); its UKF defaults are alpha = 0.5, beta = 2, kappa = 3 - n, which we pass explicitly.
Tolerances: 1e-9 m on positions of ~1000 m and 1e-9 relative on covariances (the two sides
evaluate the same formulas in a different order; the agreement reached is ~1e-12 m).
"""

import datetime

import numpy as np
import pytest
from scipy.stats import multivariate_normal
from stonesoup.models.measurement.nonlinear import CartesianToBearingRange
from stonesoup.types.angle import Bearing
from stonesoup.types.array import CovarianceMatrix, StateVector
from stonesoup.types.detection import Detection
from stonesoup.types.hypothesis import SingleHypothesis
from stonesoup.types.prediction import GaussianStatePrediction
from stonesoup.updater.kalman import ExtendedKalmanUpdater, UnscentedKalmanUpdater

import wasserstein_est as we
from wasserstein_est.models.nonlinear import NonlinearMeasurement

T0 = datetime.datetime(2024, 1, 1)
R = np.diag([np.radians(0.5) ** 2, 5.0**2])  # 0.5 degree bearing, 5 m range


def bearing_range(x):
    """State (x, vx, y, vy) -> (bearing atan2(y, x), range)."""
    return np.array([np.arctan2(x[2], x[0]), np.sqrt(x[0] ** 2 + x[2] ** 2)])


class AnalyticBearingRange(CartesianToBearingRange):
    """Stone Soup's model with the analytic Jacobian (its default is a finite difference)."""

    def jacobian(self, state, **kwargs):
        px, py = float(state.state_vector[0, 0]), float(state.state_vector[2, 0])
        r2 = px**2 + py**2
        r = np.sqrt(r2)
        return np.array([[-py / r2, 0.0, px / r2, 0.0], [px / r, 0.0, py / r, 0.0]])


# (prior y, prior sd of y, measured bearing): the measurement across the wrap from a prior whose
# sigma points are all on the other side; and sigma points straddling the wrap
SCENARIOS = {"measurement-across": (-30.0, 10.0, np.pi - 0.02), "sigma-points-across": (-20.0, 40.0, np.pi - 0.03)}
#: (alpha, beta, kappa) for n = 4: Stone Soup's UKF default (kappa = 3 - n) and the package default
PARAMS = {"stonesoup-default": (0.5, 2.0, -1.0), "package-default": (1.0, 2.0, 0.0)}


def _prior(y0, sy):
    P = np.diag([30.0**2, 4.0, sy**2, 4.0])
    P[0, 2] = P[2, 0] = 0.3 * 30.0 * sy
    return we.Gaussian([-1000.0, 5.0, y0, -2.0], P)


def _stonesoup(prior, y, updater):
    pred = GaussianStatePrediction(StateVector(prior.mean), CovarianceMatrix(prior.cov), timestamp=T0)
    det = Detection(StateVector([Bearing(y[0]), y[1]]), measurement_model=updater.measurement_model, timestamp=T0)
    hyp = SingleHypothesis(pred, det)
    post = updater.update(hyp)
    mp = updater.predict_measurement(pred)
    return (np.asarray(post.state_vector, dtype=float).ravel(), np.asarray(post.covar, dtype=float),
            np.asarray(mp.state_vector, dtype=float).ravel(), np.asarray(mp.covar, dtype=float))


@pytest.mark.parametrize("params", PARAMS.values(), ids=PARAMS.keys())
@pytest.mark.parametrize("scenario", SCENARIOS.values(), ids=SCENARIOS.keys())
def test_unscented_update_across_the_wrap_equals_stonesoup(scenario, params):
    y0, sy, bearing = scenario
    alpha, beta, kappa = params
    prior, y = _prior(y0, sy), np.array([bearing, 1001.0])
    model = CartesianToBearingRange(ndim_state=4, mapping=(0, 2), noise_covar=R)
    mean_ref, cov_ref, _, S_ref = _stonesoup(prior, y, UnscentedKalmanUpdater(
        measurement_model=model, alpha=alpha, beta=beta, kappa=kappa))
    meas = NonlinearMeasurement(bearing_range, R, 4, angles=[0])
    up = {"alpha": alpha, "beta": beta, "kappa": kappa}
    step = we.kalman_step(prior, meas, y, linearization="unscented", unscented_params=up)
    np.testing.assert_allclose(step.posterior.mean, mean_ref, rtol=0, atol=1e-9)
    np.testing.assert_allclose(step.posterior.cov, cov_ref, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(step.innovation_cov, S_ref, rtol=1e-9, atol=1e-15)
    # without the angle flag the same update is far off (the innovation or the sigma-point mean
    # is taken across the wrap): the test above would fail
    plain = we.kalman_update(prior, NonlinearMeasurement(bearing_range, R, 4), y, unscented_params=up)
    assert np.hypot(*(plain.mean - mean_ref)[[0, 2]]) > 10.0


def test_measurement_across_the_wrap_without_the_fix_is_kilometres_off():
    y0, sy, bearing = SCENARIOS["measurement-across"]
    prior, y = _prior(y0, sy), np.array([bearing, 1001.0])
    plain = we.kalman_update(prior, NonlinearMeasurement(bearing_range, R, 4), y)
    fixed = we.kalman_update(prior, NonlinearMeasurement(bearing_range, R, 4, angles=[0]), y)
    assert np.hypot(*(plain.mean - fixed.mean)[[0, 2]]) > 1000.0


@pytest.mark.parametrize("scenario", SCENARIOS.values(), ids=SCENARIOS.keys())
def test_first_order_update_across_the_wrap_equals_stonesoup_ekf(scenario):
    y0, sy, bearing = scenario
    prior, y = _prior(y0, sy), np.array([bearing, 1001.0])
    model = AnalyticBearingRange(ndim_state=4, mapping=(0, 2), noise_covar=R)
    mean_ref, cov_ref, _, _ = _stonesoup(prior, y, ExtendedKalmanUpdater(measurement_model=model))
    post = we.kalman_update(prior, NonlinearMeasurement(bearing_range, R, 4, angles=[0]), y,
                            linearization="first-order")
    np.testing.assert_allclose(post.mean, mean_ref, rtol=0, atol=1e-9)
    np.testing.assert_allclose(post.cov, cov_ref, rtol=1e-9, atol=1e-9)


def test_gsf_weights_use_wrapped_likelihoods():
    # two components on either side of the wrap; the weights are lambda_i N(wrap(y - ybar_i); 0, S_i)
    # with Stone Soup's predicted measurement (ybar_i, S_i) per component
    comps = [_prior(-25.0, 10.0), _prior(25.0, 10.0)]
    lam = np.array([0.4, 0.6])
    mix = we.GaussianMixture(lam, np.stack([c.mean for c in comps]), np.stack([c.cov for c in comps]))
    y = np.array([np.pi - 0.002, 1001.0])
    alpha, beta, kappa = PARAMS["stonesoup-default"]
    up = {"alpha": alpha, "beta": beta, "kappa": kappa}
    post = we.gsf_update(mix, NonlinearMeasurement(bearing_range, R, 4, angles=[0]), y, unscented_params=up)
    model = CartesianToBearingRange(ndim_state=4, mapping=(0, 2), noise_covar=R)
    upd = UnscentedKalmanUpdater(measurement_model=model, alpha=alpha, beta=beta, kappa=kappa)
    logw = []
    for i, c in enumerate(comps):
        mean_ref, cov_ref, ybar, S = _stonesoup(c, y, upd)
        np.testing.assert_allclose(post.means[i], mean_ref, rtol=0, atol=1e-9)
        np.testing.assert_allclose(post.covs[i], cov_ref, rtol=1e-9, atol=1e-9)
        nu = y - ybar
        nu[0] = (nu[0] + np.pi) % (2 * np.pi) - np.pi
        logw.append(np.log(lam[i]) + multivariate_normal(np.zeros(2), S).logpdf(nu))
    logw = np.array(logw)
    np.testing.assert_allclose(post.weights, np.exp(logw - np.logaddexp.reduce(logw)), rtol=1e-9)
    # the measurement lies between the two: both keep a real share; unwrapped, the component whose
    # bearings are near -pi sees a 2 pi innovation and is dropped
    assert post.weights.min() > 0.05
    plain = we.gsf_update(mix, NonlinearMeasurement(bearing_range, R, 4), y, unscented_params=up)
    assert plain.weights[0] < 1e-100


def _rotate(prior, phi):
    c, s = np.cos(phi), np.sin(phi)
    T = np.array([[c, 0, -s, 0], [0, c, 0, -s], [s, 0, c, 0], [0, s, 0, c]])  # rotates (x, y) and (vx, vy)
    return T, we.Gaussian(T @ prior.mean, T @ prior.cov @ T.T)


@pytest.mark.parametrize("kind", ["angles", "residual"])
def test_update_is_rotation_equivariant(kind):
    # Rotating the scene by 180 degrees moves the target to bearing ~0, away from the wrap, where
    # no wrapping is needed; the wrapped update of the original scene must be the rotated-back plain
    # update (residual=: its chart mean about the central sigma point equals the plain weighted mean).
    y0, sy, bearing = SCENARIOS["sigma-points-across"]
    prior, y = _prior(y0, sy), np.array([bearing, 1001.0])
    T, rotated = _rotate(prior, np.pi)
    y_rot = np.array([bearing + np.pi - 2 * np.pi, 1001.0])

    def wrap_residual(a, b):
        d = np.asarray(a, dtype=float) - np.asarray(b, dtype=float)
        d[..., 0] = (d[..., 0] + np.pi) % (2 * np.pi) - np.pi
        return d

    kw = {"angles": [0]} if kind == "angles" else {"residual": wrap_residual}
    wrapped = we.kalman_update(prior, NonlinearMeasurement(bearing_range, R, 4, **kw), y)
    ref = we.kalman_update(rotated, NonlinearMeasurement(bearing_range, R, 4, **kw), y_rot)
    np.testing.assert_allclose(T @ wrapped.mean, ref.mean, rtol=0, atol=1e-8)
    np.testing.assert_allclose(T @ wrapped.cov @ T.T, ref.cov, rtol=1e-8, atol=1e-8)
    if kind == "residual":  # away from the wrap the residual's chart mean is the plain weighted mean
        plain = we.kalman_update(rotated, NonlinearMeasurement(bearing_range, R, 4), y_rot)
        np.testing.assert_allclose(ref.mean, plain.mean, rtol=0, atol=1e-8)


def test_batch_and_mixture_noise_updates_wrap_too():
    prior, y = _prior(-30.0, 10.0), np.array([np.pi - 0.02, 1001.0])
    meas = NonlinearMeasurement(bearing_range, R, 4, angles=[0])
    single = we.kalman_update(prior, meas, y)
    batch = we.kalman_update_batch(prior, meas, np.stack([y, y + [2 * np.pi, 0.0]]))
    for b in batch:  # a bearing given as pi - 0.02 or 3 pi - 0.02 is the same measurement
        np.testing.assert_allclose(b.mean, single.mean, rtol=0, atol=1e-9)
    mix = we.GaussianMixture([1.0], prior.mean[None], prior.cov[None])
    noiseless = NonlinearMeasurement(bearing_range, np.zeros((2, 2)), 4, angles=[0])
    noise = we.GaussianMixture([1.0], np.zeros((1, 2)), R[None])
    st = we.mixture_noise_update(mix, noiseless, noise, y)
    np.testing.assert_allclose(st.posterior.means[0], single.mean, rtol=0, atol=1e-9)


def test_angle_and_residual_validation():
    with pytest.raises(ValueError, match=r"angles must be distinct integer indices of g's outputs, in 0\.\.1"):
        NonlinearMeasurement(bearing_range, R, 4, angles=[2])
    with pytest.raises(ValueError, match="angles must be distinct integer indices"):
        NonlinearMeasurement(bearing_range, R, 4, angles=[0, 0])
    with pytest.raises(ValueError, match="angles must be distinct integer indices"):
        NonlinearMeasurement(bearing_range, R, 4, angles=[0.5])
    with pytest.raises(ValueError, match="pass either angles= or residual=, not both"):
        NonlinearMeasurement(bearing_range, R, 4, angles=[0], residual=np.subtract)
    with pytest.raises(ValueError, match="residual must be a callable residual"):
        NonlinearMeasurement(bearing_range, R, 4, residual="wrap")
    bad = NonlinearMeasurement(bearing_range, R, 4, residual=lambda a, b: 0.0)
    with pytest.raises(ValueError, match=r"residual\(a, b\) must return an array of shape"):
        we.kalman_update(_prior(0.0, 10.0), bad, [0.0, 1000.0])


def test_repr():
    meas = NonlinearMeasurement(bearing_range, R, 4, angles=[0])
    text = repr(meas)
    assert text.startswith("NonlinearMeasurement(g=bearing_range, dim_state=4, dim_meas=2, R=[[")
    assert text.endswith("jacobian=casadi, angles=[0])")
    assert repr(NonlinearMeasurement(bearing_range, R, 4, residual=np.subtract)).endswith("residual=subtract)")


def test_unscented_transform_with_angle_mean_and_residual_equals_filterpy():
    # FilterPy's unscented_transform takes the same mean_fn(sigmas, Wm) and residual_fn(a, b) hooks
    from filterpy.kalman import MerweScaledSigmaPoints
    from filterpy.kalman import unscented_transform as fp_unscented_transform

    from wasserstein_est.models.unscented import unscented_transform

    meas = NonlinearMeasurement(bearing_range, R, 4, angles=[0])
    prior = _prior(-20.0, 40.0)
    pts = MerweScaledSigmaPoints(4, alpha=0.5, beta=2.0, kappa=-1.0)
    sig = np.array([bearing_range(p) for p in pts.sigma_points(prior.mean, prior.cov)])
    mu_ref, P_ref = fp_unscented_transform(sig, pts.Wm, pts.Wc, mean_fn=meas.weighted_mean, residual_fn=meas.residual)
    mu, P = unscented_transform(lambda X: np.array([bearing_range(p) for p in X]), prior.mean, prior.cov,
                                alpha=0.5, beta=2.0, kappa=-1.0, mean_fn=meas.weighted_mean,
                                residual_fn=meas.residual)
    np.testing.assert_allclose(mu, mu_ref, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(P, P_ref, rtol=1e-12, atol=1e-12)
    assert abs(mu[0]) > 3.0  # the circular mean stays near +-pi (the plain weighted mean here is 1.07)
