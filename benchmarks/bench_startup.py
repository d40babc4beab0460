"""Start-up time of the command line: ``wasserstein-est --help`` against ``python -c "import numpy"``.

Run:  python benchmarks/bench_startup.py [--rounds 30] [--old-tree DIR]

Each round starts every command once as a fresh process, in turn (interleaved
rounds: a change of the machine's load hits all of them); the table gives the
median wall time and the ratio to the NumPy import (target: ``--help`` <= 2.5x).
``--old-tree`` adds ``python -m wasserstein_est.cli --help`` run from another
source tree (e.g. ``git archive`` of an older commit) for a before/after row.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from _timing import machine_line, print_table  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rounds", type=int, default=30)
    ap.add_argument("--old-tree", type=Path, default=None, help="a source tree of the code before, for comparison")
    args = ap.parse_args()
    here = Path(__file__).resolve().parents[1]
    commands = {'python -c "import numpy"': ([sys.executable, "-c", "import numpy"], None)}
    script = shutil.which("wasserstein-est")
    if script:
        commands["wasserstein-est --help"] = ([script, "--help"], None)
    commands["python -m wasserstein_est.cli --help"] = ([sys.executable, "-m", "wasserstein_est.cli", "--help"],
                                                        str(here))
    if args.old_tree is not None:
        commands["the same, old tree"] = ([sys.executable, "-m", "wasserstein_est.cli", "--help"],
                                          str(args.old_tree.resolve()))
    secs = {name: [] for name in commands}
    load_before = os.getloadavg()
    for _ in range(args.rounds + 1):  # the first round warms the file cache and is dropped
        for name, (argv, path) in commands.items():
            env = dict(os.environ)
            if path is not None:  # -m puts the working folder first on sys.path: run from the tree itself
                env["PYTHONPATH"] = path
            t0 = time.perf_counter()
            subprocess.run(argv, env=env, cwd=path, stdout=subprocess.DEVNULL, check=True)
            secs[name].append(time.perf_counter() - t0)
    base = float(np.median(secs['python -c "import numpy"'][1:]))
    print(f"Machine: {machine_line()}\n")
    print(f"**Start-up, {args.rounds} interleaved rounds; load {load_before[0]:.1f} before, "
          f"{os.getloadavg()[0]:.1f} after**\n")
    print_table(["command", "median wall time", "/ import numpy", "target"], [
        [name, f"{np.median(v[1:]) * 1e3:.0f} ms", f"{np.median(v[1:]) / base:.2f}",
         "<= 2.5" if "help" in name else ""] for name, v in secs.items()
    ])


if __name__ == "__main__":
    main()
