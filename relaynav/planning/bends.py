"""Bends only where needed: the optimal relay path where the straight one cannot go (spec section 8).

The straight start-to-goal path (:mod:`relaynav.planning.optimal_relay`) is kept when every
planned view on it is covered by usable features and the arm can follow it. When it is
not, the path bends as little as possible: a shortest-time route over localized poses
(the chain's images today, :func:`candidate_poses`; any pose in the goal frame can be
added) whose straight segments each keep coverage and the arm's limits, found by
Dijkstra with the section 4 timing as edge cost, ``L = max(d̂^f |Δc̄| / v_max, θ / ω_max)``.
With full coverage this is the single straight segment; the paper's relay path (through
every chain image) is one feasible answer of the same search, never a shorter one.

Corners are rounded so that the velocity is continuous: the route is one path on the
normalized arc parameter ``σ`` (segments ``σ_{j-1} .. σ_j`` in proportion to their ``L``,
``σ = q(t)`` the timing law), each segment a geodesic ``R(u) = R_a exp(u log(R_a^T R_b))``,
``c̄(u) = c̄_a + u (c̄_b - c̄_a)``; around corner ``j`` a window ``|σ - σ_j| < h_j`` replaces
the corner by a parabolic blend (the velocity goes linearly from one segment's to the
next's: :meth:`BentPath._corner`). The rounded path is checked again (coverage and arm),
and the windows narrowed if it fails.

The arm is checked through a callback (the planner imports no simulator): ``arm_check(
T_goal_cam_m (m, 4, 4), state) -> ArmVerdict``, ``state`` the arm's state at the start of
the poses (its joints) and ``ArmVerdict.end_state`` the one at their end, so that each
segment of a route is checked from where the previous one left the arm (a relaxed node's
state is the one of its best route so far).

Every bend is recorded with its reason: why the path cannot go straight from the
previous corner to the next one (the interval lacking coverage, the joint nearing its
limit, the links touching).
"""

from __future__ import annotations

import dataclasses
import heapq
from dataclasses import dataclass
from typing import Callable

import numpy as np
from scipy.spatial.transform import Rotation

from relaynav.errors import InputError
from relaynav.geometry.rotations import matrix_from_rotvec, rotvec_from_matrix
from relaynav.planning.optimal_relay import COVERAGE_AREA, COVERAGE_MIN_FEATURES, OptimalRelayPlan
from relaynav.planning.timing import check_criterion, timing_q

#: half-width of a corner's window, as a fraction of the shorter adjacent segment (in σ);
#: below 0.5 so that the windows of a segment's two ends never overlap.
DEFAULT_BLEND = 0.35
#: a segment's poses (and the rounded path's) are sampled at least this densely for their
#: checks: coverage changes as features cross their weights' thresholds (measured on
#: poster-narrow: a 1 mm stretch of a rounded path at 8 % spread, under the 10 % bound, lay
#: between two of its 201 samples, 3 mm apart; :func:`sampled_coverage` counts over each
#: interval, which catches such a stretch, and this step keeps each feature's weight
#: monotone between samples). 2 mm is ~2.5 px of image motion at 0.3 m with a 36 degree lens.
SAMPLE_STEP_M = 0.002
SAMPLE_STEP_DEG = 0.5
MIN_SAMPLES = 11
#: the rounded path's coverage is checked on at least this many samples.
MIN_ROUNDED_SAMPLES = 201
#: the arm is checked more sparsely (each sample is an inverse-kinematics solve and a
#: collision query; joints and links move smoothly along the path): at this step, and on
#: ARM_ROUNDED_SAMPLES samples of the rounded path.
ARM_STEP_M = 0.01
ARM_STEP_DEG = 2.0
ARM_ROUNDED_SAMPLES = 201
#: the rounded path's windows are halved at most this many times when it fails its check.
MAX_NARROWINGS = 3


@dataclass(frozen=True)
class Waypoint:
    """A localized pose a route may pass: ``R`` (3, 3) the goal frame seen from the camera,
    ``c`` (3,) its centre in the goal frame over ``d^f``; ``label`` names it in the log."""

    label: str
    R: np.ndarray
    c: np.ndarray


@dataclass(frozen=True)
class ArmVerdict:
    """What an arm check says of a stretch of poses: ``ok``, the ``reasons`` it is not
    (one line each), and the arm's ``end_state`` after it (None when not reached)."""

    ok: bool
    reasons: tuple = ()
    end_state: object = None


ArmCheck = Callable[[np.ndarray, object], ArmVerdict]


@dataclass(frozen=True)
class SegmentVerdict:
    """A candidate straight segment between waypoints ``a`` and ``b`` (indices).

    cost_s : its section 4 timing ``L`` [s at the search's speeds]; coverage_gaps : one
    line per interval of it lacking coverage; arm_reasons : the arm check's lines (empty
    when it passed or was not run: ``arm_checked``); end_state : the arm after it.
    """

    a: int
    b: int
    cost_s: float
    coverage_gaps: tuple
    uncovered_fraction: float
    arm_checked: bool
    arm_reasons: tuple
    end_state: object = None

    @property
    def ok(self) -> bool:
        return not self.coverage_gaps and not self.arm_reasons

    @property
    def reasons(self) -> tuple:
        return tuple(self.coverage_gaps) + tuple(self.arm_reasons)


@dataclass(frozen=True)
class Bend:
    """A corner of the path at waypoint ``node`` (``label``): ``reasons`` why the path does
    not go straight from the previous corner (``skipped_from``) to the next (``skipped_to``)."""

    node: int
    label: str
    skipped_from: str
    skipped_to: str
    reasons: tuple

    def to_dict(self) -> dict:
        return {"node": self.node, "label": self.label, "instead_of": f"{self.skipped_from} -> {self.skipped_to}",
                "reasons": list(self.reasons)}


@dataclass(frozen=True)
class BendReport:
    """What the search found (module doc).

    straight_reasons : why the straight path is not kept (empty when it is). route :
    waypoint labels from start to goal. bends : :class:`Bend` per corner. feasible : every
    segment of the route keeps coverage and the arm (False: no route does, and the
    least-bad one is used, ``relaxed`` True, or the straight path when even that fails).
    final_reasons : what the rounded path still fails (empty when clean). blend : the
    corner windows used. segments_checked : how many candidate segments were tried.
    """

    straight_reasons: tuple
    route: tuple
    bends: tuple
    feasible: bool
    relaxed: bool
    final_reasons: tuple
    blend: float
    segments_checked: int
    arm_checked: bool

    @property
    def straight(self) -> bool:
        return len(self.route) == 2

    def to_dict(self) -> dict:
        return {"straight": self.straight, "straight_reasons": list(self.straight_reasons), "route": list(self.route),
                "bends": [b.to_dict() for b in self.bends], "feasible": self.feasible, "relaxed": self.relaxed,
                "final_reasons": list(self.final_reasons), "blend": self.blend,
                "segments_checked": self.segments_checked, "arm_checked": self.arm_checked}


# --------------------------------------------------------------------------------------
# Geometry of segments and of the rounded route
# --------------------------------------------------------------------------------------

def _segment_poses(Ra, ca, Rb, cb, u):
    """Poses on the geodesic from ``(Ra, ca)`` to ``(Rb, cb)`` at parameters ``u`` (m,)
    (any real: outside [0, 1] the segment is extended)."""
    rv = rotvec_from_matrix(Ra.T @ Rb)
    R = np.einsum("ij,mjk->mik", Ra, matrix_from_rotvec(np.outer(u, rv)).reshape(-1, 3, 3))
    return R, ca[None] + np.outer(u, cb - ca)


def segment_cost(a: Waypoint, b: Waypoint, d_goal: float, v_max: float, w_max: float) -> float:
    """Section 4 timing of the straight segment ``a -> b``: ``max(d̂^f |Δc̄| / v_max, θ / ω_max)`` [s]."""
    theta = float(np.linalg.norm(rotvec_from_matrix(a.R.T @ b.R)))
    return max(d_goal * float(np.linalg.norm(b.c - a.c)) / v_max, theta / w_max)


@dataclass(frozen=True, eq=False)
class BentPath:
    """A route through waypoints, corners rounded (module doc).

    R : (k+1, 3, 3), c : (k+1, 3) the waypoints (start first, goal last); sigma : (k+1,)
    their knots on the normalized arc parameter; half : (k+1,) each corner's half-window
    (0 at the ends).
    """

    R: np.ndarray
    c: np.ndarray
    sigma: np.ndarray
    half: np.ndarray

    @classmethod
    def through(cls, waypoints, costs, blend: float = DEFAULT_BLEND) -> "BentPath":
        costs = np.asarray(costs, dtype=float)
        if len(waypoints) < 2 or len(costs) != len(waypoints) - 1 or np.any(costs <= 0):
            raise InputError("a bent path needs >= 2 waypoints and a positive cost per segment")
        if not 0 <= blend < 0.5:
            raise InputError(f"blend must lie in [0, 0.5), got {blend!r}")
        sigma = np.concatenate([[0.0], np.cumsum(costs) / np.sum(costs)])
        seg = np.diff(sigma)
        half = np.zeros(len(sigma))
        half[1:-1] = blend * np.minimum(seg[:-1], seg[1:])
        return cls(np.stack([w.R for w in waypoints]), np.stack([w.c for w in waypoints]), sigma, half)

    @property
    def n_segments(self) -> int:
        return len(self.sigma) - 1

    def _segment(self, j: int, s):
        """Segment j (0-based, waypoint j -> j+1), extended, at arc parameters ``s``."""
        u = (s - self.sigma[j]) / (self.sigma[j + 1] - self.sigma[j])
        return _segment_poses(self.R[j], self.c[j], self.R[j + 1], self.c[j + 1], u)

    def poses(self, q):
        """(m, 3, 3) goal frame seen from the camera and (m, 3) centres / d^f at arc
        parameters ``q`` (m,) in [0, 1] (the timing law's ``q(t)``)."""
        s = np.atleast_1d(np.asarray(q, dtype=float))
        j = np.clip(np.searchsorted(self.sigma, s, side="right") - 1, 0, self.n_segments - 1)
        R = np.empty((len(s), 3, 3))
        c = np.empty((len(s), 3))
        for k in np.unique(j):
            m = j == k
            R[m], c[m] = self._segment(int(k), s[m])
        for k in range(1, self.n_segments):
            h = self.half[k]
            m = np.abs(s - self.sigma[k]) < h
            if h <= 0 or not m.any():
                continue
            R[m], c[m] = self._corner(k, s[m] - self.sigma[k])
        return R, c

    def _corner(self, k: int, x):
        """The rounded corner at waypoint k, ``x = σ - σ_k`` in ``(-h_k, h_k)``: a parabolic
        blend, the velocity (per unit σ) going linearly from segment k-1's to segment k's,

            c̄ = c̄_k + v_a x + (v_b - v_a) (x + h)^2 / (4h),
            R = R_k exp([ω_a x + (ω_b - ω_a) (x + h)^2 / (4h)]_x)   (body-frame rotation vectors),

        equal to the segments' poses with their velocities at ``x = ±h`` (C1), and never
        faster than the faster of the two (the velocity is a convex combination of theirs)."""
        h = self.half[k]
        da, db = self.sigma[k] - self.sigma[k - 1], self.sigma[k + 1] - self.sigma[k]
        va, vb = (self.c[k] - self.c[k - 1]) / da, (self.c[k + 1] - self.c[k]) / db
        # R(u) = R_a exp(u r) in this module's convention (goal frame seen from the camera)
        wa = rotvec_from_matrix(self.R[k - 1].T @ self.R[k]) / da
        wb = rotvec_from_matrix(self.R[k].T @ self.R[k + 1]) / db
        p = ((x + h) ** 2 / (4 * h))[:, None]
        c = self.c[k][None] + np.outer(x, va) + p * (vb - va)[None]
        R = np.einsum("ij,mjk->mik", self.R[k], matrix_from_rotvec(np.outer(x, wa) + p * (wb - wa)[None]).reshape(-1, 3, 3))
        return R, c

    def duration(self, d_goal: float, v_max: float, w_max: float, criterion: str, n: int = 4001) -> float:
        """Seconds so that |v| <= v_max (m/s) and |ω| <= w_max (rad/s) along the rounded
        path with the timing law (measured on ``n`` samples: the corners' blends make the
        speed there exceed the segments' own)."""
        for name, val in (("v_max", v_max), ("w_max", w_max)):
            if not np.isfinite(val) or val <= 0:
                raise InputError(f"{name} must be a positive finite speed, got {val!r}")
        t = np.linspace(0.0, 1.0, n)
        R, c = self.poses(timing_q(t, check_criterion(criterion)))
        dt = t[1] - t[0]
        v = d_goal * np.linalg.norm(np.diff(c, axis=0), axis=1) / dt
        w = Rotation.from_matrix(np.einsum("mji,mjk->mik", R[:-1], R[1:])).magnitude() / dt
        return float(max(np.max(v) / v_max, np.max(w) / w_max))


# --------------------------------------------------------------------------------------
# Checks
# --------------------------------------------------------------------------------------

def candidate_poses(plan: OptimalRelayPlan, extra=()) -> tuple:
    """The waypoints a route may pass: the plan's localized chain images (start, relays,
    goal, in that order) and then ``extra`` (:class:`Waypoint`, e.g. poses stored in the
    database, in the goal frame). The start is index 0 and the goal index N."""
    N = plan.n_sources - 1
    out = [Waypoint("start" if r == 0 else "goal" if r == N else f"relay {r}", plan.source_R[r], plan.source_c[r])
           for r in range(plan.n_sources)]
    return tuple(out[:-1]) + tuple(extra) + (out[-1],)


def _samples(plan, a: Waypoint, b: Waypoint, step_m: float = SAMPLE_STEP_M, step_deg: float = SAMPLE_STEP_DEG) -> int:
    dist_m = plan.d_goal * float(np.linalg.norm(b.c - a.c))
    ang = float(np.degrees(np.linalg.norm(rotvec_from_matrix(a.R.T @ b.R))))
    return int(max(MIN_SAMPLES, np.ceil(dist_m / step_m) + 1, np.ceil(ang / step_deg) + 1))


def sampled_coverage(plan: OptimalRelayPlan, R, c):
    """``(n_usable (m,), area_fraction (m,), covered (m,))`` of consecutive poses ``(R, c)``
    (m, 3, 3), (m, 3) along a path, counting at each sample only the features usable
    (weight >= 0.5) there AND at its neighbours on the path.

    Why not each sample alone (:meth:`OptimalRelayPlan.coverage_at`): the spread is the
    convex hull of the usable features, which jumps when one at its corner leaves; where
    one feature leaves and another enters between two samples, both samples see a full
    hull and the stretch between them, which has neither, goes unseen (measured: a 1 mm
    stretch at 8 % spread between samples 1.6 mm apart). A feature usable at two
    consecutive samples is usable between them (its weight's ramps change by well under
    0.5 over one sample step), so this count holds over each interval, not only at the
    samples."""
    return plan.coverage_at(R, c, between_samples=True)


def coverage_gaps(plan: OptimalRelayPlan, R, c, t, what: str) -> tuple[tuple, float]:
    """``(lines, uncovered fraction)``: one line per interval of the poses ``(R, c)`` at times
    ``t`` (m,) whose view is not covered (spec section 8 bounds, counted over each interval
    between samples: :func:`sampled_coverage`), naming what lacks."""
    n, area, covered = sampled_coverage(plan, R, c)
    lines = []
    bad = ~covered
    k = 0
    while k < len(t):
        if not bad[k]:
            k += 1
            continue
        e = k
        while e + 1 < len(t) and bad[e + 1]:
            e += 1
        sl = slice(k, e + 1)
        lacks = []
        if n[sl].min() < COVERAGE_MIN_FEATURES:
            lacks.append(f"{int(n[sl].min())} usable features at worst ({COVERAGE_MIN_FEATURES} needed)")
        if area[sl].min() < COVERAGE_AREA:
            lacks.append(f"their spread {100 * area[sl].min():.1f} % of the image at worst "
                         f"({100 * COVERAGE_AREA:.0f} % needed)")
        lines.append(f"coverage lacking on {what} over t in [{t[k]:.3f}, {t[e]:.3f}]: " + ", ".join(lacks))
        k = e + 1
    return tuple(lines), float(bad.mean())


def check_segment(plan, nodes, a: int, b: int, arm_check: ArmCheck | None, state, v_max, w_max,
                  *, arm_always: bool = False) -> SegmentVerdict:
    """The straight segment from waypoint ``a`` to ``b``: coverage, then (when covered, or
    ``arm_always``) the arm from ``state``."""
    A, B = nodes[a], nodes[b]
    u = np.linspace(0.0, 1.0, _samples(plan, A, B))
    R, c = _segment_poses(A.R, A.c, B.R, B.c, u)
    what = f"{A.label} -> {B.label}"
    gaps, frac = coverage_gaps(plan, R, c, u, what)
    reasons, end, checked = (), None, False
    if arm_check is not None and (arm_always or not gaps):
        u_arm = np.linspace(0.0, 1.0, _samples(plan, A, B, ARM_STEP_M, ARM_STEP_DEG))
        v = arm_check(plan.poses_matrix(*_segment_poses(A.R, A.c, B.R, B.c, u_arm)), state)
        checked, end = True, v.end_state
        reasons = tuple(f"arm on {what}: {r}" for r in v.reasons)
    return SegmentVerdict(a, b, segment_cost(A, B, plan.d_goal, v_max, w_max), gaps, frac, checked, reasons, end)


def _state_key(state):
    """A hashable key of an arm state (joints), so that a segment is checked once per start state."""
    if state is None:
        return None
    return np.asarray(state, dtype=float).round(9).tobytes()


def _route_search(plan, nodes, arm_check, state0, v_max, w_max, verdicts, relaxed: bool, penalty: float = 10.0):
    """Dijkstra over the waypoints from 0 to the last. Strict: only segments that keep
    coverage and the arm. Relaxed: segments the arm can follow, their cost raised by
    ``penalty`` times their uncovered fraction. Returns the route (indices) or None."""
    goal = len(nodes) - 1
    dist, prev, state = {0: 0.0}, {}, {0: state0}
    heap, settled = [(0.0, 0)], set()
    while heap:
        d, a = heapq.heappop(heap)
        if a in settled:
            continue
        settled.add(a)
        if a == goal:
            break
        for b in range(len(nodes)):
            if b in settled or b == a:
                continue
            lower = segment_cost(nodes[a], nodes[b], plan.d_goal, v_max, w_max)
            if d + lower >= dist.get(b, np.inf):
                continue  # cannot improve on b: spare the checks
            key = (a, b, _state_key(state[a]) if arm_check is not None else None)
            v = verdicts.get(key)
            if v is None:
                v = verdicts[key] = check_segment(plan, nodes, a, b, arm_check, state[a], v_max, w_max,
                                                  arm_always=relaxed)
            if v.arm_reasons or (not relaxed and v.coverage_gaps):
                continue
            cost = v.cost_s * (1.0 + penalty * v.uncovered_fraction) if relaxed else v.cost_s
            if d + cost < dist.get(b, np.inf):
                dist[b], prev[b], state[b] = d + cost, a, v.end_state
                heapq.heappush(heap, (d + cost, b))
    if goal not in prev:
        return None
    route = [goal]
    while route[-1] != 0:
        route.append(prev[route[-1]])
    return route[::-1]


def _rounded_samples(plan, path_plan) -> int:
    """Samples of the rounded path so that consecutive ones are at most SAMPLE_STEP_M and
    SAMPLE_STEP_DEG apart (measured on a fine sampling of its arc parameter)."""
    R, c = path_plan.path.poses(np.linspace(0.0, 1.0, 2001))
    dist_m = plan.d_goal * float(np.sum(np.linalg.norm(np.diff(c, axis=0), axis=1)))
    ang = float(np.degrees(np.sum(Rotation.from_matrix(np.einsum("mji,mjk->mik", R[:-1], R[1:])).magnitude())))
    # sampled in normalized time: the timing law's speed peaks at 1.5x its mean (the
    # acceleration law), hence 2x the samples
    return int(max(MIN_ROUNDED_SAMPLES, 2 * np.ceil(dist_m / SAMPLE_STEP_M) + 1, 2 * np.ceil(ang / SAMPLE_STEP_DEG) + 1))


def _check_rounded(plan, path_plan, arm_check, state0) -> tuple:
    """What the rounded path still fails: coverage gaps and the arm, over the whole path
    (sampled in normalized time, as the servo follows it)."""
    t = np.linspace(0.0, 1.0, _rounded_samples(plan, path_plan))
    R, c = path_plan._poses(t)
    gaps, _ = coverage_gaps(plan, R, c, t, "the rounded path")
    arm = ()
    if arm_check is not None:
        v = arm_check(path_plan.poses_matrix(*path_plan._poses(np.linspace(0.0, 1.0, ARM_ROUNDED_SAMPLES))), state0)
        arm = tuple(f"arm on the rounded path: {r}" for r in v.reasons)
    return gaps + arm


def bend_where_needed(plan: OptimalRelayPlan, *, v_max: float, w_max: float, arm_check: ArmCheck | None = None,
                      arm_state=None, extra_waypoints=(), blend: float = DEFAULT_BLEND) -> OptimalRelayPlan:
    """The plan with the straight path kept where it is feasible, else bent (module doc).

    Parameters
    ----------
    plan : a straight :func:`~relaynav.planning.optimal_relay.plan_optimal_relay` plan.
    v_max, w_max : the speeds of the section 4 timing (m/s, rad/s).
    arm_check : optional ``(T_goal_cam_m (m, 4, 4), state) -> ArmVerdict``; arm_state :
        the arm's state at the start (its joints).
    extra_waypoints : more localized poses a route may pass (:func:`candidate_poses`).
    blend : corner windows (:data:`DEFAULT_BLEND`).

    Returns the plan with ``bends`` (:class:`BendReport`) and, when bent, ``path``.
    """
    if not plan.is_straight:
        raise InputError("bend_where_needed takes a straight plan")
    for name, val in (("v_max", v_max), ("w_max", w_max)):
        if not (np.isfinite(val) and val > 0):
            raise InputError(f"{name} must be a positive finite speed, got {val!r}")
    nodes = candidate_poses(plan, extra_waypoints)
    goal = len(nodes) - 1
    straight = check_segment(plan, nodes, 0, goal, arm_check, arm_state, v_max, w_max, arm_always=True)
    verdicts = {}
    if straight.ok:
        report = BendReport((), (nodes[0].label, nodes[-1].label), (), True, False, (), 0.0, 1,
                            arm_check is not None)
        return dataclasses.replace(plan, bends=report)
    route = _route_search(plan, nodes, arm_check, arm_state, v_max, w_max, verdicts, relaxed=False)
    relaxed = route is None
    if relaxed:
        route = _route_search(plan, nodes, arm_check, arm_state, v_max, w_max, verdicts, relaxed=True)
    n_checked = len(verdicts) + 1
    if route is None or len(route) == 2:
        # nothing better than the straight path: kept, with its reasons
        report = BendReport(straight.reasons, (nodes[0].label, nodes[-1].label), (), False, relaxed,
                            straight.reasons, 0.0, n_checked, arm_check is not None)
        return dataclasses.replace(plan, bends=report)
    wps = [nodes[i] for i in route]
    costs = [segment_cost(a, b, plan.d_goal, v_max, w_max) for a, b in zip(wps[:-1], wps[1:])]
    bends = []
    for j in range(1, len(route) - 1):
        a, b = route[j - 1], route[j + 1]
        v = next((v for (x, y, _), v in verdicts.items() if (x, y) == (a, b)), None)
        if v is None:
            v = check_segment(plan, nodes, a, b, None, None, v_max, w_max)
        reasons = v.reasons or (f"{nodes[a].label} -> {nodes[b].label} is not shorter",)
        bends.append(Bend(route[j], nodes[route[j]].label, nodes[a].label, nodes[b].label, tuple(reasons)))
    b_used, final = blend, ()
    for _ in range(MAX_NARROWINGS + 1):
        bent = dataclasses.replace(plan, path=BentPath.through(wps, costs, b_used))
        final = _check_rounded(plan, bent, arm_check, arm_state)
        if not final or b_used < 0.05:
            break
        b_used /= 2
    report = BendReport(straight.reasons, tuple(w.label for w in wps), tuple(bends), not relaxed, relaxed, final,
                        float(b_used), n_checked, arm_check is not None)
    return dataclasses.replace(bent, bends=report)


__all__ = ["DEFAULT_BLEND", "ArmCheck", "ArmVerdict", "Bend", "BendReport", "BentPath", "SegmentVerdict",
           "Waypoint", "bend_where_needed", "candidate_poses", "check_segment", "coverage_gaps", "sampled_coverage",
           "segment_cost"]
