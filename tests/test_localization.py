"""The database localized once: stored poses against the truth, queries that do not
localize it again, link costs, wrong links routed around, refusals, the schema-2 upgrade.

The databases here are written through the store API from a synthetic plane
(:mod:`synthetic_db`): exact truth, and a 1000-view database in seconds.
"""

from __future__ import annotations

import sqlite3
import time

import numpy as np
import pytest

import synthetic_db as S
from dbtools import dump_database
from relaynav.database import ImageDatabase
from relaynav.database.localization import DEFAULT_LINK_COST
from relaynav.database.schema import CREATE_LOCALIZATION
from relaynav.errors import DatabaseError


def _back_project_plane(T_world_cam, x_px):
    """World points of the plane z = 0 seen at pixels ``x_px`` (the truth's ray casting)."""
    R, t = T_world_cam[:3, :3], T_world_cam[:3, 3]
    rays = np.c_[x_px, np.ones(len(x_px))] @ np.linalg.inv(S.K).T @ R.T
    s = -t[2] / rays[:, 2]
    return t + s[:, None] * rays


def _project(T_world_cam, X_w):
    Xc = (X_w - T_world_cam[:3, 3]) @ T_world_cam[:3, :3]
    x = Xc @ S.K.T
    return x[:, :2] / x[:, 2:]


def _true_transfer_error_px(G_start_goal, T_start, T_goal):
    """Transfer error of ``x_start ~ G x_goal`` against the plane's truth on a pixel grid."""
    xg = np.stack(np.meshgrid(np.linspace(10, 310, 7), np.linspace(10, 230, 5)), -1).reshape(-1, 2)
    xs = _project(T_start, _back_project_plane(T_goal, xg))
    y = np.c_[xg, np.ones(len(xg))] @ G_start_goal.T
    return np.linalg.norm(y[:, :2] / y[:, 2:] - xs, axis=1)


def _pose_errors(loc, poses):
    """(max rotation error deg, max centre error m, plane normal error deg) of the stored
    poses against the truth, in the reference's frame (its plane distance is known here)."""
    ref = next(iter(loc.poses.values())).reference_id
    Twr = poses[ref - 1]
    d_ref = Twr[2, 3]  # the plane z = 0 seen from the reference camera
    n_true = -Twr[:3, :3].T @ np.array([0.0, 0.0, 1.0])
    rot, cen, nrm = [], [], []
    for i, p in loc.poses.items():
        Twi = poses[i - 1]
        R_true = Twi[:3, :3].T @ Twr[:3, :3]
        c_true = Twr[:3, :3].T @ (Twi[:3, 3] - Twr[:3, 3])
        rot.append(np.degrees(np.arccos(np.clip((np.trace(p.R_cam_ref.T @ R_true) - 1) / 2, -1, 1))))
        cen.append(np.linalg.norm(p.centre_ref * d_ref - c_true))
        nrm.append(np.degrees(np.arccos(np.clip(p.normal_ref @ n_true, -1, 1))))
    return max(rot), max(cen), max(nrm)


@pytest.fixture(scope="module")
def db1000(tmp_path_factory):
    out = tmp_path_factory.mktemp("loc") / "db1000"
    t0 = time.perf_counter()
    world, poses = S.grid_database(out, nx=40, ny=25)
    return out, world, poses, time.perf_counter() - t0


def test_a_query_on_1000_views_does_not_localize_the_database_again(db1000):
    out, world, poses, t_write = db1000
    _, f_start = world.features(S.camera_pose(0.05, 0.05, 0.31, 10.0))
    _, f_goal = world.features(S.camera_pose(0.70, 0.40, 0.29, -30.0, 3.0))
    T_start, T_goal = S.camera_pose(0.05, 0.05, 0.31, 10.0), S.camera_pose(0.70, 0.40, 0.29, -30.0, 3.0)
    with ImageDatabase.open(out) as db:
        t0 = time.perf_counter()
        first = db.query(f_start, f_goal)  # localizes the database and stores it
        t_first = time.perf_counter() - t0
    conn = sqlite3.connect(str(out / "database.sqlite"))
    stored = conn.execute("SELECT localization_id, n_localized FROM localizations").fetchall()
    n_poses = conn.execute("SELECT COUNT(*) FROM image_poses").fetchone()[0]
    conn.close()
    assert stored == [(1, 1000)] and n_poses == 1000
    with ImageDatabase.open(out) as db:
        t0 = time.perf_counter()
        chain = db.query(f_start, f_goal)
        t_second = time.perf_counter() - t0
        # it read the keypoints of the chain's relays and the features of the verified
        # neighbours only, not the 1000 images a localization reads
        assert len(db._keypoints) <= chain.n_links - 1 and len(db._features) <= 4
        assert db.localization(S.K).localization_id == 1  # the stored one, not a new one
    conn = sqlite3.connect(str(out / "database.sqlite"))
    assert conn.execute("SELECT COUNT(*) FROM localizations").fetchone()[0] == 1
    conn.close()
    assert chain.image_ids == first.image_ids and chain.n_links >= 10
    # the chain's composed collineation against the plane's truth (ideal features)
    assert np.max(_true_transfer_error_px(chain.G_start_goal, T_start, T_goal)) < 1e-6
    assert chain.chain_error_px < 1e-6 and chain.localization_id == 1
    print(f"\n1000-view synthetic database: written in {t_write:.1f} s; first query (localizes) "
          f"{t_first:.2f} s; a query after reopening {1e3 * t_second:.0f} ms")
    assert t_second < t_first / 3


def test_stored_poses_match_the_truth_on_1000_views(db1000):
    out, world, poses, _ = db1000
    with ImageDatabase.open(out) as db:
        loc = db.localization(S.K)
    assert loc.n_localized == 1000 and loc.n_consistent_edges == len(loc.edges)
    rot, cen, nrm = _pose_errors(loc, poses)
    assert rot < 1e-5 and cen < 1e-8 and nrm < 1e-5, (rot, cen, nrm)  # degrees, metres
    # few links to the reference: the tree is the shortest-path tree of the link costs
    assert max(p.hops for p in loc.poses.values()) <= 40


def _line_views(n, step_m):
    return [S.camera_pose(k * step_m, 0.0, 0.3, 5.0 * k) for k in range(n)]


def test_a_direct_link_with_ample_inliers_beats_a_chain_of_strong_ones(tmp_path):
    """Views 1-4 on a line; 1-2, 2-3, 3-4 share ~1000 points each, 1-4 keeps 251 of its
    common points: with 1/n alone the chain of 3 costs less (3/1000 < 1/251), with the
    per-link constant the direct link wins (0.01 + 1/251 < 3 (0.01 + 1/1000))."""
    world = S.PlaneWorld((-0.3, 0.4), (-0.25, 0.25), spacing_m=0.008)
    poses = _line_views(4, 0.02)
    S.write_database(tmp_path / "db", world, poses, [(1, 2), (2, 3), (3, 4), (1, 4)],
                     inlier_limit={(1, 4): 251})
    _, f1 = world.features(poses[0])
    _, f4 = world.features(poses[3])
    with ImageDatabase.open(tmp_path / "db") as db:
        n = {(a, b): k for a, b, k, _ in db._edges}
        assert n[(1, 4)] == 251 and min(n[(1, 2)], n[(2, 3)], n[(3, 4)]) > 3 * 251
        old = db.query(f1, f4, hop_cost=0.0)  # the paper's 1/n alone
        new = db.query(f1, f4)
    # start and goal ARE database images 1 and 4 (the same view): no link to themselves
    assert old.n_links == 3 and old.relay_ids == (2, 3)
    assert new.n_links == 1 and new.n_inliers == (251,)
    assert DEFAULT_LINK_COST > 0 and new.path_cost == pytest.approx(DEFAULT_LINK_COST + 1 / 251)
    assert np.max(_true_transfer_error_px(new.G_start_goal, poses[0], poses[3])) < 1e-6


def test_start_equal_goal_is_answered_without_a_chain(tmp_path):
    world = S.PlaneWorld((-0.3, 0.4), (-0.25, 0.25))
    poses = _line_views(4, 0.03)
    S.write_database(tmp_path / "db", world, poses, [(1, 2), (2, 3), (3, 4)])
    _, f = world.features(S.camera_pose(0.031, 0.002, 0.3, 7.0))
    _, f_again = world.features(S.camera_pose(0.031, 0.002, 0.3, 7.0))  # same view, another array
    with ImageDatabase.open(tmp_path / "db") as db:
        for a, b in ((f, f), (f, f_again)):
            chain = db.query(a, b)
            assert chain.same_view and chain.n_links == 0 and chain.relay_ids == ()
            assert chain.chain_error_px == 0.0 and np.isfinite(chain.G_start_goal).all()
            assert chain.to_dict()["same_view"] is True
        with pytest.raises(Exception, match="no chain to plan"):
            chain.to_chain_data()


def test_a_wrong_link_is_dropped_and_the_chain_routed_around_it(tmp_path):
    """A strong link whose points fit one collineation but pair the wrong points (repeated
    texture: shifted by 2 grid columns) must not localize its image nor carry a chain."""
    world = S.PlaneWorld((-0.3, 0.5), (-0.3, 0.35), spacing_m=0.01)
    where, poses = {}, []
    for j in range(3):
        for i in range(5):
            poses.append(S.camera_pose(0.03 * i, 0.03 * j, 0.3, 10.0 * (i - j)))
            where[(i, j)] = len(poses)
    pairs = [(where[(i, j)], where[(i + di, j + dj)]) for (i, j) in where for di, dj in ((1, 0), (0, 1))
             if (i + di, j + dj) in where]
    bad = (where[(0, 1)], where[(4, 1)])  # far apart: only the wrong link joins them directly
    S.write_database(tmp_path / "db", world, poses, pairs + [bad], shifted={bad: 2})
    with ImageDatabase.open(tmp_path / "db") as db:
        assert dict(((a, b), n) for a, b, n, _ in db._edges)[bad] > 100
        loc = db.localization(S.K)
        assert not loc.edges[bad].consistent and loc.edges[bad].error_max_px > 10
        assert sum(not e.consistent for e in loc.edges.values()) == 1
        assert loc.n_localized == len(poses)
        rot, cen, _ = _pose_errors(loc, poses)
        assert rot < 1e-5 and cen < 1e-8
        _, fs = world.features(poses[bad[0] - 1])
        _, fg = world.features(poses[bad[1] - 1])
        chain = db.query(fs, fg, hop_cost=0.0)  # 1/n alone would take the wrong link
        assert chain.n_links >= 4 and chain.chain_error_px < 1e-6
        assert np.max(_true_transfer_error_px(chain.G_start_goal, poses[bad[0] - 1], poses[bad[1] - 1])) < 1e-6


def test_no_consistent_chain_is_a_refusal_naming_the_check(tmp_path):
    world = S.PlaneWorld((-0.3, 0.4), (-0.25, 0.25))
    poses = _line_views(5, 0.03)
    S.write_database(tmp_path / "db", world, poses, [(1, 2), (2, 3), (3, 4), (4, 5)])
    _, fs = world.features(poses[0])
    _, fg = world.features(poses[4])
    with ImageDatabase.open(tmp_path / "db") as db:
        assert db.query(fs, fg).n_links == 4
    conn = sqlite3.connect(str(tmp_path / "db" / "database.sqlite"))
    with conn:  # the stored check of link 2-3 says it is inconsistent: nothing joins 1 and 5
        conn.execute("UPDATE edge_checks SET consistent = 0, error_max_px = 9.5 WHERE pair_id = ?",
                     (2147483647 * 2 + 3,))
    conn.close()
    with ImageDatabase.open(tmp_path / "db") as db:
        with pytest.raises(DatabaseError, match=r"no consistent chain joins the start and the goal.*1 of 4 edges"):
            db.query(fs, fg)


def test_a_schema_2_database_is_localized_on_first_use_and_keeps_everything(tmp_path):
    world = S.PlaneWorld((-0.3, 0.4), (-0.25, 0.25))
    poses = _line_views(4, 0.03)
    out = S.write_database(tmp_path / "db", world, poses, [(1, 2), (2, 3), (3, 4)])
    conn = sqlite3.connect(str(out / "database.sqlite"))
    with conn:  # what a schema-2 build wrote: no localization tables
        for t in ("edge_checks", "image_poses", "localizations"):
            conn.execute(f"DROP TABLE {t}")
        conn.execute("UPDATE meta SET value = '2' WHERE key = 'schema_version'")
        conn.execute("PRAGMA user_version = 2")
    conn.close()
    conn = sqlite3.connect(str(out / "database.sqlite"))
    before = {t: conn.execute(f"SELECT * FROM {t} ORDER BY 1").fetchall()
              for t in ("settings", "cameras", "images", "keypoints", "descriptors", "image_words", "matches",
                        "two_view_geometries", "graph_edges", "arrays")}
    conn.close()
    _, fs = world.features(poses[0])
    _, fg = world.features(poses[3])
    with ImageDatabase.open(out) as db:
        chain = db.query(fs, fg)
    after = dump_database(out)
    assert after["user_version"] == [(3,)] and ("schema_version", "3") in after["meta"]
    assert all(after[t] == rows for t, rows in before.items())
    assert len(after["image_poses"]) == 4 and len(after["localizations"]) == 1
    assert np.max(_true_transfer_error_px(chain.G_start_goal, poses[0], poses[3])) < 1e-6
    assert len(CREATE_LOCALIZATION) == 3


def test_a_new_graph_drops_the_stale_localization(tmp_path):
    from relaynav.database.store import DatabaseStore

    world = S.PlaneWorld((-0.3, 0.4), (-0.25, 0.25))
    poses = _line_views(3, 0.03)
    out = S.write_database(tmp_path / "db", world, poses, [(1, 2), (2, 3)])
    with ImageDatabase.open(out) as db:
        db.localization(S.K)
    with DatabaseStore(out) as store:
        assert len(store.read_localizations()) == 1
        edges = store.read_graph_edges()
        store.write_graph_edges(edges[:1])
        assert store.read_localizations() == []


def test_one_localization_per_K_and_a_bounded_number_stored(tmp_path):
    from relaynav.database.store import MAX_STORED_LOCALIZATIONS, DatabaseStore

    world = S.PlaneWorld((-0.3, 0.4), (-0.25, 0.25))
    poses = _line_views(3, 0.03)
    out = S.write_database(tmp_path / "db", world, poses, [(1, 2), (2, 3)])
    Ks = [S.K * np.array([[f, 1, 1], [1, f, 1], [1, 1, 1]]) for f in (1.0, 1.1, 1.2, 1.3, 1.4, 1.0)]
    with ImageDatabase.open(out) as db:
        ids = [db.localization(K).localization_id for K in Ks]
    assert ids[-1] == ids[0]  # the same K: the same localization, not a new one
    with DatabaseStore(out) as store:
        kept = store.read_localizations()
    assert len(kept) == MAX_STORED_LOCALIZATIONS
    assert [loc.localization_id for loc in kept] == ids[1:5]
    assert all(np.allclose(loc.K, K) for loc, K in zip(kept, Ks[1:5]))


def test_two_processes_that_localize_at_once_store_it_once(tmp_path):
    """Two openings of one database (as two processes would) localize with the same K, the
    second not knowing of the first's: one row is stored, and both use its id."""
    world = S.PlaneWorld((-0.3, 0.4), (-0.25, 0.25))
    out = S.write_database(tmp_path / "db", world, _line_views(3, 0.03), [(1, 2), (2, 3)])
    K2 = S.K * 1.1
    K2[2, 2] = 1.0
    with ImageDatabase.open(out) as late, ImageDatabase.open(out) as early:
        late.localization(K2)  # reads the (empty) stored list now
        first = early.localization(S.K)
        second = late.localization(S.K)  # computed again here, stored by the other already
    assert first.localization_id == second.localization_id
    conn = sqlite3.connect(str(out / "database.sqlite"))
    assert conn.execute("SELECT COUNT(*) FROM localizations").fetchone()[0] == 2
    conn.close()
