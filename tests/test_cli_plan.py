"""`relaynav plan` end to end: files in, trajectories out, errors without tracebacks."""

import json

import numpy as np
import pytest

from relaynav.cli.main import main
from relaynav.geometry.synthetic import ideal_camera_pose, make_scene


def write_csv(path, x, header=True):
    lines = (["u,v"] if header else []) + [f"{u:.12f},{v:.12f}" for u, v in x]
    path.write_text("\n".join(lines) + "\n")


def test_plan_from_files_matches_ground_truth(tmp_path):
    scene = make_scene(2, rotation_deg=100, translation_m=0.3, relief_m=0.4)
    write_csv(tmp_path / "start.csv", scene.x_start_px)
    (tmp_path / "goal.json").write_text(json.dumps({"points": scene.x_goal_px.tolist()}))
    K = scene.K
    out = tmp_path / "traj.json"
    code = main(["plan", "--start", str(tmp_path / "start.csv"), "--goal", str(tmp_path / "goal.json"),
                 "--K", ",".join(repr(float(v)) for v in (K[0, 0], K[1, 1], K[0, 2], K[1, 2])), "--steps", "11", "--out", str(out),
                 "--plot", str(tmp_path / "p.png")])
    assert code == 0
    data = json.loads(out.read_text())
    x = np.array(data["points_px"])
    T = ideal_camera_pose(scene.T_goal_start, np.array(data["t"]))
    x_true = np.stack([scene.project(Ti)[0] for Ti in T])
    assert np.abs(x - x_true).max() < 1e-6
    assert (tmp_path / "p.png").stat().st_size > 10_000


def test_plan_demo_writes_plots(tmp_path, capsys):
    assert main(["plan", "--demo", "--out-dir", str(tmp_path)]) == 0
    assert (tmp_path / "plan_true_K.png").stat().st_size > 10_000
    assert (tmp_path / "plan_K_off_50pct.png").stat().st_size > 10_000
    out = capsys.readouterr().out
    assert "decomposition: parallax" in out, out


@pytest.mark.parametrize("content,message", [
    ("1,2\n3,4\n5,6\n", "at least 4"),
    ("1,2\n3,x\n", "cannot read"),
    ("1,2,3\n", None),
])
def test_plan_bad_files_exit_nonzero_with_message(tmp_path, capsys, content, message):
    (tmp_path / "a.csv").write_text(content)
    code = main(["plan", "--start", str(tmp_path / "a.csv"), "--goal", str(tmp_path / "a.csv"),
                 "--K", "500,500,320,240"])
    err = capsys.readouterr().err
    assert code != 0 and "error:" in err and "Traceback" not in err
    if message:
        assert message in err


def test_plan_missing_arguments_and_bad_K(tmp_path, capsys):
    assert main(["plan"]) == 2
    assert "--start" in capsys.readouterr().err
    write_csv(tmp_path / "s.csv", np.random.default_rng(0).uniform(0, 400, (6, 2)))
    assert main(["plan", "--start", str(tmp_path / "s.csv"), "--goal", str(tmp_path / "s.csv"),
                 "--K", "500,0,320,240"]) == 2
    assert "singular" in capsys.readouterr().err
