"""Evaluate an image database of a sweep against ground truth (stored poses + scene geometry).

Usage::

    relaynav build-db --scene poster-wall --out db300 --count 300 --seed 0
    .venv/bin/python tools/eval_database.py db300 [--pairs 30] [--seed 1]

Measures (ground truth = footprints of the views on the poster, from the stored poses
and the scene's plane; overlap = IoU of the footprints):

1. retrieval precision at 5: for each database image (left out of its own query), the
   share of its 5 best retrieved images whose footprint IoU with it exceeds
   0.3, 0.5 and 0.7 (with the chance level and the oracle's); for the stored index settings and variants (the
   kd-tree voting of schema-1 databases and its dimensions and semi-local constraints; the vocabulary with other
   numbers of query words) rebuilt in memory from the stored features;
2. random start/goal views: ``--pairs`` pairs of random poses of the sweep region (a
   seed other than the build's, so off the sweep's poses), rendered and queried: share
   that gets a chain, worst link in inliers, composed collineation vs ground truth;
3. non-overlapping start/goal: ``--pairs`` pairs of close-ups (distance 0.2 m, below the
   sweep's 0.35-0.55 m so that they can be disjoint at all: at the sweep's distances
   every view of the poster-wall region overlaps every other) with footprint IoU = 0:
   share with a chain, every link >= min inliers, relays per chain.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from relaynav.database import ImageDatabase, IndexConfig, InvertedIndex, RetrievalIndex
from relaynav.database.groundtruth import footprint_masks, overlap_matrix, plane_collineation
from relaynav.errors import DatabaseError
from relaynav.geometry.homography import transfer_error_px
from relaynav.sim.scene import load_scene, sweep_pose
from relaynav.sim.simulator import Simulator


THRESHOLDS = (0.3, 0.5, 0.7)


def precision_at(db: ImageDatabase, index: RetrievalIndex, iou: np.ndarray, ids: list[int], k: int,
                 all_ids: list[int] | None = None) -> tuple[np.ndarray, np.ndarray, float]:
    """Leave-one-out retrieval over the query images ``ids``.

    Returns ``(precision at k for each of THRESHOLDS, the oracle's (the k truly most
    overlapping images) precision at k, seconds per query)``.
    """
    pos = {i: n for n, i in enumerate(all_ids or ids)}
    prec, oracle, t0 = [], [], time.perf_counter()
    for i in ids:
        res = index.retrieve(db.features(i), k, exclude_image_id=i)
        vals = np.array([iou[pos[i], pos[j]] for j, _ in res] + [0.0] * (k - len(res)))
        prec.append([np.mean(vals > t) for t in THRESHOLDS])
        row = np.delete(iou[pos[i]], pos[i])
        best = np.sort(row)[::-1][:k]
        oracle.append([np.mean(best > t) for t in THRESHOLDS])
    dt = (time.perf_counter() - t0) / len(ids)
    return np.mean(prec, axis=0), np.mean(oracle, axis=0), dt


def random_params(scene, rng, n, distance=None):
    sw = scene.sweep
    out = []
    for _ in range(n):
        out.append((rng.uniform(*sw.offset_u_m), rng.uniform(*sw.offset_v_m),
                    rng.uniform(*sw.distance_m) if distance is None else distance,
                    sw.tilt_max_deg * np.sqrt(rng.uniform()), rng.uniform(0, 360), rng.uniform(*sw.roll_deg)))
    return out


def run_queries(db, sim, scene, pairs, label, hop_cost=0.0, n_neighbors=2):
    W, H = sim.width, sim.height
    got, worst, relays, comp_err, chain_err, times, fails = 0, [], [], [], [], [], []
    xg = np.stack(np.meshgrid(np.linspace(20, W - 20, 8), np.linspace(20, H - 20, 6)), -1).reshape(-1, 2)
    for T_s, T_g in pairs:
        imgs = []
        for T in (T_s, T_g):
            sim.set_camera_pose(T)
            imgs.append(np.ascontiguousarray(sim.render().rgb[..., ::-1]))
        t0 = time.perf_counter()
        try:
            ch = db.query(*imgs, hop_cost=hop_cost, **({} if n_neighbors == "default" else
                                                       {"n_neighbors": n_neighbors}))
        except DatabaseError as exc:
            fails.append(str(exc)[:90])
            continue
        times.append(time.perf_counter() - t0)
        got += 1
        worst.append(ch.worst_link_inliers)
        relays.append(ch.n_links - 1)
        chain_err.append(ch.chain_error_px)
        G = plane_collineation(scene, sim.K, T_s, sim.K, T_g)
        p = np.c_[xg, np.ones(len(xg))] @ G.T
        comp_err.append(float(np.median(transfer_error_px(ch.G_start_goal, xg, p[:, :2] / p[:, 2:]))))
    n = len(pairs)
    print(f"{label}: {got}/{n} = {got / n:.0%} get a chain")
    if got:
        print(f"  worst link inliers: min {min(worst)}, median {np.median(worst):.0f} (min_inliers "
              f"{db.config.min_inliers}); every link >= min_inliers: {min(worst) >= db.config.min_inliers}")
        print(f"  relays per chain: {np.bincount(relays).tolist()} (count of chains with 0, 1, 2... relays)")
        print(f"  composed G_start_goal vs ground truth, median transfer over the goal image: "
              f"median {np.median(comp_err):.2f} px, max {max(comp_err):.2f} px")
        print(f"  chain error (rebuilt links): median {np.median(chain_err):.2f} px, max {max(chain_err):.2f} px")
        print(f"  query time: median {np.median(times):.2f} s")
    for f in fails[:5]:
        print(f"  failed: {f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("db_dir")
    ap.add_argument("--pairs", type=int, default=30)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--skip-variants", action="store_true")
    ap.add_argument("--hop-cost", type=float, default=0.0, help="ImageDatabase.query(hop_cost=...)")
    ap.add_argument("--n-neighbors", default="default",
                    help="ImageDatabase.query(n_neighbors=...): an integer, 'all' (None), or 'default'")
    ap.add_argument("--variant-images", type=int, default=60,
                    help="images (evenly spaced ids) queried for the index variants (all for the stored one)")
    args = ap.parse_args()
    nn = args.n_neighbors
    nn = None if nn == "all" else nn if nn == "default" else int(nn)
    rng = np.random.default_rng(args.seed)
    with ImageDatabase.open(args.db_dir) as db:
        src = db.settings["source"]
        scene = load_scene(src["scene"])
        ids = sorted(db.images)
        K = db.cameras[db.images[ids[0]].camera_id]
        poses = np.stack([db.images[i].T_world_cam for i in ids])
        masks = footprint_masks(scene, K, poses, src["width"], src["height"])
        iou = overlap_matrix(masks)
        off = iou[~np.eye(len(ids), dtype=bool)]
        chance = [float(np.mean(off > t)) for t in THRESHOLDS]
        print(f"database {args.db_dir}: {len(ids)} images {src['width']}x{src['height']}, "
              f"{db.graph.number_of_edges()} edges; footprint IoU of pairs: median {np.median(off):.2f}")
        print(f"IoU thresholds {THRESHOLDS}: chance precision {np.round(chance, 3).tolist()}")
        variants = [("stored", db.config.index)]
        if not args.skip_variants:
            kd = IndexConfig(method="kdtree")
            variants += [("kd-tree voting (schema 1)", kd),
                         ("kd-tree 8 PCA dims", IndexConfig(method="kdtree", n_components=8)),
                         ("kd-tree 24 dims (no PCA)", IndexConfig(method="kdtree", n_components=0)),
                         ("kd-tree 12 dims + semi-local", IndexConfig(method="kdtree", semi_local=True))]
            if db.vocabulary is not None:
                variants += [(f"vocabulary, {w} query word(s)", IndexConfig(query_words=w)) for w in (1, 2, 3)
                             if w != db.config.index.query_words]
        feats = [db.features(i) for i in ids] if not args.skip_variants else []
        sub = ids[::max(1, len(ids) // args.variant_images)]
        for name, cfg in variants:
            if name == "stored":
                index = db.index
            elif cfg.method == "kdtree":
                index = RetrievalIndex(ids, feats, cfg)
            else:
                index = InvertedIndex(db.vocabulary.size, cfg, db.vocabulary)
                for i, f in zip(ids, feats):
                    index.add(i, db.vocabulary.nearest_words(f.descriptors, 1))
            for label, q in ((f"all {len(ids)}", ids), (f"{len(sub)} evenly spaced", sub)):
                if name != "stored" and q is ids:
                    continue
                p5, orc, tq = precision_at(db, index, iou, q, 5, ids)
                what = (f"{db.vocabulary.size} words, {cfg.query_words} per query descriptor" if cfg.method == "vocabulary"
                        else f"{cfg.n_components or 24} dims, k={cfg.n_neighbors}, semi_local={cfg.semi_local}")
                print(f"precision@5 [{name}: {what}; {label} query images]: {np.round(p5, 3).tolist()} "
                      f"(oracle {np.round(orc, 3).tolist()}; {tq * 1e3:.0f} ms per query image)", flush=True)
        sim = Simulator(scene, robot="free", width=src["width"], height=src["height"])
        try:
            pairs = [(sweep_pose(scene, *a), sweep_pose(scene, *b))
                     for a, b in zip(random_params(scene, rng, args.pairs), random_params(scene, rng, args.pairs))]
            run_queries(db, sim, scene, pairs, f"random start/goal views of the sweep region (seed {args.seed})",
                        args.hop_cost, nn)
            disjoint = []
            while len(disjoint) < args.pairs:
                a, b = random_params(scene, rng, 2, distance=0.2)
                Ta, Tb = sweep_pose(scene, *a), sweep_pose(scene, *b)
                m = footprint_masks(scene, sim.K, np.stack([Ta, Tb]), sim.width, sim.height)
                if overlap_matrix(m)[0, 1] == 0.0 and m[0].any() and m[1].any():
                    disjoint.append((Ta, Tb))
            run_queries(db, sim, scene, disjoint, "non-overlapping close-up start/goal (IoU = 0, 0.2 m)",
                        args.hop_cost, nn)
        finally:
            sim.close()


if __name__ == "__main__":
    main()
