"""Hypothesis strategies and random instances shared by the tests."""

from __future__ import annotations

import numpy as np
from hypothesis import strategies as st


def random_spd(rng: np.random.Generator, n: int, *, cond: float | None = None, scale: float = 1.0) -> np.ndarray:
    """A random symmetric positive-definite matrix (optionally with a given condition number)."""
    Q, _ = np.linalg.qr(rng.standard_normal((n, n)))
    if cond is None:
        eig = rng.uniform(0.1, 2.0, n)
    else:
        eig = np.logspace(0, -np.log10(cond), n)
    P = (Q * (scale * eig)) @ Q.T
    return 0.5 * (P + P.T)


def random_psd_rank(rng: np.random.Generator, n: int, rank: int) -> np.ndarray:
    """A random PSD matrix of the given rank, B B^T with B (n, rank)."""
    B = rng.standard_normal((n, rank))
    return B @ B.T


def random_mixture_arrays(rng: np.random.Generator, M: int, n: int, *, spread: float = 2.0):
    w = rng.dirichlet(np.ones(M))
    means = spread * rng.standard_normal((M, n))
    covs = np.stack([random_spd(rng, n) for _ in range(M)])
    return w, means, covs


seeds = st.integers(min_value=0, max_value=2**32 - 1)


@st.composite
def state_and_meas_dims(draw, max_n: int = 8):
    n = draw(st.integers(1, max_n))
    m = draw(st.integers(1, n))
    return n, m
