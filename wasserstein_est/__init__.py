"""wasserstein_est: state estimation by Wasserstein distance minimization.

The measurement update is posed as finding the map (prior, measurement) ->
posterior whose posterior *error* distribution is closest in 2-Wasserstein
distance to a Dirac at the origin (Prabhat and Bhattacharya).  It recovers
the Kalman filter (Theorem 1), the Gaussian Sum Filter as the minimizer of a
convex upper bound (Theorem 2), and the non-convex nGSF.
"""

from ._validation import RepairWarning
from .distributions import Gaussian, GaussianMixture
from .gsf import GSFStep, gsf_step, gsf_update, gsf_update_batch
from .kalman import KalmanStep, gain_update, kalman_gain, kalman_step, kalman_update, kalman_update_batch
from .measurement import LinearMeasurement
from .mixture_noise import mixture_noise_update
from .mixture_w2 import w2_mixture
from .nonlinear import NonlinearMeasurement, linearize
from .objectives import (
    component_costs,
    error_map,
    gsf_bound_objective,
    joint_second_moment,
    ngsf_objective,
    w2_squared_linear_map,
)
from .reduction import reduce_mixture
from .wasserstein import bures_w2_squared, w2_gaussian, w2_to_dirac

__version__ = "0.1.0"

__all__ = [
    "GSFStep",
    "Gaussian",
    "GaussianMixture",
    "KalmanStep",
    "LinearMeasurement",
    "NonlinearMeasurement",
    "RepairWarning",
    "bures_w2_squared",
    "component_costs",
    "error_map",
    "gain_update",
    "gsf_bound_objective",
    "gsf_step",
    "gsf_update",
    "gsf_update_batch",
    "joint_second_moment",
    "kalman_gain",
    "kalman_step",
    "kalman_update",
    "kalman_update_batch",
    "linearize",
    "mixture_noise_update",
    "ngsf_objective",
    "reduce_mixture",
    "w2_gaussian",
    "w2_mixture",
    "w2_squared_linear_map",
    "w2_to_dirac",
]
