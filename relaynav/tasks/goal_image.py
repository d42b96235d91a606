"""A goal given as an image: "reach the view of this picture".

The image's pose, when it is known, gives the run its ground-truth metrics: an image
written by ``relaynav render`` records it (:mod:`relaynav.image_files`), and a database
image has the pose of its sweep stored in the database. Without a known pose the run
still servoes (the goal features come from the image itself) and its pose errors are
left empty.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["GoalImage", "load_goal_image"]


@dataclass(frozen=True, eq=False)
class GoalImage:
    """path; rgb (H, W, 3) uint8; T_world_cam (4, 4) or None; pose_source: where it came from."""

    path: Path
    rgb: np.ndarray
    T_world_cam: np.ndarray | None
    pose_source: str

    @property
    def size(self) -> tuple[int, int]:
        return int(self.rgb.shape[1]), int(self.rgb.shape[0])


def load_goal_image(path, db=None, db_dir=None) -> GoalImage:
    """Read ``path`` (any format OpenCV reads) and find its pose.

    The pose is the one recorded in the file (PNG text chunk or sidecar) or, with an
    open database ``db`` (directory ``db_dir``), that of the database image it is (same
    file, or same bytes as the stored copy). Raises :class:`InputError` naming the file.
    """
    from relaynav.image_files import read_image_bgr, read_image_pose

    path = Path(path)
    bgr = read_image_bgr(path, "goal image")
    rgb = np.ascontiguousarray(bgr[..., ::-1])
    recorded = read_image_pose(path)
    if recorded is not None:
        return GoalImage(path, rgb, recorded.T_world_cam, f"recorded in the file ({recorded.where})")
    if db is not None:
        digest = hashlib.sha256(path.read_bytes()).hexdigest()
        here = path.resolve()
        for rec in db.images.values():
            same_file = db_dir is not None and (Path(db_dir) / rec.name).resolve() == here
            if same_file or rec.file_sha256 == digest:
                if rec.T_world_cam is None:
                    return GoalImage(path, rgb, None, f"database image {rec.name} (no pose stored)")
                return GoalImage(path, rgb, np.array(rec.T_world_cam, float),
                                 f"database image {rec.name} (its stored sweep pose)")
    return GoalImage(path, rgb, None, "unknown")
