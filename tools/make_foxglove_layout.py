"""Write docs/foxglove-layout.json: the Foxglove layout for relaynav run logs, live or recorded.

Built with the Foxglove SDK's layout types (``foxglove.layouts``), so the file follows
the schema Foxglove imports. Panels: the camera image with the goal (red), planned (blue)
and current (green) feature annotations; the 3D scene in the world frame with the
planned and executed camera paths and the camera frames; plots of the image errors and
of the commanded camera velocity; the run's log messages.

Usage: python tools/make_foxglove_layout.py [OUT.json]   (default docs/foxglove-layout.json)
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import foxglove.layouts as fl


def build_layout() -> fl.Layout:
    image = fl.ImagePanel(title="camera + features (red goal, blue planned, green current)", config=fl.ImageConfig(
        image_mode=fl.ImageModeConfig(
            image_topic="/camera/image/compressed", image_schema_name="foxglove.CompressedImage",
            calibration_topic="/camera/calibration",
            annotations={"/camera/annotations": fl.ImageAnnotationSettings(visible=True)})))
    scene = fl.ThreeDeePanel(title="3D: planned (blue) and executed (green) camera paths", config=fl.ThreeDeeConfig(
        follow_tf="world", topics={"/scene/paths": fl.BaseRendererSceneUpdateTopicSettings(visible=True)}))

    def plot(title, series):
        return fl.PlotPanel(title=title, config=fl.PlotConfig(
            paths=[fl.PlotSeries(value=v, label=label) for v, label in series], show_legend=True))

    errors = plot("image errors (px)", [
        ("/servo/errors.goal_error_px", "mean error to the goal"),
        ("/servo/errors.tracking_error_px", "mean error to the plan")])
    velocity = plot("camera velocity (camera frame)", [
        ("/servo/velocity.v.x", "vx m/s"), ("/servo/velocity.v.y", "vy m/s"), ("/servo/velocity.v.z", "vz m/s"),
        ("/servo/velocity.w.x", "wx rad/s"), ("/servo/velocity.w.y", "wy rad/s"),
        ("/servo/velocity.w.z", "wz rad/s")])
    log = fl.LogPanel(title="run log", config=fl.LogConfig(topic_to_render="/log"))
    top = fl.SplitContainer(direction="row", items=[fl.SplitItem(content=image, proportion=1),
                                                    fl.SplitItem(content=scene, proportion=1)])
    bottom = fl.SplitContainer(direction="row", items=[fl.SplitItem(content=errors, proportion=1),
                                                       fl.SplitItem(content=velocity, proportion=1),
                                                       fl.SplitItem(content=log, proportion=0.6)])
    return fl.Layout(content=fl.SplitContainer(direction="column", items=[
        fl.SplitItem(content=top, proportion=2), fl.SplitItem(content=bottom, proportion=1)]))


def main(argv: list[str]) -> int:
    out = Path(argv[0]) if argv else Path(__file__).resolve().parents[1] / "docs" / "foxglove-layout.json"
    out.write_text(json.dumps(json.loads(build_layout().to_json()), indent=2) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
