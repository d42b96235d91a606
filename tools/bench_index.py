"""Build time of an image database against its size and the number of Dask workers.

Usage::

    .venv/bin/python tools/bench_index.py [--sizes 100 300 1000] [--top-k 8] [--width 320 --height 240]
                                          [--workers 0,1,2] [--precision-queries 150] [--keep DIR]
                                          [--image-transport render|bytes]

For each number of workers (0: the serial build in this process, the default; N: a
``LocalCluster`` of N single-threaded processes, started once and reused for every size)
and each size: a sweep of the poster-wall scene (seed 0) rendered at ``--width`` x
``--height`` (one EGL simulator in this process, reused; with workers each worker renders
its own views by default, ``--image-transport``), built into a temporary
directory with the default settings. Prints per stage: images (render + features +
storage), index (retrieval of every image's top-k), pairs (verification),
total; images/s and pairs/s; the pairs verified against the ``n (n - 1) / 2`` of
exhaustive matching; the speed-up of the whole build over 1 worker of the same size;
and, with workers, the measured per-task costs (worker CPU milliseconds per image, per
retrieval query and per pair: CPU, not wall, so that a machine shared with other jobs
does not inflate them), from which a larger build can be extrapolated. For the serial
builds it then opens the database (``ImageDatabase.open``, timed) and measures the
retrieval precision@5 of ``--precision-queries`` evenly spaced database images (each left
out of its own query): the share of their 5 best retrieved images whose footprint IoU
with them exceeds 0.5 (ground truth from the stored poses, as tools/eval_database.py),
and the retrieval time per query image. Each row also gives the CPU seconds of this process
per stage and in total (``cpu``: all its threads, what a machine shared with other jobs
does not inflate as it does the wall times) and the workers' task CPU (``wcpu``). A final
line fits the build cost exponent ``total ~ n^e`` over the sizes (least squares in
log-log), of the wall times and of the CPU times. ``--keep DIR`` keeps each
database as ``DIR/db<n>-w<workers>`` instead of deleting it. Runs with any relaynav that
has ``build_database`` and ``ImageDatabase`` (the baseline too).
Feature-extraction throughput itself is measured by tools/bench_features.py.
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from relaynav.database import BuildConfig, ImageDatabase, SweepSource, build_database
from relaynav.database.groundtruth import footprint_masks, overlap_matrix
from relaynav.features import FeatureConfig
from relaynav.sim.scene import load_scene
from relaynav.sim.simulator import Simulator


def _parse_workers(spec: str) -> list[int]:
    try:
        out = [int(v) for v in spec.split(",") if v.strip()]
    except ValueError:
        raise SystemExit(f"--workers must be a comma-separated list of integers, got {spec!r}") from None
    if not out or min(out) < 0:
        raise SystemExit(f"--workers needs counts >= 0, got {spec!r}")
    return out


def retrieval_precision(db_dir: Path, scene, n_queries: int, k: int = 5, iou_min: float = 0.5
                        ) -> tuple[float, float, float]:
    """``(open seconds, precision@k at IoU > iou_min, retrieval seconds per query)``."""
    t0 = time.perf_counter()
    db = ImageDatabase.open(db_dir)
    t_open = time.perf_counter() - t0
    try:
        ids = sorted(db.images)
        src = db.settings["source"]
        K = db.cameras[db.images[ids[0]].camera_id]
        masks = footprint_masks(scene, K, np.stack([db.images[i].T_world_cam for i in ids]),
                                src["width"], src["height"])
        q = np.linspace(0, len(ids) - 1, min(n_queries, len(ids))).round().astype(int)
        iou = np.concatenate([overlap_matrix(masks[q], masks[s:s + 500]) for s in range(0, len(ids), 500)],
                             axis=1)
        pos = {i: n for n, i in enumerate(ids)}
        prec, t_q = [], 0.0
        for row, j in enumerate(q):
            iid = ids[j]
            f = db.features(iid)
            t1 = time.perf_counter()
            res = db.index.retrieve(f, k, exclude_image_id=iid)
            t_q += time.perf_counter() - t1
            vals = [iou[row, pos[r]] for r, _ in res] + [0.0] * (k - len(res))
            prec.append(np.mean(np.asarray(vals) > iou_min))
        return t_open, float(np.mean(prec)), t_q / len(q)
    finally:
        db.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[100, 300, 1000])
    ap.add_argument("--top-k", type=int, default=8)
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=240)
    ap.add_argument("--max-keypoints", type=int, default=800, help="Harris budget per image (default 800)")
    ap.add_argument("--workers", default="0", help="comma-separated worker counts; 0 = serial (default 0)")
    ap.add_argument("--precision-queries", type=int, default=150,
                    help="query images of the precision measure (serial builds; 0: skip)")
    ap.add_argument("--keep", metavar="DIR", help="keep the databases in DIR instead of deleting them")
    ap.add_argument("--image-transport", default="render", choices=("render", "bytes"),
                    help="with workers: each worker renders its views (render, the default of build-db "
                         "--workers) or the client renders and sends PNG bytes (bytes)")
    args = ap.parse_args()
    worker_counts = _parse_workers(args.workers)
    transport = {}
    if max(worker_counts) > 0:
        from relaynav.database import distributed

        # a relaynav whose workers cannot render sends PNG bytes (its only way for a sweep)
        if args.image_transport in getattr(distributed, "IMAGE_TRANSPORTS", ()):
            transport = {"image_transport": args.image_transport}
    config = BuildConfig(feature=FeatureConfig(max_keypoints=args.max_keypoints), top_k=args.top_k)
    scene = load_scene("poster-wall")
    sim = Simulator(scene, robot="free", width=args.width, height=args.height)
    print(f"renderer {sim.renderer_name}, {args.width}x{args.height}, top_k {args.top_k}, "
          f"image transport {transport.get('image_transport', 'bytes') if max(worker_counts) > 0 else '-'}, "
          f"{os.cpu_count()} cores, load average at start {os.getloadavg()[0]:.2f}")
    print(f"{'workers':>7} {'n':>6} {'images s':>9} {'index s':>8} {'pairs s':>8} {'total s':>8} {'img/s':>7} "
          f"{'pairs/s':>8} {'pairs':>7} {'n(n-1)/2':>9} {'ratio':>7} {'edges':>6} {'speedup':>7} "
          f"{'ms/img':>7} {'ms/query':>8} {'ms/pair':>8} {'load':>5} {'cpu img':>7} {'cpu idx':>7} {'cpu pair':>8} "
          f"{'cpu s':>7} {'wcpu s':>7} {'open s':>6} {'P@5':>6} {'ret ms':>6}")
    totals: dict[tuple[int, int], float] = {}
    cpu_totals: dict[tuple[int, int], float] = {}
    try:
        for w in worker_counts:
            cluster = client = None
            if w > 0:
                from relaynav.database.distributed import build_database_distributed, start_local_cluster

                cluster, client = start_local_cluster(w)
            try:
                for n in args.sizes:
                    if args.keep:
                        tmp = Path(args.keep) / f"db{n}-w{w}"
                        shutil.rmtree(tmp, ignore_errors=True)
                        tmp.mkdir(parents=True)
                    else:
                        tmp = Path(tempfile.mkdtemp(prefix=f"relaynav-bench-{n}-"))
                    try:
                        source = SweepSource(scene, count=n, seed=0, width=args.width, height=args.height,
                                             simulator=sim)
                        t0, c0 = time.perf_counter(), time.process_time()
                        if client is None:
                            rep = build_database(source, tmp / "db", config, progress=False)
                            costs = ("-", "-", "-")
                        else:
                            rep = build_database_distributed(source, tmp / "db", config,
                                                             progress=False, client=client, **transport)
                            costs = (f"{1e3 * rep.image_task_cpu_s / max(rep.n_images_added, 1):.1f}",
                                     f"{1e3 * rep.retrieval_task_cpu_s / max(rep.n_images, 1):.1f}",
                                     f"{1e3 * rep.pair_task_cpu_s / max(rep.n_pairs_added, 1):.1f}")
                        total = time.perf_counter() - t0
                        cpu_build = time.process_time() - c0  # this process, any relaynav
                        totals[(w, n)] = total
                        # CPU seconds of this process per stage (a relaynav without them: nan)
                        cpu = [getattr(rep, f"cpu_{k}_s", float("nan")) for k in ("images", "index", "pairs")] + [cpu_build]
                        # and the workers' (task CPU summed over the stages)
                        wcpu = sum(getattr(rep, f"{k}_task_cpu_s", 0.0) for k in ("image", "retrieval", "pair"))
                        cpu_totals[(w, n)] = cpu[3] + wcpu
                        base = totals.get((1, n), totals.get((worker_counts[0], n)))
                        full = n * (n - 1) // 2
                        load = os.getloadavg()[0]
                        extra = ""
                        if w == 0 and args.precision_queries > 0:
                            t_open, p5, t_ret = retrieval_precision(tmp / "db", scene, args.precision_queries)
                            extra = f" {t_open:>6.2f} {p5:>6.3f} {1e3 * t_ret:>6.1f}"
                        print(f"{w if w else 'serial':>7} {n:>6} {rep.time_images_s:>9.1f} {rep.time_index_s:>8.1f} "
                              f"{rep.time_pairs_s:>8.1f} {total:>8.1f} {n / rep.time_images_s:>7.1f} "
                              f"{rep.n_pairs_tried / max(rep.time_pairs_s, 1e-9):>8.1f} {rep.n_pairs_tried:>7} "
                              f"{full:>9} {rep.n_pairs_tried / full:>7.3f} {rep.n_edges:>6} {base / total:>7.2f} "
                              f"{costs[0]:>7} {costs[1]:>8} {costs[2]:>8} {load:>5.2f} {cpu[0]:>7.1f} {cpu[1]:>7.1f} "
                              f"{cpu[2]:>8.1f} {cpu[3]:>7.1f} {wcpu:>7.1f}{extra}", flush=True)
                    finally:
                        if not args.keep:
                            shutil.rmtree(tmp, ignore_errors=True)
            finally:
                if client is not None:
                    client.close()
                    cluster.close()
            sizes = [n for n in args.sizes if (w, n) in totals]
            if len(sizes) >= 2:
                e = np.polyfit(np.log(sizes), np.log([totals[(w, n)] for n in sizes]), 1)[0]
                cs = [n for n in sizes if np.isfinite(cpu_totals[(w, n)])]
                ec = (np.polyfit(np.log(cs), np.log([cpu_totals[(w, n)] for n in cs]), 1)[0]
                      if len(cs) >= 2 else float("nan"))
                print(f"{w if w else 'serial':>7} build cost exponent over sizes {sizes}: {e:.2f} (wall), "
                      f"{ec:.2f} (CPU of this process and the workers)", flush=True)
    finally:
        sim.close()


if __name__ == "__main__":
    main()
