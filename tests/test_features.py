"""Tests of relaynav.features: local jet, Schmid–Mohr invariants, whitening, extraction."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import scipy.ndimage as ndi

from relaynav.errors import InputError
from relaynav.features import (FeatureConfig, JET_NAMES, Whitening, check_image, default_whitening,
                               estimate_whitening, extract_features, extract_raw_features,
                               invariants_from_jet, local_jet, photometric_invariants,
                               scale_normalize_jet)
from relaynav.features.invariants import JET_ORDERS
from relaynav.features.synthetic import make_synthetic_image

EPS = np.array([[0.0, 1.0], [-1.0, 0.0]])  # eps_xy = 1, eps_yx = -1


def smooth_image(seed: int = 0, h: int = 160, w: int = 180, blur: float = 3.0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return cv2.GaussianBlur(rng.random((h, w)).astype(np.float32), (0, 0), blur) * 4.0


def jet_tensors(jet: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(n, 2), (n, 2, 2), (n, 2, 2, 2) symmetric derivative tensors of (n, 10) jets; index 0 = x."""
    n = jet.shape[0]
    g = jet[:, 1:3]
    H = np.empty((n, 2, 2))
    T = np.empty((n, 2, 2, 2))
    H[:, 0, 0], H[:, 0, 1], H[:, 1, 0], H[:, 1, 1] = jet[:, 3], jet[:, 4], jet[:, 4], jet[:, 5]
    for i in range(2):
        for j in range(2):
            for k in range(2):
                ny = i + j + k  # number of y indices
                T[:, i, j, k] = jet[:, 6 + ny]
    return g, H, T


def invariants_einsum(jet: np.ndarray) -> np.ndarray:
    """Schmid–Mohr's tensor-contraction definitions, computed independently with einsum."""
    g, H, T = jet_tensors(jet)
    e = EPS
    return np.stack([
        jet[:, 0],
        np.einsum("ni,ni->n", g, g),
        np.einsum("ni,nij,nj->n", g, H, g),
        np.einsum("nii->n", H),
        np.einsum("nij,nji->n", H, H),
        np.einsum("ij,njkl,ni,nk,nl->n", e, T, g, g, g) - np.einsum("ij,njkk,ni,nl,nl->n", e, T, g, g, g),
        np.einsum("niij,nj,nk,nk->n", T, g, g, g) - np.einsum("nijk,ni,nj,nk->n", T, g, g, g),
        -np.einsum("ij,njkl,ni,nk,nl->n", e, T, g, g, g),
        np.einsum("nijk,ni,nj,nk->n", T, g, g, g),
    ], axis=1)


def rotate_jet(jet: np.ndarray, theta: float) -> np.ndarray:
    """Jet of the rotated image, by rotating the derivative tensors exactly."""
    c, s = np.cos(theta), np.sin(theta)
    R = np.array([[c, -s], [s, c]])
    g, H, T = jet_tensors(jet)
    g2 = np.einsum("ai,ni->na", R, g)
    H2 = np.einsum("ai,bj,nij->nab", R, R, H)
    T2 = np.einsum("ai,bj,ck,nijk->nabc", R, R, R, T)
    out = np.empty_like(jet)
    out[:, 0] = jet[:, 0]
    out[:, 1:3] = g2
    out[:, 3], out[:, 4], out[:, 5] = H2[:, 0, 0], H2[:, 0, 1], H2[:, 1, 1]
    out[:, 6], out[:, 7], out[:, 8], out[:, 9] = T2[:, 0, 0, 0], T2[:, 0, 0, 1], T2[:, 0, 1, 1], T2[:, 1, 1, 1]
    return out


# --- local jet ---------------------------------------------------------------------------

@pytest.mark.parametrize("sigma", [1.0, 2.0, 3.3])
def test_local_jet_matches_full_image_gaussian_filter(sigma):
    img = smooth_image(blur=1.0).astype(np.float64)
    rng = np.random.default_rng(1)
    pts = np.stack([rng.integers(0, 180, 40), rng.integers(0, 160, 40)], axis=1).astype(float)
    pts[:3] = [[0, 0], [179, 159], [2, 150]]  # borders: reflect-101 == scipy 'mirror'
    jet = local_jet(img, pts, sigma, moment_corrected=False)
    jet_mc = local_jet(img, pts, sigma)  # the default: moment-corrected kernels
    for k, (ox, oy) in enumerate(JET_ORDERS):
        full = ndi.gaussian_filter(img.astype(np.float64), sigma, order=(oy, ox), mode="mirror")
        ref = full[pts[:, 1].astype(int), pts[:, 0].astype(int)]
        np.testing.assert_allclose(jet[:, k], ref, atol=1e-10 * max(1.0, np.abs(ref).max()),
                                   err_msg=JET_NAMES[k])
        # moment correction only removes the response to the mean level (a DC leak)
        dc = np.abs(img).max() * 1e-3 / sigma ** (ox + oy)
        np.testing.assert_allclose(jet_mc[:, k], ref, atol=0.02 * np.abs(ref).max() + dc,
                                   err_msg=JET_NAMES[k])


def test_moment_corrected_kernels_are_exact_on_cubics():
    """Derivatives of a cubic polynomial at sub-pixel points are exact, offsets are ignored."""
    yy, xx = np.mgrid[0:60, 0:60].astype(np.float64)
    f = 5.0 + 0.3 * xx - 0.2 * yy + 0.01 * xx * yy + 0.002 * xx ** 2 + 1e-4 * xx ** 3 - 2e-4 * xx * yy ** 2
    p = np.array([[30.3, 28.7]])
    x, y = p[0]
    jet = local_jet(f, p, 2.0)[0]
    # smoothing a cubic adds (sigma^2 / 2) (f_xxx + f_xyy) = 2 * (6e-4 - 4e-4) to Lx
    exact = [np.nan, 0.3 + 0.01 * y + 0.004 * x + 3e-4 * x ** 2 - 2e-4 * y ** 2 + 4e-4,
             -0.2 + 0.01 * x - 4e-4 * x * y, 0.004 + 6e-4 * x, 0.01 - 4e-4 * y, -4e-4 * x,
             6e-4, 0.0, -4e-4, 0.0]
    np.testing.assert_allclose(jet[1:], exact[1:], atol=5e-6)
    np.testing.assert_allclose(local_jet(f + 1234.5, p, 2.0)[0, 1:], jet[1:], atol=1e-9)


def test_local_jet_subpixel_agrees_with_taylor_expansion():
    img = smooth_image(blur=4.0)
    p0 = np.array([[90.0, 80.0]])
    d = np.array([0.15, -0.1])
    j0 = local_jet(img, p0, 2.0)[0]
    j1 = local_jet(img, p0 + d, 2.0)[0]
    L, Lx, Ly, Lxx, Lxy, Lyy, Lxxx, Lxxy, Lxyy, Lyyy = j0
    dx, dy = d
    taylor = (L + Lx * dx + Ly * dy + 0.5 * (Lxx * dx * dx + 2 * Lxy * dx * dy + Lyy * dy * dy)
              + (Lxxx * dx ** 3 + 3 * Lxxy * dx * dx * dy + 3 * Lxyy * dx * dy * dy + Lyyy * dy ** 3) / 6)
    assert abs(j1[0] - taylor) < 2e-3 * abs(Lx * dx + Ly * dy) + 1e-7
    # gradient follows the first-order Taylor term of the derivative too
    assert abs(j1[1] - (Lx + Lxx * dx + Lxy * dy)) < 0.05 * abs(j1[1]) + 1e-4


@pytest.mark.parametrize("h, w, dtype", [(60, 70, np.float32), (60, 70, np.float64), (3, 5, np.float32), (1, 9, np.float64)])
def test_local_jet_outside_points_and_tiny_images_reflect_101(h, w, dtype):
    """Points outside the image and images smaller than the kernel: the reflect-101 extension.

    Reference: the same jets on the image padded explicitly (numpy's "reflect" is
    reflect-101, repeated as often as needed), where every point is inside.
    """
    rng = np.random.default_rng(11)
    img = rng.random((h, w)).astype(dtype)
    pad = 30
    big = np.pad(img, pad, mode="reflect")
    pts = np.stack([rng.uniform(-6, w + 5, 50), rng.uniform(-6, h + 5, 50)], axis=1)
    pts[:5] = [[0, 0], [w - 1, h - 1], [-3.4, 0.2], [w + 2.6, h - 0.5], [0.5, -0.5]]
    for sigma in (1.0, 2.0):
        jet = local_jet(img, pts, sigma)
        ref = local_jet(big, pts + pad, sigma)
        tol = (1e-5 if dtype == np.float32 else 1e-12) * np.abs(ref).max(axis=0)
        np.testing.assert_allclose(jet, ref, rtol=0, atol=tol.max())


def test_local_jet_rejects_bad_input():
    with pytest.raises(InputError, match="sigma"):
        local_jet(np.zeros((20, 20)), np.zeros((1, 2)), 0.0)
    with pytest.raises(InputError, match="shape"):
        local_jet(np.zeros((20, 20, 3)), np.zeros((1, 2)), 1.0)
    assert local_jet(np.zeros((20, 20)), np.zeros((0, 2)), 1.0).shape == (0, 10)


# --- invariants ----------------------------------------------------------------------------

def test_invariants_formulas_match_tensor_contractions():
    jet = np.random.default_rng(2).normal(size=(200, 10))
    np.testing.assert_allclose(invariants_from_jet(jet), invariants_einsum(jet), rtol=1e-12, atol=1e-12)


def test_invariants_exactly_invariant_under_jet_rotation():
    jet = np.random.default_rng(3).normal(size=(50, 10))
    ref = invariants_from_jet(jet)
    for theta in np.random.default_rng(4).uniform(-np.pi, np.pi, 7):
        np.testing.assert_allclose(invariants_from_jet(rotate_jet(jet, theta)), ref, atol=1e-11)


def test_mirror_flips_sign_of_invariants_5_and_7_only():
    jet = np.random.default_rng(5).normal(size=(30, 10))
    mirrored = jet * np.array([1, -1, 1, 1, -1, 1, -1, 1, -1, 1])  # x -> -x
    a, b = invariants_from_jet(jet), invariants_from_jet(mirrored)
    sign = np.array([1, 1, 1, 1, 1, -1, 1, -1, 1])
    np.testing.assert_allclose(b, a * sign, atol=1e-12)


@pytest.mark.parametrize("angle_deg", [13.0, 37.5, 90.0, 151.0, -71.0])
def test_invariants_of_rotated_image_patches_change_little(angle_deg):
    """Rotate a smooth image about a point with cv2.warpAffine: invariants barely move.

    The remaining change is warpAffine's interpolation error; it is measured against the
    spread of each invariant over many points (what matching has to tell apart).
    """
    img = smooth_image(seed=6, h=200, w=200, blur=3.0).astype(np.float64)
    sigma = 3.0
    rng = np.random.default_rng(7)
    centres = np.r_[[[100.0, 100.0]], rng.uniform(90, 110, (11, 2))]
    rel = []
    spread = invariants_from_jet(scale_normalize_jet(
        local_jet(img, rng.uniform(40, 160, (300, 2)), sigma), sigma)).std(axis=0)
    for c in centres:
        M = cv2.getRotationMatrix2D((float(c[0]), float(c[1])), angle_deg, 1.0)
        rot = cv2.warpAffine(img, M, (200, 200), flags=cv2.INTER_LANCZOS4, borderMode=cv2.BORDER_REFLECT_101)
        a = invariants_from_jet(scale_normalize_jet(local_jet(img, c[None], sigma), sigma))[0]
        b = invariants_from_jet(scale_normalize_jet(local_jet(rot, c[None], sigma), sigma))[0]
        rel.append(np.abs(b - a) / spread)
    rel = np.array(rel)
    assert np.median(rel) < 0.01 and rel.max() < 0.1, (angle_deg, rel.max(axis=0).round(4))
    # and the derivatives themselves do change (this is not a trivial pass)
    j0 = local_jet(img, centres[:1], sigma)[0]
    M = cv2.getRotationMatrix2D((100.0, 100.0), angle_deg, 1.0)
    j1 = local_jet(cv2.warpAffine(img, M, (200, 200), flags=cv2.INTER_LANCZOS4), centres[:1], sigma)[0]
    assert np.abs(j1[1:3] - j0[1:3]).max() > 0.1 * np.abs(j0[1:3]).max()


def test_real_image_patch_invariants_rotation():
    """Same on a textured image (the synthetic scene) at the descriptor scale."""
    img = make_synthetic_image(7, 240, 240).astype(np.float32)
    img = cv2.GaussianBlur(img, (0, 0), 1.5)
    c = np.array([[120.0, 120.0]])
    sigma = 3.0
    jets0 = np.stack([scale_normalize_jet(local_jet(img, c, s), s) for s in (sigma, 1.44 * sigma)], axis=1)
    v0 = photometric_invariants(jets0)
    for angle in (29.0, 118.0, -160.0):
        M = cv2.getRotationMatrix2D((120.0, 120.0), angle, 1.0)
        rot = cv2.warpAffine(img, M, (240, 240), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT_101)
        jets = np.stack([scale_normalize_jet(local_jet(rot, c, s), s) for s in (sigma, 1.44 * sigma)], axis=1)
        v = photometric_invariants(jets)
        assert np.abs(v - v0).max() < 0.05, (angle, np.abs(v - v0).max())


def test_photometric_invariants_ignore_gain_and_offset():
    img = smooth_image(seed=8).astype(np.float64)
    pts = np.array([[50.0, 60.0], [120.3, 80.7]])
    def vec(im):
        jets = np.stack([scale_normalize_jet(local_jet(im, pts, s), s) for s in (2.0, 2.88)], axis=1)
        return photometric_invariants(jets)
    np.testing.assert_allclose(vec(2.5 * img + 40.0), vec(img), rtol=1e-6, atol=1e-9)


def test_scale_normalization_makes_invariants_comparable_across_zoom():
    """An image zoomed by 1.44 has, at sigma * 1.44, the scale-normalized invariants of sigma."""
    img = smooth_image(seed=9, h=300, w=300, blur=4.0).astype(np.float64)
    z = 1.44
    big = cv2.resize(img, None, fx=z, fy=z, interpolation=cv2.INTER_CUBIC)
    p = np.array([[150.0, 150.0]])
    p_big = (p + 0.5) * z - 0.5
    s = 3.0
    a = invariants_from_jet(scale_normalize_jet(local_jet(img, p, s), s))[0, 1:]
    b = invariants_from_jet(scale_normalize_jet(local_jet(big, p_big, s * z), s * z))[0, 1:]
    wrong = invariants_from_jet(scale_normalize_jet(local_jet(big, p_big, s), s))[0, 1:]
    err = np.abs(a - b) / np.abs(a).max()
    assert err.max() < 0.03, err
    assert np.abs(a - wrong).max() > 5 * np.abs(a - b).max()


# --- whitening -------------------------------------------------------------------------------

def test_whitening_round_trips_and_whitens(tmp_path):
    rng = np.random.default_rng(10)
    A = rng.normal(size=(6, 6))
    diffs = rng.normal(size=(5000, 6)) @ A.T
    wh = estimate_whitening(rng.normal(size=(100, 6)), diffs)
    white = wh.apply(diffs) - wh.apply(np.zeros((1, 6)))
    np.testing.assert_allclose(np.cov(white.T, bias=True), np.eye(6), atol=0.05)
    again = Whitening.from_arrays(wh.to_arrays())
    np.testing.assert_array_equal(again.W, wh.W)
    np.savez(tmp_path / "w.npz", **wh.to_arrays())
    loaded = Whitening.from_arrays(np.load(tmp_path / "w.npz", allow_pickle=False))
    np.testing.assert_array_equal(loaded.mean, wh.mean)
    wh.save_json(tmp_path / "w.json", note="test")
    np.testing.assert_allclose(Whitening.load_json(tmp_path / "w.json").W, wh.W, rtol=1e-15)
    # Mahalanobis == Euclidean on whitened vectors
    a, b = rng.normal(size=6), rng.normal(size=6)
    S = diffs.T @ diffs / len(diffs)
    maha = np.sqrt((a - b) @ np.linalg.solve(S, a - b))
    eucl = np.linalg.norm(wh.apply(a[None]) - wh.apply(b[None]))
    assert abs(maha - eucl) < 1e-4 * maha


def test_whitening_apply_in_blocks_equals_one_product():
    """apply() takes the product in row blocks (BLAS in the calling thread): same result."""
    rng = np.random.default_rng(12)
    for d in (3, 24, 300):
        wh = Whitening(mean=rng.normal(size=d), W=rng.normal(size=(d, d)))
        for n in (0, 1, 113, 114, 2500):
            v = rng.normal(size=(n, d))
            out = wh.apply(v)
            assert out.shape == (n, d) and out.dtype == np.float32
            np.testing.assert_allclose(out, (v - wh.mean) @ wh.W.T, rtol=1e-6, atol=1e-6 * np.sqrt(d))


def test_whitening_rejects_bad_arrays():
    with pytest.raises(InputError, match="W"):
        Whitening(mean=np.zeros(3), W=np.eye(4))
    with pytest.raises(InputError, match="missing"):
        Whitening.from_arrays({"W": np.eye(2)})
    with pytest.raises(InputError, match="k > d"):
        estimate_whitening(np.zeros((3, 4)), np.zeros((3, 4)))


def test_default_whitening_fits_default_config():
    wh = default_whitening()
    assert wh.dim == FeatureConfig().descriptor_dim == 24
    assert np.all(np.isfinite(wh.W)) and np.linalg.matrix_rank(wh.W) == wh.dim


# --- images and extraction -----------------------------------------------------------------

@pytest.mark.parametrize("bad, match", [
    (np.zeros((0, 10)), "empty"),
    (np.zeros((10, 10, 3, 2)), "shape"),
    (np.zeros((40, 40, 2)), "channels"),
    (np.zeros((40, 40), bool), "dtype"),
    (np.full((40, 40), np.nan), "non-finite"),
    (np.zeros((8, 100)), "too small"),
    (np.array([["a"]]), "dtype"),
])
def test_check_image_rejects(bad, match):
    with pytest.raises(InputError, match=match):
        check_image(bad)


def test_gray_colour_uint8_float_uint16_give_the_same_features():
    gray = make_synthetic_image(11, 320, 240)
    ref = extract_features(gray)
    assert len(ref) > 300
    bgr = np.dstack([gray] * 3)
    from scipy.spatial import cKDTree
    for variant in (bgr, gray.astype(np.float64) / 255.0, gray.astype(np.uint16) * 257, gray[:, :, None],
                    gray.astype(np.float32) * 3.0 + 7.0):
        f = extract_features(variant)
        assert abs(len(f) - len(ref)) <= 0.02 * len(ref)
        # float rounding may swap a few near-equal Harris corners; the rest are identical
        d, j = cKDTree(f.keypoints_px).query(ref.keypoints_px)
        same = d < 1e-3
        assert same.mean() > 0.97
        # (a signed 4th root near 0 can amplify float rounding in a rare component)
        diff = np.abs(f.descriptors[j[same]] - ref.descriptors[same])
        assert np.quantile(diff, 0.999) < 1e-2 and np.median(diff) < 1e-4


def test_features_do_not_depend_on_the_thread_count():
    """Detection runs its levels on cv2.getNumThreads() threads: same result on one."""
    images = [make_synthetic_image(14 + i, 320, 240) for i in range(2)]
    ref = [extract_features(im) for im in images]
    n = cv2.getNumThreads()
    try:
        cv2.setNumThreads(1)
        one = [extract_features(im) for im in images]
    finally:
        cv2.setNumThreads(n)
    for a, b in zip(ref, one):
        np.testing.assert_array_equal(a.keypoints_px, b.keypoints_px)
        np.testing.assert_array_equal(a.descriptors, b.descriptors)
        np.testing.assert_array_equal(a.level, b.level)


def test_features_layout_and_any_size():
    for w, h in ((640, 480), (123, 77), (17, 300)):
        f = extract_features(make_synthetic_image(12, w, h))
        n = len(f)
        assert f.keypoints_px.shape == (n, 2) and f.descriptors.shape == (n, 24)
        assert f.descriptors.dtype == np.float32 and f.level.shape == (n,) and f.scale.shape == (n,)
        assert f.image_size == (w, h)
        if n:
            assert f.keypoints_px[:, 0].min() >= 0 and f.keypoints_px[:, 0].max() <= w - 1
            assert f.keypoints_px[:, 1].min() >= 0 and f.keypoints_px[:, 1].max() <= h - 1
            np.testing.assert_allclose(f.scale, 1.2 ** f.level, rtol=0.05)
    assert len(extract_features(np.full((100, 100), 0.5))) == 0  # flat: no corners


def test_harris_points_lie_on_corners_with_subpixel_accuracy():
    img = np.zeros((200, 200), np.float32)
    img[60:140, 50:150] = 1.0  # corners at (49.5, 59.5), (149.5, 59.5), ... in pixel centres
    img = cv2.GaussianBlur(img, (0, 0), 0.8)
    f = extract_features(img, FeatureConfig(n_levels=1))
    true = np.array([[49.5, 59.5], [149.5, 59.5], [49.5, 139.5], [149.5, 139.5]])
    d = np.linalg.norm(f.keypoints_px[:, None] - true[None], axis=2)
    assert np.all(d.min(axis=0) < 1.5)  # every corner found (Harris sits inside the corner)


def test_multiscale_levels_cover_zoom():
    """A point of a 1.44x zoom-out is detected two levels lower, with a close descriptor."""
    img = make_synthetic_image(13, 640, 480)
    z = 1.2 ** 2
    small = cv2.resize(img, (round(640 / z), round(480 / z)), interpolation=cv2.INTER_AREA)
    pa, ra, la, _, _ = extract_raw_features(img)
    pb, rb, lb, _, _ = extract_raw_features(small)
    wh = default_whitening()
    da, db = wh.apply(ra), wh.apply(rb)
    sx = 640 / small.shape[1]
    mapped = (pa + 0.5) / sx - 0.5
    from scipy.spatial import cKDTree
    dist, j = cKDTree(pb).query(mapped, distance_upper_bound=0.7)
    ok = np.isfinite(dist) & (la >= 2)
    ok[ok] &= lb[j[ok]] == la[ok] - 2
    assert ok.sum() > 50
    same = np.linalg.norm(da[ok] - db[j[ok]], axis=1)
    rng = np.random.default_rng(0)
    other = np.linalg.norm(da[ok] - db[rng.integers(0, len(db), ok.sum())], axis=1)
    assert np.median(same) < 0.3 * np.median(other)


def test_feature_config_validation():
    with pytest.raises(InputError):
        FeatureConfig(scale_factor=1.0)
    with pytest.raises(InputError):
        FeatureConfig(descriptor_level_offsets=())
    with pytest.raises(InputError, match="whitening"):
        extract_features(make_synthetic_image(1, 100, 100), FeatureConfig(descriptor_level_offsets=(0, 1)))
