r"""The map-level W2 fits as programs: the GSF-class least squares in cvxpy, the joint fit on CasADi/Ipopt.

Both work in the scaled coordinates of :mod:`~wasserstein_est.updates.w2map` (centred,
:math:`x` divided by one scalar, each :math:`y_k` by its spread), where the
objective is :math:`O(1)`.

GSF class (convex)
------------------
For fixed weights :math:`w_i(y)` the map :math:`T(y) = \sum_i w_i(y)(a_i + B_i y)`
is linear in the coefficients :math:`\Theta = [a_i^T; B_i^T]_i`, with features
:math:`\phi(y) = [w_i(y)\,[1, y^T]]_i`:

.. math:: \min_\Theta\ \frac1N \|\Phi\Theta - X\|_F^2 + \rho\,\|\Theta\|_F^2 .

:func:`gsf_class_program` states it in cvxpy (DPP: built once per shape, the
whitened features :math:`\Phi D^{-1}/\sqrt N` and :math:`\sqrt\rho D^{-1}` enter
as parameters, :math:`D` the column RMS), solved by Clarabel; it is the
teaching form of :func:`~wasserstein_est.updates.w2map.lstsq_fit` and gives the same
coefficients.

Joint class (non-convex)
------------------------
The weights become :math:`w(y) = \mathrm{softmax}(W^T q(y))` with
:math:`q(y) = [1, y, y_k y_l\ (k \le l)]`, fitted with :math:`\Theta`:

.. math:: \min_{W, \Theta}\ \frac1N \sum_j \|x_j - \Theta^T \phi_W(y_j)\|^2 + \rho\,\|\Theta\|_F^2 .

The NLP is built once per ``(M, n, m, N)`` (a per-sample CasADi ``SX``
function mapped over the N samples; data in ``p``) and re-used.  The warm start
is the GSF-class fit with :math:`W` the least-squares fit of the GSF's log
weights on :math:`q(y)` (exact when every linearized likelihood is Gaussian).
The softmax is invariant to adding one quadratic to every logit, so the
column of :math:`W` of the component with the largest prior weight is fixed at
its warm start (``lbx = ubx``).  The returned fit is never worse than the warm
start on the training objective: if Ipopt ends above it, the warm start is
kept and the status says so.
"""

from __future__ import annotations

from dataclasses import dataclass
import threading
from functools import lru_cache

import numpy as np

from ..updates.w2map_features import gain_features, quadratic_features, quadratic_size, softmax

DEFAULT_SOLVER = "CLARABEL"


#: Held while the cached program's parameters are set, it is solved and its solution read (threads share it).
_LOCK = threading.RLock()


@lru_cache(maxsize=16)
def _gsf_class_problem(N: int, p: int, n: int):
    import cvxpy as cp

    A = cp.Parameter((N, p), name="features")
    B = cp.Parameter((N, n), name="targets")
    D = cp.Parameter((p, p), name="ridge_factor")
    theta = cp.Variable((p, n), name="theta")
    prob = cp.Problem(cp.Minimize(cp.sum_squares(A @ theta - B) + cp.sum_squares(D @ theta)))
    if not prob.is_dpp():  # a programming error, not a user error
        raise AssertionError("the GSF-class least-squares program must be DPP")
    return prob, A, B, D, theta


def gsf_class_program(Phi: np.ndarray, Xs: np.ndarray, ridge: float = 0.0, *, solver: str = DEFAULT_SOLVER):
    r"""Solve :math:`\min_\Theta \frac1N\|\Phi\Theta - X\|_F^2 + \rho\|\Theta\|_F^2` as a cvxpy program.

    Parameters
    ----------
    Phi : ndarray (N, p)
        Features :math:`\phi(y_j)` (:func:`~wasserstein_est.updates.w2map_features.gain_features`).
    Xs : ndarray (N, n)
        Scaled states.
    ridge : float
    solver : str
        A cvxpy solver name (Clarabel by default).

    Returns
    -------
    coef : ndarray (p, n)
    status : str

    Raises
    ------
    SolverFailedError
        If the solver does not report an optimal solution.
    """
    from ..errors import SolverFailedError

    N, p = Phi.shape
    prob, A, B, D, theta = _gsf_class_problem(N, p, Xs.shape[1])
    norm = np.sqrt(np.mean(Phi**2, axis=0))
    norm = np.where(norm > 0, norm, 1.0)
    with _LOCK:  # the cached program is shared: data, solve and the solution in one step
        A.value = Phi / norm / np.sqrt(N)
        B.value = Xs / np.sqrt(N)
        D.value = np.sqrt(ridge) * np.diag(1.0 / norm)
        prob.solve(solver=solver)
        status, theta_value = prob.status, theta.value
    if status != "optimal":
        raise SolverFailedError(f"GSF-class least-squares program: solver status {status!r}", status)
    return theta_value / norm[:, None], status


def joint_objective(W: np.ndarray, coef: np.ndarray, Ys: np.ndarray, Xs: np.ndarray, ridge: float) -> float:
    """The joint class's training objective at logit coefficients W (nq, M) and gain coefficients (M (1+m), n)."""
    w = softmax(quadratic_features(Ys) @ W)
    r = Xs - gain_features(w, Ys) @ coef
    return float(np.mean(np.sum(r**2, axis=1)) + ridge * np.sum(coef**2))


def joint_derivatives(theta: np.ndarray, Ys: np.ndarray, Xs: np.ndarray, M: int, ridge: float, hessian: bool = True):
    r"""Objective, gradient and (optionally) exact Hessian of the joint fit at ``theta``, vectorized over samples.

    ``theta = [W^T.ravel(), coef.ravel()]`` with W (nq, M), coef (M (1+m), n).
    With :math:`u = [1, y]`, :math:`c_i = G_i^T u`, :math:`T = \sum_i w_i c_i`,
    :math:`r = x - T` and :math:`A_{ik} = w_i(\delta_{ik} - w_k)`:
    :math:`\partial T/\partial G_i = w_i u e_b^T`,
    :math:`\partial T/\partial W_i = w_i (c_i - T) q^T`, and the Hessian is
    :math:`2 J^T J - 2 \sum_b r_b \nabla^2 T_b` with the second derivatives
    :math:`\partial^2 T/\partial G_{i,ab}\partial W_{k} = A_{ik} u_a e_b q^T` and
    :math:`\partial^2 T/\partial W_i \partial W_k = (A_{ik}(c_i - T) - w_i w_k (c_k - T)) q q^T`.
    """
    N, m = Ys.shape
    n = Xs.shape[1]
    nq = quadratic_size(m)
    nw = M * nq
    Wt, G = theta[:nw].reshape(M, nq), theta[nw:].reshape(M, 1 + m, n)
    q = quadratic_features(Ys)
    u = np.hstack([np.ones((N, 1)), Ys])
    w = softmax(q @ Wt.T)  # (N, M)
    c = np.einsum("ja,iab->jib", u, G)  # (N, M, n)
    T = np.einsum("ji,jib->jb", w, c)
    r = Xs - T
    f = float(np.mean(np.sum(r**2, axis=1)) + ridge * np.sum(theta[nw:] ** 2))
    dc = c - T[:, None, :]  # (N, M, n)
    JW = np.transpose(w[:, :, None, None] * dc[:, :, :, None] * q[:, None, None, :], (0, 2, 1, 3)).reshape(N, n, nw)
    JG = np.zeros((N, n, M, 1 + m, n))
    wu = w[:, :, None] * u[:, None, :]
    for b in range(n):
        JG[:, b, :, :, b] = wu
    J = np.concatenate([JW, JG.reshape(N, n, -1)], axis=2)  # (N, n, P)
    g = -2.0 * np.einsum("jbp,jb->p", J, r) / N
    g[nw:] += 2.0 * ridge * theta[nw:]
    if not hessian:
        return f, g
    P = theta.size
    Jf = J.reshape(N * n, P)
    H = 2.0 * (Jf.T @ Jf) / N
    A = w[:, :, None] * (np.eye(M)[None] - w[:, None, :])  # (N, M, M)
    Ur = (u[:, :, None] * r[:, None, :]).reshape(N, -1)  # (N, (1+m) n)
    Aq = (A[:, :, :, None] * q[:, None, None, :]).reshape(N, M, M * nq)  # (N, M, M nq)
    HGW = -2.0 * np.einsum("ja,jiz->iaz", Ur, Aq, optimize=True).reshape(-1, nw) / N
    s = np.einsum("jb,jib->ji", r, dc)
    D = A * s[:, :, None] - w[:, :, None] * w[:, None, :] * s[:, None, :]  # (N, M, M)
    qq = (q[:, :, None] * q[:, None, :]).reshape(N, -1)
    HWW = np.transpose((D.reshape(N, -1).T @ qq).reshape(M, M, nq, nq), (0, 2, 1, 3)).reshape(nw, nw)
    H[:nw, :nw] += -2.0 * HWW / N
    H[nw:, :nw] += HGW
    H[:nw, nw:] += HGW.T
    H[nw:, nw:] += 2.0 * ridge * np.eye(P - nw)
    return f, g, H


class _Data:
    """The samples of the current solve (the NLP is built once; its callbacks read these)."""

    Ys = Xs = None
    ridge = 0.0


def _callbacks(M: int, P: int, data: _Data):
    """CasADi callbacks: f(x) with its Jacobian, grad_f(x, p) and the triangular Hessian of the Lagrangian."""
    import casadi as ca

    dense = ca.Sparsity.dense
    upper = ca.Sparsity.upper(P)

    class _Base(ca.Callback):
        def __init__(self, name, n_in, n_out, sp_in, sp_out, names_in, names_out, fn):
            ca.Callback.__init__(self)
            self._a = (n_in, n_out, sp_in, sp_out, names_in, names_out, fn)
            self.construct(name, {})

        def get_n_in(self):
            return self._a[0]

        def get_n_out(self):
            return self._a[1]

        def get_sparsity_in(self, i):
            return self._a[2][i]

        def get_sparsity_out(self, i):
            return self._a[3][i]

        def get_name_in(self, i):
            return self._a[4][i]

        def get_name_out(self, i):
            return self._a[5][i]

        def eval(self, arg):
            return self._a[6](np.array(arg[0], dtype=float).ravel(), arg)

    def val(th, arg):
        return [joint_derivatives(th, data.Ys, data.Xs, M, data.ridge, False)[0]]

    def jac(th, arg):
        return [ca.DM(joint_derivatives(th, data.Ys, data.Xs, M, data.ridge, False)[1]).T]

    def grad(th, arg):
        f, g = joint_derivatives(th, data.Ys, data.Xs, M, data.ridge, False)
        return [f, ca.DM(g)]

    def hess(th, arg):
        H = float(arg[2]) * joint_derivatives(th, data.Ys, data.Xs, M, data.ridge)[2]
        return [ca.triu(ca.DM(H))]

    jac_cb = _Base("w2map_jac", 2, 1, [dense(P, 1), dense(1, 1)], [dense(1, P)], ["x", "out_f"], ["jac_f_x"], jac)

    class _F(_Base):
        def has_jacobian(self):
            return True

        def get_jacobian(self, name, inames, onames, opts):
            return jac_cb

    f_cb = _F("w2map_f", 1, 1, [dense(P, 1)], [dense(1, 1)], ["x"], ["f"], val)
    g_cb = _Base("w2map_grad", 2, 2, [dense(P, 1), dense(0, 1)], [dense(1, 1), dense(P, 1)], ["x", "p"],
                 ["f", "grad"], grad)
    h_cb = _Base("w2map_hess", 4, 1, [dense(P, 1), dense(0, 1), dense(1, 1), dense(0, 1)], [upper],
                 ["x", "p", "lam_f", "lam_g"], ["triu_hess_gamma_x_x"], hess)
    return f_cb, g_cb, h_cb, jac_cb


class JointW2MapSolver:
    """The joint-class NLP for one shape ``(M, n, m)``, built once (see the module docstring).

    Ipopt calls back into NumPy for the objective, its gradient and its exact
    Hessian (:func:`joint_derivatives`, vectorized over the N samples), so the
    build does not depend on N.
    """

    def __init__(self, M: int, n: int, m: int, *, max_iter: int = 100, tol: float = 1e-8):
        import casadi as ca

        self.shape = (M, n, m)
        self.n_w, self.n_coef = quadratic_size(m) * M, M * (1 + m) * n
        P = self.n_w + self.n_coef
        self._data = _Data()
        self._cbs = _callbacks(M, P, self._data)  # kept alive: CasADi holds raw references
        x = ca.MX.sym("theta", P)
        opts = {"print_time": False, "ipopt.print_level": 0, "ipopt.sb": "yes", "ipopt.max_iter": max_iter,
                "ipopt.tol": tol, "grad_f": self._cbs[1], "hess_lag": self._cbs[2]}
        self._nlp = ca.nlpsol("w2map_joint", "ipopt", {"x": x, "f": self._cbs[0](x)}, opts)

    def solve(self, W0, coef0, Ys, Xs, ridge, fixed: int):
        """Run Ipopt from (W0, coef0) with column ``fixed`` of W held; returns (W, coef, status, iters, success)."""
        M = self.shape[0]
        nq = W0.shape[0]
        x0 = np.concatenate([W0.T.ravel(), coef0.ravel()])
        lbx, ubx = np.full(x0.shape, -np.inf), np.full(x0.shape, np.inf)
        sl = slice(fixed * nq, (fixed + 1) * nq)
        lbx[sl] = ubx[sl] = x0[sl]
        self._data.Ys, self._data.Xs, self._data.ridge = Ys, Xs, float(ridge)
        try:
            sol = self._nlp(x0=x0, lbx=lbx, ubx=ubx)
        finally:
            self._data.Ys = self._data.Xs = None
        st = self._nlp.stats()
        x = np.array(sol["x"], dtype=float).ravel()
        W = x[: self.n_w].reshape(M, nq).T
        coef = x[self.n_w :].reshape(coef0.shape)
        return W, coef, str(st["return_status"]), int(st.get("iter_count", -1)), bool(st["success"])


@lru_cache(maxsize=8)
def get_joint_solver(M: int, n: int, m: int, max_iter: int = 100, tol: float = 1e-8) -> JointW2MapSolver:
    """The prebuilt joint-class solver for this shape (built on first use, then cached)."""
    return JointW2MapSolver(M, n, m, max_iter=max_iter, tol=tol)


@dataclass(frozen=True)
class JointFit:
    """Outcome of :func:`fit_joint` (scaled coordinates)."""

    W: np.ndarray  #: logit coefficients (nq, M)
    coef: np.ndarray  #: gain coefficients (M (1 + m), n)
    status: str
    iterations: int
    objective: float  #: training objective at the returned (W, coef)
    warm_objective: float  #: training objective at the warm start
    fallback: bool  #: Ipopt failed; (W, coef) is the warm start


#: Ipopt statuses whose iterate is kept (if finite and not worse than the warm start) though not converged.
_USABLE_STATUSES = {"Maximum_Iterations_Exceeded", "Maximum_CpuTime_Exceeded", "Solved_To_Acceptable_Level"}

#: Floor on the GSF's log weights before their quadratic fit (a zero prior weight gives -inf).
_LOGIT_FLOOR = np.log(1e-300)


def fit_joint(Xs, Ys, W_gsf, logits_gsf, coef_gsf, ridge: float, *, max_iter: int = 30, tol: float = 1e-8) -> JointFit:
    """Fit the joint class from the GSF-class fit (see the module docstring).

    ``W_gsf`` (N, M) are the GSF weights at the training samples, ``logits_gsf`` (N, M)
    their unnormalized logs, ``coef_gsf`` the GSF-class coefficients.
    """
    N, M = W_gsf.shape
    n, m = Xs.shape[1], Ys.shape[1]
    Q = quadratic_features(Ys)
    L = np.maximum(logits_gsf, _LOGIT_FLOOR)
    W0 = np.linalg.lstsq(Q, L - L.mean(axis=1, keepdims=True), rcond=None)[0]  # (nq, M)
    warm = joint_objective(W0, coef_gsf, Ys, Xs, ridge)
    fixed = int(np.argmax(W_gsf.mean(axis=0)))
    try:
        W, coef, status, iters, success = get_joint_solver(M, n, m, max_iter, tol).solve(
            W0, coef_gsf, Ys, Xs, ridge, fixed)
    except Exception as exc:  # CasADi raises RuntimeError: recorded, never raised mid-run
        W, coef, status, iters, success = W0, coef_gsf, f"error: {type(exc).__name__}: {exc}", 0, False
    finite = bool(np.all(np.isfinite(W)) and np.all(np.isfinite(coef)))
    # An iterate cut off by the iteration limit is still a valid (better) map; errors are not.
    usable = success or status in _USABLE_STATUSES
    if not (usable and finite):
        return JointFit(W0, coef_gsf, status, iters, warm, warm, True)
    obj = joint_objective(W, coef, Ys, Xs, ridge)
    if obj > warm:
        return JointFit(W0, coef_gsf, f"{status}; warm start kept ({obj:.6g} > {warm:.6g})", iters, warm, warm, False)
    return JointFit(W, coef, status, iters, obj, warm, False)
