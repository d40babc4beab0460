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
        On unreadable JSON, a wrong schema, missing or unknown keys, or invalid data (the message names
        the file and the field).
    """
    p = Path(path)
    try:
        data = json.loads(p.read_text())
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
    try:
        mu, Sigma, n, rho = check_wdr_inputs(data["mu"], data["Sigma"], data["n"], data["rho"])
    except ValueError as exc:
        raise ProblemFileError(f"{p}: {exc}") from None
    ref = data["reference"]
    if not isinstance(ref, dict) or set(ref) != _REF_KEYS:
        raise ProblemFileError(f"{p}: field 'reference' must have exactly {', '.join(sorted(_REF_KEYS))}")
    lo, hi = ref["objective_lower"], ref["objective_upper"]
    if not all(isinstance(v, (int, float)) and np.isfinite(v) for v in (lo, hi)) or not 0 < lo <= hi:
        raise ProblemFileError(f"{p}: field 'reference': need 0 < objective_lower <= objective_upper; got {lo!r}, {hi!r}")
    return RobustProblem(str(data["name"]), str(data["description"]), mu, Sigma, n, rho, float(lo), float(hi),
                         str(ref["method"]), tuple(data.get("tags", ())), str(p))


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
        If the folder is missing, or a file is malformed (see :func:`load_robust_problem`).
    """
    d = Path(directory) if directory is not None else installed_robust_suite()
    if not d.is_dir():
        raise ProblemFileError(f"{d}: not a directory")
    return sorted((load_robust_problem(f) for f in sorted(d.glob("*.json"))), key=lambda q: q.name)
