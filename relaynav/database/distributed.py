"""Database builds on a Dask cluster: the indexer's stages as pure tasks, one writer.

:func:`build_database_distributed` is :func:`~relaynav.database.build.build_database`
with the three compute stages run as tasks on a ``dask.distributed`` cluster (a
``LocalCluster`` of ``workers`` processes it starts, or an existing ``scheduler``):

1. **images**: one task per image, ``extract_task`` (decode the PNG, extract features
   and their vocabulary words: the inverted file is built as the images come in);
2. **index**: the inverted file is SHARDED: the images are split into one contiguous
   range per worker, each worker receives the words of its range only (no descriptor
   travels, and no worker holds the whole index), and ``retrieve_words_task`` scores a
   chunk of ``query_chunk`` query images against one shard; the client merges each
   query's per-shard top lists (:func:`~relaynav.database.index.merge_top`: exact, a
   score depends on the query and the one image). For a kd-tree build (schema-1
   settings) the client fits the PCA projection, broadcasts the descriptors once, and
   ``retrieve_task`` queries against a :class:`~relaynav.database.index.RetrievalIndex`
   rebuilt (once) on each worker;
3. **pairs**: ``verify_task`` matches and verifies ``pair_chunk`` consecutive pairs (in
   pair-id order, so a chunk shares its first image); each image's features are
   scattered once and move between workers as dask needs them.

The client process is the only writer: it writes each result to SQLite as it arrives
(``as_completed``; images through a window of ``wait(..., "FIRST_COMPLETED")``), in the
same transactions as the serial build (an image with its keypoints and descriptors; a
tried pair with its geometry; the graph with the completion flag), so a build
interrupted anywhere resumes, with or without workers.

What travels: plain data only. Tasks get numpy arrays, bytes, ``BuildConfig.to_settings()``
dicts and ``Whitening.to_arrays()`` dicts and rebuild the frozen configs on the worker;
they return dicts of arrays. Images travel as

- **PNG bytes** (``image_transport="bytes"``): the client renders (sweep: one EGL
  simulator, in the client) or reads the image, encodes the PNG it will store and sends
  those bytes; the worker decodes them. Works with any cluster. The default for sweeps
  and for an existing ``scheduler``;
- **paths** (``image_transport="path"``, folder sources only): the worker reads the
  source file itself, encodes the PNG and returns its bytes with the features (the
  client writes the file). Only for storage every worker sees at the same path; the
  default for a folder on a ``LocalCluster`` started here (same machine). Workers must
  run the same OpenCV as the client, or the stored PNG bytes (not the pixels) may differ;
- **rendered by the worker** (``image_transport="render"``, sweeps only): each worker
  opens its own free-camera simulator (one per worker process, kept between tasks),
  renders the view, encodes the PNG and returns it with the features, the view's K and
  pose. The render (about 25 ms of CPU per 320x240 view with the software EGL renderer,
  as much as the features) is then spread over the workers instead of being done by the
  client alone, which otherwise bounds the images stage whatever the number of workers.
  The default for a sweep on a ``LocalCluster`` started here. Workers need the renderer
  the client would use (the same pixels: ``tests/test_distributed_build.py``).

Determinism (the same database whatever the number of workers): image ids are the
source indices + 1 and images are written in id order (results are buffered until their
turn, at most ``window`` in flight), so camera ids too are those of the serial build;
the projection is fitted by the client on all descriptors in id order; a retrieval result
depends only on the index and the query, and pairs keep the largest vote over both sides
(order-free); a pair's geometry depends only on its two feature sets and the match config
(RANSAC is reseeded with ``MatchConfig.seed`` before every estimation, in the worker's
single task thread); pair rows are keyed by pair id, so their arrival order changes no
table's content. ``tests/test_distributed_build.py`` compares the tables blob by blob.

Dask is optional: importing this module does not import it; calling
:func:`build_database_distributed` without it raises :class:`MissingDependencyError`
naming ``pip install "relaynav[dask]"``. Workers on other machines need relaynav (same
version) installed.
"""

from __future__ import annotations

import time
import zlib
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from relaynav.database.build import (
    BuildConfig, BuildReport, ImageUnit, PairResult, encode_png, image_name, image_words, png_pixels, run_build,
    verify_pair,
)
from relaynav.database.sources import FolderSource, SweepSource
from relaynav.database.index import InvertedIndex, RetrievalIndex, Vocabulary, merge_top
from relaynav.database.schema import CONFIG_PLANAR
from relaynav.database.store import TwoViewGeometry
from relaynav.errors import InputError, RelaynavError
from relaynav.features import Features, Whitening, extract_features

#: What to install for distributed builds.
DASK_INSTALL_HINT = 'pip install "relaynav[dask]"'

#: ``image_transport`` values.
IMAGE_TRANSPORTS = ("auto", "bytes", "path", "render")


class MissingDependencyError(RelaynavError):
    """An optional dependency is not installed (the message names the ``pip install``)."""


def import_distributed():
    """The ``distributed`` module, or :class:`MissingDependencyError` naming the install."""
    try:
        import distributed
    except ImportError:
        raise MissingDependencyError(
            f"distributed builds (--workers, --scheduler) need Dask: {DASK_INSTALL_HINT}") from None
    return distributed


# ------------------------------------------------------------------ plain-data codecs

def features_to_arrays(features: Features) -> dict:
    """A :class:`Features` as a dict of plain arrays (what crosses process boundaries)."""
    return {"keypoints_px": features.keypoints_px, "descriptors": features.descriptors,
            "level": features.level, "scale": features.scale,
            "image_size": (int(features.image_size[0]), int(features.image_size[1]))}


def features_from_arrays(d: dict) -> Features:
    """Inverse of :func:`features_to_arrays`."""
    return Features(keypoints_px=np.asarray(d["keypoints_px"], np.float64),
                    descriptors=np.asarray(d["descriptors"], np.float32),
                    level=np.asarray(d["level"], np.int64), scale=np.asarray(d["scale"], np.float64),
                    image_size=tuple(int(v) for v in d["image_size"]))


# ------------------------------------------------------------------ worker tasks (pure)

#: Per worker process: the vocabulary of the current build (token, vocabulary).
_VOCABULARY_CACHE: dict[str, Vocabulary] = {}


def _vocabulary(vocabulary_array: np.ndarray | None) -> Vocabulary | None:
    if vocabulary_array is None:
        return None
    key = str(zlib.crc32(np.ascontiguousarray(vocabulary_array).tobytes()))
    voc = _VOCABULARY_CACHE.get(key)
    if voc is None:
        _VOCABULARY_CACHE.clear()
        voc = _VOCABULARY_CACHE[key] = Vocabulary(vocabulary_array)
    return voc


def extract_task(item: dict, build_settings: dict, whitening_arrays: dict,
                 vocabulary_array: np.ndarray | None = None, bgr: np.ndarray | None = None) -> dict:
    """Features of one image and their words. ``item``: ``{"image_id", "png": bytes}`` or
    ``{"image_id", "path": str}`` (then the PNG is encoded here and returned).

    Returns ``{"image_id", "png" (bytes or None), "width", "height", "features"
    (features_to_arrays), "words" ((n, w) uint32 or None), "seconds", "cpu_seconds"}``.
    """
    t0, c0 = time.perf_counter(), time.process_time()
    config = BuildConfig.from_settings(build_settings)
    whitening = Whitening.from_arrays(whitening_arrays)
    iid = int(item["image_id"])
    returned_png = None
    if "png" in item:
        png = item["png"]
    else:
        bgr = cv2.imread(str(item["path"]), cv2.IMREAD_COLOR)
        if bgr is None:
            raise InputError(f"cannot read image {item['path']}")
        png = returned_png = encode_png(bgr, image_name(iid))
    bgr = png_pixels(png, bgr, image_name(iid))  # features of exactly what is stored
    feats = extract_features(bgr, config.feature, whitening)
    words = image_words(feats, _vocabulary(vocabulary_array), config.index)
    return {"image_id": iid, "png": returned_png, "width": int(bgr.shape[1]), "height": int(bgr.shape[0]),
            "features": features_to_arrays(feats), "words": None if words is None else words.astype(np.uint32),
            "seconds": time.perf_counter() - t0, "cpu_seconds": time.process_time() - c0}


#: Per worker process: its simulator ((scene, width, height) -> Simulator: opening one
#: costs about 2 s of CPU, kept for the next builds too) and the sweep it renders
#: ((scene, count, seed, width, height) -> SweepSource on that simulator).
_SIM_CACHE: dict[tuple, object] = {}
_SWEEP_CACHE: dict[tuple, object] = {}


def _worker_sweep(sweep: dict):
    key = (sweep["scene"], int(sweep["count"]), int(sweep["seed"]), int(sweep["width"]), int(sweep["height"]))
    src = _SWEEP_CACHE.get(key)
    if src is None:
        from relaynav.sim.scene import load_scene
        from relaynav.sim.simulator import Simulator

        sim_key = (key[0], key[3], key[4])
        sim = _SIM_CACHE.get(sim_key)
        if sim is None:
            for old in _SIM_CACHE.values():  # one simulator per process (EGL is shared by a process)
                old.close()
            _SIM_CACHE.clear()
            sim = _SIM_CACHE[sim_key] = Simulator(load_scene(key[0]), robot="free", width=key[3], height=key[4])
        _SWEEP_CACHE.clear()
        src = _SWEEP_CACHE[key] = SweepSource(sim.scene, key[1], key[2], key[3], key[4], simulator=sim)
    return src


def render_extract_task(items: list[dict], build_settings: dict, whitening_arrays: dict,
                        vocabulary_array: np.ndarray | None, sweep: dict) -> dict:
    """Render the sweep views ``item["index"]`` of ``items`` here (this worker's own
    simulator), encode the PNGs the database will store, then :func:`extract_task` on each.

    ``sweep``: ``SweepSource.settings()`` with ``scene`` the built-in name or the scene
    file. Returns ``{"results": [...], "seconds", "cpu_seconds"}``, a result being
    :func:`extract_task`'s dict with ``png`` (bytes) and the view's ``K``, ``K_source``,
    ``T_world_cam`` and ``source``.
    """
    t0, c0 = time.perf_counter(), time.process_time()
    src = _worker_sweep(sweep)
    results = []
    for item in items:
        img = src.get(int(item["index"]))
        png = encode_png(img.bgr, image_name(int(item["image_id"])))
        out = extract_task({"image_id": item["image_id"], "png": png}, build_settings, whitening_arrays,
                           vocabulary_array, bgr=img.bgr)
        out.update(png=png, K=np.asarray(img.K, np.float64), K_source=img.K_source, T_world_cam=img.T_world_cam,
                   source=img.source)
        results.append(out)
    return {"results": results, "seconds": time.perf_counter() - t0, "cpu_seconds": time.process_time() - c0}


#: Per worker process: the retrieval index of the current build (token, index).
_INDEX_CACHE: dict[str, RetrievalIndex] = {}


def index_payload(image_ids: list[int], features: list[Features], mean: np.ndarray,
                  projection: np.ndarray) -> dict:
    """Everything a worker needs to rebuild the retrieval index, as a few flat arrays."""
    return {"image_ids": np.asarray(image_ids, np.int64),
            "counts": np.array([len(f) for f in features], np.int64),
            "keypoints_px": np.concatenate([f.keypoints_px.reshape(-1, 2) for f in features]),
            "descriptors": np.concatenate([f.descriptors for f in features]),
            "level": np.concatenate([f.level for f in features]),
            "scale": np.concatenate([f.scale for f in features]),
            "image_size": np.array([f.image_size for f in features], np.int64).reshape(-1, 2),
            "mean": np.asarray(mean, np.float64), "projection": np.asarray(projection, np.float64)}


def _payload_features(p: dict) -> list[Features]:
    bounds = np.r_[0, np.cumsum(p["counts"])]
    return [Features(keypoints_px=p["keypoints_px"][s:e], descriptors=p["descriptors"][s:e], level=p["level"][s:e],
                     scale=p["scale"][s:e], image_size=(int(p["image_size"][j, 0]), int(p["image_size"][j, 1])))
            for j, (s, e) in enumerate(zip(bounds[:-1], bounds[1:]))]


def retrieve_task(token: str, payload: dict, build_settings: dict, positions: list[int]) -> dict:
    """The ``top_k`` retrieved images of the images at ``positions`` (in the payload).

    Returns ``{"hits": [(image_id, [(image_id, votes), ...]), ...], "seconds", "cpu_seconds"}``. The
    index is built once per worker and build (``token``) and kept for the next tasks.
    """
    t0, c0 = time.perf_counter(), time.process_time()
    config = BuildConfig.from_settings(build_settings)
    feats = _payload_features(payload)
    index = _INDEX_CACHE.get(token)
    if index is None:
        _INDEX_CACHE.clear()
        index = RetrievalIndex(payload["image_ids"].tolist(), feats, config.index,
                               mean=payload["mean"], projection=payload["projection"])
        _INDEX_CACHE[token] = index
    ids = payload["image_ids"]
    hits = [(int(ids[j]), index.retrieve(feats[j], config.top_k, exclude_image_id=int(ids[j]))) for j in positions]
    return {"hits": hits, "seconds": time.perf_counter() - t0, "cpu_seconds": time.process_time() - c0}


def words_payload(image_ids: list[int], words: list[np.ndarray]) -> dict:
    """Images and their (n, w) words as flat arrays: ``{"image_ids", "counts", "words"}``."""
    return {"image_ids": np.asarray(image_ids, np.int64), "counts": np.array([len(w) for w in words], np.int64),
            "words": np.concatenate([np.asarray(w, np.uint32).reshape(len(w), -1) for w in words])}


def _payload_words(p: dict) -> list[np.ndarray]:
    bounds = np.r_[0, np.cumsum(p["counts"])]
    return [p["words"][s:e].astype(np.int64) for s, e in zip(bounds[:-1], bounds[1:])]


#: Per worker process: the inverted-file shards of the current build (token -> shard).
_SHARD_CACHE: dict[str, InvertedIndex] = {}


def retrieve_words_task(token: str, shard: dict, vocabulary_size: int, build_settings: dict,
                        queries: dict) -> dict:
    """The ``top_k`` images of one shard for each query image.

    ``shard``: :func:`words_payload` of the shard's images (indexed by their nearest
    word); ``queries``: :func:`words_payload` of the query images (all their words).
    Returns ``{"hits": [(image_id, [(image_id, votes), ...]), ...], "seconds",
    "cpu_seconds"}``; the shard is indexed once per worker and build (``token``).
    """
    t0, c0 = time.perf_counter(), time.process_time()
    config = BuildConfig.from_settings(build_settings)
    index = _SHARD_CACHE.get(token)
    if index is None:
        index = InvertedIndex(vocabulary_size, config.index)
        index.add_many(shard["image_ids"].tolist(), _payload_words(shard))
        _SHARD_CACHE[token] = index
    hits = [(int(qid), index.retrieve(w, config.top_k, exclude_image_id=int(qid)))
            for qid, w in zip(queries["image_ids"].tolist(), _payload_words(queries))]
    return {"hits": hits, "seconds": time.perf_counter() - t0, "cpu_seconds": time.process_time() - c0}


def clear_worker_cache() -> None:
    """Drop the cached retrieval index, shards and vocabulary of this worker process."""
    _INDEX_CACHE.clear()
    _SHARD_CACHE.clear()
    _VOCABULARY_CACHE.clear()  # (the simulator and sweep are kept: see _SIM_CACHE)


def verify_task(pairs: list[tuple[int, int, float]], image_ids: list[int], features: list[dict],
                build_settings: dict) -> dict:
    """Match and verify pairs ``(id1, id2, votes)``; ``features[k]`` belongs to ``image_ids[k]``.

    Returns ``{"results": [dict per pair], "seconds", "cpu_seconds"}``; a result is ``{"a", "b", "votes",
    "n_candidates", "inlier_pairs", "H", "rms_px", "message"}`` (the three geometry values
    None for a rejected pair): :func:`relaynav.database.build.verify_pair` as plain data.
    """
    t0, c0 = time.perf_counter(), time.process_time()
    config = BuildConfig.from_settings(build_settings).match
    by_id = {int(i): features_from_arrays(f) for i, f in zip(image_ids, features)}
    out = []
    for a, b, votes in pairs:
        p = verify_pair(int(a), int(b), float(votes), by_id[a], by_id[b], config)
        g = p.geometry
        out.append({"a": p.image_id1, "b": p.image_id2, "votes": p.votes, "n_candidates": int(p.n_candidates),
                    "inlier_pairs": None if g is None else np.asarray(g.inlier_pairs),
                    "H": None if g is None else np.asarray(g.H_2_1),
                    "rms_px": None if g is None else float(g.rms_px), "message": p.message})
    return {"results": out, "seconds": time.perf_counter() - t0, "cpu_seconds": time.process_time() - c0}


def _pair_result(r: dict) -> PairResult:
    geo = None
    if r["inlier_pairs"] is not None:
        geo = TwoViewGeometry(r["a"], r["b"], r["inlier_pairs"], r["H"], CONFIG_PLANAR, r["rms_px"])
    return PairResult(r["a"], r["b"], r["votes"], r["n_candidates"], geo, r["message"])


def limit_threads() -> None:
    """One thread per worker process (workers are single-threaded processes): OpenCV's,
    and the software EGL renderer's (Mesa llvmpipe, ``LP_NUM_THREADS``, read when the
    worker's first simulator starts; the same pixels with any number of threads)."""
    import os

    cv2.setNumThreads(1)
    os.environ["LP_NUM_THREADS"] = "1"


# ------------------------------------------------------------------ the engine

def _completed(futures):
    """Yield ``futures`` as they finish, each exactly once.

    ``distributed.as_completed``, then ``distributed.wait`` on whatever it did not yield:
    the end is when nothing is pending, not when an iterator runs dry (an incrementally
    fed ``as_completed`` once stopped early here, under heavy load, dask 2026.11).
    """
    from distributed import as_completed, wait

    pending = set(futures)
    for fut in as_completed(list(pending)):
        if fut in pending:
            pending.discard(fut)
            yield fut
    while pending:
        done, pending = wait(pending, return_when="FIRST_COMPLETED")
        yield from done


@dataclass
class TaskStats:
    """Tasks, units (images, queries, pairs), worker wall and CPU seconds of one stage."""

    tasks: int = 0
    units: int = 0
    seconds: float = 0.0
    cpu_seconds: float = 0.0

    def add(self, units: int, result: dict) -> None:
        self.tasks += 1
        self.units += units
        self.seconds += float(result["seconds"])
        self.cpu_seconds += float(result["cpu_seconds"])


class DaskEngine:
    """The stages of :func:`~relaynav.database.build.run_build` as tasks on ``client``
    (see the module doc). ``window``: images in flight (submitted, not yet stored)."""

    def __init__(self, client, image_transport: str = "bytes", window: int | None = None,
                 query_chunk: int = 32, pair_chunk: int = 16, render_chunk: int = 4):
        if image_transport not in ("bytes", "path", "render"):
            raise InputError(f"image_transport must be 'bytes', 'path' or 'render', got {image_transport!r}")
        if query_chunk < 1 or pair_chunk < 1:
            raise InputError(f"query_chunk and pair_chunk must be >= 1, got {query_chunk}, {pair_chunk}")
        self.client = client
        self.n_workers = max(1, len(client.scheduler_info().get("workers", {})))
        self.image_transport = image_transport
        if render_chunk < 1:
            raise InputError(f"render_chunk must be >= 1, got {render_chunk}")
        self.render_chunk = int(render_chunk) if image_transport == "render" else 1
        self.window = int(window) if window else max(4, 2 * self.render_chunk) * self.n_workers
        self.query_chunk, self.pair_chunk = int(query_chunk), int(pair_chunk)
        self.stats = {"image": TaskStats(), "retrieval": TaskStats(), "pair": TaskStats()}
        self._futures: set = set()  # held on the cluster, released when consumed

    # stage 1
    def image_units(self, source, todo: list[int], config: BuildConfig, whitening: Whitening,
                    vocabulary: Vocabulary | None = None):
        from distributed import wait

        settings, wh = config.to_settings(), whitening.to_arrays()
        voc = None
        if vocabulary is not None and todo:
            [voc] = self.client.scatter([vocabulary.to_array()], broadcast=True, hash=False)
            self._futures.add(voc)
        by_path = self.image_transport == "path" and isinstance(source, FolderSource)
        sweep = None
        if self.image_transport == "render":
            if not isinstance(source, SweepSource):
                raise InputError("image_transport 'render' is for a rendered sweep (--scene), not "
                                 f"{source.describe()}")
            sweep = dict(source.settings(), scene=source.scene_file or source.scene.name)
        meta: dict[int, tuple] = {}
        ready: dict[int, dict] = {}
        pending: set = set()
        order = [i + 1 for i in todo]
        n_submitted = n_yielded = 0
        while n_yielded < len(order):
            while n_submitted < len(order) and n_submitted - n_yielded < self.window:
                if sweep is not None:  # a chunk of consecutive views per task
                    chunk = todo[n_submitted:n_submitted + self.render_chunk]
                    items = [{"image_id": i + 1, "index": i} for i in chunk]
                    fut = self.client.submit(render_extract_task, items, settings, wh, voc, sweep, pure=False)
                    self._futures.add(fut)
                    pending.add(fut)
                    n_submitted += len(chunk)
                    continue
                i = todo[n_submitted]
                iid = i + 1
                if by_path:
                    item = {"image_id": iid, "path": str(source.files[i].resolve())}
                    meta[iid] = (None, None, None, source.name(i), None)
                else:
                    img = source.get(i)
                    png = encode_png(img.bgr, image_name(iid))
                    item = {"image_id": iid, "png": png}
                    meta[iid] = (png, img.K, img.K_source, img.source, img.T_world_cam)
                fut = self.client.submit(extract_task, item, settings, wh, voc, pure=False)
                self._futures.add(fut)
                pending.add(fut)
                n_submitted += 1
            while n_yielded < len(order) and order[n_yielded] in ready:
                iid = order[n_yielded]
                r = ready.pop(iid)
                if sweep is not None:  # rendered by the worker
                    png, K, K_source, T = r["png"], r["K"], r["K_source"], r["T_world_cam"]
                    name = r["source"]
                else:
                    png, K, K_source, name, T = meta.pop(iid)
                    if png is None:
                        png = r["png"]
                        K, K_source = source.camera(r["width"], r["height"])
                n_yielded += 1
                words = None if r["words"] is None else np.asarray(r["words"], np.int64)
                yield ImageUnit(iid, png, r["width"], r["height"], K, K_source, name, T,
                                features_from_arrays(r["features"]), words)
            if n_yielded < len(order):
                done, pending = wait(pending, return_when="FIRST_COMPLETED")
                for fut in done:
                    r = fut.result()
                    self._futures.discard(fut)
                    rs = r["results"] if "results" in r else [r]
                    self.stats["image"].add(len(rs), r)
                    for one in rs:
                        ready[one["image_id"]] = one
        self._futures.clear()

    # stage 2 (vocabulary builds)
    def candidate_pairs_words(self, ids: list[int], words: list[np.ndarray], vocabulary_size: int,
                              config: BuildConfig, progress: bool) -> dict:
        settings = config.to_settings()
        workers = sorted(self.client.scheduler_info().get("workers", {}))
        n_shards = max(1, min(len(workers), len(ids)))
        bounds = np.linspace(0, len(ids), n_shards + 1).round().astype(int)
        futs = []
        token = f"shards-{time.monotonic_ns()}"
        for s in range(n_shards):
            a, b = bounds[s], bounds[s + 1]
            shard = words_payload(ids[a:b], [w[:, :1] for w in words[a:b]])
            where = [workers[s]] if workers else None
            [shard_f] = self.client.scatter([shard], workers=where, hash=False)
            self._futures.add(shard_f)
            for c in range(0, len(ids), self.query_chunk):
                q = words_payload(ids[c:c + self.query_chunk], words[c:c + self.query_chunk])
                futs.append(self.client.submit(retrieve_words_task, f"{token}-{s}", shard_f, vocabulary_size,
                                               settings, q, pure=False, workers=where,
                                               allow_other_workers=where is None))
        self._futures.update(futs)
        per_query: dict[int, list] = {}
        for fut in _completed(futs):
            r = fut.result()
            self._futures.discard(fut)
            self.stats["retrieval"].add(len(r["hits"]), r)
            for iid, hits in r["hits"]:
                per_query.setdefault(iid, []).append(hits)
        del futs
        self.client.run(clear_worker_cache)
        self._futures.clear()
        pairs: dict[tuple[int, int], float] = {}
        for iid in sorted(per_query):
            for jid, votes in merge_top(per_query[iid], config.top_k):
                key = (min(iid, jid), max(iid, jid))
                pairs[key] = max(pairs.get(key, 0.0), votes)  # order-free
        return pairs

    # stage 2 (kd-tree builds)
    def candidate_pairs(self, ids: list[int], features: list[Features], mean: np.ndarray,
                        projection: np.ndarray, config: BuildConfig, progress: bool) -> dict:
        settings = config.to_settings()
        [payload] = self.client.scatter([index_payload(ids, features, mean, projection)], broadcast=True,
                                        hash=False)
        self._futures.add(payload)
        chunks = [list(range(s, min(s + self.query_chunk, len(ids)))) for s in range(0, len(ids), self.query_chunk)]
        futs = [self.client.submit(retrieve_task, payload.key, payload, settings, c, pure=False) for c in chunks]
        self._futures.update(futs)
        pairs: dict[tuple[int, int], float] = {}
        for fut in _completed(futs):
            r = fut.result()
            self._futures.discard(fut)
            self.stats["retrieval"].add(len(r["hits"]), r)
            for iid, hits in r["hits"]:
                for jid, votes in hits:
                    key = (min(iid, jid), max(iid, jid))
                    pairs[key] = max(pairs.get(key, 0.0), votes)  # order-free
        self._futures.discard(payload)
        del payload, futs
        self.client.run(clear_worker_cache)
        return pairs

    # stage 3
    def verify_pairs(self, todo: list[tuple[int, int, int, float]], by_id: dict[int, Features],
                     config: BuildConfig):
        if not todo:
            return
        settings = config.to_settings()
        needed = sorted({a for _, a, _, _ in todo} | {b for _, _, b, _ in todo})
        scattered = dict(zip(needed, self.client.scatter([features_to_arrays(by_id[i]) for i in needed],
                                                         hash=False)))
        self._futures.update(scattered.values())
        futs = []
        for s in range(0, len(todo), self.pair_chunk):
            chunk = [(a, b, votes) for _, a, b, votes in todo[s:s + self.pair_chunk]]
            cids = sorted({a for a, _, _ in chunk} | {b for _, b, _ in chunk})
            futs.append(self.client.submit(verify_task, chunk, cids, [scattered[i] for i in cids], settings,
                                           pure=False))
        self._futures.update(futs)
        done = _completed(futs)
        del futs  # a result is released once written
        for fut in done:
            r = fut.result()
            self._futures.discard(fut)
            self.stats["pair"].add(len(r["results"]), r)
            for res in r["results"]:
                yield _pair_result(res)
        self._futures.difference_update(scattered.values())

    def close(self) -> None:
        """Cancel whatever this build still has on the cluster (after an interruption)."""
        if self._futures:
            try:
                self.client.cancel(list(self._futures))
                self.client.run(clear_worker_cache)
            except Exception:  # noqa: BLE001 - the cluster may already be gone
                pass
            self._futures.clear()


# ------------------------------------------------------------------ the build

@dataclass(frozen=True)
class DistributedBuildReport(BuildReport):
    """A :class:`BuildReport` with the cluster's share: workers and, per stage, tasks and
    the seconds workers spent in them (summed over tasks: wall ``*_task_s`` and CPU
    ``*_task_cpu_s``; they differ when workers share cores)."""

    n_workers: int = 0
    image_tasks: int = 0
    image_task_s: float = 0.0
    image_task_cpu_s: float = 0.0
    retrieval_tasks: int = 0
    retrieval_task_s: float = 0.0
    retrieval_task_cpu_s: float = 0.0
    pair_tasks: int = 0
    pair_task_s: float = 0.0
    pair_task_cpu_s: float = 0.0


def start_local_cluster(workers: int):
    """``(cluster, client)``: a ``LocalCluster`` of ``workers`` single-threaded processes."""
    distributed = import_distributed()
    if int(workers) < 1:
        raise InputError(f"workers must be >= 1, got {workers}")
    cluster = distributed.LocalCluster(n_workers=int(workers), processes=True, threads_per_worker=1,
                                       dashboard_address=":0")
    client = distributed.Client(cluster)
    client.run(limit_threads)
    return cluster, client


def build_database_distributed(source, out_dir: str | Path, config: BuildConfig = BuildConfig(),
                               resume: bool = False, progress: bool = True,
                               callback: Callable[[str, int], None] | None = None, *,
                               workers: int | None = None, scheduler: str | None = None, client=None,
                               image_transport: str = "auto", query_chunk: int = 32,
                               pair_chunk: int = 16) -> DistributedBuildReport:
    """:func:`~relaynav.database.build.build_database` on a Dask cluster (module doc).

    Parameters
    ----------
    source, out_dir, config, resume, progress, callback
        As :func:`~relaynav.database.build.build_database`; the database is the same.
    workers : int, optional
        Start a ``LocalCluster`` of this many processes (one thread each), closed at the end.
    scheduler : str, optional
        Address of an existing scheduler (``tcp://host:8786``).
    client : distributed.Client, optional
        An existing client (left open).
    image_transport : {"auto", "bytes", "path", "render"}
        How images reach the workers (module doc); ``auto``: on a ``LocalCluster`` started
        here, paths for a folder source and rendering in the workers for a sweep; PNG bytes
        otherwise.
    query_chunk, pair_chunk : int
        Retrieval queries and pair verifications per task.

    Raises
    ------
    MissingDependencyError
        Dask is not installed.
    InputError
        Not exactly one of ``workers``, ``scheduler``, ``client``; a bad option.
    DatabaseError
        As :func:`~relaynav.database.build.build_database`.
    """
    if sum(x is not None for x in (workers, scheduler, client)) != 1:
        raise InputError("give exactly one of workers, scheduler or client, got "
                         f"workers={workers!r}, scheduler={scheduler!r}, client={client!r}")
    if image_transport not in IMAGE_TRANSPORTS:
        raise InputError(f"image_transport must be one of {IMAGE_TRANSPORTS}, got {image_transport!r}")
    distributed = import_distributed()
    cluster = None
    own_client = client is None
    if workers is not None:
        cluster, client = start_local_cluster(workers)
    elif scheduler is not None:
        try:
            client = distributed.Client(scheduler)
        except (OSError, TimeoutError) as exc:
            raise InputError(f"cannot connect to the Dask scheduler {scheduler!r}: {exc}") from None
    if image_transport == "auto":
        local = cluster is not None
        image_transport = ("path" if local and isinstance(source, FolderSource) else
                           "render" if local and isinstance(source, SweepSource) else "bytes")
    try:
        engine = DaskEngine(client, image_transport, query_chunk=query_chunk, pair_chunk=pair_chunk)
        rep = run_build(source, out_dir, config, resume, progress, callback, engine)
        st = engine.stats
        return DistributedBuildReport(
            **{f.name: getattr(rep, f.name) for f in fields(BuildReport)}, n_workers=engine.n_workers,
            image_tasks=st["image"].tasks, image_task_s=st["image"].seconds,
            image_task_cpu_s=st["image"].cpu_seconds, retrieval_tasks=st["retrieval"].tasks,
            retrieval_task_s=st["retrieval"].seconds, retrieval_task_cpu_s=st["retrieval"].cpu_seconds,
            pair_tasks=st["pair"].tasks, pair_task_s=st["pair"].seconds, pair_task_cpu_s=st["pair"].cpu_seconds)
    finally:
        if own_client:
            client.close()
        if cluster is not None:
            cluster.close()
