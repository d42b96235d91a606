"""Build time of an image database against its size and the number of Dask workers.

Usage::

    .venv/bin/python tools/bench_index.py [--sizes 100 300 1000] [--top-k 8] [--width 320 --height 240]
                                          [--workers 0,1,2]

For each number of workers (0: the serial build in this process, the default; N: a
``LocalCluster`` of N single-threaded processes, started once and reused for every size)
and each size: a sweep of the poster-wall scene (seed 0) rendered at ``--width`` x
``--height`` (one EGL simulator in this process, reused), built into a temporary
directory with the default settings. Prints per stage: images (render + features +
storage), index (PCA + cKDTree + retrieval of every image's top-k), pairs (verification),
total; images/s and pairs/s; the pairs verified against the ``n (n - 1) / 2`` of
exhaustive matching; the speed-up of the whole build over 1 worker of the same size;
and, with workers, the measured per-task costs (worker CPU milliseconds per image, per
retrieval query and per pair: CPU, not wall, so that a machine shared with other jobs
does not inflate them), from which a larger build can be extrapolated.
Feature-extraction throughput itself is measured by tools/bench_features.py.
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path

from relaynav.database import BuildConfig, SweepSource, build_database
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[100, 300, 1000])
    ap.add_argument("--top-k", type=int, default=8)
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=240)
    ap.add_argument("--max-keypoints", type=int, default=800, help="Harris budget per image (default 800)")
    ap.add_argument("--workers", default="0", help="comma-separated worker counts; 0 = serial (default 0)")
    args = ap.parse_args()
    worker_counts = _parse_workers(args.workers)
    config = BuildConfig(feature=FeatureConfig(max_keypoints=args.max_keypoints), top_k=args.top_k)
    scene = load_scene("poster-wall")
    sim = Simulator(scene, robot="free", width=args.width, height=args.height)
    print(f"renderer {sim.renderer_name}, {args.width}x{args.height}, top_k {args.top_k}, "
          f"{os.cpu_count()} cores, load average at start {os.getloadavg()[0]:.2f}")
    print(f"{'workers':>7} {'n':>6} {'images s':>9} {'index s':>8} {'pairs s':>8} {'total s':>8} {'img/s':>7} "
          f"{'pairs/s':>8} {'pairs':>7} {'n(n-1)/2':>9} {'ratio':>7} {'edges':>6} {'speedup':>7} "
          f"{'ms/img':>7} {'ms/query':>8} {'ms/pair':>8} {'load':>5}")
    totals: dict[tuple[int, int], float] = {}
    try:
        for w in worker_counts:
            cluster = client = None
            if w > 0:
                from relaynav.database.distributed import build_database_distributed, start_local_cluster

                cluster, client = start_local_cluster(w)
            try:
                for n in args.sizes:
                    tmp = Path(tempfile.mkdtemp(prefix=f"relaynav-bench-{n}-"))
                    try:
                        source = SweepSource(scene, count=n, seed=0, width=args.width, height=args.height,
                                             simulator=sim)
                        t0 = time.perf_counter()
                        if client is None:
                            rep = build_database(source, tmp / "db", config, progress=False)
                            costs = ("-", "-", "-")
                        else:
                            rep = build_database_distributed(source, tmp / "db", config,
                                                             progress=False, client=client)
                            costs = (f"{1e3 * rep.image_task_cpu_s / max(rep.n_images_added, 1):.1f}",
                                     f"{1e3 * rep.retrieval_task_cpu_s / max(rep.n_images, 1):.1f}",
                                     f"{1e3 * rep.pair_task_cpu_s / max(rep.n_pairs_added, 1):.1f}")
                        total = time.perf_counter() - t0
                        totals[(w, n)] = total
                        base = totals.get((1, n), totals.get((worker_counts[0], n)))
                        full = n * (n - 1) // 2
                        print(f"{w if w else 'serial':>7} {n:>6} {rep.time_images_s:>9.1f} {rep.time_index_s:>8.1f} "
                              f"{rep.time_pairs_s:>8.1f} {total:>8.1f} {n / rep.time_images_s:>7.1f} "
                              f"{rep.n_pairs_tried / max(rep.time_pairs_s, 1e-9):>8.1f} {rep.n_pairs_tried:>7} "
                              f"{full:>9} {rep.n_pairs_tried / full:>7.3f} {rep.n_edges:>6} {base / total:>7.2f} "
                              f"{costs[0]:>7} {costs[1]:>8} {costs[2]:>8} {os.getloadavg()[0]:>5.2f}", flush=True)
                    finally:
                        shutil.rmtree(tmp, ignore_errors=True)
            finally:
                if client is not None:
                    client.close()
                    cluster.close()
    finally:
        sim.close()


if __name__ == "__main__":
    main()
