"""The log's message builders: encoded by the Foxglove SDK, decoded with the schema the
message carries, and checked against the poses and pixels they were built from."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from relaynav.errors import InputError
from relaynav.geometry.camera import T_CAM_CAMERALINK
from relaynav.logs import messages as M
from relaynav.logs import schemas as S
from relaynav.logs.protobuf import decode_message, parse_descriptor_set


def _decode(msg) -> dict:
    schema = msg.get_schema()
    return decode_message(parse_descriptor_set(schema.data), schema.name, msg.encode())


def _pose(rng) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    T[:3, 3] = rng.uniform(-1, 1, 3)
    return T


def _matrix(tf: dict) -> np.ndarray:
    t, q = tf["translation"], tf["rotation"]
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat([q["x"], q["y"], q["z"], q["w"]]).as_matrix()
    T[:3, 3] = [t["x"], t["y"], t["z"]]
    return T


@pytest.mark.parametrize("arm", [True, False])
def test_frame_transforms_compose_to_the_camera_pose(arm):
    rng = np.random.default_rng(3)
    T_world_cam, T_world_link6, T_world_goal = _pose(rng), _pose(rng), _pose(rng)
    msg = _decode(M.frame_transforms(M.timestamp(5), T_world_cam, T_world_link6 if arm else None,
                                     T_world_goal))
    tfs = {(tf["parent_frame_id"], tf["child_frame_id"]): _matrix(tf) for tf in msg["transforms"]}
    # Walk the tree from the world to the optical frame: it must give the camera's pose.
    chain = ([(S.FRAME_WORLD, S.FRAME_LINK6), (S.FRAME_LINK6, S.FRAME_CAMERA_LINK)] if arm
             else [(S.FRAME_WORLD, S.FRAME_CAMERA_LINK)])
    chain.append((S.FRAME_CAMERA_LINK, S.FRAME_CAMERA_OPTICAL))
    T = np.eye(4)
    for edge in chain:
        T = T @ tfs[edge]
    np.testing.assert_allclose(T, T_world_cam, atol=1e-6)
    np.testing.assert_allclose(tfs[(S.FRAME_WORLD, S.FRAME_GOAL)], T_world_goal, atol=1e-6)
    if arm:
        np.testing.assert_allclose(tfs[(S.FRAME_WORLD, S.FRAME_LINK6)], T_world_link6, atol=1e-6)
    np.testing.assert_allclose(tfs[(S.FRAME_CAMERA_LINK, S.FRAME_CAMERA_OPTICAL)],
                               np.linalg.inv(T_CAM_CAMERALINK), atol=1e-6)


def test_a_goal_of_unknown_pose_has_no_frame():
    rng = np.random.default_rng(4)
    msg = _decode(M.frame_transforms(M.timestamp(0), _pose(rng), None, np.full((4, 4), np.nan)))
    assert S.FRAME_GOAL not in {tf["child_frame_id"] for tf in msg["transforms"]}


def test_annotations_leave_out_lost_features_and_shift_to_pixel_corners():
    s_goal = np.array([[10.0, 20.0], [30.0, 40.0]])
    s_star = np.array([[11.0, 21.0], [np.nan, np.nan]])
    s_now = np.array([[12.25, 22.5], [32.0, 42.0]])
    msg = _decode(M.image_annotations(M.timestamp(0), s_goal, s_star, s_now))
    goal, planned, current = ([(p["x"], p["y"]) for p in a["points"]] for a in msg["points"])
    assert goal == [(10.5, 20.5), (30.5, 40.5)]
    assert planned == [(11.5, 21.5)]                  # the lost planned feature is left out
    assert current == [(12.75, 23.0), (32.5, 42.5)]


def test_camera_calibration_carries_K_and_P():
    K = np.array([[280.0, 0, 160.5], [0, 281.0, 119.5], [0, 0, 1]])
    msg = _decode(M.camera_calibration(K, 320, 240, M.timestamp(0)))
    assert (msg["width"], msg["height"]) == (320, 240)
    np.testing.assert_array_equal(np.reshape(msg["K"], (3, 3)), K)
    np.testing.assert_array_equal(np.reshape(msg["P"], (3, 4))[:, :3], K)


def test_jpeg_round_trip_and_bad_images():
    import cv2

    rgb = np.zeros((24, 32, 3), np.uint8)
    rgb[..., 0] = 200                                 # red in RGB
    bgr = cv2.imdecode(np.frombuffer(M.encode_jpeg(rgb, 95), np.uint8), cv2.IMREAD_COLOR)
    assert bgr.shape == (24, 32, 3) and abs(int(bgr[..., 2].mean()) - 200) <= 3
    assert bgr[..., 0].mean() < 5                     # no blue: the channels were swapped right
    with pytest.raises(InputError, match="uint8"):
        M.encode_jpeg(rgb.astype(float), 90)
    with pytest.raises(InputError, match="shape"):
        M.encode_jpeg(np.zeros((2, 3, 4, 5), np.uint8), 90)


@pytest.mark.parametrize("m", [0, 1, 2, 999, 1000, 1001, 5000])
def test_decimate_keeps_the_ends_and_the_bound(m):
    pts = np.c_[np.arange(m, dtype=float), np.zeros(m), np.zeros(m)]
    out = M.decimate(pts)
    assert len(out) == min(m, M.MAX_PATH_POINTS)
    if m:
        assert out[0, 0] == 0 and out[-1, 0] == m - 1
        assert np.all(np.diff(out[:, 0]) > 0)


def test_mean_dist_and_nan_to_null():
    a = np.array([[0.0, 0.0], [np.nan, 1.0], [3.0, 4.0]])
    assert M.mean_dist(a, np.zeros((3, 2))) == pytest.approx(2.5)
    assert M.mean_dist(a[1:2], np.zeros((1, 2))) is None
    assert M.nan_to_null(a) == [[0.0, 0.0], [None, 1.0], [3.0, 4.0]]
    assert M.dumps({"x": np.float32(1.5), "a": np.arange(2)}) == b'{"x":1.5,"a":[0.0,1.0]}'   # arrays as floats
