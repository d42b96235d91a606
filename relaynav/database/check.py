"""``db info`` and ``db info --check``: summary and integrity check of a database.

:func:`database_info` reads counts, graph components and settings without decoding the
big blobs. :func:`check_database` decodes EVERY blob (dtype, size, crc32), checks the
cross-table invariants (one keypoint per descriptor row, inlier indices within the
keypoints, graph edges backed by verified pairs) and every image file (present, sha256,
decodable, size as stored), and returns the problems found instead of raising.
"""

from __future__ import annotations

import hashlib
import sqlite3
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import networkx as nx
import numpy as np

from relaynav.database.schema import BLOB_DTYPES, SCHEMA_VERSION, blob_to_array, image_ids_from_pair_id
from relaynav.database.store import DatabaseStore
from relaynav.errors import DatabaseError


@dataclass(frozen=True)
class DatabaseInfo:
    """Summary of a database (``relaynav db info``)."""

    db_dir: Path
    schema_version: int
    build_state: str
    n_images: int
    n_cameras: int
    n_keypoints: int
    n_pairs_tried: int
    n_pairs_verified: int
    n_edges: int
    component_sizes: tuple
    settings: dict = field(default_factory=dict)

    def lines(self) -> list[str]:
        comps = self.component_sizes
        shown = ", ".join(map(str, comps[:10])) + (" ..." if len(comps) > 10 else "")
        s = self.settings
        out = [f"database       {self.db_dir}",
               f"schema         {self.schema_version} (this relaynav reads <= {SCHEMA_VERSION})",
               f"build state    {self.build_state}",
               f"images         {self.n_images} ({self.n_cameras} camera(s)), {self.n_keypoints} keypoints",
               f"pairs          {self.n_pairs_tried} tried, {self.n_pairs_verified} verified",
               f"graph          {self.n_edges} edges, {len(comps)} component(s) of size {shown}"]
        for key in ("source", "build"):
            if key in s:
                out.append(f"{key:<14} {s[key]}")
        return out


def database_info(db_dir: str | Path) -> DatabaseInfo:
    """Counts, graph components and settings (raises :class:`DatabaseError` if unreadable)."""
    with DatabaseStore(db_dir) as st:
        try:
            g = nx.Graph()
            g.add_nodes_from(st.image_ids())
            g.add_edges_from((a, b) for a, b, _, _ in st.read_graph_edges())
            n_kp = int(st.conn.execute("SELECT COALESCE(SUM(rows), 0) FROM keypoints").fetchone()[0])
        except sqlite3.DatabaseError as exc:
            raise DatabaseError(f"{db_dir}: {exc}") from None
        return DatabaseInfo(
            db_dir=Path(db_dir), schema_version=int(st.get_meta("schema_version", "0")),
            build_state=st.get_meta("build_state", "unknown"), n_images=st.count("images"),
            n_cameras=st.count("cameras"), n_keypoints=n_kp, n_pairs_tried=st.count("matches"),
            n_pairs_verified=st.count("two_view_geometries"), n_edges=st.count("graph_edges"),
            component_sizes=tuple(sorted((len(c) for c in nx.connected_components(g)), reverse=True)),
            settings=st.settings())


def _decode(problems: list, what: str, data, dtype, rows, cols, crc, expected):
    try:
        return blob_to_array(data, dtype, rows, cols, crc, what, expected)
    except DatabaseError as exc:
        problems.append(f"corrupt blob: {exc}")
        return None


def check_database(db_dir: str | Path) -> list[str]:
    """Every problem found in a database (empty list: all good). Never raises on damage."""
    db_dir = Path(db_dir)
    problems: list[str] = []
    try:
        st = DatabaseStore(db_dir)
    except DatabaseError as exc:
        return [str(exc)]
    try:
        c = st.conn
        try:
            res = c.execute("PRAGMA integrity_check").fetchall()
            if [r[0] for r in res] != ["ok"]:
                problems.append(f"sqlite integrity_check: {'; '.join(r[0] for r in res[:5])}")
        except sqlite3.DatabaseError as exc:
            return [f"sqlite: {exc}"]
        if st.get_meta("build_state") != "complete":
            problems.append(f"build incomplete (state {st.get_meta('build_state')!r}): resume it")
        try:
            for row in c.execute("SELECT camera_id, rows, cols, dtype, data, crc32 FROM cameras"):
                _decode(problems, f"cameras[{row[0]}].K", row[4], row[3], row[1], row[2], row[5],
                        BLOB_DTYPES["cameras.data"])
            for name, r, cc, dt, data, crc in c.execute("SELECT name, rows, cols, dtype, data, crc32 FROM arrays"):
                _decode(problems, f"arrays[{name}]", data, dt, r, cc, crc, BLOB_DTYPES["arrays.data"])
            n_kp = {}
            for iid, name, w, h, sha, pr, pc, pdt, pdata, pcrc in c.execute(
                    "SELECT image_id, name, width, height, file_sha256, pose_rows, pose_cols, pose_dtype, "
                    "pose_data, pose_crc32 FROM images ORDER BY image_id"):
                if pdata is not None:
                    _decode(problems, f"images[{iid}].pose", pdata, pdt, pr, pc, pcrc, BLOB_DTYPES["images.pose_data"])
                path = db_dir / name
                if not path.is_file():
                    problems.append(f"missing image file: image {iid} -> {path}")
                    continue
                raw = path.read_bytes()
                if hashlib.sha256(raw).hexdigest() != sha:
                    problems.append(f"image file changed: image {iid} -> {path} (sha256 differs)")
                img = cv2.imdecode(np.frombuffer(raw, np.uint8), cv2.IMREAD_COLOR)
                if img is None:
                    problems.append(f"unreadable image file: image {iid} -> {path}")
                elif img.shape[:2] != (h, w):
                    problems.append(f"image {iid}: file is {img.shape[1]}x{img.shape[0]}, stored {w}x{h}")
            for table, key in (("keypoints", "keypoints.data"), ("descriptors", "descriptors.data")):
                for iid, r, cc, dt, data, crc in c.execute(f"SELECT image_id, rows, cols, dtype, data, crc32 FROM {table}"):
                    a = _decode(problems, f"{table}[{iid}]", data, dt, r, cc, crc, BLOB_DTYPES[key])
                    if a is not None:
                        if table == "keypoints":
                            n_kp[iid] = len(a)
                        elif n_kp.get(iid, len(a)) != len(a):
                            problems.append(f"image {iid}: {n_kp[iid]} keypoints but {len(a)} descriptors")
            ids = {r[0] for r in c.execute("SELECT image_id FROM images")}
            tables = ["keypoints", "descriptors"]
            if st.schema_version >= 2 and "vocabulary" in {r[0] for r in c.execute("SELECT name FROM arrays")}:
                tables.append("image_words")
                n_words = int(c.execute("SELECT rows FROM arrays WHERE name = 'vocabulary'").fetchone()[0])
                for iid, r, cc, dt, data, crc in c.execute(
                        "SELECT image_id, rows, cols, dtype, data, crc32 FROM image_words"):
                    a = _decode(problems, f"image_words[{iid}]", data, dt, r, cc, crc, BLOB_DTYPES["image_words.data"])
                    if a is not None and n_kp.get(iid, len(a)) != len(a):
                        problems.append(f"image {iid}: {n_kp[iid]} keypoints but {len(a)} rows of words")
                    if a is not None and len(a) and int(a.max()) >= n_words:
                        problems.append(f"image_words[{iid}]: word {int(a.max())} beyond the {n_words}-word vocabulary")
            for table in tables:
                have = {r[0] for r in c.execute(f"SELECT image_id FROM {table}")}
                for iid in sorted(ids - have):
                    problems.append(f"image {iid} has no {table}")
            verified = set()
            for pid, r, cc, dt, data, crc, hdt, hdata, hcrc in c.execute(
                    "SELECT pair_id, rows, cols, dtype, data, crc32, H_dtype, H, H_crc32 FROM two_view_geometries"):
                a_id, b_id = image_ids_from_pair_id(pid)
                verified.add(pid)
                p = _decode(problems, f"two_view_geometries[{a_id},{b_id}]", data, dt, r, cc, crc,
                            BLOB_DTYPES["two_view_geometries.data"])
                _decode(problems, f"two_view_geometries[{a_id},{b_id}].H", hdata, hdt, 3, 3, hcrc,
                        BLOB_DTYPES["two_view_geometries.H"])
                if p is not None and len(p) and (a_id in n_kp and p[:, 0].max() >= n_kp[a_id]
                                                 or b_id in n_kp and p[:, 1].max() >= n_kp[b_id]):
                    problems.append(f"two_view_geometries[{a_id},{b_id}]: inlier index beyond the keypoints")
            for pid, a_id, b_id in c.execute("SELECT pair_id, image_id1, image_id2 FROM graph_edges"):
                if pid not in verified:
                    problems.append(f"graph edge ({a_id}, {b_id}) has no verified geometry")
        except sqlite3.DatabaseError as exc:
            problems.append(f"sqlite: {exc}")
    finally:
        st.close()
    return problems
