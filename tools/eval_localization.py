"""The database's stored localization against the simulator's poses (sweep databases).

Usage::

    .venv/bin/python tools/eval_localization.py DB_DIR [DB_DIR ...]

For each database: the localization with the database camera's K (the stored one, or
computed and stored now, timed), then every localized image's pose relative to the
reference view against the ground truth stored with the rendered images (EVALUATION
ONLY): rotation error, camera-centre error after fitting the one unknown scale (the
reference's plane distance, printed beside the scene's true distance), the plane normal's
error; the tree's hops and the chain check's errors.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from relaynav.database import ImageDatabase
from relaynav.sim.scene import load_scene


def evaluate(db_dir: str) -> None:
    with ImageDatabase.open(db_dir) as db:
        K = db.cameras[min(db.cameras)]
        t0 = time.perf_counter()
        loc = db.localization(K)
        t_loc = time.perf_counter() - t0
        truth = {i: r.T_world_cam for i, r in db.images.items()}
        scene = load_scene(db.settings["source"]["scene"])
    print(f"{db_dir}: {loc.summary()}; {t_loc:.2f} s (stored id {loc.localization_id})")
    print(f"  {loc.message}")
    refs = {p.reference_id for p in loc.poses.values()}
    for ref in sorted(refs):
        poses = [p for p in loc.poses.values() if p.reference_id == ref]
        Twr = truth[ref]
        rot, c_est, c_true = [], [], []
        for p in poses:
            R_true = truth[p.image_id][:3, :3].T @ Twr[:3, :3]
            rot.append(np.degrees(np.arccos(np.clip((np.trace(p.R_cam_ref.T @ R_true) - 1) / 2, -1, 1))))
            c_est.append(p.centre_ref)
            c_true.append(Twr[:3, :3].T @ (truth[p.image_id][:3, 3] - Twr[:3, 3]))
        c_est, c_true = np.array(c_est), np.array(c_true)
        scale = float((c_est * c_true).sum() / max((c_est * c_est).sum(), 1e-300))
        err = np.linalg.norm(scale * c_est - c_true, axis=1)
        d_ref = abs(scene.plane_normal_world @ (Twr[:3, 3] - scene.plane_point_world))
        n_true = Twr[:3, :3].T @ scene.plane_normal_world
        n_true *= np.sign(n_true @ (Twr[:3, :3].T @ (scene.plane_point_world - Twr[:3, 3])))
        n_err = np.degrees(np.arccos(np.clip(poses[0].normal_ref @ n_true, -1, 1)))
        hops = [p.hops for p in poses]
        perr = [p.path_error_px for p in poses]
        print(f"  reference {ref} ({len(poses)} images): rotation error median {np.median(rot):.3f} deg, max "
              f"{max(rot):.3f} deg; centre error median {1e3 * np.median(err):.2f} mm, max {1e3 * max(err):.2f} mm "
              f"(spread of the centres {1e3 * np.ptp(c_true, axis=0).max():.0f} mm); fitted scale {scale:.4f} m vs "
              f"the reference's plane distance {d_ref:.4f} m ({100 * (scale / d_ref - 1):+.2f} %); normal error "
              f"{n_err:.3f} deg; tree hops median {np.median(hops):.0f}, max {max(hops)}; path check error "
              f"median {np.median(perr):.2f} px, max {max(perr):.2f} px")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("db_dirs", nargs="+")
    for d in ap.parse_args().db_dirs:
        evaluate(d)


if __name__ == "__main__":
    main()
