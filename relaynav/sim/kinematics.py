"""Forward and inverse kinematics of the xArm6's camera for planners (no rendering).

:class:`ArmKinematics` owns its own PyBullet DIRECT client holding only the xArm6 (no
scene, no renderer plugin), so a planner can evaluate many joint configurations without
touching a :class:`~relaynav.sim.simulator.Simulator`. It uses the simulator's arm
(:mod:`relaynav.sim.arm`: camera ``T_LINK6_CAM`` on link 6, the same URDF and joint
order) and inverse kinematics (:mod:`relaynav.sim.ik`), so the poses it computes are the
ones the simulator reaches.

- :meth:`ArmKinematics.fk`: ``T_world_cam`` (optical frame) of a joint vector;
- :meth:`ArmKinematics.jacobian`: (6, 6) world-frame ``[Jv; Jw]`` of the camera origin;
- :meth:`ArmKinematics.ik`: damped Gauss-Newton from a seed, WITHOUT wrapping or
  clipping by default: a continuation along a path stays on its branch, and a pose that
  needs a joint past its limit shows as a normalized joint beyond ±1 (what a planner
  must see to keep away from the limits);
- :meth:`ArmKinematics.solve`: best of several seeds within the limits (largest joint
  margin), as :meth:`Simulator.set_camera_pose` does;
- :meth:`ArmKinematics.self_contacts`: the non-adjacent links closer than a clearance
  (PyBullet's collision queries; a whole camera path: :mod:`relaynav.sim.collision`).
"""

from __future__ import annotations

import numpy as np

from relaynav.errors import InputError, SimulationError
from relaynav.geometry.se3 import check_pose
from relaynav.sim.arm import (T_LINK6_CAM, XARM6_SEED_Q_RAD, camera_jacobian, link6_pose, load_xarm6,
                              pybullet_ik_start, set_joints)
from relaynav.sim.collision import link_names, self_contacts
from relaynav.sim.ik import IKResult, joint_margin, most_centred_solution, normalized_joints, solve_damped_ik
from relaynav.sim.native_output import pybullet as pb


class ArmKinematics:
    """Kinematics of the camera on the xArm6, in a private PyBullet DIRECT client.

    Use as a context manager or call :meth:`close`. Not thread-safe (one client).
    ``joint_limits``: optional (6, 2) limits [rad] replacing the URDF's (e.g. tighter
    safety limits); every margin, ``within_limits`` and clipping then uses them.
    """

    def __init__(self, joint_limits=None):
        self._client = pb.connect(pb.DIRECT)
        if self._client < 0:
            raise SimulationError("cannot connect to PyBullet (DIRECT)")
        try:
            arm = load_xarm6(self._client)
        except BaseException:
            self.close()
            raise
        self._arm = arm.body_id
        lim = np.array(arm.limits_rad)
        if joint_limits is not None:
            lim = np.array(joint_limits, dtype=float)
            if lim.shape != (6, 2) or not np.all(np.isfinite(lim)) or np.any(lim[:, 0] >= lim[:, 1]):
                self.close()
                raise InputError(f"joint_limits must be (6, 2) finite [lower, upper] with lower < upper, got {lim!r}")
        lim.setflags(write=False)
        self._limits = lim
        self._q = None
        self._link_names = link_names(self._client, self._arm)

    # ------------------------------------------------------------------ lifetime

    def close(self) -> None:
        if getattr(self, "_client", -1) >= 0:
            try:
                pb.disconnect(physicsClientId=self._client)
            except pb.error:
                pass
            self._client = -1

    def __enter__(self) -> "ArmKinematics":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):
        self.close()

    def _check_open(self):
        if self._client < 0:
            raise SimulationError("this ArmKinematics is closed")

    # ------------------------------------------------------------------ joints

    @property
    def joint_limits(self) -> np.ndarray:
        """(6, 2) [lower, upper] joint limits [rad] (the URDF's, as in the simulator)."""
        return self._limits

    def normalized(self, q) -> np.ndarray:
        """Joints mapped to [-1, 1] (-1 lower limit, 1 upper); beyond ±1 outside the limits.

        ``q`` (6,) or (m, 6).
        """
        return normalized_joints(q, self._limits)

    def margin(self, q) -> np.ndarray | float:
        """min over joints of ``1 - |normalized|``: 1 mid-range, 0 at a limit, < 0 beyond."""
        return joint_margin(q, self._limits)

    def _set(self, q: np.ndarray) -> None:
        self._check_open()
        if self._q is not None and np.array_equal(q, self._q):
            return
        set_joints(self._client, self._arm, q)
        self._q = np.array(q, dtype=float)

    @staticmethod
    def _check_q(q) -> np.ndarray:
        q = np.asarray(q, dtype=float)
        if q.shape != (6,) or not np.all(np.isfinite(q)):
            raise InputError(f"q must be a finite (6,) joint vector [rad], got {q!r}")
        return q

    # ------------------------------------------------------------------ kinematics

    def fk(self, q) -> np.ndarray:
        """(4, 4) ``T_world_cam`` of the camera optical frame at joints ``q`` (6,)."""
        q = self._check_q(q)
        self._set(q)
        return link6_pose(self._client, self._arm) @ T_LINK6_CAM

    def jacobian(self, q) -> np.ndarray:
        """(6, 6) world-frame Jacobian ``[Jv; Jw]`` of the camera origin at ``q``."""
        q = self._check_q(q)
        self._set(q)
        return camera_jacobian(self._client, self._arm, q)

    def ik(self, T_world_cam, seed, *, iterations: int = 60, clip_to_limits: bool = False,
           tol: float = 1e-8) -> IKResult:
        """Damped Gauss-Newton on the camera pose from ``seed`` (6,).

        No wrapping of the full-turn joints and, unless ``clip_to_limits``, no clipping:
        a continuation from the previous configuration stays on its branch, and a joint
        that must pass its limit to reach the pose shows it (``within_limits`` False).
        """
        T_target = check_pose(T_world_cam, "T_world_cam")
        return solve_damped_ik(self.fk, self.jacobian, T_target, self._check_q(seed), self._limits,
                               damping=1e-8, limit_policy="clip" if clip_to_limits else "none",
                               iterations=iterations, tol=tol)

    def self_contacts(self, q, clearance_m: float = 0.005) -> tuple:
        """Pairs of non-adjacent links closer than ``clearance_m`` [m] at joints ``q`` (6,):
        :class:`~relaynav.sim.collision.LinkContact` tuple, the closest first."""
        self._set(self._check_q(q))
        return self_contacts(self._client, self._arm, float(clearance_m), self._link_names)

    def solve(self, T_world_cam, seeds=None) -> np.ndarray:
        """Joints within the limits reaching ``T_world_cam``, largest joint margin first.

        ``seeds``: optional list of (6,) starts; by default the simulator's down-looking
        seed and PyBullet's own IK answer. Full-turn joints are wrapped into (-pi, pi] as
        :meth:`Simulator.set_camera_pose` does. Raises :class:`SimulationError` if no
        start reaches the pose within the limits.
        """
        T_target = check_pose(T_world_cam, "T_world_cam")
        self._set(np.array(XARM6_SEED_Q_RAD))
        ik_start = pybullet_ik_start(self._client, self._arm, T_target)
        self._q = None   # PyBullet's IK may leave the joints elsewhere: forget the cache
        starts = list(seeds) if seeds is not None else []
        starts += [np.array(XARM6_SEED_Q_RAD), ik_start]
        best, _ = most_centred_solution(
            (self.ik(T_target, np.asarray(s, dtype=float), iterations=100, clip_to_limits=True) for s in starts),
            self._limits)
        if best is None:
            raise SimulationError(f"camera pose at {np.round(T_target[:3, 3], 4).tolist()} m is unreachable by "
                                  f"the xArm6 within its joint limits from {len(starts)} IK starts")
        return np.clip(best, self._limits[:, 0], self._limits[:, 1])


__all__ = ["ArmKinematics"]
