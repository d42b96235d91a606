"""PyBullet workspace: an eye-in-hand camera on an xArm6 (or a free-flying camera).

Each :class:`Simulator` owns its own PyBullet DIRECT client, so several can coexist in
one process. Kinematics only: joints are set with ``resetJointState`` (no dynamics, no
gravity), which makes a step exactly ``q += qdot dt``.

Frames (REP-103 names, as logged): ``world`` (robot base, z up) -> ``link6`` (the
flange, z = tool axis) -> ``camera_optical`` (OpenCV: z forward, x right, y down), a
fixed offset of :data:`~relaynav.sim.arm.CAMERA_OFFSET_LINK6_M` along link 6's z with the same axes, so
the optical axis is the axis of joint 6 (:mod:`relaynav.sim.arm`). ``camera_link`` (x
forward, y left, z up) shares the optical origin.

Rendering (:mod:`relaynav.sim.renderer`): EGL when its plugin loads, else PyBullet's
TinyRenderer; their principal points differ, so always use :attr:`Simulator.K`, which
matches the renderer actually used. Inverse kinematics: :mod:`relaynav.sim.ik`.
"""

from __future__ import annotations

import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pybullet_data

from relaynav.errors import InputError, SimulationError
from relaynav.geometry.camera import T_CAM_CAMERALINK, invert_pose
from relaynav.geometry.se3 import check_pose, quat_xyzw_from_matrix, se3_exp
from relaynav.sim.arm import (T_LINK6_CAM, XARM6_FLANGE_LINK, XARM6_JOINTS, XARM6_SEED_Q_RAD, camera_jacobian,
                              link6_pose, load_xarm6, pybullet_ik_start, set_joints)
from relaynav.sim.ik import (IK_MAX_ANGLE_ERROR_DEG, IK_MAX_POSITION_ERROR_M, joint_margin, most_centred_solution,
                             normalized_joints, solve_damped_ik)
from relaynav.sim.meshes import write_block_obj, write_plane_obj
from relaynav.sim.native_output import native_output_quiet
from relaynav.sim.native_output import pybullet as pb
from relaynav.sim.renderer import (choose_renderer, projection_matrix, release_renderer,
                                   render_view, renderer_intrinsics, view_matrix)
from relaynav.sim.scene import Scene, load_scene, sample_visible_points


@dataclass(frozen=True, eq=False)
class Frame:
    """One rendered image.

    ``rgb`` (H, W, 3) uint8; ``depth_m`` (H, W) float32 metric depth along the optical
    axis (camera-frame z, not the ray length), ``inf`` where nothing was hit;
    ``T_world_cam`` (4, 4) the camera pose it was rendered from; ``segmentation`` (H, W)
    int32 PyBullet body ids (-1 background) when asked for, else None.
    """

    rgb: np.ndarray
    depth_m: np.ndarray
    T_world_cam: np.ndarray
    segmentation: np.ndarray | None = None


@dataclass(frozen=True, eq=False)
class TwistResult:
    """Outcome of :meth:`Simulator.apply_camera_twist`.

    ``T_world_cam`` (4, 4): camera pose after the step. ``qdot_rad_s`` (6,): joint
    velocities applied (after clipping; (0,) for the free camera). ``velocity_scale``: the
    factor (<= 1) the whole joint velocity vector was scaled by to respect the velocity
    limits; ``clipped`` is ``velocity_scale < 1``. ``saturated``: a joint reached a
    position limit and was stopped there. ``jacobian_min_singular_value``: smallest
    singular value of the 6x6 camera Jacobian (nan for the free camera); near 0 means
    near a singularity (the pseudo-inverse is damped there).
    """

    T_world_cam: np.ndarray
    qdot_rad_s: np.ndarray
    velocity_scale: float
    clipped: bool
    saturated: bool
    jacobian_min_singular_value: float


class Simulator:
    """A scene in its own PyBullet client with an eye-in-hand (or free) camera.

    Parameters
    ----------
    scene : Scene or str
        A :class:`Scene` or a scene name/path for :func:`load_scene`.
    robot : {"xarm6", "free"}
        ``"xarm6"``: camera on the arm's flange, moved through the joints.
        ``"free"``: camera posed exactly, no arm in the scene.
    renderer : {"auto", "egl", "tiny"}
        ``"auto"`` tries EGL and falls back to the TinyRenderer; ``"egl"`` raises
        :class:`SimulationError` if the plugin cannot load. Only ONE open Simulator per
        process can use EGL (the plugin shares state between clients: closing one EGL
        client crashes the others); while one does, ``"auto"`` gives the TinyRenderer
        (with a RuntimeWarning) and ``"egl"`` raises. Check :attr:`renderer_name`.
    width, height : int, optional
        Image size [px]; defaults to the scene's camera. The vertical fov is kept.
    control_period_s : float
        Period of the inner joint-velocity loop of :meth:`apply_camera_twist` [s].

    The camera starts at the scene's home view (raises if the arm cannot reach it).
    """

    def __init__(self, scene: Scene | str = "poster-wall", robot: str = "xarm6",
                 renderer: str = "auto", width: int | None = None, height: int | None = None,
                 control_period_s: float = 0.01):
        if robot not in ("xarm6", "free"):
            raise InputError(f"robot must be 'xarm6' or 'free', got {robot!r}")
        if renderer not in ("auto", "egl", "tiny"):
            raise InputError(f"renderer must be 'auto', 'egl' or 'tiny', got {renderer!r}")
        self.scene = scene if isinstance(scene, Scene) else load_scene(scene)
        self.robot = robot
        if not control_period_s > 0:
            raise InputError(f"control_period_s must be > 0, got {control_period_s}")
        self.control_period_s = float(control_period_s)
        self.width = int(width or self.scene.width_px)
        self.height = int(height or self.scene.height_px)
        if self.width < 8 or self.height < 8:
            raise InputError(f"image size must be at least 8x8, got {self.width}x{self.height}")
        self._client = pb.connect(pb.DIRECT)
        if self._client < 0:
            raise SimulationError("cannot connect to PyBullet (DIRECT)")
        self._mesh_dir = Path(tempfile.mkdtemp(prefix="relaynav-sim-"))
        try:
            self.renderer_name = choose_renderer(self._client, renderer)
            self._build_scene()
            self._arm = None
            self._T_world_cam = self.scene.T_world_home_cam.copy()
            if robot == "xarm6":
                self._load_arm()
                self.set_camera_pose(self.scene.T_world_home_cam)
        except BaseException:
            self.close()
            raise
        self._K = renderer_intrinsics(self.scene, self.renderer_name, self.width, self.height)
        self._K.setflags(write=False)
        self._projection = projection_matrix(self.scene, self.width, self.height, self._client)

    # ------------------------------------------------------------------ set-up

    def _visual_body(self, obj: Path, texture: Path, T_world_body: np.ndarray) -> int:
        c = self._client
        shape = pb.createVisualShape(pb.GEOM_MESH, fileName=str(obj), rgbaColor=[1, 1, 1, 1],
                                     specularColor=[0, 0, 0], physicsClientId=c)
        body = pb.createMultiBody(0, -1, shape, T_world_body[:3, 3].tolist(),
                                  list(quat_xyzw_from_matrix(T_world_body[:3, :3])),
                                  physicsClientId=c)
        tex = pb.loadTexture(str(texture), physicsClientId=c)
        if tex < 0:
            raise SimulationError(f"PyBullet cannot load texture {texture}")
        pb.changeVisualShape(body, -1, textureUniqueId=tex, physicsClientId=c)
        return body

    def _build_scene(self) -> None:
        c, s = self._client, self.scene
        pb.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=c)
        pb.setGravity(0, 0, 0, physicsClientId=c)
        if s.table is not None:
            half = [s.table.size_m[0] / 2, s.table.size_m[1] / 2, 0.005]
            shape = pb.createVisualShape(pb.GEOM_BOX, halfExtents=half,
                                         rgbaColor=s.table.rgba.tolist(),
                                         specularColor=[0, 0, 0], physicsClientId=c)
            pb.createMultiBody(0, -1, shape, [s.plane_point_world[0], s.plane_point_world[1],
                                              s.table.height_m - 0.005], physicsClientId=c)
        self.plane_body_id = self._visual_body(write_plane_obj(s, self._mesh_dir),
                                               s.plane_texture_path, np.eye(4))
        self.block_body_ids = tuple(
            self._visual_body(write_block_obj(b, i, self._mesh_dir), b.texture_path,
                              b.T_world_block)
            for i, b in enumerate(s.blocks))

    def _load_arm(self) -> None:
        arm = load_xarm6(self._client)
        self._arm = arm.body_id
        self._limits = arm.limits_rad
        self._vmax = arm.velocity_limits_rad_s
        self._set_q(np.array(XARM6_SEED_Q_RAD))

    def close(self) -> None:
        """Disconnect the PyBullet client and delete the generated meshes (idempotent)."""
        if getattr(self, "_client", -1) >= 0:
            release_renderer(self._client)
            try:
                with native_output_quiet():
                    pb.disconnect(physicsClientId=self._client)
            except pb.error:
                pass
            self._client = -1
        if getattr(self, "_mesh_dir", None) is not None:
            shutil.rmtree(self._mesh_dir, ignore_errors=True)
            self._mesh_dir = None

    def __enter__(self) -> "Simulator":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):
        self.close()

    @property
    def client_id(self) -> int:
        """PyBullet client id (to add bodies, e.g. test markers)."""
        self._check_open()
        return self._client

    def _check_open(self) -> None:
        if self._client < 0:
            raise SimulationError("this Simulator is closed")

    # ------------------------------------------------------------------ camera

    @property
    def K(self) -> np.ndarray:
        """(3, 3) exact intrinsics of the rendered images (OpenCV pixel convention)."""
        return self._K

    def T_world_cam(self) -> np.ndarray:
        """(4, 4) current camera pose, optical frame."""
        self._check_open()
        if self._arm is None:
            return self._T_world_cam.copy()
        return self.T_world_link6() @ T_LINK6_CAM

    def T_world_link6(self) -> np.ndarray:
        """(4, 4) flange pose (for the free camera: where a flange would be)."""
        self._check_open()
        if self._arm is None:
            return self._T_world_cam @ invert_pose(T_LINK6_CAM)
        return link6_pose(self._client, self._arm)

    def camera_link_pose(self) -> np.ndarray:
        """(4, 4) ``T_world_cameralink``: REP-103 camera body frame (x fwd, y left, z up)."""
        return self.T_world_cam() @ T_CAM_CAMERALINK

    def render(self, with_segmentation: bool = False, lighting=None) -> Frame:
        """Render the current view: a :class:`Frame` of (H, W) images.

        ``lighting``: a :class:`~relaynav.sim.scene.Lighting` for this render instead of the
        scene's (e.g. a drifting light, :mod:`relaynav.sim.faults`)."""
        self._check_open()
        T = self.T_world_cam()
        s = self.scene
        rgb, depth_m, segmentation = render_view(
            self._client, self.renderer_name, self.width, self.height, view_matrix(T, self._client),
            self._projection, s.lighting if lighting is None else lighting, s.near_m, s.far_m, with_segmentation)
        return Frame(rgb, depth_m, T, segmentation)

    def scene_points_world(self, n: int, seed: int = 0):
        """Sample ``n`` textured points visible from the HOME view (the "ideal" features).

        Returns ``(p_world, on_plane)``: (n, 3) world points [m] and an (n,) bool mask
        (True on the reference plane, False on a block face). Uniform in the home image
        (8 px margin); analytic ray casting, no rendering.
        """
        return sample_visible_points(self.scene, self.scene.T_world_home_cam, self.K,
                                     self.width, self.height, n, seed)

    # ------------------------------------------------------------------ joints

    @property
    def joint_limits(self) -> np.ndarray:
        """(6, 2) [lower, upper] joint limits [rad]; (0, 2) for the free camera."""
        return self._limits if self._arm is not None else np.zeros((0, 2))

    @property
    def joint_velocity_limits(self) -> np.ndarray:
        """(6,) joint speed limits [rad/s]; (0,) for the free camera."""
        return self._vmax if self._arm is not None else np.zeros(0)

    def joint_positions(self) -> np.ndarray:
        """(6,) joint angles [rad] (joints 1..6 of the URDF); (0,) for the free camera."""
        self._check_open()
        if self._arm is None:
            return np.zeros(0)
        states = pb.getJointStates(self._arm, XARM6_JOINTS, physicsClientId=self._client)
        return np.array([s[0] for s in states])

    def normalized_joints(self, q: np.ndarray | None = None) -> np.ndarray:
        """(6,) joints mapped to [-1, 1]: -1 at the lower limit, 0 mid-range, 1 at the upper."""
        q = self.joint_positions() if q is None else np.asarray(q, dtype=float)
        if self._arm is None:
            return np.zeros(0)
        return normalized_joints(q, self._limits)

    def joint_margin(self, q: np.ndarray | None = None) -> float:
        """min over joints of ``1 - |normalized|``: 0 at a limit, 1 mid-range (1 for free)."""
        if self._arm is None:
            return 1.0
        return joint_margin(self.joint_positions() if q is None else q, self._limits)

    def at_joint_limit(self, tol: float = 1e-3) -> bool:
        """True if some joint is within ``tol`` [rad] of one of its limits."""
        if self._arm is None:
            return False
        q = self.joint_positions()
        return bool(np.any((q - self._limits[:, 0] < tol) | (self._limits[:, 1] - q < tol)))

    def in_self_collision(self, distance_m: float = 0.001) -> bool:
        """True if two non-adjacent arm links are closer than ``distance_m`` (or overlap)."""
        self._check_open()
        if self._arm is None:
            return False
        links = range(-1, XARM6_FLANGE_LINK + 1)   # -1 = base, 0 = link_base, ...
        for a in links:
            for b in links:
                if b <= a + 1:
                    continue
                if pb.getClosestPoints(self._arm, self._arm, distance_m, linkIndexA=a,
                                       linkIndexB=b, physicsClientId=self._client):
                    return True
        return False

    def set_joint_positions(self, q_rad: np.ndarray) -> None:
        """Set the six joints [rad] directly (xarm6 only); raises if outside the limits."""
        self._check_open()
        if self._arm is None:
            raise SimulationError("the free camera has no joints")
        q = np.asarray(q_rad, dtype=float)
        if q.shape != (6,) or not np.all(np.isfinite(q)):
            raise InputError(f"q_rad must be a finite (6,) vector, got {q!r}")
        lo, hi = self._limits[:, 0], self._limits[:, 1]
        bad = np.nonzero((q < lo) | (q > hi))[0]
        if bad.size:
            raise SimulationError(f"joint(s) {(bad + 1).tolist()} outside their limits: q = "
                                  f"{np.round(q, 4).tolist()}, limits = {self._limits.tolist()}")
        self._set_q(q)

    def _set_q(self, q: np.ndarray, qdot: np.ndarray | None = None) -> None:
        set_joints(self._client, self._arm, q, qdot)

    def _jacobian(self, q: np.ndarray) -> np.ndarray:
        """(6, 6) world-frame Jacobian [Jv; Jw] of the camera origin; joints already at ``q``."""
        return camera_jacobian(self._client, self._arm, q)

    # ------------------------------------------------------------------ motion

    def set_camera_pose(self, T_world_cam: np.ndarray) -> None:
        """Move the camera to ``T_world_cam`` (4, 4).

        Free camera: exact. xarm6: damped Gauss-Newton refinement on the Jacobian from
        three starts (the current joints, the down-looking seed configuration, PyBullet's
        IK answer); of the solutions within the joint limits that reach the pose, keeps
        the one with the largest :meth:`joint_margin` (joints 1, 4, 6 wrapped into
        (-pi, pi]), so the result does not depend on where the arm was. Self-collision is
        not checked here (see :meth:`in_self_collision`).

        Raises :class:`SimulationError` (and leaves the arm where it was) if no solution
        within the joint limits reaches 0.5 mm and 0.05 deg.
        """
        self._check_open()
        T_target = check_pose(T_world_cam, "T_world_cam")
        if self._arm is None:
            self._T_world_cam = T_target.copy()
            return
        q0 = self.joint_positions()
        ik_start = pybullet_ik_start(self._client, self._arm, T_target)   # from the joints at q0
        seed = np.array(XARM6_SEED_Q_RAD)
        seed[5] = q0[5]
        best, failures = most_centred_solution(
            (self._refine_ik(start, T_target) for start in (q0, seed, ik_start)), self._limits)
        if best is None:
            self._set_q(q0)
            p = np.round(T_target[:3, 3], 4).tolist()
            raise SimulationError(f"camera pose at {p} m (optical axis "
                                  f"{np.round(T_target[:3, 2], 3).tolist()}) is unreachable by the "
                                  f"xArm6 from any of 3 IK starts: {'; '.join(failures)} (need < "
                                  f"{IK_MAX_POSITION_ERROR_M * 1e3} mm, < {IK_MAX_ANGLE_ERROR_DEG} deg,"
                                  f" within limits)")
        self._set_q(np.clip(best, self._limits[:, 0], self._limits[:, 1]))

    def _refine_ik(self, q: np.ndarray, T_target: np.ndarray, iterations: int = 100):
        """Damped Gauss-Newton on the camera pose (damping 1e-6); a joint past a limit goes
        round by a full turn when that lands inside, else it is clipped. Leaves the arm at
        the answer's joints."""
        def fk(q_rad):
            self._set_q(q_rad)
            return self.T_world_cam()

        return solve_damped_ik(fk, self._jacobian, T_target, q, self._limits, damping=1e-6,
                               limit_policy="wrap", iterations=iterations, tol=1e-8)

    def apply_camera_twist(self, twist_cam: np.ndarray, dt_s: float) -> TwistResult:
        """Move the camera for ``dt_s`` [s] at ``twist_cam = (v, w)`` (6,) [m/s, rad/s].

        The twist is the camera's velocity expressed in the camera frame (v: velocity of
        the optical centre). Free camera: exact, ``T <- T @ exp(twist dt)``. xarm6: the
        twist is rotated into the world frame, ``qdot = J^+ twist_world`` with a damped
        pseudo-inverse of the camera-origin Jacobian (damping only near singularities),
        scaled as a whole to the joint speed limits, and integrated by one kinematic step
        ``q += qdot dt``; a joint that would pass a limit stops at it.
        """
        self._check_open()
        xi = np.asarray(twist_cam, dtype=float)
        if xi.shape != (6,) or not np.all(np.isfinite(xi)):
            raise InputError(f"twist_cam must be a finite (6,) vector (v, w), got {xi!r}")
        if not dt_s > 0:
            raise InputError(f"dt_s must be > 0, got {dt_s}")
        if self._arm is None:
            self._T_world_cam = self._T_world_cam @ se3_exp(xi, dt_s)
            return TwistResult(self._T_world_cam.copy(), np.zeros(0), 1.0, False, False, np.nan)
        n_sub = max(1, int(np.ceil(dt_s / self.control_period_s - 1e-9)))
        h = dt_s / n_sub
        lo, hi = self._limits[:, 0], self._limits[:, 1]
        q_start = q = self.joint_positions()
        scale, saturated, sigma_min = 1.0, False, np.inf
        for _ in range(n_sub):
            # Midpoint rule: solve qdot at q, take half a step, and use the qdot solved
            # there for the whole step (the twist is constant in the moving camera frame).
            qdot, s1, sigma1 = self._joint_velocity(q, xi)
            self._set_q(np.clip(q + qdot * h / 2, lo, hi))
            qdot, s2, sigma2 = self._joint_velocity(self.joint_positions(), xi)
            s, sigma = min(s1, s2), min(sigma1, sigma2)
            q_new = q + qdot * h
            hit = (q_new < lo) | (q_new > hi)
            saturated |= bool(np.any(hit))
            q_new = np.clip(q_new, lo, hi)
            self._set_q(q_new, (q_new - q) / h)
            q, scale, sigma_min = q_new, min(scale, s), min(sigma_min, sigma)
        qdot_applied = (q - q_start) / dt_s
        self._set_q(q, qdot_applied)
        return TwistResult(self.T_world_cam(), qdot_applied, scale, scale < 1.0, saturated,
                           float(sigma_min))

    def _joint_velocity(self, q: np.ndarray, twist_cam: np.ndarray):
        """(qdot (6,) [rad/s], velocity scale <= 1, sigma_min of J) for a camera twist.

        Expects the joints already set to ``q``.
        """
        R = self.T_world_cam()[:3, :3]
        twist_world = np.concatenate([R @ twist_cam[:3], R @ twist_cam[3:]])
        U, S, Vt = np.linalg.svd(self._jacobian(q))
        # Damped least squares with damping switched on only below sigma_min = eps
        # (Maciejewski & Klein): exact pseudo-inverse in the well-conditioned workspace.
        eps, lam_max = 0.02, 0.02
        lam2 = 0.0 if S[-1] >= eps else (1 - (S[-1] / eps) ** 2) * lam_max ** 2
        qdot = Vt.T @ ((S / (S ** 2 + lam2)) * (U.T @ twist_world))
        ratio = float(np.max(np.abs(qdot) / self._vmax))
        scale = 1.0 if ratio <= 1.0 else 1.0 / ratio
        return qdot * scale, scale, float(S[-1])
