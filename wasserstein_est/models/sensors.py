r"""Ready sensor models: bearing, range and elevation of a target seen from a sensor position.

Each model is a :class:`~wasserstein_est.NonlinearMeasurement` with its
angular outputs declared (``angles``), so innovations are wrapped to
:math:`[-\pi, \pi)` and sigma-point means of angles are circular means: a
track that crosses :math:`\pm 180^\circ` needs nothing more.  The conventions
are Stone Soup's (``stonesoup.models.measurement.nonlinear``): with the target
position :math:`p = (x_{m_0}, x_{m_1}[, x_{m_2}])` picked from the state by
``mapping`` and the sensor at :math:`s`, :math:`\Delta = p - s`,

.. math::

    \phi = \operatorname{atan2}(\Delta_y, \Delta_x) \ \text{(bearing)}, \qquad
    \theta = \operatorname{atan2}\big(\Delta_z, \sqrt{\Delta_x^2 + \Delta_y^2}\big)
    \ \text{(elevation)}, \qquad
    \rho = \lVert \Delta \rVert \ \text{(range)},

and the outputs, in Stone Soup's order:

=======================  ============================  ========================================
model                    outputs                       Stone Soup
=======================  ============================  ========================================
:class:`BearingRange2D`  :math:`(\phi, \rho)`          ``CartesianToBearingRange``
:class:`BearingRange3D`  :math:`(\theta, \phi, \rho)`  ``CartesianToElevationBearingRange``
:class:`BearingOnly2D`   :math:`(\phi)`                ``Cartesian2DToBearing``
:class:`BearingOnly3D`   :math:`(\theta, \phi)`        ``CartesianToElevationBearing``
:class:`RangeOnly`       :math:`(\rho)`                the range of ``CartesianToBearingRange``
=======================  ============================  ========================================

The elevation is written with ``atan2`` (Stone Soup: :math:`\arcsin(\Delta_z / \rho)`,
the same value, better conditioned near the poles).  The Jacobians are exact:
CasADi differentiates these expressions (a hand-written ``jacobian=`` would make
the ``evaluate`` of :class:`~wasserstein_est.NonlinearMeasurement` loop in Python);
the tests compare them with the closed forms (to 1e-12) and with Stone Soup's
finite-difference Jacobians (to 1e-5 relative, the accuracy of forward differences);
an EKF track across :math:`\pm 180^\circ` equals Stone Soup's ``ExtendedKalmanUpdater``
to about 1e-6 m (the finite differences again).  At the sensor position
(:math:`\Delta = 0`) the bearing and range have no derivative and evaluating
there raises ``ValueError``.  A sensor rotation (Stone Soup's ``rotation_offset``)
is not modelled: subtract a heading from the bearing yourself.
"""

from __future__ import annotations

import numpy as np

from .nonlinear import NonlinearMeasurement

__all__ = ["BearingOnly2D", "BearingOnly3D", "BearingRange2D", "BearingRange3D", "RangeOnly"]


def check_mapping(mapping, dim_state: int, sizes: tuple[int, ...], name: str) -> tuple[int, ...]:
    """``mapping`` as distinct state indices in ``0 .. dim_state - 1`` whose count is one of ``sizes``.

    Raises
    ------
    ValueError
        Naming the model, what was expected and what arrived.
    """
    try:
        idx = np.atleast_1d(np.asarray(mapping))
    except (TypeError, ValueError):
        idx = np.array([None])
    if isinstance(dim_state, bool) or not isinstance(dim_state, (int, np.integer)) or dim_state < 1:
        raise ValueError(f"{name}: dim_state must be a positive integer; got {dim_state!r}")
    want = " or ".join(str(s) for s in sizes)
    if (idx.ndim != 1 or idx.dtype.kind not in "iu" or idx.size not in sizes or np.any(idx < 0)
            or np.any(idx >= dim_state) or len(set(idx.tolist())) != idx.size):
        example = tuple(range(sizes[0]))
        raise ValueError(f"{name}: mapping must be {want} distinct indices of the position in the state, in "
                         f"0..{dim_state - 1} (e.g. mapping={example}); got {mapping!r}")
    return tuple(int(i) for i in idx)


def check_position(position, size: int, name: str) -> tuple[float, ...]:
    """The sensor position as ``size`` finite floats."""
    try:
        arr = np.asarray(position, dtype=float).ravel()
    except (TypeError, ValueError):
        arr = np.array([np.nan])
    if arr.size != size or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: sensor_position must be {size} finite numbers (one per mapped coordinate); "
                         f"got {position!r}")
    return tuple(float(v) for v in arr)


def _expressions(x, mapping, position):
    """CasADi bearing, elevation (3-D) and range of the mapped position relative to the sensor."""
    import casadi as ca

    d = [x[i] - s for i, s in zip(mapping, position)]
    horizontal = ca.sqrt(d[0] ** 2 + d[1] ** 2)
    out = {"bearing": ca.atan2(d[1], d[0])}
    if len(d) == 3:
        out["elevation"] = ca.atan2(d[2], horizontal)
        out["range"] = ca.sqrt(d[0] ** 2 + d[1] ** 2 + d[2] ** 2)
    else:
        out["range"] = horizontal
    return out


class PositionSensor(NonlinearMeasurement):
    """A sensor measuring angles and/or range of the mapped position (the base of this module's models)."""

    __slots__ = ("_mapping", "_position")
    #: Output names, in order; set by each model (3-D models name "elevation").
    OUTPUTS: tuple[str, ...] = ()
    #: Allowed lengths of ``mapping`` (2: planar, 3: spatial).
    SIZES: tuple[int, ...] = (2,)

    def __init__(self, R, dim_state: int, *, mapping=None, sensor_position=None):
        import casadi as ca

        name = type(self).__name__
        mapping = tuple(range(self.SIZES[0])) if mapping is None else mapping
        idx = check_mapping(mapping, dim_state, self.SIZES, name)
        pos = check_position(np.zeros(len(idx)) if sensor_position is None else sensor_position, len(idx), name)
        x = ca.SX.sym("x", int(dim_state))
        expr = _expressions(x, idx, pos)
        g = ca.Function(name, [x], [ca.vertcat(*[expr[o] for o in self.OUTPUTS])])
        angles = [j for j, o in enumerate(self.OUTPUTS) if o in ("bearing", "elevation")] or None
        super().__init__(g, R, int(dim_state), angles=angles)
        object.__setattr__(self, "_mapping", idx)
        object.__setattr__(self, "_position", pos)

    @property
    def mapping(self) -> tuple[int, ...]:
        """State indices of the target position."""
        return self._mapping

    @property
    def sensor_position(self) -> tuple[float, ...]:
        """The sensor's position (the origin of the bearings and ranges)."""
        return self._position

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(R={self.R.tolist()!r}, dim_state={self.dim_state}, "
                f"mapping={self._mapping}, sensor_position={self._position}) -> {', '.join(self.OUTPUTS)}")


class BearingRange2D(PositionSensor):
    r"""Bearing and range in the plane, :math:`y = (\phi, \rho) + n` (Stone Soup's ``CartesianToBearingRange``).

    Parameters
    ----------
    R : array-like (2, 2)
        Noise covariance of (bearing [rad], range).
    dim_state : int
        State dimension.
    mapping : (int, int), default (0, 1)
        State indices of the target's x and y.
    sensor_position : (float, float), default (0, 0)

    Raises
    ------
    ValueError
        If ``mapping`` is not distinct state indices of the right count, ``sensor_position`` is not finite
        numbers of that count, or ``R`` does not match the outputs.

    Examples
    --------
    >>> import numpy as np, wasserstein_est as we
    >>> meas = we.BearingRange2D(np.diag([0.01**2, 0.5**2]), dim_state=4, mapping=(0, 2))
    >>> np.round(meas.g([[0.0, 1.0, 3.0, 0.0]]), 4)  # the target at (0, 3): bearing pi/2, range 3
    array([[1.5708, 3.    ]])
    >>> meas.angles
    (0,)
    """

    OUTPUTS = ("bearing", "range")


class BearingRange3D(PositionSensor):
    r"""Elevation, bearing and range, :math:`y = (\theta, \phi, \rho) + n` (``CartesianToElevationBearingRange``).

    Parameters
    ----------
    R : array-like (3, 3)
        Noise covariance of (elevation [rad], bearing [rad], range).
    dim_state : int
    mapping : (int, int, int), default (0, 1, 2)
        State indices of the target's x, y and z.
    sensor_position : (float, float, float), default (0, 0, 0)

    Raises
    ------
    ValueError
        If ``mapping`` is not distinct state indices of the right count, ``sensor_position`` is not finite
        numbers of that count, or ``R`` does not match the outputs.
    """

    OUTPUTS = ("elevation", "bearing", "range")
    SIZES = (3,)


class BearingOnly2D(PositionSensor):
    r"""Bearing only in the plane, :math:`y = \phi + n` (Stone Soup's ``Cartesian2DToBearing``).

    Parameters
    ----------
    R : array-like (1, 1) or float
        Bearing noise variance [rad^2].
    dim_state : int
    mapping : (int, int), default (0, 1)
    sensor_position : (float, float), default (0, 0)

    Raises
    ------
    ValueError
        If ``mapping`` is not distinct state indices of the right count, ``sensor_position`` is not finite
        numbers of that count, or ``R`` does not match the outputs.
    """

    OUTPUTS = ("bearing",)


class BearingOnly3D(PositionSensor):
    r"""Elevation and bearing, :math:`y = (\theta, \phi) + n` (Stone Soup's ``CartesianToElevationBearing``).

    Parameters
    ----------
    R : array-like (2, 2)
        Noise covariance of (elevation, bearing) [rad^2].
    dim_state : int
    mapping : (int, int, int), default (0, 1, 2)
    sensor_position : (float, float, float), default (0, 0, 0)

    Raises
    ------
    ValueError
        If ``mapping`` is not distinct state indices of the right count, ``sensor_position`` is not finite
        numbers of that count, or ``R`` does not match the outputs.
    """

    OUTPUTS = ("elevation", "bearing")
    SIZES = (3,)


class RangeOnly(PositionSensor):
    r"""Range only, :math:`y = \lVert p - s \rVert + n`, in the plane or in space (by the length of ``mapping``).

    Parameters
    ----------
    R : array-like (1, 1) or float
        Range noise variance.
    dim_state : int
    mapping : 2 or 3 ints, default (0, 1)
    sensor_position : 2 or 3 floats, default the origin

    Raises
    ------
    ValueError
        If ``mapping`` is not distinct state indices of the right count, ``sensor_position`` is not finite
        numbers of that count, or ``R`` does not match the outputs.
    """

    OUTPUTS = ("range",)
    SIZES = (2, 3)
