"""The optimal path through the image memory: relays as feature sources (spec section 8).

The paper's relay path visits every relay pose (:mod:`relaynav.planning.relay`); the
relays are needed for their *features*, not their poses. Once the chain gives the start
pose ``(R_0, c̄_0)`` in the goal frame (spec section 4, the normal fixed), the camera
follows the section 3 path from start to goal,

    R(t) = R_0 (R_0^T)^q(t),     c̄(t) = (1 - q(t)) c̄_0,

and at each time the servo is fed with the features of whichever chain images see what
the planned camera sees. Each image ``r`` of the chain (``I_0`` the start ... ``I_N`` the
goal) is a *source* of plane points ``x_r`` (its links' matched corners), localized by the
chain; a point's goal-frame position is ``X_f = R_r^T (Z_r K̂^-1 x_r - b̄_r)`` with the plane
depth ``Z_r = d_r / (n_r^T K̂^-1 x_r)`` (``n_r = R_r n``, ``d_r = 1 - n^T c̄_r`` in units of
``d^f``), and its planned image at ``t`` is ``x(t) ~ K̂ R(t) (X_f - c̄(t))``, the depth
``d̂^f`` times the third component (equivalently ``K̂ H_{t<-r} K̂^-1 x_r`` of spec section 8).

Visibility weights (spec section 8, Garcia-Aracil et al., T-RO 2005): each point's weight
``W`` is the product of smooth ramps of its margins — inside the image by more than
``margin_px``, the angle between its viewing rays from image ``r`` and from the planned
camera under ``max_angle_deg``, the scale ratio ``Z_t / Z_r`` within ``[1/max_scale,
max_scale]`` — so that features enter and leave without a jump of the command. Near the
goal the goal image's own points take over: the other sources fade out as the goal's
weighted count rises (their predictions carry the chain's error; the goal's are exact).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from relaynav.errors import InputError, PlanningError
from relaynav.geometry.camera import check_intrinsics, to_homogeneous
from relaynav.geometry.rotations import matrix_from_rotvec, rotvec_from_matrix
from relaynav.planning.relay import RelayChainData, localize_chain
from relaynav.geometry.interpolation import smoothstep
from relaynav.planning.timing import check_criterion, check_normalized_time, timing_peak, timing_q

#: starting values of spec section 8, to tune, not laws.
DEFAULT_MARGIN_PX = 20.0  # at 640 px width; scaled with the image width
DEFAULT_MAX_ANGLE_DEG = 45.0
DEFAULT_MAX_SCALE = 2.0
#: a view is covered when this many features of weight >= 0.5 span COVERAGE_AREA of the image.
COVERAGE_MIN_FEATURES = 12
COVERAGE_AREA = 0.10


@dataclass(frozen=True)
class CoverageSample:
    """Coverage of the planned view at normalized time ``t``.

    n_usable : features of weight >= 0.5; area_fraction : their convex hull over the image
    area; covered : both above the section 8 bounds; sources : (r, n_usable_r) per source.
    """

    t: float
    n_usable: int
    area_fraction: float
    covered: bool
    sources: tuple


@dataclass(frozen=True, eq=False)
class OptimalRelayPlan:
    """The straight start-to-goal path with the chain images as feature sources.

    Normalized time ``t`` in [0, 1]. Features of all sources are stacked; ``source_of``
    gives each row's source image (0 = start, N = goal) and ``x_source_px`` its position
    there.

    Attributes
    ----------
    K : (3, 3) K̂. d_goal : d̂^f. criterion : the timing law.
    R0 : (3, 3) goal frame seen from the start camera; c0_scaled : (3,) start centre / d^f.
    n : (3,) plane normal in the goal frame.
    X_goal : (m, 3) every feature's position in the goal frame, units of d^f.
    source_of : (m,) int. x_source_px : (m, 2). source_R, source_c : per source pose.
    chain_error_px : (N,) the chain check of each link (max px).
    path : None for the straight path (spec section 3), else a bent path through
        localized poses (:class:`relaynav.planning.bends.BentPath`: ``poses(q)`` and
        ``duration``); bends : what the search for it found
        (:class:`relaynav.planning.bends.BendReport`), or None when it was not searched.
    on_plane : (m,) bool, each feature on the chain's plane; None when all are (the
        default: off-plane points are planned only with ``off_plane=True``).
    prisms : the blocks the off-plane points show (:mod:`relaynav.planning.occlusion`):
        a feature hidden by one in a planned view has weight 0 there.
    """

    K: np.ndarray
    d_goal: float
    criterion: str
    R0: np.ndarray
    c0_scaled: np.ndarray
    n: np.ndarray
    X_goal: np.ndarray
    source_of: np.ndarray
    x_source_px: np.ndarray
    source_R: np.ndarray
    source_c: np.ndarray
    chain_error_px: np.ndarray
    image_size: tuple
    margin_px: float
    max_angle_deg: float
    max_scale: float
    path: object = None
    bends: object = None
    on_plane: np.ndarray | None = None
    prisms: tuple = ()

    @property
    def n_sources(self) -> int:
        return len(self.source_R)

    @property
    def n_points(self) -> int:
        return len(self.X_goal)

    @property
    def goal_rows(self) -> np.ndarray:
        """Rows of the goal image's own features."""
        return np.flatnonzero(self.source_of == self.n_sources - 1)

    @property
    def theta0_rad(self) -> float:
        return float(np.linalg.norm(rotvec_from_matrix(self.R0)))

    def _poses(self, t1):
        """(m, 3, 3) goal frame seen from the planned camera, (m, 3) its centre / d^f."""
        q = timing_q(t1, self.criterion)
        if self.path is not None:
            return self.path.poses(q)
        rv = rotvec_from_matrix(self.R0.T)
        R = np.einsum("ij,mjk->mik", self.R0, matrix_from_rotvec(np.outer(q, rv)).reshape(-1, 3, 3))
        c = (1.0 - q)[:, None] * self.c0_scaled
        return R, c

    def plane_only(self) -> "OptimalRelayPlan":
        """The plan with its off-plane features removed and its blocks kept: the servo
        tracks the plane's points, the blocks still hide them (:mod:`relaynav.planning.occlusion`)."""
        if self.on_plane is None:
            return self
        import dataclasses

        from relaynav.planning.occlusion import Prism

        keep = self.on_plane
        prisms = tuple(Prism(p.A, p.b, np.zeros(0, dtype=int), p.height) for p in self.prisms)
        return dataclasses.replace(self, X_goal=self.X_goal[keep], source_of=self.source_of[keep],
                                   x_source_px=self.x_source_px[keep], on_plane=None, prisms=prisms)

    @property
    def is_straight(self) -> bool:
        """True for the straight start-to-goal path (no bend)."""
        return self.path is None

    def camera_pose(self, t):
        """4x4 ``T_goal_cam`` (units of d_goal); t (m,) gives (m, 4, 4)."""
        t1, scalar = check_normalized_time(t)
        T = self.poses_matrix(*self._poses(t1))
        return T[0] if scalar else T

    def poses_matrix(self, R, c) -> np.ndarray:
        """(m, 4, 4) ``T_goal_cam`` (units of d_goal) of poses ``R`` (m, 3, 3) (goal frame
        seen from the camera) and ``c`` (m, 3) (centres / d^f)."""
        T = np.tile(np.eye(4), (len(R), 1, 1))
        T[:, :3, :3] = np.transpose(R, (0, 2, 1))
        T[:, :3, 3] = self.d_goal * c
        return T

    def _cam_points_at(self, R, c):
        """(m, n, 3) every feature in the frame of cameras ``(R, c)`` (units of d^f)."""
        return np.einsum("mij,mnj->mni", R, self.X_goal[None] - c[:, None, :])

    def _cam_points(self, t1):
        """(m, n, 3) every feature in the planned camera's frame (units of d^f), (m, 3) its centre."""
        R, c = self._poses(t1)
        return self._cam_points_at(R, c), c

    def _pixels(self, P):
        with np.errstate(divide="ignore", invalid="ignore"):
            h = P @ self.K.T
            return h[..., :2] / h[..., 2:3]

    def points(self, t):
        """Planned pixel positions of every feature: (m_feat, 2) or (m, m_feat, 2)."""
        t1, scalar = check_normalized_time(t)
        x = self._pixels(self._cam_points(t1)[0])
        return x[0] if scalar else x

    def depths(self, t):
        """Planned depths (units of d_goal): (m_feat,) or (m, m_feat)."""
        t1, scalar = check_normalized_time(t)
        z = self.d_goal * self._cam_points(t1)[0][..., 2]
        return z[0] if scalar else z

    def weights(self, t):
        """Visibility weights in [0, 1] of every feature: (m_feat,) or (m, m_feat) (module doc)."""
        t1, scalar = check_normalized_time(t)
        w = self.weights_at(*self._poses(t1))
        return w[0] if scalar else w

    def weights_at(self, R, c) -> np.ndarray:
        """(m, m_feat) visibility weights of every feature seen from cameras ``R`` (m, 3, 3)
        (goal frame seen from the camera), ``c`` (m, 3) (centres / d^f): any pose, on the
        path or not (the bends' search tries candidate segments with it)."""
        P = self._cam_points_at(R, c)
        W_img, H_img = self.image_size
        x = self._pixels(P)
        border = np.minimum.reduce([x[..., 0] + 0.5, W_img - 0.5 - x[..., 0], x[..., 1] + 0.5, H_img - 0.5 - x[..., 1]])
        w_img = smoothstep(np.nan_to_num(border, nan=-1.0) / self.margin_px)
        # viewing rays from the source camera and from the planned camera
        ray_r = self.X_goal - self.source_c[self.source_of]
        ray_t = self.X_goal[None] - c[:, None, :]
        cosang = np.einsum("nj,mnj->mn", ray_r, ray_t) / (
            np.linalg.norm(ray_r, axis=1)[None] * np.linalg.norm(ray_t, axis=2))
        ang = np.degrees(np.arccos(np.clip(cosang, -1.0, 1.0)))
        w_ang = smoothstep((self.max_angle_deg - ang) / (self.max_angle_deg / 3.0))
        z_r = np.einsum("nj,nj->n", self.source_R[self.source_of][:, 2, :], ray_r)
        z_t = P[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            ls = np.abs(np.log(np.where(z_t > 0, z_t / z_r[None], np.nan)) / np.log(self.max_scale))
        w_scale = smoothstep(np.nan_to_num((1.0 - ls) / 0.5, nan=-1.0))
        w = w_img * w_ang * w_scale * (z_t > 0)
        if self.prisms:
            from relaynav.planning.occlusion import occlusion_weights

            w = w * occlusion_weights(self.prisms, self.X_goal, c)
        return w

    def coverage_at(self, R, c, *, between_samples: bool = False):
        """``(n_usable (m,), area_fraction (m,), covered (m,))`` of cameras ``(R, c)`` (as
        :meth:`weights_at`): features of weight >= 0.5, their convex hull over the image
        area, and both above the section 8 bounds.

        ``between_samples``: ``(R, c)`` are consecutive poses along a path, and a feature
        counts at a sample only where it is usable there and at its neighbours, so that the
        count holds over each interval between samples (see
        :func:`relaynav.planning.bends.sampled_coverage`)."""
        import cv2

        w = self.weights_at(R, c)
        x = self._pixels(self._cam_points_at(R, c))
        use = w >= 0.5
        if between_samples:
            both = use.copy()
            both[1:] &= use[:-1]
            both[:-1] &= use[1:]
            use = both
        n = use.sum(axis=1)
        area = np.zeros(len(w))
        for k in np.flatnonzero(n >= 3):
            hull = cv2.convexHull(x[k][use[k]].astype(np.float32))
            area[k] = float(cv2.contourArea(hull)) / (self.image_size[0] * self.image_size[1])
        return n, area, (n >= COVERAGE_MIN_FEATURES) & (area >= COVERAGE_AREA)

    def coverage(self, t) -> CoverageSample:
        """How well the planned view at ``t`` is covered by usable features (spec section 8)."""
        t1, _ = check_normalized_time(float(t))
        R, c = self._poses(t1)
        n, area, covered = self.coverage_at(R, c)
        use = self.weights_at(R, c)[0] >= 0.5
        per = tuple((int(r), int(np.sum(use & (self.source_of == r)))) for r in range(self.n_sources))
        return CoverageSample(float(t), int(n[0]), float(area[0]), bool(covered[0]), per)

    def duration(self, v_max: float, w_max: float) -> float:
        """Seconds so that |v| <= v_max (m/s) and |ω| <= w_max (rad/s) (spec section 3)."""
        for name, val in (("v_max", v_max), ("w_max", w_max)):
            if not np.isfinite(val) or val <= 0:
                raise InputError(f"{name} must be a positive finite speed, got {val!r}")
        if self.path is not None:
            return self.path.duration(self.d_goal, v_max, w_max, self.criterion)
        T = max(self.d_goal * float(np.linalg.norm(self.c0_scaled)) / v_max, self.theta0_rad / w_max)
        return timing_peak(self.criterion) * T

    def reference(self, t_s: float, duration_s: float, dt_s: float):
        """``(s* (m, 2), ds*/dt px/s (m, 2), depths (m,), weights (m,))`` at real time ``t_s``.

        The feed-forward is the secant over ``dt_s`` (the twist is held over a control
        period); after the plan's end the reference holds at the goal with zero velocity.
        """
        if duration_s <= 0:
            s = self.points(1.0)
            return s, np.zeros_like(s), self.depths(1.0), self.weights(1.0)
        t = min(max(t_s / duration_s, 0.0), 1.0)
        t2 = min(max((t_s + dt_s) / duration_s, 0.0), 1.0)
        s = self.points(t)
        ds = (self.points(t2) - s) / dt_s if t_s < duration_s else np.zeros_like(s)
        return s, ds, self.depths(t), self.weights(t)


def source_points(chain: RelayChainData, poses) -> list[np.ndarray]:
    """The plane points of each chain image (0 = start ... N = goal), (n_r, 2) px each."""
    links = poses.links
    out = [links[0].plane_points()[0]]
    for lk in links:
        out.append(lk.plane_points()[1])
    return out


def _off_plane_points(poses, K):
    """``[(r, x_r (k, 2), Z_r (k,))]``: each link's off-plane points in the source image that
    holds them (link i's in ``I_i``, and link 1's also in the start ``I_0``) with their depths
    in units of ``d^f``: the pair's scaled depths (spec section 2, step 4; units of the
    pair's plane distance ``d_i``) times ``d_i / d^f``."""
    from relaynav.planning.relay import _pair_depths

    out = []
    for i in range(1, len(poses.links) + 1):
        pd = _pair_depths(poses, i, K, "plane")
        off = ~pd.link.inliers
        if not off.any():
            continue
        if i == 1:
            out.append((0, pd.link.x_prev_px[off], poses.d_ratio[i] * pd.z0[off]))
        out.append((i, pd.link.x_next_px[off], poses.d_ratio[i] * pd.zf[off]))
    return out


def plan_optimal_relay(chain: RelayChainData, K, d_goal: float = 1.0, criterion: str = "energy", *,
                       image_size=(640, 480), max_transfer_error_px: float = 3.0, normal_prior=None,
                       threshold_px: float = 1.0, margin_px: float | None = None,
                       max_angle_deg: float = DEFAULT_MAX_ANGLE_DEG,
                       max_scale: float = DEFAULT_MAX_SCALE, off_plane: bool = False) -> OptimalRelayPlan:
    """Plan the straight start-to-goal path through a relay chain (module doc, spec section 8).

    Parameters
    ----------
    chain : the links' matched points (as for :func:`relaynav.planning.relay.plan_relay`).
    K : (3, 3) intrinsics estimate. d_goal : d̂^f. criterion : "energy" or "acceleration".
    image_size : (W, H) px of the camera's images.
    max_transfer_error_px : bound of the chain check (spec section 4).
    margin_px : the border ramp of the weights (default 20 px at 640 px width).
    max_angle_deg, max_scale : viewing-angle and scale limits of a usable feature.
    off_plane : also plan each link's off-plane points (not inliers of its collineation)
        from their scaled depths (spec section 8, off-plane points): estimated on the pair
        ``(I_{i-1}, I_i)`` in units of its plane distance ``d_i`` and brought to the goal
        frame with ``d_i / d^f = 1 - n^T c̄_i`` (spec section 4); the blocks they show
        then hide the features behind them (:mod:`relaynav.planning.occlusion`), except
        from the camera that saw a feature (:func:`relaynav.planning.occlusion.seen_prisms`).

    Raises
    ------
    InputError, PlanningError (the chain's errors, naming the link).
    """
    criterion = check_criterion(criterion)
    K = check_intrinsics(K)
    W, H = int(image_size[0]), int(image_size[1])
    if W < 8 or H < 8:
        raise InputError(f"image_size must be (W, H) in px, got {image_size!r}")
    if not (np.isfinite(d_goal) and d_goal > 0):
        raise InputError(f"d_goal must be a positive distance, got {d_goal!r}")
    poses = localize_chain(chain, K, threshold_px=threshold_px, normal_prior=normal_prior,
                           max_transfer_error_px=max_transfer_error_px)
    Kinv = np.linalg.inv(K)
    X, src, xs = [], [], []
    for r, x in enumerate(source_points(chain, poses)):
        m = to_homogeneous(x) @ Kinv.T
        n_r = poses.R[r] @ poses.n
        Z = poses.d_ratio[r] / (m @ n_r)
        if np.any(~np.isfinite(Z) | (Z <= 0)):
            raise PlanningError(f"chain image {r}: plane points behind its camera with the chain geometry")
        Xf = (Z[:, None] * m - poses.b[r]) @ poses.R[r]  # R_r^T (X_r - b̄_r), row-wise
        X.append(Xf)
        src.append(np.full(len(x), r))
        xs.append(x)
    on_plane = None
    if off_plane:
        on_plane = [np.ones(len(x), dtype=bool) for x in xs]
        for r, x, Z in _off_plane_points(poses, K):
            X.append((Z[:, None] * (to_homogeneous(x) @ Kinv.T) - poses.b[r]) @ poses.R[r])
            src.append(np.full(len(x), r))
            xs.append(x)
            on_plane.append(np.zeros(len(x), dtype=bool))
        on_plane = np.concatenate(on_plane)
    order = np.argsort(np.concatenate(src), kind="stable")  # rows grouped by source
    X, src, xs = np.vstack(X)[order], np.concatenate(src)[order], np.vstack(xs)[order]
    prisms = ()
    if on_plane is not None:
        from relaynav.planning.occlusion import seen_prisms

        on_plane = on_plane[order]
        # every plane point is seen from its own source camera: no block hides it there
        plane_rows = np.flatnonzero(on_plane)
        prisms = seen_prisms(X, poses.n, np.flatnonzero(~on_plane), plane_rows, poses.c[src[plane_rows]])
    return OptimalRelayPlan(
        K=K, d_goal=float(d_goal), criterion=criterion, R0=poses.R[0], c0_scaled=poses.c[0], n=poses.n,
        X_goal=X, source_of=src, x_source_px=xs, on_plane=on_plane, prisms=prisms,
        source_R=poses.R, source_c=poses.c, chain_error_px=poses.transfer_max_px, image_size=(W, H),
        margin_px=float(margin_px if margin_px is not None else DEFAULT_MARGIN_PX * W / 640.0),
        max_angle_deg=float(max_angle_deg), max_scale=float(max_scale))


__all__ = ["COVERAGE_AREA", "COVERAGE_MIN_FEATURES", "CoverageSample", "OptimalRelayPlan", "plan_optimal_relay",
           "source_points"]
