"""wasserstein_est: state estimation by Wasserstein distance minimization.

The measurement update is posed as finding the map (prior, measurement) ->
posterior whose posterior *error* distribution is closest in 2-Wasserstein
distance to a Dirac at the origin (Prabhat and Bhattacharya).  It recovers
the Kalman filter (Theorem 1), the Gaussian Sum Filter as the minimizer of a
convex upper bound (Theorem 2), and the non-convex nGSF.

Every public name is reachable as ``wasserstein_est.NAME`` and is imported on
first use (PEP 562): ``import wasserstein_est`` loads no solver, and a user of
the closed forms pays for NumPy and SciPy only.  The layers:

- ``wasserstein_est`` -- types, closed-form updates, W2 distances (NumPy/SciPy);
- ``wasserstein_est.programs`` -- the cvxpy and CasADi formulations;
- ``wasserstein_est.experiments`` -- the Duffing experiment (scikit-learn,
  matplotlib, Dask).

Public names by theme
---------------------
Types
    Gaussian, GaussianMixture, LinearMeasurement, NonlinearMeasurement
Ready sensors (angles declared; Stone Soup's conventions)
    BearingRange2D, BearingRange3D, BearingOnly2D, BearingOnly3D, RangeOnly
Closed-form updates
    kalman_update, kalman_step, kalman_gain, gain_update, kalman_update_batch,
    gsf_update, gsf_step, gsf_update_batch, mixture_noise_update,
    reduce_mixture, linearize, KalmanStep, GSFStep
Sigma points (one Cholesky-based code, alpha/beta/kappa configurable)
    sigma_points, unscented_transform
Objectives and W2 distances
    w2_gaussian, w2_to_dirac, bures_w2_squared, w2_squared_linear_map,
    joint_second_moment, error_map, component_costs, gsf_bound_objective,
    ngsf_objective
Programs (cvxpy / CasADi)
    solve_kalman_w2, solve_gsf_bound, ngsf_update, ngsf_analytic_optimum,
    w2_mixture
Dynamics and filtering
    LinearDynamics, NonlinearDynamics, predict, predict_monte_carlo,
    MonteCarloPrediction, run_filter, FilterRun, UPDATES;
    many trials at once: GaussianTrials, MixtureTrials, kalman_update_trials,
    gsf_update_trials, predict_trials, run_filter_trials, TrialsStep, TrialsRun
Robust filtering (Wasserstein distributionally robust Kalman filter, NeurIPS 2018)
    wdr_frank_wolfe, wdr_frank_wolfe_batch, WDRResult, wdr_update,
    kl_robust_update, kl_inflation, RobustStep, solve_wdr_sdp,
    worst_case_mse_sdp, load_robust_problem, load_robust_suite, RobustProblem,
    installed_robust_suite
Map-level W2 estimator
    fit_w2_map, w2map_update, W2Map, W2MapResult, sample_joint
Problem suite
    Problem, load_problem, load_suite
Errors and warnings
    SolverFailedError, NGSFFallbackWarning, W2MapFallbackWarning, ProblemFileError, RepairWarning,
    AngleWarning
"""

from importlib import import_module as _import_module

__version__ = "0.1.0"

#: public name -> module (relative to this package) that defines it.
_LAZY = {
    # types
    "Gaussian": ".distributions",
    "GaussianMixture": ".distributions",
    "LinearMeasurement": ".measurement",
    "NonlinearMeasurement": ".nonlinear",
    # ready sensors (bearing / range / elevation, Stone Soup's conventions)
    "BearingRange2D": ".sensors",
    "BearingRange3D": ".sensors",
    "BearingOnly2D": ".sensors",
    "BearingOnly3D": ".sensors",
    "RangeOnly": ".sensors",
    # closed-form updates
    "KalmanStep": ".kalman",
    "gain_update": ".kalman",
    "kalman_gain": ".kalman",
    "kalman_step": ".kalman",
    "kalman_update": ".kalman",
    "kalman_update_batch": ".kalman",
    "GSFStep": ".gsf",
    "gsf_step": ".gsf",
    "gsf_update": ".gsf",
    "gsf_update_batch": ".gsf",
    "mixture_noise_update": ".mixture_noise",
    "reduce_mixture": ".reduction",
    "linearize": ".nonlinear",
    # sigma points
    "sigma_points": ".unscented",
    "unscented_transform": ".unscented",
    # objectives and W2 distances
    "bures_w2_squared": ".wasserstein",
    "w2_gaussian": ".wasserstein",
    "w2_to_dirac": ".wasserstein",
    "component_costs": ".objectives",
    "error_map": ".objectives",
    "gsf_bound_objective": ".objectives",
    "joint_second_moment": ".objectives",
    "ngsf_objective": ".objectives",
    "w2_squared_linear_map": ".objectives",
    # programs (cvxpy / CasADi), loaded on first use
    "solve_kalman_w2": ".programs.linear_map",
    "solve_gsf_bound": ".programs.linear_map",
    "ngsf_update": ".programs.ngsf",
    "ngsf_analytic_optimum": ".programs.ngsf",
    "w2_mixture": ".programs.mixture_w2",
    # dynamics and filtering
    "LinearDynamics": ".dynamics",
    "NonlinearDynamics": ".dynamics",
    "predict": ".prediction",
    "predict_monte_carlo": ".prediction",
    "MonteCarloPrediction": ".prediction",
    "run_filter": ".filtering",
    # many trials at once
    "GaussianTrials": ".trials",
    "MixtureTrials": ".trials",
    "kalman_update_trials": ".trials",
    "gsf_update_trials": ".trials",
    "predict_trials": ".trials",
    "run_filter_trials": ".trials",
    "TrialsStep": ".trials",
    "TrialsRun": ".trials",
    "FilterRun": ".filtering",
    "UPDATES": ".filtering",
    # robust filtering
    "WDRResult": ".robust.frank_wolfe",
    "wdr_frank_wolfe": ".robust.frank_wolfe",
    "wdr_frank_wolfe_batch": ".robust.frank_wolfe",
    "RobustStep": ".robust.update",
    "wdr_update": ".robust.update",
    "kl_robust_update": ".robust.update",
    "kl_inflation": ".robust.update",
    "solve_wdr_sdp": ".programs.wdr_sdp",
    "worst_case_mse_sdp": ".programs.wdr_sdp",
    "load_robust_problem": ".robust.problems",
    "load_robust_suite": ".robust.problems",
    "RobustProblem": ".robust.problems",
    "installed_robust_suite": ".robust.problems",
    # map-level W2 estimator (cvxpy / CasADi loaded only by solver="cvxpy" and map_class="joint")
    "fit_w2_map": ".w2map",
    "w2map_update": ".w2map",
    "W2Map": ".w2map",
    "W2MapResult": ".w2map",
    "sample_joint": ".joint_sampling",
    # problem suite
    "Problem": ".problems",
    "load_problem": ".problems",
    "load_suite": ".problems",
    # errors and warnings
    "SolverFailedError": ".errors",
    "NGSFFallbackWarning": ".errors",
    "W2MapFallbackWarning": ".errors",
    "ProblemFileError": ".errors",
    "RepairWarning": ".errors",
    "AngleWarning": ".errors",
}

__all__ = sorted(_LAZY)


def __getattr__(name: str):
    """Import a public name from its module on first access (PEP 562)."""
    try:
        module = _LAZY[name]
    except KeyError:
        raise AttributeError(f"module 'wasserstein_est' has no attribute {name!r}") from None
    value = getattr(_import_module(module, __name__), name)
    globals()[name] = value  # later look-ups skip this function
    return value


def __dir__():
    return sorted(list(globals()) + __all__)
