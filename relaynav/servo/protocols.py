"""What the servo loop needs from a robot, a feature source, a control law and a plan.

:func:`relaynav.servo.loop.run_servo` knows its collaborators only through these
protocols: the PyBullet arm (:class:`relaynav.sim.simulator.Simulator`), the free camera
(:class:`relaynav.tasks.episode.FreeCamera`), the kinematic camera
(:class:`relaynav.servo.kinematic.KinematicCamera`) all are a :class:`Robot`; ideal
projections and the image trackers are a :class:`FeatureSource`. Another robot or camera
plugs in by implementing them (no base class to inherit).

Frames and units: ``T_world_cam`` (4, 4) is the camera's optical frame in the world
(x right, y down, z forward); a twist ``(v, ω)`` (6,) is the camera's velocity in its own
frame, m/s and rad/s; pixel coordinates follow OpenCV (centre of the top-left pixel at
(0, 0)).
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class Robot(Protocol):
    """A camera that can be moved by a twist and says where it is."""

    def T_world_cam(self) -> np.ndarray:
        """(4, 4) current pose of the camera's optical frame in the world."""

    def apply_camera_twist(self, twist_cam: np.ndarray, dt_s: float):
        """Move for ``dt_s`` seconds at the (6,) camera-frame twist ``(v, ω)``."""

    def normalized_joints(self) -> np.ndarray | None:
        """(k,) joints mapped to [-1, 1] by their limits, or None for a robot without joints."""

    def at_joint_limit(self) -> bool:
        """True when a joint is at its limit (the loop stops with ``joint_limit``)."""

    def in_self_collision(self) -> bool:
        """True when the robot touches itself (the loop stops with ``joint_limit``)."""


@runtime_checkable
class FeatureSource(Protocol):
    """Measures the tracked features in the current view."""

    def measure(self, T_world_cam: np.ndarray, frame=None, t_s: float | None = None):
        """``(s_px (n, 2), valid (n,) bool)``; rows not measured are NaN and not valid.

        ``T_world_cam`` is for sources that project known points (ground truth); ``frame``
        the rendered image for image trackers; ``t_s`` the loop's time.
        """


@runtime_checkable
class TimedFeatureSource(FeatureSource, Protocol):
    """A feature source whose measurements may be late or missing (a camera pipeline with
    faults, :class:`relaynav.sim.faults.FaultyFeatures`).

    After each :meth:`measure`, ``last_measurement.t_measured_s`` is the time of the frame
    the features came from (None: nothing arrived this period).
    """

    last_measurement: object


@runtime_checkable
class ControlLaw(Protocol):
    """Turns measured features into a camera twist."""

    name: str

    def command(self, t_s: float, s_px: np.ndarray, valid: np.ndarray):
        """A :class:`relaynav.servo.controllers.ControlOutput` for the measured (n, 2) features."""


@runtime_checkable
class TimedControlLaw(ControlLaw, Protocol):
    """A control law that is told when its features were measured
    (:class:`relaynav.servo.safety.FaultTolerantLaw`); it may raise
    :class:`relaynav.servo.safety.SafeStopRequest` to stop the run with a named status."""

    def command_measured(self, t_s: float, s_px: np.ndarray, valid: np.ndarray, t_measured_s: float | None):
        """As :meth:`ControlLaw.command`, for features of the frame taken at ``t_measured_s``."""


@runtime_checkable
class RobotObservingLaw(ControlLaw, Protocol):
    """A control law that uses where the robot says its camera is
    (:class:`relaynav.tasks.self_calibrating.SelfCalibratingController`: the plane's metric
    distance from the distances its camera travels). :func:`relaynav.servo.loop.run_servo`
    calls :meth:`observe_robot` before each command when the law has it."""

    def observe_robot(self, t_s: float, T_world_cam: np.ndarray) -> None:
        """The (4, 4) camera pose :meth:`Robot.T_world_cam` gave at ``t_s``, the one the
        step's features are measured at (for the xArm6 its forward kinematics, for the free
        camera the integrated twists). A law that needs only distances travelled does not
        depend on the world frame nor on the camera's mounting rotation."""


@runtime_checkable
class ServoPlan(Protocol):
    """Planned image trajectories, on normalized time ``t`` in [0, 1]."""

    def points(self, t):
        """Planned pixel positions: (n, 2) for a scalar ``t``, (m, n, 2) for (m,) times."""

    def velocities(self, t):
        """d points / dt per unit normalized time, same shapes as :meth:`points`."""

    def depths(self, t):
        """Planned depths (n,) or (m, n), in the units of the plane distance given."""

    def duration(self, v_max: float, w_max: float) -> float:
        """Seconds for the whole motion within the speed limits (m/s, rad/s)."""


__all__ = ["ControlLaw", "FeatureSource", "Robot", "RobotObservingLaw", "ServoPlan", "TimedControlLaw",
           "TimedFeatureSource"]
