"""Logs written by earlier versions of the writer are still read and reviewed."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from relaynav.logs import review_log
from relaynav.logs.synthetic import make_synthetic_run

DATA = Path(__file__).parent / "data"


def test_jsonschema_synthetic_log_reads_back_its_known_run():
    run = make_synthetic_run(12, width=160, height=120, seed=5)
    review = review_log(DATA / "jsonschema-v1-synthetic.mcap")
    log = review.log
    assert log.finished and not log.recovered and log.status == "converged"
    assert log.steps == 12 and log.robot == "xarm6"
    np.testing.assert_allclose(log.t_s, run.t_s)
    np.testing.assert_allclose(log.T_world_cam, run.T_world_cam)
    np.testing.assert_allclose(log.s_px, run.s_px)            # NaN where the feature was lost
    np.testing.assert_allclose(log.q_norm, run.q_norm)
    np.testing.assert_allclose(log.planned_s_star_px, run.s_star_px)
    assert log.topic("/camera/image/compressed").count == 12
    assert log.topic("/tf").schema_name == "foxglove.FrameTransform"
    assert review.metrics.to_dict() == pytest.approx(log.logged_metrics)


def test_jsonschema_run_log_is_reviewed_with_its_metrics():
    review = review_log(DATA / "jsonschema-v1-run-free-ideal.mcap")
    log = review.log
    assert log.finished and log.status == "converged" and log.steps == 14
    assert log.robot is None and log.width == 160 and log.height == 120
    assert log.config["features"] == "ideal"
    got, logged = review.metrics.to_dict(), log.logged_metrics
    assert got["iterations"] == logged["iterations"] == 14
    assert got["final_position_error_m"] == pytest.approx(logged["final_position_error_m"])
    assert got["final_error_px"] == pytest.approx(logged["final_error_px"], rel=1e-6)
