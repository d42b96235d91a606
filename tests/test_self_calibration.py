"""Planar self-calibration against ground truth: a plane seen from a workspace sweep.

The camera of relaynav's default scene (640x480, vertical FOV 60 deg: fx = fy = 415.7,
cx = 319.5, cy = 239.5) views the plane z = 0 from 0.35-0.55 m, tilted up to 25 deg, any
roll; collineations from 60 projected points by normalized DLT (exact or with 0.5 px
noise on the points of both images). Starts are off by 50 % on every entry of K.
"""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from relaynav.errors import DegenerateGeometryError, InputError
from relaynav.geometry.camera import intrinsics_from_fov, make_pose
from relaynav.geometry.homography import fit_homography_dlt
from relaynav.geometry.self_calibration.planar import estimate_intrinsics_planar
from relaynav.geometry.self_calibration.view_graph import collineations_to_reference
from relaynav.geometry.synthetic import plane_collineations, sweep_pose

SIZE = (640, 480)
K_TRUE = intrinsics_from_fov(640, 480, 60)
F_TOL = 0.01   # relative, fx and fy
C_TOL = 3.0    # px, cx and cy


def off_by(K, signs, error=0.5):
    """K with fx, fy, cx, cy multiplied by 1 + sign * error."""
    K2 = np.array(K, dtype=float)
    for (i, j), s in zip([(0, 0), (1, 1), (0, 2), (1, 2)], signs):
        K2[i, j] *= 1 + s * error
    return K2


K_START = off_by(K_TRUE, (+1, -1, +1, -1))


def errors(K):
    """(relative fx, relative fy, cx px, cy px) errors against K_TRUE."""
    return np.array([K[0, 0] / K_TRUE[0, 0] - 1, K[1, 1] / K_TRUE[1, 1] - 1,
                     K[0, 2] - K_TRUE[0, 2], K[1, 2] - K_TRUE[1, 2]])


def within_tolerance(K):
    e = errors(K)
    return np.all(np.abs(e[:2]) < F_TOL) and np.all(np.abs(e[2:]) < C_TOL)


def sweep(m, seed, noise_px=0.0, **pose_kw):
    rng = np.random.default_rng(seed)
    poses = [sweep_pose(rng, **pose_kw) for _ in range(m + 1)]
    return plane_collineations(K_TRUE, SIZE, poses, rng, noise_px), poses


def collineations_of(poses, noise_px=0.0, seed=5):
    return plane_collineations(K_TRUE, SIZE, poses, np.random.default_rng(seed), noise_px)


# ----------------------------------------------------------------- recovery of K

@pytest.mark.parametrize("m", [5, 10, 50, 200])
def test_exact_collineations_recover_K_from_a_start_off_by_50_percent(m):
    G, _ = sweep(m, seed=m)
    starts = (K_START, off_by(K_TRUE, (-1, +1, -1, +1)), None) if m < 200 else (K_START,)
    for K_init in starts:
        res = estimate_intrinsics_planar(G, SIZE, K_init=K_init)
        assert np.allclose(res.K, K_TRUE, rtol=0, atol=1e-5), (m, res.K, res.message)
        assert res.converged and res.n_views == m + 1
        assert res.residual_rms < 1e-10
        assert res.inlier_views.all()


TABLE = []


@pytest.mark.parametrize("m,seeds", [(5, range(4)), (10, range(4)), (50, range(2)), (200, range(1))])
def test_noisy_collineations_table(m, seeds, capsys):
    """0.5 px on the points: 50 and 200 views must meet 1 % / 3 px; 5 and 10 are recorded.

    Every accepted estimate must lie within 4 reported standard deviations of the truth
    (the uncertainty is honest), or be refused.
    """
    for seed in seeds:
        G, _ = sweep(m, seed=1000 + seed, noise_px=0.5)
        try:
            res = estimate_intrinsics_planar(G, SIZE, K_init=K_START)
        except DegenerateGeometryError as exc:
            assert m <= 10, f"{m} views refused: {exc}"
            TABLE.append((m, seed, "refused", str(exc)[:60]))
            continue
        e = errors(res.K)
        px = np.array([e[0] * K_TRUE[0, 0], e[1] * K_TRUE[1, 1], e[2], e[3]])
        assert np.all(np.abs(px) < 4 * res.std + 1e-9), (m, seed, px, res.std)
        if m >= 50:
            assert within_tolerance(res.K), (m, seed, e)
        TABLE.append((m, seed, f"fx {100 * e[0]:+.2f} % fy {100 * e[1]:+.2f} % cx {e[2]:+.2f} "
                      f"cy {e[3]:+.2f} px  std {np.round(res.std, 2).tolist()}", ""))
    with capsys.disabled():
        for row in TABLE[-len(seeds):]:
            print(f"\n  views {row[0]:>3} seed {row[1]}: {row[2]} {row[3]}", end="")


def test_square_pixels_model():
    G, _ = sweep(10, seed=3)
    res = estimate_intrinsics_planar(G, SIZE, K_init=K_START, square_pixels=True)
    assert np.allclose(res.K, K_TRUE, atol=1e-5)
    assert res.K[0, 0] == res.K[1, 1] and res.std[0] == res.std[1]
    # Three collineations are enough for the 5 unknowns of this model (exact data).
    G3, _ = sweep(3, seed=4)
    res3 = estimate_intrinsics_planar(G3, SIZE, K_init=K_START, square_pixels=True)
    assert np.allclose(res3.K, K_TRUE, atol=1e-4)


def test_result_geometry_circular_point_and_plane_normal():
    G, poses = sweep(10, seed=7)
    res = estimate_intrinsics_planar(G, SIZE, K_init=K_START)
    omega = np.linalg.inv(res.K).T @ np.linalg.inv(res.K)
    assert abs(res.I0 @ omega @ res.I0) < 1e-9 * np.linalg.norm(omega)
    n_true = poses[0][:3, :3].T @ np.array([0.0, 0.0, 1.0])  # plane normal in camera 0
    assert abs(abs(n_true @ res.n_ref) - 1) < 1e-9
    assert res.std.shape == (4,) and res.start in ("K_init", "grid")


def test_invariant_to_scale_and_sign_of_the_collineations():
    G, _ = sweep(6, seed=8, noise_px=0.5)
    a = estimate_intrinsics_planar(G, SIZE, K_init=K_START)
    b = estimate_intrinsics_planar([-3.7 * g for g in G], SIZE, K_init=K_START)
    assert np.allclose(a.K, b.K, atol=1e-6)


def test_robust_loss_survives_10_percent_garbage_and_plain_least_squares_refuses():
    for m, seed in [(20, 0), (50, 1)]:
        G, _ = sweep(m, seed=2000 + seed, noise_px=0.5)
        rng = np.random.default_rng(seed)
        bad = rng.choice(m, m // 10, replace=False)
        for b in bad:  # a collineation fitted on wrong matches
            G[b] = fit_homography_dlt(rng.uniform([0, 0], SIZE, (30, 2)), rng.uniform([0, 0], SIZE, (30, 2)))
        res = estimate_intrinsics_planar(G, SIZE, K_init=K_START, robust_loss="soft_l1")
        assert within_tolerance(res.K), (m, errors(res.K), res.message)
        assert not res.inlier_views[bad].any()
        assert "rejected" in res.message
        # Without the robust loss the garbage makes K undetermined: refused, not wrong.
        with pytest.raises(DegenerateGeometryError, match="do not determine K"):
            estimate_intrinsics_planar(G, SIZE, K_init=K_START, robust_loss="linear")


# --------------------------------------------------------------- degenerate views

def _reference_pose(seed=11):
    return sweep_pose(np.random.default_rng(seed), max_tilt_deg=25)


def _fronto_parallel(rng, m):
    out = []
    for _ in range(m + 1):
        R = Rotation.from_euler("z", rng.uniform(0, 360), degrees=True).as_matrix() @ np.diag([1, -1, -1])
        out.append(make_pose(R, [*rng.uniform(-0.05, 0.05, 2), rng.uniform(0.35, 0.55)]))
    return out


def _translations_parallel(rng, m):
    T0 = _reference_pose()
    out = [T0]
    for _ in range(m):
        T = T0.copy()
        T[:2, 3] += rng.uniform(-0.05, 0.05, 2)
        out.append(T)
    return out


def _orbit_about_normal(rng, m):
    T0 = _reference_pose()
    out = [T0]
    for _ in range(m):
        Rz = Rotation.from_euler("z", rng.uniform(0, 360), degrees=True).as_matrix()
        out.append(make_pose(Rz @ T0[:3, :3], Rz @ T0[:3, 3] + [*rng.uniform(-0.03, 0.03, 2), 0.0]))
    return out


def _optical_axis_rotations(rng, m):
    T0 = _reference_pose()
    out = [T0]
    for _ in range(m):
        R = T0[:3, :3] @ Rotation.from_euler("z", rng.uniform(-90, 90), degrees=True).as_matrix()
        out.append(make_pose(R, T0[:3, 3]))
    return out


@pytest.mark.parametrize("noise_px", [0.0, 0.5])
@pytest.mark.parametrize("case", ["same_pose", "translations_parallel", "fronto_parallel",
                                  "orbit_about_normal", "optical_axis_rotations", "tilt_2deg"])
def test_degenerate_views_are_refused(case, noise_px):
    rng = np.random.default_rng(42)
    m = 12
    if case == "same_pose":
        poses = [_reference_pose()] * (m + 1)
    elif case == "tilt_2deg":
        poses = [sweep_pose(rng, max_tilt_deg=2.0) for _ in range(m + 1)]
    else:
        poses = globals()["_" + case](rng, m)
    G = collineations_of(poses, noise_px)
    for K_init in (K_START, None):
        with pytest.raises(DegenerateGeometryError, match="do not determine K: 1-sigma uncertainty"):
            estimate_intrinsics_planar(G, SIZE, K_init=K_init)


def test_same_pose_message_names_the_identity():
    G = collineations_of([_reference_pose()] * 8)
    with pytest.raises(DegenerateGeometryError, match="0 of 7 collineations move .* 7 are the identity"):
        estimate_intrinsics_planar(G, SIZE, K_init=K_START)


def test_too_few_views_are_refused_with_the_count():
    G2, _ = sweep(2, seed=1)   # 3 images
    with pytest.raises(DegenerateGeometryError, match=r"2 collineations \(3 images\).*6 unknowns.*at least 4"):
        estimate_intrinsics_planar(G2, SIZE, K_init=K_START)
    G3, _ = sweep(3, seed=1)   # 4 images: 6 equations, 6 unknowns, no redundancy
    with pytest.raises(DegenerateGeometryError, match="3 would determine the 6 unknowns exactly"):
        estimate_intrinsics_planar(G3, SIZE, K_init=K_START)
    with pytest.raises(DegenerateGeometryError, match="5 unknowns.*at least 3"):
        estimate_intrinsics_planar(G2, SIZE, square_pixels=True)


def test_few_degrees_of_freedom_do_not_give_overconfident_acceptance():
    """3 collineations, square pixels, noisy: 1 degree of freedom; refused or within 4 std."""
    for seed in range(4):
        G, _ = sweep(3, seed=300 + seed, noise_px=0.5)
        try:
            res = estimate_intrinsics_planar(G, SIZE, K_init=K_START, square_pixels=True)
        except DegenerateGeometryError:
            continue
        e = errors(res.K)
        assert abs(e[0]) * K_TRUE[0, 0] < 4 * res.std[0]


# --------------------------------------------------------------------- input checks

def test_input_errors():
    G, _ = sweep(5, seed=2)
    with pytest.raises(InputError, match="shape"):
        estimate_intrinsics_planar(np.zeros((5, 2, 3)), SIZE)
    with pytest.raises(InputError, match="singular"):
        estimate_intrinsics_planar([np.diag([1.0, 1.0, 0.0])] + G, SIZE)
    with pytest.raises(InputError, match="non-finite"):
        estimate_intrinsics_planar([np.full((3, 3), np.nan)] + G, SIZE)
    with pytest.raises(InputError, match="image_size"):
        estimate_intrinsics_planar(G, (640,))
    with pytest.raises(InputError, match="robust_loss"):
        estimate_intrinsics_planar(G, SIZE, robust_loss="l0")
    with pytest.raises(InputError, match="K_init"):
        estimate_intrinsics_planar(G, SIZE, K_init=np.eye(2))


# ------------------------------------------------------------------- view graphs

def test_collineations_to_reference_chains_a_view_graph():
    G, poses = sweep(6, seed=9)
    # Pairwise edges of a tree rooted anywhere: G_j_i = G_j_0 G_i_0^-1 (view 0 -> i is G[i-1]).
    G_i_0 = {0: np.eye(3), **{i + 1: g for i, g in enumerate(G)}}
    edges = {(0, 1): G_i_0[1], (1, 2): G_i_0[2] @ np.linalg.inv(G_i_0[1]),
             (3, 2): G_i_0[2] @ np.linalg.inv(G_i_0[3]),  # reversed edge: used through its inverse
             (2, 4): G_i_0[4] @ np.linalg.inv(G_i_0[2]), (0, 5): G_i_0[5], (5, 6): G_i_0[6] @ np.linalg.inv(G_i_0[5])}
    chained = collineations_to_reference(edges, reference=0)
    assert sorted(chained) == [1, 2, 3, 4, 5, 6]
    for v, Gv in chained.items():
        ref = G_i_0[v] / np.cbrt(np.linalg.det(G_i_0[v]))
        assert np.allclose(Gv, ref, atol=1e-9)
    res = estimate_intrinsics_planar([chained[v] for v in sorted(chained)], SIZE, K_init=K_START)
    assert np.allclose(res.K, K_TRUE, atol=1e-5)
    # Another reference: view 2 (the collineations then map view 2 to the others).
    chained2 = collineations_to_reference(edges, reference=2)
    assert np.allclose(chained2[0] @ chained[2], np.eye(3) * np.cbrt(np.linalg.det(chained2[0] @ chained[2])),
                       atol=1e-9)
    edges[(7, 8)] = np.eye(3)
    with pytest.raises(DegenerateGeometryError, match=r"\[7, 8\] are not connected"):
        collineations_to_reference(edges, reference=0)
    assert sorted(collineations_to_reference(edges, reference=0, require_all=False)) == [1, 2, 3, 4, 5, 6]
    with pytest.raises(InputError, match="reference view 99"):
        collineations_to_reference(edges, reference=99)


# ------------------------------------------------------ all pairs jointly

def _pair_graph(m, seed, noise_px, p_edge=0.15):
    """A random view graph of a sweep: pairwise collineations x_b ~ G x_a, true normals."""
    from relaynav.geometry.synthetic import plane_collineations as pc

    rng = np.random.default_rng(seed)
    poses = [sweep_pose(rng) for _ in range(m)]
    pairs = {}
    for a in range(m):
        for b in range(a + 1, m):
            if rng.random() < p_edge or b == a + 1:  # a chain keeps the graph connected
                pairs[(a, b)] = pc(K_TRUE, SIZE, [poses[a], poses[b]], rng, noise_px)[0]
    normals = {}
    for v, T in enumerate(poses):
        n = T[:3, :3].T @ np.array([0.0, 0.0, 1.0])  # the plane z = 0's normal in camera v
        normals[v] = n if n[2] > 0 else -n
    return pairs, normals


def test_all_pairs_refinement_is_exact_on_exact_collineations_and_finds_the_normals():
    from relaynav.geometry.self_calibration.all_pairs import refine_intrinsics_all_pairs, view_normals_from_pairs

    pairs, normals_true = _pair_graph(30, seed=21, noise_px=0.0)
    K0 = off_by(K_TRUE, (+1, -1, +1, -1), error=0.05)  # the start: a reference's estimate, a few % off
    start = view_normals_from_pairs(pairs, SIZE, K0)
    res = refine_intrinsics_all_pairs(pairs, SIZE, K0, start)
    assert np.allclose(res.K, K_TRUE, rtol=0, atol=1e-5)
    assert res.n_views == 30 and res.n_pairs == len(pairs)
    for v, n in res.normals.items():
        assert np.degrees(np.arccos(np.clip(n @ normals_true[v], -1, 1))) < 1e-4


def test_all_pairs_refinement_beats_one_chained_reference_on_noisy_pairs():
    """0.5 px noise, 60 views: the joint fit's error is within 3 sigma of its own
    uncertainty, and below the chained single-reference estimate's (averaged over seeds)."""
    from relaynav.geometry.self_calibration.all_pairs import refine_intrinsics_all_pairs, view_normals_from_pairs

    err_joint, err_chain = [], []
    for seed in range(3):
        pairs, _ = _pair_graph(60, seed=30 + seed, noise_px=0.5)
        chained = collineations_to_reference(pairs, reference=0)
        ref = estimate_intrinsics_planar(list(chained.values()), SIZE, K_init=K_START)
        res = refine_intrinsics_all_pairs(pairs, SIZE, ref.K, view_normals_from_pairs(pairs, SIZE, ref.K))
        e = errors(res.K) * np.array([K_TRUE[0, 0], K_TRUE[1, 1], 1, 1])  # px
        assert np.all(np.abs(e) < 3 * res.std + 1e-6), (e, res.std)
        err_joint.append(np.abs(e))
        err_chain.append(np.abs(errors(ref.K) * np.array([K_TRUE[0, 0], K_TRUE[1, 1], 1, 1])))
    assert np.mean(err_joint) < np.mean(err_chain)


def test_all_pairs_refinement_refuses_pure_translations_parallel_to_the_plane():
    from relaynav.geometry.self_calibration.all_pairs import refine_intrinsics_all_pairs

    rng = np.random.default_rng(4)
    T0 = _reference_pose()
    poses = _translations_parallel(rng, 8)
    pairs = {(a, a + 1): plane_collineations(K_TRUE, SIZE, [poses[a], poses[a + 1]], rng, 0.5)[0]
             for a in range(len(poses) - 1)}
    n = T0[:3, :3].T @ np.array([0.0, 0.0, 1.0])
    normals = {v: (n if n[2] > 0 else -n) for v in range(len(poses))}
    with pytest.raises(DegenerateGeometryError, match="do not determine K"):
        refine_intrinsics_all_pairs(pairs, SIZE, K_TRUE, normals)
    with pytest.raises(DegenerateGeometryError, match="at least 4"):
        refine_intrinsics_all_pairs(dict(list(pairs.items())[:3]), SIZE, K_TRUE, normals)


def test_fixed_principal_point_model_recovers_f_and_needs_fewer_views():
    """f alone (square pixels, principal point held at the true one): 3 unknowns with the
    normal, so 2 collineations (3 images) already over-determine it."""
    G, _ = sweep(2, seed=3, noise_px=0.0)
    pp = (K_TRUE[0, 2], K_TRUE[1, 2])
    res = estimate_intrinsics_planar(G, SIZE, K_init=K_START, square_pixels=True, principal_point=pp)
    assert res.fixed_principal_point and res.n_views == 3
    assert abs(res.K[0, 0] / K_TRUE[0, 0] - 1) < 1e-6 and res.K[0, 2] == pytest.approx(pp[0])
    assert res.std[2] == 0.0 and res.std[3] == 0.0
    G, _ = sweep(1, seed=3)
    with pytest.raises(DegenerateGeometryError, match="at least 2 collineations"):
        estimate_intrinsics_planar(G, SIZE, square_pixels=True, principal_point=pp)
    with pytest.raises(InputError, match="principal_point"):
        estimate_intrinsics_planar(G, SIZE, principal_point=(-5, 10))
