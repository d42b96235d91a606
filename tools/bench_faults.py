"""Fault benchmark: each fault at two levels and all five at the lower ones, on seeded large displacements.

xArm6, image features, true K. For every condition the planned controller runs on the
first ``--count`` reachable random starts (those of ``tools/bench_servo.py``) and IBVS on
the first ``--ibvs-count``. Per controller and condition: success rate, median true
tracking error (the true features, projected from the true pose, against the plan), median
final error, median time to converge; and, at every step of every run, the largest joint
velocity over its limit (from the joint angles, (q[k+1] - q[k]) / dt) and the largest
camera displacement in one period over 1.5 x v_max x dt (a pose jump is > 1).

    nice -n 10 python tools/bench_faults.py --count 10 --ibvs-count 5 --workers 2   # the full suite
    nice -n 10 python tools/bench_faults.py --count 2 --ibvs-count 0 --conditions none occlusion=0.3
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_servo import random_displacements  # noqa: E402

LEVELS = {"occlusion": (0.3, 0.6), "dropout": (0.1, 0.3), "latency": (2, 5), "noise": (5, 15), "light": (0.2, 0.5)}
ALL_LOWER = "+".join(f"{k}={v[0]}" for k, v in LEVELS.items())
#: the xArm6 URDF's velocity limit, every joint (rad/s)
XARM6_QDOT_LIMIT_RAD_S = 3.14
CONDITIONS = ["none"] + [f"{k}={v}" for k, vs in LEVELS.items() for v in vs] + [ALL_LOWER]


def run_one(job):
    from relaynav.errors import RelaynavError
    from relaynav.tasks import TaskConfig, run_task

    kw, cond = job
    faults = () if cond == "none" else tuple(cond.split("+"))
    t0 = time.perf_counter()
    try:
        r = run_task(TaskConfig(**kw, faults=faults))
    except RelaynavError as exc:
        return dict(kw=kw, cond=cond, ok=False, error=str(exc), wall_s=time.perf_counter() - t0)
    m, sv = r.metrics, r.servo
    out = dict(kw=kw, cond=cond, ok=True, status=m.status, final_error_px=m.final_error_px,
               true_tracking_px=m.true_tracking_error_median_px, true_tracking_max_px=m.true_tracking_error_max_px,
               t_s=m.sim_time_s, message=r.message, wall_s=time.perf_counter() - t0)
    if sv is not None and len(sv.t_s) > 1:
        dt = kw["dt_s"]
        c = sv.T_world_cam[:, :3, 3]
        out["max_step_over_jump"] = float(np.max(np.linalg.norm(np.diff(c, axis=0), axis=1))
                                          / (1.5 * kw["v_max"] * dt))
        if sv.q is not None:
            qd = np.abs(np.diff(sv.q, axis=0)) / dt
            out["max_qdot_over_limit"] = float(np.max(qd / XARM6_QDOT_LIMIT_RAD_S))
    return out


def med(vals):
    v = [x for x in vals if x is not None and np.isfinite(x)]
    return float(np.median(v)) if v else float("nan")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--count", type=int, default=10, help="random starts for the planned controller")
    ap.add_argument("--ibvs-count", type=int, default=5, help="of those, how many IBVS also runs")
    ap.add_argument("--conditions", nargs="*", default=CONDITIONS,
                    help="'none', KIND=VALUE, or several joined by '+' (default: every level and all lower)")
    ap.add_argument("--first", type=int, default=0, help="skip this many reachable starts (to extend a run)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", metavar="PATH", help="write every run's record to this JSON file")
    args = ap.parse_args()

    from relaynav.errors import RelaynavError
    from relaynav.tasks import TaskConfig, run_task

    starts, want = [], args.first + max(args.count, args.ibvs_count)
    for d in random_displacements(want, args.seed):
        if len(starts) == want:
            break
        try:
            run_task(TaskConfig(displacement=d, features="ideal", renderer="tiny", max_time_s=0.04))
            starts.append(d)
        except RelaynavError:
            continue
    first, starts = args.first, starts[args.first:]
    base = dict(robot="xarm6", features="image", max_time_s=30.0, dt_s=0.04, v_max=0.1)
    jobs = []
    # start-major order: a run cut short still has every condition on its first starts
    for i, d in enumerate(starts):
        for cond in args.conditions:
            if i < args.count:
                jobs.append((dict(base, displacement=d, controller="planned", seed=first + i), cond))
            if i < args.ibvs_count:
                jobs.append((dict(base, displacement=d, controller="ibvs", seed=first + i), cond))
    print(f"{len(starts)} reachable starts from #{first} (seed {args.seed}); {len(jobs)} runs on {args.workers} "
          "workers", flush=True)
    t0 = time.perf_counter()
    rows = []
    with mp.get_context("spawn").Pool(args.workers, maxtasksperchild=4) as pool:
        for r in pool.imap_unordered(run_one, jobs):
            rows.append(r)
            tag = r.get("status", "error")
            fmt = lambda v, f: "n/a" if v is None else format(v, f)  # noqa: E731
            print(f"  [{len(rows)}/{len(jobs)}] {r['kw']['controller']:7s} seed {r['kw']['seed']} {r['cond']:<40s} "
                  f"{tag:14s} final {fmt(r.get('final_error_px'), '.3f')} px, true tracking "
                  f"{fmt(r.get('true_tracking_px'), '.2f')} px, qdot/limit {fmt(r.get('max_qdot_over_limit'), '.2f')}, "
                  f"step/jump {fmt(r.get('max_step_over_jump'), '.2f')}  ({r['wall_s']:.0f} s)", flush=True)
            if args.json:  # after every run: a run cut short keeps what it measured
                Path(args.json).write_text(json.dumps(rows, indent=1, default=float))
    print(f"wall {time.perf_counter() - t0:.0f} s\n")
    hdr = (f"{'controller':8s} {'condition':<44s} {'conv':>7s} {'true trk med':>12s} {'final med':>10s} "
           f"{'t conv med':>10s} {'max qdot/lim':>12s} {'max step/jump':>13s}")
    print(hdr)
    print("-" * len(hdr))
    for ctrl in ("planned", "ibvs"):
        for cond in args.conditions:
            rs = [r for r in rows if r["cond"] == cond and r["kw"]["controller"] == ctrl]
            if not rs:
                continue
            conv = [r for r in rs if r.get("status") == "converged"]
            print(f"{ctrl:8s} {cond:<44s} {len(conv):>3d}/{len(rs):<3d} "
                  f"{med([r.get('true_tracking_px') for r in rs]):12.2f} "
                  f"{med([r.get('final_error_px') for r in conv]):10.3f} {med([r.get('t_s') for r in conv]):10.2f} "
                  f"{max([r.get('max_qdot_over_limit', 0) for r in rs]):12.2f} "
                  f"{max([r.get('max_step_over_jump', 0) for r in rs]):13.2f}")
    fails = [r for r in rows if r.get("status") != "converged"]
    if fails:
        print("\nnot converged:")
        for r in fails:
            print(f"  {r['kw']['controller']:7s} {r['cond']:<40s} seed {r['kw']['seed']}: {r.get('status', 'error')} "
                  f"({r.get('message') or r.get('error')})")


if __name__ == "__main__":
    main()
