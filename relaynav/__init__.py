"""relaynav: bring an eye-in-hand camera to a goal view through relay images.

Implements Mezouar & Chaumette, "Optimal Camera Trajectory with Image-Based Control"
(IJRR 2003), with the corrections described in ``docs/method.md``.

The public API, importable from here (loaded on first use, so that ``import relaynav``
stays light):

- planning: :func:`plan_two_view` (the optimal path between two images),
  :func:`plan_relay` with :class:`RelayChainData` (through relay images),
  :func:`plan_potential_field` (with visibility and joint-limit constraints);
- the image database: :func:`build_database` with :class:`SweepSource` or
  :class:`FolderSource`, :class:`ImageDatabase` (open, query), :class:`BuildConfig`;
- simulated tasks: :class:`TaskConfig`, :func:`run_task`, :func:`run_relay_task`.

Subpackages, one per concept: ``geometry`` (camera model, SE(3), collineations, two-view
and relay-chain geometry), ``planning`` (image trajectories), ``servo`` (control laws and
the servo loop), ``features`` (Harris + local invariants, tracking), ``database`` (image
store, retrieval, graph, chains), ``sim`` (PyBullet workspace), ``logs`` (MCAP), ``tasks``
(simulated episodes), ``cli`` (the commands).
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

#: public name -> module that defines it
_PUBLIC = {
    "plan_two_view": "relaynav.planning.two_view",
    "TwoViewPlan": "relaynav.planning.two_view",
    "plan_relay": "relaynav.planning.relay",
    "RelayChainData": "relaynav.planning.relay",
    "RelayPlan": "relaynav.planning.relay_plan",
    "plan_potential_field": "relaynav.planning.potential_field",
    "build_database": "relaynav.database.build",
    "BuildConfig": "relaynav.database.build",
    "SweepSource": "relaynav.database.build",
    "FolderSource": "relaynav.database.build",
    "ImageDatabase": "relaynav.database.query",
    "read_image": "relaynav.database.query",
    "TaskConfig": "relaynav.tasks.config",
    "run_task": "relaynav.tasks.two_view",
    "TaskResult": "relaynav.tasks.two_view",
    "run_relay_task": "relaynav.tasks.relay",
    "RelayTaskResult": "relaynav.tasks.relay",
    "RelaynavError": "relaynav.errors",
}

__all__ = ["__version__", *sorted(_PUBLIC)]


def __getattr__(name: str):
    module = _PUBLIC.get(name)
    if module is None:
        raise AttributeError(f"module 'relaynav' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_PUBLIC))
