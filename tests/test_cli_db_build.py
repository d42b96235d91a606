"""build-db and db that forgive: resume from the stored settings, --overwrite, unreadable
files skipped, messages naming the right thing, Ctrl-C, db info --json.

The images are exact pinhole views of the poster texture lying on a plane, warped with
the plane's collineation ``K [r1 r2 t]`` under a known K (no simulator): the
self-calibration they give is checked against that K. Builds are small (12 views).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from dbtools import dump_database
from relaynav.cli.main import main
from relaynav.database.store import DatabaseStore
from relaynav.sim.scene import TEXTURES_DIR

K_TRUE = np.array([[280.0, 0.0, 160.0], [0.0, 280.0, 120.0], [0.0, 0.0, 1.0]])
SIZE = (320, 240)
POSTER_SIDE_M = 0.5
N_VIEWS = 12
BUILD = ["--top-k", "4", "--quiet"]


def poster_view(texture: np.ndarray, target_xy_m, distance_m: float, tilt_deg: float, azimuth_deg: float,
                roll_deg: float) -> np.ndarray:
    """The view of the poster (the plane z = 0, centred at the origin) by a camera of K_TRUE
    aimed at ``target_xy_m`` from ``distance_m``, tilted from the plane's normal."""
    th, az, ro = np.deg2rad([tilt_deg, azimuth_deg, roll_deg])
    target = np.array([*target_xy_m, 0.0])
    centre = target + distance_m * np.array([np.sin(th) * np.cos(az), np.sin(th) * np.sin(az), -np.cos(th)])
    z = (target - centre) / np.linalg.norm(target - centre)
    x0 = np.cross([0.0, 1.0, 0.0], z)
    x0 /= np.linalg.norm(x0)
    y0 = np.cross(z, x0)
    x = np.cos(ro) * x0 + np.sin(ro) * y0
    R_cam_world = np.stack([x, np.cross(z, x), z])
    t_cam = -R_cam_world @ centre
    n = texture.shape[0]
    A = np.array([[POSTER_SIDE_M / n, 0, -POSTER_SIDE_M / 2], [0, POSTER_SIDE_M / n, -POSTER_SIDE_M / 2], [0, 0, 1]])
    H_img_tex = K_TRUE @ np.column_stack([R_cam_world[:, 0], R_cam_world[:, 1], t_cam]) @ A
    return cv2.warpPerspective(texture, H_img_tex, SIZE, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)


@pytest.fixture(scope="module")
def views(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("views")
    texture = cv2.pyrDown(cv2.imread(str(TEXTURES_DIR / "poster.png")))  # ~1 mm per texel, as an image pixel
    rng = np.random.default_rng(1)
    for k in range(N_VIEWS):
        img = poster_view(texture, rng.uniform(-0.05, 0.05, 2), rng.uniform(0.28, 0.34), rng.uniform(10, 30),
                          rng.uniform(0, 360), rng.uniform(-180, 180))
        cv2.imwrite(str(folder / f"view{k:02d}.png"), img)
    return folder


@pytest.fixture(scope="module")
def ref_db(views, tmp_path_factory) -> Path:
    """The uninterrupted build of ``views`` (the truth a resumed build must equal)."""
    out = tmp_path_factory.mktemp("ref") / "db"
    assert main(["build-db", "--images", str(views), "--out", str(out), *BUILD]) == 0
    return out


def info_json(db_dir, capsys, *extra) -> tuple[int, dict]:
    capsys.readouterr()
    code = main(["db", "info", str(db_dir), "--json", *extra])
    return code, json.loads(capsys.readouterr().out)


def same_tables(a: Path, b: Path) -> None:
    da, db = dump_database(a), dump_database(b)
    for table in da:
        assert da[table] == db[table], f"table {table} differs"
    for p in sorted((a / "images").iterdir()):
        assert p.read_bytes() == (b / "images" / p.name).read_bytes()


def test_db_info_json_reports_state_views_settings_and_the_calibrated_K(ref_db, tmp_path, capsys):
    db = tmp_path / "db"
    shutil.copytree(ref_db, db)
    code, doc = info_json(db, capsys)
    assert code == 0 and doc["state"] == "complete" and doc["resume"] is None
    assert doc["n_images"] == N_VIEWS and doc["calibration"] is None
    assert doc["settings"]["source"]["kind"] == "folder" and doc["settings"]["source"]["count"] == N_VIEWS
    assert doc["settings"]["build"]["top_k"] == 4
    [cam] = doc["cameras"]
    f_guess = (SIZE[1] / 2) / np.tan(np.deg2rad(30))          # no --K: the 60 degree vertical fov guess
    assert cam["K_source"] == "guess:vfov60" and cam["K"][0][0] == pytest.approx(f_guess)

    assert main(["db", "calibrate", str(db), "--json"]) == 0
    cal = json.loads(capsys.readouterr().out)
    code, doc = info_json(db, capsys)
    c = doc["calibration"]
    assert code == 0 and c["K"] == cal["K"] and c["n_views"] == cal["n_views"] >= N_VIEWS - 2
    # the views' true K, far from the guess the build started with
    for name, true in (("fx", 280.0), ("fy", 280.0), ("cx", 160.0), ("cy", 120.0)):
        assert abs(c[name] - true) < 0.005 * 280, (name, c[name])   # measured: 0.03 px on fx, 0.24 on cx
        assert 0 < c["std_px"][name] < 2.0
    assert main(["db", "info", str(db)]) == 0
    out = capsys.readouterr().out
    assert "state          complete" in out and f"calibrated K   fx {c['fx']:.2f} +- " in out
    assert "{" not in out and "'" not in out   # no Python dict reprs


def test_unreadable_files_are_skipped_with_a_warning_and_a_count(views, tmp_path, capsys):
    folder = tmp_path / "mixed"
    folder.mkdir()
    good = [f"view{k:02d}.png" for k in range(4)]
    for name in good:
        shutil.copy(views / name, folder / name)
    (folder / "notes.png").write_text("not an image")
    (folder / "empty.jpg").write_bytes(b"")
    (folder / "cut.png").write_bytes((views / "view05.png").read_bytes()[:3000])
    out = tmp_path / "db"
    capsys.readouterr()
    assert main(["build-db", "--images", str(folder), "--out", str(out), "--top-k", "2", "--quiet"]) == 0
    err = capsys.readouterr().err
    assert "skipped 3 unreadable file(s)" in err and "4 image(s) used" in err and "--strict" in err
    assert all(n in err for n in ("notes.png", "empty.jpg", "cut.png")) and "libpng" not in err
    with DatabaseStore(out) as st:
        assert sorted(r.source for r in st.read_images()) == good
    assert info_json(out, capsys)[1]["state"] == "complete"

    strict = tmp_path / "strict"
    assert main(["build-db", "--images", str(folder), "--out", str(strict), "--strict", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "3 unreadable image file(s)" in err and all(n in err for n in ("notes.png", "empty.jpg", "cut.png"))
    assert not strict.exists()


def test_too_few_images_names_the_input_folder_and_leaves_no_database(views, tmp_path, capsys):
    folder = tmp_path / "one"
    folder.mkdir()
    shutil.copy(views / "view00.png", folder / "view00.png")
    (folder / "broken.png").write_text("x")
    out = tmp_path / "db"
    capsys.readouterr()
    assert main(["build-db", "--images", str(folder), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert f"a database needs at least 2 images, the image folder {folder}" in err and "has 1" in err
    assert "broken.png" in err and not out.exists()
    assert main(["build-db", "--scene", "poster-wall", "--count", "1", "--out", str(out)]) == 2
    assert "--count must be >= 2, got 1" in capsys.readouterr().err and not out.exists()


def test_options_that_do_not_apply_are_errors(views, tmp_path, capsys):
    out = tmp_path / "db"
    capsys.readouterr()
    assert main(["build-db", "--scene", "poster-wall", "--K", "1,2,3", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "--K does not apply to --scene poster-wall" in err and "renderer" in err and not out.exists()
    assert main(["build-db", "--images", str(views), "--count", "5", "--out", str(out)]) == 2
    assert "--count applies to --scene sweeps only" in capsys.readouterr().err
    assert main(["build-db", "--out", str(out)]) == 2
    assert "--scene NAME" in capsys.readouterr().err and not out.exists()
    assert main(["build-db", "--images", str(views), "--out", str(views)]) == 2
    assert "is the image folder itself" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:   # argparse: one of them
        main(["build-db", "--images", str(views), "--out", str(out), "--resume", "--overwrite"])
    assert exc.value.code == 2 and "not allowed with argument" in capsys.readouterr().err


def test_a_database_is_never_clobbered_and_overwrite_replaces_it(views, ref_db, tmp_path, capsys):
    db = tmp_path / "db"
    shutil.copytree(ref_db, db)
    capsys.readouterr()
    assert main(["build-db", "--images", str(views), "--out", str(db), *BUILD]) == 2
    err = capsys.readouterr().err
    assert "already holds a database, a finished database of 12 images: pass --overwrite" in err
    same_tables(ref_db, db)
    assert main(["build-db", "--out", str(db), "--resume", "--quiet"]) == 0
    assert "already complete" in capsys.readouterr().out
    same_tables(ref_db, db)

    fewer = tmp_path / "fewer"
    fewer.mkdir()
    for k in range(3):
        shutil.copy(views / f"view{k:02d}.png", fewer / f"new{k}.png")
    assert main(["build-db", "--images", str(fewer), "--out", str(db), "--top-k", "2", "--overwrite", "--quiet"]) == 0
    code, doc = info_json(db, capsys)
    assert doc["n_images"] == 3 and doc["settings"]["build"]["top_k"] == 2 and doc["state"] == "complete"
    assert sorted(p.name for p in (db / "images").iterdir()) == ["new0.png", "new1.png", "new2.png"]


def _settings_stored(db_dir: Path) -> bool:
    try:
        conn = sqlite3.connect(f"file:{db_dir / 'database.sqlite'}?mode=ro", uri=True, timeout=0.2)
        try:
            return conn.execute("SELECT COUNT(*) FROM settings").fetchone()[0] > 0
        finally:
            conn.close()
    except sqlite3.Error:
        return False


def test_ctrl_c_leaves_a_valid_database_that_resumes_without_options(views, ref_db, tmp_path, capsys):
    out = tmp_path / "db"
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]) + os.pathsep
               + os.environ.get("PYTHONPATH", ""))
    # `python -m relaynav`, with Python's Ctrl-C handler even when this test runs in the
    # background (a shell's background job inherits SIGINT ignored, and Python keeps that)
    boot = ("import runpy, signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
            "sys.argv = ['relaynav', *sys.argv[1:]]; runpy.run_module('relaynav', run_name='__main__')")
    proc = subprocess.Popen([sys.executable, "-c", boot, "build-db", "--images", str(views),
                             "--out", str(out), *BUILD], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=env)
    t0 = time.monotonic()
    while not _settings_stored(out) and proc.poll() is None and time.monotonic() - t0 < 120:
        time.sleep(0.02)
    proc.send_signal(signal.SIGINT)           # as Ctrl-C: the build has begun, its settings are stored
    _, err = proc.communicate(timeout=120)
    resume = f"relaynav build-db --out {out} --resume"
    assert proc.returncode == 130, err
    assert "interrupted" in err and resume in err and "Traceback" not in err

    code, doc = info_json(out, capsys, "--check")
    assert code == 1 and doc["state"] == "unfinished" and doc["resume"] == resume
    assert len(doc["problems"]) == 1 and "build unfinished" in doc["problems"][0]   # nothing else is damaged
    assert main(["db", "calibrate", str(out)]) == 2
    err = capsys.readouterr().err
    assert "unfinished build" in err and resume in err and "camera" not in err
    assert main(["build-db", "--images", str(views), "--out", str(out), *BUILD]) == 2
    err = capsys.readouterr().err
    assert "an unfinished build" in err and f"continue it with `{resume}`" in err and "--overwrite" in err
    assert main(["build-db", "--out", str(out), "--resume", "--top-k", "5", "--scene", "poster-wall"]) == 2
    err = capsys.readouterr().err
    assert "--top-k 5 (built with 4)" in err and "--scene poster-wall" in err and "--overwrite" in err

    assert main(["build-db", "--out", str(out), "--resume", "--quiet"]) == 0   # no other option
    same_tables(ref_db, out)


def test_resume_of_a_sweep_from_a_scene_file_needs_no_option(tmp_path, capsys):
    from relaynav.database import BuildConfig, SweepSource, build_database
    from relaynav.sim.scene import SCENES_DIR

    scene_file = tmp_path / "my-scene.toml"     # not a built-in scene: found again by its path
    text = (SCENES_DIR / "poster-wall.toml").read_text(encoding="utf-8")
    scene_file.write_text(text.replace('name = "poster-wall"', 'name = "my-scene"', 1), encoding="utf-8")
    shutil.copy(TEXTURES_DIR / "poster.png", tmp_path / "poster.png")
    config = BuildConfig(top_k=3)

    def build(out, **kw):
        src = SweepSource(scene_file, count=6, seed=0, width=160, height=120)
        try:
            return build_database(src, out, config, progress=False, **kw)
        finally:
            src.close()

    def interrupt(stage, k):
        if stage == "image" and k == 3:
            raise KeyboardInterrupt

    build(tmp_path / "ref")
    out = tmp_path / "db"
    with pytest.raises(KeyboardInterrupt):
        build(out, callback=interrupt)
    capsys.readouterr()
    assert main(["build-db", "--out", str(out), "--resume", "--count", "9", "--seed", "1"]) == 2
    err = capsys.readouterr().err
    assert "--count 9 (built with 6)" in err and "--seed 1 (built with 0)" in err
    assert main(["build-db", "--out", str(out), "--resume", "--quiet"]) == 0
    assert "3 added" in capsys.readouterr().out
    same_tables(tmp_path / "ref", out)


def test_a_failed_build_can_be_resumed_or_overwritten(views, tmp_path, capsys):
    """A file damaged after the folder was read fails the build half-way: the database is
    left unfinished and valid, says so, and is resumed (file restored) or replaced."""
    from relaynav.database import BuildConfig, FolderSource, build_database
    from relaynav.errors import InputError

    folder = tmp_path / "photos"
    shutil.copytree(views, folder)
    out = tmp_path / "db"
    source = FolderSource(folder)
    original = (folder / "view07.png").read_bytes()
    (folder / "view07.png").write_bytes(original[:2000])      # damaged after the scan
    with pytest.raises(InputError, match="view07.png"):
        build_database(source, out, BuildConfig(top_k=4), progress=False)
    code, doc = info_json(out, capsys)
    assert doc["state"] == "unfinished" and doc["n_images"] == 7   # the 7 views before it are kept

    capsys.readouterr()
    assert main(["build-db", "--out", str(out), "--resume", "--quiet"]) == 2   # the damaged file is skipped now
    err = capsys.readouterr().err
    assert f"now has {N_VIEWS - 1} readable images, the build began with {N_VIEWS}" in err and "--overwrite" in err
    (folder / "view07.png").write_bytes(original)
    assert main(["build-db", "--out", str(out), "--resume", "--quiet"]) == 0
    assert info_json(out, capsys)[1]["n_images"] == N_VIEWS

    (folder / "view07.png").write_bytes(original[:2000])
    assert main(["build-db", "--images", str(folder), "--out", str(out), "--top-k", "4", "--overwrite",
                 "--quiet"]) == 0
    assert "skipped 1 unreadable file(s)" in capsys.readouterr().err
    code, doc = info_json(out, capsys)
    assert doc["state"] == "complete" and doc["n_images"] == N_VIEWS - 1


def test_a_database_inside_its_image_folder_does_not_read_its_copies(views, tmp_path, capsys):
    folder = tmp_path / "photos"
    folder.mkdir()
    for k in range(3):
        shutil.copy(views / f"view{k:02d}.png", folder / f"p{k}.png")
    out = folder / "db"
    for extra in ([], ["--overwrite"]):      # the second scan sees db/images/p*.png: not images of the folder
        assert main(["build-db", "--images", str(folder), "--out", str(out), "--top-k", "2", "--quiet", *extra]) == 0
        assert info_json(out, capsys)[1]["n_images"] == 3
    assert main(["build-db", "--images", str(out / "images"), "--out", str(out), "--overwrite"]) == 2
    assert "which --overwrite deletes" in capsys.readouterr().err
    assert len(list((out / "images").iterdir())) == 3
