"""Review figures: relay segments in their own colours, planned points outside the image
marked, camera frames on equal 3D axes, tracking error only where there is a plan."""

from __future__ import annotations

from types import SimpleNamespace

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from relaynav.cli.main import main  # noqa: E402
from relaynav.logs import RunLogWriter  # noqa: E402
from relaynav.logs.plots import (C_SEGMENTS, feature_sources, panel_sources, replan_times_s, has_plan, outside_image, panel_path3d, panel_planned,  # noqa: E402
                                 panel_tracking_error, point_segments)
from relaynav.logs.reader import read_run_log  # noqa: E402
from relaynav.logs.synthetic import make_synthetic_run, write_synthetic_log  # noqa: E402


@pytest.fixture(scope="module")
def run():
    return make_synthetic_run(20, width=320, height=240, seed=2, robot=False)


@pytest.fixture(scope="module")
def planned_log(tmp_path_factory, run):
    path = tmp_path_factory.mktemp("plots") / "planned.mcap"
    write_synthetic_log(path, run, images=False)
    return read_run_log(path)


@pytest.fixture(scope="module")
def ibvs_log(tmp_path_factory, run):
    path = tmp_path_factory.mktemp("plots") / "ibvs.mcap"
    with RunLogWriter(path, config={}, K=run.K, width=run.width, height=run.height,
                      T_world_goal=run.T_world_goal, s_goal_px=run.s_goal_px,
                      controller="ibvs", features="points") as writer:
        for k in range(8):
            writer.log_step(run.t_s[k], T_world_cam=run.T_world_cam[k], s_px=run.s_px[k],
                            s_star_px=run.s_goal_px, v_cam=run.v_cam[k], w_cam=run.w_cam[k])
        writer.finish("converged")
    return path


def relay_log():
    """A relay run in miniature: 3 segments of 2 points each, defined on their own times
    (overlapping over the hand-over windows), one planned point leaving the image."""
    t = np.linspace(0.0, 9.0, 91)
    s = np.full((91, 6, 2), np.nan)
    for k, (a, b) in enumerate(((0.0, 3.3), (2.7, 6.3), (5.7, 9.0))):
        on = (t >= a) & (t <= b)
        for j in range(2):
            s[on, 2 * k + j] = np.column_stack([50 + 100 * k + 10 * j + t[on], 100 + 5 * t[on]])
    s[40:45, 3, 0] = 400.0  # point 3 (segment 2) planned outside the 320 px wide image
    return SimpleNamespace(width=320, height=240, plan_info={"segment_times_s": [0.0, 3.0, 6.0, 9.0]},
                           planned_s_star_px=s, planned_t_s=t, s_star_px=s, t_s=t, steps=91,
                           s_goal_px=s[-1], controller="planned-relay")


def test_points_are_assigned_to_their_relay_segment():
    log = relay_log()
    assert point_segments(log, log.t_s, log.s_star_px).tolist() == [0, 0, 1, 1, 2, 2]
    log.plan_info = {"segment_times_s": [0.0, 9.0]}  # a two-image run: no segments
    assert point_segments(log, log.t_s, log.s_star_px) is None


def test_planned_panel_colours_segments_and_marks_points_outside():
    log = relay_log()
    out = outside_image(log, log.s_star_px)
    assert out.sum() == 5 and out.any(axis=0).tolist() == [False, False, False, True, False, False]
    fig, ax = plt.subplots()
    try:
        panel_planned(ax, log)
        labels = [t.get_text() for t in ax.get_legend().get_texts()]
        assert "planned outside the image (1 point)" in labels
        assert {f"planned: segment {k} (I{k - 1} to I{k})" for k in (1, 2, 3)} <= set(labels)
        colours = {line.get_label(): matplotlib.colors.to_hex(line.get_color()) for line in ax.get_lines()}
        assert [colours[f"planned: segment {k} (I{k - 1} to I{k})"] for k in (1, 2, 3)] == list(C_SEGMENTS[:3])
    finally:
        plt.close(fig)


def test_feature_sources_are_read_from_the_plan_coverage_and_stacked_per_image():
    # two relays between start (0) and goal (3): the coverage samples of the plan summary
    cov = [{"t": 0.0, "sources": [[0, 90], [1, 40], [2, 0], [3, 0]]},
           {"t": 0.5, "sources": [[0, 10], [1, 60], [2, 50], [3, 5]]},
           {"t": 1.0, "sources": [[0, 0], [1, 0], [2, 30], [3, 120]]}]
    log = SimpleNamespace(plan_info={"coverage": cov}, planned_t_s=np.linspace(0.0, 8.0, 5))
    t, n, labels = feature_sources(log)
    assert t.tolist() == [0.0, 4.0, 8.0]  # normalized time scaled by the plan's duration
    assert labels == ["start image", "relay image 1", "relay image 2", "goal image"]
    assert n[:, 0].tolist() == [90, 10, 0] and n[:, 3].tolist() == [0, 5, 120]
    fig, ax = plt.subplots()
    try:
        panel_sources(ax, log)
        assert [x.get_text() for x in ax.get_legend().get_texts()] == labels
    finally:
        plt.close(fig)
    assert feature_sources(SimpleNamespace(plan_info={}, planned_t_s=None)) is None  # no sources: no figure


def test_3d_path_has_camera_frames_on_equal_axes(planned_log):
    fig = plt.figure()
    try:
        ax = fig.add_subplot(projection="3d")
        n_before = len(ax.get_lines())
        panel_path3d(ax, planned_log)
        spans = [np.diff(lim)[0] for lim in (ax.get_xlim(), ax.get_ylim(), ax.get_zlim())]
        assert np.allclose(spans, spans[0])
        assert np.allclose(ax.get_box_aspect() / ax.get_box_aspect()[0], 1.0)
        # goal + 6 poses along the path, three axes each, plus the planned and executed paths
        assert len(ax.get_lines()) - n_before == 2 + 7 * 3
        assert "camera frames (x, y, optical axis)" in [t.get_text() for t in ax.get_legend().get_texts()]
    finally:
        plt.close(fig)


def test_tracking_error_only_where_there_is_a_plan(planned_log, ibvs_log, capsys):
    log = read_run_log(ibvs_log)
    assert has_plan(planned_log) and not has_plan(log)
    fig, ax = plt.subplots()
    try:
        panel_tracking_error(ax, log)
        assert not ax.get_lines()  # nothing drawn: the goal error is panel (d)
        assert "no planned trajectory" in ax.texts[0].get_text()
    finally:
        plt.close(fig)
    assert main(["review", str(ibvs_log)]) == 0
    line = next(ln for ln in capsys.readouterr().out.splitlines() if "max_tracking_error_px" in ln)
    assert line.split()[1:] == ["-", "(no", "planned", "trajectory)"]


def test_a_self_calibration_report_is_logged_read_back_and_its_replans_marked(tmp_path, run):
    from relaynav.logs.review import format_review, review_log

    events = [{"t_s": 0.0, "event": "start", "K_px": [200.0, 200.0, 160.0, 120.0], "std_px": None,
               "n_views": 0, "replanned": False, "reason": "the user's K"},
              {"t_s": 0.4, "event": "accepted", "K_px": [280.0, 281.0, 161.0, 119.0], "std_px": [0.9, 0.9, 0.3, 0.3],
               "n_views": 9, "replanned": True, "reason": "K accepted"},
              {"t_s": 0.8, "event": "refined", "K_px": [279.0, 279.5, 160.2, 119.8], "std_px": [0.5, 0.5, 0.2, 0.2],
               "n_views": 14, "replanned": True, "reason": "K moved by more than its std"}]
    report = {"mode": "auto", "K_user_px": [200.0, 200.0, 160.0, 120.0], "K_final_px": [279.0, 279.5, 160.2, 119.8],
              "n_replans": 2, "events": events, "note": "K self-calibrated on the way"}
    path = tmp_path / "calibrated.mcap"
    writer = write_synthetic_log(path, run, images=False, finish=False)
    writer.log_calibration(report)
    writer.finish("converged")
    log = read_run_log(path)
    assert log.calibration == report
    assert replan_times_s(log) == [0.4, 0.8]
    fig, ax = plt.subplots()
    try:
        panel_tracking_error(ax, log)
        assert "replanned with a new K" in [t.get_text() for t in ax.get_legend().get_texts()]
    finally:
        plt.close(fig)
    assert "calibration auto on the way: 2 replan(s)" in format_review(review_log(path))
    write_synthetic_log(tmp_path / "plain.mcap", run, images=False)  # a run without self-calibration
    plain = read_run_log(tmp_path / "plain.mcap")
    assert plain.calibration is None and replan_times_s(plain) == []
