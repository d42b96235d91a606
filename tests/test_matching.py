"""Tests of relaynav.features matching: synthetic warps, the Oxford pairs, bad inputs."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import cv2
import numpy as np
import pytest

from relaynav.errors import DegenerateGeometryError, InputError
from relaynav.features import (FeatureConfig, Features, MatchConfig, extract_features, match_features,
                               match_images, project_points, verify_homography)
from relaynav.features.synthetic import make_synthetic_image, random_homography, warp_image

OXFORD = Path(__file__).resolve().parents[2] / "shared" / "data" / "oxford-affine"


def corner_error_px(H_est, H_true, width, height):
    corners = np.array([[0, 0], [width - 1, 0], [width - 1, height - 1], [0, height - 1]], float)
    return float(np.mean(np.linalg.norm(project_points(H_est, corners) - project_points(H_true, corners), axis=1)))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_synthetic_warp_recovers_known_homography(seed):
    rng = np.random.default_rng(seed)
    img = make_synthetic_image(100 + seed)
    H = random_homography(rng, 640, 480, scale_range=(0.6, 1.6))
    warped = warp_image(img, H, rng)
    m = match_images(img, warped)
    assert corner_error_px(m.H_b_a, H, 640, 480) < 1.0
    assert m.n_inliers >= 50
    assert m.x_a_px.shape == m.x_b_px.shape == (m.n_inliers, 2)
    assert m.inlier_pairs.shape == (m.n_inliers, 2) and m.inlier_pairs.dtype == np.int64
    np.testing.assert_allclose(project_points(m.H_b_a, m.x_a_px), m.x_b_px, atol=MatchConfig().inlier_threshold_px)
    assert m.H_b_a[2, 2] == pytest.approx(1.0)


def test_zoom_2x_with_rotation_is_matched():
    """Scale change ~2x (the case the multi-scale invariants exist for)."""
    img = make_synthetic_image(7)
    c = np.array([319.5, 239.5])
    a = np.deg2rad(70.0)
    s = 0.5
    A = s * np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    H = np.eye(3)
    H[:2, :2] = A
    H[:2, 2] = c - A @ c
    warped = warp_image(img, H, np.random.default_rng(3))
    m = match_images(img, warped)
    assert corner_error_px(m.H_b_a, H, 640, 480) < 1.0
    # the matched B points are detected about 1.2**-4 levels below the A points
    fa, fb = extract_features(img), extract_features(warped)
    m2 = match_features(fa, fb)
    dl = fb.level[m2.inlier_pairs[:, 1]] - fa.level[m2.inlier_pairs[:, 0]]
    assert np.median(dl) in (-4, -3)


def test_features_stored_then_matched_equal_match_images():
    img = make_synthetic_image(8, 320, 240)
    H = random_homography(np.random.default_rng(8), 320, 240)
    warped = warp_image(img, H)
    fa, fb = extract_features(img), extract_features(warped)
    # a database stores plain arrays; rebuild the Features from them
    fb2 = Features(**{f.name: getattr(fb, f.name) for f in dataclasses.fields(Features)})
    m1 = match_features(fa, fb2)
    m2 = match_images(img, warped)
    np.testing.assert_allclose(m1.H_b_a, m2.H_b_a)
    assert m1.n_inliers == m2.n_inliers


def test_colour_float_inputs_match():
    img = make_synthetic_image(9, 400, 300)
    H = random_homography(np.random.default_rng(9), 400, 300, scale_range=(0.9, 1.1))
    warped = warp_image(img, H)
    bgr = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    m = match_images(bgr, warped.astype(np.float32) / 255.0)
    assert corner_error_px(m.H_b_a, H, 400, 300) < 1.0


OXFORD_PAIRS = [("boat", 2), ("boat", 3), ("graf", 2)]


@pytest.mark.skipif(not OXFORD.is_dir(), reason=f"Oxford affine data not found at {OXFORD}")
@pytest.mark.parametrize("seq, n", OXFORD_PAIRS)
def test_oxford_pairs_below_1_5_px(seq, n):
    folder = OXFORD / seq
    ext = next(p.suffix for p in folder.glob("img1.*"))
    img1 = cv2.imread(str(folder / f"img1{ext}"), cv2.IMREAD_UNCHANGED)
    imgn = cv2.imread(str(folder / f"img{n}{ext}"), cv2.IMREAD_UNCHANGED)
    H_true = np.loadtxt(folder / f"H1to{n}p")
    m = match_images(img1, imgn)
    err = corner_error_px(m.H_b_a, H_true, img1.shape[1], img1.shape[0])
    assert err < 1.5, f"{seq} 1-{n}: corner error {err:.2f} px with {m.n_inliers} inliers"


# --- bad inputs ----------------------------------------------------------------------------

def test_unrelated_images_raise_degenerate():
    with pytest.raises(DegenerateGeometryError):
        match_images(make_synthetic_image(20), make_synthetic_image(21))


def test_flat_image_raises_degenerate():
    with pytest.raises(DegenerateGeometryError, match="keypoints"):
        match_images(np.full((100, 100), 128, np.uint8), make_synthetic_image(1, 100, 100))


@pytest.mark.parametrize("bad", [np.zeros((0, 0)), np.zeros((5, 5, 5, 5)), np.zeros((10, 10))])
def test_bad_images_raise_input_error(bad):
    with pytest.raises(InputError):
        match_images(bad, make_synthetic_image(1, 100, 100))


def test_mismatched_descriptor_dims_and_types():
    img = make_synthetic_image(2, 200, 200)
    fa = extract_features(img)
    fb = dataclasses.replace(fa, descriptors=fa.descriptors[:, :8])
    with pytest.raises(InputError, match="dimensions"):
        match_features(fa, fb)
    with pytest.raises(InputError, match="Features"):
        match_features(fa, "not features")


def test_match_config_validation_and_verify():
    with pytest.raises(InputError, match="method"):
        MatchConfig(method="lmeds?")
    with pytest.raises(InputError):
        MatchConfig(ratio=1.5)
    with pytest.raises(DegenerateGeometryError):
        verify_homography(np.zeros((3, 2)), np.zeros((3, 2)))
    with pytest.raises(InputError):
        FeatureConfig(n_levels=0)


def test_ransac_method_also_works():
    img = make_synthetic_image(3)
    H = random_homography(np.random.default_rng(3), 640, 480)
    m = match_images(img, warp_image(img, H), MatchConfig(method="ransac"))
    assert corner_error_px(m.H_b_a, H, 640, 480) < 1.0
