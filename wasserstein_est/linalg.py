r"""Small batched linear-algebra kernels shared by the updates and distances.

All functions accept a single matrix ``(n, n)`` or a stack ``(..., n, n)``.
"""

from __future__ import annotations

import numpy as np


def psd_sqrt(P: np.ndarray) -> np.ndarray:
    r"""Symmetric square root :math:`P^{1/2} = U \Lambda_+^{1/2} U^T` of PSD ``P``.

    Eigenvalues below ``n * eps * max|lambda|`` are set to zero: ``eigh``
    cannot tell them from zero (its absolute error is ~ ``eps * ||P||``), and
    their square roots would turn that round-off into an error of
    ~ ``sqrt(eps)``.  Rank-deficient covariances thus give a finite,
    rank-deficient root, accurate to round-off.
    """
    lam, U = np.linalg.eigh(P)
    floor = P.shape[-1] * np.finfo(float).eps * np.max(np.abs(lam), axis=-1, keepdims=True)
    root = np.sqrt(np.where(lam > floor, lam, 0.0))
    return (U * root[..., None, :]) @ np.swapaxes(U, -1, -2)


def psd_factor(P: np.ndarray) -> np.ndarray:
    r"""A factor :math:`L = U \Lambda_+^{1/2}` with :math:`L L^T = P` for PSD ``P``.

    Unlike a Cholesky factor it exists for singular ``P``; it is what the
    samplers and the sum-of-squares programs use.
    """
    lam, U = np.linalg.eigh(P)
    return U * np.sqrt(np.clip(lam, 0.0, None))[..., None, :]


def cholesky_or_raise(S: np.ndarray, name: str, *, indexed: bool = True) -> np.ndarray:
    """Lower Cholesky factor of a stack of matrices that must be positive definite.

    Raises
    ------
    ValueError
        Naming ``name`` (and, with ``indexed``, the component of the stack)
        and the smallest eigenvalue, when a matrix is not numerically
        positive definite.
    """
    try:
        return np.linalg.cholesky(S)
    except np.linalg.LinAlgError:
        eig = np.linalg.eigvalsh(S)
        emin = eig[..., 0]
        idx = np.unravel_index(int(np.argmin(emin)), emin.shape) if emin.ndim else ()
        label = name + (f" of component {', '.join(str(int(i)) for i in idx)}" if idx and indexed else "")
        raise ValueError(
            f"{label} must be positive definite; smallest eigenvalue {float(emin[idx]):.3g}"
        ) from None


def chol_solve(L: np.ndarray, B: np.ndarray) -> np.ndarray:
    r"""Solve :math:`(L L^T) X = B` given a stack of lower Cholesky factors ``L``.

    Two triangular solves, batched over leading axes (``numpy.linalg.solve``
    on the triangular factors; scipy's ``cho_solve`` is not batched).
    """
    Z = np.linalg.solve(L, B)
    return np.linalg.solve(np.swapaxes(L, -1, -2), Z)


def chol_logdet(L: np.ndarray) -> np.ndarray:
    r""":math:`\log\det(L L^T) = 2 \sum_i \log L_{ii}` for a stack of Cholesky factors."""
    return 2.0 * np.sum(np.log(np.diagonal(L, axis1=-2, axis2=-1)), axis=-1)


def symmetric_part(P: np.ndarray) -> np.ndarray:
    r""":math:`(P + P^T)/2`, used on *computed* covariances so that outputs are exactly symmetric."""
    return 0.5 * (P + np.swapaxes(P, -1, -2))
