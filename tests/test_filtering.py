"""run_filter: FilterPy's batch_filter, a brute-force grid Bayes filter, the Duffing filters, the protocol, bad input."""

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter
from scipy.stats import norm

from wasserstein_est import Gaussian, GaussianMixture, LinearMeasurement
from wasserstein_est.models.dynamics import LinearDynamics
from wasserstein_est.experiments.duffing.dynamics import duffing_dynamics
from wasserstein_est.experiments.duffing.experiment import DuffingConfig, run_trial, simulate_truth, trial_streams
from wasserstein_est.experiments.duffing.filters import FILTER_NAMES
from wasserstein_est.filtering.loop import UPDATES, FilterRun, run_filter
from wasserstein_est.updates.gsf import gsf_update


def _cv_model(dt=0.1, q=0.5, r=0.25):
    """2-D constant velocity: state (px, vx, py, vy), position measured."""
    F1 = np.array([[1.0, dt], [0.0, 1.0]])
    Q1 = q * np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]])
    F = np.kron(np.eye(2), F1)
    Q = np.kron(np.eye(2), Q1)
    C = np.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0]])
    return F, Q, C, r * np.eye(2)


def _simulate(F, Q, C, R, x0, T, rng):
    xs, ys = [], []
    x = x0
    for _ in range(T):
        x = F @ x + rng.multivariate_normal(np.zeros(len(x)), Q)
        xs.append(x)
        ys.append(C @ x + rng.multivariate_normal(np.zeros(C.shape[0]), R))
    return np.array(xs), np.array(ys)


def _filterpy(F, Q, C, R, x0, P0):
    kf = KalmanFilter(dim_x=F.shape[0], dim_z=C.shape[0])
    kf.F, kf.Q, kf.H, kf.R = F, Q, C, R
    kf.x, kf.P = x0[:, None].copy(), P0.copy()
    return kf


def _columns(zs):
    """Measurements as FilterPy's column vectors (its batch_filter reshapes 1-D ones only when H is not given)."""
    return [None if z is None else np.asarray(z, float)[:, None] for z in zs]


def test_kalman_run_matches_filterpy_batch_filter_with_missing_measurements():
    rng = np.random.default_rng(0)
    F, Q, C, R = _cv_model()
    x0, P0 = np.array([0.0, 1.0, 0.0, -0.5]), np.diag([1.0, 0.5, 1.0, 0.5])
    _, Y = _simulate(F, Q, C, R, x0, 200, rng)
    missing = rng.random(200) < 0.15
    zs = [None if miss else y for miss, y in zip(missing, Y)]
    run = run_filter(Gaussian(x0, P0), LinearDynamics(F, Q), LinearMeasurement(C, R), zs)
    kf = _filterpy(F, Q, C, R, x0, P0)
    means, covs, _, _ = kf.batch_filter(_columns(zs))
    # a stable filter: round-off of the two libraries' evaluation orders stays ~1e-15 relative
    np.testing.assert_allclose(run.means, means[:, :, 0], rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(run.covs, covs, rtol=1e-10, atol=1e-14)
    np.testing.assert_array_equal(run.measured, ~missing)
    # the log-likelihood of each measured step: FilterPy's, step by step
    kf = _filterpy(F, Q, C, R, x0, P0)
    ref = []
    for z in zs:
        kf.predict()
        kf.update(z)
        ref.append(0.0 if z is None else kf.log_likelihood)
    np.testing.assert_allclose(run.log_likelihoods, ref, rtol=1e-10, atol=1e-12)
    assert run.log_likelihood == pytest.approx(np.sum(ref), rel=1e-12)
    assert run.statuses == (None,) * 200 and run.results[int(np.argmax(missing))] is None
    # a missing step is a prediction only; NaN rows mean the same as None
    k = int(np.argmax(missing))
    assert run.posteriors[k] is run.priors[k]
    Ynan = Y.copy()
    Ynan[missing] = np.nan
    again = run_filter(Gaussian(x0, P0), LinearDynamics(F, Q), LinearMeasurement(C, R), Ynan)
    np.testing.assert_array_equal(again.means, run.means)
    assert isinstance(run, FilterRun) and not run.means.flags.writeable


def test_update_first_matches_filterpy():
    rng = np.random.default_rng(1)
    F, Q, C, R = _cv_model(dt=0.5)
    x0, P0 = np.zeros(4), np.eye(4)
    _, Y = _simulate(F, Q, C, R, x0, 30, rng)
    run = run_filter(Gaussian(x0, P0), LinearDynamics(F, Q), LinearMeasurement(C, R), Y, update_first=True)
    means, covs, means_p, _ = _filterpy(F, Q, C, R, x0, P0).batch_filter(_columns(Y), update_first=True)
    np.testing.assert_allclose(run.means, means[:, :, 0], rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(run.covs, covs, rtol=1e-10, atol=1e-14)
    # the prior of step k + 1 is FilterPy's prediction after update k
    np.testing.assert_allclose([p.mean for p in run.priors[1:]], means_p[:-1, :, 0], rtol=1e-10, atol=1e-12)


def test_time_varying_models_match_filterpy():
    rng = np.random.default_rng(2)
    T = 40
    dts = 0.05 + 0.2 * rng.random(T)
    models = [_cv_model(dt=dt) for dt in dts]
    Fs, Qs = [m[0] for m in models], [m[1] for m in models]
    Hs = [np.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0]]) if k % 3 else np.array([[1.0, 0, 0, 0], [0, 1.0, 0, 0]])
          for k in range(T)]
    Rs = [(0.1 + 0.5 * rng.random()) * np.eye(2) for _ in range(T)]
    x0, P0 = np.array([1.0, 0.0, -1.0, 0.5]), np.eye(4)
    Y = rng.standard_normal((T, 2))
    dyn = [LinearDynamics(F, Q) for F, Q in zip(Fs, Qs)]
    run = run_filter(Gaussian(x0, P0), dyn, lambda k: LinearMeasurement(Hs[k], Rs[k]), Y)
    kf = _filterpy(Fs[0], Qs[0], Hs[0], Rs[0], x0, P0)
    means, covs, _, _ = kf.batch_filter(_columns(Y), Fs=Fs, Qs=Qs, Hs=Hs, Rs=Rs)
    np.testing.assert_allclose(run.means, means[:, :, 0], rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(run.covs, covs, rtol=1e-10, atol=1e-14)
    # a callable dynamics schedule and a sequence of sensors give the same run
    other = run_filter(Gaussian(x0, P0), lambda k: dyn[k], [LinearMeasurement(H, R) for H, R in zip(Hs, Rs)], Y)
    np.testing.assert_array_equal(other.means, run.means)


def test_controls_match_filterpy():
    rng = np.random.default_rng(3)
    F, Q, C, R = _cv_model()
    B = np.array([[0.0], [0.1], [0.0], [0.1]])
    x0, P0 = np.zeros(4), np.eye(4)
    Y, U = rng.standard_normal((20, 2)), rng.standard_normal((20, 1))
    run = run_filter(Gaussian(x0, P0), LinearDynamics(F, Q, B), LinearMeasurement(C, R), Y, controls=U)
    kf = _filterpy(F, Q, C, R, x0, P0)
    kf.B = B
    means, _, _, _ = kf.batch_filter(_columns(Y), us=U[:, :, None])
    np.testing.assert_allclose(run.means, means[:, :, 0], rtol=1e-10, atol=1e-12)


def _grid_bayes(weights, means, sds, a, q, c, r, ys, grid):
    """Brute-force Bayes filter on a 1-D grid: predict by quadrature of the transition kernel, update pointwise."""
    h = grid[1] - grid[0]
    p = sum(w * norm.pdf(grid, m, s) for w, m, s in zip(weights, means, sds))
    kernel = norm.pdf(grid[:, None], a * grid[None, :], np.sqrt(q))  # p(x' | x)
    out = []
    for y in ys:
        p = kernel @ p * h
        if y is None:
            out.append((p.copy(), 0.0))
            continue
        joint = p * norm.pdf(y, c * grid, np.sqrt(r))
        evidence = joint.sum() * h
        p = joint / evidence
        out.append((p.copy(), np.log(evidence)))
    return out


def test_gsf_run_equals_a_grid_bayes_filter_in_1d():
    weights, means, sds = [0.5, 0.3, 0.2], [-2.0, 0.5, 3.0], [0.6, 0.8, 0.5]
    a, q, c, r = 0.9, 0.2, 1.0, 0.5
    ys = [0.3, -1.2, None, 2.0, 1.1, 0.4, None, -0.5, 0.9, 1.5]
    prior = GaussianMixture(weights, np.array(means)[:, None], (np.array(sds) ** 2)[:, None, None])
    run = run_filter(prior, LinearDynamics(a, q), LinearMeasurement([[c]], [[r]]), ys, update="gsf")
    grid = np.linspace(-14.0, 14.0, 2801)  # spacing 0.01, far below the smallest std (~0.4)
    ref = _grid_bayes(weights, means, sds, a, q, c, r, ys, grid)
    h = grid[1] - grid[0]
    for k, (p, ll) in enumerate(ref):
        post = run.posteriors[k]
        # quadrature of smooth, fast-decaying densities: the trapezoid/Riemann error is spectrally small
        np.testing.assert_allclose(np.exp(post.logpdf(grid[:, None])), p, atol=1e-10)
        m = np.sum(grid * p) * h
        np.testing.assert_allclose(run.means[k, 0], m, atol=1e-10)
        np.testing.assert_allclose(run.covs[k, 0, 0], np.sum((grid - m) ** 2 * p) * h, atol=1e-10)
        np.testing.assert_allclose(run.log_likelihoods[k], ll, atol=1e-10)
    assert run.measured.sum() == 8 and run.posteriors[2].n_components == 3


def test_duffing_gsf_and_ukf_filters_are_run_filter():
    cfg = DuffingConfig(steps=4, particles=300, components=3, pf_particles=300, seed=2, filters=("gsf", "ukf"))
    rec = run_trial(cfg, 1)
    streams = trial_streams(cfg.seed, 1)
    _, ys = simulate_truth(cfg, streams[0])
    prior, meas, dyn = Gaussian(np.asarray(cfg.x0, float), np.eye(2)), cfg.measurement(), duffing_dynamics(cfg.dt)
    gsf = run_filter(prior, dyn, meas, ys, update="gsf", predict_method="monte-carlo", linearization=cfg.linearization,
                     predict_options=dict(n_samples=cfg.particles, n_components=cfg.components,
                                          init_params=cfg.em_init, rng=streams[1 + FILTER_NAMES.index("gsf")]))
    ukf = run_filter(prior, dyn, meas, ys, update="kalman", predict_method="unscented", linearization="unscented",
                     predict_options=dict(unscented_params={"kappa": 3.0 - 2}))  # the Duffing UKF: kappa = 3 - n
    # the same calls on the same random stream: identical numbers
    assert gsf.means.tolist() == rec["filters"]["gsf"]["means"]
    assert gsf.covs.tolist() == rec["filters"]["gsf"]["covs"]
    assert ukf.means.tolist() == rec["filters"]["ukf"]["means"]
    assert ukf.covs.tolist() == rec["filters"]["ukf"]["covs"]
    assert np.isfinite(gsf.log_likelihood) and np.isfinite(ukf.log_likelihood)


def test_ngsf_run_records_solver_status_and_no_likelihood():
    mix = GaussianMixture([0.5, 0.5], [[-1.0], [1.0]], np.array([[[0.5]], [[0.3]]]))
    run = run_filter(mix, LinearDynamics(1.0, 0.05), LinearMeasurement([[1.0]], [[0.2]]), [0.4, None, -0.3],
                     update="ngsf", trust_region=0.0)
    assert run.statuses[0] == "Solve_Succeeded" and run.statuses[1] is None
    assert run.log_likelihoods is None and run.log_likelihood is None
    # trust region 0 keeps the GSF weights: the posterior is the GSF's
    gsf = run_filter(mix, LinearDynamics(1.0, 0.05), LinearMeasurement([[1.0]], [[0.2]]), [0.4, None, -0.3],
                     update="gsf")
    np.testing.assert_allclose(run.means, gsf.means, atol=1e-6)


def test_update_protocol_plain_posteriors_result_objects_and_the_registry(monkeypatch):
    F, Q, C, R = _cv_model()
    args = (Gaussian(np.zeros(4), np.eye(4)), LinearDynamics(F, Q), LinearMeasurement(C, R), np.ones((5, 2)))
    ref = run_filter(*args)
    calls = []

    def plain(prior, meas, y, *, scale):  # returns the posterior only
        calls.append(scale)
        return UPDATES["kalman"](prior, meas, y).posterior

    run = run_filter(*args, update=plain, scale=2.0)
    np.testing.assert_array_equal(run.means, ref.means)
    assert calls == [2.0] * 5 and run.log_likelihoods is None and run.statuses == (None,) * 5

    class Result:
        def __init__(self, posterior):
            self.posterior, self.status = posterior, "converged"

    monkeypatch.setitem(UPDATES, "mine", lambda prior, meas, y: Result(UPDATES["kalman"](prior, meas, y).posterior))
    run = run_filter(*args, update="mine")
    np.testing.assert_array_equal(run.covs, ref.covs)
    assert run.statuses == ("converged",) * 5 and isinstance(run.results[0], Result)


def test_mixture_run_is_gsf_update_step_by_step():
    mix = GaussianMixture([0.4, 0.6], [[0.0, 1.0], [1.0, -1.0]], np.stack([np.eye(2), 0.5 * np.eye(2)]))
    F, Q = np.array([[1.0, 0.1], [0.0, 1.0]]), 0.01 * np.eye(2)
    meas = LinearMeasurement([[1.0, 0.0]], [[0.1]])
    ys = np.array([0.2, 0.5, 0.1])  # (T,) for a scalar sensor
    run = run_filter(mix, LinearDynamics(F, Q), meas, ys, update="gsf")
    b = mix
    for k, y in enumerate(ys):
        b = gsf_update(GaussianMixture(b.weights, b.means @ F.T, F @ b.covs @ F.T + Q), meas, [y])
        np.testing.assert_allclose(run.posteriors[k].weights, b.weights, rtol=1e-13)
        np.testing.assert_allclose(run.posteriors[k].means, b.means, rtol=1e-13, atol=1e-15)


def test_run_filter_input_validation():
    F, Q, C, R = _cv_model()
    g, dyn, meas = Gaussian(np.zeros(4), np.eye(4)), LinearDynamics(F, Q), LinearMeasurement(C, R)
    Y = np.zeros((5, 2))
    cases = [
        (lambda: run_filter(g, dyn, meas, np.zeros((5, 3))), r"ys\[0\]: y must have shape \(2,\)"),
        (lambda: run_filter(g, dyn, meas, [[0.0, 0.0], [1.0]]), r"ys\[1\]: y must have shape \(2,\)"),
        (lambda: run_filter(g, dyn, meas, np.zeros((5, 2, 2))), r"ys must have shape \(T, m\), \(T, m, 1\) \(column "
                                                                r"vectors\) or \(T,\) for scalars"),
        (lambda: run_filter(g, dyn, meas, np.zeros((0, 2))), "ys must have at least one row"),
        (lambda: run_filter(g, dyn, meas, [[0.0, np.nan]]), r"ys\[0\] is partly NaN"),
        (lambda: run_filter(g, dyn, meas, [["a", "b"]]), "ys must be a .* array or a sequence of rows"),
        (lambda: run_filter(g, dyn, meas, Y, update="kalmann"), "update must be one of enkf, etpf, gsf, hybrid_etpf, kalman, kl_robust, ngsf, pf, w2map, wdr or a callable; "
                                                                 "got 'kalmann'"),
        (lambda: run_filter(g, dyn, meas, Y, update=3), "update must be one of .* or a callable; got int"),
        (lambda: run_filter(g, [dyn] * 4, meas, Y), r"dynamics as a sequence must hold one model per step of ys \(5\); "
                                                    "got 4"),
        (lambda: run_filter(g, "F", meas, Y), "dynamics must be a LinearDynamics or NonlinearDynamics, a sequence"),
        (lambda: run_filter(g, dyn, lambda k: C, Y), r"meas\(0\) must be a LinearMeasurement or NonlinearMeasurement"),
        (lambda: run_filter(g, [dyn] * 4 + [meas], meas, Y), r"dynamics\[4\] must be a LinearDynamics"),
        (lambda: run_filter(g, dyn, meas, Y, controls=np.zeros((4, 1))), r"controls must have one row per step of ys"),
        (lambda: run_filter(np.zeros(4), dyn, meas, Y), "belief must be a Gaussian, a GaussianMixture or an Ensemble; got ndarray"),
        (lambda: run_filter(g, dyn, meas, Y, update_first=1), "update_first must be True or False"),
        (lambda: run_filter(g, dyn, meas, Y, update=lambda p, m, y: 3.0),
         "update must return a Gaussian, a GaussianMixture, an Ensemble or an object whose .posterior is one; got float"),
        (lambda: run_filter(g, dyn, meas, Y, update="gsf"), "update='gsf' takes a GaussianMixture belief; got a Gaussian: "
                                                             "pass update='kalman'"),
        (lambda: run_filter(Gaussian([0.0], [[1.0]]), dyn, meas, Y), "belief has state dimension 1"),
    ]
    for call, pattern in cases:
        with pytest.raises(ValueError, match=pattern):
            call()


def test_progress_is_called_after_every_step_of_the_general_and_wdr_loops():
    """Long runs of costly updates can be watched: progress(k, T) after each step, k = 1 ... T."""
    import wasserstein_est as we

    dyn = we.LinearDynamics([[1.0, 0.1], [0.0, 1.0]], 0.01 * np.eye(2))
    meas = we.LinearMeasurement([[1.0, 0.0]], [[0.5]])
    ys = [[0.1], None, [0.3], [0.2]]
    mix = we.GaussianMixture([0.5, 0.5], [[0.0, 0.0], [1.0, 0.0]], [np.eye(2)] * 2)
    for belief, update, kw in [(mix, "gsf", {}), (we.Gaussian([0.0, 0.0], np.eye(2)), "wdr", {"rho": 0.1}),
                               (we.Gaussian([0.0, 0.0], np.eye(2)), "kl_robust", {"c": 0.01})]:
        seen = []
        run = we.run_filter(belief, dyn, meas, ys, update=update, progress=lambda k, T: seen.append((k, T)), **kw)
        assert seen == [(1, 4), (2, 4), (3, 4), (4, 4)]
        plain = we.run_filter(belief, dyn, meas, ys, update=update, **kw)
        np.testing.assert_array_equal(run.means, plain.means)  # watching changes nothing
    with pytest.raises(ValueError, match="progress must be a callable progress"):
        we.run_filter(mix, dyn, meas, ys, update="gsf", progress=10)


@pytest.mark.parametrize("update_first", [False, True])
def test_gsf_fast_loop_equals_the_general_loop(update_first):
    """run_filter's mixture loop (covariance parts reused by their bytes) against the general loop (the
    same update passed as a callable): the same numbers, bit for bit, with gaps, a far measurement (the
    guarded update) and a 2-D sensor."""
    import wasserstein_est as we
    from wasserstein_est.updates.gsf import gsf_step

    rng = np.random.default_rng(7)
    M = 4
    mix = we.GaussianMixture(rng.dirichlet(np.ones(M)), rng.standard_normal((M, 2)),
                             np.repeat(np.eye(2)[None], M, 0) * rng.uniform(0.5, 2.0, M)[:, None, None])
    dyn = we.LinearDynamics([[1.0, 0.1], [0.0, 1.0]], 0.01 * np.eye(2))
    for meas, m in [(we.LinearMeasurement([[1.0, 0.0]], [[0.5]]), 1),
                    (we.LinearMeasurement([[1.0, 0.0], [0.3, 1.0]], [[0.5, 0.1], [0.1, 0.4]]), 2)]:
        ys = rng.standard_normal((120, m))
        ys[[5, 6, 40]] = np.nan
        ys[70] = 1e6  # 1e6 sigma from every component: the guarded update
        fast = we.run_filter(mix, dyn, meas, ys, update="gsf", update_first=update_first)
        general = we.run_filter(mix, dyn, meas, ys, update=lambda p, ms, y: gsf_step(p, ms, y),
                                update_first=update_first)
        np.testing.assert_array_equal(fast.means, general.means)
        np.testing.assert_array_equal(fast.covs, general.covs)
        np.testing.assert_array_equal(fast.log_likelihoods, general.log_likelihoods)
        for a, b in zip(fast.posteriors, general.posteriors):
            np.testing.assert_array_equal(a.weights, b.weights)
        assert fast.results[5] is None and fast.results[70].posterior.n_components == M
    with pytest.raises(ValueError, match=r"ys\[1\]"):
        we.run_filter(mix, dyn, we.LinearMeasurement([[1.0, 0.0]], [[0.5]]), [[0.1], [0.1, 0.2]], update="gsf")
