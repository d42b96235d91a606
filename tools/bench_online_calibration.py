"""Self-calibration on the way: the planned and potential-field controllers with K off by 50 %
and d x2, no database, against the same starts with the true K.

The seeded random starts of ``tools/bench_servo.py`` (rotation 90-160 deg mostly about the
optical axis plus 0.15-0.2 m, xArm6), the first ``--count`` with ideal features and the
first ``--image-count`` with image features (rendered, tracked), each run per controller
with the true K ("true K"), with the true K and d x2 ("d x2": what no calibration of K
fixes), with the self-calibrated K of the ``--db`` database and d x2 ("database K": what a
sweep of the same camera gives, ``relaynav db calibrate``), and with K off by 50 % and d x2 in
every ``--modes`` of ``calibrate_on_the_way`` ("off", "auto", "explore"). Per group (features, controller,
mode): success, final error, the tracking error over the whole run (max over the run,
median and max over the converged runs; the calibrating turn follows no image reference,
so it is the plans' tracking error) and after K was accepted, the K error after
calibration (max of |fx|, |fy| relative; median, max), the error of the plane distance the
plans used last (relative to the simulator's; the probe's after the turn, else the one
given), the time K was accepted, replans,
the largest command step at a plan switch over the plan's own largest step, and the
straight-line deviation of the camera centre from its position at the last replan to the
goal (the same start's true-K run, from its start, alongside). With ``--db`` the
self-calibrated K of that database (``relaynav db calibrate``; a sweep of the same
camera) is printed beside the true, the user's and the calibrated K.

    python tools/bench_online_calibration.py --count 50 --image-count 20 --workers 2 \
        --controllers planned,potential --modes auto --out results.json
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import time
from pathlib import Path

import numpy as np


def run_one(kw):
    from relaynav.errors import RelaynavError
    from relaynav.tasks import TaskConfig, run_task

    t0 = time.perf_counter()
    try:
        r = run_task(TaskConfig(**kw))
    except RelaynavError as exc:
        return dict(kw=kw, ok=False, error=str(exc))
    except Exception as exc:  # a bug: keep the suite going, report it
        import traceback

        return dict(kw=kw, ok=False, error=f"BUG {type(exc).__name__}: {exc} | {traceback.format_exc()[-600:]}")
    m, c, s = r.metrics.to_dict(), r.calibration, r.servo
    K = r.K_true
    out = dict(kw=kw, ok=True, metrics=m, calibration=c, wall_s=time.perf_counter() - t0,
               K_true_px=[K[0, 0], K[1, 1], K[0, 2], K[1, 2]],
               K_user_px=[r.K_hat[0, 0], r.K_hat[1, 1], r.K_hat[0, 2], r.K_hat[1, 2]],
               # the K the run started with against the truth (the database's for "database K")
               k_start_error_pct=100 * max(abs(r.K_hat[0, 0] / K[0, 0] - 1), abs(r.K_hat[1, 1] / K[1, 1] - 1)))
    # the plane distance the plans used last against the simulator's (goal camera)
    out["d_true_m"], out["d_user_m"] = float(r.d_true_m), float(r.d_hat_m)
    out["d_error_pct"] = 100 * abs(r.d_hat_m / r.d_true_m - 1)  # the one given, unless calibrated
    if c and c.get("d_final_m") is not None:
        out["d_final_m"], out["d_source"] = float(c["d_final_m"]), c.get("d_source", "user")
        out["d_error_pct"] = 100 * abs(c["d_final_m"] / r.d_true_m - 1)
    if s is None or not len(s.t_s):
        return out
    events = (c or {}).get("events", [])
    if c and c.get("accepted_t_s") is not None:
        kf = c["K_final_px"]
        out["K_calibrated_px"] = list(kf)
        out["k_error_pct"] = 100 * max(abs(kf[0] / K[0, 0] - 1), abs(kf[1] / K[1, 1] - 1))
        out["pp_error_px"] = float(max(abs(kf[2] - K[0, 2]), abs(kf[3] - K[1, 2])))
        after = s.t_s >= c["accepted_t_s"]
        te = s.tracking_error_px[after]
        out["tracking_after_accept_px"] = float(np.nanmax(te)) if np.any(np.isfinite(te)) else None
    # the share of the run without an image reference (the calibrating turn)
    out["no_reference_s"] = float(np.sum(~np.isfinite(s.tracking_error_px)) * kw.get("dt_s", 0.04))
    # straight-line deviation from the camera centre at the last replan (or the start) to the goal
    switches = [e["t_s"] for e in events if e["replanned"]]
    t_last = max(switches, default=0.0)
    k0 = int(np.searchsorted(s.t_s, t_last))
    p = s.T_world_cam[k0:, :3, 3]
    goal = r.T_world_goal[:3, 3]
    if len(p) > 1 and np.linalg.norm(goal - p[0]) > 1e-6:
        u = (goal - p[0]) / np.linalg.norm(goal - p[0])
        d = p - p[0]
        off = np.linalg.norm(d - np.outer(d @ u, u), axis=1)
        out["line_dev_from_last_replan"] = float(off.max() / np.linalg.norm(goal - p[0]))
    # The command's largest step at a replan while moving (the bumpless switch, over its
    # blend) against the plan's own largest step after the last switch (its stop included).
    # A plan started at rest (after the turn, or back to the start image) is not blended:
    # its first step is the plan's own start from rest, as at t = 0 of a run without
    # calibration; it is reported apart, with the run's first command (its start at t = 0).
    step = np.linalg.norm(np.diff(s.twist_cam, axis=0), axis=1)
    t1 = s.t_s[1:]
    moving = [e["t_s"] for e in events if e["replanned"] and e["event"] in ("accepted", "refined")]
    rest = [e["t_s"] for e in events if e["replanned"] and e["event"] not in ("accepted", "refined")]
    out["first_command"] = float(np.linalg.norm(s.twist_cam[0]))
    if rest and len(step):
        k = np.searchsorted(t1, rest, side="left").clip(0, len(step) - 1)
        out["rest_start_step"] = float(max(step[k].max(), step[(k + 1).clip(0, len(step) - 1)].max()))
    if moving and len(step):
        blend = 1.0
        own = t1 >= t_last + blend
        at = np.zeros(len(t1), bool)
        for tr in moving:
            at |= (t1 >= tr - 1e-9) & (t1 <= tr + blend)
        if own.any() and at.any():
            out["switch_step_ratio"] = float(step[at].max() / max(step[own].max(), 1e-12))
    return out


def stat(v, f):
    v = [x for x in v if x is not None and np.isfinite(x)]
    return float(f(v)) if v else float("nan")


def summarize(results) -> list:
    rows = []
    true_dev = {(r["kw"]["features"], r["kw"]["controller"], tuple(r["kw"]["displacement"])):
                r.get("line_dev_from_last_replan") for r in results
                if r["ok"] and r["label"] == "true K" and r["metrics"]["status"] == "converged"}
    print(f"\n{'features':>8} {'ctrl':>9} {'mode':>10} {'runs':>4} {'succ':>5} {'final px':>13} {'track px':>13} "
          f"{'track after K':>13} {'K err %':>13} {'d err %':>13} {'accepted s':>10} {'repl':>4} {'step':>5} "
          f"{'line dev':>15}  statuses")
    print(f"{'':>8} {'':>9} {'':>10} {'':>4} {'':>5} {'med / max':>13} {'med / max':>13} {'med / max':>13} "
          f"{'med / max':>13} {'med / max':>13} {'median':>10} {'max':>4} {'max':>5} {'med (true K)':>15}")
    groups = sorted({(r["kw"]["features"], r["kw"]["controller"], r["label"]) for r in results if r["ok"]},
                    key=lambda g: (g[0] != "ideal", g[1], g[2] != "true K", g[2]))
    for feat, ctrl, mode in groups:
        rs = [r for r in results if r["ok"] and (r["kw"]["features"], r["kw"]["controller"], r["label"])
              == (feat, ctrl, mode)]
        ok = [r for r in rs if r["metrics"]["status"] == "converged"]
        st = {}
        for r in rs:
            st[r["metrics"]["status"]] = st.get(r["metrics"]["status"], 0) + 1
        key = lambda r: (r["kw"]["features"], r["kw"]["controller"], tuple(r["kw"]["displacement"]))  # noqa: E731
        row = dict(features=feat, controller=ctrl, mode=mode, runs=len(rs), success=len(ok) / len(rs),
                   final_px_median=stat([r["metrics"]["final_error_px"] for r in ok], np.median),
                   final_px_max=stat([r["metrics"]["final_error_px"] for r in ok], np.max),
                   tracking_px_median=stat([r["metrics"]["max_tracking_error_px"] for r in ok], np.median),
                   tracking_px_max=stat([r["metrics"]["max_tracking_error_px"] for r in ok], np.max),
                   tracking_px_max_all_runs=stat([r["metrics"]["max_tracking_error_px"] for r in rs], np.max),
                   tracking_after_accept_px_median=stat([r.get("tracking_after_accept_px") for r in ok], np.median),
                   tracking_after_accept_px_max=stat([r.get("tracking_after_accept_px") for r in ok], np.max),
                   k_error_pct_median=stat([r.get("k_error_pct") for r in rs], np.median),
                   k_error_pct_max=stat([r.get("k_error_pct") for r in rs], np.max),
                   pp_error_px_max=stat([r.get("pp_error_px") for r in rs], np.max),
                   d_error_pct_median=stat([r.get("d_error_pct") for r in rs], np.median),
                   d_error_pct_max=stat([r.get("d_error_pct") for r in rs], np.max),
                   n_d_probe=sum(r.get("d_source") == "probe" for r in rs),
                   n_accepted=sum(r.get("k_error_pct") is not None for r in rs),
                   accepted_s_median=stat([(r["calibration"] or {}).get("accepted_t_s") for r in rs], np.median),
                   accepted_s_max=stat([(r["calibration"] or {}).get("accepted_t_s") for r in rs], np.max),
                   no_reference_s_median=stat([r.get("no_reference_s") for r in rs], np.median),
                   replans_max=stat([(r["calibration"] or {}).get("n_replans") for r in rs], np.max),
                   switch_step_ratio_max=stat([r.get("switch_step_ratio") for r in rs], np.max),
                   n_moving_replans=sum(r.get("switch_step_ratio") is not None for r in rs),
                   rest_start_step_max=stat([r.get("rest_start_step") for r in rs], np.max),
                   first_command_max=stat([r.get("first_command") for r in rs], np.max),
                   line_dev_median=stat([r.get("line_dev_from_last_replan") for r in ok], np.median),
                   line_dev_max=stat([r.get("line_dev_from_last_replan") for r in ok], np.max),
                   line_dev_over_true_K_max=stat([r["line_dev_from_last_replan"] / true_dev[key(r)] for r in ok
                                                  if true_dev.get(key(r)) and
                                                  r.get("line_dev_from_last_replan") is not None], np.max),
                   k_start_error_pct_median=stat([r.get("k_start_error_pct") for r in rs], np.median),
                   line_dev_true_K_same_starts_median=stat([true_dev.get(key(r)) for r in ok], np.median),
                   line_dev_over_true_K_median=stat([r["line_dev_from_last_replan"] / true_dev[key(r)] for r in ok
                                                     if true_dev.get(key(r)) and
                                                     r.get("line_dev_from_last_replan") is not None], np.median),
                   sim_time_s_median=stat([r["metrics"].get("sim_time_s") for r in ok], np.median),
                   wall_s_median=stat([r.get("wall_s") for r in rs], np.median),
                   statuses=st)
        rows.append(row)
        print(f"{feat:>8} {ctrl:>9} {mode:>10} {len(rs):4d} {100 * row['success']:4.0f}% "
              f"{row['final_px_median']:6.3f}/{row['final_px_max']:6.3f} "
              f"{row['tracking_px_median']:6.2f}/{row['tracking_px_max']:6.2f} "
              f"{row['tracking_after_accept_px_median']:6.2f}/{row['tracking_after_accept_px_max']:6.2f} "
              f"{row['k_error_pct_median']:6.3f}/{row['k_error_pct_max']:6.3f} "
              f"{row['d_error_pct_median']:6.3f}/{row['d_error_pct_max']:6.3f} {row['accepted_s_median']:10.2f} "
              f"{row['replans_max']:4.0f} {row['switch_step_ratio_max']:5.2f} "
              f"{row['line_dev_median']:7.4f} ({row['line_dev_true_K_same_starts_median']:.4f})  {st}")
    return rows


def main() -> None:
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from bench_servo import random_displacements

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--count", type=int, default=50, help="starts with ideal features")
    ap.add_argument("--image-count", type=int, default=0, help="of those, the first N also with image features")
    ap.add_argument("--image-start", type=int, default=0, help="the image-mode runs start at this start's index "
                    "(to continue an earlier benchmark)")
    ap.add_argument("--image-only", action="store_true", help="no ideal-feature runs")
    ap.add_argument("--starts", help="comma-separated start indices: only these of the first --count starts "
                    "(e.g. the failing ones of an earlier benchmark)")
    ap.add_argument("--controllers", default="planned", help="planned, potential or both (comma-separated)")
    ap.add_argument("--modes", default="true K,off,auto,explore",
                    help='comma-separated: "true K", "d x2" (true K, plane distance x2), "database K" (the --db '
                         'database\'s calibrated K, d x2), and K off 50 %% with d x2 calibrated "off", "auto" or "explore"')
    ap.add_argument("--robot", default="xarm6", choices=["xarm6", "free"])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--noise-px", type=float, default=0.0, help="pixel noise on the ideal features")
    ap.add_argument("--max-time", type=float, default=60.0)
    ap.add_argument("--db", metavar="DB_DIR", help="a calibrated database of the same camera: its K is printed "
                    "beside the others")
    ap.add_argument("--out")
    args = ap.parse_args()
    if "database K" in args.modes.split(",") and not args.db:
        ap.error('--modes "database K" needs --db DB_DIR (a database calibrated by relaynav db calibrate)')
    from relaynav.errors import SimulationError
    from relaynav.tasks import TaskConfig, run_task

    starts = []
    for d in random_displacements(args.count, args.seed):
        if len(starts) == args.count:
            break
        try:
            run_task(TaskConfig(displacement=d, robot=args.robot, features="ideal", renderer="tiny", max_time_s=0.04))
            starts.append(d)
        except SimulationError:
            continue
    print(f"{len(starts)} reachable random starts (seed {args.seed}), robot {args.robot}; the first "
          f"{min(args.image_count, len(starts))} also with image features", flush=True)
    jobs = []  # the ideal suite first (a partial run still has it), then the image-mode starts
    only = None if not args.starts else {int(v) for v in args.starts.split(",")}
    for feat, i, d in [("ideal", i, d) for i, d in enumerate(starts) if not args.image_only] + \
            [("image", i, d) for i, d in enumerate(starts[:args.image_count]) if i >= args.image_start]:
        if only is not None and i not in only:
            continue
        for ctrl in args.controllers.split(","):
            for mode in args.modes.split(","):
                base = dict(displacement=d, robot=args.robot, features=feat, controller=ctrl, seed=i,
                            max_time_s=args.max_time)
                if feat == "ideal":
                    base.update(renderer="tiny", noise_px=args.noise_px)
                if mode == "true K":
                    jobs.append(("true K", dict(base, gain=5.0)))
                elif mode == "d x2":  # the true K, only the plane distance off: what K leaves
                    jobs.append(("d x2", dict(base, depth_error=2.0, gain=10.0)))
                elif mode == "database K":  # the --db database's self-calibrated K, d x2, no calibration
                    jobs.append(("database K", dict(base, k_error=0.5, depth_error=2.0, gain=10.0,
                                                    k_source="db", k_db=args.db)))
                else:
                    jobs.append((mode, dict(base, k_error=0.5, depth_error=2.0, gain=10.0,
                                            calibrate_on_the_way=mode)))
    t0 = time.time()
    results = []
    with mp.get_context("spawn").Pool(args.workers, maxtasksperchild=4) as pool:
        for k, r in enumerate(pool.imap(run_one, [kw for _, kw in jobs])):
            r["label"] = jobs[k][0]
            results.append(r)
            if (k + 1) % 10 == 0:
                print(f"  {k + 1}/{len(jobs)} runs, {time.time() - t0:.0f} s", flush=True)
                if args.out:
                    Path(args.out).write_text(json.dumps({"partial": results}, default=float))
    rows = summarize(results)
    failed = [r for r in results if not r["ok"]]
    if failed:
        print(f"\n{len(failed)} runs raised: " + "; ".join(sorted({f['error'][:100] for f in failed})))
    # true, the user's and the calibrated K side by side (the database's when given)
    K_db = None
    if args.db:
        from relaynav.database.calibrate import read_calibrated_K

        cal = read_calibrated_K(args.db)
        K_db = None if cal is None else [cal.K[0, 0], cal.K[1, 1], cal.K[0, 2], cal.K[1, 2]]
    print("\nK (fx, fy, cx, cy) px: true, the user's (50 % off), self-calibrated on the way"
          + (", the database's" if K_db else "") + " (first runs of each group)")
    sides = []
    for row in rows:
        if row["mode"] == "true K":
            continue
        for r in [r for r in results if r["ok"] and (r["kw"]["features"], r["kw"]["controller"], r["label"])
                  == (row["features"], row["controller"], row["mode"])][:3]:
            side = dict(features=row["features"], controller=row["controller"], mode=row["mode"],
                        seed=r["kw"]["seed"], K_true_px=r["K_true_px"], K_user_px=r["K_user_px"],
                        K_calibrated_px=r.get("K_calibrated_px"), K_database_px=K_db)
            sides.append(side)
            fmt = lambda k: "-" if k is None else "(" + ", ".join(f"{v:.1f}" for v in k) + ")"  # noqa: E731
            print(f"  {row['features']:>5} {row['controller']:>9} {row['mode']:>7} seed {side['seed']:2d}: "
                  f"true {fmt(side['K_true_px'])}  user {fmt(side['K_user_px'])}  "
                  f"calibrated {fmt(side['K_calibrated_px'])}" + (f"  database {fmt(K_db)}" if K_db else ""))
    print(f"\ntotal {time.time() - t0:.0f} s")
    if args.out:
        Path(args.out).write_text(json.dumps({"command": " ".join(sys.argv[1:]), "starts": starts,
                                              "summary": rows, "K_side_by_side": sides, "K_database_px": K_db,
                                              "runs": results}, indent=1, default=float))


if __name__ == "__main__":
    main()
