"""Low-level reads and writes of the database tables (see :mod:`relaynav.database.schema`).

:class:`DatabaseStore` wraps one ``sqlite3`` connection. Writers take the values of one
logical unit (an image with its keypoints, descriptors and words; a tried pair with its
geometry) and write them together, so that a build killed at any point leaves only whole
units behind: each unit is its own transaction, or, inside :meth:`DatabaseStore.batch`,
units accumulate in one transaction that :meth:`DatabaseStore.commit` ends (a unit that
fails rolls the open batch back, so a batch too is all or nothing). A writer opens the
file in WAL mode with ``synchronous = NORMAL`` (a commit appends to the WAL file without
waiting for the disk; still crash-consistent: a crash loses at most the last commits,
never a unit's half) and :meth:`DatabaseStore.finish_writing` checkpoints it back into
the single file and returns to the rollback journal, so a finished database is one file
again. Readers decode blobs with their fixed dtype and checksum and raise
:class:`~relaynav.errors.DatabaseError` on anything malformed.
"""

from __future__ import annotations

import json
import sqlite3
from dataclasses import dataclass
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from relaynav.database.schema import (
    BLOB_DTYPES, DB_FILENAME, array_to_blob, blob_to_array, check_schema_version, create_schema,
    image_ids_from_pair_id, pair_id_from_image_ids,
)
from relaynav.errors import DatabaseError
from relaynav.features import Features, Whitening


#: Localizations (one per intrinsics K) kept in a database; writing one more drops the oldest.
MAX_STORED_LOCALIZATIONS = 4


@dataclass(frozen=True, eq=False)
class ImageRecord:
    """One row of ``images``.

    ``name`` is the PNG path relative to the database directory; ``source`` where the
    image came from (``sweep:<index>`` or the user's relative path); ``T_world_cam``
    (4, 4) the ground-truth pose of a rendered image, EVALUATION ONLY (None otherwise).
    """

    image_id: int
    name: str
    width: int
    height: int
    camera_id: int
    source: str
    file_sha256: str
    T_world_cam: np.ndarray | None


@dataclass(frozen=True, eq=False)
class TwoViewGeometry:
    """One verified pair: ``x_2 ~ H_2_1 x_1`` with ``image_id1 < image_id2``.

    ``inlier_pairs`` (m, 2) int64: keypoint indices in image 1 and image 2.
    """

    image_id1: int
    image_id2: int
    inlier_pairs: np.ndarray
    H_2_1: np.ndarray
    config: int
    rms_px: float

    @property
    def n_inliers(self) -> int:
        return int(len(self.inlier_pairs))


def db_file(db_dir: str | Path) -> Path:
    """Path of the SQLite file inside a database directory."""
    return Path(db_dir) / DB_FILENAME


class DatabaseStore:
    """One connection to ``DB_DIR/database.sqlite`` with typed row readers and writers."""

    def __init__(self, db_dir: str | Path, create: bool = False):
        self.db_dir = Path(db_dir)
        path = db_file(self.db_dir)
        if not create and not path.is_file():
            raise DatabaseError(f"no image database at {self.db_dir} ({DB_FILENAME} not found)")
        if create:
            self.db_dir.mkdir(parents=True, exist_ok=True)
        self._batching = False
        try:
            # check_same_thread=False: a reader may be used by several threads of one
            # query, which serialize their calls (ImageDatabase's lock)
            self.conn = sqlite3.connect(str(path), check_same_thread=False)
            self.conn.execute("PRAGMA foreign_keys = ON")
            if create:
                create_schema(self.conn, str(path))
                self.conn.execute("PRAGMA journal_mode = WAL")
                self.conn.execute("PRAGMA synchronous = NORMAL")
            self.schema_version = check_schema_version(self.conn, str(path))
        except sqlite3.DatabaseError as exc:
            raise DatabaseError(f"{path} is not a readable SQLite database: {exc}") from None

    # -------------------------------------------------------------- transactions

    @contextmanager
    def _unit(self):
        """One logical unit of writes: its own transaction, or part of the open batch."""
        if not self._batching:
            with self.conn:
                yield
            return
        try:
            yield
        except BaseException:
            self.conn.rollback()  # the whole open batch: all or nothing
            raise

    @contextmanager
    def batch(self):
        """Units written inside share transactions, committed by :meth:`commit` (and at
        the end of the block if it exits normally; an exception rolls back what is not
        committed yet)."""
        self._batching = True
        try:
            yield self
            self.conn.commit()
        except BaseException:
            self.conn.rollback()
            raise
        finally:
            self._batching = False

    def commit(self) -> None:
        """Commit the units written since the last commit."""
        self.conn.commit()

    def finish_writing(self) -> None:
        """Checkpoint the WAL into the database file and leave WAL mode (one file again)."""
        self.conn.commit()
        self.conn.execute("PRAGMA wal_checkpoint(TRUNCATE)")
        self.conn.execute("PRAGMA journal_mode = DELETE")

    def close(self) -> None:
        self.conn.close()

    def __enter__(self) -> "DatabaseStore":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _q(self, sql: str, args: tuple = ()) -> list:
        try:
            return self.conn.execute(sql, args).fetchall()
        except sqlite3.DatabaseError as exc:
            raise DatabaseError(f"{db_file(self.db_dir)}: {exc}") from None

    # -------------------------------------------------------------- meta / settings

    def get_meta(self, key: str, default: str | None = None) -> str | None:
        rows = self._q("SELECT value FROM meta WHERE key = ?", (key,))
        return rows[0][0] if rows else default

    def set_meta(self, key: str, value: str) -> None:
        with self._unit():
            self.conn.execute("INSERT OR REPLACE INTO meta (key, value) VALUES (?, ?)", (key, value))

    def settings(self) -> dict:
        """All build settings, JSON-decoded."""
        try:
            return {k: json.loads(v) for k, v in self._q("SELECT key, value FROM settings ORDER BY key")}
        except json.JSONDecodeError as exc:
            raise DatabaseError(f"settings table holds invalid JSON: {exc}") from None

    def write_settings(self, settings: dict) -> None:
        with self._unit():
            for k, v in sorted(settings.items()):
                self.conn.execute("INSERT OR REPLACE INTO settings (key, value) VALUES (?, ?)",
                                  (k, json.dumps(v, sort_keys=True)))

    # -------------------------------------------------------------- arrays (whitening...)

    def write_array(self, name: str, array: np.ndarray) -> None:
        rows, cols, dt, data, crc = array_to_blob(array, BLOB_DTYPES["arrays.data"])
        with self._unit():
            self.conn.execute("INSERT OR REPLACE INTO arrays VALUES (?, ?, ?, ?, ?, ?)",
                              (name, rows, cols, dt, data, crc))

    def read_array(self, name: str) -> np.ndarray:
        rows = self._q("SELECT rows, cols, dtype, data, crc32 FROM arrays WHERE name = ?", (name,))
        if not rows:
            raise DatabaseError(f"array {name!r} missing from the database")
        r, c, dt, data, crc = rows[0]
        return blob_to_array(data, dt, r, c, crc, f"arrays[{name}]", BLOB_DTYPES["arrays.data"])

    def write_whitening(self, whitening: Whitening) -> None:
        arrs = whitening.to_arrays()
        self.write_array("whitening_mean", arrs["mean"])
        self.write_array("whitening_W", arrs["W"])

    def read_whitening(self) -> Whitening:
        return Whitening.from_arrays({"mean": self.read_array("whitening_mean").reshape(-1),
                                      "W": self.read_array("whitening_W")})

    # -------------------------------------------------------------- cameras

    def add_camera(self, width: int, height: int, K: np.ndarray, K_source: str) -> int:
        """Id of the camera with this size and K (inserted if new)."""
        r, c, dt, data, crc = array_to_blob(np.asarray(K, float).reshape(3, 3), BLOB_DTYPES["cameras.data"])
        for cid, w, h, blob in self._q("SELECT camera_id, width, height, data FROM cameras ORDER BY camera_id"):
            if (w, h) == (width, height) and bytes(blob) == data:
                return int(cid)
        with self._unit():
            cur = self.conn.execute(
                "INSERT INTO cameras (width, height, K_source, rows, cols, dtype, data, crc32) "
                "VALUES (?, ?, ?, ?, ?, ?, ?, ?)", (int(width), int(height), K_source, r, c, dt, data, crc))
        return int(cur.lastrowid)

    def read_cameras(self) -> dict[int, np.ndarray]:
        """``{camera_id: K (3, 3)}``."""
        out = {}
        for cid, r, c, dt, data, crc in self._q("SELECT camera_id, rows, cols, dtype, data, crc32 FROM cameras"):
            out[int(cid)] = blob_to_array(data, dt, r, c, crc, f"cameras[{cid}].K", BLOB_DTYPES["cameras.data"])
        return out

    # -------------------------------------------------------------- images + features

    def add_image(self, record: ImageRecord, features: Features, words: np.ndarray | None = None) -> None:
        """Insert an image row, its keypoints, descriptors and (n, w) words as ONE unit."""
        kp = np.column_stack([features.keypoints_px, features.scale, features.level.astype(np.float64)])
        kr, kc, kdt, kdata, kcrc = array_to_blob(kp.reshape(-1, 4), BLOB_DTYPES["keypoints.data"])
        desc = features.descriptors.reshape(len(features), -1)
        dr, dc, ddt, ddata, dcrc = array_to_blob(desc, BLOB_DTYPES["descriptors.data"])
        pose = (None,) * 5
        if record.T_world_cam is not None:
            pose = array_to_blob(np.asarray(record.T_world_cam, float).reshape(4, 4), BLOB_DTYPES["images.pose_data"])
        with self._unit():
            self.conn.execute(
                "INSERT INTO images (image_id, name, width, height, camera_id, source, file_sha256, "
                "pose_rows, pose_cols, pose_dtype, pose_data, pose_crc32) VALUES (?,?,?,?,?,?,?,?,?,?,?,?)",
                (record.image_id, record.name, record.width, record.height, record.camera_id,
                 record.source, record.file_sha256, *pose))
            self.conn.execute("INSERT INTO keypoints VALUES (?, ?, ?, ?, ?, ?)",
                              (record.image_id, kr, kc, kdt, kdata, kcrc))
            self.conn.execute("INSERT INTO descriptors VALUES (?, ?, ?, ?, ?, ?)",
                              (record.image_id, dr, max(dc, 1), ddt, ddata, dcrc))
            if words is not None:
                w = np.asarray(words).reshape(len(features), -1)
                wr, wc, wdt, wdata, wcrc = array_to_blob(w, BLOB_DTYPES["image_words.data"])
                self.conn.execute("INSERT INTO image_words VALUES (?, ?, ?, ?, ?, ?)",
                                  (record.image_id, wr, max(wc, 1), wdt, wdata, wcrc))

    def image_ids(self) -> list[int]:
        return [int(r[0]) for r in self._q("SELECT image_id FROM images ORDER BY image_id")]

    def read_images(self) -> list[ImageRecord]:
        out = []
        for row in self._q("SELECT image_id, name, width, height, camera_id, source, file_sha256, "
                           "pose_rows, pose_cols, pose_dtype, pose_data, pose_crc32 FROM images ORDER BY image_id"):
            iid, name, w, h, cid, src, sha, pr, pc, pdt, pdata, pcrc = row
            pose = None
            if pdata is not None:
                pose = blob_to_array(pdata, pdt, pr, pc, pcrc, f"images[{iid}].pose", BLOB_DTYPES["images.pose_data"])
                if pose.shape != (4, 4):
                    raise DatabaseError(f"images[{iid}].pose has shape {pose.shape}, expected (4, 4)")
            out.append(ImageRecord(int(iid), name, int(w), int(h), int(cid), src, sha, pose))
        return out

    def read_features(self, image_id: int) -> Features:
        """Features of one stored image (keypoints, scales, levels, descriptors)."""
        k = self._q("SELECT rows, cols, dtype, data, crc32 FROM keypoints WHERE image_id = ?", (image_id,))
        d = self._q("SELECT rows, cols, dtype, data, crc32 FROM descriptors WHERE image_id = ?", (image_id,))
        s = self._q("SELECT width, height FROM images WHERE image_id = ?", (image_id,))
        if not k or not d or not s:
            raise DatabaseError(f"image {image_id}: keypoints, descriptors or image row missing")
        kp = blob_to_array(k[0][3], k[0][2], k[0][0], k[0][1], k[0][4], f"keypoints[{image_id}]",
                           BLOB_DTYPES["keypoints.data"])
        desc = blob_to_array(d[0][3], d[0][2], d[0][0], d[0][1], d[0][4], f"descriptors[{image_id}]",
                             BLOB_DTYPES["descriptors.data"])
        if len(kp) != len(desc) or kp.shape[1] != 4:
            raise DatabaseError(f"image {image_id}: {len(kp)} keypoints (cols {kp.shape[1]}) but "
                                f"{len(desc)} descriptors")
        return Features(keypoints_px=kp[:, :2].copy(), descriptors=desc, level=kp[:, 3].astype(np.int64),
                        scale=kp[:, 2].copy(), image_size=(int(s[0][0]), int(s[0][1])))

    def read_keypoints(self, image_id: int) -> np.ndarray:
        """(n, 2) keypoint pixels of one stored image (no descriptors read)."""
        k = self._q("SELECT rows, cols, dtype, data, crc32 FROM keypoints WHERE image_id = ?", (image_id,))
        if not k:
            raise DatabaseError(f"image {image_id}: keypoints missing")
        kp = blob_to_array(k[0][3], k[0][2], k[0][0], k[0][1], k[0][4], f"keypoints[{image_id}]",
                           BLOB_DTYPES["keypoints.data"])
        return kp[:, :2].copy()

    def read_words(self, image_id: int) -> np.ndarray:
        """(n, w) int64 vocabulary words of one image's descriptors, nearest first."""
        r = self._q("SELECT rows, cols, dtype, data, crc32 FROM image_words WHERE image_id = ?", (image_id,))
        if not r:
            raise DatabaseError(f"image {image_id}: no words in image_words (schema {self.schema_version})")
        return blob_to_array(r[0][3], r[0][2], r[0][0], r[0][1], r[0][4], f"image_words[{image_id}]",
                             BLOB_DTYPES["image_words.data"]).astype(np.int64)

    def iter_words(self):
        """``(image_id, (n, w) int64 words)`` of every image, by id (one query)."""
        try:
            cur = self.conn.execute("SELECT image_id, rows, cols, dtype, data, crc32 FROM image_words "
                                    "ORDER BY image_id")
            for iid, r, c, dt, data, crc in cur:
                yield int(iid), blob_to_array(data, dt, r, c, crc, f"image_words[{iid}]",
                                              BLOB_DTYPES["image_words.data"]).astype(np.int64)
        except sqlite3.DatabaseError as exc:
            raise DatabaseError(f"{db_file(self.db_dir)}: {exc}") from None

    # -------------------------------------------------------------- matches / geometry

    def tried_pairs(self) -> set[int]:
        return {int(r[0]) for r in self._q("SELECT pair_id FROM matches")}

    def add_pair_result(self, image_id1: int, image_id2: int, votes: float, n_candidates: int,
                        geometry: TwoViewGeometry | None, message: str) -> None:
        """A tried pair (``matches``) and, if verified, its geometry, in ONE transaction."""
        if image_id1 >= image_id2:
            raise DatabaseError(f"pairs are stored smaller id first, got ({image_id1}, {image_id2})")
        pid = pair_id_from_image_ids(image_id1, image_id2)
        with self._unit():
            self.conn.execute("INSERT INTO matches VALUES (?, ?, ?, ?, ?, ?, ?)",
                              (pid, image_id1, image_id2, float(votes), int(n_candidates),
                               "verified" if geometry is not None else "rejected", message))
            if geometry is not None:
                r, c, dt, data, crc = array_to_blob(geometry.inlier_pairs.reshape(-1, 2),
                                                    BLOB_DTYPES["two_view_geometries.data"])
                _, _, hdt, hdata, hcrc = array_to_blob(geometry.H_2_1, BLOB_DTYPES["two_view_geometries.H"])
                self.conn.execute("INSERT INTO two_view_geometries VALUES (?,?,?,?,?,?,?,?,?,?,?)",
                                  (pid, r, c, dt, data, crc, int(geometry.config), hdt, hdata, hcrc,
                                   float(geometry.rms_px)))

    def read_two_view_geometry(self, image_id1: int, image_id2: int) -> TwoViewGeometry:
        """The stored geometry of a pair, oriented as asked (swapped and inverted if needed)."""
        a, b = sorted((int(image_id1), int(image_id2)))
        pid = pair_id_from_image_ids(a, b)
        rows = self._q("SELECT rows, cols, dtype, data, crc32, config, H_dtype, H, H_crc32, rms_px "
                       "FROM two_view_geometries WHERE pair_id = ?", (pid,))
        if not rows:
            raise DatabaseError(f"no verified geometry for images ({a}, {b})")
        r, c, dt, data, crc, config, hdt, hdata, hcrc, rms = rows[0]
        pairs = blob_to_array(data, dt, r, c, crc, f"two_view_geometries[{a},{b}]",
                              BLOB_DTYPES["two_view_geometries.data"]).astype(np.int64)
        H = blob_to_array(hdata, hdt, 3, 3, hcrc, f"two_view_geometries[{a},{b}].H",
                          BLOB_DTYPES["two_view_geometries.H"])
        if image_id1 > image_id2:
            return TwoViewGeometry(image_id1, image_id2, pairs[:, ::-1].copy(), np.linalg.inv(H), int(config), rms)
        return TwoViewGeometry(a, b, pairs, H, int(config), rms)

    def verified_pairs(self) -> list[tuple[int, int, int]]:
        """``(image_id1, image_id2, n_inliers)`` of every verified pair, by pair id."""
        out = []
        for pid, r in self._q("SELECT pair_id, rows FROM two_view_geometries ORDER BY pair_id"):
            a, b = image_ids_from_pair_id(pid)
            out.append((a, b, int(r)))
        return out

    # -------------------------------------------------------------- graph

    def write_graph_edges(self, edges: list[tuple[int, int, int, float]]) -> None:
        """Replace the graph edges ``(image_id1, image_id2, n_inliers, weight)`` and mark the
        build complete, in ONE transaction."""
        with self._unit():
            # a localization is a function of the graph: a new graph makes it stale
            self.conn.execute("DELETE FROM localizations")
            self.conn.execute("DELETE FROM graph_edges")
            for a, b, n, w in edges:
                self.conn.execute("INSERT INTO graph_edges VALUES (?, ?, ?, ?, ?)",
                                  (pair_id_from_image_ids(a, b), a, b, int(n), float(w)))
            self.conn.execute("INSERT OR REPLACE INTO meta (key, value) VALUES ('build_state', 'complete')")

    def read_graph_edges(self) -> list[tuple[int, int, int, float]]:
        return [(int(a), int(b), int(n), float(w)) for a, b, n, w in
                self._q("SELECT image_id1, image_id2, n_inliers, weight FROM graph_edges ORDER BY pair_id")]

    def iter_inlier_pairs(self, pairs):
        """``(image_id1, image_id2, (m, 2) int64 inlier keypoint indices)`` of the given
        verified pairs (``image_id1 < image_id2``), in one query."""
        want = {pair_id_from_image_ids(a, b) for a, b in pairs}
        try:
            cur = self.conn.execute("SELECT pair_id, rows, cols, dtype, data, crc32 FROM two_view_geometries "
                                    "ORDER BY pair_id")
            for pid, r, c, dt, data, crc in cur:
                if pid not in want:
                    continue
                a, b = image_ids_from_pair_id(pid)
                yield a, b, blob_to_array(data, dt, r, c, crc, f"two_view_geometries[{a},{b}]",
                                          BLOB_DTYPES["two_view_geometries.data"]).astype(np.int64)
        except sqlite3.DatabaseError as exc:
            raise DatabaseError(f"{db_file(self.db_dir)}: {exc}") from None

    # -------------------------------------------------------------- localization (schema 3)

    def has_localization_tables(self) -> bool:
        return bool(self._q("SELECT 1 FROM sqlite_master WHERE type = 'table' AND name = 'image_poses'"))

    def write_localization(self, loc) -> int:
        """Store a :class:`~relaynav.database.localization.DatabaseLocalization` (its K, every
        image pose, every edge check) as ONE unit; returns its ``localization_id``. A schema-2
        file gets the schema-3 tables first (:func:`~relaynav.database.schema.upgrade_schema`)."""
        from relaynav.database.schema import upgrade_schema

        self.schema_version = upgrade_schema(self.conn, str(db_file(self.db_dir)))
        if self.schema_version < 3:
            raise DatabaseError(f"{self.db_dir}: schema {self.schema_version} stores no localization")
        r, c, dt, data, crc = array_to_blob(np.asarray(loc.K, float).reshape(3, 3), BLOB_DTYPES["localizations.K_data"])
        with self._unit():
            # the write lock first (BEGIN IMMEDIATE), then look: two processes that localized
            # the same database at once store it once (the second finds the first's)
            if not self.conn.in_transaction:
                self.conn.execute("BEGIN IMMEDIATE")
            for lid, kdata in self.conn.execute("SELECT localization_id, K_data FROM localizations"):
                if bytes(kdata) == data:
                    return int(lid)
            cur = self.conn.execute(
                "INSERT INTO localizations (K_rows, K_cols, K_dtype, K_data, K_crc32, bound_px, link_cost, n_images, "
                "n_localized, message) VALUES (?,?,?,?,?,?,?,?,?,?)",
                (r, c, dt, data, crc, float(loc.bound_px), float(loc.link_cost), int(loc.n_images),
                 int(loc.n_localized), loc.message))
            lid = int(cur.lastrowid)
            for i, p in sorted(loc.poses.items()):
                arr = np.vstack([p.R_cam_ref, p.b_cam_ref, p.normal_ref])
                pr, pc, pdt, pdata, pcrc = array_to_blob(arr, BLOB_DTYPES["image_poses.data"])
                self.conn.execute("INSERT INTO image_poses VALUES (?,?,?,?,?,?,?,?,?,?,?)",
                                  (lid, int(i), int(p.reference_id), p.parent_id, int(p.hops),
                                   float(p.path_error_px), pr, pc, pdt, pdata, pcrc))
            # one localization per K; the oldest go beyond MAX_STORED_LOCALIZATIONS (a
            # study over many wrong Ks must not grow the file without bound)
            self.conn.execute("DELETE FROM localizations WHERE localization_id NOT IN (SELECT localization_id "
                              "FROM localizations ORDER BY localization_id DESC LIMIT ?)", (MAX_STORED_LOCALIZATIONS,))
            self.conn.executemany(
                "INSERT INTO edge_checks VALUES (?,?,?,?,?)",
                [(lid, pair_id_from_image_ids(a, b), float(min(e.error_max_px, 1e300)),
                  float(min(e.error_rms_px, 1e300)), int(e.consistent)) for (a, b), e in sorted(loc.edges.items())])
        return lid

    def read_localizations(self) -> list:
        """Every stored :class:`~relaynav.database.localization.DatabaseLocalization`, by id
        ([] for a database of schema < 3)."""
        from relaynav.database.localization import DatabaseLocalization, EdgeCheck, ImagePose

        if not self.has_localization_tables():
            return []
        n_images = self.count("images")
        out = []
        for lid, r, c, dt, data, crc, bound, cost, n_img, n_loc, msg in self._q(
                "SELECT localization_id, K_rows, K_cols, K_dtype, K_data, K_crc32, bound_px, link_cost, n_images, "
                "n_localized, message FROM localizations ORDER BY localization_id"):
            K = blob_to_array(data, dt, r, c, crc, f"localizations[{lid}].K", BLOB_DTYPES["localizations.K_data"])
            poses = {}
            for iid, ref, par, hops, err, pr, pc, pdt, pdata, pcrc in self._q(
                    "SELECT image_id, reference_id, parent_id, hops, path_error_px, rows, cols, dtype, data, crc32 "
                    "FROM image_poses WHERE localization_id = ?", (lid,)):
                a = blob_to_array(pdata, pdt, pr, pc, pcrc, f"image_poses[{lid},{iid}]", BLOB_DTYPES["image_poses.data"])
                poses[int(iid)] = ImagePose(int(iid), int(ref), None if par is None else int(par), int(hops),
                                            a[:3].copy(), a[3].copy(), a[4].copy(), float(err))
            if len(poses) != n_loc:
                raise DatabaseError(f"localizations[{lid}] records {n_loc} localized images, image_poses holds "
                                    f"{len(poses)}")
            edges = {}
            for pid, mx, rms, ok in self._q("SELECT pair_id, error_max_px, error_rms_px, consistent FROM edge_checks "
                                            "WHERE localization_id = ?", (lid,)):
                a, b = image_ids_from_pair_id(pid)
                edges[(a, b)] = EdgeCheck(a, b, float(mx), float(rms), bool(ok))
            out.append(DatabaseLocalization(K=K, bound_px=float(bound), link_cost=float(cost), poses=poses,
                                            edges=edges, n_images=int(n_img), localization_id=int(lid), message=msg))
            if n_img != n_images:
                raise DatabaseError(f"localizations[{lid}] was made for {n_img} images, the database holds {n_images}")
        return out

    def count(self, table: str) -> int:
        return int(self._q(f"SELECT COUNT(*) FROM {table}")[0][0])
