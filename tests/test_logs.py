"""RunLogWriter / read_run_log / repair_log on a synthetic run with known geometry."""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest
from mcap.reader import make_reader

from relaynav.errors import InputError, LogError
from relaynav.geometry.camera import project_points
from relaynav.logs import RunLogWriter, read_run_log, repair_log, review_log
from relaynav.logs.reader import read_messages
from relaynav.logs.synthetic import make_synthetic_run, write_synthetic_log
from relaynav.metrics import compute_run_metrics

EXPECTED_SCHEMAS = {
    "/camera/image/compressed": "foxglove.CompressedImage",
    "/camera/calibration": "foxglove.CameraCalibration",
    "/tf": "foxglove.FrameTransforms",
    "/camera/annotations": "foxglove.ImageAnnotations",
    "/scene/paths": "foxglove.SceneUpdate",
    "/robot/joints": "foxglove.JointStates",
    "/log": "foxglove.Log",
    "/servo/errors": "relaynav.ServoErrors",
    "/servo/velocity": "relaynav.CameraTwist",
    "/servo/status": "relaynav.ServoStatus",
    "/servo/step": "relaynav.ServoStep",
}
STEPS = 40


@pytest.fixture(scope="module")
def run():
    return make_synthetic_run(STEPS, width=320, height=240, seed=3)


@pytest.fixture(scope="module")
def log_path(tmp_path_factory, run):
    path = tmp_path_factory.mktemp("logs") / "run.mcap"
    # small chunks so that a cut file keeps several complete chunks
    write_synthetic_log(path, run, chunk_size=48 * 1024)
    return path


def _metrics_of(run, status="converged"):
    return compute_run_metrics(run.t_s, run.T_world_cam[:, :3, 3], run.T_world_cam[:, :3, :3],
                               run.s_px, run.s_star_px, run.s_goal_px, run.T_world_goal,
                               run.width, run.height, run.q_norm, status=status,
                               controller=run.controller, features=run.features)


def _writer(path, run, **kw):
    return RunLogWriter(path, config={"gain": 0.5}, K=run.K, width=run.width,
                        height=run.height, T_world_goal=run.T_world_goal,
                        s_goal_px=run.s_goal_px, controller="ibvs", features="points", **kw)


def _log_steps(writer, run, count, **kw):
    for k in range(count):
        writer.log_step(run.t_s[k], T_world_cam=run.T_world_cam[k], s_px=run.s_px[k],
                        s_star_px=run.s_star_px[k], v_cam=run.v_cam[k], w_cam=run.w_cam[k],
                        **kw)


def test_synthetic_run_is_a_straight_line_with_projected_points(run):
    c = run.T_world_cam_planned[:, :3, 3]
    d = np.cross(c - c[0], c[-1] - c[0])
    assert np.allclose(d, 0.0, atol=1e-12)            # planned centres on the chord
    x, _ = project_points(run.K, run.T_world_goal, run.p_world)
    assert np.allclose(x, run.s_goal_px)


def test_every_topic_has_foxglove_schema_and_parses(log_path, run):
    with open(log_path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        by_topic = {ch.topic: summary.schemas[ch.schema_id] for ch in summary.channels.values()}
        assert {t: s.name for t, s in by_topic.items()} == EXPECTED_SCHEMAS
        for ch in summary.channels.values():
            schema = summary.schemas[ch.schema_id]
            if schema.name.startswith("foxglove."):     # the SDK's well-known messages
                assert ch.message_encoding == "protobuf" and schema.encoding == "protobuf"
            else:
                assert ch.message_encoding == "json"
                assert schema.encoding == "jsonschema"
                assert json.loads(schema.data)["title"] == schema.name
        counts = {summary.channels[c].topic: n
                  for c, n in summary.statistics.channel_message_counts.items()}
        assert counts["/camera/image/compressed"] == STEPS
        assert counts["/servo/step"] == STEPS
        assert counts["/tf"] == STEPS                   # one FrameTransforms of 4 per step
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
        attachments = {a.name: a for a in reader.iter_attachments()}
    messages: dict[str, list] = {t: [] for t in EXPECTED_SCHEMAS}
    last_time = {}
    for m in read_messages(log_path):
        messages[m.topic].append((m.log_time, m.data))
        assert m.log_time >= last_time.get(m.topic, 0)
        last_time[m.topic] = m.log_time
    start_ns = int(metadata["relaynav.run"]["start_unix_ns"])

    # images: JPEG of the right size, on the optical frame, stamped at start + sim time
    t0, img = messages["/camera/image/compressed"][0]
    assert img["format"] == "jpeg" and img["frame_id"] == "camera_optical"
    decoded = cv2.imdecode(np.frombuffer(img["data"], np.uint8), cv2.IMREAD_COLOR)
    assert decoded.shape == (run.height, run.width, 3)
    assert t0 == start_ns + round(run.t_s[0] * 1e9)
    assert img["timestamp"]["seconds"] * 10**9 + img["timestamp"]["nanos"] == t0

    cal = messages["/camera/calibration"][0][1]
    assert cal["width"] == run.width and cal["height"] == run.height
    assert np.allclose(np.reshape(cal["K"], (3, 3)), run.K)
    assert np.allclose(np.reshape(cal["P"], (3, 4))[:, :3], run.K)

    # frames: world -> link6 -> camera_link -> camera_optical, world -> goal_camera
    tfs = [(t, tf) for t, m in messages["/tf"] for tf in m["transforms"]]
    pairs = {(m["parent_frame_id"], m["child_frame_id"]) for _, m in tfs}
    assert pairs == {("world", "link6"), ("link6", "camera_link"),
                     ("camera_link", "camera_optical"), ("world", "goal_camera")}
    tf_times = {t for t, _ in tfs}
    assert tf_times == {t for t, _ in messages["/camera/image/compressed"]}
    goal_tf = next(m for _, m in tfs if m["child_frame_id"] == "goal_camera")
    assert np.allclose([goal_tf["translation"][k] for k in "xyz"], run.T_world_goal[:3, 3])

    # annotations: goal, planned, current point sets in three colours, +0.5 px
    ann = messages["/camera/annotations"][0][1]
    assert len(ann["points"]) == 3
    colours = {json.dumps(p["outline_color"], sort_keys=True) for p in ann["points"]}
    assert len(colours) == 3
    goal = np.array([[p["x"], p["y"]] for p in ann["points"][0]["points"]])
    assert np.allclose(goal, run.s_goal_px + 0.5, atol=1e-3)

    scene = messages["/scene/paths"][-1][1]
    ids = {e["id"] for e in scene["entities"]}
    assert {"planned_path", "executed_path", "start", "goal"} <= ids
    executed = next(e for e in scene["entities"] if e["id"] == "executed_path")
    assert executed["frame_id"] == "world" and len(executed["lines"][0]["points"]) == STEPS

    err = messages["/servo/errors"][0][1]
    assert set(err) >= {"tracking_error_px", "goal_error_px"}
    vel = messages["/servo/velocity"][5][1]
    assert np.allclose([vel["v"][k] for k in "xyz"], run.v_cam[5])
    joints = messages["/robot/joints"][0][1]
    assert np.allclose([j["position"] for j in joints["joints"]], run.q[0])
    assert np.allclose(messages["/servo/step"][0][1]["q_norm"], run.q_norm[0])
    statuses = [m for _, m in messages["/servo/status"]]
    assert statuses[-1]["final"] and statuses[-1]["status"] == "converged"
    logs = [m["message"] for _, m in messages["/log"]]
    assert logs[0].startswith("run started") and logs[-1] == "run ended: converged"

    # a lost feature is null in the raw step record
    lost_step = messages["/servo/step"][STEPS // 3][1]
    assert lost_step["s_px"][0] == [None, None]

    assert {"relaynav.run", "relaynav.config", "relaynav.versions", "relaynav.plan",
            "relaynav.result"} <= set(metadata)
    assert metadata["relaynav.run"]["controller"] == run.controller
    assert json.loads(metadata["relaynav.config"]["gain"]) == 0.5
    assert {"relaynav", "numpy", "opencv", "mcap"} <= set(metadata["relaynav.versions"])
    assert metadata["relaynav.result"]["status"] == "converged"
    plan = json.loads(attachments["planned_path.json"].data)
    assert np.allclose(plan["T_world_cam"], run.T_world_cam_planned)


def test_metrics_from_the_log_equal_those_of_the_arrays(log_path, run):
    log = read_run_log(log_path)
    assert not log.recovered and log.finished and log.status == "converged"
    assert log.steps == STEPS
    np.testing.assert_allclose(log.T_world_cam, run.T_world_cam)
    np.testing.assert_array_equal(np.isnan(log.s_px), np.isnan(run.s_px))
    np.testing.assert_allclose(log.s_px, run.s_px)
    np.testing.assert_allclose(log.q_norm, run.q_norm)
    np.testing.assert_allclose(log.planned_s_star_px, run.s_star_px)
    assert log.config["scene"] == {"name": "synthetic", "points": len(run.p_world)}

    expected = _metrics_of(run).to_dict()
    recomputed = log.compute_metrics().to_dict()
    assert recomputed.keys() == expected.keys()
    for key, value in expected.items():
        assert recomputed[key] == (pytest.approx(value, rel=1e-12, abs=1e-12)
                                   if isinstance(value, float) else value), key
    assert log.logged_metrics == expected          # what the writer stored at the end


def test_log_cut_at_half_is_recovered_and_repaired(log_path, tmp_path):
    cut = tmp_path / "cut.mcap"
    data = log_path.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    with open(cut, "rb") as f, pytest.raises(Exception):
        make_reader(f).get_summary().statistics   # the seeking reader cannot use it

    review = review_log(cut)
    log = review.log
    assert log.recovered and not log.finished
    assert "recovered" in log.recovery_message and "truncated" in log.recovery_message
    assert 0 < log.steps < STEPS
    assert log.status == "running"
    assert review.metrics is not None and review.metrics.iterations == log.steps

    out = tmp_path / "repaired.mcap"
    result = repair_log(cut, out)
    assert not result.was_complete and result.messages == log.message_count
    with open(out, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary.statistics.message_count == result.messages
        assert sum(1 for _ in reader.iter_messages()) == result.messages
        names = {m.name for m in reader.iter_metadata()}
        assert "relaynav.recovery" in names
    repaired = read_run_log(out)
    assert not repaired.recovered and repaired.steps == log.steps
    np.testing.assert_allclose(repaired.s_px, log.s_px)


def test_exception_inside_the_writer_leaves_a_closed_log_with_status_error(tmp_path, run):
    path = tmp_path / "error.mcap"
    with pytest.raises(RuntimeError, match="simulated failure"):
        with _writer(path, run) as writer:
            _log_steps(writer, run, 5)
            raise RuntimeError("simulated failure")
    assert writer.finished
    with open(path, "rb") as f:
        assert make_reader(f).get_summary() is not None       # footer and summary written
    log = read_run_log(path)
    assert not log.recovered and log.finished
    assert log.status == "error" and "simulated failure" in log.detail
    assert log.steps == 5
    assert log.logged_metrics["status"] == "error" and log.logged_metrics["iterations"] == 5


def test_keyboard_interrupt_is_recorded_as_interrupted(tmp_path, run):
    path = tmp_path / "interrupted.mcap"
    with pytest.raises(KeyboardInterrupt):
        with _writer(path, run) as writer:
            _log_steps(writer, run, 3)
            raise KeyboardInterrupt
    assert read_run_log(path).status == "interrupted"


def test_free_camera_without_images_or_plan(tmp_path, run):
    path = tmp_path / "free.mcap"
    with _writer(path, run) as writer:
        _log_steps(writer, run, 6)
        metrics = writer.finish("converged")
    assert metrics.min_joint_margin is None and metrics.iterations == 6
    log = read_run_log(path)
    assert log.topic("/camera/image/compressed").count == 0
    assert log.topic("/robot/joints").count == 0
    assert log.q_norm is None and log.T_world_link6 is None and log.robot is None
    assert log.planned_T_world_cam is None
    assert log.compute_metrics() == metrics


def test_writer_checks_its_inputs(tmp_path, run):
    with _writer(tmp_path / "bad.mcap", run) as writer:
        _log_steps(writer, run, 2)
        with pytest.raises(InputError, match="increase"):
            writer.log_step(run.t_s[0], T_world_cam=run.T_world_cam[0], s_px=run.s_px[0],
                            v_cam=np.zeros(3), w_cam=np.zeros(3))
        with pytest.raises(InputError, match="s_px"):
            writer.log_step(run.t_s[5], T_world_cam=run.T_world_cam[5], s_px=run.s_px[5, :2],
                            v_cam=np.zeros(3), w_cam=np.zeros(3))
        with pytest.raises(InputError, match="uint8"):
            writer.log_step(run.t_s[5], T_world_cam=run.T_world_cam[5], s_px=run.s_px[5],
                            v_cam=np.zeros(3), w_cam=np.zeros(3),
                            image_rgb=np.zeros((4, 4, 3)))
    assert read_run_log(tmp_path / "bad.mcap").steps == 2
    with pytest.raises(InputError, match="config"):
        RunLogWriter(tmp_path / "bad2.mcap", config=[1], K=run.K, width=1, height=1,
                     T_world_goal=np.eye(4), s_goal_px=np.zeros((1, 2)), controller="c",
                     features="f")


def test_bad_files_raise_log_error_naming_the_file(tmp_path):
    with pytest.raises(LogError, match="no such file"):
        read_run_log(tmp_path / "missing.mcap")
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    with pytest.raises(LogError, match="empty"):
        read_run_log(empty)
    text = tmp_path / "notes.mcap"
    text.write_text("hello, not an mcap\n")
    with pytest.raises(LogError, match="not an MCAP file") as info:
        read_run_log(text)
    assert str(text) in str(info.value)
    with pytest.raises(LogError, match="not an MCAP file"):
        repair_log(text, tmp_path / "out.mcap")


def test_repair_refuses_to_overwrite_its_input(log_path, tmp_path):
    copy = tmp_path / "copy.mcap"
    shutil.copy(log_path, copy)
    with pytest.raises(LogError, match="overwrite"):
        repair_log(copy, copy)
    result = repair_log(copy, tmp_path / "again.mcap")       # an intact file copies as is
    assert result.was_complete
    assert read_run_log(tmp_path / "again.mcap").steps == STEPS


def test_a_run_log_starts_at_the_wall_clock_start_and_survives_a_cut(tmp_path):
    import time

    from relaynav.tasks import TaskConfig, run_task

    cfg = TaskConfig(robot="free", features="ideal", renderer="tiny", width_px=320, height_px=240,
                     displacement=(0.03, 0.0, 0.0, 0.0, 0.0, 5.0), max_time_s=3.0, n_ideal_points=20)
    path = tmp_path / "run.mcap"
    t_before = time.time_ns()
    result = run_task(cfg, log_path=path)
    t_after = time.time_ns()
    assert result.metrics.status == "converged"
    log = read_run_log(path)
    start_ns = int(log.run_info["start_unix_ns"])
    assert log.run_info["time_base"] == "wall_clock_start+sim_time"
    assert t_before <= start_ns <= t_after
    messages = read_messages(path)
    assert min(m.log_time for m in messages) == messages[0].log_time == start_ns
    steps = [m for m in messages if m.topic == "/servo/step"]
    offsets = np.array([m.log_time - start_ns for m in steps]) / 1e9
    np.testing.assert_allclose(offsets, result.servo.t_s, atol=1e-9)   # the simulated time
    images = [m for m in messages if m.topic == "/camera/image/compressed"]
    assert [m.log_time for m in images] == [m.log_time for m in steps]
    stamp = images[0].data["timestamp"]
    assert stamp["seconds"] * 10**9 + stamp["nanos"] == images[0].log_time

    cut = tmp_path / "cut.mcap"
    data = path.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    review = review_log(cut)
    assert review.log.recovered and 0 < review.log.steps < log.steps
    np.testing.assert_allclose(review.log.T_world_cam, log.T_world_cam[: review.log.steps])
    assert review.metrics.iterations == review.log.steps
