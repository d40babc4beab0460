"""Regenerate the problem files of this folder (deterministic; seeded).

Run from the repository root:  python problems/generate.py
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from sklearn.mixture import GaussianMixture as SkGMM

import wasserstein_est as we
from wasserstein_est.experiments.duffing.dynamics import propagate
from wasserstein_est.suite.problems import Problem

HERE = Path(__file__).parent
KALMAN_REF = "closed form: the Kalman gain, eqs. (H), (G), evaluated in NumPy (kalman_gains)"
CROSS_REF = "normal equations of tr(A S A^T) with the given cross moment, solved by numpy.linalg.lstsq"
MIX_REF = (
    "GSF bound: per-component Kalman gains, eqs. (Hi), (Gi); nGSF: the analytic optimum "
    "min_i tr P_i^+ with all weight on that component (see wasserstein_est.programs.ngsf)"
)


def spd(rng, n, cond=None, scale=1.0):
    Q, _ = np.linalg.qr(rng.standard_normal((n, n)))
    eig = rng.uniform(0.2, 2.0, n) if cond is None else np.logspace(0, -np.log10(cond), n)
    P = (Q * (scale * eig)) @ Q.T
    return 0.5 * (P + P.T)


def single(name, desc, mean, cov, C, R, y, ref=KALMAN_REF, tags=(), **extra):
    return Problem(name, desc, we.GaussianMixture([1.0], [mean], [cov]), we.LinearMeasurement(C, R),
                   np.asarray(y, float), ref, tags=tuple(tags), **extra)


def mixture(name, desc, w, means, covs, C, R, y, tags=()):
    return Problem(name, desc, we.GaussianMixture(w, means, covs), we.LinearMeasurement(C, R),
                   np.asarray(y, float), MIX_REF, tags=tuple(tags))


def duffing_prior(rng, n_particles=5000, components=10):
    """The paper's prior: N(0, I) propagated 0.5 s through the Duffing oscillator, fitted by 10 Gaussians."""
    cloud = propagate(rng.standard_normal((n_particles, 2)), 0.5)
    gmm = SkGMM(components, covariance_type="full", random_state=0, reg_covar=1e-6).fit(cloud)
    truth = propagate(rng.standard_normal(2), 0.5)
    return we.GaussianMixture.from_sklearn(gmm), truth


def main():
    rng = np.random.default_rng(20241214)
    probs = []
    P2 = spd(rng, 2)
    probs.append(single("kalman_2d_full", "Single Gaussian, n = m = 2, C = I, R = 0.1 I (Theorem 1).",
                        [0.3, -0.2], P2, np.eye(2), 0.1 * np.eye(2), [0.5, 0.1], tags=["kalman"]))
    probs.append(single("kalman_position_only", "Single Gaussian, position-only measurement C = [1, 0].",
                        [1.0, 0.5], P2, [[1.0, 0.0]], [[0.1]], [1.4], tags=["kalman"]))
    C = rng.standard_normal((4, 10))
    x10 = rng.standard_normal(10)
    probs.append(single("kalman_n10_m4", "Single Gaussian, n = 10 states, m = 4 random measurements.",
                        x10, spd(rng, 10), C, spd(rng, 4, scale=0.3), C @ x10 + rng.standard_normal(4),
                        tags=["kalman"]))
    probs.append(single("kalman_ill_conditioned", "Prior covariance with condition number 1e8.",
                        [0.0, 1.0, -1.0], spd(rng, 3, cond=1e8), rng.standard_normal((2, 3)), 0.1 * np.eye(2),
                        [0.2, -0.3], tags=["kalman", "ill-conditioned"]))
    Q, _ = np.linalg.qr(rng.standard_normal((2, 2)))
    R_sing = (Q * np.array([1.0, 1e-10])) @ Q.T
    probs.append(single("kalman_nearly_singular_R", "Measurement noise R with eigenvalues 1 and 1e-10.",
                        [0.0, 0.0], P2, np.eye(2), 0.5 * (R_sing + R_sing.T), [0.4, -0.4],
                        tags=["kalman", "ill-conditioned"]))
    P3 = spd(rng, 3)
    probs.append(single("kalman_cross_moment",
                        "Non-zero cross moment E[x- e-^T] = 0.3 P: the paper's closed form does not apply.",
                        [0.5, -0.5, 1.0], P3, rng.standard_normal((2, 3)), 0.2 * np.eye(2), [0.1, 0.2],
                        ref=CROSS_REF, tags=["kalman", "cross-moment"], cross_moment=0.3 * P3))
    probs.append(single("single_gaussian_1d", "Scalar state and measurement (M = 1, n = m = 1).",
                        [2.0], [[4.0]], [[1.0]], [[1.0]], [3.0], tags=["kalman"]))

    prior, truth = duffing_prior(rng)
    noise = rng.multivariate_normal(np.zeros(2), 0.1 * np.eye(2))
    probs.append(mixture("duffing_10_component",
                         "The paper's example: N(0, I) propagated 0.5 s through the Duffing oscillator, fitted "
                         "by a 10-component Gaussian mixture (scikit-learn, seed 0); y = x + v, v ~ N(0, 0.1 I).",
                         prior.weights, prior.means, prior.covs, np.eye(2), 0.1 * np.eye(2), truth + noise,
                         tags=["paper", "mixture"]))
    probs.append(mixture("duffing_10_component_position",
                         "The paper's Duffing prior with a position-only measurement C = [1, 0], R = 0.1.",
                         prior.weights, prior.means, prior.covs, [[1.0, 0.0]], [[0.1]], [truth[0] + noise[0]],
                         tags=["paper", "mixture"]))
    covs3 = np.stack([np.eye(1) * v for v in (1.0, 1.0, 1.0)])
    probs.append(mixture("mixture_far_measurement",
                         "Measurement 50 innovation standard deviations from every component: the naive "
                         "likelihoods underflow to zero.",
                         [0.3, 0.4, 0.3], [[-1.0], [0.0], [1.0]], covs3, [[1.0]], [[1.0]],
                         [50.0 * np.sqrt(2.0)], tags=["mixture", "far"]))
    w100 = rng.dirichlet(np.ones(100))
    probs.append(mixture("mixture_M100", "M = 100 random components in 2-D, C = I, R = 0.1 I.",
                         w100, 3.0 * rng.standard_normal((100, 2)), np.stack([spd(rng, 2, scale=0.3) for _ in range(100)]),
                         np.eye(2), 0.1 * np.eye(2), rng.standard_normal(2), tags=["mixture", "large"]))
    C4 = rng.standard_normal((4, 10))
    probs.append(mixture("mixture_n10_m4", "M = 5 components, n = 10, m = 4.",
                         rng.dirichlet(np.ones(5)), rng.standard_normal((5, 10)),
                         np.stack([spd(rng, 10) for _ in range(5)]), C4, spd(rng, 4, scale=0.3),
                         rng.standard_normal(4), tags=["mixture"]))
    probs.append(mixture("mixture_ill_conditioned", "M = 4 components whose covariances have condition number 1e8.",
                         [0.1, 0.2, 0.3, 0.4], rng.standard_normal((4, 3)),
                         np.stack([spd(rng, 3, cond=1e8) for _ in range(4)]), rng.standard_normal((2, 3)),
                         0.1 * np.eye(2), [0.1, 0.0], tags=["mixture", "ill-conditioned"]))
    probs.append(mixture("mixture_nearly_singular_R", "M = 3 components, R with eigenvalues 1 and 1e-10.",
                         [0.2, 0.5, 0.3], rng.standard_normal((3, 2)), np.stack([spd(rng, 2) for _ in range(3)]),
                         np.eye(2), 0.5 * (R_sing + R_sing.T), [0.3, 0.3], tags=["mixture", "ill-conditioned"]))
    probs.append(mixture("mixture_single_component", "A mixture with one component: the GSF is the Kalman filter.",
                         [1.0], [[0.0, 1.0]], [P2], [[1.0, 0.0]], [[0.2]], [0.5], tags=["mixture"]))

    for old in HERE.glob("*.json"):
        old.unlink()
    for p in probs:
        (HERE / f"{p.name}.json").write_text(json.dumps(p.to_json(), indent=1) + "\n")
    print(f"wrote {len(probs)} problems to {HERE}")


if __name__ == "__main__":
    main()
