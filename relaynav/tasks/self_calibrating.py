"""Self-calibration on the way: the two-view task with an uncalibrated camera (spec section 9).

A plan made with a wrong K is a wrong path: the features leave the plan's image trajectory
(60 px with K off by 50 %, measured) before the path's own views determine K. So when the
plan depends on K, the servo first turns the camera about its own centre, a motion whose
image stays near the start image whatever K is, and calibrates from that turn:
:class:`SelfCalibratingController`

1. turns the camera out to ``excursion_tilt_deg`` (towards the image centre of the
   features) and then around that cone (once more, its axis tilted towards the
   features, if they left the image before K was determined: ``excursion_centre_deg``);
   the orientation to the plane must change in two directions: views whose tilts lie
   along one axis leave K undetermined (``tools/eval_self_calibration.py`` (c)).
   ``auto`` turns back as soon as an accepted K is confirmed by a later estimate from
   more views (a few seconds), ``explore`` completes the cone (more views, a better K
   when the features are noisy);
2. keeps views on the way: a frame whose tracked points moved by ``keep_px`` (mean)
   since the last kept one gives the plane's collineation ``G_k_goal`` (``x_k ~ G x_goal``,
   robust, from the tracked points);
3. estimates K from the kept collineations with the planar self-calibration
   (:func:`relaynav.geometry.self_calibration.estimate_intrinsics_planar`, reference view
   the goal image), as soon as its refusal rules accept the views;
4. measures the plane's metric distance, which no image shows (``x_k ~ G x_goal`` holds
   the translation only over it): at rest after the turn, with K accepted, the camera
   moves ``probe_m`` back along its optical axis and returns (a pure translation: the
   image only scales about the principal point whatever K is, and the distance the camera
   moved is the flange's whatever its mounting), the servo loop hands the controller the
   robot's camera poses (:meth:`SelfCalibratingController.observe_robot`: the xArm6's
   forward kinematics, the free camera's integrated twists), and the probe's views with the
   self-calibrated K give its translations over the distance
   (:func:`relaynav.geometry.plane_distance.plane_distance_from_translation`): only their
   magnitudes against the robot's are used, so neither the world frame nor the hand-eye
   rotation enters. Every plan after it is made with that distance (the user's is kept,
   and the report says why, when the probe does not determine it);
5. plans from where the turn ends (at rest, back at the start orientation: if the robot
   did not turn about the camera centre, a plan back to the start image first) with the
   turn's most precise K, from the features' mean over a short hold at rest
   (``settle_s``), then keeps views along the plan's path and replans when K changed by
   more than its standard deviation (floored, see :class:`OnlineCalibrationSettings`), at
   most ``max_replans`` times and not in a plan's last ``late_s``; such a switch is
   bumpless: the new plan's twist plus the difference to the last command, decaying to
   zero on a smoothstep over ``blend_s``. Every plan switched to is kept
   (:attr:`SelfCalibratingController.plans_used`, :class:`PlanInUse`) for the run's log.

If the turn does not determine K (the features leave the image, the refusal rules refuse)
the plan is made with the user's K and the report says so. Plans of pure rotations and
pure translations do not depend on K (spec section 3): they get no calibration and the
report says the user's K was kept. The plans may be the optimal ones or the potential
field's (``make_plan``).
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass

import numpy as np

from relaynav.errors import InputError, RelaynavError
from relaynav.geometry.homography import estimate_collineation
from relaynav.geometry.interpolation import smoothstep
from relaynav.geometry.rotations import matrix_from_rotvec, rotvec_from_matrix
from relaynav.geometry.self_calibration.planar import estimate_intrinsics_planar
from relaynav.servo.controllers import ControlOutput, PlannedController, ServoGains, mean_distance_px
from relaynav.servo.interaction import limit_twist
from relaynav.servo.safety import SafeStopRequest

#: ``--calibrate-on-the-way``: calibrate from the path's views; never; with an excursion first.
CALIBRATE_MODES = ("auto", "off", "explore")

#: Plans of these motions do not depend on K (spec section 3, special cases).
K_INDEPENDENT_MOTIONS = ("rotation", "translation", "none")

_log = logging.getLogger(__name__)

#: Phases before the plan with the self-calibrated K: the turn, the return to its start, the
#: hold at rest, the probe of the plane's distance. No plan depends on K in them.
_PRE_PLAN = ("explore", "return", "settle", "probe")


@dataclass(frozen=True)
class OnlineCalibrationSettings:
    """How views are kept, when K is estimated and trusted, and how the servo switches.

    keep_px : keep a view when the tracked points moved by this much (mean, px) since
        the last kept view. min_points : fewest tracked points for a view's collineation.
    max_views : views kept at most (then every second one goes and ``keep_px`` doubles).
        With 0.5 px of noise on 45 points in a 130 px strip, 24 views of a whole turn left
        fx 1.2 % uncertain and 96 views 0.6 % (measured): the noise averages over views.
        refine_every : after acceptance, estimate again every
        this many new views.
    blend_s : duration of the bumpless switch between two plans (s).
    max_replans : replans for a new K, at most.
    accept_rel_std : largest accepted 1-sigma of fx, fy relative to them (of cx, cy relative
        to the focal length), stricter than the offline default (5 %): a plan is made with
        it at once (with 0.5 px of noise on the features a turn's first estimate at 3 %
        was 3 % off, measured).
    std_floor_rel : the standard deviation a change of K is compared with is at least this
        fraction of the focal length (exact views give a std of ~0). Small: the image
        moves by less than a pixel for a K 0.1 % off, but the path does not: fx and fy
        0.1 % apart bent a 100-150 deg roll's path by 0.5 % of its length (image features,
        measured), where a replan on the path's views (1-sigma ~0.03 %) straightened it.
    confirm_floor_rel : the floor in the turn, where an estimate within 1 std of the
        accepted one confirms it and ends the turn.
    late_s : no replan when the plan has less than this left (s): the switch's blend alone
        takes ``blend_s`` and bends a short rest of the path more than the new K
        straightens it (a replan with 1.4 s left: 0.47 % of the rest's length, measured).
    excursion_tilt_deg : tilt of the calibrating excursion (``explore``): 16 deg around a
        cone determine K to 2 % in 20 of 20 trials at 0.5 px of noise (worst 1.5 %), 20 deg
        at 1 px; 8 deg are refused or off by up to 9 %; tilts along one axis only do not
        determine K even at 30 deg (``tools/eval_self_calibration.py`` (c)).
    excursion_centre_deg : points gathered at a border are pushed out by the cone's far
        side (70 % of a 130 px strip at the image's right border left at a fifth of the
        cone, before noisy views determined K, measured). A turn cut so with K still
        undetermined is followed, once back at rest, by a second cone whose axis is tilted
        towards the points by this (at most the half-angle; 0: none). Only then: a cone
        tilted so from the start (planned for every start whose points' centroid is off the
        image centre) ended on the xArm6 in another arm configuration, the path from there
        at a joint limit (measured).
    excursion_speed : its angular speed, a fraction of the camera's limit.
    excursion_max_lost : the excursion turns back when this share of the points has left
        the image.
    return_px : the turn is a rotation about the camera centre, so it ends where it
        started, image and pose; a robot that does not execute it so (an arm damped near a
        singularity drifted 2.4 cm in a turn and ended nearly singular: the plan started
        there could not translate for 0.2 s and the path bent by 1.7 % of its length,
        measured) ends with the features this far (mean, px) from the start image or
        farther: the camera then goes back to the start image (a plan to it with the
        self-calibrated K) before the plan to the goal starts, at rest.
    settle_s : at rest at the turn's end (and the return's), the camera holds still this
        long and the plan starts from the features' mean over it: a plan depends on its
        start image alone, and a plan from a single frame with 0.5 px of noise on points
        in a 130 px strip went wrong (tracking error 270 px, the plan from the noise-free
        start image 5.8 px, measured).
    return_speed : the plan back to the start image is timed at this fraction of the plan
        speeds.
    probe_m : the plane's metric distance: images give it only up to scale, so at the
        turn's end (K accepted) the camera moves this far (m) back along its optical axis
        and returns, a pure translation whose image only scales about the principal point
        whatever K is (the features stay in view); the robot's reports of where its camera
        is (:meth:`SelfCalibratingController.observe_robot`) give the probe's metric length,
        the probe's views with the self-calibrated K its length over the distance
        (:func:`relaynav.geometry.plane_distance.plane_distance_from_translation`). 0: no probe,
        the user's distance is kept.
    probe_speed : the probe's peak speed, a fraction of the camera's limit.
    probe_max_rel_std : the probe's distance is used when its 1-sigma is at most this
        fraction of it; otherwise the user's distance is kept and the report says so.
    """

    keep_px: float = 8.0
    min_points: int = 8
    max_views: int = 96
    refine_every: int = 3
    blend_s: float = 1.0
    max_replans: int = 5
    std_floor_rel: float = 2e-4
    confirm_floor_rel: float = 2e-3
    late_s: float = 2.0
    accept_rel_std: float = 0.01
    excursion_tilt_deg: float = 16.0
    excursion_speed: float = 0.5
    excursion_centre_deg: float = 16.0
    settle_s: float = 0.5
    excursion_max_lost: float = 0.7
    return_px: float = 1.0
    return_speed: float = 0.4
    probe_m: float = 0.04
    probe_speed: float = 0.5
    probe_max_rel_std: float = 0.03

    def __post_init__(self):
        for name in ("keep_px", "blend_s", "std_floor_rel", "accept_rel_std", "excursion_tilt_deg", "return_px",
                     "confirm_floor_rel", "late_s"):
            if not getattr(self, name) > 0:
                raise InputError(f"{name} must be positive, got {getattr(self, name)!r}")
        if not self.probe_m >= 0 or not self.probe_max_rel_std > 0:
            raise InputError(f"probe_m must be >= 0 and probe_max_rel_std positive, got {self.probe_m!r} and "
                             f"{self.probe_max_rel_std!r}")
        for name in ("excursion_speed", "excursion_max_lost", "probe_speed", "return_speed"):
            if not 0 < getattr(self, name) <= 1:
                raise InputError(f"{name} must be in (0, 1], got {getattr(self, name)!r}")
        if not self.settle_s >= 0:
            raise InputError(f"settle_s must be >= 0, got {self.settle_s!r}")
        if self.min_points < 4 or self.max_views < 5 or self.refine_every < 1 or self.max_replans < 0:
            raise InputError("min_points >= 4, max_views >= 5, refine_every >= 1 and max_replans >= 0 are needed")


def k_params(K: np.ndarray) -> tuple:
    """``(fx, fy, cx, cy)`` px of a (3, 3) K, as floats."""
    return (float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))


@dataclass(frozen=True)
class CalibrationEvent:
    """One change of the K the servo uses, or a decision not to change it.

    t_s : time of the run. event : "start", "accepted" (first accepted estimate),
    "refined", "confirmed" (a later estimate within 1 std), "excursion_cut", "excursion_end",
    "kept_user_K", "not_needed", "return_to_start" (a plan back to the start image after a turn
    the robot did not make about the camera centre), "excursion_recentred" (a second cone
    after a cut one),
    "replan_failed", "distance_measured" (the plane's distance from the probe),
    "kept_user_d" (the probe did not determine it). K_px : (fx, fy, cx, cy) px used from
    then on; std_px : the estimate's 1-sigma (px) or None for the user's K; n_views :
    images the estimate used (the goal included); replanned : a new plan starts here;
    reason : why, in words. d_m : the plane distance (goal camera, m) used from then on;
    d_std_m : its 1-sigma (None for the user's); d_source : "user" or "probe".
    """

    t_s: float
    event: str
    K_px: tuple
    std_px: tuple | None
    n_views: int
    replanned: bool
    reason: str
    d_m: float | None = None
    d_std_m: float | None = None
    d_source: str = "user"

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class OnlineCalibrationReport:
    """What the online self-calibration did in one run (``relaynav run --json``: ``calibration``).

    mode : the ``--calibrate-on-the-way`` mode. K_user_px, K_final_px : (fx, fy, cx, cy)
    given and last used; K_final_std_px : the last accepted estimate's 1-sigma, None if
    none was accepted. accepted_t_s : time of the first accepted estimate. n_replans :
    replans for a new K; n_plan_switches : every switch of plan (the first plan, at the
    excursion's end, included). n_views_kept, n_estimates,
    n_refused : views, estimation attempts and refusals. events : the
    :class:`CalibrationEvent` list. note : one sentence for the user.
    d_user_m, d_final_m : the plane distance (goal camera, m) given and last used;
    d_final_std_m : its 1-sigma (None for the user's); d_source : "user" or "probe";
    d_note : how the distance was decided, in words.
    """

    mode: str
    K_user_px: tuple
    K_final_px: tuple
    K_final_std_px: tuple | None
    accepted_t_s: float | None
    n_replans: int
    n_plan_switches: int
    n_views_kept: int
    n_estimates: int
    n_refused: int
    events: tuple
    note: str
    d_user_m: float | None = None
    d_final_m: float | None = None
    d_final_std_m: float | None = None
    d_source: str = "user"
    d_note: str = ""

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["events"] = [e.to_dict() for e in self.events]
        return d


@dataclass(frozen=True, eq=False)
class PlanInUse:
    """A plan the controller switched to during the run (after the turn, or a replan).

    t_start_s : run time it took over (s). plan : the plan (its ``points``, ``camera_pose``).
    K : (3, 3) the intrinsics it was made with. rows : (k,) the task's feature rows it holds
    (``plan.points`` gives them in this order). duration_s : its timing at the plan speeds.
    """

    t_start_s: float
    plan: object
    K: np.ndarray
    rows: np.ndarray
    duration_s: float


class _PlanSegment:
    """A plan followed from ``t0_s``: the planned controller on the plan's rows of the task's n features."""

    def __init__(self, plan, K, rows: np.ndarray, n: int, gains: ServoGains, duration_s: float, t0_s: float,
                 period_s: float):
        self.ctrl = PlannedController(plan, K, gains, duration_s=duration_s, period_s=period_s)
        self.rows, self.n, self.t0_s, self.duration_s = rows, n, t0_s, duration_s

    def progress(self, t_s: float) -> float:
        return 1.0 if self.duration_s <= 0 else min(max((t_s - self.t0_s) / self.duration_s, 0.0), 1.0)

    def command(self, t_s: float, s_px: np.ndarray, valid: np.ndarray):
        out = self.ctrl.command(t_s - self.t0_s, s_px[self.rows], valid[self.rows])
        s_star = np.full((self.n, 2), np.nan)
        s_star[self.rows] = out.s_star_px
        return out.twist_cam, s_star


class _Hold:
    """At rest from ``t0_s`` for ``duration_s``: the features' positions are averaged over it
    (:meth:`mean_px`, NaN for a point not tracked in every frame)."""

    def __init__(self, n: int, t0_s: float, duration_s: float):
        self.n, self.t0_s, self.duration_s = n, float(t0_s), float(duration_s)
        self.frames: list[np.ndarray] = []

    def progress(self, t_s: float) -> float:
        return 1.0 if self.duration_s <= 0 else min(max((t_s - self.t0_s) / self.duration_s, 0.0), 1.0)

    def command(self, t_s: float, s_px: np.ndarray, valid: np.ndarray):
        self.frames.append(np.where(valid[:, None], s_px, np.nan))
        return np.zeros(6), np.full((self.n, 2), np.nan)

    def mean_px(self) -> np.ndarray:
        """(n, 2) mean position over the held frames."""
        return np.mean(np.array(self.frames), axis=0)


class _Excursion:
    """Open-loop turn about the camera centre: out to ``tilt``, once around the cone, back.

    The rotation vector of the camera relative to its start is ``a (c u(φ0) + tilt u(φ))``
    with ``u(φ) = (cos φ, sin φ, 0)``: a cone of half-angle ``tilt`` about an axis tilted by
    ``centre`` (c) towards φ0. ``a`` rises 0 -> 1 (φ = φ0), φ turns φ0 -> φ0 + 2π, ``a``
    falls back to 0, each phase on a smoothstep (zero velocity at every phase boundary, so
    the command is continuous).
    :meth:`return_now` cuts it short. There is no image reference: the image motion of a
    rotation depends on K, which is what is not known yet.
    """

    def __init__(self, tilt_rad: float, w_rad_s: float, n: int, period_s: float, phi0_rad: float = 0.0,
                 centre_rad: float = 0.0, t0_s: float = 0.0):
        self.tilt, self.n, self.dt, self.phi0 = tilt_rad, n, period_s, float(phi0_rad)
        self.centre, self.t0 = float(centre_rad), float(t0_s)
        self.t_out = 1.5 * (tilt_rad + self.centre) / w_rad_s  # peak of the smoothstep's slope: 1.5
        self.t_around = 1.5 * 2 * np.pi * tilt_rad / w_rad_s
        self.duration_s = 2 * self.t_out + self.t_around

        self.w = w_rad_s
        self._return = None  # (t0, rotvec, its rate, duration) once cut short

    def progress(self, t_s: float) -> float:
        return min(max((t_s - self.t0) / self.duration_s, 0.0), 1.0)

    def return_now(self, t_s: float) -> None:
        """Go back to the start orientation from here: a cubic from the current rotation vector
        and its rate to rest at zero (continuous velocity, no jump)."""
        if self._return is not None:
            return
        t_s = t_s - self.t0
        r0 = self._rotvec(t_s)
        dr = (self._rotvec(t_s + 1e-3) - self._rotvec(t_s - 1e-3)) / 2e-3
        T = max(1.5 * float(np.linalg.norm(r0)) / self.w, 3.0 * float(np.linalg.norm(dr)) / self.w * 0.5, self.dt)
        self._return = (t_s, r0, dr, T)
        self.duration_s = t_s + T

    def _rotvec(self, t_s: float) -> np.ndarray:
        if self._return is not None and t_s >= self._return[0]:
            t0, r0, dr, T = self._return
            u = min((t_s - t0) / T, 1.0)
            return (2 * u ** 3 - 3 * u ** 2 + 1) * r0 + (u ** 3 - 2 * u ** 2 + u) * T * dr
        if t_s < self.t_out:
            a, phi = smoothstep(t_s / self.t_out), self.phi0
        elif t_s < self.t_out + self.t_around:
            a, phi = 1.0, self.phi0 + 2 * np.pi * smoothstep((t_s - self.t_out) / self.t_around)
        else:
            a = 1.0 - smoothstep((t_s - self.t_out - self.t_around) / self.t_out)
            phi = self.phi0
        u = lambda p: np.array([np.cos(p), np.sin(p), 0.0])
        return a * (self.centre * u(self.phi0) + self.tilt * u(phi))

    def command(self, t_s: float, s_px: np.ndarray, valid: np.ndarray):
        # body angular velocity over the period: log(R(t)^T R(t + dt)) / dt (held over the period)
        t_s = t_s - self.t0
        R0 = matrix_from_rotvec(self._rotvec(t_s))
        R1 = matrix_from_rotvec(self._rotvec(t_s + self.dt))
        w = rotvec_from_matrix(R0.T @ R1) / self.dt
        return np.concatenate([np.zeros(3), w]), np.full((self.n, 2), np.nan)


class _Probe:
    """Open-loop translation along the camera's optical axis: ``probe_m`` back (away from
    the plane: the image shrinks towards the principal point, the features stay in view)
    and forward again, each way on a smoothstep (zero velocity at the ends and at the turn
    back). No rotation: the camera's centre moves as every point of the tool does, so the
    distance it moved is the flange's whatever the camera's mounting (hand-eye) is.

    The frames it sees are kept with the robot's pose of each (:meth:`record`) for the
    plane's distance."""

    def __init__(self, distance_m: float, v_m_s: float, n: int, period_s: float, t0_s: float):
        self.distance, self.n, self.dt, self.t0_s = float(distance_m), n, period_s, float(t0_s)
        self.t_way = max(1.5 * self.distance / v_m_s, period_s)  # peak of the smoothstep's slope: 1.5
        self.duration_s = 2 * self.t_way
        self.frames: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # (T_world_cam, s_px, valid)

    def progress(self, t_s: float) -> float:
        return min(max((t_s - self.t0_s) / self.duration_s, 0.0), 1.0)

    def _z(self, t_s: float) -> float:
        """The camera's displacement along its optical axis (m, negative: back) at ``t_s``."""
        u = t_s - self.t0_s
        if u < self.t_way:
            return -self.distance * float(smoothstep(max(u, 0.0) / self.t_way))
        return -self.distance * (1.0 - float(smoothstep(min((u - self.t_way) / self.t_way, 1.0))))

    def record(self, T_world_cam: np.ndarray, s_px: np.ndarray, valid: np.ndarray) -> None:
        self.frames.append((np.array(T_world_cam, dtype=float), s_px.copy(), valid.copy()))

    def command(self, t_s: float, s_px: np.ndarray, valid: np.ndarray):
        vz = (self._z(t_s + self.dt) - self._z(t_s)) / self.dt  # the secant over the held period
        return np.array([0.0, 0.0, vz, 0.0, 0.0, 0.0]), np.full((self.n, 2), np.nan)


class SelfCalibratingController:
    """The planned controller with self-calibration on the way (see the module doc).

    Parameters
    ----------
    plan : the first plan (a :class:`~relaynav.planning.two_view.TwoViewPlan` made with
        ``K_user`` on the rows the features track); x_goal_px : (n, 2) goal positions of
        those rows; K_user : (3, 3) the user's K; d_goal : the plane distance given;
    image_size : (W, H) px; criterion : the plans' timing law; plan_v_max, plan_w_max :
        the speeds plans are timed at (m/s, rad/s); gains : the control gains and limits;
    period_s : the loop's period; full_excursion : complete the calibrating cone
        (``explore``) rather than turn back once K is accepted and confirmed (``auto``);
    settings : :class:`OnlineCalibrationSettings`; mode : reported only; make_plan :
        ``make_plan(x_px, x_goal_px, K, d_goal) -> plan`` for (m, 2) current and goal
        positions of the tracked rows (the plan's ``kept_rows`` index them) and the plane
        distance in use (the probe's once measured, else ``d_goal``), default the optimal
        plan (:func:`relaynav.planning.plan_two_view` with ``criterion``);
    name : the controller's name in the log.
    extra_views : (3, 3) collineations ``x_view ~ G x_ref`` of other views of the plane into
        the same reference image (the goal image), added to every estimate of K (a relay
        run's database views); :attr:`last_estimate` is ``(result, n_path_views)`` of the
        last accepted estimate, the path's views first in its ``inlier_views``.
    turn_only : the calibrating turn alone: at its end (at rest, after the hold, and after
        the probe if ``probe_distance``) no plan is made, :attr:`turn_over` is set and the
        camera holds still (a relay run plans from there with the K found, and
        :attr:`d_used` the reference camera's plane distance if probed).
    probe_distance : after the turn, translate along the optical axis and measure the
        plane's distance (``settings.probe_m``); default: unless ``turn_only``. It needs the
        robot's camera poses: the servo loop hands them to :meth:`observe_robot`; a
        controller never told them keeps the user's distance (the report says so).
    """

    def __init__(self, plan, x_goal_px: np.ndarray, K_user: np.ndarray, d_goal: float, image_size, *,
                 criterion: str, plan_v_max: float, plan_w_max: float, gains: ServoGains, period_s: float,
                 full_excursion: bool = False, settings: OnlineCalibrationSettings = OnlineCalibrationSettings(),
                 mode: str = "auto", make_plan=None, name: str = "planned", extra_views=(),
                 turn_only: bool = False, probe_distance: bool | None = None):
        self.extra_views = [np.asarray(G, dtype=float) for G in extra_views]
        self.turn_only, self.turn_over, self.last_estimate = bool(turn_only), False, None
        self.s_goal_px = np.asarray(x_goal_px, dtype=float)
        self.n = len(self.s_goal_px)
        self.K_user = np.array(K_user, dtype=float)
        self.K_used, self.std_used = self.K_user.copy(), None
        self._std_raw_max = np.inf  # the largest 1-sigma (px) of the estimate in use, not floored
        self.d_goal, self.image_size = float(d_goal), tuple(int(v) for v in image_size)
        # the plane distance plans are made with: the user's until the probe measured it
        self.d_used, self.d_std_m, self.d_source = self.d_goal, None, "user"
        self.probe_distance = (not turn_only) if probe_distance is None else bool(probe_distance)
        self.d_estimate = None  # the probe's PlaneDistanceEstimate, once made
        self._d_note = ("no probe: the user's plane distance is kept" if not self.probe_distance
                        or settings.probe_m <= 0 else "")
        self._T_robot = None  # (t_s, T_world_cam) the robot last reported (observe_robot)
        self.criterion, self.v_plan, self.w_plan = criterion, plan_v_max, plan_w_max
        self.gains, self.period_s, self.settings, self.mode = gains, period_s, settings, mode
        self.G_views: list[np.ndarray] = []
        self._last_kept, self._keep_px = None, float(settings.keep_px)
        self._views_at_estimate = 0
        self.n_estimates = self.n_refused = self.n_replans = self.n_switches = 0
        self.accepted_t_s = None
        self.last_refusal = ""
        self.events: list[CalibrationEvent] = []
        self.plans_used: list[PlanInUse] = []  # every plan switched to, in time order (the run's log keeps them)
        self._blend = None  # (twist offset at the switch, switch time)
        self._last_twist = np.zeros(6)
        self._n_start = None  # points tracked at the first step
        self.name, self.full_excursion = name, bool(full_excursion)
        self._make_plan = make_plan or self._optimal_plan
        self._x_start_px = np.asarray(plan.points(0.0), dtype=float)  # (n, 2): where the plan starts
        tilt = np.deg2rad(settings.excursion_tilt_deg)
        self._phi0 = self._tilt_direction(self._x_start_px, image_size)
        self.seg = _Excursion(tilt, settings.excursion_speed * gains.w_max, self.n, period_s, self._phi0)
        self._recentred, self._probed = False, False
        self.phase = "explore"
        why = (f"calibrating turn about the camera centre first: {settings.excursion_tilt_deg:g} deg around a "
               f"cone ({'all of it' if full_excursion else 'back once K is accepted and confirmed'}), the user's K until then")
        self._event(0.0, "start", None, 0, False, why)

    @staticmethod
    def _tilt_direction(x_px: np.ndarray, image_size) -> float:
        """φ0 (rad) of the turn's first tilt: the one that moves the points' centroid towards
        the image centre (at the image centre a rotation ω moves the points by f (-ω_y, ω_x)),
        so that fewer leave the image. Image centre, not the user's principal point: that is
        what is not known."""
        c = np.nanmean(x_px, axis=0) - 0.5 * np.asarray(image_size, dtype=float)
        if not np.all(np.isfinite(c)) or np.hypot(*c) < 1.0:
            return 0.0
        return float(np.arctan2(c[0], -c[1]))  # ω ∝ (-c_y, c_x): the image moves by -c

    def _optimal_plan(self, x_px, x_goal_px, K, d_goal):
        from relaynav.planning import plan_two_view

        return plan_two_view(x_px, x_goal_px, K, d_goal=d_goal, criterion=self.criterion, on_behind="drop")

    def observe_robot(self, t_s: float, T_world_cam: np.ndarray) -> None:
        """Where the robot says its camera is (the servo loop calls this before each
        :meth:`command`, with the pose the features are measured at): (4, 4), m. Only the
        distances the camera travels in the probe are used (:class:`_Probe`)."""
        self._T_robot = (float(t_s), np.asarray(T_world_cam, dtype=float))

    # ------------------------------------------------------------------ bookkeeping
    @property
    def plan_end_s(self) -> float:
        """0: the loop may declare convergence at any time. The plans change during the run
        (and the first one, made with the wrong K, has a meaningless duration: 40 s for a
        5 s motion, measured); the features reach the goal only at a plan's end anyway."""
        return 0.0

    def _event(self, t_s, event, std, n_views, replanned, reason):
        e = CalibrationEvent(float(t_s), event, k_params(self.K_used),
                             None if std is None else tuple(float(v) for v in std), int(n_views), bool(replanned),
                             reason, float(self.d_used), self.d_std_m, self.d_source)
        self.events.append(e)
        _log.info("t = %.2f s: %s, K (fx, fy, cx, cy) = (%.1f, %.1f, %.1f, %.1f): %s", t_s, event, *e.K_px, reason)

    def report(self) -> OnlineCalibrationReport:
        s = self.settings
        if self.accepted_t_s is None:
            note = ("the calibrating turn and the path's views did not determine K: the user's K was kept"
                    + (f" ({self.last_refusal.split(';')[0]})" if self.last_refusal else ""))
        else:
            note = (f"K accepted at t = {self.accepted_t_s:.2f} s from {self._accepted_views} images "
                    f"({len(self.G_views) + 1} by the end), {self.n_replans} replan(s) (at most {s.max_replans})")
        d_note = self._d_note or "the user's plane distance is kept (no probe made)"
        if self.d_source == "probe":
            note += (f"; plane distance {self.d_used:.4f} m ± {1e3 * self.d_std_m:.2g} mm from the probe (given "
                     f"{self.d_goal:.4f} m)")
        return OnlineCalibrationReport(
            mode=self.mode, K_user_px=k_params(self.K_user), K_final_px=k_params(self.K_used),
            K_final_std_px=None if self.std_used is None else tuple(float(v) for v in self.std_used),
            accepted_t_s=self.accepted_t_s, n_replans=self.n_replans, n_plan_switches=self.n_switches,
            n_views_kept=len(self.G_views), n_estimates=self.n_estimates, n_refused=self.n_refused,
            events=tuple(self.events), note=note, d_user_m=self.d_goal, d_final_m=float(self.d_used),
            d_final_std_m=self.d_std_m, d_source=self.d_source, d_note=d_note)

    # --------------------------------------------------------------------- views, K
    def _keep_view(self, s_px: np.ndarray, v: np.ndarray) -> bool:
        if v.sum() < self.settings.min_points:
            return False
        if self._last_kept is not None:
            both = v & np.all(np.isfinite(self._last_kept), axis=1)
            if both.sum() >= self.settings.min_points:
                moved = float(np.mean(np.linalg.norm(s_px[both] - self._last_kept[both], axis=1)))
                if moved < self._keep_px:
                    return False
        if len(self.G_views) >= self.settings.max_views:
            # Full: every second view goes and views are kept twice as far apart from now
            # on, so the views still span the whole way (the turn's and the path's) at a
            # bounded cost per estimate.
            self.G_views = self.G_views[1::2]
            self._keep_px *= 2.0
            self._views_at_estimate = min(self._views_at_estimate, len(self.G_views))
        try:
            est = estimate_collineation(self.s_goal_px[v], s_px[v], threshold_px=1.0)
        except RelaynavError:
            return False
        self.G_views.append(est.G_dst_src)
        self._last_kept = np.where(v[:, None], s_px, np.nan)
        return True

    def _estimate(self, t_s: float):
        """A new accepted estimate ``(K, std)`` from the kept views and ``extra_views``, or
        None (refused, or too few views)."""
        views = list(self.G_views) + self.extra_views
        if not self.G_views or len(views) < 4:
            return None
        self.n_estimates += 1
        self._views_at_estimate = len(self.G_views)
        try:
            res = estimate_intrinsics_planar(views, self.image_size, K_init=self.K_used,
                                             max_rel_std=self.settings.accept_rel_std)
        except RelaynavError as exc:
            self.n_refused += 1
            self.last_refusal = str(exc)
            return None
        self.last_estimate = (res, len(self.G_views))
        return res

    def _observe(self, t_s: float, s_px: np.ndarray, v: np.ndarray, *, force: bool = False):
        """Keep the view if it is new; estimate K when due; replan when K changed."""
        kept = self._keep_view(s_px, v)
        if self.turn_over:
            return
        if self.n_replans >= self.settings.max_replans or self._blend is not None:
            return
        if self.phase not in _PRE_PLAN and self.seg.t0_s + self.seg.duration_s - t_s < self.settings.late_s:
            return  # too late for a new K to straighten the path (late_s)
        new = len(self.G_views) - self._views_at_estimate
        # before acceptance at every second new view, or when the views grew by an eighth
        # (each estimate costs ~0.2-0.5 s of CPU at 20 views, more with more views); then
        # when the views grew by half (a few estimates per run)
        # (during the turn, after acceptance, every refine_every views: the estimate that
        # confirms the accepted one ends the turn)
        due = kept and (new >= max(2, self._views_at_estimate // 8) if self.accepted_t_s is None else new >= self.settings.refine_every
                        if self.phase == "explore" else
                        new >= max(self.settings.refine_every, 0.5 * self._views_at_estimate))
        if not (due or (force and new > 0)):
            return
        res = self._estimate(t_s)
        if res is None:
            return
        f = 0.5 * (res.K[0, 0] + res.K[1, 1])
        # In the turn the coarser floor confirms: with the fine one image features' estimates
        # "refined" on, the turn went on and ended in another xArm6 configuration (the path
        # from there at a joint limit, measured); the turn's most precise K is taken anyway.
        floor = self.settings.confirm_floor_rel if self.phase in _PRE_PLAN else self.settings.std_floor_rel
        std = np.maximum(res.std, floor * f)
        change = np.abs(np.array(k_params(res.K)) - np.array(k_params(self.K_used))) / std
        first = self.accepted_t_s is None
        if not first and change.max() <= 1.0:
            if self.phase in _PRE_PLAN and np.max(res.std) <= self._std_raw_max:
                # No plan depends on K yet: a more precise estimate is taken even within 1 std
                # (keeping the first accepted one instead was the run's worst K: fx and fy
                # 0.17 % apart, where the turn's later estimates were within 0.02 %, and a path
                # bent by 0.65 % of its length, measured with image features). Not a less
                # precise one: once the views were thinned (max_views) an estimate from 14
                # views had twice the std of the one from 24 and was 0.17 % off, measured.
                self.K_used, self._std_raw_max = res.K, float(np.max(res.std))
                self.std_used = std
            elif self.phase not in _PRE_PLAN:
                self.std_used = std
            if self.phase == "explore" and not self.full_excursion and self.seg._return is None:
                # confirmed by more views: auto turns back now (a first estimate alone was
                # 0.5 % off with image features, 0.05 % once confirmed, measured)
                self.seg.return_now(t_s)
                self._event(t_s, "confirmed", std, res.n_views, False,
                            f"confirmed from {res.n_views} images (within {change.max():.1f} std): the turn goes "
                            "back now, the plan starts at its end")
            return
        old = self.K_used
        self.K_used, self.std_used, self._std_raw_max = res.K, std, float(np.max(res.std))
        if first:
            self.accepted_t_s, self._accepted_views = float(t_s), res.n_views
        reason = (f"{'accepted' if first else 'refined'} from {res.n_views} images: K changed by "
                  f"{change.max():.1f} std (fx {old[0, 0]:.1f} -> {res.K[0, 0]:.1f})")
        if self.phase in _PRE_PLAN:
            # the plan starts at the excursion's end, at rest (auto turns back once a later
            # estimate confirms this one)
            self._event(t_s, "accepted" if first else "refined", std, res.n_views, False,
                        reason + "; the plan starts at the turn's end")
            return
        if self._replan(t_s, s_px, v, "accepted" if first else "refined", std, res.n_views, reason):
            self.n_replans += 1
            self.phase = "calibrated"

    # ------------------------------------------------------------- plane distance
    def _probe_due(self) -> bool:
        """Whether the probe of the plane's distance is to be made now (at rest after the
        turn); when it is not, the reason goes to the report's ``d_note``."""
        if not self.probe_distance or self.settings.probe_m <= 0 or self._probed:
            return False
        if self.accepted_t_s is None:
            self._d_note = ("K not determined: no probe (a distance measured with the user's K would be as "
                            "wrong as it), the user's plane distance is kept")
            return False
        if self._T_robot is None:
            self._d_note = ("the robot did not report its camera pose (observe_robot): no probe, the user's plane "
                            "distance is kept")
            return False
        return True

    def _distance_ratio(self, x_px: np.ndarray) -> float:
        """The plane's distance in the view of the (n, 2) image ``x_px`` over the goal
        camera's (:func:`relaynav.geometry.plane_distance.plane_distance_ratio`)."""
        from relaynav.geometry.plane_distance import plane_distance_ratio

        ok = np.all(np.isfinite(x_px), axis=1) & np.all(np.isfinite(self.s_goal_px), axis=1)
        G = estimate_collineation(self.s_goal_px[ok], x_px[ok], threshold_px=1.0).G_dst_src
        return plane_distance_ratio(G, self.K_used)

    def _measure_distance(self, t_s: float) -> None:
        """The plane's distance from the probe's frames against its start (the features'
        mean over the hold before it, the robot's pose then), with the K in use and the
        plane normal of the last estimate of K; used when its 1-sigma is within
        ``probe_max_rel_std``."""
        from relaynav.geometry.plane_distance import plane_distance_from_translation, plane_in_view

        x0, T0 = self._probe_start
        seen0 = np.all(np.isfinite(x0), axis=1)
        frames = [f for f in self.seg.frames if (f[2] & seen0).sum() >= self.settings.min_points]
        try:
            if self.last_estimate is None:
                raise RelaynavError("no estimate of K gave the plane's normal")
            ok = np.all(np.isfinite(x0), axis=1) & np.all(np.isfinite(self.s_goal_px), axis=1)
            G0 = estimate_collineation(self.s_goal_px[ok], x0[ok], threshold_px=1.0).G_dst_src
            # the normal in the probe's start frame, and its plane distance over the goal's
            n0, ratio = plane_in_view(G0, self.K_used, self.last_estimate[0].n_ref)
            xs = np.array([np.where(v_k[:, None], s_k, np.nan) for _, s_k, v_k in frames]).reshape(-1, self.n, 2)
            est0 = plane_distance_from_translation(x0, xs, self.K_used, n0, T0,
                                                   np.array([T_k for T_k, _, _ in frames]).reshape(-1, 4, 4))
        except RelaynavError as exc:
            self._d_note = f"the probe did not determine the plane's distance ({exc}): the user's is kept"
            self._event(t_s, "kept_user_d", self.std_used, len(frames), False, self._d_note)
            return
        # the goal camera's distance: the probe's start's over their ratio
        est = dataclasses.replace(est0, d_m=est0.d_m / ratio, std_m=est0.std_m / ratio)
        n_views = est.n_views
        self.d_estimate = est
        if est.rel_std > self.settings.probe_max_rel_std:
            self._d_note = (f"the probe's plane distance {est.d_m:.4f} m is {100 * est.rel_std:.1f} % uncertain "
                            f"(> {100 * self.settings.probe_max_rel_std:g} %): the user's "
                            f"{self.d_goal:.4f} m is kept")
            self._event(t_s, "kept_user_d", self.std_used, n_views, False, self._d_note)
            return
        self.d_used, self.d_std_m, self.d_source = float(est.d_m), float(est.std_m), "probe"
        self._d_note = (f"plane distance {est.d_m:.4f} m ± {1e3 * est.std_m:.2g} mm (1-sigma) from a "
                        f"{100 * self.settings.probe_m:g} cm probe along the optical axis ({est.n_views} views, "
                        f"{est.n_rejected} left out; given {self.d_goal:.4f} m)")
        self._event(t_s, "distance_measured", self.std_used, n_views, False, self._d_note)

    # ---------------------------------------------------------------------- replans
    def _replan(self, t_s, s_px, v, event, std, n_views, reason, blend: bool = True, target_px=None) -> bool:
        """Switch to a plan from the current image ``s_px`` to ``target_px`` (n, 2) (default
        the goal image) with the K in use. A plan to another image than the goal's is the
        optimal one whatever ``make_plan`` makes: ``make_plan`` plans to the goal pose (the
        potential field's joint terms place the path relative to it)."""
        target = self.s_goal_px if target_px is None else target_px
        maker = self._make_plan if target_px is None else self._optimal_plan
        rows = np.flatnonzero(v & np.all(np.isfinite(target), axis=1))
        try:
            # a plan's distance is its target view's: the goal's, or for another target
            # image the goal's times the ratio its collineation from the goal image shows
            d = self.d_used if target_px is None else self.d_used * self._distance_ratio(target)
            plan = maker(s_px[rows], target[rows], self.K_used, d)
        except RelaynavError as exc:
            self._event(t_s, "replan_failed", std, n_views, False, f"{reason}; no plan from here: {exc}")
            return False
        rows = rows[plan.kept_rows]
        # a plan back to the start image is short (a drift of 1-3 cm) and starts where the
        # arm drifted to, near a singularity: timed at the plan speeds it lasted 0.5 s and
        # the damped arm lagged its reference by 4.7 px (measured); at 0.4 of them 1.2 s, 2.9 px
        f = 1.0 if target_px is None else self.settings.return_speed
        duration = plan.duration(f * self.v_plan, f * self.w_plan)
        self._blend = (None, float(t_s)) if blend else None  # the offset is set at the next command
        self.seg = _PlanSegment(plan, self.K_used, rows, self.n, self.gains, duration, float(t_s), self.period_s)
        self.plans_used.append(PlanInUse(float(t_s), plan, self.K_used.copy(), rows.copy(), float(duration)))
        self.n_switches += 1
        self._event(t_s, event, std, n_views, True, f"{reason}; new plan of {duration:.1f} s on {len(rows)} points")
        return True

    # ---------------------------------------------------------------------- control
    def command(self, t_s: float, s_px: np.ndarray, valid: np.ndarray) -> ControlOutput:
        s_px = np.asarray(s_px, dtype=float)
        v = np.asarray(valid, dtype=bool) & np.all(np.isfinite(s_px), axis=1)
        if self._n_start is None:
            self._n_start = int(v.sum())
        if self.phase == "probe" and self._T_robot is not None:
            self.seg.record(self._T_robot[1], s_px, v)
        stage_over = self.phase in ("explore", "return", "probe") and self.seg.progress(t_s) >= 1.0
        if self.phase == "return" and stage_over:
            # back at the start image (or a second past the return plan's end)
            back = mean_distance_px(s_px, self._x_start_px, v & np.all(np.isfinite(self._x_start_px), axis=1))
            stage_over = back < 0.5 * self.settings.return_px or t_s >= self.seg.t0_s + self.seg.duration_s + 1.0
        # An excursion that loses a share of the points turns back to its start at once: an
        # image tracker does not find a point again once it left the image (measured: 7 of 32
        # points left after a 16 deg cone cut at half of them, too few to plan on).
        lost = 1.0 - v.sum() / max(self._n_start, 1)
        if self.phase == "explore" and lost > self.settings.excursion_max_lost and self.seg._return is None:
            self.seg.return_now(t_s)
            self._event(t_s, "excursion_cut", None, len(self.G_views) + 1, False,
                        f"{100 * lost:.0f} % of the points left the image at t = {t_s:.2f} s: the excursion turns back")
        if self.phase == "probe":
            # the probe's views are kept apart, for the distance: a translation does not
            # change the plane's orientation to the camera, so it adds nothing to K
            if stage_over:
                self._measure_distance(t_s)
        else:
            self._observe(t_s, s_px, v, force=stage_over)
        centre = min(self.seg.tilt, np.deg2rad(self.settings.excursion_centre_deg)) \
            if isinstance(self.seg, _Excursion) else 0.0
        if (stage_over and self.phase == "explore" and self.accepted_t_s is None and not self._recentred
                and any(e.event == "excursion_cut" for e in self.events) and centre > 0):
            # cut with K undetermined, back at rest: a second cone, its axis tilted towards
            # the points (excursion_centre_deg)
            self._recentred, stage_over = True, False
            self.seg = _Excursion(self.seg.tilt, self.seg.w, self.n, self.period_s, self._phi0, centre, t_s)
            self._event(t_s, "excursion_recentred", None, len(self.G_views) + 1, False,
                        f"K not determined before the points left: a second cone, its axis tilted by "
                        f"{np.rad2deg(centre):.0f} deg towards the points")
        if stage_over:
            # At rest: hold still for settle_s and plan from the features' mean over it. A
            # plan is made from its start image alone, and one made from a single frame with
            # 0.5 px of noise on points in a 130 px strip was a wrong plan (its tracking
            # error grew to 270 px where the plan from the noise-free start image's was
            # 5.8 px, measured on the free camera).
            self._after_hold, self.phase = self.phase, "settle"
            self.seg = _Hold(self.n, t_s, self.settings.settle_s)
        if self.phase == "settle" and self.seg.progress(t_s) >= 1.0 and self.seg.frames:
            x_px = self.seg.mean_px()
            xv = np.all(np.isfinite(x_px), axis=1)
            drift = mean_distance_px(x_px, self._x_start_px, xv & np.all(np.isfinite(self._x_start_px), axis=1))
            if self._after_hold == "explore" and self._probe_due():
                # the plane's distance before any plan (the return's too): a pure translation
                # along the optical axis, out and back (OnlineCalibrationSettings.probe_m;
                # the return plan made with d x2 was tracked within 1.8 px, measured)
                self._probed, self.phase = True, "probe"
                self._probe_start = (x_px, self._T_robot[1].copy())  # the hold's mean, the pose there
                self.seg = _Probe(self.settings.probe_m, self.settings.probe_speed * self.gains.v_max, self.n,
                                  self.period_s, t_s)
                self.seg.record(self._T_robot[1], s_px, v)
            elif self.turn_only:
                # the turn alone: whoever plans next plans from here (no return to the start
                # image either: the next plan starts where the camera is)
                self.turn_over, self.phase = True, "turned"
                self._event(t_s, "excursion_end" if self.accepted_t_s is not None else "kept_user_K", self.std_used,
                            len(self.G_views) + 1, False,
                            f"turn over ({len(self.G_views) + 1} images): "
                            + ("the next plan with the self-calibrated K" if self.accepted_t_s is not None else
                               "K not determined, the user's K is kept"))
                self.seg = _Hold(self.n, t_s, np.inf)
            elif (self._after_hold in ("explore", "probe") and self.accepted_t_s is not None
                    and drift >= self.settings.return_px
                    and self._replan(t_s, x_px, xv, "return_to_start", self.std_used, len(self.G_views) + 1,
                                     f"the turn ended {drift:.1f} px from the start image (the robot did not turn "
                                     "about the camera centre): back to the start image first", blend=False,
                                     target_px=self._x_start_px)):
                self.phase = "return"
            else:
                # The plan starts at rest as a plan starts at t = 0, no blend (blending in a
                # plan from rest would only make the features lag its reference).
                if self.accepted_t_s is not None:
                    why = (f"excursion over ({len(self.G_views) + 1} images): plan with the self-calibrated K and "
                           + ("the probe's" if self.d_source == "probe" else "the user's")
                           + f" plane distance {self.d_used:.4f} m")
                    event = "excursion_end"
                else:
                    why = f"K not determined by the excursion ({len(self.G_views) + 1} images): the user's K is kept"
                    event = "kept_user_K"
                if not self._replan(t_s, x_px, xv, event, self.std_used, len(self.G_views) + 1, why, blend=False):
                    # at rest with no plan to follow (the potential field's can fail where the
                    # arm cannot follow it): the run ends here, as a task whose plan fails
                    raise SafeStopRequest("no_plan", f"no plan from the end of the calibrating turn: "
                                                     f"{self.events[-1].reason}")
                self.n_replans += self.accepted_t_s is not None
                self.phase = "calibrated" if self.accepted_t_s is not None else "uncalibrated"
        twist, s_star = self.seg.command(t_s, s_px, v)
        if self._blend is not None:
            # Bumpless transfer: the new plan's twist plus the step it would make, decaying on
            # a smoothstep (continuous at the switch, zero slope at both ends). The new plan's
            # feedback stays whole, so it corrects what the decaying offset does to the points
            # (blending with the old controller instead keeps pulling them to the old,
            # abandoned reference: 17 px off the new plan at the blend's end, measured).
            offset, t0 = self._blend
            if offset is None:
                offset = self._last_twist - twist
                self._blend = (offset, t0)
            w = smoothstep((t_s - t0) / self.settings.blend_s)
            twist = twist + (1.0 - w) * offset
            if w >= 1.0:
                self._blend = None
        twist, sat = limit_twist(twist, self.gains.v_max, self.gains.w_max)
        self._last_twist = twist
        vs = v & np.all(np.isfinite(s_star), axis=1)
        return ControlOutput(twist, s_star, mean_distance_px(s_px, s_star, vs),
                             mean_distance_px(s_px, self.s_goal_px, v), sat)


def format_calibration(report: dict) -> str:
    """The lines ``relaynav run`` prints for an :meth:`OnlineCalibrationReport.to_dict`."""
    lines = [f"calibration on the way ({report['mode']}): {report['note']}; replans {report['n_replans']}, "
             f"views kept {report['n_views_kept']}, estimates {report['n_estimates']} ({report['n_refused']} refused)"]
    if report.get("d_note"):
        lines.append(f"  plane distance: {report['d_note']}")
    for e in report["events"]:
        k = ", ".join(f"{v:.1f}" for v in e["K_px"])
        sd = "" if e["std_px"] is None else " ± (" + ", ".join(f"{v:.2f}" for v in e["std_px"]) + ")"
        dd = "" if e.get("d_m") is None else f", d = {e['d_m']:.4f} m ({e.get('d_source', 'user')})"
        lines.append(f"  t = {e['t_s']:6.2f} s  {e['event']:<14} K (fx, fy, cx, cy) = ({k}){sd}{dd}: {e['reason']}")
    return "\n".join(lines)


def plan_depends_on_K(plan) -> bool:
    """Whether an optimal plan's path depends on K: not for a pure rotation or translation
    (spec section 3)."""
    return plan.diagnostics.motion not in K_INDEPENDENT_MOTIONS


def wrap_with_online_calibration(mode: str, plan, controller, x_goal_px, K_user, d_goal, image_size, *,
                                 criterion: str, plan_v_max: float, plan_w_max: float, gains: ServoGains,
                                 period_s: float, plan_end_s: float,
                                 settings: OnlineCalibrationSettings = OnlineCalibrationSettings(),
                                 make_plan=None, name: str = "planned"):
    """``(controller, plan_end_s, calibration)`` for ``--calibrate-on-the-way MODE``.

    plan : the optimal plan made with ``K_user`` (its motion says whether K matters).
    "off" returns ``controller`` unchanged and ``calibration`` None. A plan that does not
    depend on K (pure rotation or translation, spec section 3) keeps it too, with a
    one-event report saying so. Otherwise a :class:`SelfCalibratingController` whose plans
    ``make_plan`` makes (``calibration`` is it: its ``report()`` after the run).
    """
    if mode not in CALIBRATE_MODES:
        raise InputError(f"unknown calibrate-on-the-way mode {mode!r}; expected one of {', '.join(CALIBRATE_MODES)}")
    if mode == "off":
        return controller, plan_end_s, None
    if not plan_depends_on_K(plan):
        return controller, plan_end_s, _NotNeeded(mode, K_user, plan.diagnostics.motion, d_goal)
    ctrl = SelfCalibratingController(plan, x_goal_px, K_user, d_goal, image_size, criterion=criterion,
                                     plan_v_max=plan_v_max, plan_w_max=plan_w_max, gains=gains, period_s=period_s,
                                     full_excursion=mode == "explore", settings=settings, mode=mode,
                                     make_plan=make_plan, name=name)
    return ctrl, ctrl.plan_end_s, ctrl


class _NotNeeded:
    """The report of a plan that does not depend on K."""

    plans_used = ()  # the task's own plan, never replaced

    def __init__(self, mode, K_user, motion, d_goal=None):
        self.mode, self.K, self.motion = mode, np.array(K_user, float), motion
        self.d = None if d_goal is None else float(d_goal)

    def report(self) -> OnlineCalibrationReport:
        why = (f"the plan is a pure {self.motion}: it does not depend on K (spec section 3), "
               "no calibration needed; the user's K is kept")
        e = CalibrationEvent(0.0, "not_needed", k_params(self.K), None, 0, False, why, self.d, None, "user")
        return OnlineCalibrationReport(self.mode, k_params(self.K), k_params(self.K), None, None, 0, 0, 0, 0, 0,
                                       (e,), why, d_user_m=self.d, d_final_m=self.d,
                                       d_note="no calibrating turn, no probe: the user's plane distance is kept")


__all__ = ["CALIBRATE_MODES", "CalibrationEvent", "OnlineCalibrationReport", "OnlineCalibrationSettings",
           "PlanInUse", "SelfCalibratingController", "format_calibration", "k_params", "plan_depends_on_K",
           "smoothstep", "wrap_with_online_calibration"]
