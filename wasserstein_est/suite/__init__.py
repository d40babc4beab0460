"""Problem files: the linear-map suite (:mod:`~wasserstein_est.suite.problems`) and the
robust suite (:mod:`~wasserstein_est.suite.robust`), installed as
``wasserstein_est.problem_suite``.
"""
