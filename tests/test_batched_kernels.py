"""The batched Kalman kernels (issue 20): closed forms for long stacks equal LAPACK and the guarded update,
the GSF's kernel path equals the guarded path, and trials share covariance parts by groups."""

import numpy as np
import pytest

import wasserstein_est as we
from wasserstein_est.updates import kalman
from wasserstein_est.updates.gsf import bayes_log_weights
from wasserstein_est.updates.kalman import covariance_part_batch, linear_update_batch, mean_part_batch


def _stack(rng, K, n, singular=()):
    A = rng.standard_normal((K, n, n))
    P = A @ np.swapaxes(A, 1, 2) + 0.3 * np.eye(n)
    for k in singular:  # rank one: Cholesky fails, the eigendecomposition factor takes over
        v = rng.standard_normal(n)
        P[k] = np.outer(v, v)
    return rng.standard_normal((K, n)), P


@pytest.mark.parametrize("m", [1, 2, 3, 4])
@pytest.mark.parametrize("n", [2, 4])
def test_long_stack_closed_forms_equal_lapack_and_the_guarded_update(m, n, monkeypatch):
    """K >= SMALL_STACK takes the entries-first column recursions; the same numbers (to round-off) as the
    LAPACK path of short stacks and as linear_update_batch, component by component, singular P included."""
    if m > n:
        pytest.skip("more measurements than states")
    rng = np.random.default_rng(10 * n + m)
    K = kalman.SMALL_STACK + 5
    means, covs = _stack(rng, K, n, singular=(3,))
    C, R = rng.standard_normal((m, n)), 0.4 * np.eye(m) + 0.05
    meas = we.LinearMeasurement(C, R)
    Y = rng.standard_normal((K, m))
    with np.errstate(all="ignore"):
        long = covariance_part_batch(covs, C, R, meas.R_factor)
        monkeypatch.setattr(kalman, "SMALL_STACK", 10**9)  # every stack short: LAPACK
        short = covariance_part_batch(covs, C, R, meas.R_factor)
    assert long.ok.all() and short.ok.all()
    for a, b in zip(long, short):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)
    pm, ll, maha, nu = mean_part_batch(means, Y, C, long)
    for k in range(K):  # the guarded reference (LAPACK solve, relative Mahalanobis) one component at a time
        ref = linear_update_batch(means[k:k + 1], covs[k:k + 1], C, R, Y[k])
        np.testing.assert_allclose(pm[k], ref.means[0], rtol=1e-11, atol=1e-12)
        np.testing.assert_allclose(long.post_covs[k], ref.covs[0], rtol=1e-11, atol=1e-12)
        np.testing.assert_allclose(ll[k], ref.log_likelihoods[0], rtol=1e-12, atol=1e-11)
        np.testing.assert_allclose(np.atleast_2d(long.gains[k]).reshape(n, m), ref.gains[0], rtol=1e-11, atol=1e-12)
    assert np.all(long.post_covs == np.swapaxes(long.post_covs, 1, 2))  # exactly symmetric


def test_long_stack_marks_what_it_cannot_take():
    """An innovation covariance that is not positive definite, or that needs rescaling, has ok False."""
    rng = np.random.default_rng(5)
    K, n = kalman.SMALL_STACK + 2, 2
    _, covs = _stack(rng, K, n)
    covs[4] = np.zeros((n, n))  # S = R, singular R below: not PD
    covs[7] *= 1e150  # S beyond the range that needs no rescaling
    C, R = np.eye(n), np.diag([1.0, 0.0])
    meas = we.LinearMeasurement(C, R)
    with np.errstate(all="ignore"):
        part = covariance_part_batch(covs, C, R, meas.R_factor)
    assert np.flatnonzero(~part.ok).tolist() == [4, 7]


def test_r_factor_is_computed_once_and_factors_r():
    meas = we.LinearMeasurement(np.eye(2), [[2.0, 0.5], [0.5, 1.0]])
    L = meas.R_factor
    assert L is meas.R_factor and not L.flags.writeable
    np.testing.assert_allclose(L, np.linalg.cholesky(meas.R), rtol=0, atol=0)
    singular = we.LinearMeasurement(np.eye(2), [[1.0, 1.0], [1.0, 1.0]])
    np.testing.assert_allclose(singular.R_factor @ singular.R_factor.T, singular.R, rtol=0, atol=1e-15)


def _guarded_gsf(prior, meas, y):
    """gsf_update by the guarded general path: linear_update_batch and the relative log-likelihoods."""
    b = linear_update_batch(prior.means, prior.covs, meas.C, meas.R, y)
    logw, _ = bayes_log_weights(prior.weights, b.relative_log_likelihoods)
    return np.exp(logw), b.means, b.covs


@pytest.mark.parametrize("M", [1, 10, 100])
@pytest.mark.parametrize("m", [1, 2, 3])
def test_gsf_update_kernel_path_equals_the_guarded_path(M, m):
    rng = np.random.default_rng(M + m)
    n = 3
    means, covs = _stack(rng, M, n)
    prior = we.GaussianMixture(rng.dirichlet(np.ones(M)), means, covs)
    meas = we.LinearMeasurement(rng.standard_normal((m, n)), 0.2 * np.eye(m))
    y = rng.standard_normal(m) * 3
    post = we.gsf_update(prior, meas, y)
    w, mu, P = _guarded_gsf(prior, meas, y)
    np.testing.assert_allclose(post.weights, w, rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(post.means, mu, rtol=1e-11, atol=1e-12)
    np.testing.assert_allclose(post.covs, P, rtol=1e-11, atol=1e-12)


def test_gsf_kernel_path_hands_far_measurements_to_the_relative_distances(monkeypatch):
    """Below FAR_SIGMA the kernels answer; beyond it linear_update_batch (relative Mahalanobis) does."""
    from wasserstein_est.updates import gsf
    calls = []
    real = gsf.linear_update_batch
    monkeypatch.setattr(gsf, "linear_update_batch", lambda *a, **k: calls.append(1) or real(*a, **k))
    prior = we.GaussianMixture([0.3, 0.7], [[0.0], [1.0]], [[[1.0]], [[1.0]]])
    meas = we.LinearMeasurement([[1.0]], [[1.0]])
    we.gsf_update(prior, meas, [10.0])
    assert calls == []
    far = we.gsf_update(prior, meas, [1e8])  # 7e7 sigma: the weights are exp(-d_i/2) ratios to 1e-8
    assert calls == [1]
    # exact: log w1/w0 = log(.7/.3) + (2 * 1e8 * 1 - 1) / (2 * 2) (S = 2 for both components)
    np.testing.assert_allclose(far.weights, [0.0, 1.0], rtol=0, atol=1e-300)


def test_trials_share_the_covariance_part_by_groups_with_missing_rows(monkeypatch):
    """From one prior with 20 % missing rows: one computation per group of bit-identical trials among the
    measured ones, and the per-trial run_filter's numbers (long stacks: the closed forms)."""
    from wasserstein_est.filtering import trials
    sizes = []
    real = trials.covariance_part_batch
    monkeypatch.setattr(trials, "covariance_part_batch", lambda covs, *a: sizes.append(covs.shape[0]) or real(covs, *a))
    rng = np.random.default_rng(8)
    I2, Z2 = np.eye(2), np.zeros((2, 2))
    dyn = we.LinearDynamics(np.block([[I2, I2], [Z2, I2]]), 0.01 * np.eye(4))
    meas = we.LinearMeasurement(np.hstack([I2, Z2]), 0.5 * I2)
    B, T = 200, 12
    ys = rng.standard_normal((B, T, 2))
    missing = rng.random((B, T)) < 0.2
    ys[missing] = np.nan
    gt = we.GaussianTrials.repeat(we.Gaussian(np.zeros(4), np.eye(4)), B)
    run = we.run_filter_trials(gt, dyn, meas, ys)
    # the groups: trials with the same missing pattern so far have the same covariance, until the groups
    # are more than half the trials (then every trial is its own)
    patterns = [len({tuple(missing[b, :k + 1]) for b in range(B)}) for k in range(T)]
    expected = [int((~missing[:, k]).sum()) if any(p > B // 2 for p in patterns[:k])
                else len({tuple(missing[b, :k]) for b in range(B) if not missing[b, k]}) for k in range(T)]
    assert sizes == expected and expected[0] == 1 and 1 < expected[6] < B // 2 and expected[-1] > kalman.SMALL_STACK
    for b in range(B):
        ref = we.run_filter(gt.trial(b), dyn, meas, ys[b])
        np.testing.assert_allclose(run.means[b], ref.means, rtol=0, atol=1e-12)
        np.testing.assert_allclose(run.covs[b], ref.covs, rtol=0, atol=1e-12)
        np.testing.assert_allclose(run.log_likelihoods[b], ref.log_likelihoods, rtol=0, atol=1e-11)


def test_a_group_member_whose_covariance_differs_leaves_the_group():
    """The sharing checks the bits it shares: a trial labelled with a group but holding another covariance
    gets its own computation."""
    from wasserstein_est.filtering.trials import _Groups

    rng = np.random.default_rng(9)
    meas = we.LinearMeasurement(np.eye(2), 0.3 * np.eye(2))
    covs = np.repeat((np.eye(2) * 2.0)[None], 6, 0)
    groups = _Groups(covs, 1)
    assert groups.n_groups == 1
    covs[4] = np.eye(2)  # not what the labels say
    part = groups.part(covs, meas, None)
    assert groups.n_groups == 2
    with np.errstate(all="ignore"):
        ref = covariance_part_batch(covs, meas.C, meas.R, meas.R_factor)
    np.testing.assert_allclose(part.post_covs, ref.post_covs, rtol=1e-14, atol=0)
    np.testing.assert_allclose(part.gains, ref.gains, rtol=1e-14, atol=0)
    del rng
