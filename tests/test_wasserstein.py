"""W2 between Gaussians and to a Dirac, against POT, closed forms and brute force."""

import numpy as np
import ot
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import wasserstein_est as we
from strategies import random_mixture_arrays, random_psd_rank, random_spd, seeds


def _eig_reference_w2(m1, A, m2, B):
    """Direct formula with eigendecomposition square roots, an independent evaluation."""
    la, Ua = np.linalg.eigh(A)
    rA = (Ua * np.sqrt(np.clip(la, 0, None))) @ Ua.T
    mid = rA @ B @ rA
    lm = np.linalg.eigvalsh(0.5 * (mid + mid.T))
    w2 = np.sum((m1 - m2) ** 2) + np.trace(A) + np.trace(B) - 2 * np.sum(np.sqrt(np.clip(lm, 0, None)))
    return np.sqrt(max(w2, 0.0))


# POT computes matrix square roots through eigh as well; agreement to 1e-8
# relative on well-conditioned full-rank pairs is float64 round-off.
@settings(max_examples=60, deadline=None)
@given(seed=seeds, n=st.integers(1, 8))
def test_w2_gaussian_matches_pot_on_full_rank_pairs(seed, n):
    rng = np.random.default_rng(seed)
    m1, m2 = rng.standard_normal(n), rng.standard_normal(n)
    A, B = random_spd(rng, n), random_spd(rng, n)
    ours = we.w2_gaussian(we.Gaussian(m1, A), we.Gaussian(m2, B))
    theirs = float(ot.gaussian.bures_wasserstein_distance(m1, m2, A, B))
    assert ours == pytest.approx(theirs, rel=1e-8, abs=1e-10)


def test_w2_gaussian_commuting_closed_form():
    # Diagonal covariances commute: W2^2 = |m1-m2|^2 + sum (sqrt a_i - sqrt b_i)^2
    a, b = np.array([1.0, 4.0, 0.25]), np.array([9.0, 1.0, 0.0])
    m1, m2 = np.array([1.0, 0.0, -1.0]), np.array([0.0, 2.0, 1.0])
    expected = np.sqrt(np.sum((m1 - m2) ** 2) + np.sum((np.sqrt(a) - np.sqrt(b)) ** 2))
    assert we.w2_gaussian(we.Gaussian(m1, np.diag(a)), we.Gaussian(m2, np.diag(b))) == pytest.approx(expected, rel=1e-13)
    # Same eigenbasis rotated: still commuting, same answer.
    Q, _ = np.linalg.qr(np.random.default_rng(0).standard_normal((3, 3)))
    rot = we.w2_gaussian(we.Gaussian(Q @ m1, Q @ np.diag(a) @ Q.T), we.Gaussian(Q @ m2, Q @ np.diag(b) @ Q.T))
    assert rot == pytest.approx(expected, rel=1e-10)


def test_w2_gaussian_1d_closed_form():
    # 1-D: W2^2 = (m1 - m2)^2 + (s1 - s2)^2
    assert we.w2_gaussian(we.Gaussian([1.0], [[4.0]]), we.Gaussian([-2.0], [[0.25]])) == pytest.approx(
        np.sqrt(9.0 + 1.5**2), rel=1e-14
    )


@settings(max_examples=40, deadline=None)
@given(seed=seeds, n=st.integers(1, 6))
def test_w2_gaussian_is_a_metric(seed, n):
    rng = np.random.default_rng(seed)
    g = [we.Gaussian(rng.standard_normal(n), random_psd_rank(rng, n, int(rng.integers(0, n + 1)))) for _ in range(3)]
    dab, dba = we.w2_gaussian(g[0], g[1]), we.w2_gaussian(g[1], g[0])
    assert dab == pytest.approx(dba, rel=1e-9, abs=1e-9)
    assert we.w2_gaussian(g[0], g[0]) == pytest.approx(0.0, abs=1e-6 * (1 + np.sqrt(np.trace(g[0].cov))))
    assert dab <= we.w2_gaussian(g[0], g[2]) + we.w2_gaussian(g[2], g[1]) + 1e-9


@settings(max_examples=60, deadline=None)
@given(seed=seeds, n=st.integers(2, 8), data=st.data())
def test_w2_gaussian_singular_covariances_match_eigendecomposition(seed, n, data):
    rng = np.random.default_rng(seed)
    ra, rb = data.draw(st.integers(0, n - 1)), data.draw(st.integers(0, n))
    m1, m2 = rng.standard_normal(n), rng.standard_normal(n)
    A, B = random_psd_rank(rng, n, ra), random_psd_rank(rng, n, rb)
    ours = we.w2_gaussian(we.Gaussian(m1, A), we.Gaussian(m2, B))
    assert np.isfinite(ours)
    # square roots of nearly-zero eigenvalues carry ~sqrt(eps * ||A||) error: state it as the tolerance
    scale = np.sqrt(np.trace(A) + np.trace(B) + 1.0)
    assert ours == pytest.approx(_eig_reference_w2(m1, A, m2, B), abs=1e-6 * scale)


def test_w2_gaussian_singular_closed_form_rank_one():
    # Both rank one along the same direction u: W2^2 = (sqrt a - sqrt b)^2 |u|^2 ... with unit u
    u = np.array([3.0, 4.0]) / 5.0
    A, B = 4.0 * np.outer(u, u), 1.0 * np.outer(u, u)
    assert we.w2_gaussian(we.Gaussian([0, 0], A), we.Gaussian([0, 0], B)) == pytest.approx(1.0, rel=1e-12)
    # Orthogonal rank-one: tr A + tr B (the cross term vanishes).
    v = np.array([-4.0, 3.0]) / 5.0
    d = we.w2_gaussian(we.Gaussian([0, 0], A), we.Gaussian([0, 0], np.outer(v, v)))
    assert d == pytest.approx(np.sqrt(5.0), rel=1e-12)
    # A point mass against a Gaussian: the Dirac corollary.
    assert we.w2_gaussian(we.Gaussian([1, 1], np.zeros((2, 2))), we.Gaussian([0, 0], np.eye(2))) == pytest.approx(
        2.0, rel=1e-14
    )


def test_w2_to_dirac_gaussian_closed_form():
    g = we.Gaussian([1.0, 2.0], np.diag([0.5, 0.25]))
    assert we.w2_to_dirac(g) == pytest.approx(np.sqrt(5.0 + 0.75), rel=1e-14)
    assert we.w2_to_dirac(g, [1.0, 2.0]) == pytest.approx(np.sqrt(0.75), rel=1e-14)
    # Corollary 1 is the limit of Proposition 1 with a zero covariance.
    assert we.w2_to_dirac(g) == pytest.approx(we.w2_gaussian(g, we.Gaussian([0, 0], np.zeros((2, 2)))), rel=1e-12)


def test_w2_to_dirac_mixture_matches_monte_carlo():
    rng = np.random.default_rng(42)
    w, mu, P = random_mixture_arrays(rng, 5, 3)
    mix = we.GaussianMixture(w, mu, P)
    point = np.array([0.5, -0.5, 1.0])
    x = mix.sample(400_000, rng)
    sq = np.sum((x - point) ** 2, axis=1)
    est, se = sq.mean(), sq.std(ddof=1) / np.sqrt(len(sq))
    assert we.w2_to_dirac(mix, point) ** 2 == pytest.approx(est, abs=4 * se)
    # and the sample path of w2_to_dirac computes the same empirical quantity
    assert we.w2_to_dirac(x, point) == pytest.approx(np.sqrt(est), rel=1e-12)


def test_w2_to_dirac_weighted_samples():
    x = np.array([[1.0, 0.0], [0.0, 2.0]])
    assert we.w2_to_dirac(x, sample_weights=[0.75, 0.25]) == pytest.approx(np.sqrt(0.75 + 1.0), rel=1e-14)


def test_w2_rejects_bad_inputs():
    g2, g3 = we.Gaussian(np.zeros(2), np.eye(2)), we.Gaussian(np.zeros(3), np.eye(3))
    with pytest.raises(ValueError, match="a and b must have the same dimension; got 2 and 3"):
        we.w2_gaussian(g2, g3)
    with pytest.raises(ValueError, match="b must be a Gaussian"):
        we.w2_gaussian(g2, np.eye(2))
    with pytest.raises(ValueError, match=r"point must have shape \(2\)"):
        we.w2_to_dirac(g2, [0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="dist must be 2-dimensional"):
        we.w2_to_dirac(np.zeros(3))
    with pytest.raises(ValueError, match="dist must be finite"):
        we.w2_to_dirac(np.array([[np.nan, 0.0]]))
    with pytest.raises(ValueError, match="sample_weights must sum to one"):
        we.w2_to_dirac(np.zeros((2, 2)), sample_weights=[0.5, 0.6])
    with pytest.raises(ValueError, match="sample_weights applies to sample input only"):
        we.w2_to_dirac(g2, sample_weights=[1.0])
