"""The package's exceptions: one base, specific subclasses, messages that quote the input.

Every error a user can cause derives from :class:`RelaynavError`; the CLI prints these
without a traceback and exits non-zero. Errors about bad input values also derive from
``ValueError`` so that plain Python callers can catch them the usual way.
"""

from __future__ import annotations


class RelaynavError(Exception):
    """Base of every error relaynav raises on purpose."""


class InputError(RelaynavError, ValueError):
    """An argument has the wrong shape, type or value (the message names it)."""


class DegenerateGeometryError(InputError):
    """The data do not determine the geometry (too few, collinear or coincident points...)."""


class PlanningError(RelaynavError, ValueError):
    """A plan cannot be built from the data (e.g. points behind a camera)."""


class PointsBehindCameraError(PlanningError):
    """Some points get a non-positive depth after decomposition; ``rows`` lists them.

    A wrong decomposition or wrong matches, or off-plane points under a very wrong K:
    a caller may drop ``rows`` and plan again.
    """

    def __init__(self, message: str, rows):
        super().__init__(message)
        self.rows = list(rows)


class SimulationError(RelaynavError):
    """The simulator cannot do what was asked (unknown scene, unreachable pose...)."""


class DatabaseError(RelaynavError):
    """An image database is missing, corrupt, or of an unsupported schema version."""


class LogError(RelaynavError):
    """An MCAP log cannot be read or written."""
