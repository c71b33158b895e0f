"""Rigid transforms as 4x4 float64 matrices, quaternions in ROS/TUM order (x, y, z, w), pinhole camera.

The frame-letter rule, for the whole code base: T_A_B maps points from frame B into frame A
(p_A = T_A_B p_B), so T_A_B @ T_B_C = T_A_C and inverse(T_A_B) = T_B_A. The letters:

    C  a compartment (origin at its centre, z up, y towards the robot)
    S  the depth sensor (its optical frame: z along the view, x right, y down)
    W  the tf tree's world (map), where tf puts compartments and sensor
    V  a TSDF volume (voxel (i, j, k) spans [i v, (i + 1) v) x ... )
    M  a model frame: where a tracking model's poses live (KinectFusion: C itself; Fused: placed
       in C by its anchor, T_C_M; a TUM folder's volume: the ground truth's world)
    R  the sensor at the reference pose a tracking model was raycast from (the last frame's)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation


def transform(rotation: np.ndarray | None = None, translation=(0.0, 0.0, 0.0)) -> np.ndarray:
    T = np.eye(4)
    if rotation is not None:
        T[:3, :3] = rotation
    T[:3, 3] = translation
    return T


def from_quat(translation, quat_xyzw) -> np.ndarray:
    """T from a translation and a quaternion (x, y, z, w); the quaternion is normalised."""
    return transform(Rotation.from_quat(np.asarray(quat_xyzw, float)).as_matrix(), translation)


def to_quat(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(translation, quaternion xyzw) of a 4x4 transform, or of (N, 4, 4) stacked transforms."""
    T = np.asarray(T)
    return T[..., :3, 3].copy(), Rotation.from_matrix(T[..., :3, :3]).as_quat()


def from_euler(translation=(0.0, 0.0, 0.0), *, roll=0.0, pitch=0.0, yaw=0.0) -> np.ndarray:
    """Fixed-axis roll about x, then pitch about y, then yaw about z (ROS's RPY convention)."""
    return transform(Rotation.from_euler("xyz", [roll, pitch, yaw]).as_matrix(), translation)


def inverse(T: np.ndarray) -> np.ndarray:
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    out = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, t)
    out[..., 3, 3] = 1.0
    return out


def slerp(q0: np.ndarray, q1: np.ndarray, alpha: float) -> np.ndarray:
    """Spherical interpolation between unit quaternions (x, y, z, w), the short way round."""
    q0 = q0 / np.linalg.norm(q0)
    q1 = q1 / np.linalg.norm(q1)
    if np.dot(q0, q1) < 0:
        q1 = -q1
    omega = np.arccos(np.clip(np.dot(q0, q1), -1.0, 1.0))
    if omega < 1e-9:
        return q0
    return (np.sin((1 - alpha) * omega) * q0 + np.sin(alpha * omega) * q1) / np.sin(omega)


@dataclass(frozen=True)
class PinholeCamera:
    """Rectified pinhole intrinsics; pixel (u=column, v=row) centres sit at integer coordinates."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def rays(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-pixel (x/z, y/z) of the viewing ray: thesis eq. 2.2 without the depth factor."""
        u = np.arange(self.width, dtype=np.float64)
        v = np.arange(self.height, dtype=np.float64)
        return (u - self.cx) / self.fx, (v - self.cy) / self.fy

    def backproject(self, depth_m: np.ndarray) -> np.ndarray:
        """Thesis eq. 2.2/2.3: (H, W) depth -> (H, W, 3) points in the sensor frame; no return -> NaN."""
        x_over_z, y_over_z = self.rays()
        d = np.where(np.isfinite(depth_m) & (depth_m > 0), depth_m, np.nan).astype(np.float64)
        return np.stack([d * x_over_z[None, :], d * y_over_z[:, None], d], axis=-1)


def vertex_normals(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Unit normals of a triangle mesh's vertices: the area-weighted mean of their faces' normals
    (right-handed winding); a vertex of no face gets (0, 0, 0)."""
    v = np.asarray(vertices, np.float64)
    t = np.asarray(triangles, np.int64).reshape(-1, 3)
    face = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])
    normals = np.zeros_like(v)
    for corner in range(3):
        np.add.at(normals, t[:, corner], face)
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    return np.divide(normals, length, out=np.zeros_like(normals), where=length > 0)
