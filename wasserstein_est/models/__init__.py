"""Models: dynamics (how the state moves) and sensors (how it is measured), with the
sigma points that linearize them.

NumPy/SciPy only.  Every public name is reached as ``wasserstein_est.NAME``.
"""
