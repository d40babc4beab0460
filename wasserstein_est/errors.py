"""Errors and warnings of the toolkit, in one place (importing this pulls no solver).

Every bad input raises :class:`ValueError` (or a subclass below) naming the
argument and what was wrong; a solver that fails raises
:class:`SolverFailedError` or, where a documented fallback exists, warns with a
``*FallbackWarning`` and records the status in the result.
"""

from ._validation import RepairWarning


class SolverFailedError(RuntimeError):
    """A convex solver did not return an optimal solution; ``.status`` holds its status."""

    def __init__(self, message: str, status: str):
        super().__init__(message, status)  # both in args, so the error pickles across processes
        self.status = status

    def __str__(self) -> str:
        return self.args[0]


class NGSFFallbackWarning(UserWarning):
    """The nGSF solver failed; the GSF posterior was returned instead (status recorded)."""


class W2MapFallbackWarning(UserWarning):
    """The joint W2-map fit (Ipopt) failed; the GSF-class fit was returned instead (status recorded)."""


class AngleWarning(UserWarning):
    """A sensor without ``angles`` saw an innovation that looks like an angle wrapping past +-pi."""


class WDRFallbackWarning(UserWarning):
    """Frank-Wolfe ended above its tolerance; the Wasserstein update solved the SDP instead (status recorded)."""


class ProblemFileError(ValueError):
    """A problem file is malformed; the message names the file and the field."""


__all__ = ["AngleWarning", "NGSFFallbackWarning", "ProblemFileError", "RepairWarning", "SolverFailedError",
           "W2MapFallbackWarning", "WDRFallbackWarning"]
