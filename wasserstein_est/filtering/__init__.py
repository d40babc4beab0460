"""Filtering: the prediction step, the loop over a trajectory (:func:`run_filter`) and
many trials at once (:func:`run_filter_trials`).

NumPy/SciPy only (the Monte Carlo prediction loads scikit-learn on first use).
"""
