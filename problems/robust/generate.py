"""Regenerate problems/robust/*.json deterministically: python problems/robust/generate.py (repository root).

Each reference is Frank-Wolfe with exact line search to a relative duality gap of 1e-12, so
[objective_lower, objective_upper] = [f(S), f(S) + gap] brackets the optimum; the SDP (Clarabel) is
checked against it in tests/test_robust_problems.py.
"""

import json
from pathlib import Path

import numpy as np

from wasserstein_est.updates.robust.frank_wolfe import wdr_frank_wolfe
from wasserstein_est.suite.robust import SCHEMA

OUT = Path(__file__).parent


def paper_sigma(rng, d, lo=0.1, hi=10.0, log=False):
    """figure4ab_code.m: Sigma = R diag(lambda) R^T, R the eigenvectors of A + A^T, lambda ~ U[lo, hi]."""
    _, R = np.linalg.eigh((lambda A: A + A.T)(rng.standard_normal((d, d))))
    lam = np.exp(rng.uniform(np.log(lo), np.log(hi), d)) if log else lo + (hi - lo) * rng.random(d)
    S = (R * lam) @ R.T
    return 0.5 * (S + S.T)


def filter_sigma():
    """The nominal joint of (x, y) of the paper's filter at steady state: P = I-ish, C = [1, -1], R = 1."""
    P = np.array([[2.9, 0.9], [0.9, 2.8]])
    C = np.array([[1.0, -1.0]])
    return np.block([[P, P @ C.T], [C @ P, C @ P @ C.T + 1.0]])


SPECS = [
    ("filter_d3_rho0.1", "the WKF step of the paper's system (n = 2, m = 1), rho = 0.1", 3, 2, 0.1, "filter", ["filter"]),
    ("paper_d10", "the paper's scaling instance d = 10, n = d/5, rho = sqrt(d)", 10, 2, np.sqrt(10), "paper", ["paper"]),
    ("paper_d20", "the paper's scaling instance d = 20, n = d/5, rho = sqrt(d)", 20, 4, np.sqrt(20), "paper", ["paper"]),
    ("paper_d50", "the paper's scaling instance d = 50, n = d/5, rho = sqrt(d)", 50, 10, np.sqrt(50), "paper", ["paper", "large"]),
    ("d10_small_rho", "d = 10, n = 5, small radius rho = 0.05 (close to Bayes)", 10, 5, 0.05, "paper", []),
    ("d20_large_rho", "d = 20, n = 4, large radius rho = 20", 20, 4, 20.0, "paper", []),
    ("d8_ill_conditioned", "d = 8, n = 2, Sigma eigenvalues log-uniform in [1e-3, 1e3]", 8, 2, 1.0, "ill", ["ill-conditioned"]),
    ("d6_scaled_1e6", "d = 6, n = 3, Sigma of order 1e6 (units): rho = 1e3", 6, 3, 1e3, "scaled", ["units"]),
]


def main():
    for k, (name, desc, d, n, rho, kind, tags) in enumerate(SPECS):
        rng = np.random.default_rng(1000 + k)
        if kind == "filter":
            Sigma = filter_sigma()
        elif kind == "ill":
            Sigma = paper_sigma(rng, d, 1e-3, 1e3, log=True)
        elif kind == "scaled":
            Sigma = 1e6 * paper_sigma(rng, d)
        else:
            Sigma = paper_sigma(rng, d)
        mu = rng.standard_normal(d) * (1e3 if kind == "scaled" else 1.0)
        fw = wdr_frank_wolfe(mu, Sigma, n, float(rho), tol=1e-12)
        if fw.status != "optimal":
            raise RuntimeError(f"{name}: Frank-Wolfe did not certify 1e-12 ({fw.status})")
        data = {
            "schema": SCHEMA, "name": name, "description": desc, "mu": mu.tolist(), "Sigma": Sigma.tolist(),
            "n": n, "rho": float(rho),
            "reference": {"objective_lower": fw.objective, "objective_upper": fw.objective + fw.gap,
                          "method": "Frank-Wolfe, exact line search, relative duality gap <= 1e-12"},
            "tags": tags,
        }
        (OUT / f"{name}.json").write_text(json.dumps(data, indent=None) + "\n")


if __name__ == "__main__":
    main()
