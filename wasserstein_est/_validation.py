"""Input validators, in the manner of ``sklearn.utils.validation``.

Every validator raises :class:`ValueError` whose message names the argument,
says what was expected and what arrived.  Nothing here repairs its input
silently: repairs (symmetrizing, renormalizing) are opt-in keyword options of
the public constructors, and they warn with :class:`RepairWarning` when they
change anything beyond round-off.

Tolerances
----------
SYMMETRY_RTOL
    ``max |P - P^T| <= SYMMETRY_RTOL * max |P|``.  1e-9 admits the round-off of
    covariance formulas evaluated in float64 on matrices with condition number
    up to ~1e8, and rejects any matrix that is asymmetric by intent.
PSD_RTOL
    smallest eigenvalue ``>= -PSD_RTOL * largest |eigenvalue|``.  ``eigvalsh``
    returns eigenvalues with absolute error ~ ``eps * ||P||``, so 1e-10 keeps
    exactly singular (rank-deficient) covariances and rejects indefinite ones.
WEIGHT_ATOL
    ``|sum(weights) - 1| <= WEIGHT_ATOL``, the tolerance scikit-learn's
    ``GaussianMixture`` uses for its ``weights_init``.
"""

from __future__ import annotations

import numpy as np

SYMMETRY_RTOL = 1e-9
PSD_RTOL = 1e-10
WEIGHT_ATOL = 1e-8


class RepairWarning(UserWarning):
    """An opt-in repair (symmetrize, renormalize) changed its input."""


def _caller_stacklevel() -> int:
    """``stacklevel`` for :func:`warnings.warn` that points at the first frame outside this package.

    A repair warning then names the user's line, however deep inside the
    package the check ran (constructor -> coercion -> check).
    """
    import os
    import sys

    package = os.path.dirname(os.path.abspath(__file__))
    frame, level = sys._getframe(1), 1  # the function calling warnings.warn
    while frame is not None and os.path.abspath(frame.f_code.co_filename).startswith(package + os.sep):
        frame, level = frame.f_back, level + 1
    return level


def _index_label(name: str, index: tuple[int, ...]) -> str:
    if not index:
        return name
    return f"{name}[{', '.join(str(i) for i in index)}]"


def _as_float_array(a, name: str) -> np.ndarray:
    """``a`` as a new float64 array; complex, boolean, string and object input is refused.

    NumPy would truncate complex numbers to their real part (with only a
    ``ComplexWarning``) and read ``True`` as 1, so those dtypes are errors here;
    a Python integer beyond float64's range (``10**400``) is an error naming
    the argument instead of a raw ``OverflowError``.
    """
    try:
        raw = np.asarray(a)
    except (TypeError, ValueError, OverflowError) as exc:
        raise ValueError(f"{name} must be a numeric array; got {type(a).__name__} ({exc})") from None
    kind = raw.dtype.kind
    if kind == "O":  # Python ints too large for int64, Fractions, Decimals, or mixed junk
        flat = raw.ravel().tolist() if raw.ndim else [raw.item()]
        for v in flat:
            if v is None:
                raise ValueError(f"{name} must hold real numbers; got None inside the array (NumPy would read it "
                                 "as NaN)")
            if isinstance(v, (bool, np.bool_)) or isinstance(v, (complex, np.complexfloating)) or isinstance(v, (str, bytes)):
                raise ValueError(f"{name} must hold real numbers; got an element {v!r} of type {type(v).__name__}")
        try:
            return np.array(raw, dtype=float)
        except OverflowError:
            raise ValueError(
                f"{name} has an entry too large for float64 (|x| > {np.finfo(float).max:.3g})"
            ) from None
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{name} must be a numeric array; got {type(a).__name__} ({exc})") from None
    if kind == "c":
        raise ValueError(f"{name} must be real; got a complex array (dtype {raw.dtype}); pass its .real if meant")
    if kind == "b":
        raise ValueError(f"{name} must be numeric; got a boolean array")
    if kind in "USV" or kind not in "iuf":
        raise ValueError(f"{name} must be a numeric array; got dtype {raw.dtype}")
    return np.array(raw, dtype=float)


def as_real_array(a, name: str) -> np.ndarray:
    """``a`` as a new float64 array, NaN and inf allowed; complex, boolean, string, None and object input refused."""
    return _as_float_array(a, name)


def check_array(a, name: str, *, ndim: int | None = None, shape=None) -> np.ndarray:
    """Return ``a`` as a float64 array after checking rank, shape and finiteness.

    Parameters
    ----------
    a : array-like
    name : str
        The argument's name, used in error messages.
    ndim : int, optional
        Required number of dimensions.
    shape : tuple of (int or None), optional
        Required shape; ``None`` entries match any length.
    """
    arr = _as_float_array(a, name)
    if arr.ndim >= 1 and arr.size == 0:
        raise ValueError(f"{name} must not be empty (at least one entry per axis); got shape {arr.shape}")
    if ndim is not None and arr.ndim != ndim:
        raise ValueError(f"{name} must be {ndim}-dimensional; got shape {arr.shape}")
    if shape is not None:
        if arr.ndim != len(shape) or any(s is not None and s != t for s, t in zip(shape, arr.shape)):
            expected = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
            raise ValueError(f"{name} must have shape {expected}; got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr))[0]
        raise ValueError(
            f"{name} must be finite; {_index_label(name, tuple(int(i) for i in bad))} is {arr[tuple(bad)]}"
        )
    return arr


def check_covariance(cov, name: str, *, dim: int | None = None, symmetrize: bool = False) -> np.ndarray:
    """Validate one covariance ``(n, n)`` or a stack ``(..., n, n)``.

    Checks finiteness, squareness, symmetry (:data:`SYMMETRY_RTOL`) and
    positive semi-definiteness (:data:`PSD_RTOL`).  With ``symmetrize=True``
    the symmetric part ``(P + P^T) / 2`` is taken first, with a
    :class:`RepairWarning` if that changed more than round-off.
    """
    arr = check_array(cov, name)
    if arr.ndim < 2 or arr.shape[-1] != arr.shape[-2]:
        raise ValueError(f"{name} must be square (..., n, n); got shape {arr.shape}")
    if dim is not None and arr.shape[-1] != dim:
        raise ValueError(f"{name} must be {dim} x {dim} to match the state dimension; got shape {arr.shape}")
    scale = np.max(np.abs(arr), axis=(-2, -1))
    asym = np.max(np.abs(arr - np.swapaxes(arr, -1, -2)), axis=(-2, -1))
    bad_sym = asym > SYMMETRY_RTOL * scale
    if symmetrize:
        if np.any(bad_sym):
            import warnings

            warnings.warn(
                f"{name}: symmetrized a covariance that was asymmetric by up to {np.max(asym):.3g}",
                RepairWarning,
                stacklevel=_caller_stacklevel(),
            )
        arr = 0.5 * (arr + np.swapaxes(arr, -1, -2))
    elif np.any(bad_sym):
        idx = tuple(int(i) for i in np.argwhere(np.atleast_1d(bad_sym))[0]) if arr.ndim > 2 else ()
        a = asym[idx] if idx else asym
        s = scale[idx] if idx else scale
        raise ValueError(
            f"{_index_label(name, idx)} must be symmetric; max |P - P^T| = {float(a):.3g} "
            f"(relative {float(a) / float(s):.3g} > {SYMMETRY_RTOL:g}); pass symmetrize=True to repair"
        )
    eig = np.linalg.eigvalsh(arr)
    emin = eig[..., 0]
    emax = np.max(np.abs(eig), axis=-1)
    bad_psd = emin < -PSD_RTOL * emax
    if np.any(bad_psd):
        idx = tuple(int(i) for i in np.argwhere(np.atleast_1d(bad_psd))[0]) if arr.ndim > 2 else ()
        e = emin[idx] if idx else emin
        raise ValueError(
            f"{_index_label(name, idx)} must be symmetric positive semi-definite; "
            f"smallest eigenvalue {float(e):.3g}"
        )
    return arr


def check_weights(weights, name: str, *, size: int | None = None, renormalize: bool = False) -> np.ndarray:
    """Validate mixture weights: 1-D, finite, non-negative, summing to one.

    The sum must be within :data:`WEIGHT_ATOL` of one unless
    ``renormalize=True``, which divides by the sum (with a
    :class:`RepairWarning` if the sum was off by more than the tolerance).
    """
    w = check_array(weights, name, ndim=1)
    if size is not None and w.shape[0] != size:
        raise ValueError(f"{name} must have {size} entries (one per component); got {w.shape[0]}")
    if w.shape[0] == 0:
        raise ValueError(f"{name} must have at least one entry; got none")
    if np.any(w < 0):
        i = int(np.argmax(w < 0))
        raise ValueError(f"{name} must be non-negative; {name}[{i}] = {w[i]:.6g}")
    top = float(np.max(w))
    # the sum of weights near float64's maximum overflows: sum the weights divided by the largest
    total = top * float(np.sum(w / top)) if top > 0 else 0.0
    if renormalize:
        if top <= 0:
            raise ValueError(f"{name} cannot be renormalized: they sum to {total:.6g}")
        if abs(total - 1.0) > WEIGHT_ATOL:
            import warnings

            warnings.warn(f"{name}: renormalized weights that summed to {total:.12g}", RepairWarning,
                          stacklevel=_caller_stacklevel())
        scaled = w / top
        return scaled / np.sum(scaled)
    if abs(total - 1.0) > WEIGHT_ATOL:
        raise ValueError(
            f"{name} must sum to one (within {WEIGHT_ATOL:g}); they sum to {total:.12g}; "
            "pass renormalize=True to repair"
        )
    return w


def check_measurement(y, dim: int, name: str = "y") -> np.ndarray:
    """Validate a measurement vector of length ``dim``; see :func:`as_vector` for the accepted forms."""
    return as_vector(y, name, dim=dim, match="the measurement model")


# --- Inputs the way people write them ----------------------------------------------------------
# One place for every shape coercion: the constructors and the updates call these, so each
# accepted form gives exactly the canonical array (the same float64 values, reshaped), and
# every rejected form gets a message that says the fix.


def as_vector(a, name: str, *, dim: int | None = None, match: str = "") -> np.ndarray:
    """Return a vector (n,) from the forms FilterPy users write.

    Accepted: ``(n,)``; a column ``(n, 1)``; a scalar when ``n = 1``
    (``dim == 1``, or ``dim`` unknown).  Rejected, with the fix in the
    message: a row ``(1, n)`` with ``n > 1``, anything of higher rank, and a
    length that differs from ``dim``.
    """
    arr = check_array(a, name)
    if arr.ndim == 0 and dim in (None, 1):
        arr = arr.reshape(1)
    elif arr.ndim == 2 and arr.shape[1] == 1:
        arr = arr[:, 0]
    if arr.ndim != 1:
        n = "n" if dim is None else str(dim)
        if arr.ndim == 0:
            fix = f"; a scalar is accepted only when the length is 1 (here {n})"
        elif arr.ndim == 2 and arr.shape[0] == 1:
            fix = "; pass a row as its transpose or ravel()"
        else:
            fix = ""
        raise ValueError(f"{name} must be a vector of shape ({n},) or a column ({n}, 1); got shape {arr.shape}{fix}")
    if dim is not None and arr.shape[0] != dim:
        target = f" to match {match}" if match else ""
        raise ValueError(f"{name} must have shape ({dim},){target}; got {np.shape(a)}")
    return arr


def as_square(a, name: str, *, dim: int | None = None, match: str = "", kind: str = "variable",
              symmetrize: bool = False) -> np.ndarray:
    """Return a covariance (k, k) from the forms people write, checked by :func:`check_covariance`.

    Accepted: ``(k, k)``; a scalar or a one-entry array (``0.1``, ``[0.1]``,
    ``[[0.1]]``) when ``k = 1`` (``dim == 1``, or ``dim`` unknown).  A scalar
    for ``k > 1`` or a 1-D array of length ``k > 1`` is rejected (it could
    mean an isotropic or a diagonal matrix): the message says to pass
    ``s * np.eye(k)`` or ``np.diag(d)``.  In the messages ``match`` says
    where ``dim`` comes from ("C's rows") and ``kind`` what it counts
    ("sensor", "state").
    """
    arr = check_array(a, name)
    thing = kind
    if arr.ndim <= 1 and arr.size == 1 and dim in (None, 1):
        arr = arr.reshape(1, 1)
    elif arr.ndim == 0:
        raise ValueError(
            f"{name} must be a {dim} x {dim} matrix; a scalar is accepted only for a 1-D {thing}; "
            f"pass {float(arr):g} * np.eye({dim}) for an isotropic covariance"
        )
    elif arr.ndim == 1:
        k = arr.shape[0] if dim is None else dim
        raise ValueError(
            f"{name} must be a {k} x {k} matrix; got a 1-D array of shape {arr.shape}; "
            f"pass np.diag({name}) for independent components"
        )
    P = check_covariance(arr, name, symmetrize=symmetrize)
    if dim is not None and P.shape != (dim, dim):
        if dim == 1:
            fix = f"; pass {name} as [[r]] or a scalar r for a 1-D {thing}"
        elif P.shape == (1, 1):
            fix = f"; pass a {dim} x {dim} matrix (e.g. r * np.eye({dim}))"
        else:
            fix = ""
        target = f" to match {match}" if match else f" for a {dim}-D {thing}"
        raise ValueError(f"{name} must have shape ({dim}, {dim}){target}; got {P.shape}{fix}")
    return P


def as_measurement_matrix(C, m: int, name: str = "C") -> np.ndarray:
    """Return ``C`` (m, n): a 2-D array, or a 1-D row ``[c_1, ..., c_n]`` (a scalar if n = 1) when ``m = 1``.

    ``m`` comes from ``R`` (its size), so a 1-D ``C`` is never guessed: with
    ``m > 1`` it is rejected, naming the two shapes it could have meant.
    """
    arr = check_array(C, name)
    if arr.ndim <= 1 and m == 1:
        return arr.reshape(1, -1)
    if arr.ndim == 1:
        k = arr.shape[0]
        raise ValueError(
            f"{name} must be 2-dimensional (m, n); a 1-D {name} is accepted only for a 1-D sensor (R of size 1), "
            f"but R is {m} x {m}; pass {name} as a column of shape ({k}, 1) for a 1-D state, "
            f"or as an (m, n) matrix"
        )
    if arr.ndim != 2:
        raise ValueError(f"{name} must be 2-dimensional (m, n); got shape {arr.shape}")
    return arr


def as_means(means, name: str = "means") -> np.ndarray:
    """Return mixture means (M, n): ``(M, n)``, or columns stacked as ``(M, n, 1)``.

    A 1-D array is rejected (M components of a 1-D state, or one component
    of dimension M?): the message says to pass ``means[:, None]`` or ``means[None]``.
    """
    arr = check_array(means, name)
    if arr.ndim == 3 and arr.shape[2] == 1:
        return arr[:, :, 0]
    if arr.ndim == 1:
        raise ValueError(
            f"{name} must be 2-dimensional (M, n); got shape {arr.shape}; pass {name}[:, None] for "
            f"{arr.shape[0]} components of a 1-D state, or {name}[None] for one component"
        )
    if arr.ndim != 2:
        raise ValueError(f"{name} must be 2-dimensional (M, n) or stacked columns (M, n, 1); got shape {arr.shape}")
    return arr


def as_measurement_batch(Y, dim: int, name: str = "Y") -> np.ndarray:
    """Return a batch of measurements (T, m) from ``(T, m)``, columns ``(T, m, 1)``, or ``(T,)`` when ``m = 1``."""
    arr = check_array(Y, name)
    if arr.ndim == 1 and dim == 1:
        arr = arr[:, None]
    elif arr.ndim == 3 and arr.shape[2] == 1:
        arr = arr[:, :, 0]
    if arr.ndim != 2 or arr.shape[1] != dim:
        fix = (f"; for one measurement pass {name}[None] (or use the single update)" if arr.ndim == 1 else "")
        raise ValueError(f"{name} must have shape (*, {dim}) (one measurement per row); got {arr.shape}{fix}")
    return arr


def check_rng(rng) -> np.random.Generator:
    """Turn ``None``, an int seed or a Generator into a ``numpy.random.Generator``."""
    if isinstance(rng, np.random.Generator):
        return rng
    if rng is None or isinstance(rng, (int, np.integer)):
        return np.random.default_rng(rng)
    raise ValueError(f"rng must be None, an int seed or a numpy.random.Generator; got {type(rng).__name__}")


def freeze(a: np.ndarray) -> np.ndarray:
    """Mark an array read-only (the types built on it are immutable)."""
    a.setflags(write=False)
    return a


def callback_output(value, name: str, size: int | None = None, shape: tuple | None = None) -> np.ndarray:
    """What a user callback returned, as a new float64 array (a copy: callbacks may reuse one buffer).

    ``name`` names the callback as the user wrote it (``"f"``, ``"g"``,
    ``"jacobian"``, ``"residual(a, b)"``); ``size`` is the number of values
    expected (returned flat, from any shape holding them), ``shape`` an exact
    shape to reshape to; with neither the array keeps its shape.

    Raises
    ------
    ValueError
        If the value is not real numbers (complex, strings, None, objects),
        or holds the wrong number of values; the message names the callback.
    """
    try:
        raw = np.array(value)  # a copy, never a view of the callback's buffer
    except (TypeError, ValueError, OverflowError) as exc:
        raise ValueError(f"{name} must return real numbers; it returned {type(value).__name__} ({exc})") from None
    kind = raw.dtype.kind
    if kind == "c":
        raise ValueError(f"{name} must return real numbers; it returned complex values (dtype {raw.dtype}); "
                         "return the real part if that is meant")
    if kind not in "biuf":
        try:
            raw = _as_float_array(raw, name)
        except ValueError as exc:
            raise ValueError(f"{name} must return real numbers; it returned {type(value).__name__} of dtype "
                             f"{raw.dtype} ({exc})") from None
    out = np.array(raw, dtype=float)
    want = int(np.prod(shape)) if shape is not None else size
    if want is not None and out.size != want:
        form = f"shape {tuple(shape)}" if shape is not None else f"{want} value{'s' if want != 1 else ''}"
        raise ValueError(f"{name} must return {form}; it returned {out.size} value{'s' if out.size != 1 else ''} "
                         f"(shape {out.shape})")
    if shape is not None:
        return out.reshape(shape)
    return out.ravel() if size is not None else out
