"""Measurement updates, one family a module: Kalman (Theorem 1), Gaussian sum (Theorem 2),
mixture noise, the map-level W2 estimator, the Wasserstein robust Kalman filter
(``robust/``).

Each update follows the protocol of :mod:`wasserstein_est.filtering.loop`:
``update(prior, meas, y, **kwargs)``.  NumPy/SciPy only; the cvxpy and CasADi forms of
the same problems live in :mod:`wasserstein_est.programs`.
"""
