"""Servo benchmark: seeded random large displacements, every controller, two calibrations.

For each of ``--count`` random starts (rotation 90-160 deg, mostly about the optical axis,
plus a translation of 0.15-0.2 m at 0.45 m from the poster; starts the xArm6 cannot reach
are redrawn) every controller runs in ``ideal`` mode, and the first ``--image-count`` also
in ``image`` mode, with correct calibration and with K off by 50 % and the plane distance
off by 2. Prints success rate, median final error, median tracking error and median
straight-line deviation per controller, the servo loop's cost per iteration split into
render / feature tracking / control (planning included) / robot, and the cost of logging
(wall time with ``--log`` over without, same runs).

With ``--image-only`` only the image-mode runs are made: the first ``--image-count``
xArm6 starts and ``--far-count`` starts of the free camera from far (0.7-0.8 m from the
poster, looking back at the goal's part of it, rolled 60-160 deg), each scored against the
simulator's truth: measurement error (measured vs true image positions), true tracking
error (true vs planned), the camera centre's straight-line deviation and final position
error (true poses), and the per-iteration feature cost beside the render cost.

    python tools/bench_servo.py                       # the full suite (~30 min on 2 cores)
    python tools/bench_servo.py --count 6 --image-count 2 --workers 2   # a quick look
    python tools/bench_servo.py --image-only --count 30 --image-count 30 --far-count 10 \
        --controllers planned,potential --k-errors 0   # image features against the truth
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import tempfile
import time
from pathlib import Path

import numpy as np


def random_displacements(count: int, seed: int):
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < count * 3:  # extra: unreachable ones are skipped
        ang = rng.uniform(90, 160) * rng.choice([-1, 1])
        axis = np.array([rng.normal(0, 0.15), rng.normal(0, 0.15), 1.0])
        axis /= np.linalg.norm(axis)
        rv = ang * axis
        d = rng.normal(size=3)
        d[2] *= 0.5
        t = rng.uniform(0.15, 0.2) * d / np.linalg.norm(d)
        out.append(tuple(np.round(np.concatenate([t, rv]), 4)))
    return out


def far_displacements(count: int, seed: int):
    """Free-camera starts 0.7-0.8 m from the poster (the goal camera is 0.45 m above it),
    0.1-0.25 m aside, the optical axis aimed within 10 cm of the goal view's centre and
    rolled 60-160 deg about it: the goal's part of the poster is small and tilted in the
    start image. Displacements (m, deg) in the goal camera frame, as ``--displacement``."""
    from relaynav.geometry.rotations import matrix_from_rotvec_deg, rotvec_from_matrix

    rng = np.random.default_rng(seed + 1000)
    out = []
    d_goal = 0.45
    for _ in range(count):
        dist = rng.uniform(0.7, 0.8)
        phi = rng.uniform(0, 2 * np.pi)
        r = rng.uniform(0.1, 0.25)
        c = np.array([r * np.cos(phi), r * np.sin(phi), d_goal - dist])  # camera centre, goal frame
        aim = np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), d_goal])
        z = (aim - c) / np.linalg.norm(aim - c)
        x = np.cross([0.0, 1.0, 0.0], z)
        x /= np.linalg.norm(x)
        R_look = np.column_stack([x, np.cross(z, x), z])
        roll = rng.uniform(60, 160) * rng.choice([-1, 1])
        R = R_look @ matrix_from_rotvec_deg(np.array([0.0, 0.0, roll]))
        rv = np.degrees(rotvec_from_matrix(R))
        out.append(tuple(float(v) for v in np.round(np.concatenate([c, rv]), 4)))
    return out


def run_one(job):
    from relaynav.errors import RelaynavError
    from relaynav.tasks import TaskConfig, run_task

    kw, log_dir = job
    t0 = time.perf_counter()
    try:
        log = None
        if log_dir:
            log = Path(log_dir) / f"bench-{abs(hash(json.dumps(kw, sort_keys=True)))}.mcap"
        r = run_task(TaskConfig(**kw), log_path=log)
        out = dict(kw=kw, ok=True, group="far" if kw.get("robot") == "free" else "xarm6",
                   metrics=r.metrics.to_dict(), cost_ms=r.cost_ms, wall_s=time.perf_counter() - t0,
                   plan=r.plan_diagnostics)
        if log:
            log.unlink(missing_ok=True)
        return out
    except RelaynavError as exc:
        return dict(kw=kw, ok=False, error=str(exc), wall_s=time.perf_counter() - t0)
    except Exception as exc:  # a bug: keep the suite going, report it
        import traceback

        return dict(kw=kw, ok=False, error=f"BUG {type(exc).__name__}: {exc} | {traceback.format_exc()[-400:]}",
                    wall_s=time.perf_counter() - t0)


def med(vals):
    vals = [v for v in vals if v is not None and np.isfinite(v)]
    return float(np.median(vals)) if vals else float("nan")


def table(rows, title):
    print(f"\n{title}")
    print(f"{'controller':13s} {'calib':>8s} {'runs':>5s} {'success':>8s} {'final px':>9s} {'track px':>9s} "
          f"{'line dev':>9s} {'statuses'}")
    keys = sorted({(r["kw"]["controller"], r["kw"]["k_error"], r["kw"].get("k_source") == "db") for r in rows},
                  key=lambda k: (k[1], k[2], k[0]))
    summary = []
    for ctrl, ke, kdb in keys:
        rs = [r for r in rows if r["kw"]["controller"] == ctrl and r["kw"]["k_error"] == ke
              and (r["kw"].get("k_source") == "db") == kdb]
        ms = [r["metrics"] for r in rs]
        ok = [m for m in ms if m["status"] == "converged"]
        statuses = {}
        for m in ms:
            statuses[m["status"]] = statuses.get(m["status"], 0) + 1
        s = dict(controller=ctrl, k_error=ke, k_db=kdb, runs=len(ms), success=len(ok) / max(len(ms), 1),
                 final_px=med([m["final_error_px"] for m in ok]),
                 tracking_px=med([m["max_tracking_error_px"] for m in ok]),
                 line_dev=med([m["straight_line_deviation"] for m in ok]), statuses=statuses)
        if ctrl == "potential":
            pl = [r.get("plan") or {} for r in rs]
            s["visibility_active_share"] = float(np.mean([(p.get("n_visibility_active") or 0) > 0 for p in pl]))
            s["joint_active_share"] = float(np.mean([(p.get("n_joint_active") or 0) > 0 for p in pl]))
        summary.append(s)
        calib = "true" if ke == 0 else (f"{int(ke * 100)}%" + ("+db" if kdb else ""))
        extra = ""
        if ctrl == "potential":
            extra = (f"  constraint active in plan: visibility {100 * s['visibility_active_share']:.0f}% of runs, "
                     f"joints {100 * s['joint_active_share']:.0f}%")
        print(f"{ctrl:13s} {calib:>8s} {len(ms):5d} {100 * s['success']:7.0f}% {s['final_px']:9.3f} "
              f"{s['tracking_px']:9.2f} {s['line_dev']:9.4f} {statuses}{extra}")
    return summary


def _stat(vals, f):
    vals = [v for v in vals if v is not None and np.isfinite(v)]
    return float(f(vals)) if vals else float("nan")


def truth_table(rows, title):
    """Image-mode runs against the simulator's truth, per robot and controller: medians and maxima."""
    print(f"\n{title}")
    print(f"{'group':10s} {'controller':10s} {'runs':>4s} {'conv':>5s} {'meas med':>8s} {'meas max':>8s} "
          f"{'true trk med':>12s} {'true trk max':>12s} {'line med %':>10s} {'line max %':>10s} "
          f"{'pos med mm':>10s} {'pos max mm':>10s} {'feat ms':>7s} {'rend ms':>7s}")
    summary = []
    for group in ("xarm6", "far"):
        for ctrl in sorted({r["kw"]["controller"] for r in rows}):
            rs = [r for r in rows if r["kw"]["controller"] == ctrl and r.get("group", "xarm6") == group]
            if not rs:
                continue
            ms = [r["metrics"] for r in rs]
            conv = [m for m in ms if m["status"] == "converged"]
            cost = [r.get("cost_ms") or {} for r in rs]
            s = dict(group=group, controller=ctrl, runs=len(ms), converged=len(conv),
                     measurement_median_px=_stat([m.get("measurement_error_median_px") for m in ms], np.median),
                     measurement_max_px=_stat([m.get("measurement_error_max_px") for m in ms], np.max),
                     true_tracking_median_px=_stat([m.get("true_tracking_error_median_px") for m in ms], np.median),
                     true_tracking_max_px=_stat([m.get("true_tracking_error_max_px") for m in ms], np.max),
                     line_median=_stat([m["straight_line_deviation"] for m in conv], np.median),
                     line_max=_stat([m["straight_line_deviation"] for m in conv], np.max),
                     position_median_m=_stat([m["final_position_error_m"] for m in conv], np.median),
                     position_max_m=_stat([m["final_position_error_m"] for m in conv], np.max),
                     feature_ms=_stat([c.get("features") for c in cost], np.mean),
                     render_ms=_stat([c.get("render") for c in cost], np.mean),
                     statuses={st: sum(m["status"] == st for m in ms) for st in sorted({m["status"] for m in ms})})
            summary.append(s)
            print(f"{group:10s} {ctrl:10s} {s['runs']:4d} {s['converged']:5d} {s['measurement_median_px']:8.3f} "
                  f"{s['measurement_max_px']:8.3f} {s['true_tracking_median_px']:12.3f} "
                  f"{s['true_tracking_max_px']:12.3f} {100 * s['line_median']:10.3f} {100 * s['line_max']:10.3f} "
                  f"{1e3 * s['position_median_m']:10.3f} {1e3 * s['position_max_m']:10.3f} "
                  f"{s['feature_ms']:7.1f} {s['render_ms']:7.1f}  {s['statuses']}")
    return summary


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--count", type=int, default=50)
    ap.add_argument("--image-count", type=int, default=10)
    ap.add_argument("--controllers", default="planned,potential,ibvs,ibvs-current,pbvs")
    ap.add_argument("--k-errors", default="0,0.5")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--log-runs", type=int, default=3, help="image-mode runs timed with and without --log")
    ap.add_argument("--out", help="write all results as JSON")
    ap.add_argument("--max-time", type=float, default=40.0, help="timeout of each run (sim s)")
    ap.add_argument("--far-count", type=int, default=0, help="image-mode runs of the free camera from far "
                    "(0.7-0.8 m from the poster)")
    ap.add_argument("--image-start", type=int, default=0, help="the xArm6 image-mode runs start at this start's "
                    "index (to continue an earlier, partial benchmark)")
    ap.add_argument("--image-only", action="store_true", help="only the image-mode runs (xArm6 and far), scored "
                    "against the simulator's truth")
    ap.add_argument("--summarize", metavar="JSON", help="print the tables of a (partial) --out file and exit")
    ap.add_argument("--k-db", metavar="DB_DIR", help="instead, compare true K, wrong K and the wrong K replaced "
                    "by this database's self-calibrated K (relaynav db calibrate), for the planned and potential "
                    "controllers among --controllers; images at the database's size and renderer")
    args = ap.parse_args()
    if args.summarize:
        data = json.loads(Path(args.summarize).read_text())
        res = data.get("partial") or []
        rows = [r for r in res if r["ok"]]
        print(f"{len(res)} runs in {args.summarize}")
        table([r for r in rows if r["kw"]["features"] == "ideal"], "ideal features")
        table([r for r in rows if r["kw"]["features"] == "image"], "image features")
        truth_table([r for r in rows if r["kw"]["features"] == "image"], "image features against the truth")
        return
    from relaynav.errors import SimulationError
    from relaynav.tasks import run_task, TaskConfig

    # reachable starts only (the arm's workspace): probe with a zero-length run
    starts = []
    if args.image_only:
        args.count = min(args.count, args.image_count)
    for d in random_displacements(args.count, args.seed):
        if len(starts) == args.count:
            break
        try:
            run_task(TaskConfig(displacement=d, features="ideal", renderer="tiny", max_time_s=0.04))
            starts.append(d)
        except SimulationError:
            continue
        except Exception:
            continue
    print(f"{len(starts)} reachable random starts (seed {args.seed})")
    ctrls = args.controllers.split(",")
    kes = [float(k) for k in args.k_errors.split(",")]
    jobs, image_jobs = [], []
    for i, d in enumerate(starts):
        for ke in kes:
            for c in ctrls:
                base = dict(displacement=d, controller=c, k_error=ke, depth_error=2.0 if ke else 1.0, seed=i,
                            max_time_s=args.max_time, gain=10.0 if ke else 5.0)
                jobs.append((dict(base, features="ideal", renderer="tiny"), None))
                if args.image_start <= i < args.image_count:
                    image_jobs.append((dict(base, features="image"), None))
    for i, d in enumerate(far_displacements(args.far_count, args.seed)):
        for ke in kes:
            for c in ctrls:
                image_jobs.append((dict(displacement=d, controller=c, k_error=ke, depth_error=2.0 if ke else 1.0,
                                        seed=i, max_time_s=args.max_time, gain=10.0 if ke else 5.0, robot="free",
                                        features="image"), None))
    jobs = image_jobs if args.image_only else jobs + image_jobs  # the ideal suite first: a partial run still has it
    if args.k_db:
        from relaynav.database.calibrate import read_calibrated_K
        from relaynav.database.store import DatabaseStore

        cal = read_calibrated_K(args.k_db)
        if cal is None:
            raise SystemExit(f"{args.k_db} is not calibrated: run relaynav db calibrate {args.k_db}")
        from relaynav.sim.scene import load_scene
        from relaynav.sim.renderer import renderer_with_intrinsics

        with DatabaseStore(args.k_db) as st:
            im = st.read_images()[0]
        # The task's camera must be the database's: the two renderers differ by half a
        # pixel in the principal point (EGL (W-1)/2, Tiny W/2), which alone moves the
        # camera off the straight line by 0.3 % of the path (measured).
        renderer = renderer_with_intrinsics(load_scene("poster-wall"), cal.K_nominal, im.width, im.height)
        if renderer is None:
            raise SystemExit(f"{args.k_db}: its camera K {cal.K_nominal.round(3).tolist()} is no renderer's at "
                             f"{im.width}x{im.height}; build the database with the simulator")
        Kd = (cal.K[0, 0], cal.K[1, 1], cal.K[0, 2], cal.K[1, 2])
        print(f"database camera: renderer {renderer}, {im.width}x{im.height}; self-calibrated K "
              f"fx {Kd[0]:.2f} fy {Kd[1]:.2f} cx {Kd[2]:.2f} cy {Kd[3]:.2f} (true {cal.K_nominal[0, 0]:.2f}, "
              f"{cal.K_nominal[1, 1]:.2f}, {cal.K_nominal[0, 2]:.2f}, {cal.K_nominal[1, 2]:.2f})")
        jobs = []  # the calibration comparison only: true K, wrong K, wrong K replaced by the database's
        for i, d in enumerate(starts):
            # The database's K is meant to be a calibration: it runs with the calibrated gain.
            for c in [c for c in ctrls if c in ("planned", "potential")] or ["planned"]:
                for ke, ks, gain in ((0.0, "user", 5.0), (0.5, "user", 10.0), (0.5, "db", 5.0)):
                    kw = dict(displacement=d, controller=c, k_error=ke, depth_error=1.0, seed=i,
                              max_time_s=args.max_time, gain=gain, features="ideal", renderer=renderer,
                              width_px=im.width, height_px=im.height, k_source=ks, k_db=str(args.k_db))
                    jobs.append((kw, None))
    t0 = time.time()
    with mp.get_context("spawn").Pool(args.workers, maxtasksperchild=1) as pool:
        results = []
        for k, r in enumerate(pool.imap_unordered(run_one, jobs)):
            results.append(r)
            if (k + 1) % 10 == 0:
                print(f"  {k + 1}/{len(jobs)} runs, {time.time() - t0:.0f} s", flush=True)
                if args.out:  # partial results, readable with --summarize
                    Path(args.out).write_text(json.dumps({"partial": results, "starts": starts}, default=float))
    failed = [r for r in results if not r["ok"]]
    rows = [r for r in results if r["ok"]]
    out = {"starts": starts, "errors": failed, "partial": results}  # every run: --summarize reads them
    rend = "the database's renderer" if args.k_db else "TinyRenderer"
    out["ideal"] = table([r for r in rows if r["kw"]["features"] == "ideal"],
                         f"ideal features (xArm6, {rend} only for start/goal)")
    out["image"] = table([r for r in rows if r["kw"]["features"] == "image"],
                         "image features (rendered; xArm6 and far free camera)")
    out["truth"] = truth_table([r for r in rows if r["kw"]["features"] == "image"],
                               "image features against the simulator's truth (measurement, true tracking in px; "
                               "straight-line deviation and final position of converged runs)")
    img = [r for r in rows if r["kw"]["features"] == "image"]
    img = [r for r in img if r.get("cost_ms")]  # runs refused before the loop have no costs
    if img:
        cost = {k: float(np.mean([r["cost_ms"][k] for r in img])) for k in img[0]["cost_ms"]}
        print("\nservo loop cost per iteration, image mode (ms): " + ", ".join(f"{k} {v:.1f}" for k, v in cost.items()))
        out["cost_ms"] = cost
    if failed:
        print(f"\n{len(failed)} runs raised: " + "; ".join(sorted({f['error'][:80] for f in failed})))
    if args.log_runs and not args.image_only:
        # Same runs with and without --log, interleaved (a b a b) so that load from other
        # processes hits both alike; the ratio of the best wall time per iteration.
        with tempfile.TemporaryDirectory() as tmp:
            ratios = []
            for d in starts[: args.log_runs]:
                kw = dict(displacement=d, controller="planned", k_error=0.0, features="image", max_time_s=20.0)
                per_it = {None: [], tmp: []}
                for _ in range(2):
                    for where in (None, tmp):
                        r = run_one((kw, where))
                        if r["ok"]:
                            per_it[where].append(r["wall_s"] / max(r["metrics"]["iterations"], 1))
                if per_it[None] and per_it[tmp]:
                    ratios.append(min(per_it[tmp]) / min(per_it[None]))
                    print(f"  per iteration: without log {1e3 * min(per_it[None]):.1f} ms, "
                          f"with log {1e3 * min(per_it[tmp]):.1f} ms", flush=True)
            if ratios:
                print(f"logging overhead at 640x480 (image mode, {len(ratios)} starts): wall time per iteration "
                      f"with/without --log = {np.mean(ratios):.3f} (mean), {np.max(ratios):.3f} (max)")
            out["log_ratio"] = ratios
    print(f"\ntotal {time.time() - t0:.0f} s")
    if args.out:
        Path(args.out).write_text(json.dumps(out, indent=1, default=float))


if __name__ == "__main__":
    main()
