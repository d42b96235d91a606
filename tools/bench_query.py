"""Open time and relay-query latency of an image database, against SIFT extraction.

Usage::

    .venv/bin/python tools/bench_query.py DB_DIR [DB_DIR ...] [--pairs 20] [--seed 0] [--repeat-open 3]
                                          [--n-neighbors default,1,all]

For each database: ``ImageDatabase.open`` (median of ``--repeat-open`` opens, each in
this process after the imports), then ``--pairs`` random pairs of distinct database
images (seeded), each queried from its pixels: the time of ``db.query(start_bgr,
goal_bgr)`` includes the feature extraction of both query images, retrieval,
verification and the localization of both ends through their neighbours' stored poses,
the graph search and the chain's assembly and check (the PNGs are decoded before the
clock starts). The first query runs once before the timed ones, and its time is printed
apart: it loads the retrieval index and the stored localization, or, for a database
not localized yet (schema 2, or a new K), localizes it and stores the result (once: a
second run of this benchmark finds it stored).
Prints median and max query time (and the CPU time the query's threads used: on a loaded
machine the wall time also counts the other processes), links per chain, and, in the same run, OpenCV SIFT's
extraction time (``detectAndCompute``, default settings, median of 20) on one such image,
and this process's extraction time alone (median of 20), so the ratios come from one run.
``--n-neighbors``: the query's ``n_neighbors`` values to time, in turn, on the same pairs
(``default``: the argument left out, which also works with relaynav versions that do
not have it; ``all``: ``None``, every candidate verified).
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import cv2
import numpy as np

from relaynav.database import ImageDatabase
from relaynav.errors import DatabaseError


def _median_time(fn, n: int) -> float:
    ts = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def _stored_localizations(db):
    """Stored localizations before the first query (None: a relaynav without them)."""
    store = getattr(db, "_store", None)
    if store is None or not hasattr(store, "read_localizations"):
        return None
    return len(store.read_localizations())


def bench(db_dir: str, n_pairs: int, seed: int, repeat_open: int, variants: list[str]) -> None:
    t_open = []
    for _ in range(repeat_open):
        t0 = time.perf_counter()
        db = ImageDatabase.open(db_dir)
        t_open.append(time.perf_counter() - t0)
        if len(t_open) < repeat_open:
            db.close()
    try:
        ids = sorted(db.images)
        rng = np.random.default_rng(seed)
        pairs = []
        while len(pairs) < n_pairs:
            a, b = (int(v) for v in rng.choice(ids, 2, replace=False))
            pairs.append((a, b))
        imgs = {i: cv2.imread(str(db.image_path(i)), cv2.IMREAD_COLOR) for p in pairs for i in p}
        stored = _stored_localizations(db)
        t0 = time.perf_counter()
        db.query(imgs[pairs[0][0]], imgs[pairs[0][1]])  # warm-up, apart
        t_first = time.perf_counter() - t0
        print(f"{db_dir}: {len(ids)} images, load average {os.getloadavg()[0]:.2f}")
        print(f"  open: median {1e3 * statistics.median(t_open):.0f} ms over {repeat_open} "
              f"(all: {', '.join(f'{1e3 * t:.0f}' for t in t_open)} ms)")
        print(f"  first query: {t_first:.2f} s ({'localizations stored: ' + str(stored) if stored is not None else 'no stored localization table'}"
              f"{'; this one localized the database' if stored == 0 else ''})")
        loc = getattr(db, "localization", None)
        if loc is not None:
            K = db.default_K((imgs[pairs[0][0]].shape[1], imgs[pairs[0][0]].shape[0]))
            print(f"  localization: {loc(K).summary()}")
        for v in variants:
            kw = {} if v == "default" else {"n_neighbors": None if v == "all" else int(v)}
            times, cpu, links, fails = [], [], [], []
            for a, b in pairs:
                t0, c0 = time.perf_counter(), time.process_time()
                try:
                    ch = db.query(imgs[a], imgs[b], **kw)
                except DatabaseError as exc:
                    fails.append(f"({a}, {b}): {str(exc)[:80]}")
                    continue
                times.append(time.perf_counter() - t0)
                cpu.append(time.process_time() - c0)
                links.append(len(ch.n_inliers))
            if times:
                print(f"  query [n_neighbors {v}] ({len(times)}/{len(pairs)} answered): median "
                      f"{1e3 * statistics.median(times):.0f} ms, max {1e3 * max(times):.0f} ms (CPU time of "
                      f"this process, all its threads: median {1e3 * statistics.median(cpu):.0f} ms, "
                      f"max {1e3 * max(cpu):.0f} ms); links per chain {np.bincount(links).tolist()} "
                      f"(count of chains with 0, 1, 2... links); load {os.getloadavg()[0]:.2f}")
            for f in fails[:5]:
                print(f"  failed {f}")
        img = imgs[pairs[0][0]]
        gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        sift = cv2.SIFT_create()
        t_sift = _median_time(lambda: sift.detectAndCompute(gray, None), 20)
        t_ours = _median_time(lambda: db.extract(img), 20)
        print(f"  one {img.shape[1]}x{img.shape[0]} image: relaynav features {1e3 * t_ours:.1f} ms, "
              f"OpenCV SIFT {1e3 * t_sift:.1f} ms (medians of 20, this run)")
    finally:
        db.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("db_dirs", nargs="+")
    ap.add_argument("--pairs", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeat-open", type=int, default=3)
    ap.add_argument("--n-neighbors", default="default", help="comma-separated: default, an integer, all")
    args = ap.parse_args()
    variants = [v.strip() for v in args.n_neighbors.split(",") if v.strip()]
    for d in args.db_dirs:
        bench(d, args.pairs, args.seed, args.repeat_open, variants)


if __name__ == "__main__":
    main()
