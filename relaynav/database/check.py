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
class CameraInfo:
    """One row of ``cameras``: image size (px), ``K`` (3, 3) px and where K came from
    (``user``, ``guess:vfov60``, ``simulator:<renderer>``)."""

    camera_id: int
    width: int
    height: int
    K: np.ndarray
    K_source: str

    def to_dict(self) -> dict:
        return {"camera_id": self.camera_id, "width": self.width, "height": self.height,
                "K": self.K.tolist(), "K_source": self.K_source}


@dataclass(frozen=True)
class DatabaseInfo:
    """Summary of a database (``relaynav db info``).

    ``state``: ``complete``, ``unfinished`` (interrupted or failed: resumable) or ``not
    started`` (no settings stored); ``build_state`` the raw ``meta`` value.
    ``calibration``: the stored self-calibration (``relaynav db calibrate``), or None.
    """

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
    cameras: tuple = ()
    calibration: object = None   # DatabaseCalibration | None

    @property
    def state(self) -> str:
        if not self.settings:
            return "not started"
        return "complete" if self.build_state == "complete" else "unfinished"

    def to_dict(self) -> dict:
        """JSON-able summary (``relaynav db info --json``)."""
        cal = self.calibration
        return {
            "db_dir": str(self.db_dir), "schema_version": self.schema_version, "state": self.state,
            "build_state": self.build_state,
            "resume": f"relaynav build-db --out {self.db_dir} --resume" if self.state == "unfinished" else None,
            "n_images": self.n_images, "n_keypoints": self.n_keypoints, "n_pairs_tried": self.n_pairs_tried,
            "n_pairs_verified": self.n_pairs_verified, "n_edges": self.n_edges,
            "component_sizes": list(self.component_sizes),
            "cameras": [c.to_dict() for c in self.cameras],
            "calibration": None if cal is None else {
                "K": cal.K.tolist(), "fx": cal.K[0, 0], "fy": cal.K[1, 1], "cx": cal.K[0, 2], "cy": cal.K[1, 2],
                "std_px": dict(zip(("fx", "fy", "cx", "cy"), map(float, cal.std_px))), "n_views": cal.n_views,
                "reference_image_id": cal.reference_image_id, "message": cal.message},
            "settings": self.settings,
        }

    def lines(self) -> list[str]:
        comps = self.component_sizes
        shown = ", ".join(map(str, comps[:10])) + (" ..." if len(comps) > 10 else "")
        state = {"complete": "complete",
                 "unfinished": f"unfinished ({self.build_state}): continue it with "
                               f"`relaynav build-db --out {self.db_dir} --resume`",
                 "not started": "not started (no build settings stored): build it anew with "
                                "relaynav build-db ... --overwrite"}[self.state]
        out = [f"database       {self.db_dir}",
               f"schema         {self.schema_version} (this relaynav reads <= {SCHEMA_VERSION})",
               f"state          {state}",
               f"images         {self.n_images} ({self.n_cameras} camera(s)), {self.n_keypoints} keypoints"]
        for k, c in enumerate(self.cameras[:5]):
            K = c.K
            out.append(f"{'cameras' if k == 0 else '':<14} {c.camera_id}: {c.width}x{c.height}  fx {K[0, 0]:.2f}  "
                       f"fy {K[1, 1]:.2f}  cx {K[0, 2]:.2f}  cy {K[1, 2]:.2f} px  (K from {_k_source(c.K_source)})")
        if len(self.cameras) > 5:
            out.append(f"{'':<14} ... and {len(self.cameras) - 5} more (relaynav db info --json)")
        cal = self.calibration
        if cal is None:
            out.append(f"calibrated K   none (relaynav db calibrate {self.db_dir})")
        else:
            K, s = cal.K, cal.std_px
            out.append(f"calibrated K   fx {K[0, 0]:.2f} +- {s[0]:.2f}  fy {K[1, 1]:.2f} +- {s[1]:.2f}  "
                       f"cx {K[0, 2]:.2f} +- {s[2]:.2f}  cy {K[1, 2]:.2f} +- {s[3]:.2f} px  "
                       f"(from {cal.n_views} views)")
        out += [f"pairs          {self.n_pairs_tried} tried, {self.n_pairs_verified} verified",
                f"graph          {self.n_edges} edges, {len(comps)} component(s) of size {shown}"]
        src = self.settings.get("source")
        if isinstance(src, dict):
            out.append(f"source         {_describe_source(src)}")
        build = self.settings.get("build")
        if isinstance(build, dict):
            out.append(f"build          {_describe_build(build)}")
        if self.settings:
            out.append("               (every setting: relaynav db info --json)")
        return out


def _k_source(K_source: str) -> str:
    if K_source == "user":
        return "the user (--K)"
    if K_source.startswith("guess:vfov"):
        return f"a guess: {K_source.split('vfov', 1)[1]} degree vertical field of view"
    if K_source.startswith("simulator:"):
        return f"the simulator ({K_source.split(':', 1)[1]} renderer)"
    return K_source


def _describe_source(src: dict) -> str:
    kind = src.get("kind")
    if kind == "sweep":
        return (f"sweep of the scene {src.get('scene')}: {src.get('count')} views, seed {src.get('seed')}, "
                f"{src.get('width')}x{src.get('height')} px")
    if kind == "folder":
        K = src.get("K")
        k = ("K given: fx,fy,cx,cy " + ",".join(f"{v:g}" for v in (K[0][0], K[1][1], K[0][2], K[1][2]))
             if K else "K guessed (60 degree vertical field of view)")
        return f"image folder {src.get('folder')}: {src.get('count')} readable images, {k}"
    return ", ".join(f"{k} {v}" for k, v in sorted(src.items()))


def _describe_build(build: dict) -> str:
    feat, match, index = build.get("feature", {}), build.get("match", {}), build.get("index", {})
    parts = [f"top-k {build.get('top_k')}", f"min inliers {match.get('min_inliers')}",
             f"max keypoints {feat.get('max_keypoints')}",
             f"retrieval {index.get('method', 'kdtree')}" + (", semi-local" if index.get("semi_local") else "")]
    return ", ".join(parts)


def database_info(db_dir: str | Path) -> DatabaseInfo:
    """Counts, graph components, cameras, calibration and settings (raises
    :class:`DatabaseError` if unreadable)."""
    from relaynav.database.calibrate import read_calibrated_K

    with DatabaseStore(db_dir) as st:
        try:
            g = nx.Graph()
            g.add_nodes_from(st.image_ids())
            g.add_edges_from((a, b) for a, b, _, _ in st.read_graph_edges())
            n_kp = int(st.conn.execute("SELECT COALESCE(SUM(rows), 0) FROM keypoints").fetchone()[0])
            Ks = st.read_cameras()
            cameras = tuple(CameraInfo(int(cid), int(w), int(h), Ks[int(cid)], str(src)) for cid, w, h, src in
                            st.conn.execute("SELECT camera_id, width, height, K_source FROM cameras "
                                            "ORDER BY camera_id"))
        except sqlite3.DatabaseError as exc:
            raise DatabaseError(f"{db_dir}: {exc}") from None
        info = dict(
            db_dir=Path(db_dir), schema_version=int(st.get_meta("schema_version", "0")),
            build_state=st.get_meta("build_state", "unknown"), n_images=st.count("images"),
            n_cameras=st.count("cameras"), n_keypoints=n_kp, n_pairs_tried=st.count("matches"),
            n_pairs_verified=st.count("two_view_geometries"), n_edges=st.count("graph_edges"),
            component_sizes=tuple(sorted((len(c) for c in nx.connected_components(g)), reverse=True)),
            settings=st.settings(), cameras=cameras)
    return DatabaseInfo(**info, calibration=read_calibrated_K(db_dir))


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
            problems.append(f"build unfinished (state {st.get_meta('build_state')!r}): continue it with "
                            f"`relaynav build-db --out {db_dir} --resume`")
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
