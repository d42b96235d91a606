"""Image database storage: schema round trips, build, interrupted + resumed build."""

from __future__ import annotations

import sqlite3

import numpy as np
import pytest

from relaynav.database import (
    BuildConfig, DatabaseStore, ImageDatabase, ImageRecord, SweepSource, array_to_blob,
    blob_to_array, build_database, image_ids_from_pair_id, pair_id_from_image_ids, sweep_parameters,
)
from relaynav.errors import DatabaseError
from relaynav.features import Features
from relaynav.sim.scene import load_scene

from dbtools import dump_database

COUNT, TOP_K = 24, 4
CONFIG = BuildConfig(top_k=TOP_K)


def _source(sim):
    return SweepSource("poster-wall", count=COUNT, seed=3, width=320, height=240, simulator=sim)


@pytest.fixture(scope="module")
def full_db(tmp_path_factory, sim):
    out = tmp_path_factory.mktemp("full") / "db"
    rep = build_database(_source(sim), out, CONFIG, progress=False)
    return out, rep


# --------------------------------------------------------------------- schema

@pytest.mark.parametrize("dtype", ["<f8", "<f4", "<u4", "<i8"])
def test_blob_round_trip(dtype):
    a = (np.arange(12).reshape(4, 3) * 1.5).astype(np.dtype(dtype))
    rows, cols, dt, data, crc = array_to_blob(a, dtype)
    assert (rows, cols, dt) == (4, 3, dtype) and len(data) == 12 * np.dtype(dtype).itemsize
    b = blob_to_array(data, dt, rows, cols, crc, expected_dtype=dtype)
    assert b.dtype == np.dtype(dtype).newbyteorder("=") and np.array_equal(a, b)
    assert data == a.astype(np.dtype(dtype).newbyteorder("<")).tobytes()  # little-endian, row-major


def test_blob_errors_name_the_problem():
    rows, cols, dt, data, crc = array_to_blob(np.ones((2, 2)), "<f8")
    with pytest.raises(DatabaseError, match="bytes for shape"):
        blob_to_array(data[:-1], dt, rows, cols, None, "x")
    with pytest.raises(DatabaseError, match="checksum"):
        blob_to_array(b"\x01" + data[1:], dt, rows, cols, crc, "x")
    with pytest.raises(DatabaseError, match="expected '<f4'"):
        blob_to_array(data, dt, rows, cols, crc, "x", expected_dtype="<f4")


def test_pair_ids_follow_colmap():
    assert pair_id_from_image_ids(3, 7) == pair_id_from_image_ids(7, 3) == 2147483647 * 3 + 7
    assert image_ids_from_pair_id(pair_id_from_image_ids(9, 2)) == (2, 9)
    big = 2147483000
    assert image_ids_from_pair_id(pair_id_from_image_ids(big, big + 5)) == (big, big + 5)
    with pytest.raises(DatabaseError):
        pair_id_from_image_ids(4, 4)


def test_store_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    n = 37
    f = Features(keypoints_px=rng.uniform(0, 300, (n, 2)), descriptors=rng.normal(size=(n, 24)).astype(np.float32),
                 level=rng.integers(0, 8, n), scale=rng.uniform(1, 3, n), image_size=(320, 240))
    T = np.eye(4)
    T[:3, 3] = [0.1, 0.2, 0.3]
    with DatabaseStore(tmp_path, create=True) as st:
        cid = st.add_camera(320, 240, np.diag([200.0, 200.0, 1.0]), "test")
        st.add_image(ImageRecord(1, "images/000001.png", 320, 240, cid, "x", "0" * 64, T), f)
        st.add_image(ImageRecord(2, "images/000002.png", 320, 240, cid, "y", "0" * 64, None), f)
        g = st.read_features(1)
        recs = st.read_images()
    assert np.array_equal(g.keypoints_px, f.keypoints_px) and np.array_equal(g.descriptors, f.descriptors)
    assert np.array_equal(g.level, f.level) and np.array_equal(g.scale, f.scale) and g.image_size == (320, 240)
    assert g.descriptors.dtype == np.float32
    assert np.array_equal(recs[0].T_world_cam, T) and recs[1].T_world_cam is None


def test_newer_schema_is_refused(tmp_path):
    DatabaseStore(tmp_path, create=True).close()
    conn = sqlite3.connect(str(tmp_path / "database.sqlite"))
    conn.execute("PRAGMA user_version = 99")
    conn.close()
    with pytest.raises(DatabaseError, match="schema version 99, newer"):
        ImageDatabase.open(tmp_path)


# --------------------------------------------------------------------- build

def test_sweep_is_reproducible_and_in_region():
    scene = load_scene("poster-wall")
    p = sweep_parameters(scene, 50, seed=1)
    assert np.array_equal(p, sweep_parameters(scene, 50, seed=1))
    assert not np.array_equal(p, sweep_parameters(scene, 50, seed=2))
    sw = scene.sweep
    assert np.all((p[:, 0] >= sw.offset_u_m[0]) & (p[:, 0] <= sw.offset_u_m[1]))
    assert np.all((p[:, 2] >= sw.distance_m[0]) & (p[:, 2] <= sw.distance_m[1]))
    assert np.all(p[:, 3] <= sw.tilt_max_deg) and np.all((p[:, 5] >= sw.roll_deg[0]) & (p[:, 5] <= sw.roll_deg[1]))


def test_build_is_subquadratic_and_graph_weighted(full_db):
    out, rep = full_db
    assert rep.n_images == COUNT and rep.n_pairs_tried <= COUNT * TOP_K
    assert rep.n_pairs_tried < COUNT * (COUNT - 1) / 2
    with ImageDatabase.open(out) as db:
        assert db.n_images == COUNT and db.graph.number_of_edges() == rep.n_edges > COUNT
        for _, _, d in db.graph.edges(data=True):
            assert d["n_inliers"] >= CONFIG.min_inliers and d["weight"] == pytest.approx(1 / d["n_inliers"])
        assert all(r.T_world_cam is not None for r in db.images.values())
        assert db.image_path(1).is_file()


def test_killed_build_resumes_to_the_same_database(tmp_path, full_db, sim):
    out = tmp_path / "db"

    def kill_at(stage, k_at):
        def cb(s, k):
            if s == stage and k == k_at:
                raise KeyboardInterrupt
        return cb

    with pytest.raises(KeyboardInterrupt):
        build_database(_source(sim), out, CONFIG, progress=False, callback=kill_at("image", COUNT // 2))
    with pytest.raises(DatabaseError, match="incomplete"):
        ImageDatabase.open(out)
    with pytest.raises(DatabaseError, match="already holds a database"):
        build_database(_source(sim), out, CONFIG, progress=False)
    with pytest.raises(DatabaseError, match="settings differ"):
        build_database(_source(sim), out, BuildConfig(top_k=TOP_K + 1), resume=True, progress=False)
    with pytest.raises(KeyboardInterrupt):
        build_database(_source(sim), out, CONFIG, resume=True, progress=False, callback=kill_at("pair", 7))
    rep = build_database(_source(sim), out, CONFIG, resume=True, progress=False)
    assert rep.n_images_added == 0 and rep.n_pairs_added == rep.n_pairs_tried - 7
    a, b = dump_database(full_db[0]), dump_database(out)
    for table in a:
        assert a[table] == b[table], f"table {table} differs after resume"
    for name in sorted(p.name for p in (full_db[0] / "images").iterdir()):
        assert (full_db[0] / "images" / name).read_bytes() == (out / "images" / name).read_bytes()


def test_settings_of_an_older_build_keep_the_values_it_was_built_with():
    """A database built before the sub-pixel settings were stored was built with
    cornerSubPix (10 iterations, 0.02 px): its queries must use those, not today's defaults."""
    from relaynav.database.build import LEGACY_FEATURE_SETTINGS, BuildConfig

    now = BuildConfig().to_settings()
    assert BuildConfig.from_settings(now) == BuildConfig()  # a current build round-trips
    old = {**now, "feature": {k: v for k, v in now["feature"].items() if k not in LEGACY_FEATURE_SETTINGS}}
    cfg = BuildConfig.from_settings(old).feature
    assert (cfg.subpix_iterations, cfg.subpix_epsilon) == (10, 0.02)


# --------------------------------------------------------------------- batched writer, schema 1

class _KilledSource:
    """A sweep source whose ``get`` raises KeyboardInterrupt at one index (a kill with no
    callback: the writer is in its batched mode)."""

    def __init__(self, source, kill_at: int):
        self._source, self._kill_at = source, kill_at

    def __len__(self):
        return len(self._source)

    def settings(self):
        return self._source.settings()

    def get(self, i):
        if i == self._kill_at:
            raise KeyboardInterrupt
        return self._source.get(i)

    def close(self):
        self._source.close()


def test_build_killed_mid_batch_resumes_to_the_same_database(tmp_path, full_db, sim, monkeypatch):
    import relaynav.database.build as build

    out = tmp_path / "db"
    with pytest.raises(KeyboardInterrupt):  # images 1..10 committed (two batches of 5), 11..13 lost
        build_database(_KilledSource(_source(sim), 13), out, CONFIG, progress=False, commit_every=5)
    with DatabaseStore(out) as st:
        assert st.image_ids() == list(range(1, 11))
    calls = {"n": 0}
    real = build.verify_pair

    def killed_verify(*args):
        calls["n"] += 1
        if calls["n"] == 13:
            raise KeyboardInterrupt
        return real(*args)

    monkeypatch.setattr(build, "verify_pair", killed_verify)
    with pytest.raises(KeyboardInterrupt):  # pairs 1..10 committed, 11 and 12 lost
        build_database(_source(sim), out, CONFIG, resume=True, progress=False, commit_every=5)
    monkeypatch.setattr(build, "verify_pair", real)
    with DatabaseStore(out) as st:
        assert st.count("images") == COUNT and st.count("matches") == 10
    rep = build_database(_source(sim), out, CONFIG, resume=True, progress=False, commit_every=5)
    assert rep.n_images_added == 0 and rep.n_pairs_added == rep.n_pairs_tried - 10
    a, b = dump_database(full_db[0]), dump_database(out)
    for table in a:
        assert a[table] == b[table], f"table {table} differs after resume"
    # a finished build is one file again (WAL checkpointed, rollback journal)
    assert not (out / "database.sqlite-wal").exists()
    conn = sqlite3.connect(str(out / "database.sqlite"))
    assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "delete"
    conn.close()


def test_schema_1_database_is_queried_as_built_and_not_resumed(tmp_path, sim):
    """A schema-1 database (kd-tree voting, no words, settings without index.method)."""
    import json

    from relaynav.database import IndexConfig

    out = tmp_path / "v1"
    cfg = BuildConfig(top_k=TOP_K, index=IndexConfig(method="kdtree"))
    src = SweepSource("poster-wall", count=12, seed=3, width=320, height=240, simulator=sim)
    build_database(src, out, cfg, progress=False)
    conn = sqlite3.connect(str(out / "database.sqlite"))
    with conn:
        conn.execute("DROP TABLE image_words")
        build_settings = json.loads(conn.execute("SELECT value FROM settings WHERE key = 'build'").fetchone()[0])
        for key in ("method", "query_words"):
            del build_settings["index"][key]
        conn.execute("UPDATE settings SET value = ? WHERE key = 'build'", (json.dumps(build_settings, sort_keys=True),))
        conn.execute("UPDATE meta SET value = '1' WHERE key = 'schema_version'")
    conn.execute("PRAGMA user_version = 1")
    conn.close()
    with ImageDatabase.open(out) as db:
        assert db.config.index.method == "kdtree" and db.vocabulary is None
        hits = db.index.retrieve(db.features(3), 3, exclude_image_id=3)
        assert len(hits) == 3 and 3 not in [i for i, _ in hits]
    with pytest.raises(DatabaseError, match="schema version 1, older.*rebuild"):
        build_database(src, out, cfg, resume=True, progress=False)
