"""PyBullet simulator: intrinsics, depth, features, kinematics, reachability.

Ground truth is independent of the code under test: known 3D markers and their rendered
centroids for K, the analytic plane for depth, scipy's matrix exponential for twists,
the URDF's published limits for the joints.
"""

from __future__ import annotations

import cv2
import numpy as np
import pybullet as pb
import pytest
from scipy.linalg import expm

import relaynav.sim.renderer as renderer_module
from relaynav.errors import InputError, SimulationError
from relaynav.geometry.se3 import pose_error, quat_xyzw_from_matrix
from relaynav.sim import Simulator, load_scene
from relaynav.sim.arm import T_LINK6_CAM


def _egl_available() -> bool:
    try:
        Simulator("poster-wall", robot="free", renderer="egl", width=32, height=24).close()
        return True
    except SimulationError:
        return False


RENDERERS = ["tiny"] + (["egl"] if _egl_available() else [])


def _hat6(xi):
    v, w = xi[:3], xi[3:]
    M = np.zeros((4, 4))
    M[:3, :3] = [[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]]
    M[:3, 3] = v
    return M


def _rot_z(deg):
    a = np.deg2rad(deg)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])


@pytest.fixture(scope="module")
def arm():
    with Simulator("poster-wall", robot="xarm6", renderer="tiny", width=320, height=240) as sim:
        yield sim


@pytest.fixture()
def arm_home(arm):
    arm.set_camera_pose(arm.scene.T_world_home_cam)
    return arm


# ------------------------------------------------------------------ rendering

@pytest.mark.parametrize("renderer", RENDERERS)
@pytest.mark.parametrize("size", [(640, 480), (320, 240)])
def test_K_matches_rendered_marker_centroids(renderer, size):
    """Thin squares at known 3D points, fronto-parallel and turned 29 deg from the pixel
    grid (so the binary centroid averages out pixel quantization)."""
    W, H = size
    with Simulator("poster-wall", robot="free", renderer=renderer, width=W, height=H) as sim:
        T = sim.scene.T_world_home_cam
        f = 0.5 * H / np.tan(np.deg2rad(30))
        gu, gv = np.meshgrid(np.linspace(0.08, 0.92, 7) * W, np.linspace(0.08, 0.92, 5) * H)
        rng = np.random.default_rng(0)
        uv_guess = np.column_stack([gu.ravel(), gv.ravel()]) + rng.uniform(-3, 3, (35, 2))
        z = rng.uniform(0.2, 0.4, 35)
        p_cam = np.column_stack([(uv_guess - [W / 2, H / 2]) / f * z[:, None], z])
        p_world = p_cam @ T[:3, :3].T + T[:3, 3]
        q = quat_xyzw_from_matrix(T[:3, :3] @ _rot_z(29))
        ids = []
        for p, zi in zip(p_world, z):
            side = 0.04 * W / f * zi
            shape = pb.createVisualShape(pb.GEOM_BOX, halfExtents=[side / 2, side / 2, 1e-5],
                                         rgbaColor=[1, 0, 0, 1], physicsClientId=sim.client_id)
            ids.append(pb.createMultiBody(0, -1, shape, p.tolist(), q,
                                          physicsClientId=sim.client_id))
        frame = sim.render(with_segmentation=True)
        centroids = []
        for i in ids:
            ys, xs = np.nonzero(frame.segmentation == i)
            assert xs.size > 20
            centroids.append([xs.mean(), ys.mean()])
        # Projection with sim.K, by hand (pinhole, OpenCV pixel convention).
        x = (p_world - T[:3, 3]) @ T[:3, :3]
        x_px = (x / x[:, 2:]) @ sim.K.T
        err = np.linalg.norm(np.array(centroids) - x_px[:, :2], axis=1)
        assert err.max() < 0.5 and err.mean() < 0.1, (renderer, err.mean(), err.max())
        assert sim.K[0, 0] == pytest.approx(f) and sim.K[1, 1] == pytest.approx(f)


@pytest.mark.parametrize("renderer", RENDERERS)
def test_depth_matches_the_analytic_plane(renderer):
    with Simulator("poster-wall", robot="free", renderer=renderer, width=320, height=240) as sim:
        s = sim.scene
        # A tilted, rolled view so depth varies across the image.
        R = s.T_world_home_cam[:3, :3] @ expm(_hat6(np.r_[0, 0, 0, 0.25, -0.15, 0.5]))[:3, :3]
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, s.T_world_home_cam[:3, 3] + [0.03, -0.02, 0.05]
        sim.set_camera_pose(T)
        frame = sim.render(with_segmentation=True)
        assert frame.rgb.shape == (240, 320, 3) and frame.rgb.dtype == np.uint8
        assert frame.depth_m.shape == (240, 320) and frame.depth_m.dtype == np.float32
        np.testing.assert_allclose(frame.T_world_cam, T)
        # Analytic: plane n.p = n.p0 in the camera frame; pixel ray m = K^-1 (u, v, 1).
        n_cam = R.T @ s.plane_normal_world
        offset = n_cam @ (R.T @ (s.plane_point_world - T[:3, 3]))
        u, v = np.meshgrid(np.arange(320), np.arange(240))
        m = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(sim.K).T
        depth_true = offset / (m @ n_cam)
        on_plane = cv2.erode((frame.segmentation == sim.plane_body_id).astype(np.uint8),
                             np.ones((3, 3), np.uint8)).astype(bool)
        assert on_plane.mean() > 0.5
        err = np.abs(frame.depth_m[on_plane] - depth_true[on_plane])
        assert err.max() < 1e-3, err.max()


@pytest.mark.parametrize("renderer", RENDERERS)
def test_harris_corners_cover_the_home_view(renderer):
    with Simulator("poster-wall", robot="free", renderer=renderer) as sim:
        gray = cv2.cvtColor(sim.render().rgb, cv2.COLOR_RGB2GRAY)
        s, K, T = sim.scene, sim.K, sim.T_world_cam()
    # The texture lands where the scene says (u along plane_u, file's top row at +v):
    # cast each pixel's ray onto the plane and sample the texture file there.
    u, v = np.meshgrid(np.arange(640), np.arange(480))
    d = (np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T) @ T[:3, :3].T
    t = ((s.plane_point_world - T[:3, 3]) @ s.plane_normal_world) / (d @ s.plane_normal_world)
    p = T[:3, 3] + t[..., None] * d - s.plane_point_world
    texture = cv2.imread(str(s.plane_texture_path), cv2.IMREAD_GRAYSCALE)
    n_px = texture.shape[0]
    col = ((p @ s.plane_u_world) / s.plane_size_m[0] + 0.5) * n_px - 0.5
    row = (0.5 - (p @ s.plane_v_world) / s.plane_size_m[1]) * n_px - 0.5
    expected = cv2.remap(texture, col.astype(np.float32), row.astype(np.float32), cv2.INTER_AREA)
    assert np.corrcoef(expected.ravel(), gray.ravel())[0, 1] > 0.9
    corners = cv2.goodFeaturesToTrack(gray, 2000, 0.001, 5).reshape(-1, 2)
    assert len(corners) > 150
    # "All over": every cell of a 4x4 grid has corners.
    cells = np.histogram2d(corners[:, 0], corners[:, 1], bins=4, range=[[0, 640], [0, 480]])[0]
    assert cells.min() >= 10, cells


def test_scene_points_agree_with_rendered_depth_and_segmentation():
    with Simulator("relief-blocks", robot="free", renderer=RENDERERS[-1], width=320,
                   height=240) as sim:
        p, on_plane = sim.scene_points_world(300, seed=1)
        assert 0.2 < np.mean(~on_plane) < 0.8
        frame = sim.render(with_segmentation=True)
        x = (p - frame.T_world_cam[:3, 3]) @ frame.T_world_cam[:3, :3]
        x_px = (x / x[:, 2:]) @ sim.K.T
        iu, iv = np.round(x_px[:, 0]).astype(int), np.round(x_px[:, 1]).astype(int)
        depth_err = np.abs(frame.depth_m[iv, iu] - x[:, 2])
        # Points near a block silhouette may round onto the other surface: allow a few.
        assert np.mean(depth_err < 2e-3) > 0.95
        seg_plane = frame.segmentation[iv, iu] == sim.plane_body_id
        seg_block = np.isin(frame.segmentation[iv, iu], sim.block_body_ids)
        assert np.mean(np.where(on_plane, seg_plane, seg_block)) > 0.95


def test_auto_falls_back_to_tiny_and_egl_without_plugin_raises(monkeypatch):
    monkeypatch.setattr(renderer_module, "egl_plugin_path", lambda: None)
    with pytest.raises(SimulationError, match="EGL plugin"):
        Simulator("poster-wall", robot="free", renderer="egl", width=32, height=24)
    with Simulator("poster-wall", robot="free", renderer="auto", width=32, height=24) as sim:
        assert sim.renderer_name == "tiny"
        assert sim.K[0, 2] == 16.0 and sim.K[1, 2] == 11.0


def test_several_simulators_coexist():
    a = Simulator("poster-wall", robot="free", renderer="auto", width=64, height=48)
    if a.renderer_name == "egl":
        # One EGL client per process (the plugin shares state between clients): a second
        # "egl" is refused, "auto" falls back to the TinyRenderer with a warning.
        with pytest.raises(SimulationError, match="already in use"):
            Simulator("poster-wall", robot="free", renderer="egl", width=64, height=48)
        with pytest.warns(RuntimeWarning, match="EGL busy"):
            b = Simulator("relief-blocks", robot="free", renderer="auto", width=64, height=48)
    else:
        b = Simulator("relief-blocks", robot="free", renderer="auto", width=64, height=48)
    assert b.renderer_name == "tiny"
    c = Simulator("relief-blocks", robot="xarm6", renderer="tiny", width=64, height=48)
    assert len({a.client_id, b.client_id, c.client_id}) == 3
    img_a, img_b = a.render().rgb, b.render().rgb
    assert np.abs(img_a.astype(int) - img_b).mean() > 5     # different scenes
    np.testing.assert_array_equal(c.render().rgb, c.render().rgb)
    b.close()
    c.close()
    np.testing.assert_array_equal(a.render().rgb, img_a)    # a unaffected by the others
    a.close()
    with pytest.raises(SimulationError, match="closed"):
        a.render()
    # Once closed, EGL is free again.
    with Simulator("poster-wall", robot="free", renderer="auto", width=32, height=24) as d:
        assert d.renderer_name == RENDERERS[-1]


# ------------------------------------------------------------------ kinematics

def test_home_is_reachable_with_joint_margin(arm_home):
    dp, da = pose_error(arm_home.scene.T_world_home_cam, arm_home.T_world_cam())
    assert dp < 5e-4 and da < 0.05
    assert arm_home.joint_margin() > 0.2
    assert not arm_home.at_joint_limit(0.01)
    assert not arm_home.in_self_collision()


def test_joint_limits_and_normalization(arm_home):
    # xArm6 URDF limits (rad), written out independently of the code.
    expected = [[-6.2832, 6.2832], [-2.0590, 2.0944], [-3.9270, 0.1920],
                [-6.2832, 6.2832], [-1.6930, 3.1416], [-6.2832, 6.2832]]
    np.testing.assert_allclose(arm_home.joint_limits, expected, atol=1e-3)
    np.testing.assert_allclose(arm_home.joint_velocity_limits, 3.14)
    lo, hi = arm_home.joint_limits.T
    np.testing.assert_allclose(arm_home.normalized_joints(lo), -1)
    np.testing.assert_allclose(arm_home.normalized_joints(hi), 1)
    np.testing.assert_allclose(arm_home.normalized_joints((lo + hi) / 2), 0, atol=1e-12)
    assert arm_home.joint_margin((lo + hi) / 2) == pytest.approx(1)
    q = (lo + hi) / 2
    q[2] = lo[2] + 0.25 * (hi[2] - lo[2])                      # normalized -0.5
    assert arm_home.joint_margin(q) == pytest.approx(0.5)
    # At a limit.
    q = arm_home.joint_positions()
    q[2] = hi[2]
    arm_home.set_joint_positions(q)
    assert arm_home.at_joint_limit(1e-3) and arm_home.joint_margin() == pytest.approx(0, abs=1e-9)
    with pytest.raises(SimulationError, match=r"joint\(s\) \[3\] outside"):
        arm_home.set_joint_positions(q + [0, 0, 0.1, 0, 0, 0])


def test_self_collision_detected_when_folded(arm_home):
    # Elbow stretched up, shoulder back, wrist folded: the forearm meets link 1.
    arm_home.set_joint_positions([0.0, -2.0, 0.19, 0.0, -1.6, 0.0])
    assert arm_home.in_self_collision()


def test_camera_frames_are_consistent(arm_home):
    T_cam = arm_home.T_world_cam()
    np.testing.assert_allclose(arm_home.T_world_link6() @ T_LINK6_CAM, T_cam, atol=1e-12)
    # Camera 6 cm out along the flange's z, which is the optical axis.
    np.testing.assert_allclose(T_cam[:3, 3] - arm_home.T_world_link6()[:3, 3],
                               0.06 * T_cam[:3, 2], atol=1e-9)
    link = arm_home.camera_link_pose()
    np.testing.assert_allclose(link[:3, 0], T_cam[:3, 2], atol=1e-12)    # x forward
    np.testing.assert_allclose(link[:3, 1], -T_cam[:3, 0], atol=1e-12)   # y left
    np.testing.assert_allclose(link[:3, 3], T_cam[:3, 3])


def test_twist_follows_the_exponential_map(arm_home):
    xi = np.array([0.02, -0.015, 0.03, 0.1, -0.08, 0.2])    # m/s, rad/s, camera frame
    dt, n = 0.04, 40
    T0 = arm_home.T_world_cam()
    for _ in range(n):
        result = arm_home.apply_camera_twist(xi, dt)
        assert not result.clipped and not result.saturated
    T_true = T0 @ expm(_hat6(xi) * dt * n)
    dp, da = pose_error(T_true, arm_home.T_world_cam())
    assert np.linalg.norm(T_true[:3, 3] - T0[:3, 3]) > 0.04   # it did move (5 cm, 22 deg)
    assert dp < 1e-3 and da < 0.1, (dp, da)
    np.testing.assert_allclose(result.T_world_cam, arm_home.T_world_cam())
    assert result.qdot_rad_s.shape == (6,) and result.jacobian_min_singular_value > 0.02


def test_fast_twist_is_scaled_as_a_whole(arm_home):
    xi = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 8.0])            # 8 rad/s roll > 3.14 rad/s
    dt = 0.01
    T0 = arm_home.T_world_cam()
    result = arm_home.apply_camera_twist(xi, dt)
    assert result.clipped and 0 < result.velocity_scale < 1
    assert np.max(np.abs(result.qdot_rad_s)) == pytest.approx(3.14, rel=1e-6)
    # The camera moved along the commanded twist, only slower.
    T_true = T0 @ expm(_hat6(xi * result.velocity_scale) * dt)
    dp, da = pose_error(T_true, arm_home.T_world_cam())
    assert dp < 1e-5 and da < 1e-3


def test_free_camera_twist_is_exact():
    with Simulator("poster-wall", robot="free", renderer="tiny", width=32, height=24) as sim:
        xi = np.array([0.05, 0.02, -0.03, 0.4, -0.3, 1.2])
        T0 = sim.T_world_cam()
        for _ in range(10):
            result = sim.apply_camera_twist(xi, 0.1)
        np.testing.assert_allclose(sim.T_world_cam(), T0 @ expm(_hat6(xi)), atol=1e-12)
        assert result.qdot_rad_s.shape == (0,) and not result.clipped
        assert sim.joint_margin() == 1.0 and not sim.in_self_collision()
        assert sim.joint_limits.shape == (0, 2)


@pytest.mark.parametrize("roll_deg", [160.0, -160.0])
def test_roll_about_the_optical_axis_is_reachable(arm_home, roll_deg):
    T = arm_home.scene.T_world_home_cam.copy()
    T[:3, :3] = T[:3, :3] @ _rot_z(roll_deg)
    arm_home.set_camera_pose(T)
    dp, da = pose_error(T, arm_home.T_world_cam())
    assert dp < 5e-4 and da < 0.05
    assert arm_home.joint_margin() > 0.2 and not arm_home.in_self_collision()


def test_unreachable_pose_raises_and_leaves_the_arm(arm_home):
    q0 = arm_home.joint_positions()
    T = arm_home.scene.T_world_home_cam.copy()
    T[:3, 3] = [1.5, 0.0, 0.5]                                  # 1.5 m: beyond the 0.7 m reach
    with pytest.raises(SimulationError, match="unreachable"):
        arm_home.set_camera_pose(T)
    np.testing.assert_allclose(arm_home.joint_positions(), q0)


def test_bad_inputs_raise(arm_home):
    with pytest.raises(InputError):
        arm_home.apply_camera_twist(np.zeros(5), 0.01)
    with pytest.raises(InputError):
        arm_home.apply_camera_twist(np.zeros(6), 0.0)
    with pytest.raises(InputError, match="rotation"):
        arm_home.set_camera_pose(np.diag([1.0, 1.0, 2.0, 1.0]))
    with pytest.raises(InputError):
        Simulator("poster-wall", robot="ur5")
    with pytest.raises(SimulationError, match="available scenes"):
        Simulator("nowhere")


def test_sweep_region_is_mostly_reachable(arm):
    s = arm.scene
    sw = s.sweep
    rng = np.random.default_rng(7)
    from relaynav.sim import sweep_pose
    failures, margins = 0, []
    for _ in range(25):
        T = sweep_pose(s, rng.uniform(*sw.offset_u_m), rng.uniform(*sw.offset_v_m),
                       rng.uniform(*sw.distance_m), rng.uniform(0, sw.tilt_max_deg),
                       rng.uniform(0, 360), rng.uniform(*sw.roll_deg))
        try:
            arm.set_camera_pose(T)
            margins.append(arm.joint_margin())
        except SimulationError:
            failures += 1
    assert failures <= 2 and min(margins) > 0.15


def test_load_scene_object_is_accepted():
    scene = load_scene("poster-wall")
    with Simulator(scene, robot="free", renderer="tiny", width=32, height=24) as sim:
        assert sim.scene is scene and sim.renderer_name == "tiny"
