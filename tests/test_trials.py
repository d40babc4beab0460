"""Many trials at once: the batched path equals the per-trial loop, FilterPy, and keeps the guards."""

import numpy as np
import pytest

import wasserstein_est as we
from wasserstein_est.updates.kalman import linear_update_batch

F = np.array([[1.0, 1.0], [0.0, 1.0]])
Q = 0.01 * np.eye(2)
DYN = we.LinearDynamics(F, Q)


@pytest.fixture
def numpy_loop(monkeypatch):
    """run_filter's NumPy loop even where the compiled kernel would run (a test of the loop itself)."""
    from wasserstein_est.filtering import loop
    monkeypatch.setattr(loop, "_compiled_kernel_pays", lambda T: None)


def _gaussians(rng, B, n=2):
    A = rng.standard_normal((B, n, n))
    return we.GaussianTrials(rng.standard_normal((B, n)), A @ np.swapaxes(A, 1, 2) + 0.5 * np.eye(n))


def _mixtures(rng, B, M, n=2):
    A = rng.standard_normal((B, M, n, n))
    return we.MixtureTrials(rng.dirichlet(np.ones(M), B), rng.standard_normal((B, M, n)),
                            A @ np.swapaxes(A, -1, -2) + 0.5 * np.eye(n))


@pytest.mark.parametrize("m", [1, 2])
@pytest.mark.parametrize("update_first", [False, True])
def test_kalman_trials_equal_the_per_trial_run_filter(m, update_first):
    rng = np.random.default_rng(m)
    meas = we.LinearMeasurement(np.eye(m, 2) + 0.1, 0.3 * np.eye(m))
    B, T = 6, 15
    gt = _gaussians(rng, B)
    ys = rng.standard_normal((B, T, m))
    ys[2, 4] = np.nan  # one trial misses one step
    ys[:, 9] = np.nan  # all trials miss one step
    run = we.run_filter_trials(gt, DYN, meas, ys, update_first=update_first)
    for b in range(B):
        ref = we.run_filter(gt.trial(b), DYN, meas, ys[b], update_first=update_first)
        np.testing.assert_allclose(run.means[b], ref.means, rtol=0, atol=1e-12)
        np.testing.assert_allclose(run.covs[b], ref.covs, rtol=0, atol=1e-12)
        np.testing.assert_allclose(run.log_likelihoods[b], ref.log_likelihoods, rtol=0, atol=1e-12)
        assert run.log_likelihood[b] == pytest.approx(ref.log_likelihood, abs=1e-11)
        np.testing.assert_array_equal(run.measured[b], ref.measured)


def test_kalman_trials_match_filterpy():
    from filterpy.kalman import KalmanFilter

    rng = np.random.default_rng(3)
    C, R = np.array([[1.0, 0.0]]), np.array([[0.5]])
    B, T = 4, 20
    gt = _gaussians(rng, B)
    ys = rng.standard_normal((B, T, 1))
    run = we.run_filter_trials(gt, DYN, we.LinearMeasurement(C, R), ys)
    for b in range(B):
        kf = KalmanFilter(dim_x=2, dim_z=1)
        kf.x, kf.P, kf.F, kf.Q, kf.H, kf.R = gt.means[b].copy(), gt.covs[b].copy(), F, Q, C, R
        for k in range(T):
            kf.predict()
            kf.update(ys[b, k])
            np.testing.assert_allclose(run.means[b, k], kf.x, rtol=1e-10, atol=1e-12)
            np.testing.assert_allclose(run.covs[b, k], kf.P, rtol=1e-10, atol=1e-12)
            assert run.log_likelihoods[b, k] == pytest.approx(kf.log_likelihood, rel=1e-10)


@pytest.mark.parametrize("m", [1, 2])
def test_gsf_trials_equal_the_per_trial_run_filter(m):
    rng = np.random.default_rng(10 + m)
    meas = we.LinearMeasurement(np.eye(m, 2), 0.2 * np.eye(m))
    B, T, M = 5, 12, 4
    mt = _mixtures(rng, B, M)
    ys = rng.standard_normal((B, T, m))
    ys[1, 3] = np.nan
    run = we.run_filter_trials(mt, DYN, meas, ys)
    for b in range(B):
        ref = we.run_filter(mt.trial(b), DYN, meas, ys[b], update="gsf")
        np.testing.assert_allclose(run.means[b], ref.means, rtol=0, atol=1e-12)
        np.testing.assert_allclose(run.covs[b], ref.covs, rtol=0, atol=1e-12)
        np.testing.assert_allclose(run.log_likelihoods[b], ref.log_likelihoods, rtol=0, atol=1e-12)
        for k, post in enumerate(ref.posteriors):
            np.testing.assert_allclose(run.weights[b, k], post.weights, rtol=0, atol=1e-12)
            np.testing.assert_allclose(run.component_covs[b, k], post.covs, rtol=0, atol=1e-12)


def test_update_and_predict_trials_equal_the_single_functions():
    rng = np.random.default_rng(5)
    meas = we.LinearMeasurement([[1.0, 0.5]], [[0.4]])
    mt = _mixtures(rng, 3, 3)
    Y = rng.standard_normal((3, 1))
    step = we.gsf_update_trials(mt, meas, Y)
    pred = we.predict_trials(mt, DYN)
    for b in range(3):
        ref = we.gsf_step(mt.trial(b), meas, Y[b])
        np.testing.assert_allclose(step.posterior.means[b], ref.posterior.means, atol=1e-12)
        assert step.log_likelihoods[b] == pytest.approx(ref.log_likelihood, abs=1e-12)
        np.testing.assert_allclose(pred.covs[b], we.predict(mt.trial(b), DYN).covs, atol=1e-12)


def test_a_far_measurement_takes_the_guarded_per_trial_update():
    # 1e8 sigma from two equally likely components: only the relative Mahalanobis distances give the weights
    meas = we.LinearMeasurement([[1.0]], [[1.0]])
    mt = we.MixtureTrials([[0.3, 0.7], [0.5, 0.5]], [[[0.0], [1e-3]], [[0.0], [1.0]]], np.ones((2, 2, 1, 1)))
    step = we.gsf_update_trials(mt, meas, [[1e8], [0.5]])
    ref = we.gsf_step(mt.trial(0), meas, [1e8])
    np.testing.assert_allclose(step.posterior.weights[0], ref.posterior.weights, rtol=1e-12)
    assert step.log_likelihoods[0] == pytest.approx(ref.log_likelihood, rel=1e-12)


def test_trial_errors_name_the_trial_and_the_argument():
    meas = we.LinearMeasurement([[1.0, 0.0]], [[0.0]])
    gt = we.GaussianTrials(np.zeros((2, 2)), np.stack([np.eye(2), np.diag([0.0, 1.0])]))
    with pytest.raises(ValueError, match=r"trial 1: innovation covariance C P C\^T \+ R must be positive definite"):
        we.kalman_update_trials(gt, meas, [[1.0], [1.0]])
    ok = we.GaussianTrials.repeat(we.Gaussian([0.0, 0.0], np.eye(2)), 2)
    with pytest.raises(ValueError, match=r"Y\[1\] is partly NaN"):
        we.kalman_update_trials(ok, we.LinearMeasurement(np.eye(2), np.eye(2)), [[1.0, 1.0], [np.nan, 1.0]])
    with pytest.raises(ValueError, match=r"Y must have shape \(2, 1\)"):
        we.kalman_update_trials(ok, meas, [1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match=r"ys\[0, 3\] is partly NaN"):
        ys = np.ones((2, 5, 2))
        ys[0, 3, 0] = np.nan
        we.run_filter_trials(ok, DYN, we.LinearMeasurement(np.eye(2), np.eye(2)), ys)
    with pytest.raises(ValueError, match=r"ys must have shape \(2, T, 1\)"):
        we.run_filter_trials(ok, DYN, meas, np.ones((3, 5, 1)))
    with pytest.raises(ValueError, match="prior must be a MixtureTrials; got GaussianTrials"):
        we.gsf_update_trials(ok, meas, [[1.0], [1.0]])
    with pytest.raises(ValueError, match="dynamics must be a LinearDynamics"):
        we.predict_trials(ok, meas)
    with pytest.raises(ValueError, match=r"covs\[1\] must be symmetric positive semi-definite"):
        we.GaussianTrials(np.zeros((2, 2)), np.stack([np.eye(2), -np.eye(2)]))
    with pytest.raises(ValueError, match=r"weights\[0\] must sum to one"):
        we.MixtureTrials([[0.5, 0.6]], np.zeros((1, 2, 1)), np.ones((1, 2, 1, 1)))
    with pytest.raises(ValueError, match="n_trials must be a positive integer; got 0"):
        we.GaussianTrials.repeat(we.Gaussian([0.0], [[1.0]]), 0)


@pytest.mark.parametrize("m", [1, 2])
def test_trials_from_one_prior_compute_the_covariance_part_once(m, monkeypatch):
    """B trials from one prior share every covariance until a missing row splits them: computed once, same numbers."""
    from wasserstein_est.filtering import trials
    sizes = []
    real = trials.covariance_part_batch
    monkeypatch.setattr(trials, "covariance_part_batch", lambda covs, *a: sizes.append(covs.shape[0]) or real(covs, *a))
    rng = np.random.default_rng(20 + m)
    meas = we.LinearMeasurement(np.eye(m, 2) + 0.1, 0.3 * np.eye(m))
    B, T, M = 5, 12, 3
    ys = rng.standard_normal((B, T, m))
    ys[3, 6] = np.nan  # after step 6, trial 3's covariances differ from the others'
    gt = we.GaussianTrials.repeat(we.Gaussian([0.0, 1.0], np.eye(2)), B)
    run = we.run_filter_trials(gt, DYN, meas, ys)
    assert sizes[:7] == [1] * 7 and sizes[7:] == [2] * (T - 7)  # two groups: trial 3 and the others
    mix = we.GaussianMixture([0.2, 0.3, 0.5], rng.standard_normal((M, 2)), np.stack([np.eye(2), 2 * np.eye(2),
                                                                                      0.5 * np.eye(2)]))
    sizes.clear()
    mrun = we.run_filter_trials(we.MixtureTrials.repeat(mix, B), DYN, meas, ys)
    assert sizes[:7] == [M] * 7 and sizes[7:] == [2 * M] * (T - 7)
    for b in range(B):
        ref = we.run_filter(gt.trial(b), DYN, meas, ys[b])
        np.testing.assert_allclose(run.means[b], ref.means, rtol=0, atol=1e-12)
        np.testing.assert_allclose(run.covs[b], ref.covs, rtol=0, atol=1e-12)
        np.testing.assert_allclose(run.log_likelihoods[b], ref.log_likelihoods, rtol=0, atol=1e-12)
        mref = we.run_filter(mix, DYN, meas, ys[b], update="gsf")
        np.testing.assert_allclose(mrun.means[b], mref.means, rtol=0, atol=1e-12)
        np.testing.assert_allclose(mrun.log_likelihoods[b], mref.log_likelihoods, rtol=0, atol=1e-12)


def test_trials_reuse_the_covariance_part_at_the_fixed_point(monkeypatch):
    """Distinct priors: once the stacked covariances repeat bit for bit, the part is reused (same numbers)."""
    from wasserstein_est.filtering import trials
    calls = []
    real = trials.covariance_part_batch
    monkeypatch.setattr(trials, "covariance_part_batch", lambda covs, *a: calls.append(1) or real(covs, *a))
    rng = np.random.default_rng(30)
    meas = we.LinearMeasurement([[1.0, 0.0]], [[0.5]])
    B, T = 4, 300
    gt = _gaussians(rng, B)
    ys = rng.standard_normal((B, T, 1))
    run = we.run_filter_trials(gt, DYN, meas, ys)
    assert len(calls) < T // 2  # the recursion converges within ~100 steps
    for b in range(B):
        ref = we.run_filter(gt.trial(b), DYN, meas, ys[b])
        np.testing.assert_allclose(run.means[b], ref.means, rtol=0, atol=1e-12)
        np.testing.assert_allclose(run.covs[b], ref.covs, rtol=0, atol=1e-12)
        np.testing.assert_allclose(run.log_likelihoods[b], ref.log_likelihoods, rtol=0, atol=1e-12)


def test_fast_kernel_equals_the_guarded_general_update():
    rng = np.random.default_rng(7)
    for m in (1, 2, 3):
        for form in ("joseph", "standard"):
            A = rng.standard_normal((3, 3))
            prior = we.Gaussian(rng.standard_normal(3), A @ A.T + np.eye(3))
            meas = we.LinearMeasurement(rng.standard_normal((m, 3)), 0.5 * np.eye(m))
            y = rng.standard_normal(m)
            fast = we.kalman_step(prior, meas, y, covariance_form=form)
            ref = linear_update_batch(prior.mean[None], prior.cov[None], meas.C, meas.R, y, covariance_form=form)
            np.testing.assert_allclose(fast.posterior.mean, ref.means[0], rtol=0, atol=1e-12)
            np.testing.assert_allclose(fast.posterior.cov, ref.covs[0], rtol=0, atol=1e-12)
            np.testing.assert_allclose(fast.gain, ref.gains[0], rtol=0, atol=1e-12)
            assert fast.log_likelihood == pytest.approx(float(ref.log_likelihoods[0]), abs=1e-12)


@pytest.mark.usefixtures("numpy_loop")
@pytest.mark.parametrize("update_first", [False, True])
def test_run_filter_fast_path_equals_the_general_loop(update_first):
    rng = np.random.default_rng(8)
    meas = we.LinearMeasurement([[1.0, 0.0]], [[0.5]])
    ys = rng.standard_normal((60, 1))
    ys[[5, 17]] = np.nan
    g = we.Gaussian([0.0, 1.0], np.eye(2))
    fast = we.run_filter(g, DYN, meas, ys, update_first=update_first)

    def general(prior, meas, y):  # a callable, not the name: the general loop with the guarded kernel
        b = linear_update_batch(prior.mean[None], prior.cov[None], meas.C, meas.R, y, indexed=False)
        return we.KalmanStep(we.Gaussian(b.means[0], b.covs[0]), b.gains[0], b.innovations[0],
                             b.innovation_covs[0], float(b.log_likelihoods[0]))

    ref = we.run_filter(g, DYN, meas, ys, update=general, update_first=update_first)
    np.testing.assert_allclose(fast.means, ref.means, rtol=0, atol=1e-12)
    np.testing.assert_allclose(fast.covs, ref.covs, rtol=0, atol=1e-12)
    np.testing.assert_allclose(fast.log_likelihoods, ref.log_likelihoods, rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.stack([p.cov for p in fast.priors]), np.stack([p.cov for p in ref.priors]),
                               rtol=0, atol=1e-12)


def _kernel_loop(g, dyn, meas, ys):
    """run_filter's recursion by hand: the prediction's formulas and kalman_step (the same kernel) per step."""
    mean, cov, out = g.mean, g.cov, []
    for y in ys:
        P = dyn.F @ cov @ dyn.F.T
        P = 0.5 * (P + P.T) + dyn.Q
        prior = we.Gaussian(mean @ dyn.F.T, P)
        if np.isnan(y).all():
            mean, cov = prior.mean, prior.cov
            out.append((mean, cov, 0.0))
            continue
        step = we.kalman_step(prior, meas, y)
        mean, cov = step.posterior.mean, step.posterior.cov
        out.append((mean, cov, step.log_likelihood))
    return out


@pytest.mark.usefixtures("numpy_loop")
@pytest.mark.parametrize("m", [1, 2])
def test_run_filter_reuses_the_converged_covariance_bit_for_bit(m):
    """Past the Riccati recursion's floating-point fixed point the covariance part is reused: same bits."""
    rng = np.random.default_rng(10 + m)
    meas = we.LinearMeasurement(np.eye(m, 2) + 0.1, 0.5 * np.eye(m))
    ys = rng.standard_normal((400, m))
    ys[[50, 250, 251]] = np.nan  # missing steps before and after the fixed point
    g = we.Gaussian([0.0, 1.0], np.eye(2))
    run = we.run_filter(g, DYN, meas, ys)
    ref = _kernel_loop(g, DYN, meas, ys)
    np.testing.assert_array_equal(run.means, [r[0] for r in ref])
    np.testing.assert_array_equal(run.covs, [r[1] for r in ref])
    np.testing.assert_array_equal(run.log_likelihoods, [r[2] for r in ref])
    # the reuse did happen: late steps share their covariance objects (a fixed point, or a 2-cycle: which one
    # the recursion ends on depends on its round-off), and they are read-only
    lag = 1 if run.posteriors[-1].cov is run.posteriors[-2].cov else 2
    assert run.posteriors[-1].cov is run.posteriors[-1 - lag].cov and run.results[-1].gain is run.results[-1 - lag].gain
    assert not run.results[-1].gain.flags.writeable and not run.results[-1].innovation_cov.flags.writeable
    assert run.results[-1].innovation is not run.results[-2].innovation


@pytest.mark.usefixtures("numpy_loop")
def test_run_filter_reuses_a_floating_point_cycle_of_covariances(monkeypatch):
    """A model whose Riccati recursion ends on a 2-cycle in float64 (no fixed point) still reuses, bit for bit."""
    from wasserstein_est.filtering import loop as filtering
    calls = []
    real = filtering.fast_covariance_part
    monkeypatch.setattr(filtering, "fast_covariance_part", lambda *a: calls.append(1) or real(*a))
    dyn = we.LinearDynamics([[0.396, -0.777], [1.384, -0.438]], np.diag([0.22, 0.34]))
    meas = we.LinearMeasurement([[0.45, -0.1]], [[0.5]])
    ys = np.random.default_rng(13).standard_normal((1000, 1))
    g = we.Gaussian([0.0, 1.0], np.eye(2))
    run = we.run_filter(g, dyn, meas, ys)
    covs = np.stack([p.cov for p in run.priors])
    assert not np.array_equal(covs[-1], covs[-2]) and np.array_equal(covs[-1], covs[-3])  # a 2-cycle, no fixed point
    assert len(calls) < 200  # the transient and the cycle, not 1000
    ref = _kernel_loop(g, dyn, meas, ys)
    np.testing.assert_array_equal(run.means, [r[0] for r in ref])
    np.testing.assert_array_equal(run.covs, [r[1] for r in ref])
    np.testing.assert_array_equal(run.log_likelihoods, [r[2] for r in ref])


@pytest.mark.usefixtures("numpy_loop")
def test_run_filter_reuse_still_hands_a_far_measurement_to_the_guarded_update():
    """After the fixed point a measurement the kernel cannot take meets the general update's guard."""
    meas = we.LinearMeasurement([[1.0, 0.0]], [[0.5]])
    ys = np.random.default_rng(12).standard_normal((200, 1))
    g = we.Gaussian([0.0, 1.0], np.eye(2))
    far = ys.copy()
    far[150] = 1e155  # nu^2 / S overflows: the kernel declines, the guarded update names the problem
    with pytest.raises(ValueError, match=r"y is beyond float64's reach.*max \|y\| = 1e\+155"):
        we.run_filter(g, DYN, meas, far)
    near = ys.copy()
    near[150] = 1.2e154  # nu^2 / S = 1.7e308, within reach: the reused covariance part with the kernel's mean
    run, ref = we.run_filter(g, DYN, meas, near), _kernel_loop(g, DYN, meas, near)
    np.testing.assert_array_equal(run.means, [r[0] for r in ref])
    assert run.log_likelihoods[150] == ref[150][2] and run.log_likelihoods[150] < -8e307


@pytest.mark.usefixtures("numpy_loop")
def test_run_filter_fast_path_keeps_the_prediction_guard():
    huge = we.LinearDynamics(1e200 * np.eye(2), np.eye(2))
    with np.errstate(over="ignore"), pytest.raises(FloatingPointError, match="not finite"):
        we.run_filter(we.Gaussian([0.0, 0.0], np.eye(2)), huge, we.LinearMeasurement([[1.0, 0.0]], [[1.0]]),
                      np.ones((3, 1)))


@pytest.mark.usefixtures("numpy_loop")
def test_kernels_tolerate_a_user_error_state_of_raise_and_name_what_overflows():
    """np.seterr(all="raise") does not turn a harmless underflow into an error; overflow gets our message."""
    tiny = we.Gaussian(np.zeros(2), 1e-200 * np.eye(2))
    meas2 = we.LinearMeasurement(np.eye(2), 0.1 * np.eye(2))
    with np.errstate(all="raise"):
        np.testing.assert_allclose(we.kalman_update(tiny, meas2, np.ones(2)).mean, [1e-199, 1e-199], rtol=1e-12)
        run = we.run_filter(tiny, we.LinearDynamics(np.eye(2), np.zeros((2, 2))), meas2, np.ones((5, 2)))
        assert np.isfinite(run.log_likelihood)
    with pytest.raises(FloatingPointError, match="the predicted belief overflows float64"):
        we.run_filter_trials(we.GaussianTrials.repeat(we.Gaussian([0.0, 0.0], np.eye(2)), 3),
                             we.LinearDynamics(1e30 * np.eye(2), 0.01 * np.eye(2)),
                             we.LinearMeasurement([[1.0, 0.0]], [[0.1]]), np.ones((3, 60, 1)))
    # three sensors on two states and exploding dynamics: S is numerically not positive definite; a ValueError
    # naming it, from the per-trial update, not NumPy's LinAlgError
    with pytest.raises(ValueError, match=r"trial 0: innovation covariance C P C\^T \+ R must be positive definite"):
        we.run_filter_trials(we.GaussianTrials.repeat(we.Gaussian([0.0, 0.0], np.eye(2)), 4),
                             we.LinearDynamics(1e30 * np.eye(2), 0.01 * np.eye(2)),
                             we.LinearMeasurement([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]], 0.1 * np.eye(3)),
                             np.ones((4, 60, 3)))


def test_run_filter_takes_stacked_trials():
    rng = np.random.default_rng(9)
    meas = we.LinearMeasurement([[1.0, 0.0]], [[0.5]])
    gt = _gaussians(rng, 3)
    ys = rng.standard_normal((3, 8, 1))
    run = we.run_filter(gt, DYN, meas, ys)
    np.testing.assert_allclose(run.means[2], we.run_filter(gt.trial(2), DYN, meas, ys[2]).means, atol=1e-12)
    with pytest.raises(ValueError, match="a GaussianTrials belief runs the batched path: update='kalman'"):
        we.run_filter(gt, DYN, meas, ys, update="gsf")
    with pytest.raises(ValueError, match="no progress"):  # the batched path has no per-step callback
        we.run_filter(gt, DYN, meas, ys, progress=lambda k, T: None)


def _cv(n):
    """A constant-velocity model of n/2 positions and velocities (unit step)."""
    h = n // 2
    I, Z = np.eye(h), np.zeros((h, h))
    return we.LinearDynamics(np.block([[I, I], [Z, I]]), 0.01 * np.block([[I / 3, I / 2], [I / 2, I]]))


@pytest.mark.parametrize("m", [1, 2, 3])
@pytest.mark.parametrize("update_first", [False, True])
def test_compiled_kalman_trials_equal_the_numpy_recursion(m, update_first, monkeypatch):
    """The compiled lockstep kernel (Numba) against the NumPy recursion and per-trial run_filter, to round-off."""
    pytest.importorskip("numba")
    from wasserstein_est.filtering import trials
    assert trials.compiled_kalman_run() is not None
    rng = np.random.default_rng(40 + m)
    n, B, T = 4, 40, 60
    monkeypatch.setattr(trials, "COMPILED_MIN_STEPS", B * T)  # the compiled kernel runs
    dyn = _cv(n)
    meas = we.LinearMeasurement(np.eye(m, n) + 0.1 * rng.standard_normal((m, n)), 0.3 * np.eye(m) + 0.05)
    gt = _gaussians(rng, B, n)
    ys = rng.standard_normal((B, T, m))
    ys[rng.random((B, T)) < 0.2] = np.nan  # 20 % of the rows missing
    ys[:, 7] = np.nan
    run = we.run_filter_trials(gt, dyn, meas, ys, update_first=update_first)
    monkeypatch.setattr(trials, "COMPILED_MIN_STEPS", float("inf"))
    ref = we.run_filter_trials(gt, dyn, meas, ys, update_first=update_first)
    # round-off: the compiled sums run in another order than BLAS's (a few ulps per step, relative)
    np.testing.assert_allclose(run.means, ref.means, rtol=1e-11, atol=1e-11)
    np.testing.assert_allclose(run.covs, ref.covs, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(run.log_likelihoods, ref.log_likelihoods, rtol=1e-12, atol=1e-11)
    np.testing.assert_array_equal(run.measured, ref.measured)
    np.testing.assert_array_equal(run.covs, np.swapaxes(run.covs, -1, -2))  # exactly symmetric, as the NumPy path
    for b in (0, 17):
        one = we.run_filter(gt.trial(b), dyn, meas, ys[b], update_first=update_first)
        np.testing.assert_allclose(run.means[b], one.means, rtol=1e-11, atol=1e-11)
        np.testing.assert_allclose(run.covs[b], one.covs, rtol=1e-12, atol=1e-12)
        assert run.log_likelihood[b] == pytest.approx(one.log_likelihood, rel=1e-12, abs=1e-10)


def test_compiled_kalman_trials_hand_a_trial_outside_their_range_to_the_numpy_recursion(monkeypatch):
    """A singular prior (its Cholesky factor fails) leaves the compiled kernel; the run then equals the per-trial
    filter, whose guards take the eigendecomposition factor."""
    pytest.importorskip("numba")
    from wasserstein_est.filtering import trials
    rng = np.random.default_rng(50)
    n, B, T = 2, 50, 50
    monkeypatch.setattr(trials, "COMPILED_MIN_STEPS", B * T)
    meas = we.LinearMeasurement([[1.0, 0.0]], [[0.5]])
    gt = _gaussians(rng, B, n)
    covs = gt.covs.copy()
    covs[3] = [[1.0, 1.0], [1.0, 1.0]]  # singular: the eigendecomposition factor of the guarded path
    means = gt.means.copy()
    gt2 = we.GaussianTrials(means, covs)
    ys = rng.standard_normal((B, T, 1))
    kernel = trials.compiled_kalman_run()
    ok = kernel(np.array(means.T, order="C"), np.array(covs.transpose(1, 2, 0), order="C"), DYN.F.copy(), DYN.Q.copy(),
                meas.C.copy(), meas.R.copy(), meas.R_factor.copy(), np.ascontiguousarray(ys.transpose(1, 2, 0)),
                np.ones((T, B), dtype=bool), True, *we.updates.kalman.FAST_RANGE, np.empty((T, n, B)),
                np.empty((T, n, n, B)), np.empty((T, B)), False, *trials._no_records(n, 1))
    assert not ok[3] and ok.sum() == B - 1  # update first: the singular prior's factor fails at step 0
    run = we.run_filter_trials(gt2, DYN, meas, ys, update_first=True)
    for b in (3, 10):
        one = we.run_filter(gt2.trial(b), DYN, meas, ys[b], update_first=True)
        np.testing.assert_allclose(run.means[b], one.means, rtol=0, atol=1e-11)
        np.testing.assert_allclose(run.covs[b], one.covs, rtol=0, atol=1e-12)


@pytest.mark.parametrize("n, m", [(2, 1), (4, 2)])  # observable models: the covariances stay O(1)
@pytest.mark.parametrize("update_first", [False, True])
def test_run_filter_by_the_compiled_kernel_equals_the_numpy_loop(n, m, update_first, monkeypatch):
    """run_filter's compiled path (one trial of the lockstep kernel, Numba) against its NumPy loop: every
    recorded number to round-off, unmeasured steps' posteriors are their priors, and a bad row names ys[k]."""
    pytest.importorskip("numba")
    from wasserstein_est.filtering import loop, trials
    assert trials.compiled_kalman_run() is not None  # loaded: runs of COMPILED_MIN_RUN steps or more use it
    rng = np.random.default_rng(60 + m)
    T = 300
    dyn = _cv(n)
    meas = we.LinearMeasurement(np.eye(m, n) + 0.1 * rng.standard_normal((m, n)), 0.3 * np.eye(m) + 0.05)
    prior = we.Gaussian(rng.standard_normal(n), np.eye(n))
    ys = rng.standard_normal((T, m))
    ys[rng.random(T) < 0.2] = np.nan
    calls = []
    real = trials.compiled_kalman_run()
    monkeypatch.setattr(loop, "_compiled_kernel_pays", lambda T: calls.append(T) or real)
    run = we.run_filter(prior, dyn, meas, ys, update_first=update_first)
    assert calls == [T]
    monkeypatch.setattr(loop, "_compiled_kernel_pays", lambda T: None)
    ref = we.run_filter(prior, dyn, meas, ys, update_first=update_first)
    tol = dict(rtol=1e-12, atol=1e-12)  # round-off: the compiled sums run in another order than BLAS's
    for a in ("means", "covs"):
        np.testing.assert_allclose(getattr(run, a), getattr(ref, a), **tol)
    np.testing.assert_allclose(run.log_likelihoods, ref.log_likelihoods, **tol)
    np.testing.assert_array_equal(run.measured, ref.measured)
    assert run.log_likelihood == pytest.approx(ref.log_likelihood, rel=1e-12)
    for k in range(T):
        np.testing.assert_allclose(run.priors[k].cov, ref.priors[k].cov, **tol)
        np.testing.assert_allclose(run.priors[k].mean, ref.priors[k].mean, **tol)
        a, b = run.results[k], ref.results[k]
        assert (a is None) == (b is None)
        if a is None:
            assert run.posteriors[k] is run.priors[k]
            continue
        for f in ("gain", "innovation", "innovation_cov"):
            assert getattr(a, f).shape == getattr(b, f).shape
            np.testing.assert_allclose(getattr(a, f), getattr(b, f), **tol)
            assert not getattr(a, f).flags.writeable
        assert a.log_likelihood == pytest.approx(b.log_likelihood, rel=1e-12, abs=1e-12)
        assert a.posterior is run.posteriors[k]
    monkeypatch.setattr(loop, "_compiled_kernel_pays", lambda T: real)
    bad = ys.copy()
    bad[5] = np.inf
    with pytest.raises(ValueError, match=r"ys\[5\]: .*finite"):
        we.run_filter(prior, dyn, meas, bad)


def test_run_filter_takes_the_compiled_kernel_only_for_long_runs(monkeypatch):
    """Short runs keep the NumPy loop; a process that has not loaded the kernel loads it only after
    COMPILED_AFTER_STEPS steps of the NumPy loop (its first use costs ~1 s)."""
    pytest.importorskip("numba")
    from wasserstein_est.filtering import loop, trials
    kernel = trials.compiled_kalman_run()
    assert loop._compiled_kernel_pays(loop.COMPILED_MIN_RUN - 1) is None
    assert loop._compiled_kernel_pays(loop.COMPILED_MIN_RUN) is kernel
    loaded = object()
    fresh = lambda: loaded  # noqa: E731  (a kernel not loaded yet: its cache is empty)
    fresh.cache_info = lambda: type("Info", (), {"currsize": 0})()
    monkeypatch.setattr(trials, "compiled_kalman_run", fresh)
    monkeypatch.setattr(loop, "_numpy_kalman_steps", [loop.COMPILED_AFTER_STEPS - 1])
    assert loop._compiled_kernel_pays(10**6) is None
    monkeypatch.setattr(loop, "_numpy_kalman_steps", [loop.COMPILED_AFTER_STEPS])
    assert loop._compiled_kernel_pays(loop.COMPILED_MIN_RUN) is loaded


def test_run_filter_trials_take_the_compiled_kernel_once_it_pays(monkeypatch):
    """Small runs keep the NumPy recursion; a process that has not loaded the kernel loads it only once
    COMPILED_AFTER_STEPS trial-steps have run by NumPy (its first use costs ~1 s)."""
    pytest.importorskip("numba")
    from wasserstein_est.filtering import trials
    kernel = trials.compiled_kalman_run()
    assert trials._compiled_kernel_pays(trials.COMPILED_MIN_STEPS - 1) is None
    assert trials._compiled_kernel_pays(trials.COMPILED_MIN_STEPS) is kernel
    loaded = object()
    fresh = lambda: loaded  # noqa: E731  (a kernel not loaded yet: its cache is empty)
    fresh.cache_info = lambda: type("Info", (), {"currsize": 0})()
    monkeypatch.setattr(trials, "compiled_kalman_run", fresh)
    monkeypatch.setattr(trials, "_numpy_trial_steps", [0])
    assert trials._compiled_kernel_pays(trials.COMPILED_AFTER_STEPS - 1) is None
    monkeypatch.setattr(trials, "_numpy_trial_steps", [1])
    assert trials._compiled_kernel_pays(trials.COMPILED_AFTER_STEPS - 1) is loaded
