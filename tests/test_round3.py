"""Reliability round 3 (issue 19): one regression test per class of the fuzz and fault campaigns.

Each test reproduces a class of failures with a case of the campaign and checks it against an
independent reference (a fresh-buffer callback, an unscaled run, a closed form) or checks the error
message names the argument.
"""

import numpy as np
import pytest

import wasserstein_est as we


# -- callbacks ----------------------------------------------------------------------------------------

def _rotation(x):
    c, s = np.cos(0.3), np.sin(0.3)
    return np.array([c * x[0] - s * x[1] + 0.1 * x[0] ** 2, s * x[0] + c * x[1]])


def test_callbacks_returning_a_reused_buffer_give_the_fresh_buffer_moments():
    buf = np.empty(2)

    def reusing(x):  # writes into one buffer (CasADi cannot trace it: evaluated point by point)
        buf[:] = _rotation(np.asarray(x, dtype=float))
        return buf

    belief = we.Gaussian([0.5, -0.2], [[0.3, 0.1], [0.1, 0.2]])
    Q = 0.01 * np.eye(2)
    fresh = we.predict(belief, we.NonlinearDynamics(lambda x: _rotation(np.asarray(x, dtype=float)), Q, 2,
                                                    jacobian=lambda x: np.eye(2)))
    got = we.predict(belief, we.NonlinearDynamics(reusing, Q, 2, jacobian=lambda x: np.eye(2)))
    np.testing.assert_allclose(got.mean, fresh.mean, rtol=1e-13)
    np.testing.assert_allclose(got.cov, fresh.cov, rtol=1e-13)
    out = np.empty(1)

    def g_reusing(x):
        out[0] = float(x[0]) ** 2 + float(x[1])
        return out

    jac = lambda x: np.array([[2.0 * float(x[0]), 1.0]])  # noqa: E731
    post = we.kalman_update(belief, we.NonlinearMeasurement(g_reusing, [[0.1]], 2, jacobian=jac), [0.4])
    ref = we.kalman_update(belief, we.NonlinearMeasurement(lambda x: np.array([float(x[0]) ** 2 + float(x[1])]),
                                                           [[0.1]], 2, jacobian=jac), [0.4])
    np.testing.assert_allclose(post.cov, ref.cov, rtol=1e-13)
    np.testing.assert_allclose(post.mean, ref.mean, rtol=1e-13)


@pytest.mark.parametrize("make, pattern", [
    (lambda: we.NonlinearDynamics(lambda x: np.array([1j, 0.0]) + 0 * float(x[0]), np.eye(2), 2),
     "f must return real numbers; it returned complex"),
    (lambda: we.NonlinearDynamics(lambda x: "abc" + str(float(x[0])), np.eye(2), 2), "f must return real numbers"),
    (lambda: we.NonlinearMeasurement(lambda x: [None] if float(x[0]) > -1 else 0, [[1.0]], 2,
                                     jacobian=lambda x: np.zeros((1, 2))), "g must return real numbers"),
])
def test_wrong_type_callback_returns_name_the_callback(make, pattern):
    with pytest.raises(ValueError, match=pattern):
        make()


def test_wrong_callback_returns_at_evaluation_name_the_callback():
    belief = we.Gaussian([0.5, -0.2], np.eye(2))
    broken = []

    def f(x):  # right at construction, then nine values
        return np.zeros(9) if broken else np.zeros(2) + float(x[0])

    dyn = we.NonlinearDynamics(f, np.eye(2), 2, jacobian=lambda x: np.eye(2))
    broken.append(True)
    with pytest.raises(ValueError, match=r"f must return 2 values; it returned 9 values"):
        we.predict(belief, dyn)
    dyn = we.NonlinearDynamics(lambda x: _rotation(np.asarray(x, dtype=float)), np.eye(2), 2,
                               jacobian=lambda x: "I" + str(float(x[0])))
    with pytest.raises(ValueError, match="jacobian must return real numbers"):
        we.predict(belief, dyn, method="first-order")


def test_residual_returning_nan_has_its_own_message():
    meas = we.NonlinearMeasurement(lambda x: x[0], [[0.1]], 2, residual=lambda a, b: np.asarray(a) * np.nan)
    with pytest.raises(ValueError, match=r"residual\(a, b\) returned nan"):
        we.kalman_update(we.Gaussian([0.0, 0.0], np.eye(2)), meas, [0.3])


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_user_update_with_non_finite_log_likelihood_is_refused(bad):
    class Out:
        def __init__(self, post):
            self.posterior, self.log_likelihood = post, bad

    def update(prior, meas, y):
        return Out(we.kalman_update(prior, meas, y))

    dyn, meas = we.LinearDynamics(np.eye(1), [[0.1]]), we.LinearMeasurement([[1.0]], [[1.0]])
    with pytest.raises(ValueError, match=r"log-likelihood of .* at step 0; an update's log_likelihood must be "
                                         r"a finite float"):
        we.run_filter(we.Gaussian([0.0], [[1.0]]), dyn, meas, [[0.1], [0.2]], update=update)


# -- validation ---------------------------------------------------------------------------------------

@pytest.mark.parametrize("mean, cov, pattern", [
    (np.zeros(2), [[1.0, 2.0], [0.0, 1.0]], "cov must be symmetric"),
    (np.zeros(2), [[1.0, 0.0], [0.0, -1.0]], "must be symmetric positive semi-definite; smallest eigenvalue -2"),
    (np.zeros(2), [[1.0, 0.0], [0.0, np.nan]], r"cov must be finite; cov\[1, 1\] is nan"),
    (np.zeros(2), np.eye(2) + 0j, "cov must be real; got a complex array"),
    ([0.0, np.inf], np.eye(2), "mean must be finite"),
    (np.zeros(3), np.eye(2), r"cov must have shape \(3, 3\) to match mean \(3,\)"),
])
def test_sigma_points_validates(mean, cov, pattern):
    with pytest.raises(ValueError, match=pattern):
        we.sigma_points(mean, cov)


def test_sigma_points_of_a_valid_prior_unchanged():
    pts, wm, wc = we.sigma_points(np.array([1.0, 2.0]), np.diag([4.0, 9.0]))
    # alpha = 1, kappa = 0: chi_{+-i} = mu +- sqrt(n) L e_i, W = 1 / (2n)
    np.testing.assert_allclose(pts[1], [1.0 + 2.0 * np.sqrt(2.0), 2.0], rtol=1e-15)
    np.testing.assert_allclose(pts[4], [1.0, 2.0 - 3.0 * np.sqrt(2.0)], rtol=1e-15)
    np.testing.assert_allclose(wm[1:], 0.25)


@pytest.mark.parametrize("ys, pattern", [
    (np.array([[1.0 + 1.0j]]), "ys must be real; got a complex array"),
    (np.array([[1.0], [None]], dtype=object), r"ys\[1\] must hold real numbers; got None inside"),
    (np.array([[1.0, None]], dtype=object), r"ys\[0\] must hold real numbers; got None inside"),
])
def test_run_filter_refuses_complex_and_none_inside_rows(ys, pattern):
    meas = we.LinearMeasurement(np.eye(ys.shape[1], 2), np.eye(ys.shape[1]))
    with pytest.raises(ValueError, match=pattern):
        we.run_filter(we.Gaussian([0.0, 0.0], np.eye(2)), we.LinearDynamics(np.eye(2), np.eye(2)), meas, ys)


def test_messages_name_the_right_argument():
    with pytest.raises(ValueError, match=r"F must have shape \(2, 2\) to match Q's shape \(2, 2\); got a scalar F"):
        we.LinearDynamics(0.9, np.eye(2))
    g = we.Gaussian([0.0, 0.0], np.eye(2))
    trials = we.GaussianTrials.repeat(g, 2)
    with pytest.raises(ValueError, match="prior must be a GaussianTrials"):
        we.kalman_update_trials(g, we.LinearMeasurement([[1.0, 0.0]], [[1.0]]), [[1.0], [1.0]])
    with pytest.raises(ValueError, match="meas must be a LinearMeasurement .*; got NoneType"):
        we.kalman_update_trials(trials, None, [[1.0], [1.0]])
    with pytest.raises(ValueError, match="dynamics must be a LinearDynamics .*; got NoneType"):
        we.run_filter_trials(trials, None, None, np.zeros((2, 3, 1)))
    dyn = we.NonlinearDynamics(lambda x: np.array([x[0] + 0.1 * x[1], x[1]]), 0.01 * np.eye(2), 2)
    with pytest.raises(ValueError, match="unscented_params has unknown key"):
        we.predict(g, dyn, unscented_params={"lambda": 1.0})
    lm = we.LinearMeasurement([[1.0, 0.0]], [[1.0]])
    for bad in ({"X": 1}, [np.zeros((10, 2))], np.zeros((2, 10, 2))):
        with pytest.raises(ValueError, match=r"samples must be a pair \(X, Y\)"):
            we.fit_w2_map(g, lm, samples=bad)
    with pytest.raises(ValueError, match=r"n_samples = 10000000000 draws of 4 values need 298 GiB"):
        we.sample_joint(g, lm, 10**10)


@pytest.mark.parametrize("option, value", [("reg_covar", -1.0), ("n_init", 0), ("max_iter", 1.5), ("tol", "1"),
                                           ("init_params", "x")])
def test_predict_monte_carlo_em_options_name_the_option(option, value):
    g = we.Gaussian([0.0, 0.0], np.eye(2))
    with pytest.raises(ValueError, match=f"^{option} must be"):
        we.predict_monte_carlo(g, we.LinearDynamics(np.eye(2), np.eye(2)), n_samples=100, n_components=2,
                               **{option: value})


# -- units of the Monte Carlo prediction ---------------------------------------------------------------

def test_predict_monte_carlo_does_not_depend_on_units():
    # the same cloud in units s: the prediction must be s x (means) and s^2 x (covariances) of the unit one.
    # Reference: the unit-scale run.  Before, reg_covar = 1e-6 was absolute: 7.7e17 relative at s = 1e-12.
    F, Q = np.array([[1.0, 0.1], [0.0, 1.0]]), np.diag([0.01, 0.02])
    mix = we.GaussianMixture([0.4, 0.6], [[-1.0, 0.0], [1.0, 0.5]], [0.2 * np.eye(2), 0.3 * np.eye(2)])
    base = we.predict_monte_carlo(mix, we.LinearDynamics(F, Q), n_samples=2000, n_components=2, rng=3).mixture
    for s in (1e-12, 1e-6, 1e6, 1e12):
        m = we.GaussianMixture(mix.weights, mix.means * s, mix.covs * s * s)
        got = we.predict_monte_carlo(m, we.LinearDynamics(F, Q * s * s), n_samples=2000, n_components=2,
                                     rng=3).mixture
        # tolerance: the draws scale by s to round-off only; reg_covar acts in units of the power of two 2^k
        # nearest the std, which differs from s by a factor c in [2^-1/2, 2^1/2]: (c^2 - 1) 1e-6 / 0.2 ~ 5e-6
        np.testing.assert_allclose(got.covs / (s * s), base.covs, rtol=2e-5)
        np.testing.assert_allclose(got.means / s, base.means, rtol=2e-5, atol=2e-5)
        np.testing.assert_allclose(got.weights, base.weights, rtol=2e-5)


# -- extremes (round-1 rerun) ----------------------------------------------------------------------------

_A2 = np.array([[1.2, 0.3], [-0.4, 0.9]])
P2 = _A2 @ _A2.T + np.eye(2)


@pytest.mark.parametrize("a, b", [(1.0, 1e-150), (1.0, 1e150), (1e-75, 1e-75), (1e150, 1e150), (1e150, 1.0),
                                  (1e-150, 1.0)])
def test_linear_map_programs_are_right_at_extreme_scales(a, b):
    # the unit problem in state units a and measurement units b: P a^2, C b / a, R b^2, so H -> H a / b and
    # the objective -> a^2 x; reference: the unit-scale program and closed form (eq. (H)).  Before, C = 1e-150,
    # R = 1e-300 (a = 1, b = 1e-150) said "optimal" with the objective 57 % off.
    C, R = np.array([[1.0, 0.5]]), np.array([[0.5]])
    unit = we.solve_kalman_w2(we.Gaussian([1.0, 2.0], P2), we.LinearMeasurement(C, R))
    res = we.solve_kalman_w2(we.Gaussian([a, 2.0 * a], P2 * a * a), we.LinearMeasurement(C * (b / a), R * b * b))
    assert res.status == "optimal"
    np.testing.assert_allclose(res.H * (b / a), unit.H, rtol=1e-7)
    np.testing.assert_allclose(res.objective / (a * a), unit.objective, rtol=1e-7)
    np.testing.assert_allclose(res.reference_objective / (a * a), unit.reference_objective, rtol=1e-12)
    mix = we.GaussianMixture([0.5, 0.5], [[1.0, 2.0], [0.0, 0.0]], [P2, 2 * P2])
    unit_bound = we.solve_gsf_bound(mix, we.LinearMeasurement(C, R))
    bound = we.solve_gsf_bound(we.GaussianMixture(mix.weights, mix.means * a, mix.covs * a * a),
                               we.LinearMeasurement(C * (b / a), R * b * b))
    np.testing.assert_allclose(bound.H * (b / a), unit_bound.H, rtol=1e-7)
    np.testing.assert_allclose(bound.objective / (a * a), unit_bound.objective, rtol=1e-7)


def test_an_optimal_status_with_a_wrong_objective_is_refused(monkeypatch):
    from wasserstein_est.errors import SolverFailedError
    from wasserstein_est.programs import linear_map

    real = linear_map.LinearMapW2Program.solve

    def off(self, *args, **kwargs):  # a solver that says "optimal" 1e-3 above the optimum
        out = real(self, *args, **kwargs)
        return {**out, "objective": out["objective"] * (1 + 1e-3)}

    monkeypatch.setattr(linear_map.LinearMapW2Program, "solve", off)
    with pytest.raises(SolverFailedError, match=r"status .optimal. .* \(relative gap 0.001 > 1e-06\); the answer is "
                                                "not used"):
        we.solve_kalman_w2(we.Gaussian([1.0, 2.0], P2), we.LinearMeasurement([[1.0, 0.5]], [[0.5]]))


@pytest.mark.parametrize("sP, sC, sR", [(1e-150, 1.0, 1.0), (1.0, 1e-150, 1e-300)])
def test_ngsf_reaches_the_analytic_optimum_at_extreme_scales(sP, sC, sR):
    # was "Solve_Succeeded" 13 % above the optimum at P ~ 1e-150 (and a fallback at C = 1e-150)
    from wasserstein_est.programs.ngsf import ngsf_update

    mix = we.GaussianMixture([0.5, 0.5], [[1.0, 2.0], [0.0, 0.5]], [P2 * sP, 2 * P2 * sP])
    meas = we.LinearMeasurement(np.array([[1.0, 0.5]]) * sC, [[0.5 * sR]])
    res = ngsf_update(mix, meas, [float(meas.C[0] @ mix.means[0]) + 0.3 * np.sqrt(sR)])
    value, _ = we.ngsf_analytic_optimum(mix, meas)
    assert res.success and not res.fallback
    assert abs(res.objective / value - 1.0) < 1e-6


def test_gain_update_at_extreme_scales_equals_exact_fractions():
    from fractions import Fraction

    def exact(P, C, R, H):  # (I - HC) P (I - HC)^T + H R H^T in rational arithmetic
        fr = lambda a: [[Fraction(float(v)) for v in r] for r in np.atleast_2d(a)]  # noqa: E731
        mm = lambda A, B: [[sum(A[i][k] * B[k][j] for k in range(len(B))) for j in range(len(B[0]))]  # noqa: E731
                           for i in range(len(A))]
        tr = lambda A: [list(r) for r in zip(*A)]  # noqa: E731
        HC = mm(fr(H), fr(C))
        G = [[Fraction(int(i == j)) - HC[i][j] for j in range(len(HC))] for i in range(len(HC))]
        X = mm(mm(G, fr(P)), tr(G))
        Y = mm(mm(fr(H), fr(R)), tr(fr(H)))
        return np.array([[float(a + b) for a, b in zip(r, q)] for r, q in zip(X, Y)])

    C, R, H = np.array([[1.0, 0.5]]), np.array([[0.5]]), np.array([[0.7], [-0.2]])
    for sP, sR, sH in [(1e-150, 1e150, 1.0), (1e-150, 1e150, 1e-150), (1e150, 1e-150, 1e-75), (1e-300, 1.0, 1e-150)]:
        post = we.gain_update(we.Gaussian([0.0, 0.0], P2 * sP), we.LinearMeasurement(C, R * sR), [0.0], H * sH)
        ref = exact(P2 * sP, C, R * sR, H * sH)
        assert np.max(np.abs(post.cov - ref) / np.abs(ref)) < 1e-12


@pytest.mark.parametrize("scale", [1e-300, 1e-150, 1e150, 1e300, 1e307])
def test_reduce_mixture_does_not_depend_on_units(scale):
    # reference: the unit-scale reduction (the merges are homogeneous, Runnalls' cost scale-free); at 1e300 the
    # 2 x 2 determinants overflowed (w2_cost 2.4e142 instead of 0.64) and at 1e308 "this is a bug" was raised
    base = we.GaussianMixture([0.3, 0.3, 0.4], [[0.0, 0.0], [1.0, 1.0], [2.0, 0.0]],
                              np.stack([np.eye(2), 2 * np.eye(2), np.diag([1.0, 3.0])]))
    unit = we.reduce_mixture(base, 2)
    got = we.reduce_mixture(we.GaussianMixture(base.weights, base.means * np.sqrt(scale), base.covs * scale), 2)
    np.testing.assert_allclose(got.mixture.covs / scale, unit.mixture.covs, rtol=1e-14)
    np.testing.assert_allclose(got.mixture.weights, unit.mixture.weights, rtol=1e-14)
    np.testing.assert_allclose(got.w2_cost / np.sqrt(scale), unit.w2_cost, rtol=1e-9)


def test_reduce_and_batch_updates_beyond_float64_are_clear_errors():
    far = we.GaussianMixture([0.3, 0.3, 0.4], [[0.0, 0.0], [1e200, 1e200], [2e200, 0.0]], np.stack([np.eye(2)] * 3))
    with pytest.raises(ValueError, match="a merged component's covariance is beyond float64"):
        we.reduce_mixture(far, 2)
    meas = we.LinearMeasurement([[1.0, 0.0]], [[1.0]])
    for call in (lambda: we.kalman_update_batch(we.Gaussian([0.0, 0.0], 1e308 * np.eye(2)), meas, [[1.0], [2.0]]),
                 lambda: we.gsf_update_batch(we.GaussianMixture([0.5, 0.5], [[0.0, 0.0], [1.0, 0.0]],
                                                                [1e308 * np.eye(2)] * 2), meas, [[1.0], [2.0]])):
        with pytest.raises(ValueError, match=r"the update overflowed float64 \(the innovation covariance"):
            call()


@pytest.mark.parametrize("k", [1e-300, 1e-310, 1e-315])
def test_w2_mixture_on_subnormal_covariances(k):
    # reference: the unit-scale distance times sqrt(k) (the data scale exactly by powers of two inside)
    def pair(k):
        a = we.GaussianMixture([0.5, 0.5], [[0.0, 0.0], [np.sqrt(k), 0.0]], [np.eye(2) * k, np.diag([2.0, 1.0]) * k])
        b = we.GaussianMixture([0.3, 0.7], [[0.0, 0.0], [0.0, np.sqrt(k)]], [np.eye(2) * 3 * k, np.eye(2) * k])
        return a, b

    np.testing.assert_allclose(we.w2_mixture(*pair(k)) / np.sqrt(k), we.w2_mixture(*pair(1.0)), rtol=1e-9)


# -- runaways: time-varying linear models run the fast Kalman loop ---------------------------------------

def test_time_varying_linear_kalman_equals_the_step_by_step_loop():
    # reference: predict + kalman_step by hand, step by step (the general functions)
    rng = np.random.default_rng(7)
    T = 40
    F0, Q = np.array([[1.0, 0.1], [0.0, 1.0]]), 0.01 * np.eye(2)
    dyns = [we.LinearDynamics(F0 * (1 + 0.01 * np.sin(k)), Q * (1 + k % 3)) for k in range(T)]
    sensors = [we.LinearMeasurement([[1.0, 0.1 * (k % 2)]], [[0.5 + 0.1 * (k % 4)]]) for k in range(T)]
    ys = [None if k % 7 == 3 else rng.normal(size=1) for k in range(T)]
    prior = we.Gaussian([0.0, 1.0], np.eye(2))
    for dynamics, meas in ((dyns, sensors), (lambda k: dyns[k % 3], sensors), (dyns, lambda k: sensors[0])):
        run = we.run_filter(prior, dynamics, meas, ys)
        b, lls = prior, []
        for k in range(T):
            b = we.predict(b, dynamics[k] if isinstance(dynamics, list) else dynamics(k))
            if ys[k] is not None:
                step = we.kalman_step(b, meas[k] if isinstance(meas, list) else meas(k), ys[k])
                b = step.posterior
                lls.append(step.log_likelihood)
            else:
                lls.append(0.0)
            np.testing.assert_allclose(run.covs[k], b.cov, rtol=1e-12, atol=1e-15)
            np.testing.assert_allclose(run.means[k], b.mean, rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(run.log_likelihoods, lls, rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("mean", [1e12, 1e200])
def test_unscented_update_refuses_a_spread_below_the_means_resolution(mean):
    # at |x| = 1e200 the sigma points equalled the mean and the update returned the prior (91 % off);
    # reference for the resolvable case: the same update about the origin (the sensor is shift-covariant)
    meas = we.NonlinearMeasurement(lambda x: x[0] + 0.1 * x[1] ** 2, [[1.0]], 2)
    with pytest.raises(ValueError, match="the sigma points cannot resolve the spread"):
        we.kalman_update(we.Gaussian([mean, 0.0], np.eye(2)), meas, [mean])
    near = we.kalman_update(we.Gaussian([1e6, 0.0], np.eye(2)), meas, [1e6])
    origin = we.kalman_update(we.Gaussian([0.0, 0.0], np.eye(2)), meas, [0.0])
    np.testing.assert_allclose(near.cov, origin.cov, rtol=1e-9)
