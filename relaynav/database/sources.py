"""Where a build's images come from: a rendered sweep of a scene or a folder of images.

A source has ``len()``, ``get(index) -> SourceImage``, ``settings()`` (stored with the
build, so a resume reads the same images), ``describe()`` and ``close()``;
:func:`relaynav.database.build.build_database` and the distributed engine
(:mod:`relaynav.database.distributed`) read any of them.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from relaynav.database.schema import IMAGES_DIRNAME
from relaynav.database.store import db_file
from relaynav.database.sweep import sweep_parameters
from relaynav.errors import InputError
from relaynav.geometry.camera import intrinsics_from_fov

#: Image file suffixes accepted by ``--images``.
from relaynav.image_files import IMAGE_SUFFIXES  # every format OpenCV reads

@dataclass(frozen=True, eq=False)
class SourceImage:
    """One image to add: BGR uint8 (H, W, 3), its K, where it came from, ground truth."""

    bgr: np.ndarray
    K: np.ndarray
    K_source: str
    source: str
    T_world_cam: np.ndarray | None


class SweepSource:
    """Renders the sweep of a scene's sweep region with the free camera (:mod:`.sweep`).

    ``simulator``: an open free-camera :class:`~relaynav.sim.simulator.Simulator` to reuse
    (one EGL simulator per process); by default one is opened on first use and closed by
    :meth:`close`.
    """

    def __init__(self, scene: str = "poster-wall", count: int = 300, seed: int = 0,
                 width: int = 320, height: int = 240, simulator=None):
        from relaynav.sim.scene import load_scene

        self.scene = load_scene(scene) if isinstance(scene, (str, Path)) else scene
        self.count, self.seed, self.width, self.height = int(count), int(seed), int(width), int(height)
        self._params = sweep_parameters(self.scene, self.count, self.seed)
        self._sim, self._own_sim = simulator, simulator is None
        if simulator is not None and (simulator.width, simulator.height) != (self.width, self.height):
            raise InputError(f"simulator renders {simulator.width}x{simulator.height}, sweep asks "
                             f"{self.width}x{self.height}")

    def settings(self) -> dict:
        return {"kind": "sweep", "scene": self.scene.name, "count": self.count, "seed": self.seed,
                "width": self.width, "height": self.height}

    def describe(self) -> str:
        return f"the sweep of {self.scene.name} (--count {self.count})"

    @property
    def scene_file(self) -> str | None:
        """The absolute path of the scene's file when it is not a built-in scene (a resume
        finds the scene there; a built-in one is found by its name)."""
        from relaynav.sim.scene import SCENES_DIR

        path = Path(self.scene.path).resolve()
        builtin = path.parent == Path(SCENES_DIR).resolve() and path.stem == self.scene.name
        return None if builtin else str(path)

    def __len__(self) -> int:
        return self.count

    def get(self, index: int) -> SourceImage:
        """Render sweep view ``index`` (0-based)."""
        from relaynav.sim.scene import sweep_pose
        from relaynav.sim.simulator import Simulator

        if self._sim is None:
            self._sim = Simulator(self.scene, robot="free", width=self.width, height=self.height)
        T = sweep_pose(self.scene, *self._params[index])
        self._sim.set_camera_pose(T)
        frame = self._sim.render()
        return SourceImage(bgr=np.ascontiguousarray(frame.rgb[..., ::-1]), K=np.array(self._sim.K),
                           K_source=f"simulator:{self._sim.renderer_name}", source=f"sweep:{index}",
                           T_world_cam=np.array(frame.T_world_cam))

    def close(self) -> None:
        if self._own_sim and self._sim is not None:
            self._sim.close()
            self._sim = None


def _in_a_database(path: Path, folder: Path) -> bool:
    """Whether ``path`` is a database's stored copy (``DB/images/...`` next to
    ``DB/database.sqlite``) inside ``folder``: a database built inside its own image folder
    does not read its copies back on a resume."""
    for parent in list(path.relative_to(folder).parents)[:-1]:  # below the folder ("." excluded)
        d = folder / parent
        if d.name == IMAGES_DIRNAME and db_file(d.parent).is_file():
            return True
    return False


def format_skipped(skipped, limit: int = 5) -> str:
    """``a.png (empty file), b.jpg (...)``: the first ``limit`` skipped files and a count of the rest."""
    shown = ", ".join(f"{name} ({why})" for name, why in list(skipped)[:limit])
    return shown + (f" and {len(skipped) - limit} more" if len(skipped) > limit else "")


class FolderSource:
    """The images of a folder in any format OpenCV reads (PNG, JPEG, PGM/PPM, TIFF, BMP,
    WebP...; recursively, sorted by relative path). The database stores a PNG copy of
    each under the user's own name (:func:`stored_name`).

    ``K`` (3, 3) applies to every image; without it each image size gets the guess of a
    60 degree vertical field of view centred at ``((W-1)/2, (H-1)/2)`` (stored with
    ``K_source = "guess:vfov60"``).

    Every file is decoded once when the source is made: the unreadable ones (empty,
    damaged, not an image) are left out and listed in ``skipped`` (``(relative name,
    reason)``), so that one bad file among many does not stop a build; ``strict`` raises
    :class:`InputError` naming them instead. ``files`` and the image indices are those of
    the readable files, whatever engine reads them later. The copies of a database built
    inside the folder (``DB/images/``) are not images of the folder.
    """

    def __init__(self, folder: str | Path, K: np.ndarray | None = None, strict: bool = False):
        from relaynav.image_files import image_problem

        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise InputError(f"image folder {self.folder} does not exist")
        candidates = sorted(p for p in self.folder.rglob("*") if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file()
                            and not _in_a_database(p, self.folder))
        if not candidates:
            raise InputError(f"no images in {self.folder} (looked for the formats OpenCV reads: "
                             f"{', '.join(s.lstrip('.') for s in IMAGE_SUFFIXES)})")
        from relaynav.sim.native_output import native_output_quiet

        files, skipped = [], []
        with native_output_quiet():  # a damaged file's decoder prints on fd 2 (libpng): the reason is ours
            for path in candidates:
                problem = image_problem(path)
                if problem is None:
                    files.append(path)
                else:
                    skipped.append((str(path.relative_to(self.folder)), problem))
        self.files, self.skipped = files, tuple(skipped)
        if skipped and strict:
            raise InputError(f"{len(skipped)} unreadable image file(s) in {self.folder}: "
                             f"{format_skipped(self.skipped)} (without --strict they are skipped)")
        if not files:
            raise InputError(f"no readable images in {self.folder}: {format_skipped(self.skipped)}")
        self.K = None if K is None else np.asarray(K, float).reshape(3, 3)

    def describe(self) -> str:
        text = f"the image folder {self.folder}"
        if self.skipped:
            text += f" ({len(self.skipped)} unreadable file(s) skipped: {format_skipped(self.skipped)})"
        return text

    def settings(self) -> dict:
        return {"kind": "folder", "folder": str(self.folder.resolve()), "count": len(self.files),
                "K": None if self.K is None else self.K.tolist()}

    def __len__(self) -> int:
        return len(self.files)

    def camera(self, width: int, height: int) -> tuple[np.ndarray, str]:
        """``(K (3, 3), K_source)`` of an image of this size (the user's K or the guess)."""
        if self.K is not None:
            return self.K, "user"
        return intrinsics_from_fov(width, height, 60.0), "guess:vfov60"

    def name(self, index: int) -> str:
        """The ``images.source`` of image ``index``: its path relative to the folder."""
        return str(self.files[index].relative_to(self.folder))

    def get(self, index: int) -> SourceImage:
        from relaynav.image_files import read_image_bgr, read_image_pose

        path = self.files[index]
        bgr = read_image_bgr(path)
        h, w = bgr.shape[:2]
        K, src = self.camera(w, h)
        pose = read_image_pose(path)   # recorded by relaynav render: evaluation only
        return SourceImage(bgr=bgr, K=K, K_source=src, source=self.name(index),
                           T_world_cam=None if pose is None else pose.T_world_cam)

    def close(self) -> None:
        pass
