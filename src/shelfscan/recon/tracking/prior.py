"""Tracking with a motion prior (the Fused approach's solver): frame-to-model point-to-plane ICP
solved as a MAP problem with the tf increment as a prior, in camera-centred coordinates
u = (rotation, camera-centre displacement) so rotations and translations are comparable. Every
iteration the depth's information matrix is eigen-decomposed; along eigen-directions where it is
weaker than the prior's (the motion along an empty shelf), the step takes the prior's value
instead (solution remapping, Zhang, Kaess & Singh, ICRA 2016). Residuals are Huber-weighted
against flying pixels and missing returns. Frames as in tracking.icp (M model, S sensor).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from shelfscan import geometry
from shelfscan._numba import NJIT_OPTIONS
from shelfscan.recon.tracking import so3
from shelfscan.recon.tracking.icp import ModelView, check_step, track

FACING_COS = 0.85  # a surface faces along an axis when its normal is within ~32 deg of it


def _skew(c: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -c[2], c[1]], [c[2], 0.0, -c[0]], [-c[1], c[0], 0.0]])


def prior_information(distance_m: float, dt_s: float, params) -> np.ndarray:
    """Information (inverse covariance, u coordinates) of a tf increment over distance_m and dt_s."""
    p = params
    sigma_t = max(p.odom_sigma_floor_m, p.odom_sigma_per_m * distance_m + p.odom_sigma_m_per_s * dt_s)
    sigma_r = math.radians(
        max(p.odom_sigma_floor_deg, p.odom_sigma_deg_per_m * distance_m + p.odom_sigma_deg_per_s * dt_s)
    )
    return np.diag([sigma_r**-2] * 3 + [sigma_t**-2] * 3)


def with_plane_motion(T_prior: np.ndarray, info_prior: np.ndarray, dt_s: float, T_M_S_before: np.ndarray, params):
    """The tf prior fused with this robot's motion model: the sensor moves in the shelf's vertical
    plane, so since the previous frame (T_M_S_before) it has neither turned nor moved across the
    shelf (model y), but for the tower sway (`plane_sigma_deg_per_s`, `plane_sigma_m_per_s`). Both
    priors are Gaussian in the u coordinates around T_prior; returns their product's mean and
    information."""
    p = params
    sigma_r = math.radians(max(p.odom_sigma_floor_deg, p.plane_sigma_deg_per_s * dt_s))
    sigma_y = max(p.odom_sigma_floor_m, p.plane_sigma_m_per_s * dt_s)
    info_plane = np.diag([sigma_r**-2] * 3 + [0.0, sigma_y**-2, 0.0])
    T_prev = T_M_S_before
    plane_offset = np.concatenate(
        [so3.rotvec_from_matrix(T_prev[:3, :3] @ T_prior[:3, :3].T), [0.0, T_prev[1, 3] - T_prior[1, 3], 0.0]]
    )
    info = info_prior + info_plane
    mean = np.linalg.solve(info, info_plane @ plane_offset)  # the tf prior's offset is 0
    T = geometry.transform(so3.matrix_from_rotvec(mean[:3]) @ T_prior[:3, :3], T_prior[:3, 3] + mean[3:])
    return T, info


@njit(**NJIT_OPTIONS)
def _facing_counts(normals, cos_limit):
    """(pixels with a normal, per axis those whose normal's |component| > cos_limit)."""
    seen = 0
    counts = np.zeros(3, np.int64)
    for v in range(normals.shape[0]):
        for u in range(normals.shape[1]):
            if math.isnan(normals[v, u, 0]):
                continue
            seen += 1
            for a in range(3):
                if abs(normals[v, u, a]) > cos_limit:
                    counts[a] += 1
    return seen, counts


def facing_shares(model: ModelView) -> np.ndarray:
    """Per model axis: the share of the model's surface in view (its finest level) whose normal lies
    within acos(FACING_COS) of that axis; 0 where nothing is in view."""
    seen, counts = _facing_counts(model.levels[0][2], np.float32(FACING_COS))
    if not seen:
        return np.zeros(3)
    return counts / seen


class PriorSolver:
    """The MAP update with solution remapping against T_prior and its information; `last` keeps the
    last iteration's eigenvalues, constrained directions and remapping projection."""

    def __init__(self, T_prior: np.ndarray, info_prior: np.ndarray, unseen_axes: list, params) -> None:
        self.T_prior, self.info_prior, self.unseen_axes, self.params = T_prior, info_prior, unseen_axes, params
        self.last = {"eig": np.zeros(6), "constrained": np.ones(6, bool), "remapped": np.zeros((6, 6))}

    def __call__(self, A, b, inliers, level, T):
        p, T_prior, info_prior = self.params, self.T_prior, self.info_prior
        # xi = (omega, tau) -> u = (omega, d), d = tau + omega x c: the camera centre's motion
        c = T[:3, 3]
        M_inv = np.eye(6)
        M_inv[3:, :3] = _skew(c)
        scale = p.icp_effective_points / (max(inliers, 1) * p.icp_sigma_m**2)
        A_u = M_inv.T @ A @ M_inv * scale
        b_u = M_inv.T @ b * scale
        # where the estimate stands relative to the prior, in u
        offset = np.concatenate([so3.rotvec_from_matrix(T[:3, :3] @ T_prior[:3, :3].T), c - T_prior[:3, 3]])
        to_prior = -offset
        H, g = A_u, b_u
        if p.use_prior:
            H, g = A_u + info_prior, b_u + info_prior @ to_prior
        eig, vectors = np.linalg.eigh(A_u)
        prior_along = np.einsum("ij,ik,kj->j", vectors, info_prior, vectors)
        constrained = eig >= p.degeneracy_factor * prior_along
        # the projection onto the directions that take the prior's value
        weak = np.column_stack([vectors[:, ~constrained], *self.unseen_axes])
        remapped = np.zeros((6, 6))
        if weak.shape[1]:
            basis, singular, _ = np.linalg.svd(weak, full_matrices=False)
            basis = basis[:, singular > 1e-9]
            remapped = basis @ basis.T
        self.last.update(eig=eig, constrained=constrained, remapped=remapped)
        if not p.use_prior and inliers < 6:
            return None
        step = np.linalg.lstsq(H, g, rcond=None)[0]
        if p.degeneracy_handling:
            step = step - remapped @ step + remapped @ to_prior
        return M_inv @ step


def track_with_prior(
    levels, model: ModelView, T_prior: np.ndarray, info_prior: np.ndarray, params
) -> tuple[np.ndarray, dict, np.ndarray]:
    """One frame tracked from the prior; returns (T_M_S, stats, per translation axis the share of it
    the remapping took from the prior)."""
    p = params
    # Translation axes no surface in view faces: the Hessian cannot tell them (noisy normals of the
    # surfaces parallel to them give it spurious information, and ICP slid along an empty shelf),
    # so the step along them is the prior's whatever the eigenvalues say.
    facing = facing_shares(model)
    unseen_axes = [np.eye(6)[:, 3 + a] for a in range(3) if facing[a] < p.facing_min_fraction]
    solver = PriorSolver(T_prior, info_prior, unseen_axes, p)
    T, stats = track(levels, model, T_prior.copy(), solver, p)
    eig, constrained = solver.last["eig"], solver.last["constrained"]
    degenerate_xyz = np.diag(solver.last["remapped"])[3:] if p.degeneracy_handling else np.zeros(3)
    # with a prior, a blinded sensor is no failure: the odometry carries the frame
    turned = check_step(levels, stats, T_prior, T, p, need_inliers=not p.use_prior, what="depth moved the prior")
    stats.update(
        {
            "eigenvalues": [float(e) for e in eig],
            "constrained": [int(x) for x in constrained],
            "facing_xyz": [round(float(x), 4) for x in facing],
            "prior_correction_mm": 1e3 * float(np.linalg.norm(T[:3, 3] - T_prior[:3, 3])),
            "prior_correction_deg": turned,
            "degenerate_xyz": [round(float(x), 4) for x in degenerate_xyz],
        }
    )
    return T, stats, degenerate_xyz
