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


class SimulationError(RelaynavError):
    """The simulator cannot do what was asked (unknown scene, unreachable pose...)."""


class DatabaseError(RelaynavError):
    """An image database is missing, corrupt, or of an unsupported schema version."""


class LogError(RelaynavError):
    """An MCAP log cannot be read or written."""
