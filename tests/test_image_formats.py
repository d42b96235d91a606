"""build-db --images: every format OpenCV reads, the user's file names kept, poses read."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from relaynav.cli.main import main
from relaynav.image_files import write_image
from relaynav.sim.scene import load_scene, sweep_pose

SCENE = load_scene("poster-wall")
VIEWS = {"plain/view_a.pgm": (0.0, 0.0, 0.45, 0, 0, 0), "plain/view b.ppm": (0.03, 0.02, 0.42, 8, 30, 20),
         "scan_003.tiff": (-0.03, 0.02, 0.48, 6, 200, -30), "scan_004.bmp": (0.04, -0.03, 0.43, 10, 120, 60),
         "web.webp": (-0.04, -0.02, 0.40, 5, 300, 90), "rendered.png": (0.02, 0.03, 0.44, 7, 80, -10)}


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    from relaynav.sim.simulator import Simulator

    root = tmp_path_factory.mktemp("own")
    (root / "plain").mkdir()
    truth = {}
    with Simulator(SCENE, robot="free", renderer="tiny", width=160, height=120) as sim:
        for name, params in VIEWS.items():
            T = sweep_pose(SCENE, *params)
            sim.set_camera_pose(T)
            rgb = sim.render().rgb
            # the rendered PNG records its pose (as relaynav render does); the others do not
            write_image(root / name, rgb, {"T_world_cam": T.tolist()} if name == "rendered.png" else None)
            truth[name] = (cv2.imread(str(root / name), cv2.IMREAD_COLOR), T)
    return root, truth


def test_own_images_in_every_format_keep_their_names(folder, tmp_path, capsys):
    from relaynav.database import ImageDatabase

    root, truth = folder
    out = tmp_path / "db"
    assert main(["build-db", "--images", str(root), "--out", str(out), "--top-k", "2", "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert f"PNG copies under your file names in {out / 'images'}" in printed
    with ImageDatabase.open(out) as db:
        records = {r.source: r for r in db.images.values()}
    assert set(records) == set(VIEWS)                         # every format was read
    for source, rec in records.items():
        want = f"images/{source}" + ("" if source.endswith(".png") else ".png")
        assert rec.name == want
        stored = cv2.imread(str(out / rec.name), cv2.IMREAD_COLOR)
        original, T = truth[source]
        if not source.endswith(".webp"):                      # lossless formats: same pixels
            np.testing.assert_array_equal(stored, original)
        if source == "rendered.png":
            np.testing.assert_allclose(rec.T_world_cam, T)    # the pose the file records
        else:
            assert rec.T_world_cam is None
    assert sorted(p.name for p in root.rglob("*") if p.is_file()) == sorted(n.split("/")[-1] for n in VIEWS)


def test_a_folder_without_images_names_the_formats(tmp_path, capsys):
    (tmp_path / "notes.txt").write_text("no image here")
    assert main(["build-db", "--images", str(tmp_path), "--out", str(tmp_path / "db"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "no images in" in err and "pgm" in err and "tiff" in err
