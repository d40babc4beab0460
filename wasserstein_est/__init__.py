"""wasserstein_est: state estimation by Wasserstein distance minimization.

The measurement update is posed as finding the map (prior, measurement) ->
posterior whose posterior *error* distribution is closest in 2-Wasserstein
distance to a Dirac at the origin (Prabhat and Bhattacharya).  It recovers
the Kalman filter (Theorem 1), the Gaussian Sum Filter as the minimizer of a
convex upper bound (Theorem 2), and the non-convex nGSF.

Every public name is reachable as ``wasserstein_est.NAME`` and is imported on
first use (PEP 562): ``import wasserstein_est`` loads no solver, and a user of
the closed forms pays for NumPy and SciPy only.  The layers:

- ``wasserstein_est`` -- NumPy/SciPy only, grouped by role: ``types/`` (beliefs:
  Gaussian, mixture, ensemble), ``models/`` (dynamics and sensors), ``updates/``
  (one family a module: Kalman, GSF, mixture noise, W2 map, robust, ensemble/OT),
  ``filtering/`` (predict, the loop, trials), ``objectives/`` (W2 distances and the
  paper's costs), ``suite/`` (problem files);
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
Ensembles and optimal-transport ensemble filters
    Ensemble, EnsembleStep, enkf_update, pf_update, etpf_update,
    hybrid_etpf_update, Localization, gaspari_cohn, lorenz63_dynamics,
    lorenz96_dynamics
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
    "Gaussian": ".types.gaussian",
    "GaussianMixture": ".types.gaussian",
    "LinearMeasurement": ".models.measurement",
    "NonlinearMeasurement": ".models.nonlinear",
    # ready sensors (bearing / range / elevation, Stone Soup's conventions)
    "BearingRange2D": ".models.sensors",
    "BearingRange3D": ".models.sensors",
    "BearingOnly2D": ".models.sensors",
    "BearingOnly3D": ".models.sensors",
    "RangeOnly": ".models.sensors",
    # closed-form updates
    "KalmanStep": ".updates.kalman",
    "gain_update": ".updates.kalman",
    "kalman_gain": ".updates.kalman",
    "kalman_step": ".updates.kalman",
    "kalman_update": ".updates.kalman",
    "kalman_update_batch": ".updates.kalman",
    "GSFStep": ".updates.gsf",
    "gsf_step": ".updates.gsf",
    "gsf_update": ".updates.gsf",
    "gsf_update_batch": ".updates.gsf",
    "mixture_noise_update": ".updates.mixture_noise",
    "reduce_mixture": ".updates.reduction",
    "linearize": ".models.nonlinear",
    # sigma points
    "sigma_points": ".models.unscented",
    "unscented_transform": ".models.unscented",
    # objectives and W2 distances
    "bures_w2_squared": ".objectives.wasserstein",
    "w2_gaussian": ".objectives.wasserstein",
    "w2_to_dirac": ".objectives.wasserstein",
    "component_costs": ".objectives.costs",
    "error_map": ".objectives.costs",
    "gsf_bound_objective": ".objectives.costs",
    "joint_second_moment": ".objectives.costs",
    "ngsf_objective": ".objectives.costs",
    "w2_squared_linear_map": ".objectives.costs",
    # programs (cvxpy / CasADi), loaded on first use
    "solve_kalman_w2": ".programs.linear_map",
    "solve_gsf_bound": ".programs.linear_map",
    "ngsf_update": ".programs.ngsf",
    "ngsf_analytic_optimum": ".programs.ngsf",
    "w2_mixture": ".programs.mixture_w2",
    # dynamics and filtering
    "LinearDynamics": ".models.dynamics",
    "NonlinearDynamics": ".models.dynamics",
    "predict": ".filtering.prediction",
    "predict_monte_carlo": ".filtering.prediction",
    "MonteCarloPrediction": ".filtering.prediction",
    "run_filter": ".filtering.loop",
    # many trials at once
    "GaussianTrials": ".filtering.trials",
    "MixtureTrials": ".filtering.trials",
    "kalman_update_trials": ".filtering.trials",
    "gsf_update_trials": ".filtering.trials",
    "predict_trials": ".filtering.trials",
    "run_filter_trials": ".filtering.trials",
    "TrialsStep": ".filtering.trials",
    "TrialsRun": ".filtering.trials",
    "FilterRun": ".filtering.loop",
    "UPDATES": ".filtering.loop",
    # robust filtering
    "WDRResult": ".updates.robust.frank_wolfe",
    "wdr_frank_wolfe": ".updates.robust.frank_wolfe",
    "wdr_frank_wolfe_batch": ".updates.robust.frank_wolfe",
    "RobustStep": ".updates.robust.update",
    "wdr_update": ".updates.robust.update",
    "kl_robust_update": ".updates.robust.update",
    "kl_inflation": ".updates.robust.update",
    "solve_wdr_sdp": ".programs.wdr_sdp",
    "worst_case_mse_sdp": ".programs.wdr_sdp",
    "load_robust_problem": ".suite.robust",
    "load_robust_suite": ".suite.robust",
    "RobustProblem": ".suite.robust",
    "installed_robust_suite": ".suite.robust",
    # map-level W2 estimator (cvxpy / CasADi loaded only by solver="cvxpy" and map_class="joint")
    "fit_w2_map": ".updates.w2map",
    "w2map_update": ".updates.w2map",
    "W2Map": ".updates.w2map",
    "W2MapResult": ".updates.w2map",
    "sample_joint": ".updates.joint_sampling",
    # ensembles and optimal-transport ensemble filters
    "Ensemble": ".types.ensemble",
    "EnsembleStep": ".updates.ensemble.common",
    "enkf_update": ".updates.ensemble.enkf",
    "pf_update": ".updates.ensemble.pf",
    "etpf_update": ".updates.ensemble.etpf",
    "hybrid_etpf_update": ".updates.ensemble.hybrid",
    "Localization": ".updates.ensemble.localization",
    "gaspari_cohn": ".updates.ensemble.localization",
    "lorenz63_dynamics": ".models.lorenz",
    "lorenz96_dynamics": ".models.lorenz",
    # problem suite
    "Problem": ".suite.problems",
    "load_problem": ".suite.problems",
    "load_suite": ".suite.problems",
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
