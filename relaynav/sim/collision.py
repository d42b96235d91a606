"""The xArm6 along a planned camera path: joint limits and self-collision.

A camera path the servo is to follow is only feasible if the arm can follow it: the
resolved-rate servo moves the joints continuously from where they are, so the joints
along the path are the inverse-kinematics *continuation* from the arm's current joints
(each sample solved from the previous one's answer, no wrapping, no clipping:
:meth:`ArmKinematics.ik <relaynav.sim.kinematics.ArmKinematics.ik>`). At every sample
:func:`check_arm_path` checks

- each joint's distance to its limits (a joint within ``limit_margin_rad`` of a limit, or
  past it, is named with the interval of the path where it is so);
- the distance between every pair of non-adjacent links (PyBullet's
  ``getClosestPoints`` on the arm's own collision shapes, as
  :meth:`Simulator.in_self_collision <relaynav.sim.simulator.Simulator.in_self_collision>`
  does; a pair closer than ``clearance_m`` is named with its interval);
- that the pose is reached at all (out of reach: the continuation stops there).

Adjacent links (a joint between them) always touch at the joint and are not checked.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from relaynav.errors import InputError
from relaynav.sim.arm import XARM6_FLANGE_LINK
from relaynav.sim.native_output import pybullet as pb

#: a joint this close to a limit [rad] counts as near it (the servo stops 1e-3 rad from it,
#: and tracks the plan within a few mm: 0.1 rad leaves room for both).
DEFAULT_LIMIT_MARGIN_RAD = 0.1
#: two non-adjacent links closer than this [m] count as touching.
DEFAULT_CLEARANCE_M = 0.005
ISSUE_KINDS = ("joint_limit", "self_collision", "unreachable")


@dataclass(frozen=True)
class LinkContact:
    """Two non-adjacent links of the arm closer than a clearance: their names, the distance
    between their collision shapes [m] (negative: penetration) and the point on ``link_a``
    (world frame, m)."""

    link_a: str
    link_b: str
    distance_m: float
    point_world_m: tuple


def link_names(client: int, body: int) -> dict:
    """``{link index: name}`` of a body (-1 is the base)."""
    names = {-1: pb.getBodyInfo(body, physicsClientId=client)[0].decode()}
    for j in range(pb.getNumJoints(body, physicsClientId=client)):
        names[j] = pb.getJointInfo(body, j, physicsClientId=client)[12].decode()
    return names


def self_contacts(client: int, body: int, clearance_m: float, names: dict | None = None) -> tuple:
    """The pairs of non-adjacent arm links closer than ``clearance_m`` at the joints currently
    set: a tuple of :class:`LinkContact`, the closest first."""
    names = names or link_names(client, body)
    out = []
    links = range(-1, XARM6_FLANGE_LINK + 1)
    for a in links:
        for b in links:
            if b <= a + 1:
                continue  # adjacent links share a joint
            pts = pb.getClosestPoints(body, body, clearance_m, linkIndexA=a, linkIndexB=b, physicsClientId=client)
            if pts:
                p = min(pts, key=lambda c: c[8])
                out.append(LinkContact(names[a], names[b], float(p[8]), tuple(float(v) for v in p[5])))
    return tuple(sorted(out, key=lambda c: c.distance_m))


@dataclass(frozen=True)
class ArmIssue:
    """One reason the arm cannot follow a path, over the interval where it holds.

    kind : "joint_limit", "self_collision" or "unreachable". what : the joint
    ("joint 3, upper limit 0.192 rad") or the link pair ("link_base-link5"), or the
    residual of an unreachable pose. t_first, t_last : path times of the first and last
    sample where it holds. t_worst, worst : where it is worst and how bad — a joint's
    margin to its limit [rad] (negative past it), the links' distance [m], or the position
    residual [m]. camera_world_m : the camera centre at ``t_worst``.
    """

    kind: str
    what: str
    t_first: float
    t_last: float
    t_worst: float
    worst: float
    camera_world_m: tuple

    def describe(self) -> str:
        span = f"t {self.t_first:.3f}" if self.t_first == self.t_last else f"t in [{self.t_first:.3f}, {self.t_last:.3f}]"
        at = f"at t {self.t_worst:.3f}, camera at {np.round(self.camera_world_m, 3).tolist()} m"
        if self.kind == "joint_limit":
            how = f"{-self.worst:.3f} rad past it" if self.worst < 0 else f"{self.worst:.3f} rad from it"
            return f"{self.what} neared over {span}: {how} at worst ({at})"
        if self.kind == "self_collision":
            return f"links {self.what} touch over {span}: {1e3 * self.worst:.1f} mm apart at worst ({at})"
        return f"camera pose unreachable from {span} on ({self.what}; {at})"

    def to_dict(self) -> dict:
        return {"kind": self.kind, "what": self.what, "t_first": self.t_first, "t_last": self.t_last,
                "t_worst": self.t_worst, "worst": self.worst, "camera_world_m": list(self.camera_world_m),
                "describe": self.describe()}


@dataclass(frozen=True, eq=False)
class ArmPathCheck:
    """The arm along a sampled camera path (:func:`check_arm_path`).

    t : (m,) the samples' path times. q_rad : (k, 6) joints of the continuation at the
    first k <= m samples (k < m when a pose is out of reach). issues : :class:`ArmIssue`
    tuple. joint_margin_rad : (6,) smallest distance of each joint to a limit over the
    path (negative past it). clearance_m : smallest distance between non-adjacent links
    found under the clearance (inf when none came that close).
    """

    t: np.ndarray
    q_rad: np.ndarray
    issues: tuple
    joint_margin_rad: np.ndarray
    clearance_m: float

    @property
    def ok(self) -> bool:
        return not self.issues

    @property
    def q_end(self) -> np.ndarray | None:
        """Joints at the path's end (None when it is not reached)."""
        return self.q_rad[-1] if len(self.q_rad) == len(self.t) else None


def _intervals(kind, hits, t, cam, worst_is_min=True):
    """``hits``: {what: [(sample, value)]} -> ArmIssues, one per what (first..last sample)."""
    out = []
    for what, h in hits.items():
        idx = [i for i, _ in h]
        vals = np.array([v for _, v in h])
        w = int(np.argmin(vals)) if worst_is_min else int(np.argmax(vals))
        out.append(ArmIssue(kind, what, float(t[idx[0]]), float(t[idx[-1]]), float(t[idx[w]]), float(vals[w]),
                            tuple(float(v) for v in cam[idx[w]])))
    return out


def check_arm_path(kinematics, T_world_cam, q_start, t=None, *, limit_margin_rad: float = DEFAULT_LIMIT_MARGIN_RAD,
                   clearance_m: float = DEFAULT_CLEARANCE_M) -> ArmPathCheck:
    """Check that the arm can follow the camera poses ``T_world_cam`` (m, 4, 4) from the
    joints ``q_start`` (6,) [rad] (module doc).

    ``kinematics``: an :class:`~relaynav.sim.kinematics.ArmKinematics`. ``t``: (m,) the
    samples' times (default 0..1), used to name where an issue holds. The first pose need
    not be ``fk(q_start)`` exactly: the continuation starts from ``q_start``.
    """
    T = np.asarray(T_world_cam, dtype=float)
    if T.ndim != 3 or T.shape[1:] != (4, 4) or len(T) < 1 or not np.all(np.isfinite(T)):
        raise InputError(f"T_world_cam must be a finite (m, 4, 4) stack of poses, got shape {T.shape}")
    q = np.asarray(q_start, dtype=float)
    if q.shape != (6,) or not np.all(np.isfinite(q)):
        raise InputError(f"q_start must be a finite (6,) joint vector [rad], got {q_start!r}")
    t = np.linspace(0.0, 1.0, len(T)) if t is None else np.asarray(t, dtype=float)
    if t.shape != (len(T),):
        raise InputError(f"t must have one time per pose ({len(T)}), got shape {t.shape}")
    if not (limit_margin_rad >= 0 and clearance_m >= 0):
        raise InputError(f"limit_margin_rad and clearance_m must be >= 0, got {limit_margin_rad}, {clearance_m}")
    lim = kinematics.joint_limits
    cam = T[:, :3, 3]
    qs, joint_hits, link_hits, unreachable = [], {}, {}, []
    margins = np.full(6, np.inf)
    clearance = np.inf
    for i, Ti in enumerate(T):
        r = kinematics.ik(Ti, q, iterations=40)
        if not r.reached:
            unreachable.append(ArmIssue("unreachable", f"residual {1e3 * r.position_error_m:.1f} mm, "
                                        f"{r.angle_error_deg:.2f} deg", float(t[i]), float(t[-1]), float(t[i]),
                                        float(r.position_error_m), tuple(float(v) for v in cam[i])))
            break
        q = r.q
        qs.append(q)
        lower, upper = q - lim[:, 0], lim[:, 1] - q
        margins = np.minimum(margins, np.minimum(lower, upper))
        for j in range(6):
            side, m = ("lower", lower[j]) if lower[j] < upper[j] else ("upper", upper[j])
            if m < limit_margin_rad:
                what = f"joint {j + 1}, {side} limit {lim[j, 0 if side == 'lower' else 1]:.3f} rad"
                joint_hits.setdefault(what, []).append((i, float(m)))
        for c in kinematics.self_contacts(q, clearance_m):
            link_hits.setdefault(f"{c.link_a}-{c.link_b}", []).append((i, c.distance_m))
            clearance = min(clearance, c.distance_m)
    issues = (_intervals("joint_limit", joint_hits, t, cam) + _intervals("self_collision", link_hits, t, cam)
              + unreachable)
    return ArmPathCheck(t, np.array(qs).reshape(-1, 6), tuple(issues), margins, float(clearance))


__all__ = ["DEFAULT_CLEARANCE_M", "DEFAULT_LIMIT_MARGIN_RAD", "ISSUE_KINDS", "ArmIssue", "ArmPathCheck",
           "LinkContact", "check_arm_path", "link_names", "self_contacts"]
