"""Simulated positioning tasks: one episode runner for the two-view, potential-field and relay tasks.

This layer sits above ``servo``, ``planning``, ``database``, ``sim`` and ``logs`` and below
the CLI: a task sets up the scene and the simulator (:mod:`relaynav.tasks.episode`), plans,
runs the servo loop, logs and measures.

- :class:`TaskConfig` (:mod:`relaynav.tasks.config`): what a task is;
- :func:`run_task` (:mod:`relaynav.tasks.two_view`): two images, ``relaynav run``;
- :func:`run_relay_task` (:mod:`relaynav.tasks.relay`): through an image database,
  ``relaynav run --db``;
- :mod:`relaynav.tasks.demo`: ``relaynav demo``.
"""

from relaynav.tasks.config import PLAN_SPEED_FRACTION, TaskConfig, pose_from_6
from relaynav.tasks.episode import Episode, FreeCamera, open_episode, run_episode
from relaynav.tasks.relay import RelayTaskResult, run_relay_task
from relaynav.tasks.two_view import TaskResult, run_task

__all__ = ["Episode", "FreeCamera", "PLAN_SPEED_FRACTION", "RelayTaskResult", "TaskConfig", "TaskResult",
           "open_episode", "pose_from_6", "run_episode", "run_relay_task", "run_task"]
