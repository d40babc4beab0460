"""Filtering: the prediction step, the loop over a trajectory (:func:`~wasserstein_est.run_filter`) and
many trials at once (:func:`~wasserstein_est.run_filter_trials`).

NumPy/SciPy only (the Monte Carlo prediction loads scikit-learn on first use).
"""
