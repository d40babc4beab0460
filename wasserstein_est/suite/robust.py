"""Robust-estimation instances stored as JSON (``problems/robust/``), each with a certified reference value.

Schema ``wasserstein_est.robust_problem/1`` (see ``problems/robust/README.md``): ``name``,
``description``, ``mu`` (d,), ``Sigma`` (d, d), ``n``, ``rho`` and ``reference`` with
``objective_lower <= f* <= objective_upper`` (the optimal worst-case MSE, bracketed by Frank-Wolfe's
duality-gap certificate) and ``method``.  :func:`load_robust_problem` validates a file completely and
raises :class:`~wasserstein_est.ProblemFileError` naming the file and the field.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import ProblemFileError
from ..updates.robust.frank_wolfe import check_wdr_inputs

SCHEMA = "wasserstein_est.robust_problem/1"
_KEYS = {"schema", "name", "description", "mu", "Sigma", "n", "rho", "reference", "tags"}
_REQUIRED = _KEYS - {"tags"}
_REF_KEYS = {"objective_lower", "objective_upper", "method"}
#: The robust instances in a source checkout (the repository's ``problems/robust/``).
DEFAULT_DIR = Path(__file__).resolve().parents[2] / "problems" / "robust"
#: Subfolder of the installed problem suite (:func:`wasserstein_est.suite.problems.installed_suite`) holding them.
SUBFOLDER = "robust"


def installed_robust_suite() -> Path:
    """The installed robust instances: the ``robust/`` subfolder of the installed problem suite.

    Shipped as package data of ``wasserstein_est.problem_suite`` (``pip install .`` copies it; an editable
    install reads ``problems/robust/`` itself), so it does not depend on the working directory.

    Parameters
    ----------
    (none)

    Returns
    -------
    pathlib.Path

    Raises
    ------
    ProblemFileError
        If the installed suite or its ``robust/`` folder is missing (a broken installation).
    """
    from .problems import installed_suite

    d = Path(str(installed_suite())) / SUBFOLDER
    if not d.is_dir():
        raise ProblemFileError(f"the installed robust problems ({d}) are missing: reinstall the package "
                               "(pip install .) or pass a directory")
    return d


@dataclass(frozen=True)
class RobustProblem:
    """One instance of the Wasserstein minimax MSE problem.

    Attributes
    ----------
    name, description : str
        The file's identifier and what the instance tests.
    mu : ndarray (d,)
        Nominal mean of the joint vector (x, y), x first.
    Sigma : ndarray (d, d)
        Nominal covariance of (x, y).
    n : int
        Dimension of x (the estimated part); y has d - n entries.
    rho : float
        Radius of the W2 ball around N(mu, Sigma).
    objective_lower, objective_upper : float
        Certified bracket of the optimal worst-case MSE (a feasible point's
        value, and that value plus the duality gap).
    method : str
        How the reference was certified.
    tags : tuple of str
    path : str or None
        File the instance was read from.
    """

    name: str  #: the file's identifier
    description: str  #: what the instance tests
    mu: np.ndarray  #: nominal mean of (x, y), (d,)
    Sigma: np.ndarray  #: nominal covariance of (x, y), (d, d)
    n: int  #: dimension of x
    rho: float  #: radius of the W2 ball
    objective_lower: float  #: certified lower bound on the optimum (a feasible point's value)
    objective_upper: float  #: certified upper bound (lower + duality gap)
    method: str  #: how the reference was certified
    tags: tuple = ()  #: free-form labels
    path: str | None = None  #: file the instance was read from


def load_robust_problem(path) -> RobustProblem:
    """Load and validate one ``problems/robust/*.json`` file.

    Parameters
    ----------
    path : path-like
        The JSON file.

    Returns
    -------
    RobustProblem

    Raises
    ------
    ProblemFileError
        On unreadable JSON, a key given twice, a wrong schema, missing or unknown keys, or invalid data
        (a name that is not a one-line string, tags that are not a list of strings, a radius or bound
        that is not a number: ``"0.1"`` and ``true`` are refused, not converted); the message names the
        file and the field.
    """
    p = Path(path)
    try:
        data = json.loads(p.read_text(), object_pairs_hook=_unique_keys)
    except _DuplicateKey as exc:
        raise ProblemFileError(f"{p}: field {exc.args[0]!r} appears twice") from None
    except (OSError, json.JSONDecodeError) as exc:
        raise ProblemFileError(f"{p}: cannot read JSON ({exc})") from None
    if not isinstance(data, dict):
        raise ProblemFileError(f"{p}: the top level must be an object")
    missing, unknown = _REQUIRED - data.keys(), data.keys() - _KEYS
    if missing:
        raise ProblemFileError(f"{p}: missing field(s) {', '.join(sorted(missing))}")
    if unknown:
        raise ProblemFileError(f"{p}: unknown field(s) {', '.join(sorted(unknown))}")
    if data["schema"] != SCHEMA:
        raise ProblemFileError(f"{p}: field 'schema' must be {SCHEMA!r}; got {data['schema']!r}")
    name = data["name"]
    if not isinstance(name, str) or not name.strip() or not name.isprintable() or name != name.strip():
        raise ProblemFileError(f"{p}: field 'name' must be a non-empty one-line string without surrounding "
                               f"spaces, e.g. 'd10_small_rho'; got {name!r}")
    if not isinstance(data["description"], str):
        raise ProblemFileError(f"{p}: field 'description' must be a string; got {data['description']!r}")
    tags = data.get("tags", [])
    if not isinstance(tags, list) or not all(isinstance(t, str) and t for t in tags):
        raise ProblemFileError(f"{p}: field 'tags' must be a list of non-empty strings, e.g. [\"large_rho\"]; "
                               f"got {tags!r}")
    try:
        mu, Sigma, n, rho = check_wdr_inputs(data["mu"], data["Sigma"], data["n"], data["rho"])
    except ValueError as exc:
        raise ProblemFileError(f"{p}: {exc}") from None
    ref = data["reference"]
    if not isinstance(ref, dict) or set(ref) != _REF_KEYS:
        raise ProblemFileError(f"{p}: field 'reference' must be an object with exactly "
                               f"{', '.join(sorted(_REF_KEYS))}; got {ref!r}")
    lo, hi = ref["objective_lower"], ref["objective_upper"]
    real = lambda v: isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v)  # noqa: E731
    if not (real(lo) and real(hi)) or not 0 < lo <= hi:
        raise ProblemFileError(f"{p}: field 'reference': need numbers 0 < objective_lower <= objective_upper; "
                               f"got {lo!r}, {hi!r}")
    if not isinstance(ref["method"], str) or not ref["method"]:
        raise ProblemFileError(f"{p}: field 'reference.method' must be a non-empty string; got {ref['method']!r}")
    return RobustProblem(name, data["description"], mu, Sigma, n, rho, float(lo), float(hi), ref["method"],
                         tuple(tags), str(p))


class _DuplicateKey(Exception):
    pass


def _unique_keys(pairs):
    seen = {}
    for k, v in pairs:
        if k in seen:
            raise _DuplicateKey(k)
        seen[k] = v
    return seen


def load_robust_suite(directory=None) -> list[RobustProblem]:
    """Every ``*.json`` in ``directory`` (default: the installed robust instances), sorted by name.

    Parameters
    ----------
    directory : path-like, optional
        A folder of robust problem files; default :func:`installed_robust_suite`, whatever the
        working directory.

    Returns
    -------
    list of RobustProblem

    Raises
    ------
    ProblemFileError
        If the folder is missing, a file is malformed (see :func:`load_robust_problem`), or two files
        share a name.
    """
    d = Path(directory) if directory is not None else installed_robust_suite()
    if not d.is_dir():
        raise ProblemFileError(f"{d}: not a directory")
    probs = [load_robust_problem(f) for f in sorted(d.glob("*.json"))]
    seen: dict = {}
    for q in probs:
        if q.name in seen:
            raise ProblemFileError(f"{q.path}: name {q.name!r} is also the name of {seen[q.name]}; names must be "
                                   "unique (they select problems on the command line)")
        seen[q.name] = q.path
    return sorted(probs, key=lambda q: q.name)
