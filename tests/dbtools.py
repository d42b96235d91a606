"""Helpers of the database tests (not a test module)."""

import sqlite3

from relaynav.database.schema import TABLES


def build_test_database(src, out):
    """Build a database from the image source ``src`` at ``out`` (closing the source):
    ``(out, K_true)`` with K_true the (3, 3) K of the renderer at the databases' 320x240."""
    import numpy as np

    from relaynav.database.build import BuildConfig, build_database
    from relaynav.sim.simulator import Simulator

    try:
        build_database(src, out, BuildConfig(), progress=False)
    finally:
        src.close()
    with Simulator("poster-wall", robot="free", width=320, height=240) as sim:  # the renderer's exact K
        K_true = np.array(sim.K)
    return out, K_true


def dump_database(db_dir) -> dict:
    """Every row of every table of ``db_dir/database.sqlite`` (by first column), and the
    schema's ``user_version``: two databases are the same if their dumps are equal."""
    conn = sqlite3.connect(str(db_dir / "database.sqlite"))
    try:
        return {t: conn.execute(f"SELECT * FROM {t} ORDER BY 1").fetchall() for t in TABLES} | {
            "user_version": conn.execute("PRAGMA user_version").fetchall()}
    finally:
        conn.close()


def relay_runs_off_and_auto(db_dir, log_path=None, depth_error=1.0):
    """The demo task through ``db_dir`` with the user's K 50 % off (seed 2: fy a third of
    fx), once without calibration on the way and once with ``auto`` (its MCAP log to
    ``log_path`` when given, the plane distance given ``depth_error`` times the true one):
    ``(off, auto)`` :class:`~relaynav.tasks.relay.RelayTaskResult`.
    The first must not converge (a relay plan made with that K is refused by the chain
    check); the second is judged by the caller against the simulator's K and the true goal."""
    import dataclasses

    from relaynav.tasks import TaskConfig
    from relaynav.tasks.demo import demo_poses
    from relaynav.tasks.relay import run_relay_task

    goal6, disp = demo_poses()
    cfg = TaskConfig(displacement=disp, goal_pose=goal6, features="image", robot="free", k_error=0.5, seed=2,
                     max_time_s=40)
    off = run_relay_task(cfg, db_dir, k_source="user")
    auto = run_relay_task(dataclasses.replace(cfg, calibrate_on_the_way="auto", depth_error=depth_error), db_dir,
                          k_source="user", log_path=log_path)
    return off, auto
