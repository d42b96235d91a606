"""Self-calibration on the way: the planned controller with K off by 50 % and d x2, no database.

The seeded random starts of ``tools/bench_servo.py`` (rotation 90-160 deg mostly about the
optical axis plus 0.15-0.2 m, xArm6, ideal features), run with ``calibrate_on_the_way``
off, auto and explore, and once with the true K. Per mode: success, median final and
tracking errors, the tracking error after the first accepted K, the K error after
calibration (median, max of max(|fx|, |fy|) relative), the time K was accepted, replans,
and the straight-line deviation of the camera centre from its position at the last
replan to the goal (the true-K runs' figure alongside).

    python tools/bench_online_calibration.py --count 50 --workers 2 --out results.json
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
    m, c, s = r.metrics.to_dict(), r.calibration, r.servo
    out = dict(kw=kw, ok=True, metrics=m, calibration=c, wall_s=time.perf_counter() - t0)
    if s is None or not len(s.t_s):
        return out
    K = r.K_true
    if c and c.get("accepted_t_s") is not None:
        kf = c["K_final_px"]
        out["k_error_pct"] = 100 * max(abs(kf[0] / K[0, 0] - 1), abs(kf[1] / K[1, 1] - 1))
        after = s.t_s >= c["accepted_t_s"] + 1.0  # after the smooth switch
        te = s.tracking_error_px[after]
        out["tracking_after_accept_px"] = float(np.nanmax(te)) if np.any(np.isfinite(te)) else None
    # straight-line deviation from the camera centre at the last replan (or the start) to the goal
    t_last = max([e["t_s"] for e in (c or {}).get("events", []) if e["replanned"]], default=0.0)
    k0 = int(np.searchsorted(s.t_s, t_last))
    p = s.T_world_cam[k0:, :3, 3]
    goal = r.T_world_goal[:3, 3]
    if len(p) > 1 and np.linalg.norm(goal - p[0]) > 1e-6:
        u = (goal - p[0]) / np.linalg.norm(goal - p[0])
        d = p - p[0]
        off = np.linalg.norm(d - np.outer(d @ u, u), axis=1)
        out["line_dev_from_last_replan"] = float(off.max() / np.linalg.norm(goal - p[0]))
    dtw = np.linalg.norm(np.diff(s.twist_cam, axis=0), axis=1)
    out["max_twist_step"] = float(dtw.max()) if len(dtw) else None
    return out


def med(v):
    v = [x for x in v if x is not None and np.isfinite(x)]
    return (float(np.median(v)), float(np.max(v))) if v else (float("nan"), float("nan"))


def summarize(results) -> list:
    rows = []
    print(f"\n{'mode':>9} {'runs':>4} {'success':>7} {'final px':>8} {'track px':>8} {'track after K':>13} "
          f"{'K err % med/max':>15} {'accepted s':>10} {'replans':>7} {'line dev':>8}  statuses")
    for mode in ("true K", "off", "auto", "explore"):
        rs = [r for r in results if r["ok"] and r["label"] == mode]
        if not rs:
            continue
        ok = [r for r in rs if r["metrics"]["status"] == "converged"]
        st = {}
        for r in rs:
            st[r["metrics"]["status"]] = st.get(r["metrics"]["status"], 0) + 1
        ke = med([r.get("k_error_pct") for r in rs])
        row = dict(mode=mode, runs=len(rs), success=len(ok) / len(rs),
                   final_px=med([r["metrics"]["final_error_px"] for r in ok])[0],
                   tracking_px=med([r["metrics"]["max_tracking_error_px"] for r in ok])[0],
                   tracking_after_accept_px=med([r.get("tracking_after_accept_px") for r in ok])[0],
                   k_error_pct_median=ke[0], k_error_pct_max=ke[1],
                   accepted_s=med([(r["calibration"] or {}).get("accepted_t_s") for r in rs])[0],
                   replans=med([(r["calibration"] or {}).get("n_replans") for r in rs])[0],
                   line_dev_from_last_replan=med([r.get("line_dev_from_last_replan") for r in ok])[0],
                   statuses=st)
        rows.append(row)
        print(f"{mode:>9} {len(rs):4d} {100 * row['success']:6.0f}% {row['final_px']:8.3f} {row['tracking_px']:8.2f} "
              f"{row['tracking_after_accept_px']:13.2f} {ke[0]:7.3f}/{ke[1]:7.3f} {row['accepted_s']:10.2f} "
              f"{row['replans']:7.0f} {row['line_dev_from_last_replan']:8.4f}  {st}")
    return rows


def main() -> None:
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from bench_servo import random_displacements

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--count", type=int, default=50)
    ap.add_argument("--modes", default="true K,off,auto,explore")
    ap.add_argument("--robot", default="xarm6", choices=["xarm6", "free"])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--max-time", type=float, default=60.0)
    ap.add_argument("--out")
    args = ap.parse_args()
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
    print(f"{len(starts)} reachable random starts (seed {args.seed}), robot {args.robot}, ideal features")
    jobs = []
    for i, d in enumerate(starts):
        for mode in args.modes.split(","):
            base = dict(displacement=d, robot=args.robot, features="ideal", renderer="tiny", seed=i,
                        max_time_s=args.max_time)
            if mode == "true K":
                jobs.append(("true K", dict(base, gain=5.0)))
            else:
                jobs.append((mode, dict(base, k_error=0.5, depth_error=2.0, gain=10.0, calibrate_on_the_way=mode)))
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
    print(f"\ntotal {time.time() - t0:.0f} s")
    if args.out:
        Path(args.out).write_text(json.dumps({"starts": starts, "summary": rows, "runs": results}, indent=1,
                                             default=float))


if __name__ == "__main__":
    main()
