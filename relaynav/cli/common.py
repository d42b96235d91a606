"""Option texts and parsers shared by several commands (one meaning per option name)."""

import json
from pathlib import Path

import numpy as np

from relaynav.errors import InputError

K_SOURCE_HELP = ("where the intrinsics come from: 'user' = the camera's as the user knows them (in simulation "
                 "the simulator's camera, spoiled by --k-error; for a query the K stored with the database's "
                 "camera: given to build-db --K or its 60-degree field-of-view guess); 'db' = self-calibrated "
                 "from the database (relaynav db calibrate DB_DIR); 'auto' (default) = db when the database is "
                 "calibrated, else user")


def parse_intrinsics(spec: str) -> np.ndarray:
    """(3, 3) K from ``fx,fy,cx,cy`` or a JSON file (``{"fx":..,"fy":..,"cx":..,"cy":..}`` or a 3x3 list)."""
    p = Path(spec)
    if p.suffix.lower() == ".json" or p.is_file():
        if not p.is_file():
            raise InputError(f"K file {p} does not exist")
        try:
            data = json.loads(p.read_text())
        except json.JSONDecodeError as exc:
            raise InputError(f"K file {p} is not JSON: {exc}") from None
        if isinstance(data, dict):
            try:
                vals = [float(data[k]) for k in ("fx", "fy", "cx", "cy")]
            except KeyError as exc:
                raise InputError(f"K file {p} lacks key {exc}") from None
        else:
            return np.asarray(data, dtype=float)
    else:
        try:
            vals = [float(v) for v in spec.split(",")]
        except ValueError:
            raise InputError(f"--K must be 'fx,fy,cx,cy' or a JSON file, got {spec!r}") from None
        if len(vals) != 4:
            raise InputError(f"--K must have 4 numbers fx,fy,cx,cy, got {len(vals)}")
    fx, fy, cx, cy = vals
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def parse_size(spec: str, option: str = "--size") -> tuple[int, int]:
    """``(W, H)`` from ``WxH`` (e.g. ``640x480``), both positive."""
    parts = str(spec).lower().split("x")
    try:
        w, h = (int(v) for v in parts)
    except ValueError:
        raise InputError(f"{option} must be WIDTHxHEIGHT in pixels (e.g. 640x480), got {spec!r}") from None
    if w <= 0 or h <= 0 or w > 8192 or h > 8192:
        raise InputError(f"{option} must be between 1x1 and 8192x8192 pixels, got {spec!r}")
    return w, h
