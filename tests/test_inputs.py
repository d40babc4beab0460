"""Inputs the way FilterPy users write them: columns, scalars, 1-D C and R for a 1-D sensor.

Each accepted form must give exactly (bit for bit) the result of the canonical form, since the
coercion only reshapes; each rejected (ambiguous) form must raise a ValueError whose message says
the fix.  One end-to-end check runs FilterPy's KalmanFilter on the same column-vector inputs.
"""

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter

import wasserstein_est as we
from wasserstein_est.models.nonlinear import NonlinearMeasurement
from wasserstein_est.programs.linear_map import solve_gsf_bound, solve_kalman_w2
from wasserstein_est.programs.ngsf import ngsf_update

P2 = np.array([[2.0, 0.3], [0.3, 1.0]])
COVS = np.stack([P2, np.array([[1.0, -0.2], [-0.2, 0.5]])])
MEANS = np.array([[0.0, 1.0], [1.5, -0.5]])


def _same_gaussian(a, b):
    np.testing.assert_array_equal(a.mean, b.mean)
    np.testing.assert_array_equal(a.cov, b.cov)


def _same_mixture(a, b):
    np.testing.assert_array_equal(a.weights, b.weights)
    np.testing.assert_array_equal(a.means, b.means)
    np.testing.assert_array_equal(a.covs, b.covs)


def _same_meas(a, b):
    np.testing.assert_array_equal(a.C, b.C)
    np.testing.assert_array_equal(a.R, b.R)


# ---- constructors: accepted forms ------------------------------------------------------------


def test_gaussian_accepts_a_column_mean_and_scalars_for_a_1d_state():
    _same_gaussian(we.Gaussian(np.array([[0.0], [1.0]]), P2), we.Gaussian([0.0, 1.0], P2))
    canonical = we.Gaussian([0.5], [[2.0]])
    for mean, cov in [(0.5, 2.0), ([0.5], 2.0), (0.5, [[2.0]]), ([[0.5]], [2.0]), (np.float32(0.5), np.array(2.0))]:
        g = we.Gaussian(mean, cov)
        _same_gaussian(g, canonical)
        assert g.mean.shape == (1,) and g.cov.shape == (1, 1)


def test_mixture_accepts_stacked_column_means():
    _same_mixture(we.GaussianMixture([0.3, 0.7], MEANS[:, :, None], COVS), we.GaussianMixture([0.3, 0.7], MEANS, COVS))


@pytest.mark.parametrize(
    "C, R",
    [([1.0, 0.0], 0.1), ([1.0, 0.0], [[0.1]]), ([1.0, 0.0], [0.1]), ([[1.0, 0.0]], 0.1), ([[1, 0]], 0.1),
     (np.array([1.0, 0.0]), np.float64(0.1))],
)
def test_scalar_sensor_forms(C, R):
    _same_meas(we.LinearMeasurement(C, R), we.LinearMeasurement([[1.0, 0.0]], [[0.1]]))


def test_scalar_state_and_sensor():
    _same_meas(we.LinearMeasurement(2.0, 0.1), we.LinearMeasurement([[2.0]], [[0.1]]))


def test_nonlinear_measurement_scalar_r_forms():
    g = lambda x: np.sqrt(x[0] ** 2 + x[1] ** 2)  # noqa: E731
    for R in (0.1, [0.1], [[0.1]]):
        np.testing.assert_array_equal(NonlinearMeasurement(g, R, 2).R, [[0.1]])


# ---- the updates: a measurement as a column or a scalar --------------------------------------


def _scalar_sensor():
    return we.LinearMeasurement([[1.0, 0.0]], [[0.1]])


def _vector_sensor():
    return we.LinearMeasurement(np.array([[1.0, 0.0], [0.5, 1.0]]), np.diag([0.1, 0.2]))


@pytest.mark.parametrize("form", [0.4, [0.4], [[0.4]], np.array([[0.4]]), np.float64(0.4)], ids=repr)
def test_every_update_accepts_a_scalar_measurement(form):
    prior, mix, meas = we.Gaussian([0.0, 1.0], P2), we.GaussianMixture([0.3, 0.7], MEANS, COVS), _scalar_sensor()
    y = np.array([0.4])
    _same_gaussian(we.kalman_update(prior, meas, form), we.kalman_update(prior, meas, y))
    a, b = we.kalman_step(prior, meas, form), we.kalman_step(prior, meas, y)
    np.testing.assert_array_equal(a.innovation, b.innovation)
    assert a.log_likelihood == b.log_likelihood
    H = we.kalman_gain(prior, meas)
    _same_gaussian(we.gain_update(prior, meas, form, H), we.gain_update(prior, meas, y, H))
    _same_mixture(we.gsf_update(mix, meas, form), we.gsf_update(mix, meas, y))
    assert we.gsf_step(mix, meas, form).log_likelihood == we.gsf_step(mix, meas, y).log_likelihood
    noise = we.GaussianMixture([0.5, 0.5], [[0.0], [0.3]], [[[0.05]], [[0.1]]])
    noiseless = we.LinearMeasurement([[1.0, 0.0]], 0.0)
    _same_mixture(we.mixture_noise_update(mix, noiseless, noise, form).posterior,
                  we.mixture_noise_update(mix, noiseless, noise, y).posterior)


def test_every_update_accepts_a_column_measurement():
    prior, mix, meas = we.Gaussian([0.0, 1.0], P2), we.GaussianMixture([0.3, 0.7], MEANS, COVS), _vector_sensor()
    y, col = np.array([0.4, -0.2]), np.array([[0.4], [-0.2]])
    _same_gaussian(we.kalman_update(prior, meas, col), we.kalman_update(prior, meas, y))
    H = we.kalman_gain(prior, meas)
    _same_gaussian(we.gain_update(prior, meas, col, H), we.gain_update(prior, meas, y, H))
    _same_mixture(we.gsf_update(mix, meas, col), we.gsf_update(mix, meas, y))
    nl = NonlinearMeasurement(lambda x: np.array([x[0], 0.5 * x[0] + x[1] ** 2]), np.diag([0.1, 0.2]), 2)
    _same_gaussian(we.kalman_update(prior, nl, col), we.kalman_update(prior, nl, y))
    _same_mixture(we.gsf_update(mix, nl, col), we.gsf_update(mix, nl, y))


def test_ngsf_accepts_a_column_measurement():
    mix, meas = we.GaussianMixture([0.3, 0.7], MEANS, COVS), _vector_sensor()
    a = ngsf_update(mix, meas, np.array([[0.4], [-0.2]]))
    b = ngsf_update(mix, meas, [0.4, -0.2])
    _same_mixture(a.posterior, b.posterior)


@pytest.mark.parametrize("form", ["1-D", "columns"])
def test_batches_accept_1d_scalar_measurements_and_columns(form):
    mix, meas = we.GaussianMixture([0.3, 0.7], MEANS, COVS), _scalar_sensor()
    Y = np.linspace(-1.0, 1.0, 5)
    given = Y if form == "1-D" else Y[:, None, None]
    for a, b in zip(we.gsf_update_batch(mix, meas, given), we.gsf_update_batch(mix, meas, Y[:, None])):
        _same_mixture(a, b)
    prior = mix.component(0)
    for a, b in zip(we.kalman_update_batch(prior, meas, given), we.kalman_update_batch(prior, meas, Y[:, None])):
        _same_gaussian(a, b)
    assert len(we.gsf_update_batch(mix, meas, np.zeros(5))) == 5  # the example


def test_filterpy_style_inputs_give_filterpy_results():
    # A user copying FilterPy's column-vector conventions gets FilterPy's numbers (1e-12: the same
    # formulas in float64, FilterPy's standard-form covariance vs our Joseph form).
    x, z = np.array([[0.0], [1.0]]), np.array([[0.4]])
    H, R = np.array([[1.0, 0.0]]), np.array([[0.1]])
    kf = KalmanFilter(dim_x=2, dim_z=1)
    kf.x, kf.P, kf.H, kf.R = x.copy(), P2.copy(), H, R
    kf.update(z)
    post = we.kalman_update(we.Gaussian(x, P2), we.LinearMeasurement(H, 0.1), z)
    np.testing.assert_allclose(post.mean, kf.x.ravel(), rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(post.cov, kf.P, rtol=1e-12, atol=1e-14)


# ---- rejected (ambiguous) forms: the message says the fix -------------------------------------


@pytest.mark.parametrize(
    "build, pattern",
    [
        (lambda: we.Gaussian([0.0, 0.0], 2.0),
         r"cov must be a 2 x 2 matrix; a scalar is accepted only for a 1-D state; pass 2 \* np\.eye\(2\)"),
        (lambda: we.Gaussian([0.0, 0.0], [1.0, 2.0]),
         r"cov must be a 2 x 2 matrix; got a 1-D array of shape \(2,\); pass np\.diag\(cov\)"),
        (lambda: we.Gaussian([[0.0, 1.0]], P2),
         r"mean must be a vector of shape \(n,\) or a column \(n, 1\); got shape \(1, 2\); pass a row as its "
         r"transpose or ravel\(\)"),
        (lambda: we.Gaussian(0.0, np.eye(2)),
         r"cov must have shape \(1, 1\) to match mean; got \(2, 2\); pass cov as \[\[r\]\] or a scalar r for a 1-D state"),
        (lambda: we.GaussianMixture([0.2, 0.3, 0.5], [0.0, 1.0, 2.0], np.ones((3, 1, 1))),
         r"means must be 2-dimensional \(M, n\); got shape \(3,\); pass means\[:, None\] for 3 components of a "
         r"1-D state, or means\[None\] for one component"),
        (lambda: we.LinearMeasurement([1.0, 0.0], np.eye(2)),
         r"a 1-D C is accepted only for a 1-D sensor \(R of size 1\), but R is 2 x 2; pass C as a column of "
         r"shape \(2, 1\) for a 1-D state"),
        (lambda: we.LinearMeasurement([[1.0, 0.0]], 0.1 * np.eye(2)),
         r"R must have shape \(1, 1\) to match C's rows; got \(2, 2\); pass R as \[\[r\]\] or a scalar r for a "
         r"1-D sensor"),
        (lambda: we.LinearMeasurement(np.eye(2), 0.1),
         r"R must be a 2 x 2 matrix; a scalar is accepted only for a 1-D sensor; pass 0\.1 \* np\.eye\(2\)"),
        (lambda: we.LinearMeasurement(np.eye(2), [0.1, 0.2]),
         r"R must be a 2 x 2 matrix; got a 1-D array of shape \(2,\); pass np\.diag\(R\)"),
        (lambda: we.LinearMeasurement(np.eye(2), [[0.1]]),
         r"R must have shape \(2, 2\) to match C's rows; got \(1, 1\); pass a 2 x 2 matrix \(e\.g\. r \* np\.eye\(2\)\)"),
        (lambda: we.LinearMeasurement(np.ones((2, 2, 1)), np.eye(2)),
         r"C must be 2-dimensional \(m, n\); got shape \(2, 2, 1\)"),
        (lambda: NonlinearMeasurement(lambda x: np.array([x[0], x[1]]), 0.1, 2),
         r"R must have shape \(2, 2\) to match g's output length 2; got \(1, 1\); pass a 2 x 2 matrix"),
        (lambda: NonlinearMeasurement(lambda x: x[0] * x[1], np.eye(2), 2),
         r"R must have shape \(1, 1\) to match g's output length 1; got \(2, 2\); pass R as \[\[r\]\] or a scalar r"),
    ],
)
def test_ambiguous_constructor_inputs_are_rejected_with_the_fix(build, pattern):
    with pytest.raises(ValueError, match=pattern):
        build()


def test_ambiguous_measurements_are_rejected_with_the_fix():
    prior, mix, meas = we.Gaussian([0.0, 1.0], P2), we.GaussianMixture([0.3, 0.7], MEANS, COVS), _vector_sensor()
    row = np.array([[0.4, -0.2]])
    row_msg = r"y must be a vector of shape \(2,\) or a column \(2, 1\); got shape \(1, 2\); pass a row as its transpose"
    with pytest.raises(ValueError, match=row_msg):
        we.kalman_update(prior, meas, row)
    with pytest.raises(ValueError, match=row_msg):
        we.gsf_update(mix, meas, row)
    with pytest.raises(ValueError, match=row_msg):
        ngsf_update(mix, meas, row)
    with pytest.raises(ValueError, match=r"got shape \(\); a scalar is accepted only when the length is 1 \(here 2\)"):
        we.kalman_update(prior, meas, 0.4)
    with pytest.raises(ValueError, match=r"y must have shape \(2,\) to match the measurement model; got \(3,\)"):
        we.gsf_step(mix, meas, [0.4, -0.2, 0.0])
    batch_msg = r"Y must have shape \(\*, 2\) \(one measurement per row\); got \(2,\); for one measurement pass Y\[None\]"
    with pytest.raises(ValueError, match=batch_msg):
        we.gsf_update_batch(mix, meas, np.array([0.4, -0.2]))
    with pytest.raises(ValueError, match=batch_msg):
        we.kalman_update_batch(prior, meas, np.array([0.4, -0.2]))


def test_solve_kalman_w2_names_the_types_it_takes():
    prior, mix = we.Gaussian([0.0, 1.0], P2), we.GaussianMixture([0.3, 0.7], MEANS, COVS)
    nl = NonlinearMeasurement(lambda x: np.sqrt(x[0] ** 2 + x[1] ** 2), 0.1, 2)
    with pytest.raises(ValueError, match=r"prior must be a Gaussian; got a GaussianMixture: use solve_gsf_bound"):
        solve_kalman_w2(mix, _scalar_sensor())
    with pytest.raises(ValueError, match=r"meas must be a LinearMeasurement; got a NonlinearMeasurement: use "
                                         r"solve_gsf_bound\(GaussianMixture\(\[1\.0\]"):
        solve_kalman_w2(prior, nl)
    with pytest.raises(ValueError, match=r"prior must be a Gaussian \(wasserstein_est\.Gaussian\); got NoneType"):
        solve_kalman_w2(None, _scalar_sensor())
    with pytest.raises(ValueError, match="meas must be a LinearMeasurement; got NoneType"):
        solve_kalman_w2(prior, None)
    with pytest.raises(ValueError, match="C has 3 columns"):
        solve_kalman_w2(prior, we.LinearMeasurement([1.0, 0.0, 0.0], 0.1))
    # the suggested route works and is Theorem 1 for the linearized sensor
    one = we.GaussianMixture([1.0], prior.mean[None], prior.cov[None])
    assert solve_gsf_bound(one, nl).gain_error < 1e-6
