"""The API reference's one table: every public name of ``wasserstein_est`` -> its theme.

``wasserstein_est._LAZY`` says where a public name lives; this table says under which
heading the reference lists it.  A new public name needs one line here (the docs
build fails, naming the line to add, when a name of ``wasserstein_est.__all__`` is in
no theme; ``tests/test_docs.py`` checks the same without building).  A new theme
is one entry of ``THEMES``; a theme with no names yet is left out of the site.
"""

#: theme key -> (heading, one-line introduction), in the order of the reference.
THEMES = {
    "types": ("Types", "Distributions and sensor models; immutable, validated on construction."),
    "updates": ("Closed-form updates", "Kalman, GSF and mixture-noise measurement updates (NumPy/SciPy only)."),
    "w2": ("Objectives and W2 distances", "The paper's objectives and the 2-Wasserstein distances."),
    "filtering": ("Dynamics and filtering", "Prediction through dynamics models and the filter loop."),
    "programs": ("Programs (cvxpy / CasADi)", "The same problems as convex or nonlinear programs, "
                 "checked against the closed forms; the solver is imported on first use."),
    "w2map": ("Map-level W2 estimator", "The paper's objective over the true error, "
              "E||x - T(y)||^2, fitted over a class of maps from joint samples."),
    "robust": ("Robust filtering", "Estimators that hedge against model error over a W2 ball."),
    "ensemble": ("Ensemble and optimal-transport filters", "Ensembles, the EnKF, the particle filter and the "
                 "ensemble transform particle filter (the analysis pushed through the optimal coupling), with "
                 "the Lorenz benchmarks' models."),
    "problems": ("Problem suite", "Measurement-update instances read from JSON files."),
    "experiments": ("Experiments", "Campaigns and their reports."),
    "errors": ("Errors and warnings", "What the toolkit raises or warns with."),
}

#: public name -> theme key (one line per name).
API_THEMES = {
    "Gaussian": "types",
    "GaussianMixture": "types",
    "LinearMeasurement": "types",
    "NonlinearMeasurement": "types",
    "BearingRange2D": "types",
    "BearingRange3D": "types",
    "BearingOnly2D": "types",
    "BearingOnly3D": "types",
    "RangeOnly": "types",
    "kalman_update": "updates",
    "kalman_step": "updates",
    "kalman_gain": "updates",
    "gain_update": "updates",
    "kalman_update_batch": "updates",
    "KalmanStep": "updates",
    "gsf_update": "updates",
    "gsf_step": "updates",
    "gsf_update_batch": "updates",
    "GSFStep": "updates",
    "mixture_noise_update": "updates",
    "reduce_mixture": "updates",
    "linearize": "updates",
    "sigma_points": "updates",
    "unscented_transform": "updates",
    "LinearDynamics": "filtering",
    "NonlinearDynamics": "filtering",
    "predict": "filtering",
    "predict_monte_carlo": "filtering",
    "MonteCarloPrediction": "filtering",
    "run_filter": "filtering",
    "GaussianTrials": "filtering",
    "MixtureTrials": "filtering",
    "kalman_update_trials": "filtering",
    "gsf_update_trials": "filtering",
    "predict_trials": "filtering",
    "run_filter_trials": "filtering",
    "TrialsStep": "filtering",
    "TrialsRun": "filtering",
    "FilterRun": "filtering",
    "UPDATES": "filtering",
    "w2_gaussian": "w2",
    "w2_to_dirac": "w2",
    "bures_w2_squared": "w2",
    "w2_squared_linear_map": "w2",
    "joint_second_moment": "w2",
    "error_map": "w2",
    "component_costs": "w2",
    "gsf_bound_objective": "w2",
    "ngsf_objective": "w2",
    "solve_kalman_w2": "programs",
    "solve_gsf_bound": "programs",
    "ngsf_update": "programs",
    "ngsf_analytic_optimum": "programs",
    "w2_mixture": "programs",
    "W2Map": "w2map",
    "W2MapResult": "w2map",
    "W2MapFallbackWarning": "errors",
    "AngleWarning": "errors",
    "fit_w2_map": "w2map",
    "w2map_update": "w2map",
    "sample_joint": "w2map",
    "RobustProblem": "robust",
    "RobustStep": "robust",
    "WDRResult": "robust",
    "kl_inflation": "robust",
    "installed_robust_suite": "robust",
    "kl_robust_update": "robust",
    "load_robust_problem": "robust",
    "load_robust_suite": "robust",
    "solve_wdr_sdp": "robust",
    "wdr_frank_wolfe": "robust",
    "wdr_frank_wolfe_batch": "robust",
    "wdr_update": "robust",
    "worst_case_mse_sdp": "robust",
    "Ensemble": "ensemble",
    "EnsembleStep": "ensemble",
    "enkf_update": "ensemble",
    "pf_update": "ensemble",
    "etpf_update": "ensemble",
    "hybrid_etpf_update": "ensemble",
    "Localization": "ensemble",
    "gaspari_cohn": "ensemble",
    "lorenz63_dynamics": "ensemble",
    "lorenz96_dynamics": "ensemble",
    "Problem": "problems",
    "load_problem": "problems",
    "load_suite": "problems",
    "SolverFailedError": "errors",
    "NGSFFallbackWarning": "errors",
    "ProblemFileError": "errors",
    "RepairWarning": "errors",
}


def check(public_names) -> list[str]:
    """Problems with the table for these public names; empty when every name has one theme."""
    problems = []
    for name in sorted(set(public_names) - set(API_THEMES)):
        problems.append(f"public name {name!r} is in no API theme: add the line "
                        f"    {name!r}: \"<theme>\",   to API_THEMES in docs/api_themes.py "
                        f"(themes: {', '.join(THEMES)})")
    for name in sorted(set(API_THEMES) - set(public_names)):
        problems.append(f"API_THEMES lists {name!r}, which is not in wasserstein_est.__all__: remove its line")
    for name, theme in sorted(API_THEMES.items()):
        if theme not in THEMES:
            problems.append(f"API_THEMES[{name!r}] = {theme!r} is not a theme of THEMES ({', '.join(THEMES)})")
    return problems


def by_theme(public_names) -> dict[str, list[str]]:
    """theme key -> its names (in table order), themes with no name left out."""
    out = {key: [] for key in THEMES}
    for name, theme in API_THEMES.items():
        if name in public_names:
            out[theme].append(name)
    return {key: names for key, names in out.items() if names}
