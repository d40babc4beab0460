"""The Wasserstein filter per update, side by side with a compiled C++ Frank-Wolfe (dr_mmse_pkg).

    python benchmarks/bench_wdr_filter.py                       # ours only
    DR_MMSE_PATH=/path/to/dr_mmse_pkg/python python benchmarks/bench_wdr_filter.py   # with the peer

The peer is jangminhyuk/dr_mmse_pkg (C++/Eigen, pybind11; built with its own CMakeLists at -O3
-march=native).  It is not a dependency: point ``DR_MMSE_PATH`` at the folder holding its ``dr_mmse``
package to include it.  Its problem differs from ours (two Bures-Wasserstein balls, on the process
noise and on the measurement noise, radii 0.3 and 0.05 as in its ``scripts/bench.py``; ours is one W2
ball of radius 0.3 on the joint (x, y)), at the same sizes (n, m) = (9, 1) and (15, 3), on the same
model and data: its own ``bench.py`` matrices (APA, Sigma_w, R, H) as the model's prior P0, Q, R, C,
and F = 0.95 times a random rotation.  Both run a T-step filter warm-started from the previous step
(ours: ``run_filter(update="wdr")``, its loop: ``solve_dr_mmse_tac(..., warm_Sigma_w, warm_Sigma_v)``
and the worst-case gain, as its ``dr_kalman_update``).

Accuracy is not the same: the peer stops after at most 8 Frank-Wolfe steps or an absolute gap of
1e-6; ours stops on its certified relative gap (1e-12 by default; also timed at 1e-8 and 1e-6).

Timings: per update (filter time / T), medians over interleaved rounds, BLAS pinned to one thread.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from _timing import machine_line, print_table  # noqa: E402


def make_spd(n, scale=1.0, seed=None):
    """The peer's bench.py matrices: A A^T + 0.1 I with A ~ N(0, scale^2)."""
    A = np.random.default_rng(seed).standard_normal((n, n)) * scale
    return A @ A.T + 0.1 * np.eye(n)


def model(nx: int, ny: int, T: int):
    rng = np.random.default_rng(nx * 100 + ny)
    P0, Q, R = make_spd(nx, seed=nx), make_spd(nx, 0.2, seed=nx + 50), make_spd(ny, 0.3, seed=ny + 80)
    H = rng.standard_normal((ny, nx))
    Rot, _ = np.linalg.qr(np.random.default_rng(7).standard_normal((nx, nx)))
    F = 0.95 * Rot
    x = np.zeros(nx)
    ys = np.empty((T, ny))
    Lq, Lr = np.linalg.cholesky(Q), np.linalg.cholesky(R)
    for t in range(T):
        x = F @ x + Lq @ rng.standard_normal(nx)
        ys[t] = H @ x + Lr @ rng.standard_normal(ny)
    return F, Q, H, R, P0, ys


def ours(F, Q, H, R, P0, ys, tol):
    import wasserstein_est as we

    run = we.run_filter(we.Gaussian(np.zeros(F.shape[0]), P0), we.LinearDynamics(F, Q), we.LinearMeasurement(H, R),
                        ys, update="wdr", rho=0.3, tol=tol)
    return run


def peer(F, Q, H, R, P0, ys):
    from dr_mmse import solve_dr_mmse_tac

    x, P = np.zeros(F.shape[0]), P0
    warm_w = warm_v = None
    iters = 0
    out = np.empty((ys.shape[0], F.shape[0]))
    for t, y in enumerate(ys):
        x, APA = F @ x, F @ P @ F.T
        res = solve_dr_mmse_tac(APA, H, Q, R, 0.3, 0.05, warm_Sigma_w=warm_w, warm_Sigma_v=warm_v)
        warm_w, warm_v = res.wc_Sigma_w, res.wc_Sigma_v
        S = H @ res.wc_Xprior @ H.T + res.wc_Sigma_v
        K = np.linalg.solve(S, H @ res.wc_Xprior).T
        x = x + K @ (y - H @ x)
        P = 0.5 * (res.wc_Xpost + res.wc_Xpost.T)
        iters += res.iterations
        out[t] = x
    return out, iters


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--T", type=int, default=200)
    ap.add_argument("--rounds", type=int, default=5)
    a = ap.parse_args(argv)
    from threadpoolctl import threadpool_limits

    have_peer = False
    if os.environ.get("DR_MMSE_PATH"):
        sys.path[:0] = [os.environ["DR_MMSE_PATH"], os.path.join(os.environ["DR_MMSE_PATH"], "dr_mmse")]
        try:
            import dr_mmse  # noqa: F401

            have_peer = True
        except ImportError as exc:
            print(f"peer not importable from DR_MMSE_PATH: {exc}")
    print(machine_line())
    print(f"load average before: {os.getloadavg()}")
    tols = (1e-12, 1e-8, 1e-6)
    rows = []
    with threadpool_limits(1):
        for nx, ny in [(9, 1), (15, 3)]:
            F, Q, H, R, P0, ys = model(nx, ny, a.T)
            ours(F, Q, H, R, P0, ys[:2], 1e-12)  # compile (or load Numba's cache) outside the timing
            times = {k: [] for k in [*tols, "peer"]}
            info = {}
            for _ in range(a.rounds):  # interleaved rounds
                for tol in tols:
                    t0 = time.perf_counter()
                    run = ours(F, Q, H, R, P0, ys, tol)
                    times[tol].append((time.perf_counter() - t0) / a.T)
                    it = [r.extras.get("iterations", 0) for r in run.results]
                    gaps = [r.extras["gap"] / r.extras["objective"] for r in run.results]
                    info[tol] = (float(np.mean(it)), max(gaps), set(run.statuses))
                if have_peer:
                    t0 = time.perf_counter()
                    _, iters = peer(F, Q, H, R, P0, ys)
                    times["peer"].append((time.perf_counter() - t0) / a.T)
                    info["peer"] = (iters / a.T,)
            med = {k: float(np.median(v)) if v else np.nan for k, v in times.items()}
            for tol in tols:
                it, gap, st = info[tol]
                ratio = med[tol] / med["peer"] if have_peer else np.nan
                rows.append([f"({nx}, {ny})", f"ours, rel. gap <= {tol:g}", f"{1e6 * med[tol]:.0f}", f"{it:.2f}",
                             f"{gap:.1e}", ",".join(sorted(st)), f"{ratio:.2f}"])
            if have_peer:
                rows.append([f"({nx}, {ny})", "dr_mmse_pkg (C++, <= 8 steps, abs. gap 1e-6)",
                             f"{1e6 * med['peer']:.0f}", f"{info['peer'][0]:.2f}", "-", "-", "1"])
    print_table(["(n, m)", "solver", "us / update", "FW steps / update", "max certified rel. gap", "statuses",
                 "ours / peer"], rows)
    print(f"T = {a.T} steps, medians of {a.rounds} interleaved rounds; load average after: {os.getloadavg()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
