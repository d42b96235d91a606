"""Export the camera frames of a run log as image files (``relaynav review --export-frames``).

Each ``/camera/image/compressed`` message becomes ``frame-NNNNNN.jpg`` (its JPEG bytes as
logged, not re-encoded), with the camera pose of its step beside it
(``frame-NNNNNN.jpg.pose.json``, as :mod:`relaynav.image_files` reads it: a frame can be
given to ``relaynav run --goal-image``), and ``frames.csv`` lists them all. Works on
every log format relaynav wrote, truncated ones included.
"""

from __future__ import annotations

import base64
import csv
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from relaynav.errors import LogError
from relaynav.image_files import sidecar_path

__all__ = ["ExportResult", "export_frames"]

_EXT = {"jpeg": ".jpg", "jpg": ".jpg", "png": ".png", "webp": ".webp"}


@dataclass(frozen=True)
class ExportResult:
    out_dir: Path
    frames: tuple[Path, ...]
    index_csv: Path
    message: str


def export_frames(log_path, out_dir) -> ExportResult:
    """Write every camera frame of ``log_path`` into ``out_dir`` (created)."""
    from relaynav.logs.reader import read_messages, read_run_log

    log = read_run_log(log_path)
    messages = read_messages(log_path, topics=["/camera/image/compressed", "/servo/step"])
    steps = {m.log_time: m.data for m in messages if m.topic == "/servo/step"}
    images = [m for m in messages if m.topic == "/camera/image/compressed"]
    if not images:
        raise LogError(f"{log_path}: the log has no camera frames (/camera/image/compressed is empty)")
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise LogError(f"--export-frames {out_dir}: exists and is not a folder")
    out_dir.mkdir(parents=True, exist_ok=True)
    scene = log.config.get("scene")
    written, rows = [], []
    for k, m in enumerate(images):
        data = m.data["data"]
        if isinstance(data, str):                   # format 1: JSON with base64 bytes
            data = base64.b64decode(data)
        ext = _EXT.get(str(m.data.get("format", "jpeg")).lower(), ".img")
        path = out_dir / f"frame-{k:06d}{ext}"
        path.write_bytes(data)
        written.append(path)
        step = steps.get(m.log_time)
        row = {"frame": path.name, "log_time_ns": m.log_time, "t_s": None, "iteration": None}
        if step is not None:
            T = np.array([np.nan if v is None else v for v in step["T_world_cam"]], float).reshape(4, 4)
            row.update(t_s=step["t_s"], iteration=step["iteration"],
                       **dict(zip(("x", "y", "z"), T[:3, 3].tolist())))
            if np.all(np.isfinite(T)):
                sidecar_path(path).write_text(json.dumps({
                    "writer": "relaynav review --export-frames", "scene": scene, "T_world_cam": T.tolist(),
                    "K": log.K.tolist(), "width": log.width, "height": log.height,
                    "log": str(log_path), "t_s": step["t_s"]}) + "\n")
        rows.append(row)
    index = out_dir / "frames.csv"
    with open(index, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["frame", "iteration", "t_s", "log_time_ns", "x", "y", "z"])
        w.writeheader()
        for row in rows:
            w.writerow(row)
    note = " (a truncated log: the frames of its complete chunks)" if log.recovered else ""
    return ExportResult(out_dir, tuple(written), index,
                        f"exported {len(written)} frames to {out_dir} (JPEG as logged, poses in "
                        f"FRAME.pose.json, index {index.name}){note}")
