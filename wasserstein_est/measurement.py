r"""Measurement models.

The paper's sensor is linear with additive Gaussian noise, eq. (meas) with
:math:`g(x) = C x`:

.. math:: y = C x + n, \qquad n \sim \mathcal N(0, R).

Every update in this package takes a measurement model; a nonlinear model
enters the same machinery by providing, per prior component, a linear model
(a linearization), so the updates are written against :class:`LinearMeasurement`.
"""

from __future__ import annotations

import numpy as np

from ._validation import check_array, check_covariance, check_measurement, freeze
from .distributions import _Frozen


class LinearMeasurement(_Frozen):
    r"""The linear Gaussian sensor :math:`y = C x + n`, :math:`n \sim \mathcal N(0, R)`.

    Parameters
    ----------
    C : array-like (m, n)
        Measurement matrix.
    R : array-like (m, m)
        Noise covariance, symmetric PSD.  A singular ``R`` is accepted; the
        updates then require :math:`C P C^T + R` to be positive definite.
    symmetrize : bool, default False
        Opt-in repair of an asymmetric ``R``.
    """

    __slots__ = ("_C", "_R")

    def __init__(self, C, R, *, symmetrize: bool = False):
        Cm = check_array(C, "C", ndim=2)
        Rm = check_covariance(R, "R", symmetrize=symmetrize)
        if Rm.ndim != 2 or Rm.shape[0] != Cm.shape[0]:
            raise ValueError(f"R must have shape ({Cm.shape[0]}, {Cm.shape[0]}) to match C's rows; got {Rm.shape}")
        object.__setattr__(self, "_C", freeze(Cm))
        object.__setattr__(self, "_R", freeze(Rm))

    @property
    def C(self) -> np.ndarray:
        """Measurement matrix, shape (m, n)."""
        return self._C

    @property
    def R(self) -> np.ndarray:
        """Noise covariance, shape (m, m)."""
        return self._R

    @property
    def dim_state(self) -> int:
        """State dimension n."""
        return self._C.shape[1]

    @property
    def dim_meas(self) -> int:
        """Measurement dimension m."""
        return self._C.shape[0]

    def check_state_dim(self, n: int, what: str = "prior") -> None:
        """Raise ``ValueError`` unless the model acts on states of dimension ``n``."""
        if n != self.dim_state:
            raise ValueError(
                f"{what} has state dimension {n} but the measurement matrix C has {self.dim_state} columns"
            )

    def check_y(self, y) -> np.ndarray:
        """Validate a measurement of length m (finite; a scalar is accepted when m = 1)."""
        return check_measurement(y, self.dim_meas)

    def __repr__(self) -> str:
        return f"LinearMeasurement(C={self._C!r}, R={self._R!r})"
