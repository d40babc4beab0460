"""Issue 9 numerics: units, overflow, far measurements, PSD outputs, clear errors and size limits.

References are closed forms evaluated in NumPy (Kalman gain, tr P^+, the
nGSF optimum min_i tr P_i^+), exact rational arithmetic (fractions) for the
extreme-scale values, POT for the mixture-Wasserstein distance, and the
plain O(M^3) Runnalls loop (copied from the starting commit) for the
cached reduction.
"""

from fractions import Fraction
import math

import numpy as np
import ot
import pytest

import wasserstein_est as we
from wasserstein_est._validation import check_covariance
from wasserstein_est.programs import ngsf as ngsf_mod
from wasserstein_est.programs.mixture_w2 import LP_MAX_PAIRS, w2_mixture
from wasserstein_est.updates.reduction import reduce_mixture

I2 = np.eye(2)
LM = we.LinearMeasurement([[1.0, 0.0]], [[0.1]])
P0 = np.array([[2.0, 0.3], [0.3, 1.0]])
C0 = np.array([[1.0, 0.5]])
R0 = np.array([[0.4]])
SCALES = [1e-12, 1e-8, 1e-4, 1.0, 1e4, 1e8, 1e12]


def _mixture(rng, M, n=2, spread=3.0):
    A = rng.standard_normal((M, n, n))
    covs = A @ A.transpose(0, 2, 1) + 0.5 * np.eye(n)
    w = rng.uniform(0.2, 1.0, M)
    return we.GaussianMixture(w / w.sum(), spread * rng.standard_normal((M, n)), covs)


# --- programs do not depend on the units ------------------------------------------------------

@pytest.mark.parametrize("s", SCALES + [1e-150])
def test_kalman_program_is_scale_invariant(s):
    prior = we.Gaussian(np.array([1.0, -2.0]) * math.sqrt(s), P0 * s)
    meas = we.LinearMeasurement(C0, R0 * s)
    r = we.solve_kalman_w2(prior, meas)
    K = P0 @ C0.T / (C0 @ P0 @ C0.T + R0)  # closed form, eq. (H); the gain has no units
    trace_post = np.trace(P0 - K @ C0 @ P0) * s  # the optimum W2^2 = tr P^+
    assert r.status == "optimal"
    np.testing.assert_allclose(r.H, K, rtol=1e-9)
    np.testing.assert_allclose(r.G, np.eye(2) - K @ C0, rtol=1e-9, atol=1e-12)
    assert r.objective == pytest.approx(trace_post, rel=1e-9)


@pytest.mark.parametrize("s", SCALES + [1e-150])
def test_gsf_bound_program_is_scale_invariant(s):
    covs = np.stack([P0, 2 * I2])
    mix = we.GaussianMixture([0.4, 0.6], np.array([[0.0, 0.0], [1.0, 1.0]]) * math.sqrt(s), covs * s)
    r = we.solve_gsf_bound(mix, we.LinearMeasurement(C0, R0 * s))
    K = covs @ C0.T / (C0 @ covs @ C0.T + R0)
    np.testing.assert_allclose(r.H, K, rtol=1e-9)
    ref = sum(np.trace(P - k @ C0 @ P) for P, k in zip(covs, K)) * s
    assert r.objective == pytest.approx(ref, rel=1e-9)


@pytest.mark.parametrize("s", SCALES)
def test_ngsf_is_scale_invariant(s):
    covs = np.stack([P0, 2 * I2])
    mix = we.GaussianMixture([0.4, 0.6], np.array([[0.0, 0.0], [1.0, 1.0]]) * math.sqrt(s), covs * s)
    r = we.ngsf_update(mix, we.LinearMeasurement(C0, R0 * s), [0.0])
    K = covs @ C0.T / (C0 @ covs @ C0.T + R0)
    optimum = min(np.trace(P - k @ C0 @ P) for P, k in zip(covs, K)) * s  # all weight on one component
    assert r.success and not r.fallback
    assert r.objective == pytest.approx(optimum, rel=1e-9)


@pytest.mark.parametrize("s", SCALES + [1e-150, 1e150])
def test_w2_mixture_is_scale_invariant(s):
    a = we.GaussianMixture([0.3, 0.7], np.array([[0, 0], [1, 0]]) * math.sqrt(s), np.stack([I2, 2 * I2]) * s)
    b = we.GaussianMixture([0.6, 0.4], np.array([[0, 1], [1, 0]]) * math.sqrt(s), np.stack([I2, 0.5 * I2]) * s)
    ref = math.sqrt(ot.gmm.gmm_ot_loss(a.means / math.sqrt(s), b.means / math.sqrt(s), a.covs / s, b.covs / s,
                                       a.weights, b.weights))
    assert w2_mixture(a, a) == 0.0
    assert w2_mixture(a, b) / math.sqrt(s) == pytest.approx(ref, rel=1e-12)
    assert w2_mixture(a, b, method="lp") / math.sqrt(s) == pytest.approx(ref, rel=1e-9)


# --- overflow --------------------------------------------------------------------------------

def test_w2_without_overflow():
    assert we.w2_to_dirac(we.Gaussian([1e200, 0], I2)) == pytest.approx(1e200, rel=1e-15)
    # exact reference: sqrt(1e320 + 2) in rationals, 1e160 to float64
    exact = math.isqrt(10**320 + 2)
    assert we.w2_gaussian(we.Gaussian([1e160, 0], I2), we.Gaussian([0, 0], I2)) == pytest.approx(float(exact), rel=1e-15)
    assert we.w2_gaussian(we.Gaussian([0, 0], 1e308 * I2), we.Gaussian([0, 0], 1e308 * I2)) == 0.0
    # (sqrt(4e307) - sqrt(1e307))^2 * 2 = 2e307: W2 = sqrt(2e307)
    d = we.w2_gaussian(we.Gaussian([0, 0], 4e307 * I2), we.Gaussian([0, 0], 1e307 * I2))
    assert d == pytest.approx(math.sqrt(2e307), rel=1e-12)
    mix = we.GaussianMixture([0.5, 0.5], np.zeros((2, 2)), np.stack([1e308 * I2, I2]))
    one = we.GaussianMixture([1.0], [[0.0, 0.0]], [I2])
    # only coupling: 0.5 * W2^2(N(0, 1e308 I), N(0, I)) = 0.5 * 2 (1e154 - 1)^2
    assert w2_mixture(mix, one) == pytest.approx(1e154 - 1, rel=1e-12)


def test_renormalize_weights_near_float_max():
    with pytest.warns(we.RepairWarning if hasattr(we, "RepairWarning") else UserWarning):
        g = we.GaussianMixture([1e308, 1e308], np.zeros((2, 2)), np.stack([I2, I2]), renormalize=True)
    assert list(g.weights) == [0.5, 0.5]


@pytest.mark.parametrize("value, match", [
    (np.array([1 + 5j, 0]), "mean must be real; got a complex"),
    (np.array([True, False]), "mean must be numeric; got a boolean"),
    (np.array(["1", "0"]), "mean must be a numeric array; got dtype"),
    ([10**400, 0], "mean has an entry too large for float64"),
    ([1, "a"], "mean must be a numeric array"),
    ([], "mean must not be empty"),
])
def test_gaussian_mean_dtypes_refused(value, match):
    with pytest.raises(ValueError, match=match):
        we.Gaussian(value, I2 if len(value) else np.zeros((0, 0)))


def test_complex_covariance_and_measurement_refused():
    with pytest.raises(ValueError, match="cov must be real"):
        we.Gaussian([0, 0], I2 + 0j)
    with pytest.raises(ValueError, match="y must be real"):
        we.kalman_update(we.Gaussian([0, 0], I2), LM, np.array([1 + 1j]))
    with pytest.raises(ValueError, match="C must not be empty"):
        we.LinearMeasurement(np.zeros((1, 0)), [[1.0]])


# --- PSD outputs -----------------------------------------------------------------------------

def _cond_1e16_prior(rng):
    Q, _ = np.linalg.qr(rng.standard_normal((2, 2)))
    P = Q @ np.diag([1.0, 1e-16]) @ Q.T
    return we.Gaussian(rng.standard_normal(2), 0.5 * (P + P.T))


def test_joseph_posterior_passes_the_psd_check_at_cond_1e16():
    meas = we.LinearMeasurement([[1.0, 1.0]], [[1e-16]])
    for seed in range(300):
        post = we.kalman_update(_cond_1e16_prior(np.random.default_rng(seed)), meas, [1.0])
        check_covariance(post.cov, "posterior")  # raises if indefinite


def test_standard_form_refuses_an_indefinite_result():
    meas = we.LinearMeasurement([[1.0, 1.0]], [[1e-16]])
    raised = 0
    for seed in range(100):
        try:
            post = we.kalman_update(_cond_1e16_prior(np.random.default_rng(seed)), meas, [1.0],
                                    covariance_form="standard")
        except ValueError as exc:
            assert "covariance_form='joseph'" in str(exc)
            raised += 1
        else:
            check_covariance(post.cov, "posterior")
    assert raised > 0  # the case of the issue does occur, and is refused


def test_unscented_posterior_passes_the_psd_check_at_cond_1e16():
    meas = we.NonlinearMeasurement(lambda x: x[0] + x[1] + 0.1 * x[0] ** 2, [[1e-16]], 2)
    for seed in range(60):
        prior = _cond_1e16_prior(np.random.default_rng(seed))
        post = we.kalman_update(prior, meas, [1.0], linearization="unscented")
        check_covariance(post.cov, "posterior")
        mix = we.GaussianMixture([1.0], prior.mean[None], prior.cov[None])
        check_covariance(we.gsf_update(mix, meas, [1.0]).covs, "posterior")


# --- far measurements ------------------------------------------------------------------------

def test_gsf_weights_far_from_two_equally_likely_components():
    P = np.array([[1.0, 0.5], [0.5, 1.0]])
    mix = we.GaussianMixture([0.3, 0.7], [[-1.0, 1.0], [1.0, -1.0]], np.stack([P, P]))
    meas = we.LinearMeasurement(I2, P)  # S = 2P is symmetric under swapping the axes
    for dist in (1e4, 1e8, 1e12):
        np.testing.assert_allclose(we.gsf_update(mix, meas, [dist, dist]).weights, [0.3, 0.7], rtol=1e-8)
    with pytest.raises(ValueError, match="y is beyond float64's reach"):
        we.gsf_update(mix, meas, [1e150, 1e150])
    with pytest.raises(ValueError, match="y is beyond float64's reach"):
        we.gsf_update(mix, meas, [1e160, 1e160])


def test_gsf_update_batch_keeps_the_weights_of_far_measurements():
    """The batch gives gsf_update's weights at every distance (it was [0.5, 0.5] at 1e10 sigma, not [0, 1])."""
    mix = we.GaussianMixture([0.3, 0.7], [[0.0, 0.0], [1e-7, 0.0]], np.stack([I2, I2]))
    meas = we.LinearMeasurement(I2, 0.1 * I2)
    Y = np.array([[d, 0.0] for d in (1e2, 1e4, 1e6, 1e8, 1e10)])
    # exact: log(w1 / w0) = log(7 / 3) + (x1 - x0) (2 y - x0 - x1) / (2 S), S = 1.1
    exact = np.log(7 / 3) + 1e-7 * (2 * Y[:, 0] - 1e-7) / 2.2
    for post, ref, log_ratio in zip(we.gsf_update_batch(mix, meas, Y), [we.gsf_update(mix, meas, y) for y in Y],
                                    exact):
        np.testing.assert_allclose(post.weights, ref.weights, rtol=1e-12, atol=1e-300)
        np.testing.assert_allclose(post.weights[1], 1 / (1 + np.exp(-log_ratio)), rtol=1e-6)
    P = np.array([[1.0, 0.5], [0.5, 1.0]])
    two = we.GaussianMixture([0.3, 0.7], [[-1.0, 1.0], [1.0, -1.0]], np.stack([P, P]))
    with pytest.raises(ValueError, match="y is beyond float64's reach"):
        we.gsf_update_batch(two, we.LinearMeasurement(I2, P), [[0.0, 0.0], [1e150, 1e150]])


def test_far_measurement_log_likelihood_matches_exact_rational():
    step = we.kalman_step(we.Gaussian([0.0, 0.0], I2), LM, [1e100])
    # log N(1e100; 0, 1.1) = -(1e200 / 1.1) / 2 - log(2 pi 1.1) / 2, the first term exact in rationals
    exact = float(-Fraction(10**200) / Fraction(11, 10) / 2) - 0.5 * math.log(2 * math.pi * 1.1)
    assert step.log_likelihood == pytest.approx(exact, rel=1e-15)


def test_mixture_noise_far_measurement_with_zero_weights():
    mix = we.GaussianMixture([0.2, 0.5, 0.3], [[0, 0], [1, 0], [-2, 0]], np.stack([I2, 0.5 * I2, 2 * I2]))
    noise = we.GaussianMixture([0.9, 0.1], np.zeros((2, 1)), np.array([[[0.1]], [[2.0]]]))
    step = we.mixture_noise_update(mix, LM, noise, [50.0], max_components=3)
    exact = step.exact_posterior
    assert step.posterior.n_components <= 3
    assert step.posterior.weights.sum() == pytest.approx(1.0, abs=1e-15)
    # merging keeps the first two moments of the (positive-weight part of the) exact posterior
    np.testing.assert_allclose(step.posterior.mean, exact.mean, rtol=1e-9)


# --- reduction: cached Runnalls equals the plain loop ----------------------------------------

def _plain_runnalls(w, mu, P, max_components):
    """The O(M^3) loop of the starting commit (f138370), kept as the reference."""
    w, mu, P = w / w.sum(), mu.copy(), P.copy()  # reduce_mixture renormalizes after pruning, as it did
    while w.shape[0] > max_components:
        i, j = np.triu_indices(w.shape[0], 1)
        wi, wj = w[i], w[j]
        wij = wi + wj
        m = (wi[:, None] * mu[i] + wj[:, None] * mu[j]) / wij[:, None]
        d = mu[i] - mu[j]
        C = (wi[:, None, None] * P[i] + wj[:, None, None] * P[j]) / wij[:, None, None] + (
            (wi * wj / wij**2)[:, None, None] * d[:, :, None] * d[:, None, :])
        C = 0.5 * (C + np.swapaxes(C, -1, -2))
        logdet = np.linalg.slogdet(P)[1]
        cost = 0.5 * (wij * np.linalg.slogdet(C)[1] - wi * logdet[i] - wj * logdet[j])
        k = int(np.argmin(cost))
        a, b = i[k], j[k]
        w[a], mu[a], P[a] = wij[k], m[k], C[k]
        w, mu, P = np.delete(w, b), np.delete(mu, b, axis=0), np.delete(P, b, axis=0)
    return w / w.sum(), mu, P


@pytest.mark.parametrize("seed, M, L, n", [(0, 12, 3, 2), (1, 30, 5, 2), (2, 25, 1, 3), (3, 40, 10, 1), (4, 8, 7, 2)])
def test_cached_reduction_equals_the_plain_loop(seed, M, L, n):
    mix = _mixture(np.random.default_rng(seed), M, n)
    red = reduce_mixture(mix, L, cost_metric=False)
    w, mu, P = _plain_runnalls(mix.weights, mix.means, mix.covs, L)
    # the same merges; values to round-off (2 x 2 log-determinants in closed form instead of LU)
    np.testing.assert_allclose(red.mixture.weights, w, rtol=1e-13)
    np.testing.assert_allclose(red.mixture.means, mu, rtol=1e-12, atol=1e-13)
    np.testing.assert_allclose(red.mixture.covs, P, rtol=1e-12, atol=1e-13)


def test_reduction_with_tied_costs_breaks_ties_like_the_plain_loop():
    means = np.array([[0.0, 0], [1, 0], [2, 0], [3, 0], [4, 0], [5, 0]])
    mix = we.GaussianMixture(np.full(6, 1 / 6), means, np.stack([I2] * 6))
    red = reduce_mixture(mix, 2, cost_metric=False)
    w, mu, P = _plain_runnalls(mix.weights, mix.means, mix.covs, 2)
    np.testing.assert_allclose(red.mixture.means, mu, rtol=1e-13, atol=1e-14)


def test_reduction_drops_zero_weights():
    red = reduce_mixture(we.GaussianMixture([0, 0, 1], np.zeros((3, 2)), np.stack([I2] * 3)), 2)
    assert red.mixture.n_components == 1 and red.n_pruned == 2
    np.testing.assert_array_equal(red.mixture.covs[0], I2)
    assert red.w2_cost == 0.0  # the same distribution


@pytest.mark.slow
def test_reduction_at_the_documented_size():
    mix = _mixture(np.random.default_rng(5), 1000)
    red = reduce_mixture(mix, 10)
    assert red.mixture.n_components == 10 and red.n_merged == 990
    np.testing.assert_allclose(red.mixture.mean, mix.mean, atol=1e-9)  # merges preserve the mean
    np.testing.assert_allclose(red.mixture.cov, mix.cov, rtol=1e-9)  # and the covariance


@pytest.mark.slow
def test_mixture_noise_update_at_the_documented_size():
    mix = _mixture(np.random.default_rng(6), 1000)
    noise = we.GaussianMixture([0.9, 0.1], np.zeros((2, 1)), np.array([[[0.1]], [[2.0]]]))
    step = we.mixture_noise_update(mix, LM, noise, [0.3], max_components=10)
    assert step.posterior.n_components == 10
    np.testing.assert_allclose(step.posterior.mean, step.exact_posterior.mean, atol=1e-9)


# --- mixture W2: POT fast path vs the LP -----------------------------------------------------

@pytest.mark.parametrize("seed, Ma, Mb", [(0, 3, 4), (1, 6, 6), (2, 10, 7)])
def test_w2_mixture_emd_and_lp_agree(seed, Ma, Mb):
    rng = np.random.default_rng(seed)
    a, b = _mixture(rng, Ma), _mixture(rng, Mb)
    ref = ot.gmm.gmm_ot_loss(a.means, b.means, a.covs, b.covs, a.weights, b.weights)
    d_emd, plan = w2_mixture(a, b, return_plan=True)
    assert d_emd**2 == pytest.approx(ref, rel=1e-12)
    np.testing.assert_allclose(plan.sum(axis=1), a.weights, atol=1e-12)
    assert w2_mixture(a, b, method="lp") ** 2 == pytest.approx(ref, rel=1e-8)


def test_w2_mixture_lp_size_guard_and_method():
    rng = np.random.default_rng(0)
    a = _mixture(rng, 60)
    with pytest.raises(ValueError, match=f"method='lp' is limited to M_a \\* M_b <= {LP_MAX_PAIRS}"):
        w2_mixture(a, a, method="lp")
    with pytest.raises(ValueError, match="method must be one of"):
        w2_mixture(a, a, method="sinkhorn")


@pytest.mark.slow
def test_w2_mixture_1000_by_1000():
    rng = np.random.default_rng(1)
    a, b = _mixture(rng, 1000), _mixture(rng, 1000)
    ref = ot.gmm.gmm_ot_loss(a.means, b.means, a.covs, b.covs, a.weights, b.weights)
    assert w2_mixture(a, b) ** 2 == pytest.approx(ref, rel=1e-10)


# --- nGSF: arguments and size limits ---------------------------------------------------------

MIX2 = we.GaussianMixture([0.5, 0.5], [[0, 0], [1, 0]], np.stack([I2, I2]))


@pytest.mark.parametrize("kwargs, match", [
    (dict(tol=-1, method="slsqp"), "tol must be a finite number > 0; got -1"),
    (dict(tol=float("nan")), "tol must be a finite number > 0"),
    (dict(max_iter=-3), "max_iter must be a positive integer; got -3"),
    (dict(max_iter=2.5), "max_iter must be a positive integer; got 2.5"),
    (dict(solver="ipopt"), "solver must be a prebuilt NGSFSolver or None; got str"),
])
def test_ngsf_argument_errors_print_nothing(kwargs, match, capfd):
    with pytest.raises(ValueError, match=match):
        we.ngsf_update(MIX2, LM, [1.0], **kwargs)
    out, err = capfd.readouterr()
    assert out == "" and err == ""


@pytest.mark.parametrize("method, M, n, m", [("ipopt", 5, 20, 20), ("ipopt", 3001, 1, 1),
                                             ("sqpmethod", 200, 2, 1), ("slsqp", 100, 2, 1)])
def test_ngsf_size_guards(method, M, n, m):
    with pytest.raises(ValueError, match=f"nGSF with method='{method}' is limited to"):
        ngsf_mod.check_problem_size(M, n, m, method)


@pytest.mark.slow
def test_ngsf_ipopt_at_the_largest_documented_size():
    mix = _mixture(np.random.default_rng(7), 1000)
    r = we.ngsf_update(mix, LM, [0.3])
    optimum, _ = we.ngsf_analytic_optimum(mix, LM)
    assert r.success
    assert r.objective == pytest.approx(optimum, rel=1e-6)


# --- clear errors ----------------------------------------------------------------------------

def test_update_overflow_is_a_value_error():
    with pytest.raises(ValueError, match="the update overflowed float64"):
        we.kalman_update(we.Gaussian([0, 0], 1e308 * I2), LM, [1.0])
    with pytest.raises(ValueError, match="H is too large for float64"):
        we.gain_update(we.Gaussian([0, 0], I2), LM, [1.0], [[1e200], [0.0]])
    with pytest.raises(ValueError, match="y is beyond float64's reach"):
        we.kalman_update(we.Gaussian([0, 0], I2), LM, [1e160])


def test_subnormal_covariances():
    # P = R = 1e-310 (subnormal): K = 1/2, x+ = y / 2, P+ = P R / (P + R) = 5e-311; 1 / S alone would overflow.
    sub = we.LinearMeasurement([[1.0, 0.0]], [[1e-310]])
    post = we.kalman_update(we.Gaussian([0, 0], 1e-310 * I2), sub, [1e-305])
    # subnormals near 1e-310 carry ~13 significant digits
    np.testing.assert_allclose(post.mean, [5e-306, 0.0], rtol=1e-9)
    np.testing.assert_allclose(np.diag(post.cov), [5e-311, 1e-310], rtol=1e-9)
    check_covariance(post.cov, "posterior")


@pytest.mark.parametrize("call, match", [
    (lambda: we.reduce_mixture(we.Gaussian([0, 0], I2), 1), "mixture must be a GaussianMixture; got Gaussian"),
    (lambda: we.reduce_mixture(MIX2, 1, prune_below="0.1"), "prune_below must be a number in \\[0, 1\\); got str"),
    (lambda: we.solve_kalman_w2(None, LM), r"prior must be a Gaussian \(wasserstein_est.Gaussian\); got NoneType"),
    (lambda: we.solve_kalman_w2(we.Gaussian([0, 0], I2), LM, estimate_cov=np.eye(2)[None]),
     "estimate_cov must have shape \\(2, 2\\)"),
    (lambda: we.kalman_update(we.Gaussian([0, 0], I2), LM, [1.0], linearization="bogus"),
     "linearization must be one of first-order, unscented; got 'bogus'"),
    (lambda: we.gsf_update(MIX2, LM, [1.0], linearization="bogus"), "linearization must be one of"),
    (lambda: we.mixture_noise_update(MIX2, LM, we.GaussianMixture([1.0], [[0.0]], [[[1.0]]]), [1.0],
                                     prune_below=0.1), "prune_below=0.1 needs max_components"),
    (lambda: we.NonlinearMeasurement(lambda x: x[0], [[1.0]], 10**20), "dim_state must be at most"),
    (lambda: we.NonlinearMeasurement(lambda x: x[0], [[1.0]], 2, jacobian=3), "jacobian must be callable"),
])
def test_clear_errors(call, match):
    with pytest.raises(ValueError, match=match):
        call()


def test_kalman_program_with_a_huge_mean_does_not_blame_cross_moment():
    r = we.solve_kalman_w2(we.Gaussian([1e200, 0], I2), LM)
    K = np.array([[1.0 / 1.1], [0.0]])
    np.testing.assert_allclose(r.H, K, rtol=1e-9, atol=1e-12)
    assert r.extras["centred"]


def test_jacobian_of_the_wrong_shape():
    meas = we.NonlinearMeasurement(lambda x: np.array([x[0], x[1]]), np.eye(2), 3,
                                   jacobian=lambda x: np.zeros(3))
    with pytest.raises(ValueError, match="jacobian must return an array of shape \\(2, 3\\)"):
        we.kalman_update(we.Gaussian(np.zeros(3), np.eye(3)), meas, [0.0, 0.0], linearization="first-order")


def test_g_that_is_not_finite():
    meas = we.NonlinearMeasurement(lambda x: 1.0 / x[0], [[1.0]], 2)
    with pytest.raises(ValueError, match="g is not finite at x\\[1\\]"):
        meas.g(np.array([[1.0, 0.0], [0.0, 0.0]]))
