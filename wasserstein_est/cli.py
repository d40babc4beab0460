"""The ``wasserstein-est`` command line.  The only module that prints."""

from __future__ import annotations

import argparse
import sys

from . import __version__


def _positive_int(text: str) -> int:
    """argparse type: a whole number >= 1 (the message names the option through argparse)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a whole number >= 1; got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a whole number >= 1; got {value}")
    return value


def _check_output_path(option: str, path: str) -> str | None:
    """Why ``path`` cannot be written as a file, or None; checked before any solving."""
    import os

    if not path.strip():
        return f"{option} needs a file name; got {path!r}"
    if os.path.isdir(path):
        return f"{option} {path} is a folder; give a file name"
    parent = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(parent):
        return f"{option} {path}: the folder {parent} does not exist"
    if not os.access(parent, os.W_OK) or (os.path.exists(path) and not os.access(path, os.W_OK)):
        return f"{option} {path}: not writable"
    return None


def _split_list(option: str, text: str | None, default) -> list[str]:
    if text is None:
        return list(default)
    items = [t.strip() for t in text.split(",")]
    if not text.strip() or any(not t for t in items):
        raise ValueError(f"{option} must be a comma-separated list of names from {','.join(default)}; got {text!r}")
    return items


def _cmd_compare(args) -> int:
    from .programs.compare import (
        CANDIDATE_CVXPY_SOLVERS, check_cvxpy_solvers, compare, format_table, write_csv, write_json,
    )
    from .programs.compare_robust import compare_robust
    from .programs.ngsf import METHODS
    from .errors import ProblemFileError
    from .suite.problems import load_suite
    from .suite.robust import load_robust_suite

    def fail(message: str) -> int:
        print(f"wasserstein-est compare: {' '.join(str(message).split())}", file=sys.stderr)
        return 2

    try:
        solvers, not_installed = check_cvxpy_solvers(_split_list("--solvers", args.solvers, CANDIDATE_CVXPY_SOLVERS))
        methods = _split_list("--ngsf-methods", args.ngsf_methods, METHODS)
    except ValueError as exc:
        return fail(exc)
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        return fail(f"unknown nGSF method(s) {', '.join(unknown)}; choose from {', '.join(METHODS)}")
    for option, path in (("--json", args.json), ("--csv", args.csv)):
        if path is not None and (why := _check_output_path(option, path)):
            return fail(why)
    try:
        robust = [] if args.no_robust else load_robust_suite(args.robust_problems)
        if args.names:  # names select from both suites
            robust_names = {p.name for p in robust}
            main_names = [n for n in args.names if n not in robust_names]
            robust = [p for p in robust if p.name in args.names]
            problems = load_suite(args.problems, main_names) if main_names else []
        else:
            problems = load_suite(args.problems)
    except ProblemFileError as exc:
        return fail(exc)
    progress = None
    bar = None
    if not args.quiet:
        from tqdm import tqdm

        # a bar on a terminal only: piped or logged, its carriage returns would share lines with the table
        bar = tqdm(total=len(problems) + len(robust), desc="problems", file=sys.stderr, leave=False,
                   disable=not sys.stderr.isatty())
        progress = lambda _p: bar.update(1)  # noqa: E731
    try:
        rows = compare(problems, cvxpy_solvers=solvers, ngsf_methods=methods, progress=progress) if problems else []
        rows += compare_robust(robust, solvers, progress=progress)
    finally:
        if bar is not None:
            bar.close()
    print(format_table(rows, not_installed))
    for option, path, write in (("--json", args.json, write_json), ("--csv", args.csv, write_csv)):
        if path:
            try:
                write(rows, path)
            except OSError as exc:
                return fail(f"{option} {path}: cannot write ({exc.strerror})")
            print(f"wrote {path}")
    return 0


def _parse_x0(text: str) -> tuple[float, float]:
    try:
        vals = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--x0 must be two numbers like 0,0; got {text!r}") from None
    if len(vals) != 2:
        raise argparse.ArgumentTypeError(f"--x0 must be two numbers like 0,0; got {text!r}")
    return vals


def _parse_filters(text: str) -> tuple[str, ...]:
    names = tuple(v.strip() for v in text.split(","))
    if not text.strip() or any(not v for v in names):
        raise argparse.ArgumentTypeError(f"--filters must be comma-separated filter names like gsf,pf; got {text!r}")
    return names


#: Default trials of ``wasserstein-est duffing`` and the size of the documented campaign (docs/duffing.md).
DEFAULT_TRIALS = 8
README_TRIALS = 100

# The experiments' defaults, stated here so that building the parser (``--help``) imports no
# experiment (scipy.stats, scikit-learn, CasADi); tests/test_campaign_cli.py checks them against
# DuffingConfig(), RobustConfig() and FILTER_NAMES.
#: Defaults of :class:`~wasserstein_est.experiments.duffing.experiment.DuffingConfig` the CLI exposes.
DUFFING_DEFAULTS = {
    "steps": 20, "dt": 0.5, "x0": (0.0, 0.0), "particles": 2000, "components": 10, "measure": "full",
    "linearization": "unscented", "em_init": "kmeans", "em_backend": "numpy", "noise_var": 0.1,
    "noise": "gaussian", "rho": 0.1, "pf_particles": 2000, "reference_particles": 0, "seed": 0,
    "filters": ("gsf", "ngsf", "ngsf_tr", "pf", "ukf"),
}
#: :data:`~wasserstein_est.experiments.duffing.filters.FILTER_NAMES`.
DUFFING_FILTERS = ("gsf", "ngsf", "ngsf_tr", "pf", "ukf", "gsf_mix", "w2map", "enkf", "w2map_joint")
#: Defaults of :class:`~wasserstein_est.experiments.robust.experiment.RobustConfig` the CLI exposes.
ROBUST_DEFAULTS = {
    "T": 1000, "seed": 2018, "rhos": (0.15,), "fw_tol": 1e-10,
    "cs": (0.0001, 0.00011, 0.00012, 0.00013, 0.00014, 0.00015, 0.00016, 0.00017, 0.00018, 0.00019, 0.0002),
}


def _available_cores() -> int:
    import os

    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def _flag_value(value) -> str:
    """A configuration value as it is typed on the command line (lists comma-separated)."""
    if isinstance(value, list):
        return ",".join(_flag_value(v) for v in value)
    return "none" if value is None else f"{value:g}" if isinstance(value, float) else str(value)


def _field_flag(field: str, args, renames: dict) -> str:
    """The command-line flag of a configuration field: ``renames``' text, else ``--field-name`` if the command has it."""
    if field in renames:
        return renames[field]
    if field in vars(args):
        return f"--{field.replace('_', '-')}"
    return f"the configuration's {field} (no flag sets it)"


def _mismatch_message(exc, resume: bool, args, renames: dict | None = None) -> str:
    """A :class:`CampaignConfigMismatch` with the differing fields as this command's flags.

    ``renames`` maps a configuration field to its flag when the two are spelled
    differently (``ensemble_sizes`` -> ``--ensemble-size``), or to a description
    for a field no flag sets (the Lorenz campaign's tuned ``options``); a field
    holding a dict is named with the keys whose values differ.
    """
    renames = renames or {}
    parts = []
    for k, (saved, given) in exc.differences.items():
        flag = _field_flag(k, args, renames)
        if isinstance(saved, dict) or isinstance(given, dict):
            keys = sorted({*(saved or {}), *(given or {})}, key=str)
            changed = [str(key) for key in keys if (saved or {}).get(key) != (given or {}).get(key)]
            parts.append(f"{flag} differ for {', '.join(changed)}")
        else:
            parts.append(f"{flag} {_flag_value(saved)} (saved) vs {_flag_value(given)} (given)")
    verb = "cannot resume" if resume else "refusing to overwrite"
    return (f"{verb} {exc.path}: it holds a campaign run with other options, {'; '.join(parts)}; rerun with its "
            "options to continue it, choose another --out, or pass --force to discard it")


class _CampaignProgress:
    """Progress of a campaign in trials and, inside them, units (e.g. settings), with a time estimate.

    On a terminal, a tqdm bar over the units (its ETA from the rate so far) with the
    trials as postfix; in a log file, one whole line per change
    (``settings 5/24, trials 1/6 done, about 3.2 min left``), at most one every
    :attr:`LOG_INTERVAL` seconds for units inside a trial (the first line, a finished trial
    and the last always), never a bar sharing a line with the table.  ``units_per_trial`` = 1 counts trials only.
    """

    #: Seconds between two progress lines in a log file (a 100-trial robust run wrote 516 lines).
    LOG_INTERVAL = 5.0

    def __init__(self, prog: str, trials: int, units_per_trial: int, unit: str, tty: bool):
        import threading
        import time

        self.prog, self.trials, self.upt, self.unit, self.tty = prog, trials, units_per_trial, unit, tty
        self.lock = threading.Lock()
        self.clock = time.monotonic
        self.partial: dict = {}  # trial -> units it reported
        self.done_trials = 0
        self.resumed = None  # trials found finished at the start
        self.t0 = None
        self.shown = None
        self.shown_at = None
        self.bar = None

    @property
    def total(self) -> int:
        return self.trials * self.upt

    def units(self) -> int:
        reported = sum(min(v, self.upt) for v in self.partial.values())
        return int(max(self.resumed * self.upt + reported, self.done_trials * self.upt))

    def trial_done(self, done: int, total: int) -> None:
        """The engine's ``progress(done, total)``."""
        with self.lock:
            if self.resumed is None:
                self.resumed, self.t0 = done, self.clock()
                if self.tty:
                    from tqdm import tqdm

                    self.bar = tqdm(total=self.total, initial=done * self.upt, desc=f"{self.unit}s done",
                                    unit=self.unit, file=sys.stderr, leave=False)
            self.done_trials = done
            self._show()

    def work(self, trial: int, units: float) -> None:
        """The engine's ``work(trial, units)`` (from a thread reading the workers' reports)."""
        with self.lock:
            self.partial[trial] = self.partial.get(trial, 0.0) + units
            if self.resumed is not None:
                self._show()

    def _eta(self, n: int) -> str:
        ran = n - self.resumed * self.upt
        if ran <= 0 or n >= self.total:
            return ""
        left = (self.clock() - self.t0) / ran * (self.total - n)
        return f", about {left / 60:.1f} min left" if left >= 90 else f", about {left:.0f} s left"

    def _show(self) -> None:
        n = self.units()
        if self.bar is not None:
            if n > self.bar.n:
                self.bar.update(n - self.bar.n)
            if self.upt > 1:
                self.bar.set_postfix_str(f"trials {self.done_trials}/{self.trials}", refresh=True)
            return
        if (n, self.done_trials) == self.shown:
            return
        now, last = self.clock(), (self.shown_at if self.shown is not None else None)
        final = n >= self.total and self.done_trials >= self.trials
        trial_finished = self.shown is not None and self.done_trials != self.shown[1]  # never held back
        if last is not None and not final and not trial_finished and now - last < self.LOG_INTERVAL:
            return
        self.shown, self.shown_at = (n, self.done_trials), now
        what = (f"trials done {self.done_trials}/{self.trials}" if self.upt == 1 else
                f"{self.unit}s done {n}/{self.total}, trials done {self.done_trials}/{self.trials}")
        print(f"{self.prog}: {what}{self._eta(n)}", file=sys.stderr, flush=True)

    def write(self, message: str) -> None:
        (self.bar.write if self.bar is not None else print)(message, file=sys.stderr)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None


def _run_campaign_command(prog: str, run_campaign, config, args, workers: int, *, units_per_trial: int = 1,
                          unit: str = "trial", renames: dict | None = None):
    """Run a campaign for a CLI command; ``(records, None)``, or ``(None, exit code)`` after its one-line message.

    Progress (:class:`_CampaignProgress`): a bar on a terminal, one whole line per
    finished trial (or unit of ``units_per_trial``, e.g. a setting) in a log file,
    with a time estimate; nothing with ``--quiet``.  A folder holding the same
    campaign is continued (a finished one runs nothing and its summary is printed
    again); one holding another configuration is refused with the differing
    options named.  A :class:`CampaignError` is one line and exit 2; Ctrl-C is
    exit 130 with the complete trials kept.
    """
    from .experiments.campaign import CampaignConfigMismatch, CampaignError, CampaignInterrupted

    shown = _CampaignProgress(prog, args.trials, units_per_trial, unit, sys.stderr.isatty())
    bar = shown  # closed on every way out

    def notify(message):
        shown.write(f"{prog}: {message}")

    started = []

    def progress(done, total):
        if not started:  # the engine's first call: the trials found finished in --out
            started.append(done)
            if done and not args.force:
                rest = total - done
                notify(f"{args.out} holds this campaign (the same options): {done} of {total} trial(s) done; "
                       + (f"running the {rest} missing" if rest else "nothing to run, its summary follows"))
        if not args.quiet and not (started[0] == total and not args.force):  # a finished campaign: said above
            shown.trial_done(done, total)

    work = None if args.quiet or units_per_trial == 1 else shown.work
    extra = {} if work is None else {"work": work}

    try:
        records = run_campaign(config, args.out, trials=args.trials, workers=workers, scheduler=args.scheduler,
                               resume=args.resume, force=args.force, continue_same=True, progress=progress,
                               notify=notify, **extra)
    except CampaignConfigMismatch as exc:
        if bar is not None:
            bar.close()
            bar = None
        print(f"{prog}: {_mismatch_message(exc, args.resume, args, renames)}", file=sys.stderr)
        return None, 2
    except CampaignError as exc:
        if bar is not None:
            bar.close()
            bar = None
        print(f"{prog}: {' '.join(str(exc).split())}", file=sys.stderr)
        return None, 2
    except CampaignInterrupted as exc:
        if bar is not None:
            bar.close()
            bar = None
        print(f"{prog}: interrupted; {exc.done} complete trial(s) kept in {exc.path} (continue with --resume)",
              file=sys.stderr)
        return None, 130
    finally:
        if bar is not None:
            bar.close()
    return records, None


def _write_results(write_outputs, records, config, out) -> tuple[dict | None, str | None]:
    """``(write_outputs(records, config, out), None)``, or ``(None, message)`` when the folder cannot be written
    (the message says the trials are kept)."""
    try:
        return write_outputs(records, config, out), None
    except OSError as exc:
        return None, (f"cannot write the results to {out}: {exc.strerror or exc} "
                      f"(the trials are kept in {out}/trials.jsonl)")


def _workers(args) -> int:
    """``--workers``, or by default the available cores, at most ``--trials`` (every campaign command)."""
    return args.workers if args.workers is not None else max(1, min(_available_cores(), args.trials))


def _documented_campaign_hint(config, trials: int) -> str | None:
    """The pointer to the 100-trial campaign, for a shorter run of the paper's setting (any seed); else None."""
    from .experiments.duffing.experiment import DuffingConfig

    if trials >= README_TRIALS or config != DuffingConfig(seed=config.seed):
        return None
    return (f"(this is {trials} trial(s); the documented campaign (docs/duffing.md) is {README_TRIALS}: "
            f"wasserstein-est duffing --trials {README_TRIALS} --out results/duffing_{README_TRIALS})")


def _cmd_duffing(args) -> int:
    from .experiments.duffing.campaign import run_campaign
    from .experiments.duffing.experiment import DuffingConfig
    from .experiments.duffing.report import FIGURES, format_summary, write_outputs

    def fail(message) -> int:
        print(f"wasserstein-est duffing: {message}", file=sys.stderr)
        return 2

    try:
        config = DuffingConfig(
            steps=args.steps, dt=args.dt, x0=args.x0, particles=args.particles, components=args.components,
            measure=args.measure, noise_var=args.noise_var, filters=args.filters, rho=args.rho, noise=args.noise,
            reference_particles=args.reference_particles,
            pf_particles=args.pf_particles, seed=args.seed, linearization=args.linearization, em_init=args.em_init,
            em_backend=args.em_backend,
        )
    except ValueError as exc:
        return fail(exc)
    workers = _workers(args)
    records, rc = _run_campaign_command("wasserstein-est duffing", run_campaign, config, args, workers)
    if records is None:
        return rc
    summary, problem = _write_results(write_outputs, records, config, args.out)
    if problem:
        return fail(problem)
    print(format_summary(summary))
    if hint := _documented_campaign_hint(config, args.trials):
        print(hint)
    print(f"results in {args.out}: config.json, trials.jsonl, metrics.csv, summary.json, README.md, "
          f"{', '.join(FIGURES)}")
    return 0


def _parse_floats(option: str):
    def parse(text: str) -> tuple[float, ...]:
        try:
            vals = tuple(float(v) for v in text.split(",") if v.strip())
        except ValueError:
            raise argparse.ArgumentTypeError(f"{option} must be numbers like 0.1 0.15 or 0.1,0.15; got {text!r}") from None
        if not vals:
            raise argparse.ArgumentTypeError(f"{option} must be numbers like 0.1 0.15 or 0.1,0.15; got {text!r}")
        return vals

    return parse


class _JoinFloats(argparse.Action):
    """``--rhos 0.1 0.15 0.2`` and ``--rhos 0.1,0.15,0.2`` (or a mix) give one tuple of floats."""

    def __call__(self, parser, namespace, values, option_string=None):
        setattr(namespace, self.dest, tuple(v for chunk in values for v in chunk))


def _cmd_robust(args) -> int:
    import time

    from .experiments.robust.campaign import run_campaign
    from .experiments.robust.experiment import RobustConfig
    from .experiments.robust.report import FIGURES, format_summary, write_outputs

    def fail(message) -> int:
        print(f"wasserstein-est robust: {' '.join(str(message).split())}", file=sys.stderr)
        return 2

    try:
        settings = _split_list("--settings", args.settings, ("small_fix", "small_tv", "large_fix", "large_tv"))
        config = RobustConfig(T=args.T, seed=args.seed, rhos=args.rhos, cs=args.cs, settings=tuple(settings),
                              fw_tol=args.fw_tol)
    except ValueError as exc:
        return fail(exc)
    t0 = time.perf_counter()
    workers = _workers(args)
    records, rc = _run_campaign_command("wasserstein-est robust", run_campaign, config, args, workers,
                                        units_per_trial=len(config.settings), unit="setting")
    if records is None:
        return rc
    elapsed = time.perf_counter() - t0
    summary, problem = _write_results(write_outputs, records, config, args.out)
    if problem:
        return fail(problem)
    print(format_summary(summary))
    figs = [f for f in FIGURES if f[4:-4] in config.settings]
    print(f"campaign time {elapsed:.1f} s ({workers if args.scheduler is None else 'Dask'} worker(s)); "
          f"results in {args.out}: config.json, trials.jsonl, curves.csv, summary.json, README.md, {', '.join(figs)}")
    return 0


def _parse_sizes(text: str) -> tuple[int, ...]:
    try:
        vals = tuple(int(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--ensemble-size must be comma-separated whole numbers like 10,20; "
                                         f"got {text!r}") from None
    if any(v < 2 for v in vals):
        raise argparse.ArgumentTypeError(f"--ensemble-size must be whole numbers >= 2; got {text!r}")
    return vals


def _lorenz_length_problem(setting, Ko, burn_in) -> str | None:
    """The message for a --ko / --burn-in that is invalid or leaves no analysis to score, naming the flags; else None."""
    if Ko is not None and Ko < 0:
        return f"--ko must be a whole number >= 0 (the last observation's index); got {Ko}"
    import math

    if burn_in is not None and not (math.isfinite(burn_in) and burn_in >= 0):
        return f"--burn-in must be a non-negative time; got {burn_in:g}"
    st = setting.with_length(Ko, burn_in)
    if st.scored().any():
        return None
    given = f"--burn-in {st.burn_in:g}" + ("" if burn_in is not None else f" (the {setting.name} default)")
    last = st.analysis_times()[-1]
    return (f"{given} leaves no analysis to score: with --ko {st.Ko} the last analysis is at t = {last:g}; pass "
            f"--burn-in below {last:g} or a larger --ko")


#: LorenzConfig fields spelled otherwise on the command line, or set by no flag.
LORENZ_FLAGS = {"ensemble_sizes": "--ensemble-size", "Ko": "--ko", "burn_in": "--burn-in",
                "truth_sha256": "the --truth file's content (SHA-256)",
                "options": "the default options per method and N (TUNED in wasserstein_est.experiments.lorenz.settings, "
                "changed since that campaign ran)"}


def _cmd_lorenz(args) -> int:
    import hashlib
    import time

    from .experiments.lorenz.campaign import run_campaign
    from .experiments.lorenz.experiment import LorenzConfig
    from .experiments.lorenz.report import FIGURE, format_summary, write_outputs
    from .experiments.lorenz.settings import METHOD_UPDATES, get_setting
    from .experiments.lorenz.truth import load_truth

    def fail(message) -> int:
        print(f"wasserstein-est lorenz: {' '.join(str(message).split())}", file=sys.stderr)
        return 2

    try:
        methods = _split_list("--methods", args.methods, tuple(METHOD_UPDATES))
        sha = None
        Ko = args.ko
        if args.truth is not None:
            _, yy = load_truth(args.truth, get_setting(args.setting))  # a clear error before anything is written
            with open(args.truth, "rb") as fh:
                sha = hashlib.sha256(fh.read()).hexdigest()
            Ko = yy.shape[0] - 1 if Ko is None else Ko
        problem = _lorenz_length_problem(get_setting(args.setting), Ko, args.burn_in)
        if problem:
            return fail(problem)
        config = LorenzConfig(setting=args.setting, methods=tuple(methods), ensemble_sizes=args.ensemble_size,
                              seed=args.seed, truth=args.truth, truth_sha256=sha, Ko=args.ko, burn_in=args.burn_in)
    except ValueError as exc:
        return fail(exc)
    t0 = time.perf_counter()
    records, rc = _run_campaign_command("wasserstein-est lorenz", run_campaign, config, args, _workers(args),
                                        units_per_trial=len(config.methods) * len(config.ensemble_sizes), unit="run",
                                        renames=LORENZ_FLAGS)
    if records is None:
        return rc
    elapsed = time.perf_counter() - t0
    try:
        summary, problem = _write_results(write_outputs, records, config, args.out)
    except ValueError as exc:
        return fail(exc)
    if problem:
        return fail(problem)
    print(format_summary(summary))
    print(f"campaign time {elapsed:.1f} s; results in {args.out}: config.json, trials.jsonl, summary.json, {FIGURE}")
    return 0


def _add_campaign_options(parser: argparse.ArgumentParser, *, seed: int) -> None:
    """The options every campaign command shares (engine: :mod:`wasserstein_est.experiments.campaign`)."""
    parser.add_argument("--scheduler", default=None, help="address of an existing Dask scheduler, tcp://host:port")
    parser.add_argument("--seed", type=int, default=seed, help=f"campaign seed (default {seed})")
    parser.add_argument("--resume", action="store_true",
                        help="continue the campaign in --out: its valid trials are kept, the rest run (a rerun "
                        "with the same options does this by itself; a finished campaign then reprints its summary)")
    parser.add_argument("--force", action="store_true",
                        help="discard the campaign in --out (its config.json and trials) and start over")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="wasserstein-est",
        description="State estimation by Wasserstein distance minimization (Prabhat and Bhattacharya).",
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)

    cmp_ = sub.add_parser("compare", help="run the problem suite through every method and print a table")
    cmp_.add_argument("names", nargs="*", help="problem names (default: all)")
    cmp_.add_argument("--problems", default=None, metavar="DIR",
                      help="folder of problem JSON files (default: the suite installed with the package)")
    cmp_.add_argument("--solvers", default=None,
                      help="comma-separated cvxpy solvers (default: CLARABEL,SCS,OSQP,ECOS,CVXOPT,PIQP,PROXQP; "
                      "those not installed are skipped and listed under the table)")
    cmp_.add_argument("--ngsf-methods", default=None, help="comma-separated: ipopt,sqpmethod,slsqp (default: all)")
    cmp_.add_argument("--json", default=None, help="also write the rows as JSON to this file (times in seconds)")
    cmp_.add_argument("--csv", default=None, help="also write the rows as CSV to this file (times in seconds)")
    cmp_.add_argument("--robust-problems", default=None, metavar="DIR",
                      help="folder of robust (Wasserstein minimax MSE) instances, run through Frank-Wolfe and the "
                      "SDP-capable solvers among --solvers (default: the robust suite installed with the package; "
                      "Clarabel only up to d = 20)")
    cmp_.add_argument("--no-robust", action="store_true", help="skip the robust instances")
    cmp_.add_argument("--quiet", action="store_true", help="no progress bar")
    cmp_.set_defaults(func=_cmd_compare)

    d = argparse.Namespace(**DUFFING_DEFAULTS)
    duf = sub.add_parser(
        "duffing",
        help="the paper's Duffing experiment: GSF, nGSF, nGSF with trust region, particle filter, UKF",
        description="Reproduce the paper's Section IV example end to end and evaluate every filter against the "
        "truth. Writes config.json, trials.jsonl, metrics.csv, summary.json and PNG figures to --out. Rerunning "
        "the same command continues its campaign (a finished one reprints its summary, no trial is rerun); other "
        "options into a non-empty --out are refused, naming the options that differ.",
    )
    duf.add_argument("--out", default="results/duffing", help="results folder (default: results/duffing)")
    duf.add_argument("--steps", type=_positive_int, default=d.steps, help=f"measurement updates (default {d.steps}: 10 s)")
    duf.add_argument("--dt", type=float, default=d.dt, help=f"sample time in seconds (default {d.dt})")
    duf.add_argument("--x0", type=_parse_x0, default=d.x0, help="nominal initial state x1,x2 (default 0,0); "
                     "the prior is N(x0, I) and each trial's truth is drawn from it")
    duf.add_argument("--particles", type=_positive_int, default=d.particles,
                     help=f"cloud size of the mixture filters (default {d.particles})")
    duf.add_argument("--components", type=_positive_int, default=d.components,
                     help=f"mixture components (default {d.components})")
    duf.add_argument("--measure", choices=["full", "position", "range", "cubic"], default=d.measure,
                     help="full: y = x + v (default); position: y = x1 + v; range: y = sqrt(x1^2 + x2^2) + v; "
                     "cubic: y = x1^3 + v")
    duf.add_argument("--linearization", choices=["unscented", "first-order"], default=d.linearization,
                     help="per-component linearization of a nonlinear sensor for the mixture filters "
                     "(default unscented)")
    duf.add_argument("--em-init", choices=["belief", "kmeans"], default=d.em_init,
                     help="EM start of the mixture filters' Monte Carlo prediction: kmeans (default, scikit-learn's) "
                     "or belief (the moments of each belief component's propagated samples; faster, and it changes "
                     "nGSF's results, see docs/duffing.md)")
    duf.add_argument("--em-backend", choices=["numpy", "sklearn"], default=d.em_backend,
                     help="EM implementation of the mixture fits: numpy (default; scikit-learn's algorithm and start, "
                     "batched over the components) or sklearn (scikit-learn's GaussianMixture, the reference; equal "
                     "to round-off, slower)")
    duf.add_argument("--noise-var", type=float, default=d.noise_var,
                     help=f"measurement noise variance (default {d.noise_var})")
    duf.add_argument("--filters", type=_parse_filters, default=None,
                     help=f"comma-separated subset of {','.join(DUFFING_FILTERS)} (default: {','.join(d.filters)}, "
                     "and gsf_mix with --noise mixture)")
    duf.add_argument("--noise", choices=["gaussian", "mixture"], default=d.noise,
                     help="gaussian: v ~ N(0, noise_var I) (default); mixture: 90%% N(0, noise_var I) + "
                     "10%% N(0, 2 I) outliers")
    duf.add_argument("--rho", type=float, default=d.rho,
                     help=f"trust region of ngsf_tr: KL(lam || lam_GSF) <= rho (default {d.rho})")
    duf.add_argument("--pf-particles", type=_positive_int, default=d.pf_particles,
                     help=f"particles of the particle filter (default {d.pf_particles})")
    duf.add_argument("--reference-particles", type=int, default=d.reference_particles,
                     help="run a reference particle filter this large and report each filter's mixture-W2 "
                     "distance to it per step (default 0: off)")
    duf.add_argument("--trials", type=_positive_int, default=DEFAULT_TRIALS,
                     help=f"independent Monte Carlo trials (default {DEFAULT_TRIALS}: enough for the paired "
                     f"nGSF - GSF RMSE interval to exclude 0; the documented campaign (docs/duffing.md) is {README_TRIALS})")
    duf.add_argument("--workers", type=_positive_int, default=None,
                     help="local worker processes (default: the available cores, at most --trials)")
    _add_campaign_options(duf, seed=d.seed)
    duf.set_defaults(func=_cmd_duffing)

    rc = argparse.Namespace(**ROBUST_DEFAULTS)
    rob = sub.add_parser(
        "robust",
        help="the Wasserstein robust Kalman filter experiment (NeurIPS 2018, Fig. 4): KF, KL and Wasserstein filters",
        description="Reproduce Shafieezadeh-Abadeh et al.'s Kalman-filter experiment (small/large, fixed/time-varying "
        "perturbation of Sayed's system) on the campaign engine. Writes config.json, trials.jsonl, summary.json, "
        "curves.csv, README.md and fig_<setting>.png to --out. The default (6 trials, T = 1000, rho 0.15, the "
        "paper's 11-point c grid) takes about 8 s with 2 workers (measured: 7.7 s wall, 10 CPU-s, at load "
        "average 3.7 on a 2-core machine; 60 s at load 14); the paper's protocol, --trials 500 --rhos 0.1,0.11,...,0.2, about "
        "2 minutes (measured: 117 s wall, 150 CPU-s, with 2 workers at load average 4.5; 25 min at load 16) "
        "and a 0.68 GB trials.jsonl. Progress is shown per block of trials; rerunning a command continues its "
        "campaign in --out.",
    )
    rob.add_argument("--out", default="results/robust", help="results folder (default: results/robust)")
    rob.add_argument("--trials", type=int, default=6, help="independent Monte Carlo trials (default 6; the paper: 500)")
    rob.add_argument("--T", type=int, default=rc.T, help=f"time steps per trajectory (default {rc.T}, as the paper)")
    rob.add_argument("--rhos", type=_parse_floats("--rhos"), nargs="+", action=_JoinFloats, default=rc.rhos,
                     metavar="RHO", help="W2 radii of the Wasserstein filter, space- or comma-separated "
                     "(default 0.15; the paper's grid 0.1,0.11,...,0.2); the best is reported")
    rob.add_argument("--cs", type=_parse_floats("--cs"), nargs="+", action=_JoinFloats, default=rc.cs,
                     metavar="C", help="relative-entropy tolerances of the KL filter, space- or comma-separated "
                     "(default the paper's grid 1e-4,1.1e-4,...,2e-4); the best is reported")
    rob.add_argument("--settings", default=None,
                     help="comma-separated subset of small_fix,small_tv,large_fix,large_tv (default: all four)")
    rob.add_argument("--fw-tol", type=float, default=rc.fw_tol,
                     help=f"Frank-Wolfe relative duality gap per filter step (default {rc.fw_tol:g})")
    rob.add_argument("--workers", type=int, default=None,
                     help="local worker processes (default: the available cores, at most --trials)")
    _add_campaign_options(rob, seed=rc.seed)
    rob.set_defaults(func=_cmd_robust)

    lor = sub.add_parser(
        "lorenz",
        help="ensemble filters (EnKF, PF, ETPF, hybrid) on DAPPER's Lorenz-63/96 benchmarks",
        description="Run the ensemble filters on DAPPER's sakov2012 (Lorenz-63) or sakov2008 (Lorenz-96) setting on "
        "the campaign engine: one trial is one truth running every method at every ensemble size, scored by "
        "DAPPER's rmse.a and rmv.a and the energy score. Writes config.json, trials.jsonl, summary.json and "
        "rmse.png to --out. Default options per method and N: the table in "
        "wasserstein_est.experiments.lorenz.settings (tuned on held-out truths).",
    )
    lor.add_argument("--setting", choices=("sakov2012", "sakov2008"), default="sakov2012",
                     help="sakov2012: Lorenz-63, dt 0.01, obs every 25 steps, R = 2I (default); sakov2008: "
                     "Lorenz-96, 40 sites, F = 8, dt 0.05, R = I")
    lor.add_argument("--methods", default=None, help="comma-separated subset of enkf,pf,etpf,hybrid_etpf (default: "
                     "all; on sakov2008 enkf is the LETKF and etpf, hybrid_etpf are localized)")
    lor.add_argument("--ensemble-size", type=_parse_sizes, default=(20,), metavar="N[,N...]",
                     help="ensemble sizes, each method runs at each (default 20)")
    lor.add_argument("--truth", default=None, metavar="FILE",
                     help=".npz with xx (truth at every model step) and yy (observations at the analysis times) in "
                     "DAPPER's HMM.simulate layout; every trial runs on it (default: a simulated truth per trial)")
    lor.add_argument("--trials", type=_positive_int, default=1, help="trials: truths, or filter seeds on --truth "
                     "(default 1)")
    lor.add_argument("--ko", type=int, default=None, metavar="KO",
                     help="index of the last observation (DAPPER's Ko; KO + 1 analyses; default the setting's 1000)")
    lor.add_argument("--burn-in", type=float, default=None, metavar="T",
                     help="analyses at times <= T are not scored (default the setting's: 16 / 20)")
    lor.add_argument("--out", default="results/lorenz", help="results folder (default: results/lorenz)")
    lor.add_argument("--workers", type=_positive_int, default=None,
                     help="local worker processes (default: the available cores, at most --trials)")
    _add_campaign_options(lor, seed=2012)
    lor.set_defaults(func=_cmd_lorenz)
    parser.commands = dict(sub.choices)  # the subcommands' parsers, for their own error messages
    return parser


def _parse(argv) -> argparse.Namespace:
    """Parse; an unknown option is reported by its subcommand's parser (its usage), with the closest flag."""
    import difflib

    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    if extra:
        cmd = parser.commands[args.command]
        flags = [o for a in cmd._actions for o in a.option_strings if o.startswith("--")]
        hints = [m[0] for e in extra if e.startswith("-")
                 and (m := difflib.get_close_matches(e.split("=")[0], flags, n=1, cutoff=0.7))]
        cmd.error(f"unrecognized arguments: {' '.join(extra)}"
                  + (f" (did you mean {', '.join(dict.fromkeys(hints))}?)" if hints else ""))
    return args


def main(argv=None) -> int:
    """The command line; Ctrl-C anywhere in it (before a campaign starts, or while its summary and figures
    are written) is one line on stderr and exit status 130, never a traceback."""
    try:
        args = _parse(argv)
        return args.func(args)
    except KeyboardInterrupt:
        parsed = locals().get("args")
        prog = " ".join(["wasserstein-est", *([parsed.command] if getattr(parsed, "command", None) else [])])
        out = getattr(parsed, "out", None)
        kept = (f"; the finished trials are kept in {out} (rerun with --resume to write the summary and "
                "figures)") if out is not None else ""
        print(f"{prog}: interrupted{kept}", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
