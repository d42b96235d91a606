"""Building an image database: acquire images, extract features, index, match, graph.

:func:`build_database` runs five stages, each resumable:

1. **images** (one unit per image: row, keypoints, descriptors and vocabulary words; the
   PNG is written first, atomically, so a row never points at a missing or partial
   file). The words (:meth:`~relaynav.database.index.Vocabulary.nearest_words`) are the
   inverted file's entry for the image: the index is built as the images are added;
2. **index**: every image is retrieved against the inverted file of all images
   (:class:`~relaynav.database.index.InvertedIndex`, from the stored words: no
   descriptor is read); a build with ``IndexConfig.method = "kdtree"`` fits the PCA
   projection and queries a cKDTree over every descriptor instead (the schema-1 way);
3. **pairs**: each image is matched only with its ``top_k`` retrieved images (at most
   ``top_k * n_images`` pairs, not ``n^2/2``), each verified by
   :func:`relaynav.features.match_features` (homography of the dominant plane), one unit
   per pair (tried pairs are recorded, verified or not, so a resumed build does not
   redo them);
4. **graph**: an edge for every verified pair with at least ``min_inliers`` inliers,
   weight ``1 / n_inliers``, written together with ``build_state = complete``; then the
   WAL is checkpointed into the one database file;
5. **localization**: the finished database localized once with its camera's K
   (:func:`localize_built_database`; a query, which localizes only its start and goal,
   does it on first use for a database built before or with another K).

Commits: units are written in batches of ``commit_every`` per transaction (WAL mode,
``synchronous = NORMAL``: see :mod:`relaynav.database.store`). A kill or Ctrl-C loses at
most the open batch, whose units the resumed build recomputes, identically; an input
that fails (an exception: an image file damaged since it was read) first commits the
whole units before it. Either way the database is left valid, in state ``building``,
and resumable. A new build never writes into a directory that holds a database
(:func:`existing_build`, :func:`refuse_existing`) unless asked to replace it
(``overwrite``, :func:`remove_database`).

Determinism: the sweep poses come from the seed, rendering and feature extraction are
deterministic, the projection is fitted on all descriptors in id order, the pairs are
verified in pair-id order with a fixed RNG seed, and nothing time-dependent is stored:
a resumed build gives the same tables as an uninterrupted one.

The stages' computations are pure functions (:func:`image_unit`, :func:`verify_pair`,
:func:`candidate_pairs`) run by an engine (:class:`SerialEngine` here, one unit after the
other; :class:`relaynav.database.distributed.DaskEngine` on a Dask cluster); whatever the
engine, :func:`run_build` alone writes the database, in the same transactions and order.

Edge weight ``w = 1 / n_inliers`` (the paper: "inversely proportional to the number of
matched image features"): a path's cost is the sum of its links' ``1/n``, so Dijkstra
prefers few links (each costs at least ``1/n_max``) and avoids weak ones (one link of 30
inliers costs as much as ten of 300); a chain's worst link, which limits the servo, is
what this penalizes most.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import sqlite3
import time
from collections import deque
from contextlib import contextmanager
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from relaynav.database.index import (
    LEGACY_INDEX_SETTINGS, IndexConfig, InvertedIndex, RetrievalIndex, Vocabulary, default_vocabulary,
    fit_projection,
)
from relaynav.database.schema import CONFIG_PLANAR, IMAGES_DIRNAME, SCHEMA_VERSION, pair_id_from_image_ids
from relaynav.database.sources import (  # noqa: F401  (FolderSource, SweepSource: re-exported)
    FolderSource, SourceImage, SweepSource, format_skipped,
)
from relaynav.database.store import DatabaseStore, ImageRecord, TwoViewGeometry, db_file
from relaynav.errors import DatabaseError, DegenerateGeometryError, InputError
from relaynav.features import (
    FeatureConfig, Features, MatchConfig, Whitening, default_whitening, extract_features, match_features,
)

log = logging.getLogger(__name__)

#: Units (images, pairs) per transaction of a build's writer.
COMMIT_EVERY = 64


#: Feature settings added after schema v1's first builds, with the values those builds used
#: (then fixed in the code): a database built before stores none of them and must be
#: queried as it was built, not with today's defaults.
LEGACY_FEATURE_SETTINGS = {"subpix_iterations": 10, "subpix_epsilon": 0.02}


@dataclass(frozen=True)
class BuildConfig:
    """Parameters of a build (all stored in the ``settings`` table).

    Attributes
    ----------
    feature : FeatureConfig
        Features of the database images and of the queries (800 keypoints by default:
        ~200 inliers between overlapping 320x240 views, 30 ms per pair verified).
    match : MatchConfig
        Pair verification; ``match.min_inliers`` is also the graph's edge threshold.
    index : IndexConfig
        Retrieval.
    top_k : int
        Retrieved images matched per database image.
    """

    feature: FeatureConfig = field(default_factory=lambda: FeatureConfig(max_keypoints=800))
    match: MatchConfig = field(default_factory=lambda: MatchConfig(min_inliers=30))
    index: IndexConfig = field(default_factory=IndexConfig)
    top_k: int = 8

    def __post_init__(self) -> None:
        if self.top_k < 1:
            raise InputError(f"top_k must be >= 1, got {self.top_k}")

    @property
    def min_inliers(self) -> int:
        return self.match.min_inliers

    def to_settings(self) -> dict:
        """JSON-able dict of every field."""
        return {"feature": asdict(self.feature), "match": asdict(self.match),
                "index": asdict(self.index), "top_k": self.top_k}

    @classmethod
    def from_settings(cls, s: dict) -> "BuildConfig":
        try:
            feat = dict(s["feature"])
            feat["descriptor_level_offsets"] = tuple(feat["descriptor_level_offsets"])
            for key, legacy in LEGACY_FEATURE_SETTINGS.items():
                feat.setdefault(key, legacy)
            index = dict(s["index"])
            for key, legacy in LEGACY_INDEX_SETTINGS.items():
                index.setdefault(key, legacy)
            return cls(feature=FeatureConfig(**feat), match=MatchConfig(**s["match"]),
                       index=IndexConfig(**index), top_k=int(s["top_k"]))
        except (KeyError, TypeError, ValueError) as exc:
            raise DatabaseError(f"build settings are incomplete or invalid: {exc!r}") from None




# ------------------------------------------------------------------------- the build

@dataclass(frozen=True)
class BuildReport:
    """What a (possibly resumed) build did. Times in seconds."""

    db_dir: Path
    n_images: int
    n_images_added: int
    n_pairs_tried: int
    n_pairs_added: int
    n_pairs_verified: int
    n_edges: int
    time_images_s: float
    time_index_s: float
    time_pairs_s: float
    time_total_s: float
    skipped: tuple = ()   # (name, reason) of the source's unreadable files, left out
    # CPU seconds of this process (all its threads: on a machine shared with other jobs
    # the wall times above also count theirs); a distributed build's workers are not in them
    cpu_images_s: float = 0.0
    cpu_index_s: float = 0.0
    cpu_pairs_s: float = 0.0
    cpu_total_s: float = 0.0


#: ``meta`` key of a sweep's scene file (absent for a built-in scene): where a resume finds it.
SCENE_FILE_META = "sweep_scene_file"


@dataclass(frozen=True)
class ExistingBuild:
    """What a database directory already holds (:func:`existing_build`).

    ``state``: ``"complete"`` (the graph is written), ``"unfinished"`` (interrupted or
    failed: resumable), ``"not started"`` (the file exists but its build settings were
    never committed). ``settings``: the stored build settings ({} when not started);
    ``scene_file``: a sweep's scene file, if not a built-in scene.
    """

    db_dir: Path
    state: str
    n_images: int
    n_pairs_tried: int
    settings: dict
    scene_file: str | None

    def summary(self) -> str:
        if self.state == "complete":
            return f"a finished database of {self.n_images} images"
        if self.state == "unfinished":
            return f"an unfinished build ({self.n_images} images, {self.n_pairs_tried} pairs tried so far)"
        return "a build interrupted before its settings were stored (nothing to resume)"


def existing_build(db_dir: str | Path) -> ExistingBuild | None:
    """The build in ``db_dir``, or None when it holds no database file."""
    db_dir = Path(db_dir)
    if not db_file(db_dir).is_file():
        return None
    with DatabaseStore(db_dir) as st:
        settings = st.settings()
        state = st.get_meta("build_state")
        return ExistingBuild(
            db_dir, "not started" if not settings else "complete" if state == "complete" else "unfinished",
            st.count("images"), st.count("matches"), settings, st.get_meta(SCENE_FILE_META))


def refuse_existing(db_dir, existing: ExistingBuild) -> None:
    """Raise the :class:`DatabaseError` of a new build asked where a database exists
    (it is never clobbered): what it holds and which option to use."""
    how = ("pass --overwrite to replace it" if existing.state == "complete" else
           f"continue it with `relaynav build-db --out {db_dir} --resume` (its stored settings are used), "
           "pass --overwrite to start again" if existing.state == "unfinished" else "pass --overwrite to start again")
    raise DatabaseError(f"{db_dir} already holds a database, {existing.summary()}: {how}, or choose another --out")


def remove_database(db_dir: str | Path) -> None:
    """Delete the database in ``db_dir``: its SQLite file (and WAL files) and ``images/``.

    Nothing else of the directory is touched; a directory without a database file is
    left as it is (raises :class:`DatabaseError`: it may be anything).
    """
    import shutil

    db_dir = Path(db_dir)
    path = db_file(db_dir)
    if not path.is_file():
        raise DatabaseError(f"{db_dir} holds no image database ({path.name} not found): nothing to overwrite")
    # the images first: a database file without its images is still a database to overwrite
    if (db_dir / IMAGES_DIRNAME).is_dir():
        shutil.rmtree(db_dir / IMAGES_DIRNAME)
    for suffix in ("-wal", "-shm", "-journal"):
        side = path.with_name(path.name + suffix)
        if side.exists():
            side.unlink()
    path.unlink()


def _flatten(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def encode_png(bgr: np.ndarray, what: str = "image") -> bytes:
    """PNG bytes of a BGR uint8 (H, W, 3) image (OpenCV's encoder, default settings)."""
    ok, buf = cv2.imencode(".png", bgr)
    if not ok:
        raise DatabaseError(f"cannot encode {what} as PNG")
    return buf.tobytes()


def decode_png(data: bytes, what: str = "image") -> np.ndarray:
    """BGR uint8 (H, W, 3) pixels of PNG bytes (what ``cv2.imread`` gives for the file)."""
    bgr = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise DatabaseError(f"cannot decode {what} as PNG")
    return bgr


def _write_bytes_atomic(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def _progress(iterable, enabled: bool, **kw):
    if not enabled:
        return iterable
    from tqdm import tqdm

    return tqdm(iterable, **kw)


def image_name(image_id: int) -> str:
    """Relative path of image ``image_id``'s PNG: ``images/000001.png``."""
    return f"{IMAGES_DIRNAME}/{image_id:06d}.png"


def stored_name(image_id: int, source: str) -> str:
    """Relative path of the stored PNG copy: a sweep view's ``images/000001.png``; a user's
    image keeps its own relative path and name (``images/sub/IMG_7.png``; a non-PNG file's
    copy adds ``.png``: ``images/scan.pgm.png``), so no two files collide."""
    if source.startswith("sweep:"):
        return image_name(image_id)
    rel = source.replace("\\", "/")
    return f"{IMAGES_DIRNAME}/{rel if rel.lower().endswith('.png') else rel + '.png'}"


def candidate_pairs(index, image_ids, features, top_k: int,
                    progress: bool = False) -> dict[tuple[int, int], float]:
    """``{(id1, id2): votes}`` (id1 < id2): each image with its ``top_k`` retrieved images.

    ``index``: a :class:`RetrievalIndex` or :class:`InvertedIndex`; ``features``: what
    its ``retrieve`` takes for each image (features, or words). A pair found from both
    sides keeps the larger vote count. At most ``top_k * n`` pairs.
    """
    pairs: dict[tuple[int, int], float] = {}
    for iid, f in _progress(list(zip(image_ids, features)), progress, desc="retrieval", unit="img"):
        for jid, votes in index.retrieve(f, top_k, exclude_image_id=iid):
            key = (min(iid, jid), max(iid, jid))
            pairs[key] = max(pairs.get(key, 0.0), votes)
    return pairs


@dataclass(frozen=True, eq=False)
class ImageUnit:
    """One image ready to be stored (stage 1's unit of work, whatever computed it).

    ``png`` is the exact file content written to ``images/``; ``features`` were extracted
    from its decoded pixels; ``words`` (n, w) are their vocabulary words, nearest first
    (None for a kd-tree build).
    """

    image_id: int
    png: bytes
    width: int
    height: int
    K: np.ndarray
    K_source: str
    source: str
    T_world_cam: np.ndarray | None
    features: Features
    words: np.ndarray | None = None


@dataclass(frozen=True, eq=False)
class PairResult:
    """One tried pair (stage 3's unit of work): verified (``geometry``) or rejected."""

    image_id1: int
    image_id2: int
    votes: float
    n_candidates: int
    geometry: TwoViewGeometry | None
    message: str


def image_words(features: Features, vocabulary: Vocabulary | None, index: IndexConfig) -> np.ndarray | None:
    """(n, query_words) words of an image's descriptors (None without a vocabulary)."""
    if vocabulary is None or index.method != "vocabulary":
        return None
    if len(features) == 0:
        return np.zeros((0, index.query_words), np.int64)
    return vocabulary.nearest_words(features.descriptors, index.query_words)


def png_pixels(png: bytes, bgr: np.ndarray | None = None, what: str = "image") -> np.ndarray:
    """The pixels of ``png`` as stored: ``bgr`` itself when it is the uint8 (H, W, 3) image
    the PNG was encoded from (PNG is lossless: decoding gives it back, 1.7 ms of a 320x240
    view saved), else the decoded PNG."""
    if bgr is not None and bgr.dtype == np.uint8 and bgr.ndim == 3 and bgr.shape[2] == 3:
        return bgr
    return decode_png(png, what)


def image_unit(image_id: int, png: bytes, config: BuildConfig, whitening: Whitening,
               vocabulary: Vocabulary | None, K: np.ndarray, K_source: str, source: str,
               T_world_cam: np.ndarray | None, bgr: np.ndarray | None = None) -> ImageUnit:
    """Extract the features of the image ``png`` stores (``bgr``: the pixels it was encoded
    from, if at hand, :func:`png_pixels`) and their words: the pure part of stage 1."""
    bgr = png_pixels(png, bgr, image_name(image_id))  # features of exactly what is stored
    feats = extract_features(bgr, config.feature, whitening)
    return ImageUnit(image_id, png, bgr.shape[1], bgr.shape[0], K, K_source, source, T_world_cam, feats,
                     image_words(feats, vocabulary, config.index))


def verify_pair(image_id1: int, image_id2: int, votes: float, fa: Features, fb: Features,
                config: MatchConfig) -> PairResult:
    """Match and verify one pair (``image_id1 < image_id2``): the pure part of stage 3.

    RANSAC is seeded with ``config.seed`` before each estimation, so the result depends
    on the two feature sets and the config only (not on which pairs ran before).
    """
    try:
        m = match_features(fa, fb, config)
    except DegenerateGeometryError as exc:
        return PairResult(image_id1, image_id2, votes, 0, None, str(exc))
    geo = TwoViewGeometry(image_id1, image_id2, m.inlier_pairs, m.H_b_a, CONFIG_PLANAR, m.rms_error_px)
    return PairResult(image_id1, image_id2, votes, m.n_candidates, geo, "")


#: Threads of :class:`SerialEngine` (the cores of this machine, at most 4).
BUILD_THREADS = max(1, min(4, os.cpu_count() or 1))


def _encode_and_extract(image_id: int, img: SourceImage, config: BuildConfig, whitening: Whitening,
                        vocabulary: Vocabulary | None) -> ImageUnit:
    png = encode_png(img.bgr, image_name(image_id))
    return image_unit(image_id, png, config, whitening, vocabulary, img.K, img.K_source, img.source,
                      img.T_world_cam, bgr=img.bgr)


def _verify_item(item: tuple, by_id: dict, config: MatchConfig) -> PairResult:
    _, a, b, votes = item
    return verify_pair(a, b, votes, by_id[a], by_id[b], config)


class SerialEngine:
    """Computes the three stages in this process (the default engine).

    ``threads`` > 1: the images are rendered or read in the calling thread (a simulator
    belongs to the thread that made it) and encoded and extracted on ``threads`` threads,
    while the next ones render; pairs are verified on ``threads`` threads. Units are
    handed over in their order, and each depends on its inputs only (OpenCV's RNG is
    per thread and reseeded before each estimation), so the database is the same for
    any ``threads``. NumPy, SciPy and OpenCV release the GIL in the heavy parts.

    The engine protocol of :func:`run_build`: ``image_units`` yields an
    :class:`ImageUnit` per index of ``todo``, IN THAT ORDER; ``candidate_pairs`` (kd-tree
    builds) and ``candidate_pairs_words`` (vocabulary builds) return ``{(id1, id2):
    votes}``; ``verify_pairs`` yields a :class:`PairResult` per pair, in any order;
    ``close`` releases what the engine holds (called once, also on errors).
    """

    def __init__(self, threads: int = BUILD_THREADS):
        if int(threads) < 1:
            raise InputError(f"threads must be >= 1, got {threads}")
        self.threads = int(threads)
        self._pool: ThreadPoolExecutor | None = None

    def _executor(self) -> ThreadPoolExecutor:
        if self._pool is None:
            self._pool = ThreadPoolExecutor(self.threads, thread_name_prefix="relaynav-build")
        return self._pool

    def _ordered(self, submit_all):
        """Yield the results of the futures ``submit_all`` yields, in that order, with
        at most ``2 * threads`` in flight."""
        window: deque = deque()
        try:
            for fut in submit_all:
                window.append(fut)
                if len(window) >= 2 * self.threads:
                    yield window.popleft().result()
        except Exception:
            # an input that fails (an image file damaged since the scan): the units before
            # it are stored first, so the failed build keeps all it did
            while window:
                yield window.popleft().result()
            raise
        while window:
            yield window.popleft().result()

    def image_units(self, source, todo: list[int], config: BuildConfig, whitening: Whitening,
                    vocabulary: Vocabulary | None = None):
        if self.threads == 1:
            for i in todo:
                yield _encode_and_extract(i + 1, source.get(i), config, whitening, vocabulary)
            return
        pool = self._executor()
        yield from self._ordered(pool.submit(_encode_and_extract, i + 1, source.get(i), config, whitening,
                                             vocabulary) for i in todo)

    def candidate_pairs_words(self, ids: list[int], words: list[np.ndarray], vocabulary_size: int,
                              config: BuildConfig, progress: bool) -> dict:
        index = InvertedIndex(vocabulary_size, config.index)
        index.add_many(ids, words)
        return candidate_pairs(index, ids, words, config.top_k, progress)

    def candidate_pairs(self, ids: list[int], features: list[Features], mean: np.ndarray,
                        projection: np.ndarray, config: BuildConfig, progress: bool) -> dict:
        index = RetrievalIndex(ids, features, config.index, mean=mean, projection=projection)
        return candidate_pairs(index, ids, features, config.top_k, progress)

    def verify_pairs(self, todo: list[tuple[int, int, int, float]], by_id: dict[int, Features],
                     config: BuildConfig):
        if self.threads == 1:
            for item in todo:
                yield _verify_item(item, by_id, config.match)
            return
        pool = self._executor()
        yield from self._ordered(pool.submit(_verify_item, item, by_id, config.match) for item in todo)

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None


def _store_image(store: DatabaseStore, out_dir: Path, u: ImageUnit) -> None:
    """PNG (atomically) then its row, keypoints and descriptors (one transaction)."""
    name = stored_name(u.image_id, u.source)
    (out_dir / name).parent.mkdir(parents=True, exist_ok=True)
    _write_bytes_atomic(out_dir / name, u.png)
    cid = store.add_camera(u.width, u.height, u.K, u.K_source)
    store.add_image(ImageRecord(u.image_id, name, u.width, u.height, cid, u.source,
                                hashlib.sha256(u.png).hexdigest(), u.T_world_cam), u.features, u.words)


@contextmanager
def _keep_done_on_failure(store: DatabaseStore):
    """Inside a batch: when an input fails (an exception, not an interrupt), commit the
    whole units written before it, so that the failed build keeps what it did (a unit
    whose own writes failed was rolled back with the batch by the store)."""
    try:
        yield
    except Exception:
        try:
            store.commit()
        except sqlite3.Error:
            pass  # the original error is the one to report
        raise


def localize_built_database(out_dir: str | Path) -> None:
    """Stage 5: localize the finished database once with each of its cameras' K (spec
    section 8; :meth:`~relaynav.database.query.ImageDatabase.localization`), so that a
    query localizes only its start and goal. A database that cannot be localized is still a
    valid database (a query says why it finds no chain): the reason is logged, not raised."""
    from relaynav.database.query import ImageDatabase

    with ImageDatabase.open(out_dir) as db:
        for K in db.cameras.values():
            try:
                db.localization(K)
            except DatabaseError as exc:
                log.warning("%s: not localized with K = %s (%s); a query will say why it finds no chain",
                            out_dir, np.round(K, 2).tolist(), exc)


def build_database(source, out_dir: str | Path, config: BuildConfig = BuildConfig(), resume: bool = False,
                   progress: bool = True, callback: Callable[[str, int], None] | None = None,
                   commit_every: int = COMMIT_EVERY, threads: int = BUILD_THREADS,
                   overwrite: bool = False) -> BuildReport:
    """Build (or resume building) an image database in ``out_dir`` (see module doc).

    Parameters
    ----------
    source : SweepSource or FolderSource
        Where the images come from.
    out_dir : path
        Database directory (created); holds ``database.sqlite`` and ``images/``.
    config : BuildConfig
    resume : bool
        Continue an interrupted build in ``out_dir`` (its settings must equal these).
    progress : bool
        tqdm progress bars on stderr.
    callback : callable, optional
        ``callback(stage, k)`` after each committed unit (stage ``"image"`` or ``"pair"``,
        ``k`` = units committed in this run); for progress reporting and tests. So that
        ``k`` units are durable when it runs, a callback makes every unit its own commit.
    commit_every : int
        Units (images, pairs) per transaction without a callback.
    threads : int
        Threads of the engine (:class:`SerialEngine`; the database does not depend on it).
    overwrite : bool
        Replace the database ``out_dir`` holds (finished or not) by a new build
        (:func:`remove_database`); not with ``resume``.

    Raises
    ------
    InputError
        The source has fewer than 2 images (nothing is created), ``resume`` with ``overwrite``.
    DatabaseError
        ``out_dir`` already holds a database and neither ``resume`` nor ``overwrite`` is
        given; settings differ from the interrupted build's; the database cannot be written.

    See Also
    --------
    relaynav.database.distributed.build_database_distributed : the same build, its
        stages computed on a Dask cluster (same database).
    """
    if overwrite:
        if resume:
            raise InputError("resume and overwrite exclude each other: resume continues the database, "
                             "overwrite replaces it")
        if db_file(out_dir).is_file():
            remove_database(out_dir)
    return run_build(source, out_dir, config, resume, progress, callback, SerialEngine(threads), commit_every)


def run_build(source, out_dir: str | Path, config: BuildConfig, resume: bool, progress: bool,
              callback: Callable[[str, int], None] | None, engine, commit_every: int = COMMIT_EVERY
              ) -> BuildReport:
    """:func:`build_database` with the stages computed by ``engine`` (see
    :class:`SerialEngine`); this process alone writes the database, in batches of
    ``commit_every`` units (1 with a callback), in the same order whatever the engine:
    images by id, pairs as they come (their rows do not depend on the order), then the
    graph."""
    t0, c0 = time.perf_counter(), time.process_time()
    if int(commit_every) < 1:
        raise InputError(f"commit_every must be >= 1, got {commit_every}")
    every = 1 if callback is not None else int(commit_every)
    out_dir = Path(out_dir)
    try:
        if len(source) < 2:  # before anything is created: no half-built database is left
            describe = getattr(source, "describe", None)
            raise InputError(f"a database needs at least 2 images, "
                             f"{describe() if describe else 'the source'} has {len(source)}")
        existing = existing_build(out_dir)
        if existing is not None and not resume:
            refuse_existing(out_dir, existing)
        settings = json.loads(json.dumps(
            {"build": config.to_settings(), "source": source.settings(), "schema_version": SCHEMA_VERSION}))
        whitening = default_whitening()
        vocabulary = default_vocabulary() if config.index.method == "vocabulary" else None
        (out_dir / IMAGES_DIRNAME).mkdir(parents=True, exist_ok=True)
        store = DatabaseStore(out_dir, create=True)
    except BaseException:
        engine.close()
        source.close()
        raise
    try:
        old = store.settings()
        if old and old != settings:
            fo, fn = _flatten(old), _flatten(settings)
            diff = [f"{k}: stored {fo.get(k)!r}, asked {fn.get(k)!r}" for k in sorted(set(fo) | set(fn))
                    if fo.get(k) != fn.get(k)]
            raise DatabaseError(f"cannot resume {out_dir}: its build settings differ ({'; '.join(diff)})")
        if not old:  # settings last: their presence means the set-up committed
            scene_file = getattr(source, "scene_file", None)
            if scene_file is not None:
                store.set_meta(SCENE_FILE_META, scene_file)
            store.write_whitening(whitening)
            if vocabulary is not None:
                store.write_array("vocabulary", vocabulary.to_array())
            store.set_meta("build_state", "building")
            store.write_settings(settings)
        stored_wh = store.read_whitening()
        if not (np.array_equal(stored_wh.W, whitening.W) and np.array_equal(stored_wh.mean, whitening.mean)):
            raise DatabaseError(f"cannot resume {out_dir}: it was built with another whitening")
        if vocabulary is not None:
            stored_voc = store.read_array("vocabulary").astype(np.float32)
            if not np.array_equal(stored_voc, vocabulary.centroids):
                raise DatabaseError(f"cannot resume {out_dir}: it was built with another vocabulary "
                                    f"({len(stored_voc)} words stored, {vocabulary.size} in this relaynav)")

        # 1. images
        t_img, c_img = time.perf_counter(), time.process_time()
        have = set(store.image_ids())
        name_of = getattr(source, "name", None)
        if name_of is not None and have:
            # a folder whose readable files changed would shift the ids: refuse, do not mix
            for rec in store.read_images():
                now = name_of(rec.image_id - 1) if rec.image_id <= len(source) else None
                if now != rec.source:
                    raise DatabaseError(f"cannot resume {out_dir}: its image {rec.image_id} is {rec.source}, "
                                        f"the folder's image {rec.image_id} is now {now or '(none)'}; the folder "
                                        "changed since the build began: pass --overwrite to build it anew")
        todo = [i for i in range(len(source)) if i + 1 not in have]
        added = 0
        try:
            units = engine.image_units(source, todo, config, whitening, vocabulary)
            with store.batch(), _keep_done_on_failure(store):
                for u in _progress(units, progress, desc="images", unit="img", total=len(todo)):
                    _store_image(store, out_dir, u)
                    added += 1
                    if added % every == 0:
                        store.commit()
                        if callback is not None:
                            callback("image", added)
        finally:
            source.close()
        t_img, c_img = time.perf_counter() - t_img, time.process_time() - c_img

        # 2. index
        t_idx, c_idx = time.perf_counter(), time.process_time()
        ids = store.image_ids()
        if len(ids) < 2:
            raise DatabaseError(f"a database needs at least 2 images, only {len(ids)} of the source's "
                                f"{len(source)} were stored in {out_dir}")
        if vocabulary is not None:
            words = dict(store.iter_words())
            if sorted(words) != ids:
                raise DatabaseError(f"{out_dir}: {len(ids) - len(words)} image(s) have no words in image_words")
            pairs = engine.candidate_pairs_words(ids, [words[i] for i in ids], vocabulary.size, config, progress)
            del words
            feats_all = [store.read_features(i) for i in ids]
        else:
            feats_all = [store.read_features(i) for i in ids]
            mean, projection = fit_projection(np.concatenate([f.descriptors for f in feats_all]),
                                              config.index.n_components)
            store.write_array("index_mean", mean)
            store.write_array("index_projection", projection)
            pairs = engine.candidate_pairs(ids, feats_all, mean, projection, config, progress)
        t_idx, c_idx = time.perf_counter() - t_idx, time.process_time() - c_idx

        # 3. pairs
        t_pairs, c_pairs = time.perf_counter(), time.process_time()
        tried = store.tried_pairs()
        by_id = dict(zip(ids, feats_all))
        todo_pairs = sorted((pair_id_from_image_ids(a, b), a, b, votes) for (a, b), votes in pairs.items()
                            if pair_id_from_image_ids(a, b) not in tried)
        n_added = 0
        results = engine.verify_pairs(todo_pairs, by_id, config)
        with store.batch(), _keep_done_on_failure(store):
            for r in _progress(results, progress, desc="pairs", unit="pair", total=len(todo_pairs)):
                store.add_pair_result(r.image_id1, r.image_id2, r.votes, r.n_candidates, r.geometry, r.message)
                n_added += 1
                if n_added % every == 0:
                    store.commit()
                    if callback is not None:
                        callback("pair", n_added)
        t_pairs, c_pairs = time.perf_counter() - t_pairs, time.process_time() - c_pairs

        # 4. graph
        edges = [(a, b, n, 1.0 / n) for a, b, n in store.verified_pairs() if n >= config.min_inliers]
        store.write_graph_edges(edges)
        store.finish_writing()
        localize_built_database(out_dir)
        return BuildReport(out_dir, len(ids), added, store.count("matches"), n_added,
                           store.count("two_view_geometries"), len(edges), t_img, t_idx, t_pairs,
                           time.perf_counter() - t0, tuple(getattr(source, "skipped", ())),
                           c_img, c_idx, c_pairs, time.process_time() - c0)
    finally:
        try:
            engine.close()
        finally:
            store.close()
