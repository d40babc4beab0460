r"""Distance-based localization: Gaspari-Cohn tapering between state sites and observations.

The taper is Gaspari and Cohn's (1999, eq. 4.10) compactly supported fifth-order
piecewise rational function of :math:`r = d / c`,

.. math::

    \rho(r) = \begin{cases}
      1 - \tfrac53 r^2 + \tfrac58 r^3 + \tfrac12 r^4 - \tfrac14 r^5, & 0 \le r \le 1, \\
      4 - 5r + \tfrac53 r^2 + \tfrac58 r^3 - \tfrac12 r^4 + \tfrac1{12} r^5 - \tfrac2{3r}, & 1 < r \le 2, \\
      0, & r > 2,
    \end{cases}

with the half-width :math:`c = 1.82 \times` ``radius`` (DAPPER's and Sakov's
convention, which makes :math:`\rho = 0.63 \approx e^{-1/2}` at :math:`d =` ``radius``).
Distances are Euclidean, periodic along the axes given in ``domain`` (Lorenz-96's
ring).
"""

from __future__ import annotations

import numpy as np

from ..._validation import check_array, freeze
from ...types.gaussian import Frozen

#: c = GC_SCALE * radius (DAPPER's ``dist2coeff``; sqrt(10/3) = 1.826 in Gaspari-Cohn's own scaling).
GC_SCALE = 1.82


def gaspari_cohn(distances, radius: float) -> np.ndarray:
    r"""The Gaspari-Cohn taper :math:`\rho(d / c)`, :math:`c = 1.82\,` ``radius`` (the module docstring).

    Parameters
    ----------
    distances : array-like
        Non-negative distances, any shape.
    radius : float
        The localization radius.

    Returns
    -------
    ndarray
        Taper in [0, 1] of the shape of ``distances``: 1 at 0, 0.63 (about
        :math:`e^{-1/2}`) at ``radius``, 0 beyond :math:`2c`.

    Examples
    --------
    >>> import wasserstein_est as we
    >>> we.gaspari_cohn([0.0, 4.0, 20.0], 4.0).round(3).tolist()
    [1.0, 0.634, 0.0]
    """
    d = np.asarray(distances, dtype=float)
    r = d / (GC_SCALE * radius)
    out = np.zeros_like(r)
    a = r <= 1
    ra = r[a]
    out[a] = 1 - 5 / 3 * ra**2 + 5 / 8 * ra**3 + 0.5 * ra**4 - 0.25 * ra**5
    b = (r > 1) & (r <= 2)
    rb = r[b]
    out[b] = 4 - 5 * rb + 5 / 3 * rb**2 + 5 / 8 * rb**3 - 0.5 * rb**4 + rb**5 / 12 - 2 / (3 * rb)
    return np.clip(out, 0.0, 1.0)


def pairwise_distances(A: np.ndarray, B: np.ndarray, domain=None) -> np.ndarray:
    """Euclidean distances (nA, nB) between points A (nA, k) and B (nB, k), periodic along ``domain``."""
    diff = np.abs(A[:, None, :] - B[None, :, :])
    if domain is not None:
        diff = np.minimum(diff, np.asarray(domain, dtype=float) - diff)
    return np.sqrt(np.sum(diff**2, axis=-1))


class Localization(Frozen):
    r"""Gaspari-Cohn localization between state sites and observation sites.

    Parameters
    ----------
    radius : float
        Localization radius (in the coordinates' units); the taper reaches
        zero at :math:`2 \times 1.82 \times` ``radius``.
    state_coords : array-like (n,) or (n, k)
        Position of each state variable.
    obs_coords : array-like (m,) or (m, k)
        Position of each observation.
    domain : sequence of k floats, optional
        Periodic lengths (e.g. ``(40,)`` for Lorenz-96's ring of 40 sites).

    Attributes
    ----------
    obs_taper : ndarray (n, m)
        :math:`\rho(d(\text{state } l, \text{obs } k))`.
    state_taper : ndarray (n, n)
        :math:`\rho(d(\text{state } l, \text{state } s))`, used to localize the
        transport cost of the localized ETPF.

    Raises
    ------
    ValueError
        On a radius that is not positive, coordinates of mismatched
        dimension, or a domain that is not one positive length per axis.

    Examples
    --------
    >>> import numpy as np, wasserstein_est as we
    >>> loc = we.Localization(4.0, np.arange(40), np.arange(40), domain=(40,))
    >>> round(float(loc.obs_taper[0, 4]), 3), float(loc.obs_taper[0, 20])
    (0.634, 0.0)
    """

    __slots__ = ("_radius", "_obs_taper", "_state_taper")

    def __init__(self, radius, state_coords, obs_coords, domain=None):
        r = float(check_array(radius, "radius", ndim=0))
        if not r > 0:
            raise ValueError(f"radius must be positive; got {r}")
        S = np.atleast_2d(check_array(state_coords, "state_coords").T).T
        O = np.atleast_2d(check_array(obs_coords, "obs_coords").T).T
        if S.ndim != 2 or O.ndim != 2 or S.shape[1] != O.shape[1]:
            raise ValueError(f"state_coords and obs_coords must be (n,) / (m,) or (n, k) / (m, k) with one k; "
                             f"got {np.shape(state_coords)} and {np.shape(obs_coords)}")
        dom = None
        if domain is not None:
            dom = check_array(domain, "domain", ndim=1)
            if dom.shape[0] != S.shape[1] or np.any(dom <= 0):
                raise ValueError(f"domain must hold {S.shape[1]} positive periodic lengths; got {domain!r}")
        object.__setattr__(self, "_radius", r)
        object.__setattr__(self, "_obs_taper", freeze(gaspari_cohn(pairwise_distances(S, O, dom), r)))
        object.__setattr__(self, "_state_taper", freeze(gaspari_cohn(pairwise_distances(S, S, dom), r)))

    @property
    def radius(self) -> float:
        """The localization radius."""
        return self._radius

    @property
    def obs_taper(self) -> np.ndarray:
        """Taper between each state variable and each observation, (n, m)."""
        return self._obs_taper

    @property
    def state_taper(self) -> np.ndarray:
        """Taper between state variables, (n, n)."""
        return self._state_taper

    def check(self, n: int, m: int) -> None:
        """Raise ValueError unless the localization is for n state variables and m observations."""
        if self._obs_taper.shape != (n, m):
            raise ValueError(f"localization is for {self._obs_taper.shape[0]} state variables and "
                             f"{self._obs_taper.shape[1]} observations; the problem has {n} and {m}")

    def __repr__(self) -> str:
        n, m = self._obs_taper.shape
        return f"Localization(radius={self._radius}, n={n}, m={m})"
