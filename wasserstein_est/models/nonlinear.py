r"""Nonlinear measurements :math:`y = g(x) + n` and their per-component linearizations.

The paper's future work: "relax the linear Gaussian measurement restriction".
Each prior component :math:`\mathcal N(x_i, P_i)` is given its own affine model

.. math:: y \approx C_i x + b_i + n_i, \qquad n_i \sim \mathcal N(0, R + \Omega_i),

after which every linear machinery of the package applies unchanged
(:func:`~wasserstein_est.gsf_update`, :func:`~wasserstein_est.kalman_update`,
the cvxpy programs, :func:`~wasserstein_est.ngsf_update`).  Two ways:

``"first-order"`` (extended Kalman / Gaussian-sum filter)
    :math:`C_i = \partial g/\partial x\,(x_i)`, :math:`b_i = g(x_i) - C_i x_i`,
    :math:`\Omega_i = 0`.
``"unscented"`` (statistical linear regression on sigma points)
    with sigma points :math:`\chi_j` of :math:`\mathcal N(x_i, P_i)` and weights
    :math:`w_j`: :math:`\bar y = \sum_j w^m_j g(\chi_j)`,
    :math:`P_{xy} = \sum_j w^c_j (\chi_j - x_i)(g(\chi_j) - \bar y)^T`,
    :math:`P_{yy} = \sum_j w^c_j (g(\chi_j) - \bar y)(\cdot)^T`; then
    :math:`C_i = P_{xy}^T P_i^{-1}`, :math:`b_i = \bar y - C_i x_i` and the
    linearization error :math:`\Omega_i = P_{yy} - C_i P_i C_i^T` is added to
    the noise.  The sigma points are :mod:`wasserstein_est.models.unscented`'s
    (Cholesky factor; ``unscented_params`` sets :math:`\alpha, \beta, \kappa`,
    default 1, 2, 0, which keep every covariance weight non-negative, so
    :math:`\Omega_i` is PSD).

Angles.  A sensor with angular outputs (a bearing) is declared with
``angles=[0]`` (the indices of the outputs that live on the circle) or a
general ``residual(a, b)``.  Then the innovation :math:`y - \hat y_i`, the
sigma-point deviations :math:`g(\chi_j) - \bar y` and hence the weights'
likelihoods use the residual (angles wrapped to :math:`[-\pi, \pi)`), and the
sigma-point mean of an angle is the circular mean
:math:`\operatorname{atan2}(\sum_j W^m_j \sin\theta_j, \sum_j W^m_j \cos\theta_j)`
(with a user ``residual``: :math:`g(\chi_0) + \sum_j W^m_j\, r(g(\chi_j), g(\chi_0))`,
the mean in the residual's chart about the central point).

The Jacobian comes from CasADi's automatic differentiation of ``g`` when the
user gives none: ``g`` is traced once with a symbolic state, which works for
functions written with arithmetic, NumPy ufuncs or CasADi operations.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Literal

import numpy as np

from .._validation import callback_output, as_square, check_array, check_measurement, freeze
from ..types.gaussian import Frozen
from ..linalg import symmetric_part
from .measurement import LinearMeasurement
from .unscented import check_unscented_params, sigma_points_unchecked

#: Largest state dimension of a nonlinear sensor: g is traced with a CasADi symbol of that
#: length (and the unscented linearization uses 2n + 1 sigma points per component).
MAX_DIM_STATE = 100_000

Linearization = Literal["first-order", "unscented"]
LINEARIZATIONS = ("first-order", "unscented")


def trace_callable(g, n: int):
    """CasADi expression of g(x) for a symbolic x, or None if g cannot be traced."""
    import casadi as ca  # loaded on first use: `import wasserstein_est` pulls no solver

    x = ca.SX.sym("x", n)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FutureWarning)  # casadi's notice about numpy ufuncs on SX
            out = g(x)
        if isinstance(out, np.ndarray):
            out = ca.vertcat(*[ca.SX(v) for v in out.ravel().tolist()])
        elif isinstance(out, (list, tuple)):
            out = ca.vertcat(*[ca.SX(v) for v in out])
        else:
            out = ca.SX(out)
        expr = ca.vec(out)
        # A trace can succeed and still be wrong (float() of a symbol gives nan, for one):
        # check it against direct numeric calls of g at two points.
        fn = ca.Function("g_traced", [x], [expr])
        for probe in (np.linspace(0.3, 1.1, n), np.linspace(-0.7, 0.4, n)):
            direct = callback_output(g(probe), "g").ravel()
            traced = np.array(fn(probe), dtype=float).ravel()
            if direct.shape != traced.shape or not np.allclose(traced, direct, rtol=1e-10, atol=1e-12):
                return None
        return x, expr
    except Exception:  # any failure to trace means: no automatic Jacobian
        return None


class NonlinearMeasurement(Frozen):
    r"""The sensor :math:`y = g(x) + n`, :math:`n \sim \mathcal N(0, R)`.

    Parameters
    ----------
    g : callable or casadi.Function
        Maps a state (n,) to a measurement (m,) (or a scalar when m = 1).
    R : array-like (m, m)
        Noise covariance, symmetric PSD.
    dim_state : int
        State dimension n.
    jacobian : callable, optional
        Maps a state (n,) to :math:`\partial g/\partial x` (m, n).  When
        omitted, CasADi differentiates ``g`` (which must then be traceable).
    angles : sequence of int, optional
        Indices of the outputs that are angles in radians (e.g. ``[0]`` for
        a bearing-range sensor): their residuals are wrapped to
        :math:`[-\pi, \pi)` and their sigma-point means are circular means.
    residual : callable, optional
        ``residual(a, b)`` for arrays (..., m): the difference :math:`a - b`
        on the measurement space; instead of ``angles``, for other manifolds.

    Raises
    ------
    ValueError
        If ``R`` is malformed, if ``g``'s output length does not match ``R``,
        if ``g`` cannot be traced and no ``jacobian`` is given, or if
        ``angles`` is not a list of distinct output indices or is given
        together with ``residual``.
    """

    __slots__ = ("_g", "_jac", "_R", "_n", "_fn", "_maps", "_angles", "_residual")

    def __init__(self, g, R, dim_state: int, *, jacobian=None, angles=None, residual=None):
        if isinstance(dim_state, bool) or not isinstance(dim_state, (int, np.integer)) or dim_state < 1:
            raise ValueError(f"dim_state must be a positive integer; got {dim_state!r}")
        if dim_state > MAX_DIM_STATE:
            raise ValueError(f"dim_state must be at most {MAX_DIM_STATE} (CasADi's symbolic state); got {dim_state!r}")
        if jacobian is not None and not callable(jacobian):
            raise ValueError(f"jacobian must be callable (x -> dg/dx of shape (m, n)) or None; got {type(jacobian).__name__}")
        import casadi as ca  # loaded on first use

        n = int(dim_state)
        Rm = as_square(R, "R", kind="sensor")
        if isinstance(g, ca.Function):
            x_sym = ca.SX.sym("x", n)
            traced = (x_sym, ca.vec(g(x_sym)))
        elif callable(g):
            traced = trace_callable(g, n)
        else:
            raise ValueError(f"g must be callable or a casadi.Function; got {type(g).__name__}")
        fn = None
        if traced is not None:
            x, expr = traced
            J = ca.jacobian(expr, x) if jacobian is None else ca.SX.zeros(expr.numel(), n)
            fn = ca.Function("g_and_jacobian", [x], [expr, J])
            m = expr.numel()
        elif jacobian is None:
            raise ValueError(
                "g could not be traced by CasADi for automatic differentiation; "
                "write it with arithmetic, NumPy ufuncs or casadi functions, or pass jacobian="
            )
        else:
            m = callback_output(g(np.zeros(n)), "g").size
        if Rm.shape != (m, m):
            fix = ("; pass R as [[r]] or a scalar r for a 1-D sensor" if m == 1
                   else f"; pass a {m} x {m} matrix (e.g. r * np.eye({m}))" if Rm.shape == (1, 1) else "")
            raise ValueError(f"R must have shape ({m}, {m}) to match g's output length {m}; got {Rm.shape}{fix}")
        angle_idx = _check_angles(angles, residual, m)
        for key, val in (("_g", g), ("_jac", jacobian), ("_R", freeze(Rm)), ("_n", n), ("_fn", fn), ("_maps", {}),
                         ("_angles", angle_idx), ("_residual", residual)):
            object.__setattr__(self, key, val)

    def __repr__(self) -> str:
        name = getattr(self._g, "__name__", None) or type(self._g).__name__
        extra = ""
        if self._angles:
            extra = f", angles={list(self._angles)}"
        elif self._residual is not None:
            extra = f", residual={getattr(self._residual, '__name__', type(self._residual).__name__)}"
        jac = "supplied" if self._jac is not None else "casadi"
        return (f"NonlinearMeasurement(g={name}, dim_state={self._n}, dim_meas={self.dim_meas}, "
                f"R={self._R.tolist()!r}, jacobian={jac}{extra})")

    @property
    def angles(self) -> tuple[int, ...]:
        """Indices of the angular outputs (wrapped to [-pi, pi))."""
        return self._angles

    @property
    def wraps(self) -> bool:
        """True when residuals are not plain differences (angles or a user ``residual``)."""
        return bool(self._angles) or self._residual is not None

    def residual(self, a, b) -> np.ndarray:
        r"""Measurement-space difference :math:`a - b` for arrays (..., m), angles wrapped to :math:`[-\pi, \pi)`."""
        if self._residual is not None:
            want = np.broadcast_shapes(np.shape(a), np.shape(b))
            out = callback_output(self._residual(a, b), "residual(a, b)")
            if out.shape != want:
                raise ValueError(f"residual(a, b) must return an array of shape {want}; got {out.shape}")
            if not np.all(np.isfinite(out)):
                i = tuple(int(j) for j in np.argwhere(~np.isfinite(out))[0])
                raise ValueError(f"residual(a, b) returned {out[i]} at index {i}; it must return finite differences "
                                 "wherever a and b are finite")
            return out
        d = np.asarray(a, dtype=float) - np.asarray(b, dtype=float)
        if self._angles:
            idx = list(self._angles)
            d[..., idx] = _wrap(d[..., idx])
        return d

    def weighted_mean(self, Y: np.ndarray, w: np.ndarray) -> np.ndarray:
        r"""Weighted mean of measurement-space points Y (..., k, m) with weights w (k,): circular for angles."""
        if self._residual is not None:
            ref = Y[..., :1, :]
            return ref[..., 0, :] + np.einsum("j,...jm->...m", w, self.residual(Y, ref))
        mean = np.einsum("j,...jm->...m", w, Y)
        if self._angles:
            idx = list(self._angles)
            s = np.einsum("j,...jm->...m", w, np.sin(Y[..., idx]))
            c = np.einsum("j,...jm->...m", w, np.cos(Y[..., idx]))
            mean[..., idx] = np.arctan2(s, c)
        return mean

    @property
    def R(self) -> np.ndarray:
        """Noise covariance (m, m)."""
        return self._R

    @property
    def dim_state(self) -> int:
        return self._n

    @property
    def dim_meas(self) -> int:
        return self._R.shape[0]

    def check_state_dim(self, n: int, what: str = "prior") -> None:
        if n != self._n:
            raise ValueError(f"{what} has state dimension {n} but the measurement function g takes {self._n}")

    def check_y(self, y) -> np.ndarray:
        return check_measurement(y, self.dim_meas)

    def _mapped(self, N: int):
        if N not in self._maps:
            self._maps[N] = self._fn.map(N)
        return self._maps[N]

    def evaluate(self, x) -> tuple[np.ndarray, np.ndarray]:
        """``g`` and its Jacobian at points x (N, n): arrays (N, m) and (N, m, n)."""
        pts = check_array(x, "x", ndim=2)
        N, n, m = pts.shape[0], self._n, self.dim_meas
        if pts.shape[1] != n:
            raise ValueError(f"x must have shape (N, {n}); got {pts.shape}")
        if self._fn is not None and self._jac is None:
            val, jac = self._mapped(N)(pts.T)
            vals = np.array(val, dtype=float).T.reshape(N, m)
            jacs = np.array(jac, dtype=float).reshape(m, N, n).transpose(1, 0, 2)  # [J_1 | J_2 | ...]
        else:
            vals = np.array([callback_output(self._g(p), "g", size=m) for p in pts]).reshape(N, m)
            jacs = np.array([self._jacobian_at(p) for p in pts])
        if not (np.all(np.isfinite(vals)) and np.all(np.isfinite(jacs))):
            raise ValueError("g or its Jacobian is not finite at some of the points")
        return vals, jacs

    def _jacobian_at(self, p: np.ndarray) -> np.ndarray:
        m, n = self.dim_meas, self._n
        J = callback_output(self._jac(p), "jacobian")
        if J.shape != (m, n) and not (m == 1 and J.shape == (n,)):
            raise ValueError(f"jacobian must return an array of shape ({m}, {n}) (dg/dx); got shape {J.shape}")
        return J.reshape(m, n)

    def g(self, x) -> np.ndarray:
        """``g`` at points x (N, n) -> (N, m)."""
        pts = check_array(x, "x", ndim=2)
        if self._fn is not None:
            vals = np.array(self._mapped(pts.shape[0])(pts.T)[0], dtype=float).T.reshape(pts.shape[0], -1)
            if not np.all(np.isfinite(vals)):
                i = int(np.argwhere(~np.isfinite(vals))[0][0])
                raise ValueError(f"g is not finite at x[{i}] = {pts[i]}: g(x) = {vals[i]}")
            return vals
        return self.evaluate(pts)[0]


def _wrap(a: np.ndarray) -> np.ndarray:
    """Angles wrapped to [-pi, pi)."""
    return (a + np.pi) % (2.0 * np.pi) - np.pi


def _check_angles(angles, residual, m: int) -> tuple[int, ...]:
    if residual is not None and not callable(residual):
        raise ValueError(f"residual must be a callable residual(a, b); got {type(residual).__name__}")
    if angles is None:
        return ()
    if residual is not None:
        raise ValueError("pass either angles= or residual=, not both (a residual function handles angles itself)")
    try:
        idx = np.atleast_1d(np.asarray(angles))
    except (TypeError, ValueError):
        idx = np.array([None])
    if (idx.ndim != 1 or idx.dtype.kind not in "iu" or np.any(idx < 0) or np.any(idx >= m)
            or len(set(idx.tolist())) != idx.size):
        raise ValueError(
            f"angles must be distinct integer indices of g's outputs, in 0..{m - 1} (e.g. angles=[0] for a "
            f"bearing); got {angles!r}"
        )
    return tuple(sorted(int(i) for i in idx))


def innovation_residual(meas):
    """The sensor's residual ``r(a, b)`` when it is not plain subtraction (angles), else None."""
    return meas.residual if isinstance(meas, NonlinearMeasurement) and meas.wraps else None


@dataclass(frozen=True)
class ComponentModels:
    r"""Per-component affine models :math:`y \approx C_i x + b_i + n_i`, :math:`n_i \sim \mathcal N(0, R_i)`."""

    C: np.ndarray  #: (M, m, n)
    R: np.ndarray  #: (M, m, m), R + Omega_i
    offsets: np.ndarray  #: b_i, (M, m)
    method: str


def linearize(meas: NonlinearMeasurement, means: np.ndarray, covs: np.ndarray,
              method: Linearization = "unscented", unscented_params: dict | None = None) -> ComponentModels:
    r"""Linearize ``meas`` about each component: :math:`g(x) \approx C_i x + d_i`, noise :math:`R_i`.

    See the module docstring for the two methods.

    Parameters
    ----------
    meas : NonlinearMeasurement
    means : ndarray (M, n)
    covs : ndarray (M, n, n)
        The components to linearize about.
    method : {"unscented", "first-order"}
        Statistical linear regression on sigma points (:math:`R_i` gains the
        regression's residual covariance), or the Jacobian at the mean
        (:math:`R_i = R`).
    unscented_params : dict, optional
        Keys ``alpha``, ``beta``, ``kappa`` (defaults 1, 2, 0): the sigma
        points of ``method="unscented"``.

    Returns
    -------
    ComponentModels
        ``C`` (M, m, n), ``R`` (M, m, m), ``offsets`` (M, m) and ``method``.

    Raises
    ------
    ValueError
        On an unknown ``method`` or bad ``unscented_params``.

    Examples
    --------
    >>> import numpy as np
    >>> import wasserstein_est as we
    >>> cubic = we.NonlinearMeasurement(lambda x: x[0] ** 3, [[0.1]], 2)
    >>> lin = we.linearize(cubic, np.array([[1.0, 0.0]]), np.array([np.eye(2)]), "first-order")
    >>> lin.C.tolist(), lin.offsets.tolist()
    ([[[3.0, 0.0]]], [[-2.0]])
    """
    if method not in LINEARIZATIONS:
        raise ValueError(f"linearization must be one of {', '.join(LINEARIZATIONS)}; got {method!r}")
    M, n = means.shape
    m = meas.dim_meas
    alpha, beta, kappa = check_unscented_params(unscented_params, n)
    if method == "first-order":
        vals, jacs = meas.evaluate(means)
        offsets = vals - np.einsum("imn,in->im", jacs, means)
        return ComponentModels(jacs, np.broadcast_to(meas.R, (M, m, m)).copy(), offsets, method)
    # statistical linear regression on the sigma points (FilterPy's and Stone Soup's)
    pts, wm, wc = sigma_points_unchecked(means, covs, alpha=alpha, beta=beta, kappa=kappa)  # (M, 2n + 1, n)
    Y = meas.g(pts.reshape(-1, n)).reshape(M, 2 * n + 1, m)
    ybar = meas.weighted_mean(Y, wm)
    dY = meas.residual(Y, ybar[:, None, :])
    dX = pts - means[:, None, :]
    Pxy = np.einsum("j,ijn,ijm->inm", wc, dX, dY)
    Pyy = symmetric_part(np.einsum("j,ijm,ijk->imk", wc, dY, dY))
    # C_i = Pxy^T P_i^{-1}: solve P_i C_i^T = Pxy (least squares where some P_i is singular)
    try:
        Ct = np.linalg.solve(covs, Pxy)
    except np.linalg.LinAlgError:
        Ct = np.stack([np.linalg.lstsq(P, B, rcond=None)[0] for P, B in zip(covs, Pxy)])
    C = np.swapaxes(Ct, -1, -2)
    omega = _psd_part(symmetric_part(Pyy - C @ covs @ np.swapaxes(C, -1, -2)))
    offsets = ybar - np.einsum("imn,in->im", C, means)
    return ComponentModels(C, meas.R + omega, offsets, method)


def _psd_part(omega: np.ndarray) -> np.ndarray:
    r"""Clip the linearization error :math:`\Omega_i` to its PSD part :math:`U \max(\Lambda, 0) U^T`.

    With non-negative covariance weights :math:`\Omega_i = P_{yy} - C_i P_i C_i^T`
    is PSD in exact arithmetic (the residual covariance of a regression); its
    computed value cancels and can have eigenvalues of order
    :math:`-\epsilon \|P_{yy}\|` at condition numbers near 1e16, which would make
    :math:`R + \Omega_i` and then the posterior indefinite.  Only those
    round-off eigenvalues are clipped; the clipping is part of the method, not
    a repair of user input.
    """
    lam, U = np.linalg.eigh(omega)
    if np.all(lam >= 0):
        return omega
    return symmetric_part((U * np.clip(lam, 0.0, None)[..., None, :]) @ np.swapaxes(U, -1, -2))


def component_models(means: np.ndarray, covs: np.ndarray, meas, linearization: Linearization = "unscented",
                     unscented_params: dict | None = None):
    """Per-component (C_i, R_i, b_i) of the sensor: linearized for a nonlinear one.

    Returns C (M, m, n), R (M, m, m) and offsets (M, m) for a nonlinear sensor;
    for a linear one the shared C (m, n), R (m, m) and None, which broadcast
    against the component stacks (call :func:`per_component` for full stacks).
    """
    if isinstance(meas, NonlinearMeasurement):
        mod = linearize(meas, means, covs, linearization, unscented_params)
        return mod.C, mod.R, mod.offsets
    if not isinstance(meas, LinearMeasurement):
        raise ValueError(f"meas must be a LinearMeasurement or NonlinearMeasurement; got {type(meas).__name__}")
    return meas.C, meas.R, None


def per_component(M: int, C: np.ndarray, R: np.ndarray):
    """C and R as full stacks (M, m, n), (M, m, m) (read-only views when shared)."""
    return np.broadcast_to(C, (M, *C.shape[-2:])), np.broadcast_to(R, (M, *R.shape[-2:]))
