r"""Dynamics models for the prediction step: :math:`x_{k+1} = F x_k + B u_k + w_k` and :math:`x_{k+1} = f(x_k) + w_k`.

The paper propagates the belief between measurements through the system
dynamics (Section IV: a Duffing oscillator without process noise) and then
applies the measurement update.  Two models, both immutable:

:class:`LinearDynamics`
    :math:`x' = F x + B u + w`, :math:`w \sim \mathcal N(0, Q)`; predicted
    exactly by :func:`~wasserstein_est.predict`.
:class:`NonlinearDynamics`
    :math:`x' = f(x) + w`, :math:`w \sim \mathcal N(0, Q)`; ``f`` is traced
    once with a CasADi symbol (as :class:`~wasserstein_est.NonlinearMeasurement`
    traces ``g``), which gives the automatic Jacobian :math:`\partial f/\partial x`
    of the first-order (EKF) prediction and a compiled map over batches of
    points (sigma points, particles).

``Q`` may be singular or zero (deterministic dynamics, the Duffing case).
Both models offer the same two batch evaluations, ``f(X)`` for points
``X`` (N, n) and ``jacobian(X)`` (N, n, n), which is all the prediction
step uses.
"""

from __future__ import annotations

import numpy as np

from .._validation import callback_output, check_array, check_covariance, freeze
from ..types.gaussian import Frozen
from .nonlinear import trace_callable

#: Relative tolerance of the check that a ``vectorized`` map agrees with ``f`` (round-off of a
#: differently ordered evaluation of the same formula, far below any modelling error).
VECTORIZED_RTOL = 1e-10


def _check_dim(dim_state) -> int:
    if isinstance(dim_state, bool) or not isinstance(dim_state, (int, np.integer)) or dim_state < 1:
        raise ValueError(f"dim_state must be a positive integer; got {dim_state!r}")
    return int(dim_state)


def _check_Q(Q, n: int) -> np.ndarray:
    arr = check_array(Q, "Q")
    if arr.ndim == 0 and n == 1:
        arr = arr.reshape(1, 1)
    if arr.shape != (n, n):
        raise ValueError(f"Q must have shape ({n}, {n}) to match the state dimension; got {arr.shape} "
                         f"(pass Q as an (n, n) array, e.g. np.zeros(({n}, {n})) for no process noise)")
    return check_covariance(arr, "Q")


def _check_points(x, n: int) -> np.ndarray:
    pts = check_array(x, "x", ndim=2)
    if pts.shape[1] != n:
        raise ValueError(f"x must have shape (N, {n}); got {pts.shape}")
    return pts


class LinearDynamics(Frozen):
    r"""Linear Gaussian dynamics :math:`x' = F x + B u + w`, :math:`w \sim \mathcal N(0, Q)`.

    Parameters
    ----------
    F : array-like (n, n)
        State transition matrix (a scalar when n = 1).
    Q : array-like (n, n)
        Process noise covariance, symmetric PSD; zero is allowed.
    B : array-like (n, k), optional
        Control matrix; without it the model takes no control input.

    Raises
    ------
    ValueError
        If ``F`` is not square, ``Q`` or ``B`` does not match it, or any of
        them is non-finite or ``Q`` is not symmetric PSD.

    Examples
    --------
    A constant-velocity model; the prediction of a Gaussian is exact,
    :math:`\mathcal N(F\mu, F P F^T + Q)`:

    >>> import numpy as np
    >>> import wasserstein_est as we
    >>> cv = we.LinearDynamics([[1.0, 1.0], [0.0, 1.0]], 0.1 * np.eye(2))
    >>> pred = we.predict(we.Gaussian([0.0, 1.0], np.eye(2)), cv)
    >>> pred.mean.tolist(), pred.cov.round(6).tolist()
    ([1.0, 1.0], [[2.1, 1.0], [1.0, 1.1]])
    """

    __slots__ = ("_F", "_Q", "_B")

    def __init__(self, F, Q, B=None):
        Fm = check_array(F, "F")
        scalar = Fm.ndim == 0
        if scalar:
            Fm = Fm.reshape(1, 1)
        if Fm.ndim != 2 or Fm.shape[0] != Fm.shape[1]:
            raise ValueError(f"F must be a square (n, n) matrix; got shape {Fm.shape}")
        n = Fm.shape[0]
        q_shape = np.shape(Q)
        if scalar and q_shape not in ((), (1,), (1, 1)) and len(q_shape) == 2 and q_shape[0] == q_shape[1]:
            k = q_shape[0]
            raise ValueError(f"F must have shape ({k}, {k}) to match Q's shape {q_shape}; got a scalar F "
                             f"(a scalar F is a one-state model; pass e.g. {Fm[0, 0]:g} * np.eye({k}))")
        Qm = _check_Q(Q, n)
        Bm = None
        if B is not None:
            Bm = check_array(B, "B")
            if Bm.ndim == 1 and Bm.shape[0] == n:
                Bm = Bm[:, None]  # one control input
            if Bm.ndim != 2 or Bm.shape[0] != n:
                raise ValueError(f"B must have shape ({n}, k) to match F; got {Bm.shape}")
            Bm = freeze(Bm)
        for key, val in (("_F", freeze(Fm)), ("_Q", freeze(Qm)), ("_B", Bm)):
            object.__setattr__(self, key, val)

    @property
    def F(self) -> np.ndarray:
        """State transition matrix, shape (n, n)."""
        return self._F

    @property
    def Q(self) -> np.ndarray:
        """Process noise covariance, shape (n, n)."""
        return self._Q

    @property
    def B(self) -> np.ndarray | None:
        """Control matrix, shape (n, k), or None."""
        return self._B

    @property
    def dim_state(self) -> int:
        """State dimension n."""
        return self._F.shape[0]

    @property
    def dim_control(self) -> int:
        """Control dimension k (0 without ``B``)."""
        return 0 if self._B is None else self._B.shape[1]

    def check_state_dim(self, n: int, what: str = "belief") -> None:
        """Raise ``ValueError`` unless the model acts on states of dimension ``n``."""
        if n != self.dim_state:
            raise ValueError(f"{what} has state dimension {n} but the dynamics matrix F is "
                             f"{self.dim_state} x {self.dim_state}")

    def check_u(self, u) -> np.ndarray | None:
        """Validate a control input of length k (a scalar when k = 1); None means no input."""
        if u is None:
            return None
        if self._B is None:
            raise ValueError("u was given but the dynamics have no control matrix B; pass B= to LinearDynamics")
        arr = check_array(u, "u")
        if arr.ndim == 0 and self.dim_control == 1:
            arr = arr.reshape(1)
        if arr.shape != (self.dim_control,):
            raise ValueError(f"u must have shape ({self.dim_control},) to match B; got {arr.shape}")
        return arr

    def offset(self, u) -> np.ndarray | None:
        """The control term :math:`B u` (n,), or None without control."""
        uv = self.check_u(u)
        return None if uv is None else self._B @ uv

    def f(self, x, u=None) -> np.ndarray:
        """:math:`F x + B u` at points x (N, n) -> (N, n)."""
        pts = _check_points(x, self.dim_state)
        out = pts @ self._F.T
        b = self.offset(u)
        return out if b is None else out + b

    def jacobian(self, x) -> np.ndarray:
        """:math:`F` for each point of x (N, n): (N, n, n) (a read-only broadcast view)."""
        pts = _check_points(x, self.dim_state)
        return np.broadcast_to(self._F, (pts.shape[0], *self._F.shape))

    def __repr__(self) -> str:
        b = "" if self._B is None else f", B={self._B!r}"
        return f"LinearDynamics(F={self._F!r}, Q={self._Q!r}{b})"


class NonlinearDynamics(Frozen):
    r"""Nonlinear dynamics :math:`x' = f(x) + w`, :math:`w \sim \mathcal N(0, Q)`.

    Parameters
    ----------
    f : callable or casadi.Function
        Maps a state (n,) to the next state (n,).  Written with arithmetic,
        NumPy ufuncs or CasADi operations it is traced once with a CasADi
        symbol; the trace is checked against direct calls of ``f``.
    Q : array-like (n, n)
        Process noise covariance, symmetric PSD; zero (deterministic
        dynamics) is allowed.  A scalar is accepted when n = 1.
    dim_state : int
        State dimension n.
    jacobian : callable, optional
        Maps a state (n,) to :math:`\partial f/\partial x` (n, n); overrides
        CasADi's automatic derivative.
    vectorized : callable, optional
        Maps points (N, n) to their images (N, n) in one call (e.g. a
        NumPy integrator over a particle cloud).  Used for every batch
        evaluation instead of the traced map; checked against ``f`` at two
        probe points (relative tolerance :data:`~wasserstein_est.models.dynamics.VECTORIZED_RTOL`).

    Notes
    -----
    An ``f`` that CasADi cannot trace (it calls ``float()``, an ODE solver,
    ...) is accepted: the unscented and Monte Carlo predictions need only
    evaluations.  The first-order prediction then needs ``jacobian=``, and
    :meth:`jacobian` says so.

    Raises
    ------
    ValueError
        If ``dim_state`` is not a positive integer, ``Q`` is malformed, ``f``
        does not map (n,) to (n,), or ``vectorized`` disagrees with ``f``.

    Examples
    --------
    A pendulum step written with NumPy: CasADi traces it, so the Jacobian is
    automatic.

    >>> import numpy as np
    >>> import wasserstein_est as we
    >>> pend = we.NonlinearDynamics(lambda x: np.array([x[0] + 0.1 * x[1], x[1] - 0.1 * np.sin(x[0])]),
    ...                             0.01 * np.eye(2), 2)
    >>> pend.f(np.array([[0.0, 1.0]])).tolist()
    [[0.1, 1.0]]
    >>> pend.jacobian(np.array([[0.0, 1.0]]))[0].round(6).tolist()
    [[1.0, 0.1], [-0.1, 1.0]]
    >>> type(we.predict(we.Gaussian([0.0, 1.0], 1e-4 * np.eye(2)), pend)).__name__   # unscented
    'Gaussian'
    """

    __slots__ = ("_f", "_jac", "_vec", "_Q", "_n", "_fn", "_maps")

    def __init__(self, f, Q, dim_state: int, *, jacobian=None, vectorized=None):
        n = _check_dim(dim_state)
        Qm = _check_Q(Q, n)
        import casadi as ca  # loaded on first use: `import wasserstein_est` pulls no solver

        if isinstance(f, ca.Function):
            x_sym = ca.SX.sym("x", n)
            traced = (x_sym, ca.vec(f(x_sym)))
        elif callable(f):
            traced = trace_callable(f, n)
        else:
            raise ValueError(f"f must be callable or a casadi.Function; got {type(f).__name__}")
        for name, fun in (("jacobian", jacobian), ("vectorized", vectorized)):
            if fun is not None and not callable(fun):
                raise ValueError(f"{name} must be callable; got {type(fun).__name__}")
        fn = None
        if traced is not None:
            x, expr = traced
            if expr.numel() != n:
                raise ValueError(f"f must map a state of length {n} to a state of length {n}; "
                                 f"it returns length {expr.numel()}")
            J = ca.jacobian(expr, x) if jacobian is None else ca.SX.zeros(n, n)
            fn = ca.Function("f_and_jacobian", [x], [expr, J])
        else:
            out = callback_output(f(np.zeros(n)), "f").ravel()
            if out.shape != (n,):
                raise ValueError(f"f must map a state of length {n} to a state of length {n}; "
                                 f"it returns length {out.size}")
        for key, val in (("_f", f), ("_jac", jacobian), ("_vec", vectorized), ("_Q", freeze(Qm)), ("_n", n),
                         ("_fn", fn), ("_maps", {})):
            object.__setattr__(self, key, val)
        if vectorized is not None:
            self._check_vectorized()

    def _check_vectorized(self) -> None:
        probes = np.stack([np.linspace(0.3, 1.1, self._n), np.linspace(-0.7, 0.4, self._n)])
        got = callback_output(self._vec(probes.copy()), "vectorized")
        want = np.array([callback_output(self._f(p), "f", size=self._n) for p in probes])
        if got.shape != want.shape or not np.allclose(got, want, rtol=VECTORIZED_RTOL, atol=1e-12):
            raise ValueError(f"vectorized must map points (N, {self._n}) to f of each point; at two probe points "
                             f"it returns {np.array2string(got.ravel(), precision=6)} where f gives "
                             f"{np.array2string(want.ravel(), precision=6)}")

    @property
    def Q(self) -> np.ndarray:
        """Process noise covariance, shape (n, n)."""
        return self._Q

    @property
    def dim_state(self) -> int:
        """State dimension n."""
        return self._n

    @property
    def has_jacobian(self) -> bool:
        """Whether :meth:`jacobian` is available (``f`` was traced, or ``jacobian=`` given)."""
        return self._jac is not None or self._fn is not None

    def check_state_dim(self, n: int, what: str = "belief") -> None:
        """Raise ``ValueError`` unless the model acts on states of dimension ``n``."""
        if n != self._n:
            raise ValueError(f"{what} has state dimension {n} but the dynamics f take {self._n}")

    def check_u(self, u) -> None:
        """Nonlinear dynamics take no control input: ``u`` must be None."""
        if u is not None:
            raise ValueError("u is only for LinearDynamics with a control matrix B; NonlinearDynamics take none "
                             "(write the control into f)")

    def _mapped(self, N: int):
        if N not in self._maps:
            self._maps[N] = self._fn.map(N)
        return self._maps[N]

    def f(self, x) -> np.ndarray:
        """``f`` at points x (N, n) -> (N, n): the ``vectorized`` map, else the traced CasADi map.

        Raises
        ------
        ValueError
            If ``x`` has the wrong shape or ``f`` is not finite at some point.
        """
        pts = _check_points(x, self._n)
        N = pts.shape[0]
        if self._vec is not None:
            out = callback_output(self._vec(pts), "vectorized", shape=(N, self._n))
        elif self._fn is not None:
            out = np.array(self._mapped(N)(pts.T)[0], dtype=float).T.reshape(N, self._n)
        else:
            out = np.array([callback_output(self._f(p), "f", size=self._n) for p in pts]).reshape(N, self._n)
        if not np.all(np.isfinite(out)):
            raise ValueError("f is not finite at some of the points")
        return out

    def jacobian(self, x) -> np.ndarray:
        r""":math:`\partial f/\partial x` at points x (N, n) -> (N, n, n).

        Raises
        ------
        ValueError
            If no Jacobian is available (``f`` could not be traced and no
            ``jacobian=`` was given) or it is not finite at some point.
        """
        pts = _check_points(x, self._n)
        N, n = pts.shape
        if self._jac is not None:
            jacs = np.array([callback_output(self._jac(p), "jacobian", shape=(n, n)) for p in pts])
        elif self._fn is not None:
            jac = self._mapped(N)(pts.T)[1]
            jacs = np.array(jac, dtype=float).reshape(n, N, n).transpose(1, 0, 2)  # [J_1 | J_2 | ...]
        else:
            raise ValueError("the dynamics have no Jacobian: f could not be traced by CasADi; pass jacobian= to "
                             "NonlinearDynamics, or predict with method='unscented' or 'monte-carlo'")
        if not np.all(np.isfinite(jacs)):
            raise ValueError("the Jacobian of f is not finite at some of the points")
        return jacs

    def __repr__(self) -> str:
        name = getattr(self._f, "__name__", None)
        if name is None:  # a casadi.Function has .name()
            name = self._f.name() if callable(getattr(self._f, "name", None)) else type(self._f).__name__
        return f"NonlinearDynamics(f={name}, Q={self._Q!r}, dim_state={self._n})"
