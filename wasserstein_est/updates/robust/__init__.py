"""The Wasserstein distributionally robust Kalman filter (Shafieezadeh-Abadeh et al., NeurIPS 2018).

NumPy/SciPy only: the Frank-Wolfe solver of the minimax problem, the robust
measurement updates (the problem files are in
:mod:`wasserstein_est.suite.robust`).  The equivalent SDP lives in
:mod:`wasserstein_est.programs.wdr_sdp` (cvxpy), loaded only when asked for.
"""
