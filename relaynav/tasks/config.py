"""The configuration of a simulated positioning task, shared by every task runner."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from relaynav.errors import InputError
from relaynav.geometry.camera import make_pose
from relaynav.geometry.rotations import matrix_from_rotvec_deg
from relaynav.servo.controllers import CONTROLLERS

#: Plans are timed at this fraction of the camera's speed limits, leaving the rest of the
#: speed to the feedback term of the control law (spec section 5).
PLAN_SPEED_FRACTION = 0.6

#: Where the controller's intrinsics come from: the user's (the camera's nominal K, spoiled
#: by ``k_error``), the database's self-calibrated K, or the latter when it exists.
K_SOURCES = ("user", "db", "auto")

#: The camera's path through relay images: straight from start to goal, or through every relay pose.
RELAY_PATHS = ("optimal", "relays")


@dataclass(frozen=True)
class TaskConfig:
    """One positioning task.

    displacement : (6,) start camera pose in the goal camera frame: translation (m) and
        rotation vector theta*u (deg), as in the paper's tables.
    goal_pose : optional (6,) goal camera pose in the world: position (m) and rotation
        vector (deg) of the optical frame; default the scene's home view.
    goal_image : optional path of an image of the goal view (instead of ``goal_pose``):
        the goal features come from it; its pose (recorded in the file, or stored in the
        database) gives the ground truth. See :mod:`relaynav.tasks.goal_image`.
    start_pose : optional (6,) start camera pose in the world (as ``goal_pose``); when
        given it replaces ``displacement``.
    k_error : the controller's intrinsics have fx, fy, cx, cy each times 1 +- k_error
        (signs from ``seed``). depth_error : factor on the plane distance it is given.
    k_source : "user" (the camera's nominal K spoiled by ``k_error``), "db" (the
        self-calibrated K of the database ``k_db``), "auto" ("db" when ``k_db`` holds a
        calibration, else "user"); see :func:`relaynav.database.calibrate.resolve_intrinsics`.
    k_db : the database directory whose calibration "db" and "auto" read (a relay task
        uses its own database when this is None).
    relay_path : a relay task's path: "optimal" (the straight start-to-goal path, the relay
        images as feature sources, spec section 8) or "relays" (the paper's path through
        every relay pose, spec section 4).
    relay_bends : on the optimal path, bend it where the straight one lacks coverage or the
        arm cannot follow it (:mod:`relaynav.planning.bends`); False keeps it straight.
    relay_relief : on the optimal path, plan the links' off-plane points from their depths
        and let the blocks they show hide the plane's points behind them
        (:mod:`relaynav.planning.occlusion`); the servo tracks the plane's points. On by
        default: on a planar scene the links have no off-plane points, and the plan is the
        same as without it.
    v_max, w_max : camera speed limits, m/s and rad/s.
    faults : ``KIND=VALUE`` strings of the faults injected into the run (``occlusion=0.3``,
        ``dropout=0.1``, ``latency=2``, ``noise=5``, ``light=0.2``; :mod:`relaynav.sim.faults`),
        seeded by ``seed``; with any, the servo answers them (:mod:`relaynav.servo.safety`).
    """

    scene: str = "poster-wall"
    displacement: tuple = (0.1, 0.05, -0.1, 0.0, 0.0, 90.0)
    goal_pose: tuple | None = None
    robot: str = "xarm6"
    controller: str = "planned"
    criterion: str = "energy"
    features: str = "image"
    k_error: float = 0.0
    depth_error: float = 1.0
    seed: int = 0
    max_time_s: float = 40.0
    dt_s: float = 0.04
    gain: float = 5.0
    v_max: float = 0.1
    w_max: float = 0.6
    renderer: str = "auto"
    noise_px: float = 0.0
    n_ideal_points: int = 60
    width_px: int | None = None
    height_px: int | None = None
    visibility_weight: float = 1.0
    joint_weight: float = 1.0
    k_source: str = "user"
    k_db: str | None = None
    relay_path: str = "optimal"
    relay_bends: bool = True
    relay_relief: bool = True
    goal_image: str | None = None
    start_pose: tuple | None = None
    # self-calibration on the way (relaynav/tasks/self_calibrating.py): "off", "auto", "explore"
    calibrate_on_the_way: str = "off"
    faults: tuple = ()

    def __post_init__(self):
        if len(self.displacement) != 6 or not np.all(np.isfinite(self.displacement)):
            raise InputError(f"displacement must be 6 finite numbers TX TY TZ RX RY RZ, got {self.displacement}")
        if self.goal_pose is not None and (len(self.goal_pose) != 6 or not np.all(np.isfinite(self.goal_pose))):
            raise InputError(f"goal pose must be 6 finite numbers X Y Z RX RY RZ, got {self.goal_pose}")
        if self.start_pose is not None and (len(self.start_pose) != 6 or not np.all(np.isfinite(self.start_pose))):
            raise InputError(f"start pose must be 6 finite numbers X Y Z RX RY RZ, got {self.start_pose}")
        if self.goal_image is not None and self.goal_pose is not None:
            raise InputError("give the goal as a pose or as an image (goal_image), not both")
        if self.controller not in CONTROLLERS:
            raise InputError(f"unknown controller {self.controller!r}; expected one of {', '.join(CONTROLLERS)}")
        if self.features not in ("image", "ideal"):
            raise InputError(f"features must be 'image' or 'ideal', got {self.features!r}")
        if not 0 <= self.k_error < 1:
            raise InputError(f"k_error must be in [0, 1), got {self.k_error}")
        if not self.depth_error > 0:
            raise InputError(f"depth_error must be positive, got {self.depth_error}")
        if not (self.max_time_s > 0 and self.dt_s > 0):
            raise InputError("max_time_s and dt_s must be positive")
        if self.relay_path not in RELAY_PATHS:
            raise InputError(f"unknown relay path {self.relay_path!r}; expected one of {', '.join(RELAY_PATHS)}")
        if self.faults:
            from relaynav.sim.faults import parse_faults

            parse_faults(self.faults, self.seed)  # raises InputError naming the bad option
        if self.k_source not in K_SOURCES:
            raise InputError(f"unknown k_source {self.k_source!r}; expected one of {', '.join(K_SOURCES)}")
        if self.calibrate_on_the_way not in ("off", "auto", "explore"):
            raise InputError(f"unknown calibrate_on_the_way {self.calibrate_on_the_way!r}; expected off, auto or explore")

    @property
    def plan_v_max(self) -> float:
        """The speed (m/s) plans are timed at: :data:`PLAN_SPEED_FRACTION` of ``v_max``."""
        return PLAN_SPEED_FRACTION * self.v_max

    @property
    def plan_w_max(self) -> float:
        """The angular speed (rad/s) plans are timed at: :data:`PLAN_SPEED_FRACTION` of ``w_max``."""
        return PLAN_SPEED_FRACTION * self.w_max


def pose_from_6(values, name: str) -> np.ndarray:
    """4x4 pose from (x, y, z) metres and a rotation vector in degrees."""
    v = np.asarray(values, dtype=float)
    if v.shape != (6,) or not np.all(np.isfinite(v)):
        raise InputError(f"{name} must be 6 finite numbers, got {values!r}")
    return make_pose(matrix_from_rotvec_deg(v[3:]), v[:3])


__all__ = ["K_SOURCES", "PLAN_SPEED_FRACTION", "RELAY_PATHS", "TaskConfig", "pose_from_6"]
