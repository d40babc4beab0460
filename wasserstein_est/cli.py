"""The ``wasserstein-est`` command line.  The only module that prints."""

from __future__ import annotations

import argparse
import sys

from . import __version__


def _cmd_compare(args) -> int:
    from .compare import CANDIDATE_CVXPY_SOLVERS, compare, format_table, write_csv, write_json
    from .ngsf import METHODS
    from .problems import ProblemFileError, load_suite

    try:
        problems = load_suite(args.problems, args.names or None)
    except ProblemFileError as exc:
        print(f"wasserstein-est compare: {exc}", file=sys.stderr)
        return 2
    solvers = args.solvers.split(",") if args.solvers else list(CANDIDATE_CVXPY_SOLVERS)
    methods = args.ngsf_methods.split(",") if args.ngsf_methods else list(METHODS)
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        print(f"wasserstein-est compare: unknown nGSF method(s) {', '.join(unknown)}; choose from {', '.join(METHODS)}",
              file=sys.stderr)
        return 2
    progress = None
    bar = None
    if not args.quiet:
        from tqdm import tqdm

        bar = tqdm(total=len(problems), desc="problems", file=sys.stderr, leave=False)
        progress = lambda _p: bar.update(1)  # noqa: E731
    rows = compare(problems, cvxpy_solvers=solvers, ngsf_methods=methods, progress=progress)
    if bar is not None:
        bar.close()
    print(format_table(rows))
    if args.json:
        write_json(rows, args.json)
        print(f"wrote {args.json}")
    if args.csv:
        write_csv(rows, args.csv)
        print(f"wrote {args.csv}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="wasserstein-est",
        description="State estimation by Wasserstein distance minimization (Prabhat and Bhattacharya).",
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)

    cmp_ = sub.add_parser("compare", help="run the problem suite through every method and print a table")
    cmp_.add_argument("names", nargs="*", help="problem names (default: all)")
    cmp_.add_argument("--problems", default=None, help="folder of problem JSON files (default: ./problems)")
    cmp_.add_argument("--solvers", default=None,
                      help="comma-separated cvxpy solvers (default: CLARABEL,SCS,OSQP,ECOS,CVXOPT,PIQP,PROXQP)")
    cmp_.add_argument("--ngsf-methods", default=None, help="comma-separated: ipopt,sqpmethod,slsqp (default: all)")
    cmp_.add_argument("--json", default=None, help="also write the table as JSON to this file")
    cmp_.add_argument("--csv", default=None, help="also write the table as CSV to this file")
    cmp_.add_argument("--quiet", action="store_true", help="no progress bar")
    cmp_.set_defaults(func=_cmd_compare)
    return parser


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    raise SystemExit(main())
