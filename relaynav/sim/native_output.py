"""What PyBullet's C code prints: its import banner (``pybullet build time: ...``) and the
EGL plugin's lines (``EGL device choice: ...``, first renders).

:func:`native_output_quiet` keeps them off standard output always (so that
``relaynav run --json`` prints clean JSON) and off standard error unless verbose: the
``RELAYNAV_VERBOSE`` environment variable set to 1 (``relaynav --verbose``), in which
case they go to standard error. It works on the file descriptors, since that C code
does not write through Python's ``sys.stdout``/``sys.stderr``.
"""

from __future__ import annotations

import contextlib
import os
import sys

try:  # resolved once at import: at interpreter exit imports are no longer possible
    import ctypes as _ctypes

    _LIBC = _ctypes.CDLL(None)
except OSError:  # pragma: no cover
    _LIBC = None


def verbose() -> bool:
    """Whether the native libraries' messages are shown (``RELAYNAV_VERBOSE`` set, not 0)."""
    return os.environ.get("RELAYNAV_VERBOSE", "").strip().lower() not in ("", "0", "false", "no")


def _flush_c_stdio() -> None:
    try:
        _LIBC.fflush(None)
    except (OSError, AttributeError, TypeError):
        pass


@contextlib.contextmanager
def native_output_quiet():
    """Within the block, file descriptor 1 goes to /dev/null (to 2 when verbose), and
    file descriptor 2 to /dev/null unless verbose."""
    loud = verbose()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (AttributeError, OSError, ValueError):
            pass
    fds = (1,) if loud else (1, 2)
    saved: dict[int, int] = {}
    try:
        for fd in fds:
            saved[fd] = os.dup(fd)
    except OSError:
        for s in saved.values():
            os.close(s)
        yield
        return
    sink = None if loud else os.open(os.devnull, os.O_WRONLY)  # os.open: works at interpreter exit
    try:
        for fd in fds:
            os.dup2(2 if loud else sink, fd)
        try:
            yield
        finally:
            _flush_c_stdio()  # C's buffered output would otherwise land after the restore
    finally:
        for fd, s in saved.items():
            os.dup2(s, fd)
            os.close(s)
        if sink is not None:
            os.close(sink)


with native_output_quiet():
    import pybullet  # noqa: E402, F401  (its banner is printed at import)
