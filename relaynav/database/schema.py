"""The SQLite schema of an image database: one SQL constant per table, blob helpers, pair ids.

The contract is written out in ``docs/database-schema.md``; this module is its code.

- Arrays are stored as raw little-endian, C-order (row-major) blobs beside ``rows``,
  ``cols``, ``dtype`` and ``crc32`` columns (:func:`array_to_blob`, :func:`blob_to_array`);
  never pickled. The dtype of each table's blob is fixed (:data:`BLOB_DTYPES`) and
  checked on read.
- Pair ids as COLMAP: ``pair_id = 2147483647 * min(id1, id2) + max(id1, id2)``
  (:func:`pair_id_from_image_ids`, :func:`image_ids_from_pair_id`); ``image_id1 <
  image_id2`` in every pair row, and stored geometry maps image 1 to image 2.
- The schema version is ``PRAGMA user_version`` and ``meta.schema_version``; a database
  with a newer version is refused by :func:`check_schema_version`.
- Pixel convention: ``(u, v)`` = (column, row), centre of the top-left pixel at (0, 0)
  (OpenCV; COLMAP uses (0.5, 0.5): add 0.5 when exporting).
"""

from __future__ import annotations

import sqlite3
import zlib

import numpy as np

from relaynav.errors import DatabaseError

#: Version of the layout below; bump it on any change, and teach the reader the old one.
#: 2: ``image_words`` (the inverted file's words) and ``arrays.vocabulary``; schema-1
#: databases are still read (their retrieval is the kd-tree voting they were built with).
#: 3: ``localizations``, ``image_poses``, ``edge_checks`` (the database localized once,
#: :mod:`relaynav.database.localization`); a schema-2 database gets them on first use.
SCHEMA_VERSION = 3

#: Oldest schema that a build resumes or a localization is stored into: schema 3 only adds
#: tables to schema 2, so a schema-2 file is upgraded in place by adding them.
MIN_WRITABLE_SCHEMA_VERSION = 2

#: Oldest schema this relaynav reads.
MIN_SCHEMA_VERSION = 1

#: Largest image id (COLMAP's bound: pair ids must fit in a signed 64-bit integer).
MAX_IMAGE_ID = 2147483647

#: File name of the SQLite database inside a database directory.
DB_FILENAME = "database.sqlite"

#: Sub-directory (relative to the database directory) holding the PNG images.
IMAGES_DIRNAME = "images"

#: ``two_view_geometries.config`` values (COLMAP's numbering).
CONFIG_UNDEFINED, CONFIG_DEGENERATE, CONFIG_PLANAR = 0, 1, 4

CREATE_META = """CREATE TABLE IF NOT EXISTS meta (
    key   TEXT PRIMARY KEY NOT NULL,
    value TEXT NOT NULL)"""

CREATE_SETTINGS = """CREATE TABLE IF NOT EXISTS settings (
    key   TEXT PRIMARY KEY NOT NULL,
    value TEXT NOT NULL)"""  # JSON-encoded values

CREATE_CAMERAS = """CREATE TABLE IF NOT EXISTS cameras (
    camera_id INTEGER PRIMARY KEY NOT NULL,
    width     INTEGER NOT NULL CHECK (width > 0),
    height    INTEGER NOT NULL CHECK (height > 0),
    K_source  TEXT NOT NULL,
    rows      INTEGER NOT NULL CHECK (rows = 3),
    cols      INTEGER NOT NULL CHECK (cols = 3),
    dtype     TEXT NOT NULL,
    data      BLOB NOT NULL,
    crc32     INTEGER NOT NULL)"""

CREATE_IMAGES = """CREATE TABLE IF NOT EXISTS images (
    image_id    INTEGER PRIMARY KEY NOT NULL CHECK (image_id BETWEEN 1 AND 2147483647),
    name        TEXT NOT NULL UNIQUE,
    width       INTEGER NOT NULL CHECK (width > 0),
    height      INTEGER NOT NULL CHECK (height > 0),
    camera_id   INTEGER NOT NULL REFERENCES cameras(camera_id),
    source      TEXT NOT NULL,
    file_sha256 TEXT NOT NULL,
    pose_rows   INTEGER,
    pose_cols   INTEGER,
    pose_dtype  TEXT,
    pose_data   BLOB,
    pose_crc32  INTEGER,
    CHECK ((pose_data IS NULL) = (pose_rows IS NULL)))"""

CREATE_KEYPOINTS = """CREATE TABLE IF NOT EXISTS keypoints (
    image_id INTEGER PRIMARY KEY NOT NULL REFERENCES images(image_id) ON DELETE CASCADE,
    rows     INTEGER NOT NULL CHECK (rows >= 0),
    cols     INTEGER NOT NULL CHECK (cols = 4),
    dtype    TEXT NOT NULL,
    data     BLOB NOT NULL,
    crc32    INTEGER NOT NULL)"""

CREATE_DESCRIPTORS = """CREATE TABLE IF NOT EXISTS descriptors (
    image_id INTEGER PRIMARY KEY NOT NULL REFERENCES images(image_id) ON DELETE CASCADE,
    rows     INTEGER NOT NULL CHECK (rows >= 0),
    cols     INTEGER NOT NULL CHECK (cols > 0),
    dtype    TEXT NOT NULL,
    data     BLOB NOT NULL,
    crc32    INTEGER NOT NULL)"""

CREATE_IMAGE_WORDS = """CREATE TABLE IF NOT EXISTS image_words (
    image_id INTEGER PRIMARY KEY NOT NULL REFERENCES images(image_id) ON DELETE CASCADE,
    rows     INTEGER NOT NULL CHECK (rows >= 0),
    cols     INTEGER NOT NULL CHECK (cols > 0),
    dtype    TEXT NOT NULL,
    data     BLOB NOT NULL,
    crc32    INTEGER NOT NULL)"""  # (n, w) nearest words of each descriptor, nearest first

CREATE_MATCHES = """CREATE TABLE IF NOT EXISTS matches (
    pair_id         INTEGER PRIMARY KEY NOT NULL,
    image_id1       INTEGER NOT NULL REFERENCES images(image_id) ON DELETE CASCADE,
    image_id2       INTEGER NOT NULL REFERENCES images(image_id) ON DELETE CASCADE,
    retrieval_votes REAL NOT NULL,
    n_candidates    INTEGER NOT NULL CHECK (n_candidates >= 0),
    status          TEXT NOT NULL CHECK (status IN ('verified', 'rejected')),
    message         TEXT NOT NULL,
    CHECK (image_id1 < image_id2))"""

CREATE_TWO_VIEW_GEOMETRIES = """CREATE TABLE IF NOT EXISTS two_view_geometries (
    pair_id    INTEGER PRIMARY KEY NOT NULL REFERENCES matches(pair_id) ON DELETE CASCADE,
    rows       INTEGER NOT NULL CHECK (rows >= 0),
    cols       INTEGER NOT NULL CHECK (cols = 2),
    dtype      TEXT NOT NULL,
    data       BLOB NOT NULL,
    crc32      INTEGER NOT NULL,
    config     INTEGER NOT NULL,
    H_dtype    TEXT NOT NULL,
    H          BLOB NOT NULL,
    H_crc32    INTEGER NOT NULL,
    rms_px     REAL NOT NULL)"""

CREATE_GRAPH_EDGES = """CREATE TABLE IF NOT EXISTS graph_edges (
    pair_id   INTEGER PRIMARY KEY NOT NULL REFERENCES two_view_geometries(pair_id) ON DELETE CASCADE,
    image_id1 INTEGER NOT NULL,
    image_id2 INTEGER NOT NULL,
    n_inliers INTEGER NOT NULL CHECK (n_inliers > 0),
    weight    REAL NOT NULL CHECK (weight > 0),
    CHECK (image_id1 < image_id2))"""

CREATE_ARRAYS = """CREATE TABLE IF NOT EXISTS arrays (
    name  TEXT PRIMARY KEY NOT NULL,
    rows  INTEGER NOT NULL,
    cols  INTEGER NOT NULL,
    dtype TEXT NOT NULL,
    data  BLOB NOT NULL,
    crc32 INTEGER NOT NULL)"""  # whitening_mean, whitening_W, vocabulary; schema 1: index_mean, index_projection

CREATE_LOCALIZATIONS = """CREATE TABLE IF NOT EXISTS localizations (
    localization_id INTEGER PRIMARY KEY NOT NULL,
    K_rows     INTEGER NOT NULL CHECK (K_rows = 3),
    K_cols     INTEGER NOT NULL CHECK (K_cols = 3),
    K_dtype    TEXT NOT NULL,
    K_data     BLOB NOT NULL,
    K_crc32    INTEGER NOT NULL,
    bound_px   REAL NOT NULL CHECK (bound_px > 0),
    link_cost  REAL NOT NULL CHECK (link_cost >= 0),
    n_images   INTEGER NOT NULL,
    n_localized INTEGER NOT NULL,
    message    TEXT NOT NULL)"""  # one per intrinsics K the database was localized with

CREATE_IMAGE_POSES = """CREATE TABLE IF NOT EXISTS image_poses (
    localization_id INTEGER NOT NULL REFERENCES localizations(localization_id) ON DELETE CASCADE,
    image_id      INTEGER NOT NULL REFERENCES images(image_id) ON DELETE CASCADE,
    reference_id  INTEGER NOT NULL,
    parent_id     INTEGER,
    hops          INTEGER NOT NULL CHECK (hops >= 0),
    path_error_px REAL NOT NULL,
    rows          INTEGER NOT NULL CHECK (rows = 5),
    cols          INTEGER NOT NULL CHECK (cols = 3),
    dtype         TEXT NOT NULL,
    data          BLOB NOT NULL,
    crc32         INTEGER NOT NULL,
    PRIMARY KEY (localization_id, image_id),
    CHECK ((parent_id IS NULL) = (hops = 0)))"""  # (5, 3): R_cam_ref rows 0-2, b_cam_ref row 3, normal_ref row 4

CREATE_EDGE_CHECKS = """CREATE TABLE IF NOT EXISTS edge_checks (
    localization_id INTEGER NOT NULL REFERENCES localizations(localization_id) ON DELETE CASCADE,
    pair_id      INTEGER NOT NULL REFERENCES graph_edges(pair_id) ON DELETE CASCADE,
    error_max_px REAL NOT NULL,
    error_rms_px REAL NOT NULL,
    consistent   INTEGER NOT NULL CHECK (consistent IN (0, 1)),
    PRIMARY KEY (localization_id, pair_id))"""

CREATE_LOCALIZATION = (CREATE_LOCALIZATIONS, CREATE_IMAGE_POSES, CREATE_EDGE_CHECKS)

CREATE_ALL = (CREATE_META, CREATE_SETTINGS, CREATE_CAMERAS, CREATE_IMAGES, CREATE_KEYPOINTS,
              CREATE_DESCRIPTORS, CREATE_IMAGE_WORDS, CREATE_MATCHES, CREATE_TWO_VIEW_GEOMETRIES, CREATE_GRAPH_EDGES,
              CREATE_ARRAYS) + CREATE_LOCALIZATION

#: Tables in dependency order (for dumps and comparisons).
TABLES = ("meta", "settings", "cameras", "images", "keypoints", "descriptors", "image_words", "matches",
          "two_view_geometries", "graph_edges", "arrays", "localizations", "image_poses", "edge_checks")

#: The fixed dtype of each blob (little-endian numpy strings).
BLOB_DTYPES = {
    "cameras.data": "<f8",             # K (3, 3)
    "images.pose_data": "<f8",         # T_world_cam (4, 4), ground truth, evaluation only
    "keypoints.data": "<f8",           # (n, 4): u_px, v_px, scale, level
    "descriptors.data": "<f4",         # (n, d) whitened invariants
    "image_words.data": "<u4",         # (n, w) vocabulary words of each descriptor, nearest first
    "two_view_geometries.data": "<u4",  # (m, 2) keypoint indices in image 1, image 2
    "two_view_geometries.H": "<f8",    # (3, 3) x_2 ~ H x_1
    "arrays.data": "<f8",
    "localizations.K_data": "<f8",     # (3, 3) the K the database was localized with
    "image_poses.data": "<f8",         # (5, 3): R_cam_ref (3 rows), b_cam_ref (over d_ref), normal_ref
}


def array_to_blob(array: np.ndarray, dtype: str) -> tuple[int, int, str, bytes, int]:
    """``(rows, cols, dtype, bytes, crc32)`` of a 1-D or 2-D array cast to ``dtype``.

    The bytes are the little-endian, row-major layout; a 1-D array is stored as
    ``(n, 1)``. ``crc32`` is ``zlib.crc32`` of the bytes.
    """
    a = np.asarray(array)
    if a.ndim == 1:
        a = a.reshape(-1, 1)
    if a.ndim != 2:
        raise DatabaseError(f"only 1-D or 2-D arrays are stored, got shape {a.shape}")
    data = np.ascontiguousarray(a, dtype=np.dtype(dtype)).tobytes()
    return int(a.shape[0]), int(a.shape[1]), dtype, data, zlib.crc32(data)


def blob_to_array(data: bytes, dtype: str, rows: int, cols: int, crc32: int | None = None,
                  what: str = "blob", expected_dtype: str | None = None) -> np.ndarray:
    """Decode a blob written by :func:`array_to_blob` into a (rows, cols) array.

    Raises :class:`DatabaseError` naming ``what`` if the dtype is not the expected one,
    the size does not match ``rows * cols``, or the checksum differs.
    """
    if expected_dtype is not None and dtype != expected_dtype:
        raise DatabaseError(f"{what}: dtype {dtype!r}, expected {expected_dtype!r}")
    try:
        dt = np.dtype(dtype)
    except TypeError:
        raise DatabaseError(f"{what}: unknown dtype {dtype!r}") from None
    if data is None:
        raise DatabaseError(f"{what}: blob is NULL")
    data = bytes(data)
    if rows is None or cols is None or rows < 0 or cols < 0 or len(data) != rows * cols * dt.itemsize:
        raise DatabaseError(f"{what}: {len(data)} bytes for shape ({rows}, {cols}) of {dtype} "
                            f"(expected {0 if rows is None or cols is None else rows * cols * dt.itemsize})")
    if crc32 is not None and zlib.crc32(data) != crc32:
        raise DatabaseError(f"{what}: checksum mismatch (stored crc32 {crc32}, data {zlib.crc32(data)})")
    return np.frombuffer(data, dtype=dt).reshape(rows, cols).astype(dt.newbyteorder("="))


def pair_id_from_image_ids(image_id1: int, image_id2: int) -> int:
    """COLMAP's ``2147483647 * min + max`` (integer arithmetic)."""
    a, b = int(image_id1), int(image_id2)
    if a == b:
        raise DatabaseError(f"a pair needs two different images, got {a} twice")
    if a > b:
        a, b = b, a
    return MAX_IMAGE_ID * a + b


def image_ids_from_pair_id(pair_id: int) -> tuple[int, int]:
    """Inverse of :func:`pair_id_from_image_ids`: ``(smaller id, larger id)``."""
    pair_id = int(pair_id)
    b = pair_id % MAX_IMAGE_ID
    a = (pair_id - b) // MAX_IMAGE_ID
    return a, b


def create_schema(conn: sqlite3.Connection, path: str = "database") -> None:
    """Create every table (idempotent) and stamp the schema version, in one transaction.

    Raises :class:`DatabaseError` for a database older than schema 2 (it is read, never
    written: a build is not resumed across schema versions). A schema-2 database is
    upgraded in place: schema 3 only adds tables (:func:`upgrade_schema`).
    """
    version = int(conn.execute("PRAGMA user_version").fetchone()[0])
    if 0 < version < MIN_WRITABLE_SCHEMA_VERSION:
        raise DatabaseError(f"{path} has schema version {version}, older than this relaynav writes "
                            f"({SCHEMA_VERSION}): it can be queried, not resumed; rebuild it into a new --out")
    if 0 < version < SCHEMA_VERSION:
        upgrade_schema(conn, path)
    with conn:
        for sql in CREATE_ALL:
            conn.execute(sql)
        conn.execute("INSERT OR IGNORE INTO meta (key, value) VALUES ('schema_version', ?)",
                     (str(SCHEMA_VERSION),))
        conn.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")


def upgrade_schema(conn: sqlite3.Connection, path: str = "database") -> int:
    """Add the tables of schema 3 to a schema-2 database and stamp it 3, in one transaction
    (nothing else changes). Returns the version after; a schema-1 database is left as it is
    (returns 1: its localization is then not stored)."""
    version = check_schema_version(conn, path)
    if version >= SCHEMA_VERSION or version < MIN_WRITABLE_SCHEMA_VERSION:
        return version
    with conn:
        for sql in CREATE_LOCALIZATION:
            conn.execute(sql)
        conn.execute("INSERT OR REPLACE INTO meta (key, value) VALUES ('schema_version', ?)", (str(SCHEMA_VERSION),))
        conn.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")
    return SCHEMA_VERSION


def check_schema_version(conn: sqlite3.Connection, path: str = "database") -> int:
    """Return the schema version, or raise :class:`DatabaseError` if it is newer/unknown."""
    try:
        version = int(conn.execute("PRAGMA user_version").fetchone()[0])
    except sqlite3.DatabaseError as exc:
        raise DatabaseError(f"{path} is not a readable SQLite database: {exc}") from None
    if version > SCHEMA_VERSION:
        raise DatabaseError(f"{path} has schema version {version}, newer than this relaynav "
                            f"supports ({SCHEMA_VERSION}): upgrade relaynav")
    if version < MIN_SCHEMA_VERSION:
        raise DatabaseError(f"{path} has no relaynav schema (user_version {version}): "
                            "not an image database, or a build that never started")
    return version
