"""Scene files: loading, validation and the pure-geometry helpers (no PyBullet)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from relaynav.errors import SimulationError
from relaynav.sim.scene import (SCENES_DIR, TEXTURES_DIR, first_scene_points, hidden_by_blocks, list_scenes, load_scene,
                                sample_visible_points, sweep_pose)

SCENES = ("poster-wall", "relief-blocks")


def test_list_scenes_has_the_documented_scenes():
    assert set(SCENES) <= set(list_scenes())


@pytest.mark.parametrize("name", SCENES)
def test_scene_loads_and_is_consistent(name):
    s = load_scene(name)
    assert s.name == name and s.path == SCENES_DIR / f"{name}.toml"
    assert (s.width_px, s.height_px) == (640, 480)
    assert s.vfov_deg == pytest.approx(60.0)
    n, u, v = s.plane_normal_world, s.plane_u_world, s.plane_v_world
    assert np.linalg.norm(n) == pytest.approx(1) and abs(n @ u) < 1e-12
    np.testing.assert_allclose(np.cross(n, u), v, atol=1e-12)
    R = s.T_world_home_cam[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    # The home optical axis hits the poster near its centre, 0.45 m away, head-on.
    c, z = s.T_world_home_cam[:3, 3], R[:, 2]
    t = ((s.plane_point_world - c) @ n) / (z @ n)
    assert t == pytest.approx(0.45, abs=1e-9)
    np.testing.assert_allclose(c + t * z, s.plane_point_world, atol=1e-9)
    assert z @ n == pytest.approx(-1.0)
    # The textures exist and respect the size budget.
    assert s.plane_texture_path.is_file() and s.plane_texture_path.stat().st_size < 1.5e6
    # The sweep region stays in front of the near plane.
    assert s.sweep.distance_m[0] > s.near_m and s.sweep.roll_deg[1] >= 160
    # Arrays are read-only: a Scene is a value.
    with pytest.raises(ValueError):
        s.plane_point_world[0] = 1.0


def test_relief_blocks_have_tall_blocks_standing_on_the_plane():
    s = load_scene("relief-blocks")
    assert len(s.blocks) >= 3
    for b in s.blocks:
        bottom = b.T_world_block[2, 3] - b.size_m[2] / 2
        assert bottom == pytest.approx(s.plane_point_world[2])
        assert b.texture_path.is_file()
    assert max(b.size_m[2] for b in s.blocks) >= 0.15


def test_ray_casting_finds_the_block_tops_and_what_they_hide():
    """A camera 1 m above each block looking straight down: its principal point sees the
    centre of the block's top face; the plane point under the block is hidden by it (not by a
    block shrunk past its half-size); points the camera sees are not hidden, and the pixels
    they project to see them again."""
    s = load_scene("relief-blocks")
    K = np.array([[300.0, 0, 160], [0, 300.0, 120], [0, 0, 1]])
    for b in s.blocks:
        top = b.T_world_block[:3, 3] + np.array([0, 0, b.size_m[2] / 2])
        T = np.eye(4)
        T[:3, :3] = np.diag([1.0, -1.0, -1.0])              # optical axis down the world z
        T[:3, 3] = top + [0, 0, 1.0]
        np.testing.assert_allclose(first_scene_points(s, K, T, [[160.0, 120.0]])[0], top, atol=1e-9)
        under = b.T_world_block[:3, 3] - np.array([0, 0, b.size_m[2] / 2])
        assert hidden_by_blocks(s, T[:3, 3], under[None])[0]
        assert not hidden_by_blocks(s, T[:3, 3], under[None], inset_m=float(b.size_m.max()))[0]
        assert not hidden_by_blocks(s, T[:3, 3], top[None])[0]        # the face itself is seen
    T_world_cam = sweep_pose(s, 0.0, 0.0, 0.5, 30.0, 45.0, 0.0)
    P, _ = sample_visible_points(s, T_world_cam, K, 320, 240, 200, seed=1)
    assert not hidden_by_blocks(s, T_world_cam[:3, 3], P).any()
    p_cam = (P - T_world_cam[:3, 3]) @ T_world_cam[:3, :3]
    x_px = (p_cam @ K.T)[:, :2] / p_cam[:, 2:]
    np.testing.assert_allclose(first_scene_points(s, K, T_world_cam, x_px), P, atol=1e-9)


def test_unknown_scene_lists_available_names():
    with pytest.raises(SimulationError, match="available scenes: .*poster-wall"):
        load_scene("no-such-scene")


def _write_variant(tmp_path: Path, name: str, old: str, new: str) -> Path:
    text = (SCENES_DIR / "poster-wall.toml").read_text()
    assert old in text
    path = tmp_path / f"{name}.toml"
    path.write_text(text.replace('name = "poster-wall"', f'name = "{name}"').replace(old, new))
    return path


def test_a_copy_of_a_scene_loads_from_a_path(tmp_path):
    path = _write_variant(tmp_path, "copy", "vfov_deg = 60.0", "vfov_deg = 50.0")
    assert load_scene(path).vfov_deg == 50.0


@pytest.mark.parametrize("old, new, message", [
    ("[camera]", "[camera", "invalid TOML"),
    ("vfov_deg = 60.0", "vfov_deg = 'wide'", "'vfov_deg' must be a number"),
    ("vfov_deg = 60.0", "vfov_deg = 200.0", "'vfov_deg' = 200.0 is outside"),
    ("vfov_deg = 60.0", "vfov = 60.0", "missing key 'vfov_deg'"),
    ("near_m = 0.05", "near_m = 0.05\nexposure = 2", r"unknown key\(s\) \['exposure'\]"),
    ("far_m = 3.0", "far_m = 0.01", "far_m .* must exceed near_m"),
    ('texture = "poster.png"', 'texture = "missing.png"', "texture 'missing.png' not found"),
    ("right_world = [0.0, -1.0, 0.0]", "right_world = [0.0, -1.0, -1.0]", "must be orthogonal"),
    ("u_axis_world = [0.0, -1.0, 0.0]", "u_axis_world = [0.0, 0.0, 1.0]", "must lie in the plane"),
    ("position_world_m = [0.36, 0.0, 0.451]", "position_world_m = [0.36, 0.0, -0.4]",
     "home camera must be on the normal's side"),
    ("distance_m = [0.3, 0.5]", "distance_m = [0.5, 0.3]", r"must be \[min, max\]"),
    ("size_m = [0.8, 0.7]", "size_m = [0.8]", "'size_m' must be a list of 2 numbers"),
])
def test_bad_scene_files_raise_clear_errors(tmp_path, old, new, message):
    path = _write_variant(tmp_path, "bad", old, new)
    with pytest.raises(SimulationError, match=message):
        load_scene(path)


def test_scene_name_must_match_file_stem(tmp_path):
    path = tmp_path / "other.toml"
    path.write_text((SCENES_DIR / "poster-wall.toml").read_text())
    with pytest.raises(SimulationError, match="must equal the file stem"):
        load_scene(path)


def test_sweep_pose_parametrization():
    s = load_scene("poster-wall")
    home = sweep_pose(s, 0.0, 0.0, 0.45)
    np.testing.assert_allclose(home, s.T_world_home_cam, atol=1e-12)
    T = sweep_pose(s, 0.1, -0.05, 0.5, tilt_deg=20, tilt_azimuth_deg=30, roll_deg=40)
    R, c = T[:3, :3], T[:3, 3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    aim = s.plane_point_world + 0.1 * s.plane_u_world - 0.05 * s.plane_v_world
    # The optical axis passes through the aim point at the given distance ...
    np.testing.assert_allclose(c + 0.5 * R[:, 2], aim, atol=1e-12)
    # ... at the given tilt from the plane normal ...
    assert np.rad2deg(np.arccos(-R[:, 2] @ s.plane_normal_world)) == pytest.approx(20)
    # ... and a pure roll about the optical axis turns the image axes by that angle.
    T0 = sweep_pose(s, 0.0, 0.0, 0.45, roll_deg=0)
    T1 = sweep_pose(s, 0.0, 0.0, 0.45, roll_deg=40)
    np.testing.assert_allclose(T1[:3, 2], T0[:3, 2], atol=1e-12)
    assert np.rad2deg(np.arccos(T1[:3, 0] @ T0[:3, 0])) == pytest.approx(40)


@pytest.mark.parametrize("name", SCENES)
def test_sampled_points_are_on_textured_surfaces_in_view(name):
    s = load_scene(name)
    K = s.nominal_K(320, 240)
    p, on_plane = sample_visible_points(s, s.T_world_home_cam, K, 320, 240, 400, seed=3)
    assert p.shape == (400, 3) and on_plane.shape == (400,) and on_plane.dtype == bool
    # Points on the plane lie in the poster rectangle.
    d = p[on_plane] - s.plane_point_world
    np.testing.assert_allclose(d @ s.plane_normal_world, 0, atol=1e-12)
    assert np.all(np.abs(d @ s.plane_u_world) <= s.plane_size_m[0] / 2)
    assert np.all(np.abs(d @ s.plane_v_world) <= s.plane_size_m[1] / 2)
    # Points off the plane lie on a block's surface (on one face, inside the others).
    for q in p[~on_plane]:
        on_surface = False
        for b in s.blocks:
            q_b = np.linalg.inv(b.T_world_block) @ np.append(q, 1)
            slack = b.size_m / 2 - np.abs(q_b[:3])
            if np.all(slack > -1e-9) and np.min(slack) < 1e-9:
                on_surface = True
        assert on_surface
    # Relief: a block scene must give points off the plane, a flat one none.
    assert (np.count_nonzero(~on_plane) > 40) == bool(s.blocks)
    # All project into the image, 8 px from the border.
    x = (p - s.T_world_home_cam[:3, 3]) @ s.T_world_home_cam[:3, :3]
    uv = x[:, :2] / x[:, 2:] * K[0, 0] + K[:2, 2]
    assert np.all((uv >= 8 - 1e-6) & (uv <= np.array([320, 240]) - 9 + 1e-6))
    # Same seed, same points.
    p2, _ = sample_visible_points(s, s.T_world_home_cam, K, 320, 240, 400, seed=3)
    np.testing.assert_array_equal(p, p2)


def test_texture_licence_is_stated():
    text = (TEXTURES_DIR / "LICENSE.md").read_text()
    assert "CC0" in text


def test_builtin_scenes_are_package_data():
    # Found through the package (so a wheel install has them), not through the clone.
    import relaynav

    pkg = Path(relaynav.__file__).parent
    assert SCENES_DIR == pkg / "datasets" / "scenes" and TEXTURES_DIR == pkg / "datasets" / "textures"
    assert load_scene("poster-wall").plane_texture_path.parent == TEXTURES_DIR


def test_a_user_scene_finds_its_texture_next_to_it(tmp_path):
    import shutil

    shutil.copy(TEXTURES_DIR / "poster.png", tmp_path / "my-poster.png")
    path = _write_variant(tmp_path, "mine", 'texture = "poster.png"', 'texture = "my-poster.png"')
    assert load_scene(path).plane_texture_path == tmp_path / "my-poster.png"
    # A built-in texture name still resolves for a scene file outside the package.
    assert load_scene(_write_variant(tmp_path, "builtin", "vfov_deg = 60.0", "vfov_deg = 55.0")
                      ).plane_texture_path == TEXTURES_DIR / "poster.png"
