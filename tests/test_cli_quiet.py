"""Every command is quiet: nothing on standard error when it succeeds (no PyBullet banner,
no EGL lines, no OpenCV log, no Python warnings); ``--verbose`` shows the libraries'
messages; commands that do not simulate do not load PyBullet.

Each command runs in its own process (the banners are printed once per process, by C
code, on the file descriptors), on small inputs: five 320x240 renders, the free camera.
"""

from __future__ import annotations

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

from relaynav.geometry.synthetic import make_scene
from relaynav.sim.scene import load_scene, sweep_pose

POSES = ((0.0, 0.0, 0.45, 0, 0, 0), (0.04, 0.02, 0.40, 10, 30, 35), (-0.03, 0.03, 0.5, 8, 200, -60),
         (0.05, -0.04, 0.42, 15, 120, 100), (-0.05, -0.02, 0.38, 5, 300, 170))
FAST_RUN = ["run", "--robot", "free", "--features", "ideal", "--displacement", "0.05", "0", "0", "0", "0", "10"]


def relaynav(*args: str, cwd=None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "relaynav.cli.main", *args], capture_output=True, text=True,
                          cwd=cwd, timeout=300)


def ok(*args: str, cwd=None) -> subprocess.CompletedProcess:
    p = relaynav(*args, cwd=cwd)
    assert p.returncode == 0, f"relaynav {' '.join(args)} exited {p.returncode}: {p.stderr}"
    assert p.stderr == "", f"relaynav {' '.join(args)} printed on stderr:\n{p.stderr}"
    return p


@pytest.fixture(scope="module")
def work(tmp_path_factory, sim):
    """Five renders of the default scene, a database of them, a run log, two point files."""
    d = tmp_path_factory.mktemp("quiet")
    (d / "images").mkdir()
    scene = load_scene("poster-wall")
    for k, pose in enumerate(POSES):
        sim.set_camera_pose(sweep_pose(scene, *pose))
        cv2.imwrite(str(d / "images" / f"view{k}.png"), np.ascontiguousarray(sim.render().rgb[..., ::-1]))
    K = np.array(sim.K)
    ok("build-db", "--images", str(d / "images"), "--out", str(d / "db"), "--top-k", "3",
       "--K", f"{K[0, 0]},{K[1, 1]},{K[0, 2]},{K[1, 2]}")
    ok(*FAST_RUN, "--log", str(d / "run.mcap"))
    s = make_scene(3, rotation_deg=60, translation_m=0.2)
    np.savetxt(d / "start.csv", s.x_start_px, delimiter=",")
    np.savetxt(d / "goal.csv", s.x_goal_px, delimiter=",")
    (d / "K.txt").write_text(f"{s.K[0, 0]},{s.K[1, 1]},{s.K[0, 2]},{s.K[1, 2]}")
    return d


def test_simulation_run_is_quiet_and_prints_clean_json(work, tmp_path):
    p = ok(*FAST_RUN, "--no-log", "--json", cwd=tmp_path)
    assert json.loads(p.stdout)["status"] == "converged"


@pytest.mark.parametrize("command", [
    ("match", "{d}/images/view0.png", "{d}/images/view1.png"),
    ("match", "{d}/images/view0.png", "{d}/images/view1.png", "--json"),
    ("query", "--db", "{d}/db", "--start", "{d}/images/view0.png", "--goal", "{d}/images/view2.png"),
    ("db", "info", "{d}/db"),
    ("db", "info", "{d}/db", "--check"),
    ("review", "{d}/run.mcap", "--plots", "{d}/plots"),
    ("review", "{d}/run.mcap", "--export-frames", "{d}/frames"),
    ("render", "--size", "160x120", "--renderer", "tiny", "--out", "{d}/render.png"),
    ("plan", "--start", "{d}/start.csv", "--goal", "{d}/goal.csv", "--K", "@K"),
    ("demo", "--help"),
], ids=lambda c: " ".join(a for a in c if "{d}" not in a and a != "@K"))
def test_commands_print_nothing_on_stderr(work, command):
    args = [a.format(d=work) for a in command]
    args = [(work / "K.txt").read_text() if a == "@K" else a for a in args]
    p = ok(*args)
    assert p.stdout.strip()  # each prints its result


def test_errors_are_one_line_without_library_noise(work):
    p = relaynav("match", str(work / "images" / "view0.png"), str(work / "missing.png"))
    assert p.returncode == 2
    # OpenCV's findDecoder warning used to precede the error
    assert p.stderr.splitlines() == [f"relaynav match: error: cannot read IMG_B {work / 'missing.png'} "
                                     "(missing, or not a PNG/JPEG image)"]


def test_verbose_shows_the_native_messages_on_stderr_only(work, tmp_path):
    p = relaynav("--verbose", *FAST_RUN, "--no-log", "--json", cwd=tmp_path)
    assert p.returncode == 0
    assert "pybullet build time" in p.stderr
    assert json.loads(p.stdout)["status"] == "converged"  # stdout stays clean JSON


def test_commands_that_do_not_simulate_do_not_load_pybullet(work):
    code = f"""
import sys
from relaynav.cli.main import main
d = {str(work)!r}
assert main(["match", d + "/images/view0.png", d + "/images/view1.png", "--json"]) == 0
assert main(["query", "--db", d + "/db", "--start", d + "/images/view0.png", "--goal", d + "/images/view2.png"]) == 0
assert main(["db", "info", d + "/db"]) == 0
assert main(["plan", "--start", d + "/start.csv", "--goal", d + "/goal.csv", "--K", {(work / "K.txt").read_text()!r}]) == 0
assert main(["review", d + "/run.mcap"]) == 0
loaded = sorted(m for m in sys.modules if m.split(".")[0] == "pybullet")
assert not loaded, loaded
"""
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    assert p.stderr == ""
