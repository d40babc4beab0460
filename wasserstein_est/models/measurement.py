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

from .._validation import as_measurement_matrix, as_square, check_array, check_measurement, freeze
from ..types.gaussian import Frozen
from ..linalg import psd_factor


class LinearMeasurement(Frozen):
    r"""The linear Gaussian sensor :math:`y = C x + n`, :math:`n \sim \mathcal N(0, R)`.

    Parameters
    ----------
    C : array-like (m, n)
        Measurement matrix; for a 1-D sensor (m = 1) also a 1-D row
        ``[c_1, ..., c_n]``.
    R : array-like (m, m)
        Noise covariance, symmetric PSD; for m = 1 also a scalar.  A singular
        ``R`` is accepted; the updates then require :math:`C P C^T + R` to be
        positive definite.
    symmetrize : bool, default False
        Opt-in repair of an asymmetric ``R``.

    Raises
    ------
    ValueError
        If ``C`` or ``R`` is non-finite or of the wrong shape, or ``R`` is
        not symmetric (unless ``symmetrize``) or not PSD.
    """

    __slots__ = ("_C", "_R", "_R_factor")

    def __init__(self, C, R, *, symmetrize: bool = False):
        Cm = check_array(C, "C")
        if Cm.ndim == 2:  # C fixes m; R must match it
            Rm = as_square(R, "R", dim=Cm.shape[0], match="C's rows", kind="sensor", symmetrize=symmetrize)
        else:  # R fixes m; a 1-D C is then a row when m = 1 (and rejected otherwise)
            Rm = as_square(R, "R", kind="sensor", symmetrize=symmetrize)
            Cm = as_measurement_matrix(Cm, Rm.shape[0])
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
    def R_factor(self) -> np.ndarray:
        r"""A factor :math:`L_R` with :math:`L_R L_R^T = R`, shape (m, m), computed once per sensor.

        The lower Cholesky factor, or for a singular ``R`` the eigendecomposition
        factor :math:`U \Lambda_+^{1/2}` (:func:`~wasserstein_est.linalg.psd_factor`);
        the Joseph form's Gram product uses it at every update.
        """
        try:
            return self._R_factor
        except AttributeError:
            pass
        try:
            L = np.linalg.cholesky(self._R)
        except np.linalg.LinAlgError:
            L = psd_factor(self._R)
        object.__setattr__(self, "_R_factor", freeze(L))
        return L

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
