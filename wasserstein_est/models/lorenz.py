r"""The data-assimilation benchmarks' chaotic models: Lorenz-63 and Lorenz-96, by RK4.

Lorenz-63 (Lorenz 1963; :math:`\sigma = 10`, :math:`\rho = 28`, :math:`\beta = 8/3`):

.. math::

    \dot x = \sigma (y - x), \qquad \dot y = \rho x - y - x z, \qquad \dot z = x y - \beta z.

Lorenz-96 (Lorenz 1996; :math:`n` sites on a ring, forcing :math:`F`):

.. math::

    \dot x_i = (x_{i+1} - x_{i-2})\, x_{i-1} - x_i + F, \qquad i \bmod n.

One model step is the classical fourth-order Runge-Kutta step of length
``dt``, written as DAPPER writes it (``dapper.mods.integration.rk4``), so that
the same initial state gives the same trajectory to round-off.  Everything is
vectorized over members: a state is ``(n,)`` and an ensemble ``(N, n)``.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from .._validation import check_array
from .dynamics import NonlinearDynamics

SIGMA, RHO, BETA = 10.0, 28.0, 8.0 / 3.0


def lorenz63_tendency(X: np.ndarray) -> np.ndarray:
    """Lorenz-63 time derivative of states X (..., 3)."""
    x, y, z = X[..., 0], X[..., 1], X[..., 2]
    return np.stack([SIGMA * (y - x), RHO * x - y - x * z, x * y - BETA * z], axis=-1)


def lorenz96_tendency(X: np.ndarray, forcing: float = 8.0) -> np.ndarray:
    """Lorenz-96 time derivative of states X (..., n), sites on a ring."""
    return (np.roll(X, -1, axis=-1) - np.roll(X, 2, axis=-1)) * np.roll(X, 1, axis=-1) - X + forcing


def rk4_step(tendency: Callable, X: np.ndarray, dt: float) -> np.ndarray:
    r"""One classical Runge-Kutta step :math:`x + \tfrac{dt}{6}(k_1 + 2k_2 + 2k_3 + k_4)`."""
    k1 = dt * tendency(X)
    k2 = dt * tendency(X + k1 / 2)
    k3 = dt * tendency(X + k2 / 2)
    k4 = dt * tendency(X + k3)
    return X + (k1 + 2 * (k2 + k3) + k4) / 6


def integrate(tendency: Callable, X: np.ndarray, dt: float, steps: int) -> np.ndarray:
    """``steps`` RK4 steps of length ``dt`` from X (..., n)."""
    for _ in range(steps):
        X = rk4_step(tendency, X, dt)
    return X


def _check_step(dt, steps) -> tuple[float, int]:
    dt = float(check_array(dt, "dt", ndim=0))
    if not dt > 0:
        raise ValueError(f"dt must be positive; got {dt}")
    if isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or steps < 1:
        raise ValueError(f"steps must be a positive integer (model steps per prediction); got {steps!r}")
    return dt, int(steps)


def _dynamics(tendency: Callable, n: int, dt: float, steps: int, Q) -> NonlinearDynamics:
    Qm = np.zeros((n, n)) if Q is None else Q

    def flow(X):
        return integrate(tendency, np.asarray(X, dtype=float), dt, steps)

    def f(x):  # one state; CasADi traces this when it can (arithmetic only)
        for _ in range(steps):
            k1 = dt * tendency_sym(x)
            k2 = dt * tendency_sym(x + k1 / 2)
            k3 = dt * tendency_sym(x + k2 / 2)
            k4 = dt * tendency_sym(x + k3)
            x = x + (k1 + 2 * (k2 + k3) + k4) / 6
        return x

    tendency_sym = _symbolic(tendency, n)
    return NonlinearDynamics(f, Qm, n, vectorized=flow)


def _symbolic(tendency: Callable, n: int) -> Callable:
    """A tendency on one state written with indexing only (traceable by CasADi)."""
    if tendency is lorenz63_tendency:
        def g(x):
            import casadi as ca
            return ca.vertcat(SIGMA * (x[1] - x[0]), RHO * x[0] - x[1] - x[0] * x[2], x[0] * x[1] - BETA * x[2]) \
                if isinstance(x, (ca.SX, ca.MX)) else lorenz63_tendency(np.asarray(x, dtype=float))
        return g
    forcing = tendency.forcing

    def g96(x):
        import casadi as ca
        if isinstance(x, (ca.SX, ca.MX)):
            return ca.vertcat(*[(x[(i + 1) % n] - x[(i - 2) % n]) * x[(i - 1) % n] - x[i] + forcing
                                for i in range(n)])
        return lorenz96_tendency(np.asarray(x, dtype=float), forcing)
    return g96


def lorenz63_dynamics(dt: float = 0.01, steps: int = 1, Q=None) -> NonlinearDynamics:
    r"""Lorenz-63 as :class:`~wasserstein_est.NonlinearDynamics`: ``steps`` RK4 steps of ``dt``.

    Parameters
    ----------
    dt : float, default 0.01
        Model time step (DAPPER's ``sakov2012``).
    steps : int, default 1
        Model steps per prediction (25 between observations in ``sakov2012``).
    Q : array-like (3, 3), optional
        Process noise added once per prediction; default none.

    Returns
    -------
    NonlinearDynamics
        Its batch map ``f(X)`` runs the RK4 steps on all members at once
        (DAPPER's ``rk4`` to the bit).

    Raises
    ------
    ValueError
        If ``dt`` is not positive or ``steps`` not a positive integer.

    Examples
    --------
    >>> import numpy as np, wasserstein_est as we
    >>> dyn = we.lorenz63_dynamics(dt=0.01, steps=25)
    >>> dyn.f(np.array([[1.509, -1.531, 25.46]])).round(3).tolist()
    [[-1.507, -2.61, 13.248]]
    """
    dt, steps = _check_step(dt, steps)
    return _dynamics(lorenz63_tendency, 3, dt, steps, Q)


def lorenz96_dynamics(n: int = 40, forcing: float = 8.0, dt: float = 0.05, steps: int = 1,
                      Q=None) -> NonlinearDynamics:
    r"""Lorenz-96 with ``n`` sites as :class:`~wasserstein_est.NonlinearDynamics`.

    Parameters
    ----------
    n : int, default 40
        Number of sites (at least 4).
    forcing : float, default 8.0
        :math:`F` (chaotic for :math:`F \gtrsim 6`).
    dt : float, default 0.05
        Model time step (DAPPER's ``sakov2008``).
    steps : int, default 1
        Model steps per prediction.
    Q : array-like (n, n), optional
        Process noise added once per prediction; default none.

    Returns
    -------
    NonlinearDynamics
        Its batch map ``f(X)`` runs the RK4 steps on all members at once.

    Raises
    ------
    ValueError
        If ``n`` < 4, ``forcing`` is not finite, ``dt`` is not positive or
        ``steps`` not a positive integer.
    """
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 4:
        raise ValueError(f"n must be an integer of at least 4 (sites on the ring); got {n!r}")
    forcing = float(check_array(forcing, "forcing", ndim=0))
    dt, steps = _check_step(dt, steps)

    def tendency(X):
        return lorenz96_tendency(X, forcing)

    tendency.forcing = forcing
    return _dynamics(tendency, int(n), dt, steps, Q)
