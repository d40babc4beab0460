"""Beliefs: the distributions a filter carries (Gaussian, Gaussian mixture, ensemble).

NumPy/SciPy only.  Every public name is reached as ``wasserstein_est.NAME``.
"""
