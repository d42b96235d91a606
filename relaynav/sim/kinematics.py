"""Forward and inverse kinematics of the xArm6's camera for planners (no rendering).

:class:`ArmKinematics` owns its own PyBullet DIRECT client holding only the xArm6 (no
scene, no renderer plugin), so a planner can evaluate many joint configurations without
touching a :class:`~relaynav.sim.simulator.Simulator`. It uses the simulator's frames and
constants (camera ``T_LINK6_CAM`` on link 6, the same URDF and joint order), so the
poses it computes are the ones the simulator reaches.

- :meth:`ArmKinematics.fk`: ``T_world_cam`` (optical frame) of a joint vector;
- :meth:`ArmKinematics.jacobian`: (6, 6) world-frame ``[Jv; Jw]`` of the camera origin;
- :meth:`ArmKinematics.ik`: damped Gauss-Newton from a seed, WITHOUT wrapping or
  clipping by default: a continuation along a path stays on its branch, and a pose that
  needs a joint past its limit shows as a normalized joint beyond ±1 (what a planner
  must see to keep away from the limits);
- :meth:`ArmKinematics.solve`: best of several seeds within the limits (largest joint
  margin), as :meth:`Simulator.set_camera_pose` does.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pybullet_data

from relaynav.errors import InputError, SimulationError
from relaynav.geometry.camera import invert_pose
from relaynav.sim._native import pybullet as pb
from relaynav.sim.simulator import (CAMERA_OFFSET_LINK6_M, IK_MAX_ANGLE_ERROR_DEG, IK_MAX_POSITION_ERROR_M,
                                    T_LINK6_CAM, XARM6_FLANGE_LINK, XARM6_JOINTS, XARM6_SEED_Q_RAD, XARM6_URDF,
                                    _check_pose, _quat_xyzw, _rotation_log, pose_error)


@dataclass(frozen=True)
class IKResult:
    """Outcome of :meth:`ArmKinematics.ik`.

    q : (6,) joints [rad]; position_error_m, angle_error_deg : residual to the target;
    reached : residual under the simulator's IK tolerances (0.5 mm, 0.05 deg);
    within_limits : every joint inside its limits.
    """

    q: np.ndarray
    position_error_m: float
    angle_error_deg: float
    reached: bool
    within_limits: bool

    @property
    def ok(self) -> bool:
        return self.reached and self.within_limits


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
            pb.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=self._client)
            self._arm = pb.loadURDF(XARM6_URDF, [0, 0, 0], useFixedBase=True, physicsClientId=self._client)
            info = [pb.getJointInfo(self._arm, j, physicsClientId=self._client) for j in XARM6_JOINTS]
        except BaseException:
            self.close()
            raise
        lim = np.array([[i[8], i[9]] for i in info])
        if joint_limits is not None:
            lim = np.array(joint_limits, dtype=float)
            if lim.shape != (6, 2) or not np.all(np.isfinite(lim)) or np.any(lim[:, 0] >= lim[:, 1]):
                self.close()
                raise InputError(f"joint_limits must be (6, 2) finite [lower, upper] with lower < upper, got {lim!r}")
        lim.setflags(write=False)
        self._limits = lim
        self._q = None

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
        q = np.asarray(q, dtype=float)
        lo, hi = self._limits[:, 0], self._limits[:, 1]
        return 2 * (q - lo) / (hi - lo) - 1

    def margin(self, q) -> np.ndarray | float:
        """min over joints of ``1 - |normalized|``: 1 mid-range, 0 at a limit, < 0 beyond."""
        m = np.min(1 - np.abs(self.normalized(q)), axis=-1)
        return float(m) if np.ndim(m) == 0 else m

    def _set(self, q: np.ndarray) -> None:
        self._check_open()
        if self._q is not None and np.array_equal(q, self._q):
            return
        for j, qi in zip(XARM6_JOINTS, q):
            pb.resetJointState(self._arm, j, float(qi), 0.0, physicsClientId=self._client)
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
        st = pb.getLinkState(self._arm, XARM6_FLANGE_LINK, computeForwardKinematics=True,
                             physicsClientId=self._client)
        T = np.eye(4)
        T[:3, :3] = np.array(pb.getMatrixFromQuaternion(st[5])).reshape(3, 3)
        T[:3, 3] = st[4]
        return T @ T_LINK6_CAM

    def jacobian(self, q) -> np.ndarray:
        """(6, 6) world-frame Jacobian ``[Jv; Jw]`` of the camera origin at ``q``."""
        q = self._check_q(q)
        self._set(q)
        z = [0.0] * 6
        Jv, Jw = pb.calculateJacobian(self._arm, XARM6_FLANGE_LINK, [0.0, 0.0, CAMERA_OFFSET_LINK6_M],
                                      [float(x) for x in q], z, z, physicsClientId=self._client)
        return np.vstack([np.asarray(Jv), np.asarray(Jw)])

    def ik(self, T_world_cam, seed, *, iterations: int = 60, clip_to_limits: bool = False,
           tol: float = 1e-8) -> IKResult:
        """Damped Gauss-Newton on the camera pose from ``seed`` (6,).

        No wrapping of the full-turn joints and, unless ``clip_to_limits``, no clipping:
        a continuation from the previous configuration stays on its branch, and a joint
        that must pass its limit to reach the pose shows it (``within_limits`` False).
        """
        T_target = _check_pose(T_world_cam, "T_world_cam")
        q = self._check_q(seed).copy()
        lo, hi = self._limits[:, 0], self._limits[:, 1]
        if clip_to_limits:
            q = np.clip(q, lo, hi)
        for _ in range(iterations):
            T = self.fk(q)
            e = np.concatenate([T_target[:3, 3] - T[:3, 3], _rotation_log(T_target[:3, :3] @ T[:3, :3].T)])
            if np.linalg.norm(e[:3]) < tol and np.linalg.norm(e[3:]) < tol:
                break
            J = self.jacobian(q)
            dq = J.T @ np.linalg.solve(J @ J.T + 1e-8 * np.eye(6), e)
            step = np.max(np.abs(dq))
            if step > 0.3:
                dq *= 0.3 / step
            q = q + dq
            if clip_to_limits:
                q = np.clip(q, lo, hi)
        dp, da = pose_error(T_target, self.fk(q))
        reached = dp < IK_MAX_POSITION_ERROR_M and da < IK_MAX_ANGLE_ERROR_DEG
        within = bool(np.all((q >= lo - 1e-9) & (q <= hi + 1e-9)))
        return IKResult(q, dp, da, bool(reached), within)

    def solve(self, T_world_cam, seeds=None) -> np.ndarray:
        """Joints within the limits reaching ``T_world_cam``, largest joint margin first.

        ``seeds``: optional list of (6,) starts; by default the simulator's down-looking
        seed and PyBullet's own IK answer. Full-turn joints are wrapped into (-pi, pi] as
        :meth:`Simulator.set_camera_pose` does. Raises :class:`SimulationError` if no
        start reaches the pose within the limits.
        """
        T_target = _check_pose(T_world_cam, "T_world_cam")
        lo, hi = self._limits[:, 0], self._limits[:, 1]
        T_link6 = T_target @ invert_pose(T_LINK6_CAM)
        self._set(np.array(XARM6_SEED_Q_RAD))
        ik = pb.calculateInverseKinematics(self._arm, XARM6_FLANGE_LINK, T_link6[:3, 3].tolist(),
                                           _quat_xyzw(T_link6[:3, :3]), maxNumIterations=200,
                                           residualThreshold=1e-6, physicsClientId=self._client)
        self._q = None
        starts = list(seeds) if seeds is not None else []
        starts += [np.array(XARM6_SEED_Q_RAD), np.array(ik[:6])]
        full_turn = (hi - lo) >= 2 * np.pi - 1e-6
        best, best_margin = None, -np.inf
        for s in starts:
            r = self.ik(T_target, np.asarray(s, dtype=float), iterations=100, clip_to_limits=True)
            q = np.where(full_turn, np.mod(r.q + np.pi, 2 * np.pi) - np.pi, r.q)
            if r.reached and np.all((q >= lo - 1e-9) & (q <= hi + 1e-9)):
                m = self.margin(q)
                if m > best_margin + 1e-9:
                    best, best_margin = q, m
        if best is None:
            raise SimulationError(f"camera pose at {np.round(T_target[:3, 3], 4).tolist()} m is unreachable by "
                                  f"the xArm6 within its joint limits from {len(starts)} IK starts")
        return np.clip(best, lo, hi)


__all__ = ["ArmKinematics", "IKResult"]
