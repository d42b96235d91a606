"""What a database's views add to a relay run's calibrating turn (``--calibrate-on-the-way``).

For small databases whose views alone do not determine K (built here from chosen sweep
poses along the demo's start-goal line: ``facing``, every view facing the plane with rolls;
``tilted``, tilts of +-T deg about one axis), on the demo's relay task with K off by
``--k-error``:

- the database's own self-calibration (``relaynav db calibrate``'s, not stored): refused or not;
- the calibrating turn from the start (free camera, rendered images), once with the
  database's views in every estimate and once with the turn's views alone, in the same
  process: when K was accepted, when the turn ended, the views used, K against the
  simulator's truth;
- the relay run itself with ``auto`` (status, K, final pose error against the true goal).

Usage::

    python tools/eval_relay_calibration.py --out docs/relay_calibration_turn.json [--tilt 20] [--seeds 1 2 3]
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np


def _params(tilt_deg: float, n: int = 10) -> np.ndarray:
    v = np.linspace(-0.24, 0.24, n)
    roll = 40.0 * np.where(np.arange(n) % 2 == 0, 1, -1) * np.linspace(0.3, 1, n)
    return np.array([[0.0 if i % 3 else 0.03, v[i], 0.3 + 0.04 * (i % 2), tilt_deg * (1 if i % 2 else -1), 0.0,
                      roll[i]] for i in range(n)])


def _build(out: Path, params: np.ndarray) -> float:
    from relaynav.database.build import BuildConfig, SweepSource, build_database
    from relaynav.sim.scene import load_scene

    scene = load_scene("poster-wall")

    class PoseSource(SweepSource):
        def __init__(self):
            super().__init__(scene, count=len(params))
            self._params = params

        def settings(self):
            return {**super().settings(), "kind": "poses", "poses": self._params.tolist()}

    t0 = time.perf_counter()
    src = PoseSource()
    try:
        build_database(src, out, BuildConfig(), progress=False)
    finally:
        src.close()
    return time.perf_counter() - t0


def _k_err(K, K_true) -> dict:
    return {"fx_rel_err": float(K[0, 0] / K_true[0, 0] - 1), "fy_rel_err": float(K[1, 1] / K_true[1, 1] - 1),
            "cx_err_px": float(K[0, 2] - K_true[0, 2]), "cy_err_px": float(K[1, 2] - K_true[1, 2])}


def _turns(db_dir: Path, seed: int, k_error: float, mode: str) -> list[dict]:
    from relaynav.database import ImageDatabase
    from relaynav.servo.controllers import ServoGains
    from relaynav.tasks import TaskConfig
    from relaynav.tasks.demo import demo_poses
    from relaynav.tasks.episode import open_episode
    from relaynav.tasks.relay_calibration import RelayTurnSetup, _run_turn, database_views_to_image
    from relaynav.tasks.two_view import controller_intrinsics

    goal6, disp = demo_poses()
    cfg = TaskConfig(displacement=disp, goal_pose=goal6, features="image", robot="free", k_error=k_error, seed=seed)
    rows = []
    with contextlib.ExitStack() as st, ImageDatabase.open(db_dir) as db:
        ep = open_episode(cfg, st, width_px=db.images[next(iter(db.images))].width,
                          height_px=db.images[next(iter(db.images))].height)
        K_user, _ = controller_intrinsics(cfg, ep.K_true)
        t0 = time.perf_counter()
        views = database_views_to_image(db, db_dir, ep.start_frame.rgb)
        t_links = time.perf_counter() - t0
        setup = RelayTurnSetup(ep, db, ServoGains(gain=cfg.gain, v_max=cfg.v_max, w_max=cfg.w_max), cfg.dt_s)
        for name, G in (("turn and database", views.G_view_query), ("turn alone", np.zeros((0, 3, 3)))):
            t0 = time.perf_counter()
            done = _run_turn(setup, K_user, G, mode)
            ctrl, turn_s = done.controller, done.turn_s
            row = {"views": name, "seed": seed, "mode": mode, "database_views_given": len(G),
                   "database_links_s": t_links if len(G) else 0.0, "turn_s": turn_s,
                   "accepted_after_s": ctrl.accepted_t_s, "turn_views_kept": len(ctrl.G_views),
                   "n_estimates": ctrl.n_estimates, "n_refused": ctrl.n_refused,
                   "wall_s": time.perf_counter() - t0}
            if ctrl.last_estimate is not None:
                res, n_turn = ctrl.last_estimate
                inl = np.asarray(res.inlier_views, bool)
                row.update(K_px=[float(v) for v in (res.K[0, 0], res.K[1, 1], res.K[0, 2], res.K[1, 2])],
                           std_px=[float(v) for v in res.std], turn_views_used=int(inl[:n_turn].sum()),
                           database_views_used=int(inl[n_turn:].sum()), **_k_err(res.K, ep.K_true))
            else:
                row["refusal"] = ctrl.last_refusal
            rows.append(row)
            print(json.dumps({k: v for k, v in row.items() if k not in ("K_px", "std_px")}))
    return rows


def _relay_run(db_dir: Path, seed: int, k_error: float, mode: str) -> dict:
    import shutil

    from relaynav.tasks import TaskConfig
    from relaynav.tasks.demo import demo_poses
    from relaynav.tasks.relay import run_relay_task

    goal6, disp = demo_poses()
    cfg = TaskConfig(displacement=disp, goal_pose=goal6, features="image", robot="free", k_error=k_error, seed=seed,
                     max_time_s=40, calibrate_on_the_way=mode)
    with tempfile.TemporaryDirectory() as tmp:
        copy = Path(tmp) / "db"
        shutil.copytree(db_dir, copy)   # the run localizes the database with its K: a copy each time
        t0 = time.perf_counter()
        off = run_relay_task(dataclasses.replace(cfg, calibrate_on_the_way="off"), copy, k_source="user")
        r = run_relay_task(cfg, copy, k_source="user")
        wall = time.perf_counter() - t0
    m = r.metrics
    cal = r.calibration or {}
    return {"seed": seed, "mode": mode, "off_status": off.metrics.status, "status": m.status, "k_source": r.k_source,
            "final_position_error_m": m.final_position_error_m, "final_rotation_error_deg": m.final_rotation_error_deg,
            "max_tracking_error_px": m.max_tracking_error_px, "K_final_px": cal.get("K_final_px"),
            "turn_s": cal.get("turn_s"), "turn": cal.get("turn"), "sim_time_s": m.sim_time_s,
            "path_length_m": m.path_length_m, "views": cal.get("views"), "note": cal.get("note"),
            "wall_s_both_runs": wall}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True, help="JSON file of the results")
    ap.add_argument("--tilt", type=float, default=20.0, help="tilt (deg) of the 'tilted' database's views")
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3], help="K error seeds")
    ap.add_argument("--k-error", type=float, default=0.5)
    ap.add_argument("--modes", nargs="+", default=["auto", "explore"], choices=["auto", "explore"])
    args = ap.parse_args(argv)
    from relaynav.database.calibrate import calibrate_database
    from relaynav.errors import DegenerateGeometryError
    from relaynav.geometry.synthetic import perturb_intrinsics
    from relaynav.sim.simulator import Simulator

    with Simulator("poster-wall", robot="free", width=320, height=240) as sim:
        K_true = np.array(sim.K)
    out = {"command": "python tools/eval_relay_calibration.py " + " ".join(argv or os.sys.argv[1:]),
           "load_before": os.getloadavg(), "K_true_px": [K_true[0, 0], K_true[1, 1], K_true[0, 2], K_true[1, 2]],
           "databases": {}}
    with tempfile.TemporaryDirectory() as tmp:
        for name, tilt in (("facing", 0.0), ("tilted", args.tilt)):
            db_dir = Path(tmp) / name
            params = _params(tilt)
            entry = {"poses": params.tolist(), "build_s": _build(db_dir, params)}
            try:
                cal = calibrate_database(db_dir, K_init=perturb_intrinsics(K_true, args.k_error, seed=args.seeds[0]),
                                         store=False)
                entry["database_alone"] = {"accepted": True, **_k_err(cal.K, K_true),
                                           "std_px": cal.std_px.tolist()}
            except DegenerateGeometryError as exc:
                entry["database_alone"] = {"accepted": False, "refusal": str(exc).replace(str(db_dir), name)[:400]}
            entry["turns"] = [row for mode in args.modes for seed in args.seeds
                              for row in _turns(db_dir, seed, args.k_error, mode)]
            entry["relay_runs"] = [_relay_run(db_dir, seed, args.k_error, "auto") for seed in args.seeds]
            print(json.dumps(entry["relay_runs"][-1], default=str)[:400])
            out["databases"][name] = entry
    out["load_after"] = os.getloadavg()
    Path(args.out).write_text(json.dumps(out, indent=1, default=float) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
