"""``relaynav run --live``: Foxglove's WebSocket protocol, spoken by a real client."""

from __future__ import annotations

import asyncio
import base64
import json
import os
import re
import struct
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

websockets = pytest.importorskip("websockets")

from relaynav.logs.protobuf import parse_descriptor_set  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
WANTED = {"/camera/image/compressed": "foxglove.CompressedImage",
          "/tf": "foxglove.FrameTransforms",
          "/camera/annotations": "foxglove.ImageAnnotations",
          "/servo/status": "relaynav.ServoStatus"}


def _start_live_run(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    cmd = [sys.executable, "-m", "relaynav.cli.main", "run", "--robot", "free", "--features", "ideal",
           "--renderer", "tiny", "--size", "320x240", "--displacement", "0.06", "0.02", "0", "0", "0", "20",
           "--max-time", "8", "--live", "--live-port", "0", "--live-wait", "60",
           "--log", str(tmp_path / "live.mcap")]
    proc = subprocess.Popen(cmd, cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    deadline = time.monotonic() + 60
    lines = []
    while time.monotonic() < deadline:
        line = proc.stderr.readline()
        if not line:
            break
        lines.append(line)
        m = re.search(r"live: ws://127\.0\.0\.1:(\d+)", line)
        if m:
            return proc, int(m.group(1))
    proc.kill()
    raise AssertionError(f"the live server never announced itself: {''.join(lines)}")


async def _watch(port, proc):
    """Connect, subscribe to the wanted channels, collect messages while the run runs."""
    async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"],
                                  max_size=None) as ws:
        assert ws.subprotocol == "foxglove.sdk.v1"
        info = json.loads(await asyncio.wait_for(ws.recv(), 20))
        assert info["op"] == "serverInfo" and info["name"] == "relaynav"
        channels = {}
        while not WANTED.keys() <= channels.keys():
            msg = json.loads(await asyncio.wait_for(ws.recv(), 20))
            if msg["op"] == "advertise":
                channels.update({c["topic"]: c for c in msg["channels"]})
        subs = {i: channels[t] for i, t in enumerate(WANTED, start=1)}
        await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
            {"id": i, "channelId": c["id"]} for i, c in subs.items()]}))
        got: dict[str, list] = {t: [] for t in WANTED}
        running_at_receipt = []
        while True:
            try:
                frame = await asyncio.wait_for(ws.recv(), 30)
            except (websockets.ConnectionClosed, asyncio.TimeoutError):
                break
            if isinstance(frame, bytes) and frame[0] == 1:          # messageData
                sub_id, log_time = struct.unpack_from("<IQ", frame, 1)
                topic = subs[sub_id]["topic"]
                got[topic].append((log_time, frame[13:]))
                running_at_receipt.append(proc.poll() is None)
            if all(len(v) >= 5 for v in got.values()):
                break
        return channels, got, running_at_receipt


def test_live_run_advertises_foxglove_channels_and_streams_while_running(tmp_path):
    t_before = time.time_ns()
    proc, port = _start_live_run(tmp_path)
    try:
        channels, got, running = asyncio.run(_watch(port, proc))
    finally:
        out, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err
    for topic, schema in WANTED.items():
        assert channels[topic]["schemaName"] == schema
        assert len(got[topic]) >= 5, (topic, len(got[topic]))
    assert channels["/camera/image/compressed"]["encoding"] == "protobuf"
    assert all(running), "messages arrived after the servo process had ended"

    # the streamed image decodes with the advertised schema: a 320x240 JPEG on the optical frame
    ch = channels["/camera/image/compressed"]
    schema = parse_descriptor_set(base64.b64decode(ch["schema"]))
    log_time, payload = got["/camera/image/compressed"][0]
    img = schema.decode(ch["schemaName"], payload)
    assert img["format"] == "jpeg" and img["frame_id"] == "camera_optical"
    rgb = cv2.imdecode(np.frombuffer(img["data"], np.uint8), cv2.IMREAD_COLOR)
    assert rgb.shape == (240, 320, 3)
    # stamped with wall-clock time: the run's start + simulated time
    assert t_before < log_time < time.time_ns() + 60e9
    statuses = [json.loads(p)["status"] for _, p in got["/servo/status"]]
    assert statuses[0] == "running"
    assert "log: " in out


def test_a_busy_live_port_is_an_error_naming_it(tmp_path, capsys):
    import socket

    from relaynav.cli.main import main

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        code = main(["run", "--robot", "free", "--features", "ideal", "--renderer", "tiny", "--size", "160x120",
                     "--live", "--live-port", str(port), "--log", str(tmp_path / "x.mcap"),
                     "--displacement", "0.02", "0", "0", "0", "0", "3"])
    assert code == 2
    assert f"cannot start the live server on 127.0.0.1:{port}" in capsys.readouterr().err
    assert main(["run", "--live-port", "9000", "--no-log"]) == 2          # --live-port needs --live
    assert "need --live" in capsys.readouterr().err
