"""Objectives: 2-Wasserstein distances and the paper's costs of a map (eqs. (costmod),
(gsf_bound)).

NumPy/SciPy only.
"""
