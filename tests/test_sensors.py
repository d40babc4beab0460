"""The ready sensors against Stone Soup's models: function values, Jacobians, a track across +-180 degrees;
and the warning when a sensor without ``angles`` sees a bearing wrap."""

import warnings

import numpy as np
import pytest

import wasserstein_est as we

ss_nl = pytest.importorskip("stonesoup.models.measurement.nonlinear")
from stonesoup.functions import jacobian as ss_jacobian  # noqa: E402
from stonesoup.types.angle import Bearing, Elevation  # noqa: E402
from stonesoup.types.array import StateVector  # noqa: E402
from stonesoup.types.state import State  # noqa: E402

RNG = np.random.default_rng(21)
#: Points of a 6-D state (x, vx, y, vy, z, vz) away from the sensor and from the bearing's branch cut.
STATES = np.column_stack([RNG.uniform(-40, 40, 12), RNG.normal(size=12), RNG.uniform(5, 40, 12) * RNG.choice([-1, 1], 12),
                          RNG.normal(size=12), RNG.uniform(-20, 20, 12), RNG.normal(size=12)])
SENSOR3 = (3.0, -2.0, 1.5)


def cases():
    """(our model, Stone Soup's model, closed-form Jacobian) triples on the 6-D state."""
    R2, R1, R3 = np.diag([1e-4, 0.25]), np.array([[1e-4]]), np.diag([1e-4, 2e-4, 0.25])
    off2, off3 = np.array([[SENSOR3[0]], [SENSOR3[1]]]), np.array([[v] for v in SENSOR3])

    def deltas(x, k):
        d = np.array([x[0] - SENSOR3[0], x[2] - SENSOR3[1], x[4] - SENSOR3[2]])[:k]
        return d

    def jac_bearing(x, k):  # d phi / d state
        dx, dy = deltas(x, 2)
        J = np.zeros(6)
        J[0], J[2] = -dy / (dx**2 + dy**2), dx / (dx**2 + dy**2)
        return J

    def jac_range(x, k):
        d = deltas(x, k)
        J = np.zeros(6)
        J[[0, 2, 4][:k]] = d / np.linalg.norm(d)
        return J

    def jac_elevation(x):
        dx, dy, dz = deltas(x, 3)
        h2 = dx**2 + dy**2
        r2 = h2 + dz**2
        J = np.zeros(6)
        J[0], J[2] = -dx * dz / (r2 * np.sqrt(h2)), -dy * dz / (r2 * np.sqrt(h2))
        J[4] = np.sqrt(h2) / r2
        return J

    return {
        "bearing_range_2d": (
            we.BearingRange2D(R2, 6, mapping=(0, 2), sensor_position=SENSOR3[:2]),
            ss_nl.CartesianToBearingRange(6, (0, 2), R2, translation_offset=off2),
            lambda x: np.vstack([jac_bearing(x, 2), jac_range(x, 2)])),
        "bearing_range_3d": (
            we.BearingRange3D(R3, 6, mapping=(0, 2, 4), sensor_position=SENSOR3),
            ss_nl.CartesianToElevationBearingRange(6, (0, 2, 4), R3, translation_offset=off3),
            lambda x: np.vstack([jac_elevation(x), jac_bearing(x, 3), jac_range(x, 3)])),
        "bearing_only_2d": (
            we.BearingOnly2D(R1, 6, mapping=(0, 2), sensor_position=SENSOR3[:2]),
            ss_nl.Cartesian2DToBearing(6, (0, 2), R1, translation_offset=off2),
            lambda x: jac_bearing(x, 2)[None]),
        "bearing_only_3d": (
            we.BearingOnly3D(R3[:2, :2], 6, mapping=(0, 2, 4), sensor_position=SENSOR3),
            ss_nl.CartesianToElevationBearing(6, (0, 2, 4), R3[:2, :2], translation_offset=off3),
            lambda x: np.vstack([jac_elevation(x), jac_bearing(x, 3)])),
        "range_only_2d": (
            we.RangeOnly(R1, 6, mapping=(0, 2), sensor_position=SENSOR3[:2]),
            ss_nl.CartesianToBearingRange(6, (0, 2), np.diag([1e-4, 1e-4]), translation_offset=off2),
            lambda x: jac_range(x, 2)[None]),
        "range_only_3d": (
            we.RangeOnly(R1, 6, mapping=(0, 2, 4), sensor_position=SENSOR3),
            ss_nl.CartesianToElevationBearingRange(6, (0, 2, 4), R3, translation_offset=off3),
            lambda x: jac_range(x, 3)[None]),
    }


CASES = cases()
#: Which of Stone Soup's outputs each of our models returns (range-only: the range of a bearing-range model).
SS_ROWS = {"range_only_2d": [1], "range_only_3d": [2]}


@pytest.mark.parametrize("name", sorted(CASES))
def test_function_values_equal_stone_soups(name):
    ours, theirs, _ = CASES[name]
    rows = SS_ROWS.get(name, slice(None))
    got = ours.g(STATES)
    for x, g in zip(STATES, got):
        want = np.asarray(theirs.function(State(StateVector(x))), dtype=float).ravel()[rows]
        np.testing.assert_allclose(g, want, rtol=1e-13, atol=1e-13)  # both are atan2/hypot of the same numbers


@pytest.mark.parametrize("name", sorted(CASES))
def test_jacobians_equal_the_closed_form_and_stone_soups_finite_differences(name):
    ours, theirs, closed = CASES[name]
    rows = SS_ROWS.get(name, slice(None))
    _, J = ours.evaluate(STATES)
    for x, Jx in zip(STATES, J):
        np.testing.assert_allclose(Jx, closed(x), rtol=1e-12, atol=1e-15)  # CasADi's AD is exact
        # Stone Soup differentiates numerically (stonesoup.functions.jacobian, forward differences)
        Jss = np.asarray(ss_jacobian(theirs.function, State(StateVector(x))), dtype=float)[rows]
        np.testing.assert_allclose(Jx, Jss, rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("name, angles", [("bearing_range_2d", (0,)), ("bearing_range_3d", (0, 1)),
                                          ("bearing_only_2d", (0,)), ("bearing_only_3d", (0, 1)),
                                          ("range_only_2d", ()), ("range_only_3d", ())])
def test_angle_outputs_are_declared(name, angles):
    ours = CASES[name][0]
    assert ours.angles == angles
    assert ours.mapping == ((0, 2) if name.endswith("2d") else (0, 2, 4))


# ------------------------------------------------------------------------- a track across +-180 degrees


def _cv(dim: int, dt: float = 1.0, q: float = 0.05):
    """Stone Soup's constant-velocity model in ``dim`` axes and the same (F, Q) for run_filter."""
    from stonesoup.models.transition.linear import CombinedLinearGaussianTransitionModel, ConstantVelocity

    model = CombinedLinearGaussianTransitionModel([ConstantVelocity(q) for _ in range(dim)])
    F = np.asarray(model.matrix(time_interval=_td(dt)), dtype=float)
    Q = np.asarray(model.covar(time_interval=_td(dt)), dtype=float)
    return model, F, Q


def _td(dt):
    from datetime import timedelta

    return timedelta(seconds=dt)


def _crossing_track(dim: int, steps: int = 25):
    """A target passing behind the sensor (x < 0): its bearing crosses +-180 degrees mid-track."""
    x0 = np.array([-60.0, 0.3, 24.0, -2.0] + ([5.0, 0.1] if dim == 3 else []))
    _, F, _ = _cv(dim)
    xs = [x0]
    for _ in range(steps - 1):
        xs.append(F @ xs[-1])
    return np.array(xs)


def _measure(meas, truth, rng):
    y = meas.g(truth) + rng.multivariate_normal(np.zeros(meas.dim_meas), meas.R, size=len(truth))
    for j in meas.angles:  # as a sensor reports them
        y[:, j] = (y[:, j] + np.pi) % (2 * np.pi) - np.pi
    return y


def _stone_soup_ekf(ss_model, transition, prior_mean, prior_cov, ys, angles):
    from datetime import datetime

    from stonesoup.predictor.kalman import KalmanPredictor
    from stonesoup.types.detection import Detection
    from stonesoup.types.hypothesis import SingleHypothesis
    from stonesoup.types.state import GaussianState
    from stonesoup.updater.kalman import ExtendedKalmanUpdater

    t0 = datetime(2026, 1, 1)
    predictor, updater = KalmanPredictor(transition), ExtendedKalmanUpdater(ss_model)
    state = GaussianState(StateVector(prior_mean), prior_cov, timestamp=t0)
    means = []
    for k, y in enumerate(ys):
        t = t0 + _td(k + 1)
        kinds = {0: Elevation if len(y) == 3 and 0 in angles else Bearing, 1: Bearing}
        z = StateVector([kinds[j](v) if j in angles else v for j, v in enumerate(y)])
        pred = predictor.predict(state, timestamp=t)
        state = updater.update(SingleHypothesis(pred, Detection(z, timestamp=t, measurement_model=ss_model)))
        means.append(np.asarray(state.state_vector, dtype=float).ravel())
    return np.array(means)


@pytest.mark.parametrize("dim", [2, 3])
def test_an_ekf_track_across_180_degrees_equals_stone_soups(dim):
    name = "bearing_range_2d" if dim == 2 else "bearing_range_3d"
    ours, theirs, _ = CASES[name]
    ours = type(ours)(ours.R, 2 * dim, mapping=tuple(range(0, 2 * dim, 2)))  # the sensor at the origin
    theirs = type(theirs)(2 * dim, tuple(range(0, 2 * dim, 2)), ours.R)
    transition, F, Q = _cv(dim)
    truth = _crossing_track(dim)
    bearing = np.arctan2(truth[:, 2], truth[:, 0])
    assert bearing.max() > 3.0 and bearing.min() < -3.0  # it does cross +-180 degrees
    ys = _measure(ours, truth, np.random.default_rng(7))
    m0, P0 = truth[0] + np.r_[[1.0, 0.1] * dim], np.diag([4.0, 0.25] * dim)
    with warnings.catch_warnings():
        warnings.simplefilter("error", we.AngleWarning)  # a sensor with angles never warns
        run = we.run_filter(we.Gaussian(m0, P0), we.LinearDynamics(F, Q), ours, ys, update="kalman",
                            linearization="first-order")
    want = _stone_soup_ekf(theirs, transition, m0, P0, ys, ours.angles)
    # Stone Soup's EKF differentiates by forward differences (relative error ~1e-7): the tracks agree to that
    np.testing.assert_allclose(run.means, want, rtol=0, atol=1e-4)
    rmse = np.sqrt(np.mean(np.sum((run.means[:, 0::2] - truth[:, 0::2]) ** 2, axis=1)))
    assert rmse < 1.5, rmse  # range noise 0.5, bearing noise 0.01 rad at ~60 m: about 1 m per axis at worst


def test_the_unscented_update_follows_the_crossing_too():
    ours = we.BearingRange2D(np.diag([1e-4, 0.25]), 4, mapping=(0, 2))
    _, F, Q = _cv(2)
    truth = _crossing_track(2)
    ys = _measure(ours, truth, np.random.default_rng(8))
    run = we.run_filter(we.Gaussian(truth[0] + [1.0, 0.1, 1.0, 0.1], np.diag([4.0, 0.25] * 2)),
                        we.LinearDynamics(F, Q), ours, ys)
    rmse = np.sqrt(np.mean(np.sum((run.means[:, 0::2] - truth[:, 0::2]) ** 2, axis=1)))
    assert rmse < 1.5, rmse


def test_a_sensor_without_angles_warns_once_at_the_crossing_and_loses_the_track():
    ready = we.BearingRange2D(np.diag([1e-4, 0.25]), 4, mapping=(0, 2))
    plain = we.NonlinearMeasurement(lambda x: np.array([np.arctan2(x[2], x[0]), np.sqrt(x[0] ** 2 + x[2] ** 2)]),
                                    ready.R, 4)
    _, F, Q = _cv(2)
    truth = _crossing_track(2)
    ys = _measure(ready, truth, np.random.default_rng(9))
    cut = int(np.flatnonzero(np.diff(np.sign(ys[:, 0])) != 0)[0])  # ys[cut] and ys[cut + 1] straddle +-180
    prior = we.Gaussian(truth[0] + [1.0, 0.1, 1.0, 0.1], np.diag([4.0, 0.25] * 2))
    with pytest.warns(we.AngleWarning, match=rf"ys\[({cut}|{cut + 1})\]: output 0 of the sensor differs from its prediction "
                                              r"by -?6\.\d+.*angles=\[0\]") as caught:
        bad = we.run_filter(prior, we.LinearDynamics(F, Q), plain, ys, linearization="first-order")
    assert sum(issubclass(w.category, we.AngleWarning) for w in caught) == 1  # once per run
    good = we.run_filter(prior, we.LinearDynamics(F, Q), ready, ys, linearization="first-order")
    err = [np.sqrt(np.mean(np.sum((r.means[:, 0::2] - truth[:, 0::2]) ** 2, axis=1))) for r in (bad, good)]
    assert err[0] > 10 * err[1], err  # the forgotten angle is what the warning is about


def test_a_range_sensor_with_large_innovations_does_not_warn():
    """Range innovations above pi that wrapping would not explain (metres, not turns) are no angle."""
    meas = we.NonlinearMeasurement(lambda x: np.sqrt(x[0] ** 2 + x[1] ** 2), [[25.0]], 2)
    ys = np.array([[100.0], [110.0], [95.0]])
    with warnings.catch_warnings():
        warnings.simplefilter("error", we.AngleWarning)
        we.run_filter(we.Gaussian([60.0, 60.0], 100 * np.eye(2)), we.LinearDynamics(np.eye(2), np.eye(2)), meas, ys)


@pytest.mark.parametrize("build, message", [
    (lambda: we.BearingRange2D(np.eye(2), 4, mapping=(0, 4)), r"BearingRange2D: mapping must be 2 distinct indices"),
    (lambda: we.BearingRange3D(np.eye(3), 4, mapping=(0, 1)), r"BearingRange3D: mapping must be 3 distinct indices"),
    (lambda: we.RangeOnly([[1.0]], 4, mapping=(1, 1)), r"RangeOnly: mapping must be 2 or 3 distinct indices"),
    (lambda: we.BearingOnly2D([[1.0]], 2, sensor_position=(0.0, np.nan)), r"sensor_position must be 2 finite numbers"),
    (lambda: we.BearingRange2D(np.eye(3), 2), r"R must have shape \(2, 2\)"),
])
def test_bad_sensor_arguments_are_named(build, message):
    with pytest.raises(ValueError, match=message):
        build()


def test_at_the_sensor_position_the_model_refuses_to_linearize():
    meas = we.BearingRange2D(np.eye(2), 2, sensor_position=(1.0, 2.0))
    with pytest.raises(ValueError, match="not finite"):
        meas.evaluate([[1.0, 2.0]])


def test_the_gaussian_sum_filter_follows_the_crossing_with_a_ready_sensor():
    ours = we.BearingRange2D(np.diag([1e-4, 0.25]), 4, mapping=(0, 2))
    _, F, Q = _cv(2)
    truth = _crossing_track(2)
    ys = _measure(ours, truth, np.random.default_rng(10))
    m = truth[0] + [1.0, 0.1, 1.0, 0.1]
    prior = we.GaussianMixture([0.5, 0.5], [m + [2.0, 0, 0, 0], m - [2.0, 0, 0, 0]], np.stack([np.diag([4.0, 0.25] * 2)] * 2))
    with warnings.catch_warnings():
        warnings.simplefilter("error", we.AngleWarning)
        run = we.run_filter(prior, we.LinearDynamics(F, Q), ours, ys, update="gsf")
    rmse = np.sqrt(np.mean(np.sum((run.means[:, 0::2] - truth[:, 0::2]) ** 2, axis=1)))
    assert rmse < 1.5, rmse
