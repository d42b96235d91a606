"""The plane's metric distance from the camera's own displacement
(:mod:`relaynav.geometry.plane_distance`), against synthetic views of the plane ``z = 0`` with
known poses: the truth is the reference camera's height above the plane."""

import numpy as np
import pytest

from relaynav.errors import DegenerateGeometryError, InputError
from relaynav.geometry.camera import intrinsics_from_fov, make_pose, project_points
from relaynav.geometry.plane_distance import (
    camera_centres_over_distance,
    plane_distance_from_motion,
    plane_distance_from_translation,
    plane_distance_ratio,
    plane_in_view,
)
from relaynav.geometry.rotations import matrix_from_rotvec_deg
from relaynav.geometry.synthetic import plane_collineations

K = intrinsics_from_fov(640, 480, 60.0)
SIZE = (640, 480)


def _looking_down(centre, rotvec_deg):
    """A camera at ``centre`` looking down at the plane z = 0 (optical axis -z), turned by
    ``rotvec_deg`` in its own frame."""
    R_down = np.diag([1.0, -1.0, -1.0])  # x right, y and z flipped: z points down at the plane
    return make_pose(R_down @ matrix_from_rotvec_deg(rotvec_deg), centre)


def _probe(T_start, steps_m):
    """Poses translated from ``T_start`` along its own optical axis by each of ``steps_m`` (m)."""
    out = []
    for s in steps_m:
        T = T_start.copy()
        T[:3, 3] = T_start[:3, 3] + s * T_start[:3, 2]
        out.append(T)
    return out


def _scene(d_ref=0.8):
    T_ref = _looking_down([0.02, -0.01, d_ref], [0.0, 0.0, 0.0])
    # the probe starts far from the reference: 10 deg tilt, 90 deg roll, 0.2 m off
    T_start = _looking_down([0.15, 0.1, 0.65], [8.0, -6.0, 90.0])
    views = _probe(T_start, np.linspace(-0.04, 0.0, 9))
    # the plane's normal in the reference frame, towards the plane (n^T X = d for its points)
    n_ref = T_ref[:3, :3].T @ np.array([0.0, 0.0, -1.0])
    return T_ref, views, n_ref


def _robot_frame(views, seed=3):
    """The same poses in another world frame (a robot's base, rotated and shifted): only
    distances between camera centres may matter."""
    rng = np.random.default_rng(seed)
    T_base_world = make_pose(matrix_from_rotvec_deg(rng.uniform(-90, 90, 3)), rng.uniform(-1, 1, 3))
    return np.array([T_base_world @ T for T in views])


def test_exact_collineations_give_the_reference_distance():
    T_ref, views, n_ref = _scene(0.8)
    G = plane_collineations(K, SIZE, [T_ref, *views])
    est = plane_distance_from_motion(G, K, _robot_frame(views), n_ref)
    assert est.d_m == pytest.approx(0.8, rel=1e-6)
    assert est.n_views == 9 and est.n_rejected == 0
    assert est.baseline_m == pytest.approx(0.02, rel=1e-6)
    assert est.std_m < 1e-6
    # the image share: camera centres in the reference frame over d, against the truth
    c_true = np.array([(np.linalg.inv(T_ref) @ T)[:3, 3] for T in views]) / 0.8
    assert np.allclose(camera_centres_over_distance(G, K, n_ref), c_true, atol=1e-7)
    # the normal's sign only mirrors the centres: the same distance
    assert plane_distance_from_motion(G, K, _robot_frame(views), -n_ref).d_m == pytest.approx(0.8, rel=1e-6)


def test_noisy_collineations_stay_within_3_percent_and_the_std_covers_the_error():
    """0.3 px of noise on 60 plane points per view, a 4 cm probe at 0.6 m, 21 views: 20 draws
    (their spread: 0.8 %)."""
    T_ref, views, n_ref = _scene(0.8)
    views = _probe(views[-1], np.linspace(-0.04, 0.0, 21))
    errs, z = [], []
    for seed in range(20):
        G = plane_collineations(K, SIZE, [T_ref, *views], rng=np.random.default_rng(seed), noise_px=0.3)
        est = plane_distance_from_motion(G, K, _robot_frame(views, seed), n_ref)
        errs.append(est.d_m / 0.8 - 1)
        z.append((est.d_m - 0.8) / est.std_m)
    assert np.max(np.abs(errs)) < 0.03
    assert abs(np.mean(errs)) < 0.005  # no bias (fitting the robot to the images shrank d by 1.5 %)
    # the fit's 1-sigma is of the right size: the normalized errors' spread near 1
    assert 0.5 < np.std(z) < 2.0


def test_an_outlier_view_is_dropped():
    T_ref, views, n_ref = _scene(0.8)
    G = np.array(plane_collineations(K, SIZE, [T_ref, *views]))
    G[4] = G[4] @ np.array([[1.0, 0.0, 15.0], [0.0, 1.0, -10.0], [0.0, 0.0, 1.0]])  # a wrong collineation
    est = plane_distance_from_motion(G, K, _robot_frame(views), n_ref)
    assert est.n_rejected == 1 and est.d_m == pytest.approx(0.8, rel=1e-6)


def test_a_rotation_about_the_camera_centre_is_refused():
    T_ref, views, n_ref = _scene(0.8)
    turn = [T @ make_pose(matrix_from_rotvec_deg([a, 0.0, 0.0]), np.zeros(3)) for T, a in
            zip([views[-1]] * 5, [0.0, 2.0, 4.0, 6.0, 8.0])]
    G = plane_collineations(K, SIZE, [T_ref, *turn])
    with pytest.raises(DegenerateGeometryError, match="did not translate"):
        plane_distance_from_motion(G, K, np.array(turn), n_ref)


def test_bad_inputs_are_named():
    T_ref, views, n_ref = _scene(0.8)
    G = np.array(plane_collineations(K, SIZE, [T_ref, *views]))
    with pytest.raises(InputError, match="same number of views"):
        plane_distance_from_motion(G[:5], K, np.array(views), n_ref)
    with pytest.raises(InputError, match="at least 3"):
        plane_distance_from_motion(G[:2], K, np.array(views[:2]), n_ref)
    with pytest.raises(InputError, match="normal_ref"):
        plane_distance_from_motion(G, K, np.array(views), np.zeros(3))
    bad = np.array(views)
    bad[0, 0, 3] = np.nan
    with pytest.raises(InputError, match="T_world_cam"):
        plane_distance_from_motion(G, K, bad, n_ref)
    # the robot moved, the images did not: no distance fits
    with pytest.raises(DegenerateGeometryError, match="no translation"):
        plane_distance_from_motion(np.repeat(G[:1], 9, axis=0), K, np.array(views), n_ref)


def test_the_distance_ratio_of_another_view():
    """A view 0.65 m above the plane, tilted 10 deg, against the reference 0.8 m above: the
    plane's distance from it (along its normal: the height) over the reference's."""
    T_ref, views, _ = _scene(0.8)
    G = plane_collineations(K, SIZE, [T_ref, views[-1]])[0]
    assert plane_distance_ratio(G, K) == pytest.approx(0.65 / 0.8, rel=1e-9)
    assert plane_distance_ratio(-3.0 * G, K) == pytest.approx(0.65 / 0.8, rel=1e-9)  # any scale and sign
    with pytest.raises(InputError, match="G must be"):
        plane_distance_ratio(np.eye(2), K)


def _strip_probe(noise_px, seed, turn_deg=0.0):
    """45 plane points in a 130 px strip at the right border of a view 0.4 m above the plane
    (tilted 13 deg), a 4 cm probe back along its optical axis and forward again (29 views);
    the reference image is the mean of 12 noisy frames at rest, as the servo's hold."""
    T0 = _looking_down([0.1, 0.05, 0.40], [10.0, -8.0, 100.0])
    steps = np.concatenate([np.linspace(-0.04, 0.0, 15), np.linspace(0.0, -0.04, 15)[1:]])
    # an arm that also turns its camera a little as it translates (up to turn_deg at 4 cm)
    views = [T @ make_pose(matrix_from_rotvec_deg([turn_deg * z / 0.04, 0.1 * turn_deg * z / 0.04, 0.0]), np.zeros(3))
             for z, T in zip(steps, _probe(T0, steps))]
    rng = np.random.default_rng(seed)
    x0 = np.column_stack([rng.uniform(500, 630, 45), rng.uniform(20, 460, 45)])
    rays = np.column_stack([x0, np.ones(45)]) @ np.linalg.inv(K).T @ T0[:3, :3].T
    P = T0[:3, 3] + (-T0[2, 3] / rays[:, 2])[:, None] * rays
    hold = np.mean([x0 + noise_px * rng.normal(size=x0.shape) for _ in range(12)], axis=0)
    xv = np.array([project_points(K, T, P)[0] + noise_px * rng.normal(size=x0.shape) for T in views])
    n0 = T0[:3, :3].T @ np.array([0.0, 0.0, -1.0])
    return hold, xv, n0, T0, np.array(views)


def test_a_translation_probe_gives_the_distance_of_its_start():
    """Exact: the view's height above the plane; 0.5 px of noise on the strip: within 1 %
    over 10 draws, where the general decomposition of each view's collineation from a goal
    image spreads by ~4 % (measured)."""
    hold, xv, n0, T0, views = _strip_probe(0.0, 0)
    robot = _robot_frame(np.concatenate([T0[None], views]))  # the poses in a robot's base frame
    est = plane_distance_from_translation(hold, xv, K, n0, robot[0], robot[1:])
    assert est.d_m == pytest.approx(0.40, rel=1e-9)
    assert est.baseline_m > 0 and est.std_m < 1e-9
    errs = []
    for seed in range(10):
        hold, xv, n0, T0, views = _strip_probe(0.5, seed)
        est = plane_distance_from_translation(hold, xv, K, n0, T0, views)
        errs.append(est.d_m / 0.40 - 1)
    assert np.max(np.abs(errs)) < 0.01


def test_a_translation_probe_without_translation_is_refused():
    hold, xv, n0, T0, views = _strip_probe(0.0, 0)
    with pytest.raises(DegenerateGeometryError, match="no translation"):
        plane_distance_from_translation(hold, xv, K, n0, T0, np.repeat(T0[None], len(xv), axis=0))
    with pytest.raises(InputError, match="x_views_px"):
        plane_distance_from_translation(hold, xv[:1], K, n0, T0, views[:1])


def test_the_plane_in_another_view():
    """The normal in the view's frame and the distance ratio, against the poses."""
    T_ref, views, n_ref = _scene(0.8)
    G = plane_collineations(K, SIZE, [T_ref, views[-1]])[0]
    n_view, ratio = plane_in_view(G, K, n_ref)
    assert np.allclose(n_view, views[-1][:3, :3].T @ np.array([0.0, 0.0, -1.0]), atol=1e-9)
    assert ratio == pytest.approx(0.65 / 0.8, rel=1e-9)


def test_a_probe_that_also_turns_a_little_is_measured_with_the_robot_s_rotation():
    """The camera turns by up to 0.25 deg while it translates (an arm damped near a
    singularity did, and the distance read as from a pure translation was 8 % off,
    measured on the xArm6): with the rotation the robot reports the distance is exact."""
    hold, xv, n0, T0, views = _strip_probe(0.0, 0, turn_deg=0.25)
    assert plane_distance_from_translation(hold, xv, K, n0, T0, views).d_m == pytest.approx(0.40, rel=1e-9)
