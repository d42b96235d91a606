"""Images in and out: relaynav render records its pose; --goal-image runs like the pose form."""

from __future__ import annotations

import json
import struct

import cv2
import numpy as np
import pytest

from relaynav.cli.main import main
from relaynav.cli.render import render_image
from relaynav.errors import InputError
from relaynav.geometry.rotations import rotvec_from_matrix
from relaynav.image_files import read_image_bgr, read_image_pose, write_image
from relaynav.tasks import TaskConfig, run_task
from relaynav.tasks.config import pose_from_6

GOAL6 = (0.37, 0.01, 0.46, 127.28, -127.28, 0.0)
FAST = dict(robot="free", renderer="tiny", features="image", max_time_s=15.0)


def _pose6(T):
    return (*T[:3, 3].tolist(), *np.degrees(rotvec_from_matrix(T[:3, :3])).tolist())


def test_render_writes_its_pose_into_the_png(tmp_path, capsys):
    out = tmp_path / "goal.png"
    assert main(["render", "--pose", *map(str, GOAL6), "--size", "160x120", "--renderer", "tiny",
                 "--out", str(out)]) == 0
    assert "text chunk" in capsys.readouterr().out
    data = out.read_bytes()
    assert b"tEXt" + b"relaynav.pose\0" in data                    # a standard PNG text chunk
    length = struct.unpack(">I", data[33:37])[0]                   # the chunk after IHDR
    assert data[37:41] == b"tEXt" and length > 100
    pose = read_image_pose(out)
    np.testing.assert_allclose(pose.T_world_cam, pose_from_6(GOAL6, "pose"), atol=1e-9)
    assert pose.info["scene"] == "poster-wall" and (pose.info["width"], pose.info["height"]) == (160, 120)
    rgb, _ = render_image("poster-wall", pose_from_6(GOAL6, "pose"), size=(160, 120), renderer="tiny")
    np.testing.assert_array_equal(cv2.imread(str(out))[..., ::-1], rgb)   # pixels untouched


@pytest.mark.parametrize("suffix", [".pgm", ".ppm", ".tiff", ".bmp", ".webp", ".jpg"])
def test_other_formats_read_back_with_a_sidecar_pose(tmp_path, suffix):
    rgb = np.random.default_rng(0).integers(0, 255, (24, 32, 3), dtype=np.uint8)
    T = pose_from_6(GOAL6, "pose")
    written = write_image(tmp_path / f"img{suffix}", rgb, {"T_world_cam": T.tolist()})
    assert written[1].name == f"img{suffix}.pose.json"
    back = read_image_bgr(written[0])
    assert back.shape == (24, 32, 3) and back.dtype == np.uint8
    if suffix in (".ppm", ".tiff", ".bmp"):                        # lossless colour
        np.testing.assert_array_equal(back[..., ::-1], rgb)
    np.testing.assert_allclose(read_image_pose(written[0]).T_world_cam, T)


def test_goal_image_converges_like_the_pose_form(tmp_path):
    rgb, info = render_image("poster-wall", pose_from_6(GOAL6, "pose"), size=(320, 240), renderer="tiny")
    goal = tmp_path / "goal.png"
    write_image(goal, rgb, info)
    disp = (0.03, 0.01, 0.0, 0.0, 0.0, 8.0)
    by_pose = run_task(TaskConfig(goal_pose=GOAL6, displacement=disp, width_px=320, height_px=240, **FAST))
    by_image = run_task(TaskConfig(goal_image=str(goal), displacement=disp, **FAST))
    a, b = by_pose.metrics, by_image.metrics
    assert a.status == b.status == "converged"
    np.testing.assert_allclose(by_image.T_world_goal, by_pose.T_world_goal, atol=1e-9)
    assert b.iterations == a.iterations
    assert b.final_position_error_m == pytest.approx(a.final_position_error_m, abs=1e-6)
    assert b.final_position_error_m < 0.01 and b.final_rotation_error_deg < 1.0


def test_goal_image_without_a_pose_needs_a_start_pose_and_reports_no_pose_error(tmp_path):
    rgb, _ = render_image("poster-wall", pose_from_6(GOAL6, "pose"), size=(320, 240), renderer="tiny")
    plain = tmp_path / "plain.png"
    cv2.imwrite(str(plain), rgb[..., ::-1])                        # no pose recorded
    with pytest.raises(InputError, match="plain.png records no pose.*--start-pose"):
        run_task(TaskConfig(goal_image=str(plain), **FAST))
    start = (0.38, 0.02, 0.47, 127.28, -127.28, 4.0)
    r = run_task(TaskConfig(goal_image=str(plain), start_pose=start, **FAST))
    assert r.metrics.status == "converged" and r.metrics.final_error_px < 1.0
    assert r.metrics.final_position_error_m is None                # the goal's pose is unknown
    np.testing.assert_allclose(r.T_world_start, pose_from_6(start, "start"))


def test_render_then_goal_image_round_trip_on_the_command_line(tmp_path, capsys):
    goal = tmp_path / "goal.png"
    assert main(["render", "--pose", *map(str, GOAL6), "--size", "320x240", "--renderer", "tiny",
                 "--out", str(goal)]) == 0
    capsys.readouterr()
    start = ["0.39", "0.02", "0.47", "127.28", "-127.28", "5"]
    assert main(["run", "--goal-image", str(goal), "--start-pose", *start, "--robot", "free",
                 "--renderer", "tiny", "--no-log", "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["status"] == "converged" and d["final_position_error_m"] < 0.01
    assert main(["run", "--goal-image", str(tmp_path / "missing.png"), "--no-log"]) == 2
    assert "missing.png does not exist" in capsys.readouterr().err


@pytest.fixture(scope="module")
def small_db(tmp_path_factory):
    from relaynav.database.build import BuildConfig, SweepSource, build_database

    out = tmp_path_factory.mktemp("goaldb") / "db"
    src = SweepSource("poster-wall", count=40, seed=0)
    try:
        build_database(src, out, BuildConfig(), progress=False)
    finally:
        src.close()
    return out


def test_database_goal_image_is_localized_and_converges_like_the_pose_form(small_db):
    from relaynav.database import ImageDatabase
    from relaynav.tasks.relay import run_relay_task

    with ImageDatabase.open(small_db) as db:
        rec = next(r for r in db.images.values() if r.name.endswith("000021.png"))
    image = small_db / rec.name
    disp = (0.03, 0.02, 0.0, 0.0, 0.0, 10.0)
    common = dict(robot="free", features="image", max_time_s=20.0, displacement=disp)
    by_image = run_relay_task(TaskConfig(goal_image=str(image), **common), small_db)
    by_pose = run_relay_task(TaskConfig(goal_pose=_pose6(rec.T_world_cam), **common), small_db)
    a, b = by_pose.metrics, by_image.metrics
    assert a.status == b.status == "converged", (by_pose.message, by_image.message)
    assert abs(a.iterations - b.iterations) <= 2
    assert b.final_position_error_m < 0.005 and a.final_position_error_m < 0.005
    assert b.final_error_px < 0.5
