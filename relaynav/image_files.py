"""Image files in and out: every format OpenCV reads, and the camera pose an image records.

``relaynav render`` writes the pose it rendered from into the image file itself: a PNG
``tEXt`` chunk with the keyword :data:`POSE_KEYWORD` holding a JSON object (other
formats get a sidecar ``IMAGE.pose.json`` with the same object). :func:`read_image_pose`
reads either back, so an image given as a goal (``relaynav run --goal-image``) has a
ground-truth pose for the run's metrics.

The JSON object: ``{"T_world_cam": 4x4 list (optical frame, x right, y down, z
forward), "pose": [x, y, z, rx, ry, rz] (m, rotation vector in deg), "scene": name,
"K": 3x3 list, "width", "height", "renderer", "robot", "writer": "relaynav render"}``.
"""

from __future__ import annotations

import json
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from relaynav.errors import InputError

__all__ = ["IMAGE_SUFFIXES", "POSE_KEYWORD", "ImagePose", "image_problem", "read_image_bgr",
           "read_image_pose", "write_image"]

#: File suffixes of the formats OpenCV's ``imread`` reads (lower case).
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".jpe", ".jp2", ".bmp", ".dib", ".pgm", ".ppm", ".pbm",
                  ".pnm", ".pxm", ".pfm", ".sr", ".ras", ".tif", ".tiff", ".webp", ".exr", ".hdr",
                  ".pic", ".avif")

POSE_KEYWORD = "relaynav.pose"
_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@dataclass(frozen=True, eq=False)
class ImagePose:
    """The pose an image file records (see the module doc)."""

    T_world_cam: np.ndarray
    info: dict
    where: str      # "png text chunk" or the sidecar's path


def read_image_bgr(path, what: str = "image") -> np.ndarray:
    """(H, W, 3) uint8 BGR of any image OpenCV reads (grey, 16-bit and alpha converted).

    Raises :class:`InputError` naming the file when it is missing or unreadable.
    """
    import cv2

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{what} {path} does not exist")
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None or img.size == 0:
        raise InputError(f"{what} {path} cannot be read as an image (formats: "
                         f"{', '.join(s.lstrip('.') for s in IMAGE_SUFFIXES)})")
    if img.dtype == np.uint16:
        img = (img.astype(np.uint32) * 255 // 65535).astype(np.uint8)
    elif img.dtype != np.uint8:          # float formats (PFM, EXR, HDR): [0, 1] if they fit
        f = np.nan_to_num(img.astype(np.float64))
        scale = 255.0 if f.max() <= 1.0 else 1.0
        img = np.clip(f * scale + 0.5, 0, 255).astype(np.uint8)
    if img.ndim == 2:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    elif img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2BGR)
    elif img.shape[2] == 1:
        img = cv2.cvtColor(img[..., 0], cv2.COLOR_GRAY2BGR)
    return np.ascontiguousarray(img)


def image_problem(path) -> str | None:
    """Why :func:`read_image_bgr` cannot read ``path`` (``"empty file"``, ``"not an image
    OpenCV can decode"``...), or None when it can: the same decoder is run, so a file this
    passes is one a build reads."""
    import cv2

    path = Path(path)
    try:
        if path.is_file() and path.stat().st_size == 0:
            return "empty file"
        read_image_bgr(path)
    except InputError as exc:
        return "missing" if "does not exist" in str(exc) else "not an image OpenCV can decode"
    except OSError as exc:
        return f"cannot be opened ({exc.strerror or exc})"
    except cv2.error:  # a decoder's own error on a damaged file
        return "not an image OpenCV can decode"
    return None


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def _png_with_text(png: bytes, keyword: str, text: str) -> bytes:
    """Insert a tEXt chunk right after IHDR (Latin-1 text: the JSON is ASCII)."""
    ihdr_end = len(_PNG_MAGIC) + 8 + struct.unpack(">I", png[8:12])[0] + 4
    chunk = _png_chunk(b"tEXt", keyword.encode("latin-1") + b"\0" + text.encode("ascii"))
    return png[:ihdr_end] + chunk + png[ihdr_end:]


def _png_texts(data: bytes) -> dict[str, str]:
    out, pos = {}, len(_PNG_MAGIC)
    while pos + 8 <= len(data):
        length, kind = struct.unpack(">I4s", data[pos:pos + 8])
        body = data[pos + 8:pos + 8 + length]
        if kind == b"tEXt" and b"\0" in body:
            key, _, value = body.partition(b"\0")
            out[key.decode("latin-1")] = value.decode("latin-1")
        elif kind == b"iTXt" and b"\0" in body:
            key, _, rest = body.partition(b"\0")
            if rest[:1] == b"\0":   # uncompressed: flag, method, language\0, translated\0, text
                parts = rest[2:].split(b"\0", 2)
                if len(parts) == 3:
                    out[key.decode("latin-1")] = parts[2].decode("utf-8", "replace")
        if kind == b"IEND":
            break
        pos += 12 + length
    return out


def sidecar_path(path) -> Path:
    """Where a non-PNG image keeps its pose: ``IMAGE.pose.json`` next to it."""
    path = Path(path)
    return path.with_name(path.name + ".pose.json")


def write_image(path, rgb: np.ndarray, pose_info: dict | None = None) -> list[Path]:
    """Write an RGB image in the format of ``path``'s suffix, with ``pose_info`` if given.

    Returns the files written (the image, and the sidecar for a non-PNG with a pose).
    """
    import cv2

    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in IMAGE_SUFFIXES:
        raise InputError(f"{path}: unknown image format {suffix or '(no suffix)'!r}; use one of "
                         f"{', '.join(s.lstrip('.') for s in IMAGE_SUFFIXES)}")
    if not path.parent.is_dir():
        raise InputError(f"{path}: the folder {path.parent} does not exist")
    bgr = cv2.cvtColor(np.asarray(rgb, np.uint8), cv2.COLOR_RGB2BGR)
    if suffix in (".pgm", ".pbm"):
        bgr = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)
    try:
        ok, buf = cv2.imencode(suffix, bgr)
    except cv2.error as exc:
        raise InputError(f"{path}: OpenCV cannot write {suffix} here: {exc}") from None
    if not ok:
        raise InputError(f"{path}: OpenCV could not encode the image as {suffix}")
    data = buf.tobytes()
    written = [path]
    text = None if pose_info is None else json.dumps(pose_info, separators=(",", ":"))
    if text is not None and suffix == ".png":
        data = _png_with_text(data, POSE_KEYWORD, text)
    path.write_bytes(data)
    if text is not None and suffix != ".png":
        sidecar_path(path).write_text(text + "\n")
        written.append(sidecar_path(path))
    return written


def read_image_pose(path) -> ImagePose | None:
    """The camera pose recorded in an image file (PNG text chunk or sidecar), or None."""
    path = Path(path)
    text, where = None, ""
    with open(path, "rb") as f:
        head = f.read(len(_PNG_MAGIC))
        if head == _PNG_MAGIC:
            texts = _png_texts(head + f.read())
            text, where = texts.get(POSE_KEYWORD), "png text chunk"
    if text is None and sidecar_path(path).is_file():
        text, where = sidecar_path(path).read_text(), str(sidecar_path(path))
    if text is None:
        return None
    try:
        info = json.loads(text)
        T = np.array(info["T_world_cam"], dtype=float).reshape(4, 4)
    except (ValueError, KeyError, TypeError) as exc:
        raise InputError(f"{path}: its recorded pose ({where}) is not readable: {exc}") from None
    if not np.all(np.isfinite(T)):
        raise InputError(f"{path}: its recorded pose ({where}) is not finite")
    return ImagePose(T, info, where)
