"""``relaynav review``: summary, JSON, plots, repair, and clear errors on bad inputs."""

from __future__ import annotations

import json

import numpy as np
import pytest
from mcap.writer import Writer

from relaynav.cli.main import main
from relaynav.logs import RunLogWriter
from relaynav.logs.plots import PLOT_FILES
from relaynav.logs.synthetic import make_synthetic_run, write_synthetic_log
from relaynav.metrics import compute_run_metrics

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def run():
    return make_synthetic_run(30, width=320, height=240, seed=5)


@pytest.fixture(scope="module")
def log_path(tmp_path_factory, run):
    path = tmp_path_factory.mktemp("review") / "run.mcap"
    write_synthetic_log(path, run, chunk_size=32 * 1024)
    return path


def _cli(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_summary_lists_topics_status_config_and_metrics(capsys, log_path):
    code, out, err = _cli(capsys, "review", str(log_path))
    assert code == 0, err
    for text in ("/camera/image/compressed", "foxglove.CompressedImage", "/servo/step",
                 "converged", "complete log", "gain: 0.5", "final_error_px",
                 "max_tracking_error_px", "min_joint_margin"):
        assert text in out


def test_json_metrics_equal_those_of_the_run_arrays(capsys, log_path, run):
    code, out, _ = _cli(capsys, "review", str(log_path), "--json")
    assert code == 0
    doc = json.loads(out)
    expected = compute_run_metrics(
        run.t_s, run.T_world_cam[:, :3, 3], run.T_world_cam[:, :3, :3], run.s_px,
        run.s_star_px, run.s_goal_px, run.T_world_goal, run.width, run.height, run.q_norm,
        status="converged", controller=run.controller, features=run.features).to_dict()
    assert doc["metrics"].keys() == expected.keys()
    for key, value in expected.items():
        assert doc["metrics"][key] == (pytest.approx(value) if isinstance(value, float)
                                       else value), key
    assert doc["status"] == "converged" and doc["recovered"] is False
    assert {t["topic"]: t["count"] for t in doc["topics"]}["/servo/step"] == run.steps
    assert doc["config"]["gain"] == 0.5
    assert doc["duration_s"] > 0


def test_plots_are_written(capsys, log_path, tmp_path):
    out_dir = tmp_path / "plots"
    code, out, err = _cli(capsys, "review", str(log_path), "--plots", str(out_dir))
    assert code == 0, err
    for key, name in PLOT_FILES.items():
        path = out_dir / name
        if key == "sources":  # only a run with feature sources (the optimal relay path)
            assert not path.exists()
            continue
        assert path.exists(), name
        data = path.read_bytes()
        assert data.startswith(PNG_MAGIC) and len(data) > 10_000, name
        assert str(path) in out


def test_plots_of_a_classical_ibvs_run_without_plan_or_joints(tmp_path, run):
    path = tmp_path / "ibvs.mcap"
    with RunLogWriter(path, config={}, K=run.K, width=run.width, height=run.height,
                      T_world_goal=run.T_world_goal, s_goal_px=run.s_goal_px,
                      controller="ibvs", features="points") as writer:
        for k in range(8):
            writer.log_step(run.t_s[k], T_world_cam=run.T_world_cam[k], s_px=run.s_px[k],
                            s_star_px=run.s_goal_px, v_cam=run.v_cam[k], w_cam=run.w_cam[k])
        writer.finish("max_iterations")
    out_dir = tmp_path / "plots"
    assert main(["review", str(path), "--plots", str(out_dir)]) == 0
    written = {p.name for p in out_dir.iterdir()}
    assert written == set(PLOT_FILES.values()) - {PLOT_FILES["joints"], PLOT_FILES["sources"]}


def test_truncated_log_is_reviewed_and_repaired(capsys, log_path, tmp_path):
    cut = tmp_path / "cut.mcap"
    data = log_path.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    code, out, err = _cli(capsys, "review", str(cut))
    assert code == 0, err
    assert "recovered a truncated log" in out and "did not finish" in out

    code, out, _ = _cli(capsys, "review", str(cut), "--json")
    doc = json.loads(out)
    assert doc["recovered"] is True and doc["metrics"]["iterations"] == doc["steps"] > 0

    fixed = tmp_path / "fixed.mcap"
    code, out, err = _cli(capsys, "review", "--repair", str(cut), str(fixed))
    assert code == 0, err
    assert f"wrote {fixed}" in out and "complete log" in out


def _other_program_mcap(path):
    with open(path, "wb") as f:
        writer = Writer(f)
        writer.start(profile="", library="some other recorder")
        schema = writer.register_schema("demo.Reading", "jsonschema", b'{"type":"object"}')
        channel = writer.register_channel("/sensor/reading", "json", schema)
        for i in range(3):
            writer.add_message(channel, i * 1000, json.dumps({"x": i}).encode(), i * 1000)
        writer.finish()


@pytest.mark.parametrize("kind, message", [
    ("missing", "no such file"),
    ("empty", "empty"),
    ("text", "not an MCAP file"),
    ("other", "not a relaynav run log"),
    ("directory", "is a directory"),
])
def test_bad_inputs_exit_nonzero_with_a_clear_message(capsys, tmp_path, kind, message):
    path = tmp_path / f"{kind}.mcap"
    if kind == "empty":
        path.write_bytes(b"")
    elif kind == "text":
        path.write_text("timestamp,x\n0,1\n")
    elif kind == "other":
        _other_program_mcap(path)
    elif kind == "directory":
        path.mkdir()
    code, out, err = _cli(capsys, "review", str(path))
    assert code != 0
    assert message in err and str(path) in err
    assert "Traceback" not in err and "Traceback" not in out


def test_other_program_mcap_names_its_topics(capsys, tmp_path):
    path = tmp_path / "other.mcap"
    _other_program_mcap(path)
    code, _, err = _cli(capsys, "review", str(path), "--json")
    assert code == 2
    assert "/sensor/reading" in err and "some other recorder" in err


def test_review_needs_a_log_or_repair(capsys):
    code, _, err = _cli(capsys, "review")
    assert code == 2 and "give a log" in err


def test_a_log_cut_inside_its_first_record_is_refused(capsys, tmp_path, log_path):
    path = tmp_path / "tiny.mcap"
    path.write_bytes(log_path.read_bytes()[:40])
    code, _, err = _cli(capsys, "review", str(path))
    assert code == 2 and "truncated" in err and "Traceback" not in err


def test_export_frames_of_a_new_an_old_and_a_cut_log(tmp_path, capsys):
    from pathlib import Path

    import numpy as np

    from relaynav.cli.main import main
    from relaynav.image_files import read_image_bgr, read_image_pose
    from relaynav.logs import read_run_log
    from relaynav.logs.synthetic import make_synthetic_run, write_synthetic_log

    run = make_synthetic_run(10, width=160, height=120, seed=2)
    new = tmp_path / "new.mcap"
    write_synthetic_log(new, run, chunk_size=16 * 1024)
    old = Path(__file__).parent / "data" / "jsonschema-v1-synthetic.mcap"
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(new.read_bytes()[: new.stat().st_size // 2])
    for log_path, steps in ((new, 10), (old, 12), (cut, None)):
        out = tmp_path / f"frames-{log_path.stem}"
        assert main(["review", str(log_path), "--export-frames", str(out)]) == 0
        assert "exported" in capsys.readouterr().out
        frames = sorted(out.glob("frame-*.jpg"))
        log = read_run_log(log_path)
        assert len(frames) == (steps if steps is not None else log.steps) > 0
        img = read_image_bgr(frames[-1])
        assert img.shape == (log.height, log.width, 3)
        np.testing.assert_allclose(read_image_pose(frames[-1]).T_world_cam, log.T_world_cam[len(frames) - 1])
        assert (out / "frames.csv").read_text().count("\n") == len(frames) + 1
    # the exported JPEG is the logged one: its pixels are the synthetic image's, up to JPEG loss
    first = read_image_bgr(tmp_path / "frames-new" / "frame-000000.jpg")[..., ::-1].astype(int)
    assert np.abs(first - run.image(0).astype(int)).mean() < 3.0


def test_review_lists_each_stage_of_K_and_marks_the_replans(tmp_path, capsys, run):
    """The calibration report written into the log comes back whole: the review names each
    stage of K (time, event, K with its standard deviation, the reason, REPLANNED at a
    replan) and the figures' replan marks are at the replans' times."""
    from relaynav.logs import read_run_log
    from relaynav.logs.plots import replan_times_s

    K_user, K_new, std = [600.0, 610.0, 400.0, 100.0], [415.7, 415.6, 319.5, 239.5], [0.83, 0.84, 0.5, 0.6]
    events = [
        {"t_s": 0.0, "event": "start", "K_px": K_user, "std_px": None, "n_views": 0, "replanned": False,
         "reason": "calibrating turn first"},
        {"t_s": 0.4, "event": "accepted", "K_px": K_new, "std_px": std, "n_views": 9, "replanned": False,
         "reason": "accepted from 9 images"},
        {"t_s": 0.8, "event": "refined", "K_px": K_new, "std_px": std, "n_views": 14, "replanned": True,
         "reason": "refined from 14 images"},
    ]
    report = {"mode": "auto", "K_user_px": K_user, "K_final_px": K_new, "K_final_std_px": std,
              "accepted_t_s": 0.4, "n_replans": 1, "events": events, "note": "K accepted at t = 0.40 s"}
    path = tmp_path / "cal.mcap"
    writer = write_synthetic_log(path, run, images=False, finish=False)
    writer.log_calibration(report)
    writer.finish(run.status[-1])
    assert read_run_log(path).calibration["events"] == events
    assert replan_times_s(read_run_log(path)) == [0.8]
    code, out, err = _cli(capsys, "review", str(path))
    assert code == 0, err
    lines = out.splitlines()
    head = next(i for i, line in enumerate(lines) if line.startswith("  calibration auto on the way: 1 replan(s)"))
    assert "415.7 ± 0.83, 415.6 ± 0.84, 319.5 ± 0.50, 239.5 ± 0.60" in lines[head]
    assert "(given (600.0, 610.0, 400.0, 100.0))" in lines[head]
    stages = lines[head + 1: head + 4]
    for line, e in zip(stages, events):
        assert f"{e['t_s']:6.2f} s" in line and e["event"] in line and e["reason"] in line
        assert ("REPLANNED" in line) == e["replanned"]
    assert "(600.0, 610.0, 400.0, 100.0)" in stages[0] and "±" not in stages[0]


def test_a_replan_is_logged_and_read_back_as_the_runs_plan(tmp_path, run):
    """A run that replanned logs each plan: the reader's plan is the last one (its poses,
    image trajectory and times as written), the plan summary stays the first plan's."""
    from relaynav.logs import read_run_log

    path = tmp_path / "replanned.mcap"
    writer = write_synthetic_log(path, run, images=False, finish=False)
    half = run.steps // 2
    T2 = run.T_world_cam_planned[half:].copy()
    T2[:, 2, 3] += 0.01  # another plan: 1 cm higher
    s2 = run.s_star_px[half:] + 3.0
    t2 = run.t_s[half:]
    writer.log_plan(T2, s2, t_planned_s=t2, t_start_s=float(t2[0]))
    writer.finish(run.status[-1])
    log = read_run_log(path)
    assert log.plan_start_s == (0.0, float(t2[0]))
    np.testing.assert_allclose(log.planned_T_world_cam, T2, atol=1e-12)
    np.testing.assert_allclose(log.planned_s_star_px, s2, atol=1e-9)
    np.testing.assert_allclose(log.planned_t_s, t2, atol=1e-12)
    assert log.plan_info["criterion"] == "straight line"
    one = tmp_path / "one.mcap"
    write_synthetic_log(one, run, images=False)
    assert read_run_log(one).plan_start_s == (0.0,)


def test_a_calibrating_turn_before_the_servo_is_named_with_its_share_of_the_run(tmp_path, capsys, run):
    """A log whose first steps are a turn about the camera centre (status calibrating_turn,
    4 points of its own, no goal for them) and then the servo (its plan starting at the
    turn's end): the review names the turn, its times, steps, points, how far it turned
    (12 deg, by construction) and its share of the run's time and path; the metrics are
    the whole run's, the tracking error the plan's alone. A log without a turn has none."""
    from relaynav.geometry.camera import make_pose
    from relaynav.logs import read_run_log
    from relaynav.logs.review import TURN_STATUS, calibrating_turn, format_review, review_log, review_to_dict

    dt, angles = 0.05, np.deg2rad([0.0, 4.0, 8.0, 12.0, 8.0, 4.0])
    t0 = dt * len(angles)                                        # the servo's first step: back at the start
    t_servo = run.t_s - run.t_s[0]                               # the servo's own times, from 0
    T0 = run.T_world_cam[0]
    p, n = 4, run.s_goal_px.shape[0]
    pad = np.full((p, 2), np.nan)
    path = tmp_path / "turn.mcap"
    writer = RunLogWriter(path, config={"controller": run.controller}, K=run.K, width=run.width, height=run.height,
                          T_world_goal=run.T_world_goal, s_goal_px=np.vstack([pad, run.s_goal_px]),
                          controller=run.controller, features=run.features)
    for k, a in enumerate(angles):                                # about the optical axis, centre fixed
        Rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
        s_turn = np.array([[100.0, 100.0], [200.0, 100.0], [200.0, 150.0], [100.0, 150.0]]) + k
        writer.log_step(k * dt, T_world_cam=make_pose(T0[:3, :3] @ Rz, T0[:3, 3]),
                        s_px=np.vstack([s_turn, np.full((n, 2), np.nan)]), v_cam=np.zeros(3),
                        w_cam=np.zeros(3), status=TURN_STATUS)
    writer.log_plan(run.T_world_cam_planned, np.concatenate([np.full((run.steps, p, 2), np.nan), run.s_star_px], 1),
                    t_planned_s=t0 + t_servo, summary={"criterion": "straight line"}, t_start_s=t0)
    for k in range(run.steps):
        writer.log_step(t0 + t_servo[k], T_world_cam=run.T_world_cam[k], s_px=np.vstack([pad, run.s_px[k]]),
                        s_star_px=np.vstack([pad, run.s_star_px[k]]), v_cam=run.v_cam[k], w_cam=run.w_cam[k])
    writer.finish("converged")

    log = read_run_log(path)
    assert log.plan_start_s == (t0,) and log.plan_info["criterion"] == "straight line"   # the first plan, later
    turn = calibrating_turn(log)
    c = run.T_world_cam[:, :3, 3]
    run_path = float(np.linalg.norm(np.diff(c, axis=0), axis=1).sum())
    assert turn["steps"] == len(angles) and turn["servo_steps"] == run.steps and turn["tracked_points"] == p
    assert turn["t_start_s"] == 0.0 and turn["t_end_s"] == pytest.approx(t0)
    assert turn["max_rotation_deg"] == pytest.approx(12.0) and turn["max_centre_offset_m"] < 1e-12
    assert turn["path_length_m"] < 1e-12 and turn["run_path_length_m"] == pytest.approx(run_path)
    assert turn["run_time_s"] == pytest.approx(t0 + t_servo[-1])
    servo_only = compute_run_metrics(
        t_servo, c, run.T_world_cam[:, :3, :3], run.s_px, run.s_star_px, run.s_goal_px, run.T_world_goal,
        run.width, run.height, status="converged", controller=run.controller, features=run.features)
    rev = review_log(path)
    assert rev.metrics.sim_time_s == pytest.approx(t0 + t_servo[-1]) and rev.metrics.iterations == log.steps
    assert rev.metrics.path_length_m == pytest.approx(run_path)
    for key in ("max_tracking_error_px", "final_error_px", "final_position_error_m"):
        assert getattr(rev.metrics, key) == pytest.approx(getattr(servo_only, key)), key
    assert review_to_dict(rev)["turn"] == pytest.approx(turn)
    line = next(ln for ln in format_review(rev).splitlines() if ln.startswith("  turn "))
    assert "a calibrating turn first: t 0.00-0.30 s, 6 steps" in line and "features 0-3" in line
    assert "turned up to 12.0 deg" in line and "then the servo from t 0.30 s (30 steps)" in line
    code, out, _ = _cli(capsys, "review", str(path), "--json")
    assert code == 0 and json.loads(out)["turn"]["steps"] == len(angles)

    plain = tmp_path / "plain.mcap"
    write_synthetic_log(plain, run, images=False)
    rev = review_log(plain)
    assert calibrating_turn(rev.log) is None and review_to_dict(rev)["turn"] is None
    assert not any(ln.startswith("  turn ") for ln in format_review(rev).splitlines())
