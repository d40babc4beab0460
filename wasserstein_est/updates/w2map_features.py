r"""The feature maps of the map-level W2 estimator's classes (below :mod:`~wasserstein_est.updates.w2map`
and :mod:`~wasserstein_est.programs.w2map_programs`, which both use them).

A map of the "gsf" class is :math:`T(y) = \sum_i w_i(y)\,\Theta_i^T u(y - c_i)` with
:math:`u(d) = [1, d]` (degree 1) or :math:`[1, d, d_k d_l]` (degree 2); the features are
:math:`\phi(y) = [w_i(y)\, u(y - c_i)]_i`.
"""

from __future__ import annotations

import numpy as np


def quadratic_size(m: int) -> int:
    """Length of the quadratic feature vector [1, y, y_k y_l (k <= l)]."""
    return 1 + m + m * (m + 1) // 2


def quadratic_features(Ys: np.ndarray) -> np.ndarray:
    """[1, y, y_k y_l (k <= l)] of scaled measurements Ys (T, m) -> (T, 1 + m + m(m+1)/2)."""
    k, l = np.triu_indices(Ys.shape[1])
    return np.hstack([np.ones((Ys.shape[0], 1)), Ys, Ys[:, k] * Ys[:, l]])


def poly_features(D: np.ndarray, degree: int) -> np.ndarray:
    """u(d) = [1, d] (degree 1) or [1, d, d_k d_l] (degree 2) of D (T, m)."""
    if degree == 1:
        return np.hstack([np.ones((D.shape[0], 1)), D])
    return quadratic_features(D)


def map_features(W: np.ndarray, Ys: np.ndarray, centres: np.ndarray, degree: int) -> np.ndarray:
    r"""Features :math:`\phi(y) = [w_i(y)\,u(y_s - c_i)]_i` (T, K |u|) with centres c_i (K, m)."""
    T, K = W.shape
    U = poly_features((Ys[:, None, :] - centres[None]).reshape(T * K, -1), degree).reshape(T, K, -1)
    return (W[:, :, None] * U).reshape(T, -1)


def gain_features(W: np.ndarray, Ys: np.ndarray) -> np.ndarray:
    r"""Uncentred features :math:`\phi(y) = [w_i(y)\,[1, y_s]]_i` (T, K (1 + m)) of the "joint" class."""
    return map_features(W, Ys, np.zeros((W.shape[1], Ys.shape[1])), 1)


def softmax(logits: np.ndarray) -> np.ndarray:
    """Row-wise softmax of logits (T, K), stable: the largest logit of each row is subtracted."""
    z = logits - np.max(logits, axis=1, keepdims=True)
    w = np.exp(z)
    return w / w.sum(axis=1, keepdims=True)
