r"""The Duffing oscillator of the paper's Section IV, propagated for particle clouds.

.. math:: \dot x_1 = x_2, \qquad \dot x_2 = -x_1 - 0.25\,x_2 - x_1^3.

Propagation is classical fixed-step fourth-order Runge-Kutta, vectorized
over particles.  With the default step, 0.01 s, the error over one 0.5 s
sample interval (against ``scipy.integrate.solve_ivp``, DOP853 at rtol
1e-12) is below 2e-8 for initial states with :math:`\|x\| \le 2` (1.2e-8 at
most on the circle of radius 2) and below 1e-6 up to :math:`\|x\| \approx 6`
(the cubic term stiffens the flow), far below the measurement noise (standard
deviation 0.32); halving the step divides it by ~16.

Its flow map over one sample interval is the
:class:`~wasserstein_est.NonlinearDynamics` instance
:func:`duffing_dynamics` (no process noise): the same RK4 recursion is traced
by CasADi (the automatic Jacobian of the first-order prediction) and runs in
NumPy over clouds and sigma points.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from ..._validation import check_array
from ...models.dynamics import NonlinearDynamics

DAMPING = 0.25
DEFAULT_RK4_STEP = 0.01


def duffing_rhs(x: np.ndarray) -> np.ndarray:
    """Vector field for states ``x`` of shape (..., 2)."""
    return np.stack(_rhs(x[..., 0], x[..., 1]), axis=-1)


def propagate(x, duration: float, *, step: float = DEFAULT_RK4_STEP) -> np.ndarray:
    """Propagate states (N, 2) or (2,) over ``duration`` seconds by RK4 with steps of at most ``step``.

    Raises
    ------
    ValueError
        On non-finite states, a wrong shape, or a non-positive step or negative duration.
    """
    arr = check_array(x, "x")
    if arr.shape[-1:] != (2,) or arr.ndim > 2:
        raise ValueError(f"x must have shape (2,) or (N, 2); got {arr.shape}")
    if not np.isfinite(duration) or duration < 0:
        raise ValueError(f"duration must be a finite non-negative number; got {duration!r}")
    if not np.isfinite(step) or step <= 0:
        raise ValueError(f"step must be a positive number; got {step!r}")
    n_steps = _n_steps(duration, step)
    if n_steps == 0:
        return arr
    x1, x2 = _rk4(arr[..., 0], arr[..., 1], duration / n_steps, n_steps)
    return np.stack([x1, x2], axis=-1)


def _n_steps(duration: float, step: float) -> int:
    return int(np.ceil(duration / step - 1e-12)) if duration > 0 else 0


def _rhs(x1, x2):
    # x1 * x1 * x1, not x1**3: NumPy evaluates an array to the power 3 by pow() per element, 8x slower over
    # the RK4 loop of a 2000-particle cloud; the two differ by round-off (an ulp or two)
    return x2, -x1 - DAMPING * x2 - x1 * x1 * x1


def _rk4(x1, x2, h: float, n_steps: int):
    """``n_steps`` RK4 steps of size ``h`` on the components (floats, arrays or CasADi symbols alike)."""
    half, sixth = 0.5 * h, h / 6.0
    for _ in range(n_steps):
        a1, a2 = _rhs(x1, x2)
        b1, b2 = _rhs(x1 + half * a1, x2 + half * a2)
        c1, c2 = _rhs(x1 + half * b1, x2 + half * b2)
        d1, d2 = _rhs(x1 + h * c1, x2 + h * c2)
        x1 = x1 + sixth * (a1 + 2.0 * b1 + 2.0 * c1 + d1)
        x2 = x2 + sixth * (a2 + 2.0 * b2 + 2.0 * c2 + d2)
    return x1, x2


@lru_cache(maxsize=16)
def duffing_dynamics(dt: float, step: float = DEFAULT_RK4_STEP) -> NonlinearDynamics:
    r"""The Duffing flow map over ``dt`` seconds (RK4, steps of at most ``step``) as dynamics with :math:`Q = 0`.

    ``f`` is the RK4 recursion on one state (traced by CasADi for the
    Jacobian); batches run through :func:`propagate`, the same recursion in
    NumPy.  Cached per ``(dt, step)`` (the model is immutable).

    Raises
    ------
    ValueError
        If ``dt`` is not a finite positive number or ``step`` not positive.
    """
    if not np.isfinite(dt) or dt <= 0:
        raise ValueError(f"dt must be a finite positive number; got {dt!r}")
    if not np.isfinite(step) or step <= 0:
        raise ValueError(f"step must be a positive number; got {step!r}")
    n_steps = _n_steps(dt, step)
    h = dt / n_steps

    def duffing_flow(x):
        return list(_rk4(x[0], x[1], h, n_steps))

    return NonlinearDynamics(duffing_flow, np.zeros((2, 2)), 2,
                             vectorized=lambda X: propagate(X, dt, step=step))
