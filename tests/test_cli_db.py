"""CLI: build-db --images, db info [--check] on damaged databases, match vs ground truth."""

from __future__ import annotations

import json
import shutil
import sqlite3

import cv2
import numpy as np
import pytest

from relaynav.cli.main import main
from relaynav.database.groundtruth import plane_collineation
from relaynav.geometry.homography import transfer_error_px
from relaynav.sim.scene import load_scene, sweep_pose

SCENE = load_scene("poster-wall")
POSES = [sweep_pose(SCENE, du, dv, d, t, az, r) for du, dv, d, t, az, r in
         ((0.0, 0.0, 0.45, 0, 0, 0), (0.04, 0.02, 0.40, 10, 30, 35), (-0.03, 0.03, 0.5, 8, 200, -60),
          (0.05, -0.04, 0.42, 15, 120, 100), (-0.05, -0.02, 0.38, 5, 300, 170))]


@pytest.fixture(scope="module")
def renders(tmp_path_factory):
    from relaynav.sim.simulator import Simulator

    folder = tmp_path_factory.mktemp("renders")
    with Simulator(SCENE, robot="free", width=320, height=240) as sim:
        for k, T in enumerate(POSES):
            sim.set_camera_pose(T)
            cv2.imwrite(str(folder / f"view{k}.png"), np.ascontiguousarray(sim.render().rgb[..., ::-1]))
        K = np.array(sim.K)
    # a user image of another size (JPEG): the database keeps a camera per size
    big = cv2.resize(cv2.imread(str(folder / "view0.png")), (400, 300))
    (folder / "sub").mkdir()
    cv2.imwrite(str(folder / "sub" / "big.jpg"), big)
    return folder, K


@pytest.fixture(scope="module")
def db_dir(renders, tmp_path_factory):
    folder, K = renders
    out = tmp_path_factory.mktemp("db") / "db"
    K_arg = f"{K[0, 0]},{K[1, 1]},{K[0, 2]},{K[1, 2]}"
    assert main(["build-db", "--images", str(folder), "--out", str(out), "--top-k", "3", "--K", K_arg, "--quiet"]) == 0
    return out


def test_db_info_prints_counts_components_settings(db_dir, capsys):
    assert main(["db", "info", str(db_dir)]) == 0
    out = capsys.readouterr().out
    assert "images         6 (2 camera(s))" in out and "component(s)" in out and "image folder" in out
    assert "{" not in out and "'" not in out   # readable lines, no Python dict reprs
    assert main(["db", "info", str(db_dir), "--check"]) == 0
    assert "check: ok" in capsys.readouterr().out


def test_check_reports_corrupt_blob_and_missing_file(db_dir, tmp_path, capsys):
    bad = tmp_path / "bad"
    shutil.copytree(db_dir, bad)
    conn = sqlite3.connect(str(bad / "database.sqlite"))
    with conn:
        blob = bytearray(conn.execute("SELECT data FROM descriptors WHERE image_id = 2").fetchone()[0])
        blob[10] ^= 0xFF
        conn.execute("UPDATE descriptors SET data = ? WHERE image_id = 2", (bytes(blob),))
        h = conn.execute("SELECT H FROM two_view_geometries LIMIT 1").fetchone()[0]
        conn.execute("UPDATE two_view_geometries SET H = ? WHERE rowid = (SELECT MIN(rowid) FROM two_view_geometries)",
                     (h[:-8],))
        name3 = conn.execute("SELECT name FROM images WHERE image_id = 3").fetchone()[0]
    conn.close()
    (bad / name3).unlink()   # own images keep their names: image 3's copy is images/view2.png
    code = main(["db", "info", str(bad), "--check"])
    err = capsys.readouterr().err
    assert code == 1 and "Traceback" not in err
    assert "corrupt blob: descriptors[2]: checksum mismatch" in err
    assert "two_view_geometries" in err and "bytes for shape (3, 3)" in err
    assert "missing image file: image 3" in err


def test_match_cli_agrees_with_ground_truth(renders, capsys):
    folder, K = renders
    a, b = folder / "view0.png", folder / "view1.png"
    assert main(["match", str(a), str(b), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert {"inliers", "H", "n_features_a", "n_features_b", "n_candidates", "rms_px"} <= set(doc)
    assert doc["inliers"] >= 100 and doc["n_candidates"] >= doc["inliers"] and doc["rms_px"] < 1.0
    H = np.array(doc["H"])  # x_B ~ H x_A
    H_gt = plane_collineation(SCENE, K, POSES[1], K, POSES[0])
    x_a = np.stack(np.meshgrid(np.linspace(40, 280, 7), np.linspace(40, 200, 5)), -1).reshape(-1, 2)
    p = np.c_[x_a, np.ones(len(x_a))] @ H_gt.T
    err = transfer_error_px(H, x_a, p[:, :2] / p[:, 2:])
    assert np.median(err) < 1.0, err
    assert main(["match", str(a), str(b)]) == 0
    assert "H (x_B ~ H x_A)" in capsys.readouterr().out


def test_match_cli_errors_without_traceback(renders, tmp_path, capsys):
    folder, _ = renders
    assert main(["match", str(folder / "view0.png"), str(tmp_path / "missing.png")]) == 2
    err = capsys.readouterr().err
    assert "cannot read IMG_B" in err and "Traceback" not in err
