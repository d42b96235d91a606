"""The xArm6 with the camera on its flange: constants and the PyBullet calls shared by
:class:`~relaynav.sim.simulator.Simulator` and :class:`~relaynav.sim.kinematics.ArmKinematics`.

Frames (REP-103 names, as logged): ``world`` (robot base, z up) -> ``link6`` (the
flange, z = tool axis) -> ``camera_optical``, a fixed offset of
:data:`CAMERA_OFFSET_LINK6_M` along link 6's z with the same axes, so the optical axis is
the axis of joint 6. Joint limits are the URDF's, read when the arm is loaded.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pybullet_data

from relaynav.geometry.camera import invert_pose, make_pose
from relaynav.geometry.se3 import matrix_from_quat_xyzw, quat_xyzw_from_matrix
from relaynav.sim.native_output import pybullet as pb

#: Camera origin on link 6's z axis, from the flange frame origin [m].
CAMERA_OFFSET_LINK6_M = 0.06
#: ``T_link6_cam``: optical axes = link 6 axes, origin 6 cm out along the tool axis.
T_LINK6_CAM = make_pose(np.eye(3), [0.0, 0.0, CAMERA_OFFSET_LINK6_M])

XARM6_URDF = "xarm/xarm6_robot.urdf"
XARM6_JOINTS = (1, 2, 3, 4, 5, 6)   # movable joints; joint 0 is the fixed world joint
XARM6_FLANGE_LINK = 6
#: Configuration from which the home view is solved: link 6 points straight down.
XARM6_SEED_Q_RAD = (0.0, -0.3, -1.2, 0.0, 1.5, 0.0)


@dataclass(frozen=True, eq=False)
class LoadedArm:
    """An xArm6 body in a PyBullet client.

    ``body_id``; ``limits_rad`` (6, 2) [lower, upper] and ``velocity_limits_rad_s`` (6,)
    from the URDF (both read-only).
    """

    body_id: int
    limits_rad: np.ndarray
    velocity_limits_rad_s: np.ndarray


def load_xarm6(client: int) -> LoadedArm:
    """Load the xArm6 URDF at the world origin (fixed base) into ``client``."""
    pb.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=client)
    body = pb.loadURDF(XARM6_URDF, [0, 0, 0], useFixedBase=True, physicsClientId=client)
    info = [pb.getJointInfo(body, j, physicsClientId=client) for j in XARM6_JOINTS]
    limits = np.array([[i[8], i[9]] for i in info])
    vmax = np.array([i[11] for i in info])
    limits.setflags(write=False)
    vmax.setflags(write=False)
    return LoadedArm(body, limits, vmax)


def set_joints(client: int, body: int, q_rad, qdot_rad_s=None) -> None:
    """Reset the six joints to ``q_rad`` (6,) with velocities ``qdot_rad_s`` (6,) or 0."""
    qdot = np.zeros(6) if qdot_rad_s is None else qdot_rad_s
    for j, qi, vi in zip(XARM6_JOINTS, q_rad, qdot):
        pb.resetJointState(body, j, float(qi), float(vi), physicsClientId=client)


def link6_pose(client: int, body: int) -> np.ndarray:
    """(4, 4) ``T_world_link6`` at the joints currently set."""
    state = pb.getLinkState(body, XARM6_FLANGE_LINK, computeForwardKinematics=True,
                            physicsClientId=client)
    # Items 4/5 are the URDF link frame; 0/1 would be the centre of mass.
    return make_pose(matrix_from_quat_xyzw(state[5]), state[4])


def camera_jacobian(client: int, body: int, q_rad) -> np.ndarray:
    """(6, 6) world-frame Jacobian ``[Jv; Jw]`` of the camera origin at joints ``q_rad``.

    Expects the joints already set to ``q_rad``. localPosition is measured from the URDF
    link frame; every argument must be a Python list (numpy can crash here).
    """
    zeros = [0.0] * 6
    Jv, Jw = pb.calculateJacobian(body, XARM6_FLANGE_LINK, [0.0, 0.0, CAMERA_OFFSET_LINK6_M],
                                  [float(x) for x in q_rad], zeros, zeros, physicsClientId=client)
    return np.vstack([np.asarray(Jv), np.asarray(Jw)])


def pybullet_ik_start(client: int, body: int, T_world_cam: np.ndarray) -> np.ndarray:
    """(6,) PyBullet's own IK answer for the camera pose, from the joints currently set
    (a start for the damped refinement, not a solution: it ignores the limits' margin)."""
    T_link6 = T_world_cam @ invert_pose(T_LINK6_CAM)
    q = pb.calculateInverseKinematics(body, XARM6_FLANGE_LINK, T_link6[:3, 3].tolist(),
                                      list(quat_xyzw_from_matrix(T_link6[:3, :3])),
                                      maxNumIterations=200, residualThreshold=1e-6,
                                      physicsClientId=client)
    return np.array(q[:6])
