"""The potentials of the constrained planner (spec section 6, paper section 8): prediction and forces.

:class:`PotentialField` predicts the image of every point from a camera pose ``Υ`` and
gives the border and joint-limit repulsions of :mod:`relaynav.planning.potential_field`.
"""

from __future__ import annotations

import numpy as np

from relaynav.geometry.camera import make_pose, to_homogeneous
from relaynav.geometry.rotations import matrix_from_rotvec
from relaynav.geometry.se3 import skew


# ---------------------------------------------------------------------- SO(3) helpers


def so3_jacobians(phi: np.ndarray):
    """Right and left Jacobians of SO(3) at the rotation vector ``phi`` (3,).

    ``exp(φ + δ) ≈ exp(φ) exp(J_r δ) ≈ exp(J_l δ) exp(φ)``.
    """
    th = float(np.linalg.norm(phi))
    S = skew(phi)
    if th < 1e-6:
        a, b = 0.5, 1.0 / 6.0
    else:
        a = (1.0 - np.cos(th)) / th ** 2
        b = (th - np.sin(th)) / th ** 3
    S2 = S @ S
    return np.eye(3) - a * S + b * S2, np.eye(3) + a * S + b * S2


def barrier(delta: np.ndarray, rho: float):
    """``V = ½ (ρ/δ - 1)^2`` for ``0 < δ < ρ``, 0 for ``δ >= ρ``; and ``dV/dδ``.

    Non-positive ``δ`` gives ``inf`` (the caller treats it as a violation).
    """
    delta = np.asarray(delta, dtype=float)
    V = np.zeros_like(delta)
    dV = np.zeros_like(delta)
    near = (delta > 0) & (delta < rho)
    r = rho / delta[near]
    V[near] = 0.5 * (r - 1.0) ** 2
    dV[near] = -(r - 1.0) * r / delta[near]
    V[delta <= 0] = np.inf
    return V, dV


# ---------------------------------------------------------------------- the field


class PotentialField:
    """The potentials of spec §6 for one task: prediction, barrier forces, kinematics."""

    def __init__(self, K, x_goal, zeta_goal, R0, resid_h, width, height, rho_px, d_goal,
                 kinematics, T_world_goal, rho_q, y0_norm, rho_sigma=None):
        self.K = K
        self.Kinv = np.linalg.inv(K)
        self.P = zeta_goal[:, None] * (to_homogeneous(x_goal) @ self.Kinv.T)  # ζ^f K̂^-1 x^f
        self.Pres = resid_h @ self.Kinv.T @ R0  # rows: R0^T K̂^-1 r_i
        self.W, self.H = float(width), float(height)
        self.rho_px = rho_px
        self.d_goal = d_goal
        self.kin = kinematics
        self.T_world_goal = T_world_goal
        self.rho_q = rho_q
        self.rho_sigma = rho_sigma
        self.y0_norm = y0_norm
        if kinematics is not None:
            lim = kinematics.joint_limits
            self.lo, self.hi = lim[:, 0], lim[:, 1]

    # -- image prediction
    def weight(self, Y):
        return 0.0 if self.y0_norm <= 0 else min(1.0, float(np.linalg.norm(Y)) / self.y0_norm)

    def camera_frame_points(self, Y):
        """(n, 3) scaled points in the camera at ``Υ``: ``R_gc^T (P + w P_res - c̄)``; and R_gc."""
        R_gc = matrix_from_rotvec(Y[3:])
        P = self.P + self.weight(Y) * self.Pres
        return (P - Y[:3]) @ R_gc, R_gc

    def project(self, p):
        """(n, 2) pixels and (n,) scaled depths ``h_3`` of camera-frame points ``p`` (n, 3)."""
        h = p @ self.K.T
        with np.errstate(divide="ignore", invalid="ignore"):
            x = h[:, :2] / h[:, 2:3]
        return x, h[:, 2]

    def predict(self, Y):
        """(n, 2) predicted pixels and (n,) scaled depths ``h_3`` at ``Υ``."""
        return self.project(self.camera_frame_points(Y)[0])

    def border_distances(self, x, z):
        """(n, 4) distances to the borders [-0.5, W-0.5] x [-0.5, H-0.5]; -inf behind."""
        u, v = x[:, 0], x[:, 1]
        d = np.column_stack([u + 0.5, self.W - 0.5 - u, v + 0.5, self.H - 0.5 - v])
        d[~(z > 1e-9)] = -np.inf
        return d

    def pixel_jacobian(self, Y, p=None):
        """(n, 2, 6) ``dx_i / dΥ`` (px per unit of ``c̄`` and of ``θu``; ``w`` held fixed)."""
        if p is None:
            p, R_gc = self.camera_frame_points(Y)
        else:
            R_gc = matrix_from_rotvec(Y[3:])
        x, h3 = self.project(p)
        # dx/dp = (K[:2] - x e3^T) / h3
        dxdp = (self.K[None, :2, :] - x[:, :, None] * np.array([0.0, 0.0, 1.0])[None, None, :]) / h3[:, None, None]
        Jr, _ = so3_jacobians(Y[3:])
        dpdc = -R_gc.T
        Px = np.zeros((len(p), 3, 3))  # [p]x
        Px[:, 0, 1], Px[:, 0, 2] = -p[:, 2], p[:, 1]
        Px[:, 1, 0], Px[:, 1, 2] = p[:, 2], -p[:, 0]
        Px[:, 2, 0], Px[:, 2, 1] = -p[:, 1], p[:, 0]
        dpdphi = Px @ Jr
        return np.concatenate([dxdp @ dpdc, dxdp @ dpdphi], axis=2)

    def visibility(self, Y):
        """(V_s, ∇V_s (6,), min border margin px, n points inside the influence zone)."""
        p, _ = self.camera_frame_points(Y)
        d = self.border_distances(*self.project(p))
        margin = float(np.min(d))
        if margin <= 0:
            return np.inf, np.zeros(6), margin, int(np.sum(np.min(d, axis=1) < self.rho_px))
        V, dV = barrier(d, self.rho_px)
        near = np.any(dV != 0, axis=1)
        if not np.any(near):
            return 0.0, np.zeros(6), margin, 0
        sides = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
        dVdx = dV[near] @ sides  # (k, 2)
        Jx = self.pixel_jacobian(Y, p[near])
        grad = np.einsum("ka,kab->b", dVdx, Jx)
        return float(V.sum()), grad, margin, int(near.sum())

    # -- kinematics
    def T_world_cam(self, Y):
        return self.T_world_goal @ make_pose(matrix_from_rotvec(Y[3:]), self.d_goal * Y[:3])

    def ik(self, Y, q_seed):
        return self.kin.ik(self.T_world_cam(Y), q_seed, iterations=30)

    def joints(self, Y, q):
        """(V_q, ∇_Υ V_q (6,), margin, worst joint index) at the joints ``q`` reaching ``Υ``."""
        qn = 2 * (q - self.lo) / (self.hi - self.lo) - 1
        delta = 1.0 - np.abs(qn)
        margin = float(np.min(delta))
        worst = int(np.argmin(delta))
        if margin <= 0:
            return np.inf, np.zeros(6), margin, worst
        V, dV = barrier(delta / self.rho_q, 1.0)
        if not np.any(dV != 0):
            return 0.0, np.zeros(6), margin, worst
        # dδ/dq_j = -sign(qn_j) 2 / (hi - lo); the chain rule through δ/ρ_q
        grad_q = dV / self.rho_q * (-np.sign(qn)) * 2.0 / (self.hi - self.lo)
        return float(V.sum()), self.dq_dY(Y, q).T @ grad_q, margin, worst

    def dq_dY(self, Y, q, J=None):
        """(6, 6) ``dq/dΥ = J^-1 M`` of the configuration reaching ``Υ`` (``M``: the world
        twist of the camera per unit of ``Υ``; ``J`` the camera Jacobian at ``q``)."""
        J = self.kin.jacobian(q) if J is None else J
        _, Jl = so3_jacobians(Y[3:])
        R_wg = self.T_world_goal[:3, :3]
        M = np.zeros((6, 6))
        M[:3, :3] = self.d_goal * R_wg
        M[3:, 3:] = R_wg @ Jl
        return np.linalg.lstsq(J, M, rcond=1e-8)[0]

    def singular_value(self, q):
        """``(σ_min, dσ_min/dq (6,), J)``: the smallest singular value of the camera Jacobian
        ``J`` (6, 6) at ``q`` and its gradient ``u^T (∂J/∂q_j) v`` (``u``, ``v`` its singular
        vectors; ``∂J/∂q_j`` by central differences of ``J``)."""
        J = self.kin.jacobian(q)
        U, S, Vt = np.linalg.svd(J)
        u, v = U[:, -1], Vt[-1]
        grad = np.zeros(len(q))
        h = 1e-6
        for j in range(len(q)):
            e = np.zeros(len(q))
            e[j] = h
            dJ = (self.kin.jacobian(q + e) - self.kin.jacobian(q - e)) / (2 * h)
            grad[j] = u @ dJ @ v
        return float(S[-1]), grad, J

    def reach(self, Y, q):
        """(V_σ, ∇_Υ V_σ (6,), σ_min) at the joints ``q`` reaching ``Υ``.

        The arm's workspace ends where its camera Jacobian is singular (the arm stretched
        out, or a wrist singularity): there no joint is at a limit, yet the poses just
        beyond are unreachable, so the joint barrier alone lets the descent walk onto that
        boundary (a visibility repulsion asks for a backward motion that the arm's reach
        cannot give, paper §8.1). ``V_σ = ½ (ρ_σ/σ_min - 1)^2`` for ``σ_min < ρ_σ``, a
        joint-space potential like the joint-limit barrier (spec §6, ``F_q``), unbounded
        at the singular configurations; mapped to ``Υ`` as that one.
        """
        if self.rho_sigma is None:
            return 0.0, np.zeros(6), np.inf
        sigma, grad_sigma, J = self.singular_value(q)
        V, dV = barrier(np.array([sigma]), self.rho_sigma)
        if sigma <= 0:
            return np.inf, np.zeros(6), sigma
        if dV[0] == 0:
            return 0.0, np.zeros(6), sigma
        return float(V[0]), self.dq_dY(Y, q, J).T @ (dV[0] * grad_sigma), sigma


# ---------------------------------------------------------------------- the plan


__all__ = ["PotentialField", "barrier", "so3_jacobians"]
