"""Build time of an image database against its size: growth far below quadratic.

Usage::

    .venv/bin/python tools/bench_index.py [--sizes 100 300 1000] [--top-k 8] [--width 320 --height 240]

For each size: a sweep of the poster-wall scene (seed 0) rendered at 320x240 (one EGL
simulator reused), built into a temporary directory with the default settings. Prints
per stage: images (render + features + storage), index (PCA + cKDTree + retrieval of
every image's top-k), pairs (verification), total; the pairs verified against the
``n (n - 1) / 2`` of exhaustive matching. Feature-extraction throughput itself is
measured by tools/bench_features.py.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

from relaynav.database import BuildConfig, SweepSource, build_database
from relaynav.sim.scene import load_scene
from relaynav.sim.simulator import Simulator


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[100, 300, 1000])
    ap.add_argument("--top-k", type=int, default=8)
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=240)
    args = ap.parse_args()
    scene = load_scene("poster-wall")
    sim = Simulator(scene, robot="free", width=args.width, height=args.height)
    print(f"renderer {sim.renderer_name}, {args.width}x{args.height}, top_k {args.top_k}")
    print(f"{'n':>6} {'images s':>9} {'index s':>8} {'pairs s':>8} {'total s':>8} {'pairs':>7} "
          f"{'n(n-1)/2':>9} {'ratio':>7} {'edges':>6} {'ms/pair':>8}")
    try:
        for n in args.sizes:
            tmp = Path(tempfile.mkdtemp(prefix=f"relaynav-bench-{n}-"))
            try:
                t0 = time.perf_counter()
                rep = build_database(SweepSource(scene, count=n, seed=0, width=args.width, height=args.height,
                                                 simulator=sim), tmp / "db", BuildConfig(top_k=args.top_k),
                                     progress=False)
                total = time.perf_counter() - t0
                full = n * (n - 1) // 2
                print(f"{n:>6} {rep.time_images_s:>9.1f} {rep.time_index_s:>8.1f} {rep.time_pairs_s:>8.1f} "
                      f"{total:>8.1f} {rep.n_pairs_tried:>7} {full:>9} {rep.n_pairs_tried / full:>7.3f} "
                      f"{rep.n_edges:>6} {1e3 * rep.time_pairs_s / max(rep.n_pairs_tried, 1):>8.1f}", flush=True)
            finally:
                shutil.rmtree(tmp, ignore_errors=True)
    finally:
        sim.close()


if __name__ == "__main__":
    main()
