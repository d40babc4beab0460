r"""Ensemble updates: the EnKF (perturbed observations and square root), the bootstrap
particle filter, and the optimal-transport family (ETPF, its hybrid with the ETKF, their
localized forms).

Every update takes an :class:`~wasserstein_est.Ensemble` prior and
returns an :class:`~wasserstein_est.EnsembleStep` (the update
protocol of :mod:`wasserstein_est.filtering.loop`).  NumPy/SciPy and POT only; the
coupling's linear program as a cvxpy program is in :mod:`wasserstein_est.programs.transport_lp`.
"""
