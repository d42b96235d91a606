"""Evidence for planar self-calibration: a synthetic table, the excursion a camera needs, and the Oxford sequences.

(a) Synthetic: relaynav's default camera (640x480, vertical FOV 60 deg) views the plane
    z = 0 from a workspace sweep (0.35-0.55 m, tilt <= 25 deg, any roll); collineations by
    DLT on 60 projected points, exact or with 0.5 px noise; start off by 50 % on each of
    fx, fy, cx, cy. Per (views, noise): median and worst errors over the trials, the share
    within 1 % / 3 px, refusals, and the RMS of error / reported std (1 if honest).
(c) Excursion: how large a change of orientation to the plane determines K. From the
    fronto-parallel goal view of ``relaynav run`` (0.45 m above the plane), 10 more views
    tilted from the plane normal by up to TILT: "one-axis" (tilts 0..TILT about one
    axis, the views of a path that turns one way) or "cone" (TILT in 10 azimuths around
    the normal, the views of an excursion); any roll; 60 points, pixel noise 0.5 or 1 px,
    start 50 % off. Per row: refusals, the median and worst focal-length error of the
    accepted estimates, the share within 2 %.
(b) Oxford affine graf and boat (one planar scene per sequence): collineations img1 ->
    imgN (N = 2..6) from OpenCV SIFT + ratio test + relaynav's MAGSAC + DLT refit on the
    inliers, compared with the ground-truth H1toNp; self-calibration on all views and
    leave-one-out, with the estimated and with the ground-truth collineations.

Usage::

    .venv/bin/python tools/eval_self_calibration.py [--trials 20] [--skip-synthetic]
        [--skip-oxford] [--skip-excursion] [--data DIR]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial import cKDTree

from relaynav.errors import RelaynavError
from relaynav.geometry.camera import intrinsics_from_fov
from relaynav.geometry.homography import estimate_collineation
from relaynav.geometry.self_calibration.planar import estimate_intrinsics_planar
from relaynav.geometry.self_calibration.view_graph import collineations_to_reference
from relaynav.geometry.synthetic import plane_collineations, sweep_pose

DEFAULT_DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "oxford-affine"
SIZE = (640, 480)


# ----------------------------------------------------------------------- synthetic

def synthetic_table(views=(5, 10, 50, 200), noises=(0.0, 0.5), trials: int = 20, seed: int = 0) -> None:
    K = intrinsics_from_fov(*SIZE, 60)
    print(f"(a) synthetic: K true fx = fy = {K[0, 0]:.2f}, cx = {K[0, 2]:.1f}, cy = {K[1, 2]:.1f}; "
          f"start fx, fy, cx, cy x (1.5, 0.5, 1.5, 0.5); {trials} trials per row "
          f"(fewer for 200 views); views = collineations from view 0 (images = views + 1)")
    print(f"{'views':>5} {'noise':>5} | {'median |error|':^34} | {'worst |error|':^34} | "
          f"{'ok':>5} {'refused':>7} {'z rms':>5} {'s/run':>5}")
    print(f"{'':>5} {'px':>5} | {'fx %':>8} {'fy %':>8} {'cx px':>8} {'cy px':>8} | "
          f"{'fx %':>8} {'fy %':>8} {'cx px':>8} {'cy px':>8} |")
    for m in views:
        for noise in noises:
            n_trials = trials if m < 200 else max(3, trials // 4)
            errs, zs, refused, t0 = [], [], 0, time.perf_counter()
            for k in range(n_trials):
                rng = np.random.default_rng([seed, m, int(noise * 10), k])
                poses = [sweep_pose(rng) for _ in range(m + 1)]
                G = plane_collineations(K, SIZE, poses, rng, noise)
                K0 = K * np.array([[1.5, 1, 1.5], [1, 0.5, 0.5], [1, 1, 1]])
                try:
                    res = estimate_intrinsics_planar(G, SIZE, K_init=K0)
                except RelaynavError:
                    refused += 1
                    continue
                px = np.array([res.K[0, 0] - K[0, 0], res.K[1, 1] - K[1, 1],
                               res.K[0, 2] - K[0, 2], res.K[1, 2] - K[1, 2]])
                errs.append(px / np.array([K[0, 0] / 100, K[1, 1] / 100, 1, 1]))
                if noise > 0:
                    zs.append(px / res.std)
            dt = (time.perf_counter() - t0) / n_trials
            if errs:
                a = np.abs(np.array(errs))
                ok = np.mean(np.all(a[:, :2] < 1.0, axis=1) & np.all(a[:, 2:] < 3.0, axis=1))
                med, worst = np.median(a, axis=0), a.max(axis=0)
                z = f"{np.sqrt(np.mean(np.array(zs) ** 2)):5.2f}" if zs else "    -"
                print(f"{m:>5} {noise:>5.1f} | " + " ".join(f"{v:8.3f}" for v in med) + " | "
                      + " ".join(f"{v:8.3f}" for v in worst)
                      + f" | {100 * ok:4.0f}% {refused:>3}/{n_trials:<3} {z} {dt:5.2f}")
            else:
                print(f"{m:>5} {noise:>5.1f} | all {n_trials} refused")


# ----------------------------------------------------------------------- excursion

def tilted_pose(tilt_rad: float, azimuth_rad: float, roll_rad: float, distance_m: float = 0.45) -> np.ndarray:
    """``T_world_cam`` looking at the origin of the plane ``z = 0`` from ``distance_m``, its
    optical axis tilted by ``tilt_rad`` from the plane normal towards ``azimuth_rad``."""
    d = np.array([np.sin(tilt_rad) * np.cos(azimuth_rad), np.sin(tilt_rad) * np.sin(azimuth_rad), np.cos(tilt_rad)])
    z = -d
    a = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(a, z)
    x /= np.linalg.norm(x)
    x = np.cos(roll_rad) * x + np.sin(roll_rad) * np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([x, np.cross(z, x), z])
    T[:3, 3] = distance_m * d
    return T


def excursion_views(mode: str, tilt_deg: float, m: int, rng: np.random.Generator) -> list[np.ndarray]:
    """The fronto-parallel view and ``m`` tilted ones (see the module doc, (c))."""
    th = np.deg2rad(tilt_deg)
    if mode == "one-axis":
        tilts, azs = np.linspace(0.0, th, m + 1), np.full(m + 1, rng.uniform(0, 2 * np.pi))
    else:
        tilts = np.r_[0.0, np.full(m, th)]
        azs = np.r_[0.0, rng.uniform(0, 2 * np.pi) + np.linspace(0, 2 * np.pi, m, endpoint=False)]
    return [tilted_pose(a, b, c) for a, b, c in zip(tilts, azs, rng.uniform(0, 2 * np.pi, m + 1))]


def excursion_table(tilts=(4, 8, 12, 16, 20, 30), noises=(0.5, 1.0), m: int = 10, trials: int = 20,
                    seed: int = 0) -> None:
    K = intrinsics_from_fov(*SIZE, 60)
    print(f"\n(c) excursion: {m} views besides the fronto-parallel one, {trials} trials per row; "
          f"focal-length error = max(|fx|, |fy|) relative")
    print(f"{'mode':>8} {'noise':>5} {'tilt':>5} | {'refused':>7} {'median %':>8} {'worst %':>8} {'<= 2 %':>6}")
    for mode in ("one-axis", "cone"):
        for noise in noises:
            for tilt in tilts:
                errs, refused = [], 0
                for k in range(trials):
                    rng = np.random.default_rng([seed, k, int(tilt), int(noise * 10)])
                    G = plane_collineations(K, SIZE, excursion_views(mode, tilt, m, rng), rng, noise)
                    K0 = K * np.array([[1.5, 1, 1.5], [1, 0.5, 0.5], [1, 1, 1]])
                    try:
                        res = estimate_intrinsics_planar(G, SIZE, K_init=K0)
                    except RelaynavError:
                        refused += 1
                        continue
                    errs.append(100 * max(abs(res.K[0, 0] / K[0, 0] - 1), abs(res.K[1, 1] / K[1, 1] - 1)))
                e = np.array(errs)
                within = np.sum(e <= 2.0) / trials
                stats = f"{np.median(e):8.2f} {e.max():8.2f}" if len(e) else f"{'-':>8} {'-':>8}"
                print(f"{mode:>8} {noise:5.1f} {tilt:5.0f} | {refused:>3}/{trials:<3} {stats} {100 * within:5.0f}%",
                      flush=True)


# -------------------------------------------------------------------------- Oxford

def load_sequence(data: Path, seq: str):
    folder = data / seq
    ext = next(p.suffix for p in folder.glob("img1.*"))
    imgs = [cv2.imread(str(folder / f"img{n}{ext}"), cv2.IMREAD_GRAYSCALE) for n in range(1, 7)]
    H_true = [np.loadtxt(folder / f"H1to{n}p") for n in range(2, 7)]
    return imgs, H_true


def sift_features(sift, img):
    kps, desc = sift.detectAndCompute(img, None)
    return np.array([k.pt for k in kps], float), desc


def sift_collineation(f1, f2, ratio: float = 0.8, threshold_px: float = 1.5, G_pred=None,
                      radius_px: float = 25.0, seed: int = 0):
    """``G_2_1`` from SIFT + ratio test + MAGSAC + DLT refit on the inliers.

    With ``G_pred`` (a predicted ``G_2_1``) the matching is guided: the candidates of a
    keypoint of image 1 are the keypoints of image 2 within ``radius_px`` of its
    predicted position, and the ratio test runs among those.
    Returns ``(G, n_inliers, n_matches, rms_px)``.
    """
    (x1, d1), (x2, d2) = f1, f2
    if G_pred is None:
        knn = cv2.BFMatcher(cv2.NORM_L2).knnMatch(d1, d2, k=2)
        pairs = [(m[0].queryIdx, m[0].trainIdx) for m in knn
                 if len(m) == 2 and m[0].distance < ratio * m[1].distance]
    else:
        y = np.column_stack([x1, np.ones(len(x1))]) @ G_pred.T
        y = y[:, :2] / y[:, 2:]
        tree = cKDTree(x2)
        pairs = []
        for i, cand in enumerate(tree.query_ball_point(y, radius_px)):
            if not cand:
                continue
            dist = np.linalg.norm(d2[cand].astype(float) - d1[i].astype(float), axis=1)
            order = np.argsort(dist)
            if len(cand) == 1 or dist[order[0]] < ratio * dist[order[1]]:
                pairs.append((i, cand[order[0]]))
    idx = np.array(pairs, int).reshape(-1, 2)
    est = estimate_collineation(x1[idx[:, 0]], x2[idx[:, 1]], threshold_px=threshold_px, seed=seed)
    return est.G_dst_src, est.n_inliers, len(idx), est.rms_px


def corner_error_px(G, H, W, Hh):
    c = np.array([[0, 0, 1], [W - 1, 0, 1], [W - 1, Hh - 1, 1], [0, Hh - 1, 1]], float)
    a, b = c @ G.T, c @ H.T
    return float(np.mean(np.linalg.norm(a[:, :2] / a[:, 2:] - b[:, :2] / b[:, 2:], axis=1)))


def similarity_part(G, W, Hh):
    """Zoom (scale), in-plane angle (deg) and perspective strength of G in centred coordinates.

    Perspective = ``|(g31, g32)| max(W, H)`` after centring and scaling by max(W, H): the
    relative change of the projective depth across the image (0 for an affine map).
    """
    s = max(W, Hh)
    T = np.array([[1 / s, 0, -(W - 1) / 2 / s], [0, 1 / s, -(Hh - 1) / 2 / s], [0, 0, 1]])
    Gn = T @ G @ np.linalg.inv(T)
    Gn = Gn / Gn[2, 2]
    A = Gn[:2, :2]
    zoom = np.sqrt(abs(np.linalg.det(A)))
    ang = np.degrees(np.arctan2(A[1, 0] - A[0, 1], A[0, 0] + A[1, 1]))
    return zoom, ang, float(np.linalg.norm(Gn[2, :2]))


def fmt_result(res) -> str:
    K, sd = res.K, res.std
    return (f"fx {K[0, 0]:7.1f} ± {sd[0]:5.1f}  fy {K[1, 1]:7.1f} ± {sd[1]:5.1f}  "
            f"cx {K[0, 2]:6.1f} ± {sd[2]:5.1f}  cy {K[1, 2]:6.1f} ± {sd[3]:5.1f}  "
            f"(views {res.n_views}, rms {res.residual_rms:.1e}, start {res.start})")


def calibrate_and_print(label: str, G, size, K_init, square: bool, pp=None) -> None:
    try:
        res = estimate_intrinsics_planar(G, size, K_init=K_init, square_pixels=square, principal_point=pp)
        print(f"    {label:<22} {fmt_result(res)}")
        if not res.inlier_views.all():
            print(f"    {'':<22} rejected views {(np.flatnonzero(~res.inlier_views) + 2).tolist()} (imgN)")
    except RelaynavError as exc:
        text = str(exc)
        short = text.split(";")[0] if "do not determine K" in text else text
        print(f"    {label:<22} REFUSED: {short}")
        if "do not determine K" in text:
            # The same fit without the acceptance test, to show what the data say.
            try:
                res = estimate_intrinsics_planar(G, size, K_init=K_init, square_pixels=square,
                                                 principal_point=pp, max_rel_std=np.inf)
                print(f"    {'  (untrusted fit)':<22} {fmt_result(res)}")
            except RelaynavError as exc2:
                print(f"    {'  (untrusted fit)':<22} {exc2}")


def oxford(data: Path) -> None:
    print("\n(b) Oxford affine: collineations img1 -> imgN (N = 2..6), SIFT + ratio 0.8 + MAGSAC + DLT refit;\n"
          "    direct (ratio test on the whole image), chain of consecutive pairs, and guided by the chain (used)")
    sift = cv2.SIFT_create()
    for seq in ("graf", "boat"):
        imgs, H_true = load_sequence(data, seq)
        Hh, W = imgs[0].shape
        size = (W, Hh)
        feats = [sift_features(sift, im) for im in imgs]
        # Consecutive pairs (moderate viewpoint changes), chained to img1 by the view-graph
        # helper; the chain then guides the direct matching img1 -> imgN.
        edges = {}
        for n in range(1, 6):
            edges[(n, n + 1)] = sift_collineation(feats[n - 1], feats[n])[0]
        chained = collineations_to_reference(edges, reference=1)
        G_est = []
        print(f"\n  {seq} ({W}x{Hh})")
        print(f"    {'N':>2} {'direct vs GT px':>15} {'chain vs GT px':>14} | guided: {'matches':>7} {'inliers':>7} "
              f"{'rms px':>6} {'vs GT px':>8} | GT: zoom, rotation deg, perspective")
        for n in range(2, 7):
            H = H_true[n - 2]
            try:
                direct = f"{corner_error_px(sift_collineation(feats[0], feats[n - 1])[0], H, W, Hh):15.2f}"
            except RelaynavError:
                direct = f"{'failed':>15}"
            G, n_in, n_match, rms = sift_collineation(feats[0], feats[n - 1], G_pred=chained[n])
            G_est.append(G)
            z, a, p = similarity_part(H, W, Hh)
            print(f"    {n:>2} {direct} {corner_error_px(chained[n], H, W, Hh):14.2f} | {'':>7} {n_match:>7} "
                  f"{n_in:>7} {rms:6.2f} {corner_error_px(G, H, W, Hh):8.2f} | {z:5.2f} {a:7.1f} {p:8.3f}")
        if seq == "boat":
            print("    note: boat is rotation about the optical axis + zoom of a distant scene: the GT maps are\n"
                  "    near-similarities (perspective <= 0.02 up to img5), so the circular points barely move and\n"
                  "    the focal length is unobservable (K diag(s, s, 1) explains them as well); the scale\n"
                  "    0.88 .. 0.36 is mostly zoom, i.e. a different K per view, which breaks the one-K model.\n"
                  "    Both make a refusal the right answer; the principal point is the one thing the\n"
                  "    near-similarities tell (their common fixed point, if the rotation is about the axis).")
        # A nominal start: 50 deg horizontal field of view, principal point at the centre.
        f0 = 0.5 * W / np.tan(np.radians(25))
        K_init = np.array([[f0, 0, (W - 1) / 2], [0, f0, (Hh - 1) / 2], [0, 0, 1]])
        centre = ((W - 1) / 2, (Hh - 1) / 2)
        # The last model, f alone with the principal point at the image centre (3 unknowns
        # with the normal), is the usual fallback when the views cannot place the point.
        for square, pp in ((False, None), (True, None), (True, centre)):
            model = ("fx = fy (square pixels)" if square else "fx, fy, cx, cy") + (
                ", principal point fixed at the image centre" if pp else "")
            print(f"   model {model}; K_init fx = fy = {f0:.0f} (50 deg HFOV), centre")
            for name, G in (("SIFT", G_est), ("ground truth", H_true)):
                calibrate_and_print(f"{name}, all 5", G, size, K_init, square, pp)
                for leave in range(5):
                    sub = [g for i, g in enumerate(G) if i != leave]
                    calibrate_and_print(f"{name}, without img{leave + 2}", sub, size, K_init, square, pp)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA)
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--skip-synthetic", action="store_true")
    ap.add_argument("--skip-oxford", action="store_true")
    ap.add_argument("--skip-excursion", action="store_true")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    if not args.skip_synthetic:
        synthetic_table(trials=args.trials)
    if not args.skip_excursion:
        excursion_table(trials=args.trials)
    if not args.skip_oxford:
        oxford(args.data)
    print(f"\ntotal {time.perf_counter() - t0:.1f} s")


if __name__ == "__main__":
    main()
