"""Measurement-update problem instances stored as JSON (the ``problems/`` suite).

The schema is documented in ``problems/README.md``.  :func:`load_problem`
validates a file completely and raises :class:`ProblemFileError` (a
``ValueError``) naming the file and the field on any defect: bytes that are
not UTF-8, invalid or too deeply nested JSON, duplicate keys, numbers outside
the float64 range, ``NaN``/``Infinity``, numbers written as strings or
booleans, names that are not plain identifiers.

The suite ships inside the installed package as ``wasserstein_est.problem_suite``
(the repository's top-level ``problems/`` folder, mapped as package data), so
:func:`load_suite` finds it from any working directory; :func:`~wasserstein_est.suite.problems.installed_suite`
says where it is.
"""

from __future__ import annotations

import json
import math
import re
import reprlib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

from .._validation import check_array
from ..types.gaussian import Gaussian, GaussianMixture
from ..errors import ProblemFileError
from ..models.measurement import LinearMeasurement
from ..objectives.costs import joint_second_moment

SCHEMA = "wasserstein_est.problem/1"
_REQUIRED = {"schema", "name", "description", "prior", "measurement", "y", "reference"}
_OPTIONAL = {"estimate_cov", "cross_moment", "tags"}
_PRIOR_KEYS = {"weights", "means", "covs"}
_MEAS_KEYS = {"C", "R"}
#: Nesting depth of each numeric field (a scalar where the constructors accept one is fine too).
_NDIM = {"prior.weights": 1, "prior.means": 2, "prior.covs": 3, "measurement.C": 2, "measurement.R": 2, "y": 1,
         "estimate_cov": 2, "cross_moment": 2}
#: Problem names are used on the command line and in tables.
NAME_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]*")
SUITE_PACKAGE = "wasserstein_est.problem_suite"
_SOURCE_SUITE = Path(__file__).resolve().parents[2] / "problems"
_repr = reprlib.Repr()
_repr.maxstring, _repr.maxother, _repr.maxlist, _repr.maxlevel = 60, 60, 4, 3


@dataclass(frozen=True)
class Problem:
    """One measurement-update instance (a problem file, :doc:`/problems`).

    Attributes
    ----------
    name : str
        Unique within a suite.
    description : str
    prior : GaussianMixture
        The prior (M = 1 for a Kalman instance).
    meas : LinearMeasurement
    y : ndarray (m,)
        The measurement.
    reference : str
        Where the reference value comes from.
    estimate_cov, cross_moment : ndarray (n, n) or None
        As in :func:`~wasserstein_est.joint_second_moment`.
    tags : tuple of str
    path : str or None
        The file it was read from.
    """

    name: str
    description: str
    prior: GaussianMixture  #: the prior (M = 1 for a Kalman instance)
    meas: LinearMeasurement
    y: np.ndarray
    reference: str  #: where the reference value comes from
    estimate_cov: np.ndarray | None = None
    cross_moment: np.ndarray | None = None
    tags: tuple[str, ...] = ()
    path: str | None = None

    @property
    def is_single_gaussian(self) -> bool:
        return self.prior.n_components == 1

    def prior_gaussian(self) -> Gaussian:
        """The prior as a Gaussian (M = 1 only)."""
        if not self.is_single_gaussian:
            raise ValueError(f"problem {self.name!r} has {self.prior.n_components} components, not one")
        return self.prior.component(0)

    @property
    def closed_form_applies(self) -> bool:
        """True unless a non-zero cross moment E[x^- e^-T] is given."""
        return self.cross_moment is None or not np.any(self.cross_moment)

    def to_json(self) -> dict:
        out = {
            "schema": SCHEMA,
            "name": self.name,
            "description": self.description,
            "prior": {
                "weights": self.prior.weights.tolist(),
                "means": self.prior.means.tolist(),
                "covs": self.prior.covs.tolist(),
            },
            "measurement": {"C": self.meas.C.tolist(), "R": self.meas.R.tolist()},
            "y": self.y.tolist(),
            "reference": self.reference,
        }
        if self.estimate_cov is not None:
            out["estimate_cov"] = np.asarray(self.estimate_cov).tolist()
        if self.cross_moment is not None:
            out["cross_moment"] = np.asarray(self.cross_moment).tolist()
        if self.tags:
            out["tags"] = list(self.tags)
        return out


def _fail(path: str, field: str, message: str):
    raise ProblemFileError(f"{path}: field '{field}': {message}")


def _object(value, path: str, field: str, required: set, optional: set = frozenset()) -> dict:
    if not isinstance(value, dict):
        _fail(path, field, f"must be a JSON object; got {type(value).__name__}")
    missing = sorted(required - value.keys())
    if missing:
        _fail(path, field, f"missing key(s) {', '.join(missing)}")
    unknown = sorted(value.keys() - required - optional)
    if unknown:
        _fail(path, field, f"unknown key(s) {', '.join(unknown)}")
    return value


def _check_numbers(value, path: str, field: str) -> None:
    """Refuse anything but (nested lists of) JSON numbers: no strings, booleans or nulls, no deeper nesting."""
    stack = [(value, "", 0)]
    while stack:
        v, label, depth = stack.pop()
        where = f"entry {label}" if label else "the value"
        if isinstance(v, list):
            if depth >= _NDIM[field]:
                _fail(path, field, f"nested deeper than {_NDIM[field]} level(s) at {where}")
            stack.extend(reversed([(e, f"{label}[{i}]", depth + 1) for i, e in enumerate(v)]))  # first entry first
        elif isinstance(v, bool) or not isinstance(v, (int, float)):
            got = "null" if v is None else f"{type(v).__name__} {_repr.repr(v)}"
            _fail(path, field, f"{where} must be a JSON number; got {got}")


def _build(path: str, field: str, fn, *args):
    try:
        return fn(*args)
    except ValueError as exc:
        _fail(path, field, str(exc))


def problem_from_dict(data, path: str = "<dict>") -> Problem:
    """Validate a parsed problem document and build the :class:`Problem`."""
    _object(data, path, "<top level>", _REQUIRED, _OPTIONAL)
    if data["schema"] != SCHEMA:
        _fail(path, "schema", f"must be {SCHEMA!r}; got {data['schema']!r}")
    for key in ("name", "description", "reference"):
        if not isinstance(data[key], str) or not data[key].strip():
            _fail(path, key, f"must be a non-empty string; got {_repr.repr(data[key])}")
    if not NAME_PATTERN.fullmatch(data["name"]):
        _fail(path, "name", "must be letters, digits, '_', '.' or '-' (it is used on the command line); "
              f"got {_repr.repr(data['name'])}")
    pr = _object(data["prior"], path, "prior", _PRIOR_KEYS)
    ms = _object(data["measurement"], path, "measurement", _MEAS_KEYS)
    for key in ("weights", "means", "covs"):
        _check_numbers(pr[key], path, f"prior.{key}")
    for key in ("C", "R"):
        _check_numbers(ms[key], path, f"measurement.{key}")
    for key in ("y", "estimate_cov", "cross_moment"):
        if data.get(key) is not None:
            _check_numbers(data[key], path, key)
    prior = None
    for key in ("weights", "means", "covs"):
        try:
            np.asarray(pr[key], dtype=float)
        except (TypeError, ValueError):
            _fail(path, f"prior.{key}", "must be a (nested) list of numbers of consistent shape")
    try:
        prior = GaussianMixture(pr["weights"], pr["means"], pr["covs"])
    except ValueError as exc:
        msg = str(exc)
        key = next((k for k in ("weights", "means", "covs") if msg.startswith(k)), "prior")
        _fail(path, f"prior.{key}" if key != "prior" else "prior", msg)
    meas = None
    try:
        meas = LinearMeasurement(ms["C"], ms["R"])
    except ValueError as exc:
        msg = str(exc)
        _fail(path, "measurement.R" if msg.startswith("R") else "measurement.C", msg)
    try:
        meas.check_state_dim(prior.dim)
    except ValueError as exc:
        _fail(path, "measurement.C", str(exc))
    y = _build(path, "y", meas.check_y, data["y"])
    extras = {}
    for key in ("estimate_cov", "cross_moment"):
        if data.get(key) is not None:
            if prior.n_components != 1:
                _fail(path, key, f"applies to single-Gaussian problems only; this prior has {prior.n_components} components")
            extras[key] = _build(path, key, lambda v, k=key: check_array(v, k, shape=(prior.dim, prior.dim)), data[key])
    if extras:
        field = "cross_moment" if "cross_moment" in extras else "estimate_cov"
        _build(
            path,
            field,
            lambda: joint_second_moment(
                prior.component(0), meas, estimate_cov=extras.get("estimate_cov"), cross_moment=extras.get("cross_moment")
            ),
        )
    tags = data.get("tags", [])
    if not isinstance(tags, list) or not all(isinstance(t, str) for t in tags):
        _fail(path, "tags", "must be a list of strings")
    return Problem(
        name=data["name"],
        description=data["description"],
        prior=prior,
        meas=meas,
        y=y,
        reference=data["reference"],
        estimate_cov=extras.get("estimate_cov"),
        cross_moment=extras.get("cross_moment"),
        tags=tuple(tags),
        path=path,
    )


class _ParseError(ValueError):
    """A defect found while decoding, before any field is known."""


def _no_duplicate_keys(pairs):
    out = {}
    for key, value in pairs:
        if key in out:
            raise _ParseError(f"duplicate key {_repr.repr(key)} in a JSON object (a file must say each field once)")
        out[key] = value
    return out


def _finite_number(text: str) -> float:
    # float() has no digit limit (int() stops at 4300 digits), and float64 is what every field becomes.
    value = float(text)
    if not math.isfinite(value):
        shown = text if len(text) <= 24 else f"{text[:12]}...({len(text)} characters)"
        raise _ParseError(f"number {shown} is outside the float64 range (|x| <= 1.8e308)")
    return value


def _no_constant(name: str):
    raise _ParseError(f"{name} is not a valid JSON number (write finite numbers only)")


def _decode(raw: bytes, p: str):
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ProblemFileError(f"{p}: not UTF-8 text (byte 0x{raw[exc.start]:02x} at offset {exc.start})") from None
    try:
        return json.loads(text, object_pairs_hook=_no_duplicate_keys, parse_int=_finite_number,
                          parse_float=_finite_number, parse_constant=_no_constant)
    except json.JSONDecodeError as exc:
        raise ProblemFileError(f"{p}: not valid JSON (line {exc.lineno}, column {exc.colno}: {exc.msg})") from None
    except _ParseError as exc:
        raise ProblemFileError(f"{p}: {exc}") from None
    except RecursionError:
        raise ProblemFileError(f"{p}: JSON nested too deeply (a problem file nests at most 5 levels)") from None


def load_problem(path) -> Problem:
    """Load and validate one problem file.

    Numbers are read as float64: an integer or float literal outside the
    float64 range, ``NaN`` or ``Infinity`` is refused rather than rounded to
    ``inf``.

    Parameters
    ----------
    path : path-like or importlib.resources.abc.Traversable

    Returns
    -------
    Problem

    Raises
    ------
    ProblemFileError
        If the file cannot be read, is not UTF-8, is not valid JSON (or nested
        too deeply, or repeats a key), or any field is malformed.
    """
    p = str(path)
    try:
        raw = (path if hasattr(path, "read_bytes") else Path(path)).read_bytes()
    except OSError as exc:
        raise ProblemFileError(f"{p}: cannot be read ({exc.strerror})") from None
    return problem_from_dict(_decode(raw, p), p)


def installed_suite():
    """The installed problem suite: the package data ``wasserstein_est.problem_suite``.

    In a clone with an editable install this is the repository's top-level
    ``problems/`` folder itself; after ``pip install .`` it is the copy inside
    the installed package; when the package is imported from a source
    checkout that is not installed, the checkout's ``problems/``.  It does not
    depend on the working directory.

    Returns
    -------
    importlib.resources.abc.Traversable
        The folder; ``str()`` of it is its location on disk.

    Raises
    ------
    ProblemFileError
        If the package data is missing (a broken installation).
    """
    try:
        return resources.files(SUITE_PACKAGE)
    except ModuleNotFoundError:
        pass
    # The package imported from a source checkout rather than from its installation (e.g. pytest run at
    # the root of a clone after a non-editable install): the suite is the checkout's top-level folder.
    if (_SOURCE_SUITE / "__init__.py").is_file():
        return _SOURCE_SUITE
    raise ProblemFileError(
        f"the installed problem suite ({SUITE_PACKAGE}) is missing: reinstall the package "
        "(pip install .) or pass --problems DIR"
    )


def load_suite(directory=None, names=None) -> list[Problem]:
    """Load every ``*.json`` problem in ``directory`` (default: the installed suite), sorted by file name.

    Parameters
    ----------
    directory : path-like, optional
        A folder of problem files; default :func:`~wasserstein_est.suite.problems.installed_suite`, whatever
        the working directory.
    names : sequence of str, optional
        Keep only these problems, in this order.

    Returns
    -------
    list of Problem
        Sorted by file name, or in the order of ``names``.

    Raises
    ------
    ProblemFileError
        If the folder is missing or holds no ``*.json`` file, a file is
        malformed, two files declare the same ``name``, or a requested name
        does not exist.

    Examples
    --------
    >>> import wasserstein_est as we
    >>> p = we.load_suite(names=["duffing_10_component"])[0]
    >>> p.prior.n_components, p.prior.dim, p.meas.dim_meas
    (10, 2, 2)
    """
    d = Path(directory) if directory is not None else installed_suite()
    if not d.is_dir():
        raise ProblemFileError(f"{d}: not a directory of problem files")
    files = sorted((f for f in d.iterdir() if f.name.endswith(".json") and f.is_file()), key=lambda f: f.name)
    if not files:
        raise ProblemFileError(f"{d}: no *.json problem files in this folder")
    problems = [load_problem(f) for f in files]
    seen = {}
    for prob in problems:
        if prob.name in seen:
            raise ProblemFileError(
                f"{prob.path}: field 'name': {prob.name!r} is already the name of {seen[prob.name]}; names must be unique"
            )
        seen[prob.name] = prob.path
    if names:
        by_name = {p.name: p for p in problems}
        unknown = [n for n in names if n not in by_name]
        if unknown:
            raise ProblemFileError(f"unknown problem name(s) {', '.join(unknown)}; known: {', '.join(sorted(by_name))}")
        problems = [by_name[n] for n in names]
    return problems
