"""The ensemble family against independent references: HiGHS LPs, the Kalman filter,
brute-force likelihoods, DAPPER's analysis (when installed) and closed forms."""

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from scipy.optimize import linprog
from scipy.stats import multivariate_normal

import wasserstein_est as we
from wasserstein_est.updates.ensemble.etpf import exact_coupling, sinkhorn_coupling, squared_distances
from wasserstein_est.updates.ensemble.hybrid import ALPHA_TOL, _log_c, adaptive_alpha
from wasserstein_est.updates.ensemble.pf import jitter_factor, scott_bandwidth, systematic_resample, weighted_spread


def cloud(N=30, n=3, seed=0, scale=1.0):
    return scale * np.random.default_rng(seed).normal(size=(N, n))


def highs_coupling(w, M):
    """The transport LP solved by HiGHS (scipy.optimize.linprog): rows sum to w, columns to 1/N."""
    N = w.shape[0]
    A_rows = np.kron(np.eye(N), np.ones((1, N)))
    A_cols = np.kron(np.ones((1, N)), np.eye(N))
    res = linprog(M.ravel(), A_eq=np.vstack([A_rows, A_cols]), b_eq=np.concatenate([w, np.full(N, 1 / N)]),
                  bounds=(0, None), method="highs")
    assert res.status == 0
    return res.x.reshape(N, N), res.fun


SENSOR = we.LinearMeasurement([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], np.diag([0.4, 0.9]))


# --- the type -------------------------------------------------------------------------------

def test_moments_match_numpy_weighted_covariance():
    X = cloud(20, 3, 1)
    w = np.random.default_rng(2).dirichlet(np.ones(20))
    ens = we.Ensemble(X, w)
    np.testing.assert_allclose(ens.mean, np.average(X, axis=0, weights=w), rtol=1e-14)
    # numpy's aweights covariance with ddof=1 is the reliability-weighted unbiased one
    np.testing.assert_allclose(ens.cov, np.cov(X.T, aweights=w, ddof=1), rtol=1e-12)
    assert ens.effective_size == pytest.approx(1 / np.sum(w**2), rel=1e-14)
    assert not ens.uniform and we.Ensemble(X).uniform


@pytest.mark.parametrize("members, weights, match", [
    ([[1.0, 2.0]], None, "at least two members"),
    ([[1.0, np.nan], [0.0, 0.0]], None, r"members must be finite; members\[0, 1\]"),
    ([[1.0], [2.0]], [0.5, 0.6], "must sum to one"),
    ([[1.0], [2.0]], [1.5, -0.5], "non-negative"),
    ([[1.0], [2.0]], [1.0], "2 entries"),
    ([1.0, 2.0], None, r"members must be a 2-D array of shape \(N, n\)"),
])
def test_bad_ensembles_are_refused_naming_the_argument(members, weights, match):
    with pytest.raises(ValueError, match=match):
        we.Ensemble(members, weights)


# --- the ETPF's coupling ------------------------------------------------------------------------

@pytest.mark.parametrize("seed", range(5))
def test_exact_coupling_equals_highs_lp(seed):
    X = cloud(25, 3, seed)
    w = np.random.default_rng(seed + 10).dirichlet(np.full(25, 0.3))
    M = squared_distances(X)
    T, status = exact_coupling(w, M)
    assert status == "ok"
    _, fun = highs_coupling(w, M / M.max())
    assert np.sum(T * M / M.max()) == pytest.approx(fun, rel=1e-9, abs=1e-12)
    np.testing.assert_allclose(T.sum(axis=1), w, atol=1e-12)
    np.testing.assert_allclose(T.sum(axis=0), 1 / 25, atol=1e-12)


@pytest.mark.parametrize("seed", range(3))
def test_exact_coupling_with_negligible_weights_equals_highs_lp(seed):
    # most members carry weights of 1e-300..1e-17 (left out of the LP); the optimum is HiGHS's on the full LP
    rng = np.random.default_rng(seed + 20)
    X = cloud(40, 3, seed)
    w = 10.0 ** rng.uniform(-300, -17, size=40)
    w[rng.choice(40, 6, replace=False)] = rng.dirichlet(np.ones(6))
    w /= w.sum()
    M = squared_distances(X)
    T, status = exact_coupling(w, M)
    assert status == "ok"
    _, fun = highs_coupling(w, M / M.max())
    assert np.sum(T * M / M.max()) == pytest.approx(fun, rel=1e-9, abs=1e-14)
    np.testing.assert_allclose(T.sum(axis=0), 1 / 40, atol=1e-15)
    np.testing.assert_allclose((40 * T.T @ X).mean(axis=0), w @ X, atol=1e-12)


def test_cvxpy_lp_equals_the_network_simplex():
    X = cloud(12, 2, 3)
    step_exact = we.etpf_update(we.Ensemble(X), we.LinearMeasurement([[1.0, 0.0]], [[0.5]]), [0.7])
    step_lp = we.etpf_update(we.Ensemble(X), we.LinearMeasurement([[1.0, 0.0]], [[0.5]]), [0.7], method="cvxpy")
    M = squared_distances(X)
    # equal optimal cost (the plan may not be unique), equal analysis mean (exact in both)
    assert np.sum(step_lp.coupling * M) == pytest.approx(np.sum(step_exact.coupling * M), rel=1e-7)
    np.testing.assert_allclose(step_lp.posterior.mean, step_exact.posterior.mean, atol=1e-9)


def test_cvxpy_coupling_is_refused_for_large_ensembles():
    with pytest.raises(ValueError, match="method='cvxpy' is for small ensembles"):
        we.etpf_update(we.Ensemble(cloud(60, 3)), SENSOR, [0.0, 0.0], method="cvxpy")


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), N=st.integers(2, 40), scale=st.sampled_from([1e-6, 1.0, 1e4]),
       y0=st.floats(-3, 3))
def test_analysis_mean_is_the_importance_weighted_mean(seed, N, scale, y0):
    X = cloud(N, 3, seed, scale)
    meas = we.LinearMeasurement([[1.0, 0.0, 0.0]], [[scale**2 * 0.5]])
    step = we.etpf_update(we.Ensemble(X), meas, [scale * y0])
    np.testing.assert_allclose(step.posterior.mean, step.weights @ X, rtol=1e-10, atol=1e-12 * scale)
    assert step.posterior.uniform


def test_weights_equal_brute_force_bayes():
    X = cloud(15, 3, 4)
    prior_w = np.random.default_rng(5).dirichlet(np.ones(15))
    y = np.array([0.3, -0.2])
    step = we.etpf_update(we.Ensemble(X, prior_w), SENSOR, y)
    lik = np.array([multivariate_normal(SENSOR.C @ x, SENSOR.R).pdf(y) for x in X])
    np.testing.assert_allclose(step.weights, prior_w * lik / np.sum(prior_w * lik), rtol=1e-12)
    assert step.log_likelihood == pytest.approx(np.log(np.sum(prior_w * lik)), rel=1e-12)
    assert step.effective_size == pytest.approx(1 / np.sum(step.weights**2))


def test_sinkhorn_converges_to_the_exact_coupling():
    X = cloud(30, 3, 6)
    w = np.random.default_rng(7).dirichlet(np.ones(30))
    M = squared_distances(X)
    T_exact, _ = exact_coupling(w, M)
    cost_exact = np.sum(T_exact * M)
    gaps = []
    for eps in (1e-1, 1e-2, 1e-3):
        T, status = sinkhorn_coupling(w, M, eps)
        assert status == "ok"
        np.testing.assert_allclose(T.sum(axis=1), w, atol=1e-12)  # the last half-step is on the rows
        gaps.append(np.sum(T * M) - cost_exact)
    assert gaps[0] > gaps[1] > gaps[2] >= -1e-12
    assert gaps[2] < 2e-3 * cost_exact


def test_sinkhorn_survives_weights_near_underflow():
    X = cloud(20, 2, 8)
    w = np.full(20, 1e-200)
    w[3] = 1.0
    w /= w.sum()
    T, status = sinkhorn_coupling(w, squared_distances(X), 0.01)
    assert status == "ok" and np.all(np.isfinite(T))
    np.testing.assert_allclose(T.sum(axis=1), w, atol=1e-12)


def test_far_measurement_gives_a_degenerate_status_not_nan():
    X = cloud(20, 3, 9)
    step = we.etpf_update(we.Ensemble(X), SENSOR, [1e4, -1e4])
    assert step.status == "degenerate"
    assert np.all(np.isfinite(step.posterior.members))
    assert step.effective_size == pytest.approx(1.0)


def test_second_order_correction_matches_the_weighted_covariance():
    X = cloud(20, 2, 10)
    meas = we.LinearMeasurement([[1.0, 0.0]], [[0.5]])
    step = we.etpf_update(we.Ensemble(X), meas, [0.6], second_order=True)
    assert step.status == "ok"
    w = step.weights
    weighted = (X - w @ X).T * w @ (X - w @ X)  # biased weighted covariance
    N = 20
    np.testing.assert_allclose(step.posterior.cov * (N - 1) / N, weighted, rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(step.posterior.mean, w @ X, atol=1e-10)
    plain = we.etpf_update(we.Ensemble(X), meas, [0.6])
    assert np.trace(plain.posterior.cov) < np.trace(step.posterior.cov)  # the first-order transform shrinks


def test_localization_with_an_unbounded_radius_is_the_global_etpf():
    X = cloud(15, 4, 11)
    meas = we.LinearMeasurement(np.eye(4), 0.5 * np.eye(4))
    loc = we.Localization(1e6, np.arange(4), np.arange(4))
    glob = we.etpf_update(we.Ensemble(X), meas, np.zeros(4))
    local = we.etpf_update(we.Ensemble(X), meas, np.zeros(4), localization=loc)
    np.testing.assert_allclose(local.posterior.members, glob.posterior.members, atol=1e-10)


def test_localized_etpf_equals_a_brute_force_per_variable_lp():
    """A finite radius on a ring: each variable's column equals N T_l^T x_l with T_l the HiGHS optimum of the
    LP whose weights and cost are built by hand, loop by loop, from the Gaspari-Cohn taper (Cheng-Reich 2015)."""
    N, n = 9, 6
    X = cloud(N, n, 21)
    R = np.diag([0.5, 0.8, 0.6, 0.7, 0.9, 0.4])
    meas = we.LinearMeasurement(np.eye(n), R)
    y = np.linspace(-0.6, 0.5, n)
    loc = we.Localization(1.2, np.arange(n), np.arange(n), domain=(n,))
    step = we.etpf_update(we.Ensemble(X), meas, y, localization=loc)
    for l in range(n):
        logw = np.zeros(N)
        M = np.zeros((N, N))
        for k in range(n):
            ring = min(abs(l - k), n - abs(l - k))
            rho = float(we.gaspari_cohn(ring, 1.2))
            logw -= 0.5 * rho * (y[k] - X[:, k]) ** 2 / R[k, k]
            M += rho * (X[:, None, k] - X[None, :, k]) ** 2
        w = np.exp(logw - logw.max())
        T, _ = highs_coupling(w / w.sum(), M / M.max())
        np.testing.assert_allclose(step.posterior.members[:, l], N * T.T @ X[:, l], atol=1e-8)


def test_rejuvenation_keeps_the_mean_and_adds_the_forecast_spread():
    X = cloud(200, 2, 12)
    meas = we.LinearMeasurement([[1.0, 0.0]], [[1e6]])  # uninformative: weights ~ uniform, T ~ I / N
    plain = we.etpf_update(we.Ensemble(X), meas, [0.0])
    rej = we.etpf_update(we.Ensemble(X), meas, [0.0], rejuvenation=0.5, rng=0)
    np.testing.assert_allclose(rej.posterior.mean, plain.posterior.mean, atol=1e-12)
    added = rej.posterior.cov - plain.posterior.cov
    assert np.trace(added) == pytest.approx(0.25 * np.trace(np.cov(X.T)), rel=0.25)


def test_analysis_rejuvenation_draws_with_the_weighted_covariance():
    # the regularized-PF choice: noise h * xi, xi_j = sum_i Z_ji sqrt(w_i / (1 - sum w^2)) (x_i - xbar_w),
    # centred, Z ~ N(0, 1) from the update's stream; by hand from the same seed, and its expected covariance is
    # h^2 P_w (the unbiased weighted covariance, DAPPER's raw_C12) times (N - 1)/N from the centring
    X = cloud(50, 2, 13)
    meas = we.LinearMeasurement([[1.0, 0.0]], [[0.3]])
    plain = we.etpf_update(we.Ensemble(X), meas, [0.5])
    rej = we.etpf_update(we.Ensemble(X), meas, [0.5], rejuvenation=0.4, rng=3, rejuvenation_cov="analysis")
    w = plain.weights
    Z = np.random.default_rng(3).standard_normal((50, 50))
    xi = Z @ (np.sqrt(w / (1 - w @ w))[:, None] * (X - np.average(X, axis=0, weights=w)))
    xi -= xi.mean(axis=0)
    np.testing.assert_allclose(rej.posterior.members - plain.posterior.members, 0.4 * xi, atol=1e-12)
    Pw = np.cov(X.T, aweights=w, ddof=0) / (1 - w @ w)
    draws = [we.etpf_update(we.Ensemble(X), meas, [0.5], rejuvenation=1.0, rng=k, rejuvenation_cov="analysis")
             for k in range(200)]
    noise = np.concatenate([d.posterior.members - plain.posterior.members for d in draws])
    np.testing.assert_allclose(noise.T @ noise / noise.shape[0], Pw * 49 / 50, atol=0.1 * np.abs(Pw).max())
    assert np.linalg.norm(Pw - np.cov(X.T)) > 0.3  # informative: the forecast covariance would fail the check


def test_analysis_rejuvenation_with_degenerate_weights_keeps_a_spread():
    # one member takes all the weight (R tiny, y on member 7): P_w would be 0 and the ensemble would collapse;
    # as DAPPER's raw_C12 the noise then takes the unweighted covariance (numpy's np.cov, ddof=1)
    X = cloud(50, 3, 5)
    meas = we.LinearMeasurement(np.eye(3), 1e-4 * np.eye(3))
    plain = we.etpf_update(we.Ensemble(X), meas, X[7])
    assert plain.status == "degenerate" and plain.weights.max() > 1 - 1e-10
    draws = [we.etpf_update(we.Ensemble(X), meas, X[7], rejuvenation=1.0, rng=k, rejuvenation_cov="analysis")
             for k in range(200)]
    noise = np.concatenate([d.posterior.members - plain.posterior.members for d in draws])
    C = np.cov(X.T)
    np.testing.assert_allclose(noise.T @ noise / noise.shape[0], C * 49 / 50, atol=0.1 * np.abs(C).max())


@pytest.mark.parametrize("kwargs, match", [
    ({"epsilon": 0.0, "method": "sinkhorn"}, "epsilon must be positive"),
    ({"rejuvenation_cov": "prior"}, "rejuvenation_cov must be one of forecast, analysis; got 'prior'"),
    ({"method": "simplex"}, "method must be one of exact, sinkhorn, cvxpy"),
    ({"rejuvenation": -0.1}, "rejuvenation must be non-negative"),
    ({"second_order": 1}, "second_order must be True or False"),
])
def test_bad_etpf_options(kwargs, match):
    with pytest.raises(ValueError, match=match):
        we.etpf_update(we.Ensemble(cloud(10, 3)), SENSOR, [0.0, 0.0], **kwargs)


def test_bad_measurement_and_prior():
    with pytest.raises(ValueError, match="y must have shape"):
        we.etpf_update(we.Ensemble(cloud(10, 3)), SENSOR, [0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="prior must be an Ensemble"):
        we.etpf_update(we.Gaussian(np.zeros(3), np.eye(3)), SENSOR, [0.0, 0.0])
    with pytest.raises(ValueError, match="state dimension"):
        we.etpf_update(we.Ensemble(cloud(10, 2)), SENSOR, [0.0, 0.0])


# --- the EnKF ---------------------------------------------------------------------------------

def test_square_root_enkf_is_the_kalman_update_of_the_ensemble_moments():
    X = cloud(40, 3, 13)
    y = np.array([0.5, -1.0])
    step = we.enkf_update(we.Ensemble(X), SENSOR, y)
    kf = we.kalman_step(we.Gaussian(X.mean(0), np.cov(X.T)), SENSOR, y)
    np.testing.assert_allclose(step.posterior.mean, kf.posterior.mean, rtol=1e-11)
    np.testing.assert_allclose(step.posterior.cov, kf.posterior.cov, rtol=1e-10, atol=1e-14)
    assert step.log_likelihood == pytest.approx(kf.log_likelihood, rel=1e-11)


def test_perturbed_observations_agree_with_kalman_in_the_large_ensemble_limit():
    X = np.random.default_rng(14).multivariate_normal(np.zeros(3), np.diag([1.0, 2.0, 0.5]), size=20000)
    y = np.array([0.5, -1.0])
    step = we.enkf_update(we.Ensemble(X), SENSOR, y, variant="pertobs", rng=1)
    kf = we.kalman_update(we.Gaussian(X.mean(0), np.cov(X.T)), SENSOR, y)
    np.testing.assert_allclose(step.posterior.mean, kf.mean, atol=2e-12)  # centred perturbations: mean exact
    np.testing.assert_allclose(step.posterior.cov, kf.cov, atol=0.03)  # sampling error ~ 1/sqrt(N)


@pytest.mark.parametrize("N, m", [(30, 3), (8, 3), (5, 6)])
def test_svd_and_eigendecomposition_forms_of_the_square_root_agree(N, m):
    from wasserstein_est.updates.ensemble import enkf

    rng = np.random.default_rng(N + m)
    Y, d = rng.normal(size=(N, m)), rng.normal(size=m)
    w, T = enkf.sqrt_transform(Y, d)
    G = Y @ Y.T + (N - 1) * np.eye(N)  # the module docstring's definitions, by brute force
    np.testing.assert_allclose(w, np.linalg.solve(G, Y @ d), rtol=1e-10, atol=1e-12)
    evals, V = np.linalg.eigh(G)
    np.testing.assert_allclose(T, np.sqrt(N - 1) * (V / np.sqrt(evals)) @ V.T, rtol=1e-10, atol=1e-12)


def test_letkf_with_an_unbounded_radius_is_the_etkf():
    X = cloud(12, 5, 15)
    meas = we.LinearMeasurement(np.eye(5), 0.3 * np.eye(5))
    y = np.linspace(-1, 1, 5)
    glob = we.enkf_update(we.Ensemble(X), meas, y)
    local = we.enkf_update(we.Ensemble(X), meas, y, localization=we.Localization(1e6, np.arange(5), np.arange(5)))
    np.testing.assert_allclose(local.posterior.members, glob.posterior.members, atol=1e-11)


def test_inflation_and_rotation_keep_the_mean():
    X = cloud(10, 3, 16)
    base = we.enkf_update(we.Ensemble(X), SENSOR, [0.0, 0.0])
    both = we.enkf_update(we.Ensemble(X), SENSOR, [0.0, 0.0], inflation=1.1, rotate=True, rng=3)
    np.testing.assert_allclose(both.posterior.mean, base.posterior.mean, atol=1e-12)
    np.testing.assert_allclose(both.posterior.cov, 1.21 * base.posterior.cov, rtol=1e-10)  # rotation keeps cov


def test_enkf_refuses_a_weighted_ensemble_and_pertobs_localization():
    w = np.full(10, 0.1)
    w[0], w[1] = 0.15, 0.05
    with pytest.raises(ValueError, match="unweighted ensemble"):
        we.enkf_update(we.Ensemble(cloud(10, 3), w), SENSOR, [0.0, 0.0])
    with pytest.raises(ValueError, match="localization is for variant='sqrt'"):
        we.enkf_update(we.Ensemble(cloud(10, 3)), SENSOR, [0.0, 0.0], variant="pertobs",
                       localization=we.Localization(2.0, np.arange(3), np.array([0, 2])))


def test_square_root_analysis_equals_dapper():
    da = pytest.importorskip("dapper.da_methods.ensemble")
    from dapper.tools.randvars import GaussRV

    X = cloud(10, 3, 17)
    R = np.diag([0.4, 0.9])
    y = np.array([0.2, 0.1])
    meas = we.LinearMeasurement([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], R)
    ours = we.enkf_update(we.Ensemble(X), meas, y).posterior.members
    theirs = da.EnKF_analysis(X.copy(), X @ meas.C.T, GaussRV(C=R), y, "Sqrt")
    np.testing.assert_allclose(ours, theirs, rtol=1e-10, atol=1e-12)


# --- the particle filter ---------------------------------------------------------------------------

def test_systematic_resampling_keeps_each_member_floor_or_ceil_of_n_w_times():
    w = np.random.default_rng(18).dirichlet(np.ones(50))
    idx = systematic_resample(w, np.random.default_rng(19))
    counts = np.bincount(idx, minlength=50)
    assert np.all(counts >= np.floor(50 * w)) and np.all(counts <= np.ceil(50 * w))
    assert np.all(np.diff(idx) >= 0)


@pytest.mark.parametrize("degenerate", [False, True])
def test_pf_pieces_equal_dappers_partfilt(degenerate, monkeypatch):
    """Our PF analysis is DAPPER's PartFilt step by step (dapper.da_methods.particle): the weights (reweight),
    the systematic indices for the same uniform draw (_resample 'Sys'), the duplicates jittered
    (mask_unique_of_sorted) and the jitter covariance reg^2 h^2 P_w (C12^T C12 of raw_C12 * reg * auto_bandw),
    also for degenerate weights, where both fall back to the unweighted covariance about the unweighted mean."""
    pa = pytest.importorskip("dapper.da_methods.particle")
    N, reg = 20, 2.4
    X = cloud(N, 3, 31, scale=3.0)
    meas = we.LinearMeasurement(np.eye(3), 2.0 * np.eye(3))
    y = X[4] if degenerate else np.array([0.4, -0.2, 0.3])
    if degenerate:
        meas = we.LinearMeasurement(np.eye(3), 1e-4 * np.eye(3))  # one member takes all the weight
    step = we.pf_update(we.Ensemble(X), meas, y, threshold=0.0)
    innovs = (y - X) / np.sqrt(np.diag(meas.R))
    w_d = pa.reweight(np.full(N, 1 / N), innovs=innovs)
    np.testing.assert_allclose(step.weights, w_d, rtol=1e-10, atol=1e-300)
    assert (w_d.max() > 1 - 1e-10) == degenerate
    C12 = reg * pa.auto_bandw(N, 3) * pa.raw_C12(X, w_d)
    assert scott_bandwidth(N, 3) == pa.auto_bandw(N, 3)
    np.testing.assert_allclose((reg * scott_bandwidth(N, 3)) ** 2 * weighted_spread(X, step.weights), C12.T @ C12,
                               rtol=1e-10)
    L = jitter_factor(X, step.weights, reg)
    np.testing.assert_allclose(L @ L.T, C12.T @ C12, rtol=1e-10, atol=1e-12)
    gen = np.random.default_rng(32)
    U = np.random.default_rng(32).random()  # the draw systematic_resample takes from gen
    monkeypatch.setattr(pa, "rng", type("Draw", (), {"random": lambda self: U})())  # DAPPER's U = rng.random()
    ours = systematic_resample(step.weights, gen)
    theirs = pa._resample(w_d, "Sys", N, N)
    np.testing.assert_array_equal(ours, theirs)
    np.testing.assert_array_equal((ours == np.roll(ours, 1)) | (ours == np.roll(ours, -1)),
                                  pa.mask_unique_of_sorted(theirs))


def test_pf_without_resampling_carries_the_bayes_weights():
    X = cloud(30, 3, 20)
    step = we.pf_update(we.Ensemble(X), SENSOR, [0.1, 0.2], threshold=0.0)
    lik = np.array([multivariate_normal(SENSOR.C @ x, SENSOR.R).pdf([0.1, 0.2]) for x in X])
    np.testing.assert_allclose(step.posterior.weights, lik / lik.sum(), rtol=1e-12)
    np.testing.assert_array_equal(step.posterior.members, X)
    assert step.status == "ok"


def test_pf_jitter_has_the_regularized_weighted_covariance():
    X = cloud(400, 2, 21)
    meas = we.LinearMeasurement([[1.0, 0.0]], [[1e8]])  # uninformative: uniform weights
    gen = np.random.default_rng(22)
    step = we.pf_update(we.Ensemble(X), meas, [0.0], regularization=2.0, jitter_duplicates_only=False, rng=gen)
    assert step.status == "resampled"
    h = 400 ** (-1 / 6)
    # resampling keeps every member once (uniform weights); the jitter adds (2 h)^2 P
    added = np.cov((step.posterior.members - X).T)
    np.testing.assert_allclose(added, (2 * h) ** 2 * np.cov(X.T), rtol=0.2, atol=0.02)


def test_bad_pf_options():
    with pytest.raises(ValueError, match=r"threshold must be in \[0, 1\]"):
        we.pf_update(we.Ensemble(cloud(10, 3)), SENSOR, [0.0, 0.0], threshold=1.5)
    with pytest.raises(ValueError, match="regularization must be non-negative"):
        we.pf_update(we.Ensemble(cloud(10, 3)), SENSOR, [0.0, 0.0], regularization=-1.0)


# --- the hybrid -------------------------------------------------------------------------------------

def test_hybrid_limits_are_the_etkf_and_the_etpf():
    X = cloud(20, 3, 23)
    y = [0.3, 0.1]
    np.testing.assert_allclose(we.hybrid_etpf_update(we.Ensemble(X), SENSOR, y, alpha=0.0).posterior.members,
                               we.enkf_update(we.Ensemble(X), SENSOR, y).posterior.members, atol=1e-12)
    np.testing.assert_allclose(we.hybrid_etpf_update(we.Ensemble(X), SENSOR, y, alpha=1.0).posterior.members,
                               we.etpf_update(we.Ensemble(X), SENSOR, y).posterior.members, atol=1e-12)


@pytest.mark.parametrize("alpha", [0.1, 0.5, 0.9])
def test_tempered_gaussian_constant(alpha):
    R = np.array([[0.7, 0.2], [0.2, 0.4]])
    y, h = np.array([0.3, -0.1]), np.array([-0.2, 0.4])
    lhs = alpha * multivariate_normal(h, R).logpdf(y)
    rhs = multivariate_normal(h, R / alpha).logpdf(y) + _log_c(alpha, 2, np.linalg.slogdet(R)[1])
    assert lhs == pytest.approx(rhs, rel=1e-12)


@pytest.mark.parametrize("alpha", [0.3, 0.8])
def test_hybrid_evidence_is_the_particle_evidence_and_near_the_exact_one(alpha):
    # Linear-Gaussian: both stages' evidences tend to the exact ones, so the product (with the
    # tempering constants c_alpha, c_{1-alpha}) tracks the ETPF's particle evidence at the same N;
    # leaving out the constants would be off by m/2 log(alpha (1 - alpha)) + ... (> 0.8 here).
    X = np.random.default_rng(24).multivariate_normal(np.zeros(3), np.eye(3), size=400)
    y = np.array([0.4, -0.3])
    exact = we.kalman_step(we.Gaussian(np.zeros(3), np.eye(3)), SENSOR, y).log_likelihood
    particle = we.etpf_update(we.Ensemble(X), SENSOR, y).log_likelihood
    hybrid = we.hybrid_etpf_update(we.Ensemble(X), SENSOR, y, alpha=alpha).log_likelihood
    assert hybrid == pytest.approx(particle, abs=0.02)
    assert hybrid == pytest.approx(exact, abs=0.1)  # Monte Carlo error at N = 400


def test_bad_alpha():
    with pytest.raises(ValueError, match=r"alpha must be in \[0, 1\]"):
        we.hybrid_etpf_update(we.Ensemble(cloud(10, 3)), SENSOR, [0.0, 0.0], alpha=1.2)
    with pytest.raises(ValueError, match=r"alpha must be a number in \[0, 1\] or 'adaptive'; got 'auto'"):
        we.hybrid_etpf_update(we.Ensemble(cloud(10, 3)), SENSOR, [0.0, 0.0], alpha="auto")
    for tau in (0.0, 1.5):
        with pytest.raises(ValueError, match="ess_target must be"):
            we.hybrid_etpf_update(we.Ensemble(cloud(10, 3)), SENSOR, [0.0, 0.0], alpha="adaptive", ess_target=tau)


def brute_force_ess(loglik, alphas):
    """N_eff / N of w ~ exp(alpha * loglik) on a grid of alphas, in plain linear arithmetic (max subtracted)."""
    E = np.exp(alphas[:, None] * (loglik - loglik.max())[None, :])
    return E.sum(axis=1) ** 2 / (E**2).sum(axis=1) / loglik.shape[0]


def sensor_loglik(X, y):
    return multivariate_normal(np.zeros(2), SENSOR.R).logpdf(np.asarray(y) - X @ SENSOR.C.T)


@pytest.mark.parametrize("scale, tau", [(1.0, 0.5), (3.0, 0.5), (3.0, 0.2), (6.0, 0.8)])
def test_adaptive_alpha_is_the_largest_meeting_the_target(scale, tau):
    # against a brute-force grid of 20001 alphas (scipy's log-densities, linear-domain ESS): the chosen alpha
    # is the grid's largest admissible one to the grid step plus the bisection tolerance, and meets the target
    X = cloud(60, 3, 40, scale)
    ll = sensor_loglik(X, [1.0, -0.5])
    grid = np.linspace(0.0, 1.0, 20001)
    ess = brute_force_ess(ll, grid)
    assert ess[-1] < tau  # the case needs tempering
    best = grid[ess >= tau].max()
    a = adaptive_alpha(np.full(60, -np.log(60)), ll, tau)
    assert abs(a - best) <= 1 / 20000 + ALPHA_TOL
    e_a, e_next = brute_force_ess(ll, np.array([a, a + ALPHA_TOL]))
    assert e_a >= tau * (1 - 1e-12) and e_next < tau


def test_adaptive_alpha_is_one_for_near_uniform_weights_and_the_step_records_it():
    X = cloud(30, 3, 41)
    flat = we.LinearMeasurement(SENSOR.C, 1e4 * SENSOR.R)  # N_eff / N ~ 1 - 1e-4
    ens, y = we.Ensemble(X), [0.2, 0.1]
    step = we.hybrid_etpf_update(ens, flat, y, alpha="adaptive", ess_target=0.9)
    assert step.alpha == 1.0
    np.testing.assert_allclose(step.posterior.members, we.etpf_update(ens, flat, y).posterior.members, atol=1e-12)


def test_adaptive_hybrid_is_the_fixed_hybrid_at_the_chosen_alpha():
    X = cloud(40, 3, 42, 3.0)
    ens, y = we.Ensemble(X), [1.0, -0.5]
    step = we.hybrid_etpf_update(ens, SENSOR, y, alpha="adaptive", ess_target=0.5, inflation=1.05, rotate=True,
                                 rejuvenation=0.1, rng=7)
    assert 0.0 < step.alpha < 1.0
    assert step.alpha == adaptive_alpha(np.log(ens.weights), sensor_loglik(X, y), 0.5)
    fixed = we.hybrid_etpf_update(ens, SENSOR, y, alpha=step.alpha, inflation=1.05, rotate=True, rejuvenation=0.1,
                                  rng=7)
    np.testing.assert_array_equal(step.posterior.members, fixed.posterior.members)
    assert step.log_likelihood == fixed.log_likelihood and fixed.alpha == step.alpha
    # the tempered ETPF stage's effective size is the target (to the bisection's tolerance)
    assert step.effective_size == pytest.approx(0.5 * 40, rel=1e-4)


def test_adaptive_hybrid_limit_at_a_full_target_is_the_etkf():
    # ess_target = 1 is met by uniform weights only: the bisection keeps alpha = 0, the ETKF exactly
    X = cloud(20, 3, 43)
    ens, y = we.Ensemble(X), [0.3, 0.1]
    step = we.hybrid_etpf_update(ens, SENSOR, y, alpha="adaptive", ess_target=1.0)
    assert step.alpha == 0.0
    np.testing.assert_array_equal(step.posterior.members, we.enkf_update(ens, SENSOR, y).posterior.members)


# --- prediction and the loop -------------------------------------------------------------------------

def test_predict_moves_every_member_and_draws_process_noise():
    dyn = we.LinearDynamics([[1.0, 0.1], [0.0, 1.0]], np.diag([0.5, 0.2]))
    X = cloud(20000, 2, 25)
    pred = we.predict(we.Ensemble(X), dyn, rng=0)
    noise = pred.members - X @ dyn.F.T
    np.testing.assert_allclose(np.cov(noise.T), dyn.Q, atol=0.02)
    quiet = we.lorenz63_dynamics(steps=3)
    Xl = cloud(5, 3, 26) + [0.0, 0.0, 25.0]
    np.testing.assert_array_equal(we.predict(we.Ensemble(Xl), quiet).members, quiet.f(Xl))
    with pytest.raises(ValueError, match="predicted member by member"):
        we.predict(we.Ensemble(X), dyn, method="exact")


def test_lorenz96_tendency_is_the_textbook_formula():
    from wasserstein_est.models.lorenz import lorenz96_tendency

    x = np.random.default_rng(27).normal(size=40)
    n = 40
    ref = np.array([(x[(i + 1) % n] - x[i - 2]) * x[i - 1] - x[i] + 8.0 for i in range(n)])
    np.testing.assert_allclose(lorenz96_tendency(x), ref, rtol=1e-14)


@pytest.mark.parametrize("update, N, options", [
    ("enkf", 30, {"inflation": 1.02}),
    ("pf", 100, {"regularization": 2.4, "threshold": 0.3}),  # DAPPER's suggested PartFilt(N=100, reg=2.4, NER=0.3)
    ("etpf", 30, {"rejuvenation": 0.3}),
    ("hybrid_etpf", 30, {"alpha": 0.3, "inflation": 1.02, "rejuvenation": 0.2}),
    ("hybrid_etpf", 30, {"alpha": "adaptive", "ess_target": 0.5, "inflation": 1.02, "rejuvenation": 0.1}),
])
def test_run_filter_tracks_lorenz63_and_is_reproducible(update, N, options):
    dyn = we.lorenz63_dynamics(dt=0.01, steps=25)
    meas = we.LinearMeasurement(np.eye(3), 2 * np.eye(3))
    rng = np.random.default_rng(28)
    x = np.array([1.509, -1.531, 25.46])
    truth, ys = [], []
    for _ in range(60):
        x = dyn.f(x[None])[0]
        truth.append(x)
        ys.append(x + rng.normal(scale=np.sqrt(2), size=3))
    truth = np.array(truth)
    x0 = np.array([1.509, -1.531, 25.46])
    prior = we.Ensemble(x0 + np.sqrt(2) * np.random.default_rng(29).normal(size=(N, 3)))
    run = we.run_filter(prior, dyn, meas, np.array(ys), update=update, rng=5, **options)
    again = we.run_filter(prior, dyn, meas, np.array(ys), update=update, rng=5, **options)
    np.testing.assert_array_equal(run.means, again.means)
    rmse = np.sqrt(np.mean((run.means[20:] - truth[20:]) ** 2))
    assert rmse < 1.5  # the observation noise is sqrt(2) = 1.41 per component: the filter beats the data
    assert np.isfinite(run.log_likelihood)


def test_ensemble_shape_errors_name_the_layout():
    # members are rows: a 1-D array and a transposed ensemble are told so, with the fix
    with pytest.raises(ValueError, match=r"members must be a 2-D array of shape \(N, n\).*got shape \(50,\)"):
        we.Ensemble(np.zeros(50))
    ens = we.Ensemble(np.random.default_rng(0).normal(size=(2, 50)))  # 2 "members" of dimension 50
    meas = we.LinearMeasurement([[1.0, 0.0]], [[0.1]])
    with pytest.raises(ValueError, match=r"members are its rows, shape \(N, n\) = \(2, 50\).*members.T"):
        we.etpf_update(ens, meas, [0.4])


def test_adaptive_alpha_on_a_weighted_prior_holds_it_to_its_own_effective_size():
    # a weighted prior can miss tau N at every alpha (its N_eff is low at alpha = 0); the target is then
    # tau N_eff(prior): met, checked against a brute-force grid, and the update runs (it raised via the ETKF)
    from wasserstein_est.updates.ensemble.hybrid import adaptive_alpha, log_effective_size

    rng = np.random.default_rng(4)
    X = rng.normal(size=(60, 2))
    w0 = rng.dirichlet(np.full(60, 0.1))
    meas = we.LinearMeasurement([[1.0, 0.0]], [[0.5]])
    loglik = -0.5 * (0.3 - X[:, 0]) ** 2 / 0.5
    lw0 = np.log(w0)
    assert np.exp(log_effective_size(lw0, loglik, 0.0)) < 0.5 * 60  # tau N out of reach at alpha = 0
    a = adaptive_alpha(lw0, loglik, 0.5)
    goal = np.log(0.5) + log_effective_size(lw0, loglik, 0.0)
    grid = np.linspace(0, 1, 2001)
    ok = grid[[log_effective_size(lw0, loglik, g) >= goal for g in grid]]
    assert a >= ok.max() - 1e-3 and log_effective_size(lw0, loglik, a) >= goal
    step = we.hybrid_etpf_update(we.Ensemble(X, w0), meas, [0.3], alpha="adaptive", ess_target=0.5)
    assert step.alpha == pytest.approx(a) and step.alpha > 0
