"""Dynamics models and the prediction step, against FilterPy, scipy's ODE solver and sample moments."""

import subprocess
import sys

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter, MerweScaledSigmaPoints, UnscentedKalmanFilter
from scipy.integrate import solve_ivp

from wasserstein_est import Gaussian, GaussianMixture
from wasserstein_est.models.dynamics import LinearDynamics, NonlinearDynamics
from wasserstein_est.errors import SolverFailedError
from wasserstein_est.experiments.duffing.dynamics import duffing_dynamics, duffing_rhs
from wasserstein_est.filtering.prediction import fit_mixture, predict, predict_monte_carlo


def _spd(rng, n, scale=1.0):
    A = rng.standard_normal((n, n))
    return scale * (A @ A.T + n * np.eye(n)) / n


def _pendulum(x):
    """A traceable nonlinear map (arithmetic and NumPy ufuncs)."""
    return [x[0] + 0.1 * x[1], x[1] - 0.1 * np.sin(x[0]) + 0.05 * x[0] * x[1]]


def test_linear_predict_matches_filterpy_over_50_steps():
    rng = np.random.default_rng(0)
    n, k = 3, 2
    F = np.eye(n) + 0.1 * rng.standard_normal((n, n))
    Q, B = _spd(rng, n, 0.05), rng.standard_normal((n, k))
    dyn = LinearDynamics(F, Q, B)
    kf = KalmanFilter(dim_x=n, dim_z=1)
    kf.F, kf.Q, kf.B = F, Q, B
    kf.x, kf.P = rng.standard_normal((n, 1)), _spd(rng, n)
    belief = Gaussian(kf.x[:, 0], kf.P)
    for _ in range(50):
        u = rng.standard_normal(k)
        kf.predict(u=u[:, None])
        belief = predict(belief, dyn, u=u)
        # FilterPy's F P F^T + Q is evaluated in the same order; round-off only (values grow to ~1e1)
        np.testing.assert_allclose(belief.mean, kf.x[:, 0], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(belief.cov, kf.P, rtol=1e-12, atol=1e-12)


def test_linear_predict_of_a_mixture_is_per_component_with_weights_unchanged():
    rng = np.random.default_rng(1)
    dyn = LinearDynamics(np.array([[1.0, 0.5], [0.0, 1.0]]), _spd(rng, 2, 0.1))
    mix = GaussianMixture([0.2, 0.5, 0.3], rng.standard_normal((3, 2)), np.stack([_spd(rng, 2) for _ in range(3)]))
    out = predict(mix, dyn)
    np.testing.assert_array_equal(out.weights, mix.weights)
    for i in range(3):
        ref = predict(mix.component(i), dyn)
        np.testing.assert_allclose(out.means[i], ref.mean, rtol=1e-15, atol=1e-15)
        np.testing.assert_allclose(out.covs[i], ref.cov, rtol=1e-15, atol=1e-15)
    # a linear map of a mixture: the moment-matched mean and covariance map exactly (closed form)
    np.testing.assert_allclose(out.mean, dyn.F @ mix.mean, rtol=1e-13, atol=1e-14)
    np.testing.assert_allclose(out.cov, dyn.F @ mix.cov @ dyn.F.T + dyn.Q, rtol=1e-13, atol=1e-14)
    # first-order and unscented predictions are exact for linear dynamics
    for method in ("first-order", "unscented"):
        other = predict(mix, dyn, method=method)
        np.testing.assert_allclose(other.means, out.means, rtol=1e-12, atol=1e-13)
        np.testing.assert_allclose(other.covs, out.covs, rtol=1e-12, atol=1e-13)


def _filterpy_ukf_predict(f, mean, cov, Q, alpha, beta, kappa):
    n = mean.shape[0]
    pts = MerweScaledSigmaPoints(n, alpha=alpha, beta=beta, kappa=kappa)  # scipy's upper Cholesky factor
    ukf = UnscentedKalmanFilter(dim_x=n, dim_z=1, dt=1.0, hx=lambda x: x[:1], fx=lambda x, dt: np.asarray(f(x)),
                                points=pts)
    ukf.x, ukf.P, ukf.Q = mean.copy(), cov.copy(), Q
    ukf.predict()
    return ukf.x, ukf.P


@pytest.mark.parametrize("alpha, beta, kappa", [(1.0, 2.0, 1.0), (0.8, 2.0, 1.0), (1.0, 0.0, 0.5)])
def test_unscented_predict_matches_filterpy_ukf(alpha, beta, kappa):
    rng = np.random.default_rng(2)
    Q = _spd(rng, 2, 0.01)
    dyn = NonlinearDynamics(_pendulum, Q, 2)
    mix = GaussianMixture([0.6, 0.4], rng.standard_normal((2, 2)), np.stack([_spd(rng, 2), _spd(rng, 2, 0.3)]))
    opts = dict(alpha=alpha, beta=beta, kappa=kappa)
    out = predict(mix, dyn, method="unscented", unscented_params=opts)
    for i in range(2):  # non-diagonal covariances: both sides take the Cholesky factor's columns
        x_ref, P_ref = _filterpy_ukf_predict(_pendulum, mix.means[i], mix.covs[i], Q, **opts)
        np.testing.assert_allclose(out.means[i], x_ref, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(out.covs[i], P_ref, rtol=1e-11, atol=1e-14)
    np.testing.assert_array_equal(out.weights, mix.weights)


def test_unscented_predict_through_the_duffing_flow_matches_filterpy():
    dyn = duffing_dynamics(0.5)
    g = Gaussian([0.3, -0.2], [[0.5, 0.1], [0.1, 0.3]])
    out = predict(g, dyn)  # unscented is the default for nonlinear dynamics
    x_ref, P_ref = _filterpy_ukf_predict(lambda x: dyn.f(x[None])[0], g.mean, g.cov, np.zeros((2, 2)),
                                         1.0, 2.0, 0.0)  # the defaults alpha=1, beta=2, kappa=0
    np.testing.assert_allclose(out.mean, x_ref, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(out.cov, P_ref, rtol=1e-11, atol=1e-14)


def test_first_order_predict_uses_the_ad_jacobian():
    rng = np.random.default_rng(3)
    Q = _spd(rng, 2, 0.01)
    dyn = NonlinearDynamics(_pendulum, Q, 2)
    mix = GaussianMixture([0.5, 0.5], rng.standard_normal((2, 2)), np.stack([_spd(rng, 2), _spd(rng, 2)]))
    out = predict(mix, dyn, method="first-order")
    for i in range(2):
        x = mix.means[i]
        J = np.array([[1.0, 0.1], [-0.1 * np.cos(x[0]) + 0.05 * x[1], 1.0 + 0.05 * x[0]]])  # by hand
        np.testing.assert_allclose(out.means[i], _pendulum(x), rtol=1e-15, atol=1e-15)
        np.testing.assert_allclose(out.covs[i], J @ mix.covs[i] @ J.T + Q, rtol=1e-13, atol=1e-15)
    # a user Jacobian overrides the automatic one and gives the same answer
    jac = lambda x: np.array([[1.0, 0.1], [-0.1 * np.cos(x[0]) + 0.05 * x[1], 1.0 + 0.05 * x[0]]])  # noqa: E731
    out2 = predict(mix, NonlinearDynamics(_pendulum, Q, 2, jacobian=jac), method="first-order")
    np.testing.assert_allclose(out2.covs, out.covs, rtol=1e-13, atol=1e-15)


def _solve_flow(x, dt=0.5):
    return solve_ivp(lambda t, z: duffing_rhs(z), (0, dt), x, rtol=1e-12, atol=1e-12, method="DOP853").y[:, -1]


def test_duffing_flow_dynamics_match_solve_ivp():
    dyn = duffing_dynamics(0.5)
    assert dyn is duffing_dynamics(0.5) and np.all(dyn.Q == 0)
    rng = np.random.default_rng(4)
    x0 = 1.2 * rng.standard_normal((30, 2))
    ref = np.array([_solve_flow(x) for x in x0])
    small = np.linalg.norm(x0, axis=1) <= 2
    err = np.abs(dyn.f(x0) - ref).max(axis=1)
    assert err[small].max() < 2e-8 and err.max() < 1e-6  # RK4 at 0.01 s (documented in the module)
    # the traced RK4's AD Jacobian vs central differences of the exact flow (step 1e-5:
    # difference error ~1e-10 + solver error 1e-12 / 1e-5 ~ 1e-7; RK4's own error ~1e-8)
    h = 1e-5
    J = dyn.jacobian(x0[:5])
    for x, Jx in zip(x0[:5], J):
        fd = np.column_stack([(_solve_flow(x + h * e) - _solve_flow(x - h * e)) / (2 * h) for e in np.eye(2)])
        np.testing.assert_allclose(Jx, fd, atol=1e-6)


def test_monte_carlo_prediction_moments_are_the_propagated_sample_moments():
    rng = np.random.default_rng(5)
    mix = GaussianMixture([0.3, 0.7], [[-1.0, 0.0], [1.0, 0.5]], np.stack([_spd(rng, 2, 0.2), _spd(rng, 2, 0.3)]))
    dyn = duffing_dynamics(0.5)
    res = predict_monte_carlo(mix, dyn, n_samples=3000, n_components=4, rng=11)
    assert res.converged and res.mixture.n_components == 4 and res.particles.shape == (3000, 2)
    # the documented draw order with Q = 0: the N samples of the belief, propagated
    np.testing.assert_array_equal(res.particles, dyn.f(mix.sample(3000, np.random.default_rng(11))))
    # EM's M-step preserves the cloud's first two moments (plus reg_covar on the diagonal, in units of
    # each coordinate's standard deviation rounded to a power of two)
    scale = 2.0 ** np.round(np.log2(res.particles.std(axis=0)))
    np.testing.assert_allclose(res.mixture.mean, res.particles.mean(axis=0), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(res.mixture.cov, np.cov(res.particles.T, bias=True) + 1e-6 * np.diag(scale**2),
                               rtol=1e-9, atol=1e-12)
    # same seed, same result; predict() returns the mixture
    again = predict(mix, dyn, method="monte-carlo", n_samples=3000, n_components=4, rng=11)
    np.testing.assert_array_equal(again.means, res.mixture.means)


def test_monte_carlo_prediction_with_process_noise_matches_the_exact_linear_prediction():
    rng = np.random.default_rng(6)
    dyn = LinearDynamics(np.array([[1.0, 0.5], [0.0, 0.9]]), _spd(rng, 2, 0.5), B=np.array([1.0, 0.0]))
    g = Gaussian([1.0, -1.0], _spd(rng, 2))
    exact = predict(g, dyn, u=0.7)
    N = 20000
    res = predict_monte_carlo(g, dyn, n_samples=N, n_components=2, rng=3, u=0.7)
    # the sample mean of N draws is within 5 standard errors of the exact mean
    se = np.sqrt(np.diag(exact.cov) / N)
    assert np.all(np.abs(res.particles.mean(axis=0) - exact.mean) < 5 * se)
    # sample variances: relative standard error sqrt(2 / N) = 1%; allow 5%
    np.testing.assert_allclose(np.diag(np.cov(res.particles.T)), np.diag(exact.cov), rtol=0.05)
    np.testing.assert_allclose(res.mixture.mean, res.particles.mean(axis=0), rtol=1e-10, atol=1e-12)


def test_belief_warm_start_is_the_per_component_prediction_and_keeps_the_draws():
    """init_params="belief": EM starts at each component's propagated sample moments (same draws as kmeans)."""
    from sklearn.mixture._gaussian_mixture import _estimate_gaussian_parameters

    from wasserstein_est.filtering.prediction import _labelled_start

    rng = np.random.default_rng(7)
    covs = np.stack([_spd(rng, 2, 0.05) for _ in range(3)])
    mix = GaussianMixture([0.2, 0.3, 0.5], [[-6.0, 0.0], [0.0, 6.0], [6.0, 0.0]], covs)
    dyn = LinearDynamics(np.array([[1.0, 0.5], [0.0, 0.9]]), 0.01 * np.eye(2))
    N = 6000
    warm = predict_monte_carlo(mix, dyn, n_samples=N, n_components=3, rng=4, init_params="belief")
    cold = predict_monte_carlo(mix, dyn, n_samples=N, n_components=3, rng=4)
    assert (warm.init, cold.init) == ("belief", "kmeans")
    np.testing.assert_array_equal(warm.particles, cold.particles)  # the same draws, in the same order
    # well-separated components: the fit is the exact per-component prediction, to Monte Carlo error
    exact = predict(mix, dyn)
    order = np.argsort(warm.mixture.means[:, 0])
    se = np.sqrt(np.einsum("mii->mi", exact.covs) / (N * mix.weights[:, None]))
    assert np.all(np.abs(warm.mixture.means[order] - exact.means) < 5 * se)
    # a sample covariance's standard error: sqrt((P_ii P_jj + P_ij^2) / N_i) <= sqrt(2 / N_i) max_i P_ii
    cov_se = np.sqrt(2.0 / (N * mix.weights)) * np.einsum("mii->mi", exact.covs).max(axis=1)
    assert np.all(np.abs(warm.mixture.covs[order] - exact.covs) < 5 * cov_se[:, None, None])
    np.testing.assert_allclose(warm.mixture.weights[order], mix.weights, atol=0.03)
    # the start: scikit-learn's own estimate from one-hot responsibilities (its init_params machinery)
    points, labels = mix._sample_labelled(500, np.random.default_rng(1))
    start = _labelled_start(points, labels, 3, 1e-6)
    resp = np.eye(3)[labels]
    nk, means, sk_covs = _estimate_gaussian_parameters(points, resp, 1e-6, "full")
    np.testing.assert_allclose(start.means, means, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(start.covs, sk_covs, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(start.weights, (np.bincount(labels, minlength=3) + 1) / 503, rtol=1e-15)
    # a Gaussian belief, or a mixture of another size, runs k-means (recorded)
    assert predict_monte_carlo(Gaussian([0.0, 0.0], np.eye(2)), dyn, n_samples=200, n_components=3, rng=0,
                               init_params="belief").init == "kmeans"
    assert predict_monte_carlo(mix, dyn, n_samples=200, n_components=2, rng=0, init_params="belief").init == "kmeans"


def test_belief_warm_start_survives_empty_components():
    """A component with no (or too few) samples starts at the cloud's moments with weight 1 / (N + M)."""
    from wasserstein_est.filtering.prediction import _labelled_start

    mix = GaussianMixture([0.5, 0.5 - 1e-300, 1e-300], [[0.0, 0.0], [3.0, 0.0], [9.0, 9.0]],
                          np.repeat(0.1 * np.eye(2)[None], 3, 0))
    res = predict_monte_carlo(mix, duffing_dynamics(0.5), n_samples=400, n_components=3, rng=2,
                              init_params="belief")
    assert res.init == "belief" and np.isfinite(res.mixture.weights).all() and res.converged
    points, labels = mix._sample_labelled(400, np.random.default_rng(3))
    start = _labelled_start(points, labels, 3, 1e-6)
    assert start.weights[2] == 1 / 403
    np.testing.assert_allclose(start.means[2], points.mean(axis=0), rtol=1e-12)
    np.testing.assert_allclose(start.covs[2], np.cov(points.T, bias=True) + 1e-6 * np.eye(2), rtol=1e-10)
    with pytest.raises(SolverFailedError, match="start covariance .* is singular") as info:
        _labelled_start(np.ones((40, 2)), np.zeros(40, int), 2, 0.0)
    assert info.value.status == "fit_failed"
    with pytest.raises(ValueError, match="init_mixture must be a GaussianMixture of n_components = 2"):
        fit_mixture(points, 2, init_mixture=mix)


def test_fit_failure_is_a_solver_error_and_bad_fit_options_are_value_errors():
    cloud = np.ones((50, 2))  # collapsed cloud, no regularization: EM's covariances are singular
    with pytest.raises(SolverFailedError, match="mixture fit failed") as info:
        fit_mixture(cloud, 2, seed=0, reg_covar=0.0)
    assert info.value.status == "fit_failed"
    with pytest.raises(ValueError, match="n_components must be an integer between 1 and the number of samples 50"):
        fit_mixture(cloud, 51)
    with pytest.raises(ValueError, match="init_params"):  # scikit-learn's own message
        fit_mixture(np.random.default_rng(0).standard_normal((50, 2)), 2, init_params="bogus")


def test_untraceable_dynamics_predict_by_sampling_but_need_a_jacobian_for_first_order():
    def f(x):  # float() of a CasADi symbol fails: not traceable
        return np.array([0.9 * float(x[0]), float(x[1]) + 0.1 * float(x[0])])

    dyn = NonlinearDynamics(f, np.zeros((2, 2)), 2)
    assert not dyn.has_jacobian
    g = Gaussian([0.5, 0.2], np.eye(2))
    F = np.array([[0.9, 0.0], [0.1, 1.0]])
    ut = predict(g, dyn, method="unscented")  # f is linear: the unscented prediction is exact
    np.testing.assert_allclose(ut.cov, F @ F.T, rtol=1e-13)
    with pytest.raises(ValueError, match="the dynamics have no Jacobian: f could not be traced"):
        predict(g, dyn, method="first-order")
    withjac = NonlinearDynamics(f, np.zeros((2, 2)), 2, jacobian=lambda x: F)
    np.testing.assert_allclose(predict(g, withjac, method="first-order").cov, F @ F.T, rtol=1e-14)


def test_vectorized_map_is_checked_against_f():
    f = lambda x: [x[0] + x[1], 2.0 * x[1]]  # noqa: E731
    good = NonlinearDynamics(f, np.zeros((2, 2)), 2, vectorized=lambda X: np.column_stack([X.sum(1), 2 * X[:, 1]]))
    np.testing.assert_allclose(good.f(np.array([[1.0, 2.0]])), [[3.0, 4.0]], rtol=1e-15)
    with pytest.raises(ValueError, match=r"vectorized must map points \(N, 2\) to f of each point"):
        NonlinearDynamics(f, np.zeros((2, 2)), 2, vectorized=lambda X: X)


def test_dynamics_reprs_and_immutability():
    lin = LinearDynamics(0.9, 0.1)  # scalars for a 1-D state
    assert lin.F.shape == (1, 1) and lin.Q.shape == (1, 1)
    assert repr(lin) == "LinearDynamics(F=array([[0.9]]), Q=array([[0.1]]))"
    nl = NonlinearDynamics(_pendulum, np.zeros((2, 2)), 2)
    assert repr(nl).startswith("NonlinearDynamics(f=_pendulum, Q=array(") and repr(nl).endswith("dim_state=2)")
    import casadi as ca

    x = ca.SX.sym("x", 2)
    assert repr(NonlinearDynamics(ca.Function("flow", [x], [2 * x]), np.zeros((2, 2)), 2)).startswith(
        "NonlinearDynamics(f=flow, Q=")
    with pytest.raises(AttributeError, match="immutable"):
        lin.F = np.eye(1)
    with pytest.raises(ValueError, match="read-only"):
        lin.F[0, 0] = 2.0


@pytest.mark.parametrize(
    "build, pattern",
    [
        (lambda: LinearDynamics(np.ones((2, 3)), np.eye(2)), r"F must be a square \(n, n\) matrix; got shape \(2, 3\)"),
        (lambda: LinearDynamics(np.eye(2), np.eye(3)), r"Q must have shape \(2, 2\) to match the state dimension"),
        (lambda: LinearDynamics(np.eye(2), 0.1), r"Q must have shape \(2, 2\).*np.zeros\(\(2, 2\)\)"),
        (lambda: LinearDynamics(np.eye(2), [[1.0, 2.0], [2.0, 1.0]]), "Q must be symmetric positive semi-definite"),
        (lambda: LinearDynamics(np.eye(2), np.eye(2), B=np.ones((3, 1))), r"B must have shape \(2, k\) to match F"),
        (lambda: LinearDynamics([[1.0, np.nan], [0.0, 1.0]], np.eye(2)), "F must be finite"),
        (lambda: NonlinearDynamics(_pendulum, np.eye(2), 0), "dim_state must be a positive integer; got 0"),
        (lambda: NonlinearDynamics(_pendulum, np.eye(3), 3), "f must map a state of length 3 to a state of length 3"),
        (lambda: NonlinearDynamics("x**2", np.eye(2), 2), "f must be callable or a casadi.Function; got str"),
        (lambda: NonlinearDynamics(_pendulum, np.eye(2), 2, jacobian=3), "jacobian must be callable; got int"),
    ],
)
def test_dynamics_input_validation(build, pattern):
    with pytest.raises(ValueError, match=pattern):
        build()


def test_predict_input_validation():
    g = Gaussian([0.0, 0.0], np.eye(2))
    lin = LinearDynamics(np.eye(2), np.zeros((2, 2)))
    nl = NonlinearDynamics(_pendulum, np.zeros((2, 2)), 2)
    cases = [
        (lambda: predict(np.zeros(2), lin), "belief must be a Gaussian, a GaussianMixture or an Ensemble; got ndarray"),
        (lambda: predict(g, "F"), "dynamics must be a LinearDynamics or NonlinearDynamics; got str"),
        (lambda: predict(Gaussian([0.0], [[1.0]]), lin), "belief has state dimension 1 but the dynamics matrix F is 2 x 2"),
        (lambda: predict(Gaussian([0.0], [[1.0]]), nl), "belief has state dimension 1 but the dynamics f take 2"),
        (lambda: predict(g, lin, method="ekf"), "method must be one of exact, first-order, unscented, monte-carlo"),
        (lambda: predict(g, nl, method="exact"), "method 'exact' needs LinearDynamics"),
        (lambda: predict(g, nl, method="unscented", n_samples=10), "n_samples: options of method='monte-carlo'"),
        (lambda: predict(g, nl, method="first-order", unscented_params={}), "unscented_params is for method='unscented'"),
        (lambda: predict(g, lin, u=[1.0]), "u was given but the dynamics have no control matrix B"),
        (lambda: predict(g, nl, u=[1.0]), "u is only for LinearDynamics"),
        (lambda: predict(g, LinearDynamics(np.eye(2), np.zeros((2, 2)), B=np.eye(2)), u=[1.0]),
         r"u must have shape \(2,\) to match B"),
        (lambda: predict_monte_carlo(g, nl, n_samples=5, n_components=6), "n_components must be an integer between 1"),
        (lambda: predict_monte_carlo(g, nl, n_samples=0, n_components=1), "n_samples must be a positive integer"),
        (lambda: predict(g, NonlinearDynamics(lambda x: x**2, np.zeros((2, 2)), 2),
                         unscented_params=dict(alpha=1.0, beta=-3.0, kappa=0.0)),  # W^c_0 = -3
         "unscented predicted covariance .* must be symmetric positive semi-definite"),
        (lambda: nl.f(np.zeros(2)), "x must be 2-dimensional"),
        (lambda: NonlinearDynamics(lambda x: [x[0], 1.0 / x[1]], np.zeros((2, 2)), 2).f(np.zeros((1, 2))),
         "f is not finite at some of the points"),
    ]
    for call, pattern in cases:
        with pytest.raises(ValueError, match=pattern):
            call()


def test_linear_prediction_loads_no_solver():
    code = ("import sys, numpy as np, wasserstein_est as we\n"
            "d = we.LinearDynamics(np.eye(2), 0.1 * np.eye(2))\n"
            "b = we.predict(we.Gaussian([0.0, 0.0], np.eye(2)), d)\n"
            "r = we.run_filter(b, d, we.LinearMeasurement([[1.0, 0.0]], [[0.1]]), np.zeros((3, 1)))\n"
            "print(sorted(m for m in ('casadi', 'cvxpy', 'sklearn', 'matplotlib', 'dask') if m in sys.modules))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"
