"""docs/foxglove-layout.json: up to date with its tool, and about the topics the writer writes."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

from relaynav.logs import schemas as S

ROOT = Path(__file__).resolve().parents[1]


def _walk(node):
    if isinstance(node, dict):
        if node.get("type") == "panel":
            yield node
        for v in node.values():
            yield from _walk(v)
    elif isinstance(node, list):
        for v in node:
            yield from _walk(v)


def test_layout_file_is_the_tools_output_and_names_logged_topics():
    spec = importlib.util.spec_from_file_location("make_layout", ROOT / "tools" / "make_foxglove_layout.py")
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    doc = json.loads((ROOT / "docs" / "foxglove-layout.json").read_text())
    assert doc == json.loads(tool.build_layout().to_json())
    panels = {p["panelType"]: p for p in _walk(doc["content"])}
    assert {"Image", "ThreeDee", "Plot", "Log"} <= set(panels)
    image = panels["Image"]["config"]["imageMode"]
    assert S.FOXGLOVE_TOPICS[image["imageTopic"]] == image["imageSchemaName"] == "foxglove.CompressedImage"
    assert image["calibrationTopic"] in S.FOXGLOVE_TOPICS and set(image["annotations"]) == {"/camera/annotations"}
    assert "/scene/paths" in panels["ThreeDee"]["config"]["topics"]
    plotted = [s["value"] for p in _walk(doc["content"]) if p["panelType"] == "Plot" for s in p["config"]["paths"]]
    for path in plotted:                      # /topic.field.sub: a field of the topic's JSON schema
        topic, *fields = path.split(".")
        props = S.JSON_TOPICS[topic]["properties"]
        for f in fields:
            assert f in props, path
            props = props[f].get("properties", {})
