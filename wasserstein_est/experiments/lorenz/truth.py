r"""Truth and observations in DAPPER's layout (``HiddenMarkovModel.simulate``), and the ``--truth`` file.

``xx`` (K + 1, n) holds the truth at every model step :math:`k = 0, \dots, K`
(:math:`x_0 \sim \mathcal N(x_0, \sigma_0^2 I)`, then one RK4 step of ``dt`` each, no model
noise), and ``yy`` (Ko + 1, n) the observations :math:`y_{ko} = x_{dko (ko + 1)} + v_{ko}`,
:math:`v \sim \mathcal N(0, R)`.  A ``.npz`` file with arrays ``xx`` and ``yy`` in this
layout (e.g. ``np.savez(f, xx=xx, yy=np.stack(yy))`` after DAPPER's ``xx, yy = HMM.simulate()``)
is read by :func:`load_truth`, which checks shapes, finiteness and that ``xx`` follows
the setting's model.
"""

from __future__ import annotations

import numpy as np

from ...models.lorenz import rk4_step
from .settings import Setting

#: Largest relative one-step mismatch between xx[k + 1] and the model's RK4 step from xx[k]
#: accepted in a truth file (DAPPER's and our RK4 agree to the bit; this leaves room for
#: another integrator's round-off, not for another dt or model).
MODEL_TOL = 1e-6


def simulate_truth(setting: Setting, rng) -> tuple[np.ndarray, np.ndarray]:
    """Truth ``xx`` (K + 1, n) and observations ``yy`` (Ko + 1, n) of ``setting`` (module docstring).

    Parameters
    ----------
    setting : Setting
    rng : numpy.random.Generator
        Draws the initial state (first) and then the observation noise.
    """
    n = setting.n
    xx = trajectory(setting, np.asarray(setting.x0) + np.sqrt(setting.x0_var) * rng.standard_normal(n))
    yy = xx[observation_steps(setting)] + np.sqrt(setting.obs_var) * rng.standard_normal((setting.Ko + 1, n))
    return xx, yy


def trajectory(setting: Setting, x0) -> np.ndarray:
    """The truth (K + 1, n) from ``x0`` (n,): one RK4 step per model step, no model noise.

    Step k has length ``t_k - t_{k-1}`` with ``t_k = k * dt`` in floating point, as
    DAPPER's ``Chronology.ticker`` hands it out (it differs from ``dt`` by an ulp at
    some steps), so that the trajectory is DAPPER's ``HMM.simulate`` truth to the bit.
    """
    xx = np.empty((setting.K + 1, setting.n))
    xx[0] = x0
    f = setting.tendency()
    tt = np.arange(setting.K + 1) * setting.dt
    steps = tt[1:] - tt[:-1]
    x = xx[0]
    for k in range(1, setting.K + 1):
        x = rk4_step(f, x, steps[k - 1])
        xx[k] = x
    return xx


def observation_steps(setting: Setting) -> np.ndarray:
    """Model steps of the observations, ``dko * (ko + 1)`` for ko = 0..Ko (DAPPER's ``kko``)."""
    return np.arange(setting.dko, setting.K + 1, setting.dko)


def check_truth(setting: Setting, xx, yy, source: str = "the truth") -> tuple[np.ndarray, np.ndarray]:
    """Validate ``xx``, ``yy`` for ``setting``; return them as float arrays.

    Raises
    ------
    ValueError
        Naming ``source`` and the array: not numeric, wrong shape (``xx`` must be
        (dko (Ko + 1) + 1, n) for ``yy`` of (Ko + 1, n)), not finite, or ``xx``
        not a trajectory of the setting's model (another dt, model or forcing).
    """
    arrays = {}
    for name, a in (("xx", xx), ("yy", yy)):
        a = np.asarray(a)
        if a.dtype == object:
            try:
                a = np.stack([np.asarray(r, dtype=float) for r in a])
            except (ValueError, TypeError):
                raise ValueError(f"{source}: {name} must be a numeric array; got an object array that does not "
                                 "stack into one") from None
        if not np.issubdtype(a.dtype, np.number) or np.iscomplexobj(a):
            raise ValueError(f"{source}: {name} must be a real numeric array; got dtype {a.dtype}")
        arrays[name] = a.astype(float)
    xx, yy = arrays["xx"], arrays["yy"]
    n = setting.n
    if yy.ndim != 2 or yy.shape[1] != n or yy.shape[0] < 1:
        raise ValueError(f"{source}: yy must have shape (Ko + 1, {n}) (observations at the analysis times of "
                         f"{setting.name}); got {yy.shape}")
    K = setting.dko * yy.shape[0]
    if xx.shape != (K + 1, n):
        raise ValueError(f"{source}: xx must have shape ({K + 1}, {n}) for yy of {yy.shape} (the truth at every "
                         f"model step, {setting.dko} steps per observation, as DAPPER's HMM.simulate); "
                         f"got {xx.shape}")
    for name, a in (("xx", xx), ("yy", yy)):
        if not np.all(np.isfinite(a)):
            bad = np.argwhere(~np.isfinite(a))[0]
            raise ValueError(f"{source}: {name} must be finite; {name}[{bad[0]}, {bad[1]}] = {a[tuple(bad)]}")
    step = rk4_step(setting.tendency(), xx[:-1], setting.dt)  # the ulp of DAPPER's ticker is far below MODEL_TOL
    err = np.abs(step - xx[1:]) / (1.0 + np.abs(xx[1:]))
    if err.max() > MODEL_TOL:
        k = int(np.unravel_index(np.argmax(err), err.shape)[0])
        raise ValueError(f"{source}: xx is not a trajectory of {setting.name} ({setting.model}, dt = {setting.dt}): "
                         f"one RK4 step from xx[{k}] misses xx[{k + 1}] by {err.max():.3g} (relative)")
    return xx, yy


def load_truth(path, setting: Setting) -> tuple[np.ndarray, np.ndarray]:
    """Read and validate a truth file (module docstring); return ``xx``, ``yy``.

    Raises
    ------
    ValueError
        If the file cannot be read as .npz, lacks ``xx`` or ``yy``, or fails
        :func:`check_truth`.
    """
    try:
        with np.load(path, allow_pickle=False) as data:
            missing = [k for k in ("xx", "yy") if k not in data.files]
            if missing:
                raise ValueError(f"truth file {path}: no {' and no '.join(missing)} array (it holds "
                                 f"{', '.join(data.files) or 'nothing'}); save it as np.savez(FILE, xx=xx, yy=yy)")
            xx, yy = data["xx"], data["yy"]
    except FileNotFoundError:
        raise ValueError(f"truth file {path} does not exist") from None
    except ValueError as exc:
        if "Object arrays" in str(exc):
            raise ValueError(f"truth file {path}: xx or yy is an object array (DAPPER's yy); save it as a float array: "
                             "np.savez(FILE, xx=xx, yy=np.stack(yy))") from None
        if str(exc).startswith("truth file"):
            raise
        raise ValueError(f"truth file {path} is not a readable .npz file ({exc})") from None
    except (OSError, EOFError) as exc:
        raise ValueError(f"truth file {path} is not a readable .npz file ({exc})") from None
    return check_truth(setting, xx, yy, source=f"truth file {path}")
