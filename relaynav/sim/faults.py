"""Faults injected into a simulated run: occlusion, lost frames, latency, image noise, light drift.

Each fault is a property of the simulated world or of the camera's pipeline, never of the
controller, and each is seeded, so a run with faults is as reproducible as one without:

- ``occlusion=F``: a flat box of the PyBullet scene (:class:`Occluder`) slides parallel
  to the reference plane, between the camera and it, stops where it hides about a
  fraction F of the tracked features from the camera's planned pose, and slides away
  again (or stays: ``occlusion=F:stay``). The renderer draws it (colour and depth), so
  the tracker meets a real occluder, not a painted mask;
- ``dropout=P``: each frame is lost with probability P (the feature source is not called);
- ``latency=N``: the features reach the controller N control periods after their frame
  was taken (the first N periods have no measurement at all);
- ``noise=S``: Gaussian noise of S grey levels (standard deviation) on every pixel;
- ``light=A``: the light's direction turns by ``A x`` :data:`LIGHT_TURN_DEG` over the run
  (EGL and the TinyRenderer both render the direction) and the image's gain and gamma
  drift by a fraction A, applied to the rendered image (EGL ignores the light's intensity).

Several faults combine (:func:`parse_faults`). :class:`FaultInjector` applies them in a
run and records what happened when (:class:`FaultStep`), for the log's ``/faults`` topic.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from relaynav.errors import InputError
from relaynav.geometry.camera import project_points
from relaynav.geometry.rotations import matrix_from_rotvec_deg

FAULT_KINDS = ("occlusion", "dropout", "latency", "noise", "light")

#: The two levels of each fault the benchmarks run (occlusion fraction, loss probability,
#: control periods of delay, grey levels, drift fraction).
FAULT_LEVELS = {"occlusion": (0.3, 0.6), "dropout": (0.1, 0.3), "latency": (2, 5), "noise": (5.0, 15.0),
                "light": (0.2, 0.5)}

#: At ``light=1`` the light's direction turns this far over the run.
LIGHT_TURN_DEG = 60.0

#: When the occluder moves, as fractions of the run's nominal duration: it slides in over
#: [start, start + move], hides [start + move, leave] and slides out over [leave, leave + move].
OCCLUSION_START, OCCLUSION_MOVE, OCCLUSION_LEAVE = 0.15, 0.15, 0.55

#: The occluder's height above the reference plane, as a fraction of the camera's distance to it.
OCCLUDER_HEIGHT_FRACTION = 0.35


@dataclass(frozen=True)
class FaultSpec:
    """The faults of one run (all zero: none). See the module doc for each.

    occlusion : fraction of the features hidden while the occluder is in place, [0, 1].
    occlusion_stays : the occluder stays once in place (never leaves).
    dropout : probability that a frame is lost, [0, 1).
    latency_steps : delay of the features, control periods (>= 0).
    noise_grey : standard deviation of the image noise, grey levels (0-255 scale).
    light : drift of the light direction, gain and gamma over the run, fraction [0, 1].
    seed : of every random draw of the faults.
    """

    occlusion: float = 0.0
    occlusion_stays: bool = False
    dropout: float = 0.0
    latency_steps: int = 0
    noise_grey: float = 0.0
    light: float = 0.0
    seed: int = 0

    def __post_init__(self):
        if not 0.0 <= self.occlusion <= 1.0:
            raise InputError(f"occlusion must be a fraction of the features in [0, 1], got {self.occlusion}")
        if not 0.0 <= self.dropout < 1.0:
            raise InputError(f"dropout must be a probability in [0, 1), got {self.dropout}")
        if int(self.latency_steps) != self.latency_steps or self.latency_steps < 0:
            raise InputError(f"latency must be a whole number of control periods >= 0, got {self.latency_steps}")
        if not 0.0 <= self.noise_grey <= 128.0:
            raise InputError(f"noise must be 0-128 grey levels, got {self.noise_grey}")
        if not 0.0 <= self.light <= 1.0:
            raise InputError(f"light must be a drift fraction in [0, 1], got {self.light}")

    @property
    def active(self) -> bool:
        return bool(self.occlusion or self.dropout or self.latency_steps or self.noise_grey or self.light)

    @property
    def image_faults(self) -> bool:
        """Faults that change the rendered image (noise, light)."""
        return bool(self.noise_grey or self.light)

    def describe(self) -> str:
        parts = []
        if self.occlusion:
            parts.append(f"occlusion={self.occlusion:g}" + (":stay" if self.occlusion_stays else ""))
        for name, v in (("dropout", self.dropout), ("latency", self.latency_steps), ("noise", self.noise_grey),
                        ("light", self.light)):
            if v:
                parts.append(f"{name}={v:g}")
        return " ".join(parts) or "none"

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def parse_fault(text: str) -> dict:
    """One ``KIND=VALUE`` option (``occlusion=0.3``, ``occlusion=1:stay``, ``dropout=0.1``,
    ``latency=2``, ``noise=5``, ``light=0.2``) as FaultSpec keyword arguments."""
    kind, sep, value = str(text).partition("=")
    kind = kind.strip().lower()
    if not sep or kind not in FAULT_KINDS:
        raise InputError(f"--fault {text!r}: expected KIND=VALUE with KIND one of {', '.join(FAULT_KINDS)}")
    value, _, flag = value.partition(":")
    if flag and not (kind == "occlusion" and flag == "stay"):
        raise InputError(f"--fault {text!r}: only occlusion takes a flag (occlusion=F:stay)")
    try:
        x = float(value)
    except ValueError:
        raise InputError(f"--fault {text!r}: {value!r} is not a number") from None
    if kind == "latency":
        if x != int(x):
            raise InputError(f"--fault {text!r}: latency is a whole number of control periods")
        return {"latency_steps": int(x)}
    if kind == "occlusion":
        return {"occlusion": x, "occlusion_stays": flag == "stay"}
    return {"noise_grey" if kind == "noise" else kind: x}


def parse_faults(texts, seed: int = 0) -> FaultSpec:
    """A :class:`FaultSpec` from several ``KIND=VALUE`` options (each kind at most once)."""
    kw: dict = {}
    for text in texts or ():
        one = parse_fault(text)
        if set(one) & set(kw) - {"occlusion_stays"}:
            raise InputError(f"--fault {text!r}: that fault is already given")
        kw.update(one)
    try:
        return FaultSpec(seed=int(seed), **kw)
    except InputError as exc:
        raise InputError(f"--fault {' '.join(map(str, texts))}: {exc}") from None


# --------------------------------------------------------------------------- the occluder


def _smooth(u):
    u = np.clip(u, 0.0, 1.0)
    return u * u * (3.0 - 2.0 * u)


@dataclass(frozen=True)
class OccluderPlacement:
    """Where the occluder moves: a bar in a plane parallel to the reference plane.

    centre_world (3,): the bar's centre when in place; axis_u_world (3,): its sliding
    direction; half_width_m, half_length_m: its half sizes across and along the bar;
    travel_m: how far from ``centre_world`` along u it waits before entering and after
    leaving (outside the features' shadow); target_fraction: the fraction of features the
    placement hides from ``T_world_cam_ref``.
    """

    centre_world: np.ndarray
    axis_u_world: np.ndarray
    axis_v_world: np.ndarray
    normal_world: np.ndarray
    half_width_m: float
    half_length_m: float
    travel_m: float
    target_fraction: float


def place_occluder(p_features_world: np.ndarray, T_world_cam_ref: np.ndarray, plane_point_world: np.ndarray,
                   plane_normal_world: np.ndarray, fraction: float, seed: int = 0) -> OccluderPlacement:
    """The bar that hides ``fraction`` of the features from the camera at ``T_world_cam_ref``.

    The bar lies at :data:`OCCLUDER_HEIGHT_FRACTION` of the camera's height above the
    plane; each feature's ray to the camera crosses that plane at ``q_i``; the bar, centred
    on the median of the crossings along its sliding axis (the camera's x axis in the
    plane, turned by a seeded angle), is just wide enough to cover ``fraction`` of them,
    and long enough to cover them all along the other axis.
    """
    p = np.asarray(p_features_world, float)
    p = p[np.all(np.isfinite(p), axis=1)]
    if len(p) < 1:
        raise InputError("the occluder needs the features' world points (none is finite)")
    n = np.asarray(plane_normal_world, float) / np.linalg.norm(plane_normal_world)
    c = np.asarray(T_world_cam_ref, float)[:3, 3]
    D = float(n @ (c - plane_point_world))
    if D <= 0.05:
        raise InputError(f"the camera is {D:.3f} m from the plane: no room for an occluder")
    h = OCCLUDER_HEIGHT_FRACTION * D
    ang = np.random.default_rng(seed).uniform(-np.pi / 4, np.pi / 4)
    x = T_world_cam_ref[:3, 0] - (T_world_cam_ref[:3, 0] @ n) * n
    x /= np.linalg.norm(x)
    y = np.cross(n, x)
    u = np.cos(ang) * x + np.sin(ang) * y
    v = np.cross(n, u)
    # each feature's ray to the camera at height h above the plane (heights measured along n)
    hp = (p - plane_point_world) @ n
    lam = (h - hp) / (D - hp)
    q = p + lam[:, None] * (c - p)
    o = np.asarray(plane_point_world, float) + h * n
    qu, qv = (q - o) @ u, (q - o) @ v
    uc = float(np.median(qu))
    if fraction >= 1.0:
        half_w = float(np.max(np.abs(qu - uc))) + 0.02
    else:
        half_w = float(np.quantile(np.abs(qu - uc), fraction))
    vc = 0.5 * (qv.max() + qv.min())
    half_l = 0.5 * (qv.max() - qv.min()) + 0.03
    span = float(qu.max() - qu.min())
    return OccluderPlacement(centre_world=o + uc * u + vc * v, axis_u_world=u, axis_v_world=v, normal_world=n,
                             half_width_m=max(half_w, 0.003), half_length_m=half_l,
                             travel_m=span + 2 * half_w + 0.05, target_fraction=float(fraction))


class Occluder:
    """The occluding bar as a body of the simulator's PyBullet scene, moved over time.

    ``schedule_s = (t_enter, t_in_place, t_leave, t_gone)``; with ``stays`` it never leaves.
    """

    def __init__(self, client_id: int, placement: OccluderPlacement, schedule_s, stays: bool = False):
        from relaynav.geometry.se3 import quat_xyzw_from_matrix
        from relaynav.sim.native_output import pybullet as pb

        self.pb, self.client = pb, int(client_id)
        self.placement, self.stays = placement, bool(stays)
        self.schedule_s = tuple(float(t) for t in schedule_s)
        pl = placement
        R = np.column_stack([pl.axis_u_world, pl.axis_v_world, pl.normal_world])
        self._quat = list(quat_xyzw_from_matrix(R))
        shape = pb.createVisualShape(pb.GEOM_BOX, halfExtents=[pl.half_width_m, pl.half_length_m, 0.004],
                                     rgbaColor=[0.35, 0.33, 0.3, 1.0], specularColor=[0, 0, 0],
                                     physicsClientId=self.client)
        self.body_id = pb.createMultiBody(0, -1, shape, self.position(0.0).tolist(), self._quat,
                                          physicsClientId=self.client)

    def offset_m(self, t_s: float) -> float:
        """The bar's offset from its in-place centre along its sliding axis at ``t_s``."""
        t0, t1, t2, t3 = self.schedule_s
        travel = self.placement.travel_m
        if t_s < t1 or self.stays:
            return -travel * (1.0 - float(_smooth((t_s - t0) / max(t1 - t0, 1e-9))))
        return travel * float(_smooth((t_s - t2) / max(t3 - t2, 1e-9)))

    def in_place(self, t_s: float) -> bool:
        t0, t1, t2, _ = self.schedule_s
        return t_s >= t1 and (self.stays or t_s <= t2)

    def position(self, t_s: float) -> np.ndarray:
        return self.placement.centre_world + self.offset_m(t_s) * self.placement.axis_u_world

    def update(self, t_s: float) -> None:
        self.pb.resetBasePositionAndOrientation(self.body_id, self.position(t_s).tolist(), self._quat,
                                                physicsClientId=self.client)


# --------------------------------------------------------------------------- the image faults


def drift_lighting(lighting, spec: FaultSpec, u: float):
    """The scene's lighting with its direction turned by ``u * light * LIGHT_TURN_DEG`` (u in [0, 1])
    about a seeded horizontal axis."""
    if not spec.light:
        return lighting
    rng = np.random.default_rng(spec.seed + 7)
    a = rng.uniform(0, 2 * np.pi)
    axis = np.array([np.cos(a), np.sin(a), 0.0])
    R = matrix_from_rotvec_deg(axis * (u * spec.light * LIGHT_TURN_DEG))
    d = R @ np.asarray(lighting.direction_world, float)
    return dataclasses.replace(lighting, direction_world=d / np.linalg.norm(d))


def gain_gamma(spec: FaultSpec, u: float) -> tuple[float, float]:
    """The image's gain and gamma at drift ``u`` in [0, 1]: each drifts by ``light`` (signs seeded)."""
    rng = np.random.default_rng(spec.seed + 11)
    sg, sy = rng.choice([-1.0, 1.0], size=2)
    return 1.0 + sg * spec.light * u, 1.0 + sy * spec.light * u


def apply_image_faults(rgb: np.ndarray, gain: float, gamma: float, noise_grey: float, rng) -> np.ndarray:
    """``255 gain (I/255)^gamma + N(0, noise_grey)``, clipped to uint8."""
    x = np.asarray(rgb, dtype=np.float32) / 255.0
    if gamma != 1.0:
        x = np.power(x, gamma)
    x = 255.0 * gain * x
    if noise_grey > 0:
        x = x + rng.normal(0.0, noise_grey, size=x.shape).astype(np.float32)
    return np.clip(np.rint(x), 0, 255).astype(np.uint8)


# --------------------------------------------------------------------------- one run's faults


@dataclass(frozen=True)
class FaultStep:
    """What the faults did at one control step (the ``/faults`` topic).

    t_s: the step's time; frame_lost: its frame was dropped; measured_t_s: the time of the
    frame the features came from (None: no measurement reached the controller);
    occluder_offset_m: the bar's offset from its in-place centre (None: no occluder);
    occluder_in_place; hidden: features hidden by the scene at this step (from the truth,
    -1 unknown); gain, gamma: the image's; light_turn_deg: how far the light has turned.
    """

    t_s: float
    frame_lost: bool
    measured_t_s: float | None
    occluder_offset_m: float | None
    occluder_in_place: bool
    hidden: int
    gain: float
    gamma: float
    light_turn_deg: float

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class Measurement:
    """What reached the controller at a step: the features and the time of their frame.

    ``t_measured_s`` None: nothing reached it (a lost frame, or the first periods of a delay).
    """

    s_px: np.ndarray
    valid: np.ndarray
    t_measured_s: float | None


class FaultInjector:
    """Applies a :class:`FaultSpec` to one run of a simulator.

    ``render()`` renders with the drifted light and returns the faulty image;
    :meth:`wrap_features` gives the feature source the controller sees (dropout, latency,
    and, for ideal features, hiding by the scene); ``steps`` records each step's faults.
    ``duration_s`` is the run's nominal duration (the plan's), over which the light drifts
    and the occluder moves.
    """

    def __init__(self, spec: FaultSpec, sim, duration_s: float, dt_s: float):
        self.spec, self.sim = spec, sim
        self.duration_s, self.dt_s = max(float(duration_s), 1e-6), float(dt_s)
        self.rng_frames = np.random.default_rng([spec.seed, 1])
        self.rng_noise = np.random.default_rng([spec.seed, 2])
        self.occluder: Occluder | None = None
        self.steps: list[FaultStep] = []
        self._t = 0.0

    def schedule_s(self) -> tuple[float, float, float, float]:
        d = self.duration_s
        t0, t1 = OCCLUSION_START * d, (OCCLUSION_START + OCCLUSION_MOVE) * d
        return t0, t1, OCCLUSION_LEAVE * d, (OCCLUSION_LEAVE + OCCLUSION_MOVE) * d

    def add_occluder(self, p_features_world: np.ndarray, T_world_cam_ref: np.ndarray) -> Occluder | None:
        """Put the occluder in the scene (call once, before the run), placed to hide
        ``spec.occlusion`` of the features seen from ``T_world_cam_ref`` (e.g. the planned
        pose in the middle of the occlusion)."""
        if not self.spec.occlusion:
            return None
        sc = self.sim.scene
        pl = place_occluder(p_features_world, T_world_cam_ref, sc.plane_point_world, sc.plane_normal_world,
                            self.spec.occlusion, self.spec.seed)
        self.occluder = Occluder(self.sim.client_id, pl, self.schedule_s(), self.spec.occlusion_stays)
        return self.occluder

    def _u(self, t_s: float) -> float:
        return float(np.clip(t_s / self.duration_s, 0.0, 1.0))

    def set_time(self, t_s: float) -> None:
        """Move the world to time ``t_s`` (the occluder)."""
        self._t = float(t_s)
        if self.occluder is not None:
            self.occluder.update(self._t)

    def render(self):
        """The current view with the faults of the image (light, gain, gamma, noise)."""
        from relaynav.sim.simulator import Frame

        u = self._u(self._t)
        light = drift_lighting(self.sim.scene.lighting, self.spec, u)
        frame = self.sim.render(lighting=light)
        if not self.spec.image_faults:
            return frame
        gain, gamma = gain_gamma(self.spec, u)
        rgb = apply_image_faults(frame.rgb, gain, gamma, self.spec.noise_grey, self.rng_noise)
        return Frame(rgb, frame.depth_m, frame.T_world_cam, frame.segmentation)

    def wrap_features(self, features, K=None):
        return FaultyFeatures(features, self, K)

    def record(self, t_s: float, frame_lost: bool, measured_t_s, hidden: int = -1) -> FaultStep:
        u = self._u(t_s)
        gain, gamma = gain_gamma(self.spec, u) if self.spec.light else (1.0, 1.0)
        oc = self.occluder
        step = FaultStep(t_s=float(t_s), frame_lost=bool(frame_lost), measured_t_s=measured_t_s,
                         occluder_offset_m=None if oc is None else oc.offset_m(t_s),
                         occluder_in_place=bool(oc is not None and oc.in_place(t_s)), hidden=int(hidden),
                         gain=float(gain), gamma=float(gamma), light_turn_deg=u * self.spec.light * LIGHT_TURN_DEG)
        self.steps.append(step)
        return step


class FaultyFeatures:
    """A feature source as the controller receives it under the faults.

    A lost frame (``dropout``) never reaches the inner source; with ``latency=N`` the
    controller gets, at step k, what the inner source measured at step k - N (nothing for
    the first N steps). For a source of known points (``p_world``, the ideal features) the
    features hidden by the scene (the rendered depth nearer than the point's) are invalid,
    as a tracker would lose them. :attr:`last_measurement` is the :class:`Measurement` of the last call.
    """

    def __init__(self, inner, injector: FaultInjector, K=None):
        self.inner, self.injector = inner, injector
        self.name = getattr(inner, "name", "features")
        self.K = None if K is None else np.asarray(K, float)
        self._queue: list[tuple[float, np.ndarray, np.ndarray]] = []
        self.last_measurement: Measurement | None = None
        self.frame_lost = False

    def _hide_by_depth(self, s, valid, T_world_cam, frame):
        p = getattr(self.inner, "p_world", None)
        if p is None or self.K is None or frame is None or getattr(frame, "depth_m", None) is None:
            return s, valid
        _, z = project_points(self.K, T_world_cam, p)
        h, w = frame.depth_m.shape
        ok = valid & np.all(np.isfinite(s), axis=1)
        u = np.clip(np.rint(np.nan_to_num(s[:, 0])).astype(int), 0, w - 1)
        v = np.clip(np.rint(np.nan_to_num(s[:, 1])).astype(int), 0, h - 1)
        hidden = ok & (frame.depth_m[v, u] < z - np.maximum(0.01 * z, 0.003))
        return np.where(hidden[:, None], np.nan, s), valid & ~hidden

    def measure(self, T_world_cam, frame=None, t_s=None):
        t = float(t_s or 0.0)
        spec = self.injector.spec
        lost = bool(spec.dropout and self.injector.rng_frames.random() < spec.dropout)
        self.frame_lost = lost
        if not lost:
            s, valid = self.inner.measure(T_world_cam, frame, t_s=t_s)
            s, valid = self._hide_by_depth(np.asarray(s, float), np.asarray(valid, bool), T_world_cam, frame)
            self._queue.append((t, s, valid))
        # the measurement whose frame is latency_steps periods old (if it was not lost)
        due = t - spec.latency_steps * self.injector.dt_s
        ready = [m for m in self._queue if m[0] <= due + 1e-9]
        self._queue = [m for m in self._queue if m[0] > due + 1e-9]
        n = len(getattr(self.inner, "x_goal_px", ())) or None
        if ready and (spec.latency_steps == 0 or abs(ready[-1][0] - due) < 1e-6):
            tm, s, valid = ready[-1]
            self.last_measurement = Measurement(s, valid, tm)
        else:
            shape = self._shape(n)
            self.last_measurement = Measurement(np.full(shape, np.nan), np.zeros(shape[0], bool), None)
        return self.last_measurement.s_px, self.last_measurement.valid

    def _shape(self, n):
        if self._queue:
            return self._queue[0][1].shape
        if self.last_measurement is not None:
            return self.last_measurement.s_px.shape
        p = getattr(self.inner, "p_world", None)
        if p is not None:
            return (len(p), 2)
        pts = getattr(self.inner, "pts", None)
        return (len(pts), 2) if pts is not None else (n or 0, 2)


__all__ = ["FAULT_KINDS", "FAULT_LEVELS", "FaultInjector", "FaultSpec", "FaultStep", "FaultyFeatures",
           "Measurement", "Occluder", "OccluderPlacement", "apply_image_faults", "drift_lighting", "gain_gamma",
           "parse_fault", "parse_faults", "place_occluder"]
