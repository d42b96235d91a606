"""The servo's answers to faults: a law that keeps going on what it knows, and a safe stop.

:class:`FaultTolerantLaw` tracks a reference ``s*(t)`` (the plan's, or the goal for IBVS)
with the weighted law of the optimal relay servo (spec section 8, Garcia-Aracil et al.
T-RO 2005), ``T_c = -λ L_W^+ W ê + L^+ ds*/dt``, where the error ``ê`` is an estimate
kept per feature rather than the raw measurement:

- between measurements the estimate is predicted from the commands sent (``ê += (L̂ T_c -
  ds*/dt) dt``, the model of spec section 5), so a lost frame leaves the plan's
  feed-forward and the predicted feedback, never a reaction to nothing;
- a measurement ``N`` periods old (latency) corrects the estimate at its own time and is
  brought to the present by the same prediction over the commands sent since (a Smith
  predictor on the known delay);
- a feature that is no longer measured keeps its predicted error while its weight falls
  to zero over ``ramp_steps`` periods, and a feature measured again ramps back in: the
  command has no jump when features leave (occlusion) or come back (re-found).

When the law cannot go on it raises :class:`SafeStopRequest` with a named status
(``features_lost``, ``diverged``); the loop then brings the camera to rest within the
acceleration limits of :class:`SafetyLimits` (:func:`decelerate`) before it ends the run.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from relaynav.errors import RelaynavError
from relaynav.geometry.interpolation import smoothstep
from relaynav.servo.controllers import ControlOutput, ServoGains, mean_distance_px
from relaynav.servo.interaction import interaction_matrix, limit_twist


class SafeStopRequest(RelaynavError):
    """The control law cannot go on: ``status`` names why (e.g. ``features_lost``)."""

    def __init__(self, status: str, message: str):
        super().__init__(message)
        self.status = status


@dataclass(frozen=True)
class SafetyLimits:
    """Limits of the fault answers.

    a_max_m_s2, alpha_max_rad_s2 : the camera's linear and angular deceleration at a safe stop.
    max_blind_s : with fewer than ``min_features`` features measured for this long, stop
        with ``features_lost``.
    min_features : features needed to correct the estimate (a camera twist has 6 dof).
    ramp_steps : control periods for a feature's weight to fall to 0 (or rise to 1).
    diverge_px : the estimated error to the reference above this, for ``diverge_s``,
        stops with ``diverged`` (the features are no longer where the plan goes).
    """

    a_max_m_s2: float = 0.5
    alpha_max_rad_s2: float = 3.0
    max_blind_s: float = 1.0
    min_features: int = 4
    ramp_steps: int = 8
    diverge_px: float = 80.0
    diverge_s: float = 1.0


def decelerate(twist_cam: np.ndarray, limits: SafetyLimits, dt_s: float) -> np.ndarray:
    """The next twist of a stop: the same direction, its linear and angular parts each
    reduced by at most ``a_max dt`` and ``alpha_max dt`` (the whole twist is scaled, so the
    camera stops along a straight line in its own frame); zero once it can stop in one period."""
    tw = np.asarray(twist_cam, dtype=float)
    nv, nw = np.linalg.norm(tw[:3]), np.linalg.norm(tw[3:])
    cut = np.inf
    if nv > 0:
        cut = min(cut, limits.a_max_m_s2 * dt_s / nv)
    if nw > 0:
        cut = min(cut, limits.alpha_max_rad_s2 * dt_s / nw)
    # (1e-9: the last step of a stop that fits a whole number of periods reaches 0 exactly)
    return tw * (1.0 - cut) if cut < 1.0 - 1e-9 else np.zeros(6)


class FaultTolerantLaw:
    """Tracks ``reference(t_s) -> (s* (n, 2), ds*/dt (n, 2) px/s, Ẑ* (n,))`` through faults (module doc).

    ``K`` the controller's intrinsics, ``period_s`` the control period, ``s_goal_px`` the
    goal features (for the goal error), ``name`` the law's name in the logs.
    """

    def __init__(self, reference, K: np.ndarray, gains: ServoGains, period_s: float, s_goal_px: np.ndarray,
                 name: str, limits: SafetyLimits = SafetyLimits()):
        self.reference = reference
        self.K = np.asarray(K, dtype=float)
        self.gains, self.period_s, self.limits = gains, float(period_s), limits
        self.s_goal_px = np.asarray(s_goal_px, dtype=float)
        self.name = name
        n = len(self.s_goal_px)
        self.e_hat = np.full((n, 2), np.nan)     # estimated s - s* now, px
        self.level = np.zeros(n)                  # weight level, 0..ramp_steps
        self._history: list[tuple[float, np.ndarray]] = []  # (t_k, predicted change of e over period k)
        self._t_seen = 0.0                        # last time >= min_features were measured
        self._t_diverging: float | None = None
        self._e_first: float | None = None
        self.blind_steps = 0

    @classmethod
    def wrap(cls, controller, period_s: float, limits: SafetyLimits = SafetyLimits()):
        """The fault-tolerant form of a planned controller (``plan``, ``duration_s``) or of
        IBVS at the goal (``s_goal_px``, ``depth_goal``); None for another law (PBVS, IBVS
        at the current points, the relay servo's weighted law, whose plan weighs its own
        features)."""
        plan = getattr(controller, "plan", None)
        if plan is not None and hasattr(controller, "duration_s") and not hasattr(controller, "update_weights"):
            dur = float(controller.duration_s)

            def reference(t_s):
                out = plan.reference(t_s, dur)
                s1 = plan.reference(t_s + period_s, dur)[0]
                # the secant over the period the twist is held (as PlannedController, spec section 5)
                return out[0], (s1 - out[0]) / period_s, out[2]

            return cls(reference, controller.K, controller.gains, period_s, controller.s_goal_px,
                       getattr(controller, "name", "planned"), limits)
        if getattr(controller, "at", None) == "goal" and hasattr(controller, "depth_goal"):
            s_goal, z_goal = controller.s_goal_px, controller.depth_goal

            def reference(t_s):
                return s_goal, np.zeros_like(s_goal), z_goal

            return cls(reference, controller.K, controller.gains, period_s, s_goal, controller.name, limits)
        return None

    def weights(self) -> np.ndarray:
        return smoothstep(self.level / self.limits.ramp_steps)

    def command(self, t_s: float, s_px: np.ndarray, valid: np.ndarray) -> ControlOutput:
        return self.command_measured(t_s, s_px, valid, t_s)

    def command_measured(self, t_s: float, s_px: np.ndarray, valid: np.ndarray,
                         t_measured_s: float | None) -> ControlOutput:
        """The command at ``t_s`` from features measured at ``t_measured_s`` (None: nothing arrived)."""
        lim = self.limits
        s_star, ds, z = (np.asarray(a, dtype=float) for a in self.reference(t_s))
        s_px = np.asarray(s_px, dtype=float)
        measured = np.zeros(len(s_star), bool)
        err_meas = np.full_like(s_star, np.nan)
        if t_measured_s is not None:
            measured = np.asarray(valid, bool) & np.all(np.isfinite(s_px), axis=1)
            s_star_m = s_star if t_measured_s >= t_s - 1e-9 else np.asarray(self.reference(t_measured_s)[0], float)
            err_meas = s_px - s_star_m
            # bring the measured error to the present through the commands sent since its frame
            since = [d for tk, d in self._history if tk >= t_measured_s - 1e-9]
            e_now = err_meas + (np.sum(since, axis=0) if since else 0.0)
            self.e_hat[measured] = e_now[measured]
            # a frame that arrived: its unmeasured features fade, its measured ones ramp in
            self.level = np.where(measured, np.minimum(self.level + 1, lim.ramp_steps), np.maximum(self.level - 1, 0))
            if measured.sum() >= lim.min_features:
                self._t_seen = t_measured_s
        else:
            self.blind_steps += 1
        if t_s - self._t_seen > lim.max_blind_s + 1e-9:
            raise SafeStopRequest("features_lost", f"fewer than {lim.min_features} features measured for "
                                  f"{t_s - self._t_seen:.2f} s (since t = {self._t_seen:.2f} s)")
        ok_ref = np.all(np.isfinite(s_star), axis=1) & (z > 0)
        L_all = interaction_matrix(s_star[ok_ref], z[ok_ref], self.K)
        ff = np.linalg.lstsq(L_all, ds[ok_ref].ravel(), rcond=1e-10)[0]
        w = self.weights()
        use = ok_ref & (w > 0) & np.all(np.isfinite(self.e_hat), axis=1)
        fb = np.zeros(6)
        if use.sum() >= lim.min_features:
            W = np.repeat(w[use], 2)
            L = W[:, None] * interaction_matrix(s_star[use], z[use], self.K)
            fb = -self.gains.gain * np.linalg.lstsq(L, W * self.e_hat[use].ravel(), rcond=1e-10)[0]
        else:
            # every weight has fallen to 0 (nothing measured for ramp_steps periods): the
            # feedback goes on from the predicted errors alone, so the command does not
            # jump to the feed-forward; the blind timer above ends this
            pred = ok_ref & np.all(np.isfinite(self.e_hat), axis=1)
            if pred.sum() >= lim.min_features:
                L = interaction_matrix(s_star[pred], z[pred], self.K)
                fb = -self.gains.gain * np.linalg.lstsq(L, self.e_hat[pred].ravel(), rcond=1e-10)[0]
        twist, sat = limit_twist(fb + ff, self.gains.v_max, self.gains.w_max)
        # the divergence check on the estimate: a reference the features no longer follow
        e_mean = mean_distance_px(self.e_hat, np.zeros_like(self.e_hat), use) if use.any() else np.nan
        if np.isfinite(e_mean) and self._e_first is None:
            self._e_first = e_mean
        # IBVS starts far from its reference (the goal): diverging is growing past 1.5x the start
        bound = max(lim.diverge_px, 1.5 * (self._e_first or 0.0))
        if np.isfinite(e_mean) and e_mean > bound:
            self._t_diverging = t_s if self._t_diverging is None else self._t_diverging
            if t_s - self._t_diverging >= lim.diverge_s:
                raise SafeStopRequest("diverged", f"features {e_mean:.0f} px from their reference for "
                                      f"{t_s - self._t_diverging:.2f} s (> {bound:.0f} px)")
        else:
            self._t_diverging = None
        # predict the error over the period this twist is held: e += (L̂ T_c - ds*/dt) dt
        L_full = np.full((2 * len(s_star), 6), np.nan)
        L_full[np.repeat(ok_ref, 2)] = L_all
        delta = ((L_full @ twist) - ds.ravel()).reshape(-1, 2) * self.period_s
        delta = np.where(np.isfinite(delta), delta, 0.0)
        self._history.append((t_s, delta))
        keep = t_s - 2 * lim.max_blind_s - 1.0
        self._history = [h for h in self._history if h[0] >= keep]
        self.e_hat = self.e_hat + delta
        v_m = measured if measured.any() else np.zeros(len(s_star), bool)
        track = float(np.mean(np.linalg.norm(err_meas[v_m], axis=1))) if v_m.any() else float("nan")
        goal = mean_distance_px(s_px, self.s_goal_px, v_m) if v_m.any() else float("nan")
        return ControlOutput(twist, s_star, track, goal, sat)


__all__ = ["FaultTolerantLaw", "SafeStopRequest", "SafetyLimits", "decelerate"]
