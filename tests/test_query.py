"""Relay queries on a small sweep: chains, composed collineation vs ground truth, errors."""

from __future__ import annotations

import shutil
import sqlite3

import cv2
import numpy as np
import pytest

from relaynav.cli.main import main
from relaynav.database import BuildConfig, FolderSource, ImageDatabase, SweepSource, build_database
from relaynav.database.groundtruth import footprint_masks, overlap_matrix, plane_collineation
from relaynav.errors import DatabaseError
from relaynav.geometry.homography import transfer_error_px
from relaynav.sim.scene import load_scene, sweep_pose

SCENE = load_scene("poster-wall")
# Close-ups at opposite corners of the poster: their footprints do not overlap.
T_START = sweep_pose(SCENE, -0.14, -0.11, 0.2, 0.0, 0.0, 30.0)
T_GOAL = sweep_pose(SCENE, 0.14, 0.11, 0.2, 5.0, 90.0, -120.0)




def _render(sim, T):
    sim.set_camera_pose(T)
    return np.ascontiguousarray(sim.render().rgb[..., ::-1])


@pytest.fixture(scope="module")
def db_dir(tmp_path_factory, sim):
    out = tmp_path_factory.mktemp("q") / "db"
    build_database(SweepSource(SCENE, count=30, seed=5, width=320, height=240, simulator=sim), out,
                   BuildConfig(top_k=5), progress=False)
    AFTER_BUILD["localization rows"] = _localization_rows(out)
    return out


AFTER_BUILD = {}


def _localization_rows(db_dir) -> tuple[int, int]:
    """Rows of the ``localizations`` and ``image_poses`` tables."""
    import sqlite3

    conn = sqlite3.connect(str(db_dir / "database.sqlite"))
    try:
        return (conn.execute("SELECT COUNT(*) FROM localizations").fetchone()[0],
                conn.execute("SELECT COUNT(*) FROM image_poses").fetchone()[0])
    finally:
        conn.close()


@pytest.fixture(scope="module")
def start_goal(sim):
    return _render(sim, T_START), _render(sim, T_GOAL)


def test_start_and_goal_do_not_overlap(sim):
    iou = overlap_matrix(footprint_masks(SCENE, sim.K, np.stack([T_START, T_GOAL]), 320, 240))
    assert iou[0, 1] == 0.0


def test_query_gives_a_chain_whose_composition_matches_ground_truth(db_dir, start_goal, sim):
    with ImageDatabase.open(db_dir) as db:
        chain = db.query(*start_goal)
        min_inl = db.config.min_inliers
        assert chain.n_links >= 2 and chain.image_ids[0] is None and chain.image_ids[-1] is None
        assert all(i in db.images for i in chain.relay_ids)
        assert all(n >= min_inl for n in chain.n_inliers) and chain.worst_link_inliers >= min_inl
        assert all(len(a) == len(b) == n for a, b, n in zip(chain.x_prev_px, chain.x_next_px, chain.n_inliers))
        # each link: x_prev ~ G x_next, checked against the ground-truth plane collineation
        poses = [T_START] + [db.images[i].T_world_cam for i in chain.relay_ids] + [T_GOAL]
        for i in range(chain.n_links):
            G_gt = plane_collineation(SCENE, sim.K, poses[i], sim.K, poses[i + 1])
            assert np.median(transfer_error_px(G_gt, chain.x_next_px[i], chain.x_prev_px[i])) < 1.5
            assert chain.link_rms_px[i] < 1.5
        assert np.all(chain.det_composed > 0) and chain.chain_error_px < 3.0
    # composed start<-goal collineation transfers goal pixels to the start like the truth
    G_gt = plane_collineation(SCENE, sim.K, T_START, sim.K, T_GOAL)
    xg = np.stack(np.meshgrid(np.linspace(20, 300, 8), np.linspace(20, 220, 6)), -1).reshape(-1, 2)
    p = np.c_[xg, np.ones(len(xg))] @ G_gt.T
    err = transfer_error_px(chain.G_start_goal, xg, p[:, :2] / p[:, 2:])
    assert np.median(err) < 4.0, err


def test_chain_feeds_the_relay_planner(db_dir, start_goal):
    relay = pytest.importorskip("relaynav.planning.relay")
    with ImageDatabase.open(db_dir) as db:
        chain = db.query(*start_goal)
    plan = relay.plan_relay(chain.to_chain_data(), chain.K)
    assert plan.diagnostics.n_links == chain.n_links


def test_no_match_for_the_start_is_a_clear_error(db_dir, start_goal, capsys, tmp_path):
    noise = np.random.default_rng(0).integers(0, 256, (240, 320, 3), dtype=np.uint8)
    noise = cv2.GaussianBlur(noise, (0, 0), 1.5)
    with ImageDatabase.open(db_dir) as db:
        with pytest.raises(DatabaseError, match="no database image matches the start image"):
            db.query(noise, start_goal[1])
    cv2.imwrite(str(tmp_path / "noise.png"), noise)
    cv2.imwrite(str(tmp_path / "goal.png"), start_goal[1])
    code = main(["query", "--db", str(db_dir), "--start", str(tmp_path / "noise.png"), "--goal", str(tmp_path / "goal.png")])
    err = capsys.readouterr().err
    assert code == 2 and "no database image matches the start image" in err and "Traceback" not in err


def test_query_cli_prints_the_chain(db_dir, start_goal, tmp_path, capsys):
    import json

    for name, img in zip(("s.png", "g.png"), start_goal):
        cv2.imwrite(str(tmp_path / name), img)
    assert main(["query", "--db", str(db_dir), "--start", str(tmp_path / "s.png"), "--goal", str(tmp_path / "g.png"), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["n_links"] >= 2 and len(doc["inliers_per_link"]) == doc["n_links"] and "chain_error_px" in doc


def test_different_components_name_their_sizes(tmp_path, sim):
    # Two groups of close-ups far apart on the poster: two components of the graph.
    folder = tmp_path / "imgs"
    folder.mkdir()
    poses = [sweep_pose(SCENE, -0.14 + du, -0.11, 0.22, 0, 0, r) for du, r in ((0, 0), (0.02, 40), (0.04, 80))]
    poses += [sweep_pose(SCENE, 0.14 - du, 0.11, 0.22, 0, 0, r) for du, r in ((0, 0), (0.02, 40))]
    for k, T in enumerate(poses):
        cv2.imwrite(str(folder / f"v{k}.png"), _render(sim, T))
    out = tmp_path / "db"
    build_database(FolderSource(folder, K=sim.K), out, BuildConfig(top_k=4), progress=False)
    start = _render(sim, sweep_pose(SCENE, -0.13, -0.11, 0.22, 0, 0, 20))
    goal = _render(sim, sweep_pose(SCENE, 0.13, 0.11, 0.22, 0, 0, 20))
    with ImageDatabase.open(out) as db:
        assert sorted(len(c) for c in __import__("networkx").connected_components(db.graph)) == [2, 3]
        with pytest.raises(DatabaseError, match=r"different components.*size \[3\].*size \[2\]"):
            db.query(start, goal)


def test_empty_corrupt_and_incomplete_databases(tmp_path, db_dir, capsys):
    with pytest.raises(DatabaseError, match="no image database"):
        ImageDatabase.open(tmp_path / "nothing")
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "database.sqlite").write_bytes(b"this is not sqlite" * 100)
    with pytest.raises(DatabaseError, match="not a readable SQLite"):
        ImageDatabase.open(bad)
    code = main(["query", "--db", str(bad), "--start", "x.png", "--goal", "y.png"])
    assert code == 2 and "Traceback" not in capsys.readouterr().err
    empty = tmp_path / "empty"
    shutil.copytree(db_dir, empty)
    conn = sqlite3.connect(str(empty / "database.sqlite"))
    with conn:
        conn.execute("PRAGMA foreign_keys = ON")
        conn.execute("DELETE FROM images")
    conn.close()
    with pytest.raises(DatabaseError, match="holds no images"):
        ImageDatabase.open(empty)
    newer = tmp_path / "newer"
    shutil.copytree(db_dir, newer)
    conn = sqlite3.connect(str(newer / "database.sqlite"))
    conn.execute("PRAGMA user_version = 7")
    conn.close()
    with pytest.raises(DatabaseError, match="newer than this relaynav supports"):
        ImageDatabase.open(newer)


def test_open_is_lazy_and_a_query_reads_only_what_it_verifies(db_dir, start_goal):
    with ImageDatabase.open(db_dir) as db:
        assert db._features == {} and db._index is None  # no descriptor read by open
        chain = db.query(*start_goal)
        n_read = len(db._features)
        # the verified candidates (3 per end by default), not the 30 images
        assert n_read <= 2 * 10 and n_read < db.n_images
        assert len(chain.start_neighbors) <= 3 and len(chain.goal_neighbors) <= 3
        full = db.query(*start_goal, n_neighbors=None)  # the exhaustive query agrees here
        assert full.n_links >= 2 and full.worst_link_inliers >= db.config.min_inliers


def test_a_query_routes_around_excluded_images(db_dir, start_goal, sim):
    """A relay whose link broke the chain check is excluded: the next query avoids it and
    still composes like the truth (or says that no route avoids it)."""
    from relaynav.errors import DatabaseError

    with ImageDatabase.open(db_dir) as db:
        first = db.query(*start_goal)
        banned = {first.relay_ids[0]}
        try:
            other = db.query(*start_goal, exclude_ids=banned)
        except DatabaseError as exc:
            assert "avoids" in str(exc) or "not connected" in str(exc)
            return
        assert not banned & set(other.relay_ids)
        poses = [T_START] + [db.images[i].T_world_cam for i in other.relay_ids] + [T_GOAL]
        for i in range(other.n_links):
            G_gt = plane_collineation(SCENE, sim.K, poses[i], sim.K, poses[i + 1])
            assert np.median(transfer_error_px(G_gt, other.x_next_px[i], other.x_prev_px[i])) < 1.5


# ------------------------------------------------------------- the stored localization

def test_stored_poses_match_the_simulators_up_to_the_database_scale(db_dir, start_goal, sim):
    """Every image's stored pose (relative to the reference view) against the simulator's,
    the one scale (the reference's plane distance) fitted, and that scale against the truth."""
    with ImageDatabase.open(db_dir) as db:
        db.query(*start_goal)  # localizes the database on first use, and stores it
        loc = db.localization(sim.K)
        assert loc.localization_id is not None and loc.n_localized == db.n_images
        truth = {i: r.T_world_cam for i, r in db.images.items()}
    ref = next(iter(loc.poses.values())).reference_id
    Twr = truth[ref]
    rot, c_est, c_true = [], [], []
    for i, p in loc.poses.items():
        R_true = truth[i][:3, :3].T @ Twr[:3, :3]  # X_i = R X_ref + b
        rot.append(np.degrees(np.arccos(np.clip((np.trace(p.R_cam_ref.T @ R_true) - 1) / 2, -1, 1))))
        c_est.append(p.centre_ref)
        c_true.append(Twr[:3, :3].T @ (truth[i][:3, 3] - Twr[:3, 3]))
    c_est, c_true = np.array(c_est), np.array(c_true)
    scale = float((c_est * c_true).sum() / (c_est * c_est).sum())
    err_m = np.linalg.norm(scale * c_est - c_true, axis=1)
    d_ref = abs(SCENE.plane_normal_world @ (Twr[:3, 3] - SCENE.plane_point_world))
    n_true = Twr[:3, :3].T @ SCENE.plane_normal_world
    n_true *= np.sign(n_true @ (Twr[:3, :3].T @ (SCENE.plane_point_world - Twr[:3, 3])))
    n_est = next(iter(loc.poses.values())).normal_ref
    assert np.median(rot) < 0.5 and max(rot) < 1.0, rot
    assert np.median(err_m) < 0.003 and max(err_m) < 0.01, err_m
    assert abs(scale / d_ref - 1) < 0.03, (scale, d_ref)
    assert np.degrees(np.arccos(np.clip(n_est @ n_true, -1, 1))) < 1.0


def test_two_database_images_with_a_direct_edge_give_one_link(db_dir):
    with ImageDatabase.open(db_dir) as db:
        a, b, n, _ = max(db._edges, key=lambda e: e[2])
        img_a = cv2.imread(str(db.image_path(a)))
        img_b = cv2.imread(str(db.image_path(b)))
        chain = db.query(img_a, img_b)
        paper = db.query(img_a, img_b, hop_cost=0.0)
        K = db.cameras[db.images[a].camera_id]
        T_a, T_b = db.images[a].T_world_cam, db.images[b].T_world_cam
    # each end IS its database image (the same view): the stored edge is the one link
    assert chain.n_links == 1 and chain.n_inliers == (n,) and chain.relay_ids == ()
    assert paper.n_links >= 1 and chain.chain_error_px < 3.0
    G_gt = plane_collineation(SCENE, K, T_a, K, T_b)
    assert np.median(transfer_error_px(G_gt, chain.x_next_px[0], chain.x_prev_px[0])) < 1.5


def test_start_equal_goal_needs_no_chain(db_dir, start_goal, tmp_path, capsys):
    start = start_goal[0]
    noisy = np.clip(start.astype(np.int16) + np.random.default_rng(1).integers(-1, 2, start.shape), 0, 255)
    noisy = noisy.astype(np.uint8)  # the same view, another array
    with ImageDatabase.open(db_dir) as db:
        for goal in (start.copy(), noisy):
            chain = db.query(start, goal)
            assert chain.same_view and chain.n_links == 0 and np.isfinite(chain.chain_error_px)
    cv2.imwrite(str(tmp_path / "s.png"), start)
    code = main(["query", "--db", str(db_dir), "--start", str(tmp_path / "s.png"), "--goal", str(tmp_path / "s.png")])
    out = capsys.readouterr().out
    assert code == 0 and "no chain" in out and ("same view" in out or "identical" in out)
    assert "inf" not in out


def test_no_consistent_chain_is_refused_with_a_non_zero_exit(db_dir, start_goal, tmp_path, capsys):
    bad = tmp_path / "db"
    shutil.copytree(db_dir, bad)
    with ImageDatabase.open(bad) as db:
        assert db.query(*start_goal).n_links >= 3  # a chain through stored edges
    conn = sqlite3.connect(str(bad / "database.sqlite"))
    with conn:  # the stored chain check now says that no graph edge is consistent
        conn.execute("UPDATE edge_checks SET consistent = 0")
    conn.close()
    for name, img in zip(("s.png", "g.png"), start_goal):
        cv2.imwrite(str(tmp_path / name), img)
    code = main(["query", "--db", str(bad), "--start", str(tmp_path / "s.png"), "--goal", str(tmp_path / "g.png")])
    cap = capsys.readouterr()
    assert code == 2 and "no consistent chain" in cap.err and "Traceback" not in cap.err
    assert "inf" not in cap.out + cap.err


def test_the_build_localizes_the_database_once_and_a_query_reuses_it(db_dir, start_goal):
    # every image of the sweep has its pose when the build returns, before any query
    assert AFTER_BUILD["localization rows"] == (1, 30)
    with ImageDatabase.open(db_dir) as db:
        db.query(*start_goal)
    assert _localization_rows(db_dir) == (1, 30)  # the query localized only its start and goal
