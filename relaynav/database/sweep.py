"""Workspace sweep: the camera poses a database build renders.

:func:`sweep_parameters` draws ``count`` points of a scrambled Halton sequence
(``scipy.stats.qmc.Halton(d=6, scramble=True, seed=seed)``: low-discrepancy, so even a
few hundred views cover the region evenly, and reproducible from the seed) and maps them
onto the scene's sweep region (:class:`relaynav.sim.scene.SweepRegion`):

- aim offsets ``offset_u_m``, ``offset_v_m``: uniform in their ranges;
- ``distance_m``: uniform in its range;
- tilt: ``tilt_deg = tilt_max_deg * sqrt(s)`` (uniform over the disc of tilt directions),
  azimuth uniform in [0, 360) degrees;
- ``roll_deg``: uniform in its range.

Each row goes through :func:`relaynav.sim.scene.sweep_pose`. The free camera reaches
every pose (no arm), so no pose is skipped.
"""

from __future__ import annotations

import numpy as np
from scipy.stats import qmc

from relaynav.errors import InputError
from relaynav.sim.scene import Scene, sweep_pose

#: Column names of :func:`sweep_parameters` (the arguments of ``sweep_pose``).
SWEEP_COLUMNS = ("offset_u_m", "offset_v_m", "distance_m", "tilt_deg", "tilt_azimuth_deg", "roll_deg")


def sweep_parameters(scene: Scene, count: int, seed: int = 0) -> np.ndarray:
    """(count, 6) sweep parameters (columns :data:`SWEEP_COLUMNS`), see module doc."""
    if count < 1:
        raise InputError(f"count must be >= 1, got {count}")
    s = qmc.Halton(d=6, scramble=True, seed=int(seed)).random(int(count))
    sw = scene.sweep

    def lerp(r, x):
        return r[0] + (r[1] - r[0]) * x

    return np.column_stack([
        lerp(sw.offset_u_m, s[:, 0]), lerp(sw.offset_v_m, s[:, 1]), lerp(sw.distance_m, s[:, 2]),
        sw.tilt_max_deg * np.sqrt(s[:, 3]), 360.0 * s[:, 4], lerp(sw.roll_deg, s[:, 5])])


def sweep_poses(scene: Scene, count: int, seed: int = 0) -> np.ndarray:
    """(count, 4, 4) ``T_world_cam`` of the sweep (see module doc)."""
    return np.stack([sweep_pose(scene, *row) for row in sweep_parameters(scene, count, seed)])
