"""Rotations between matrix and rotation vector for the tracker's per-iteration steps, as numba
kernels: scipy's Rotation (the same methods: Markley's quaternion from a matrix, its rotation-vector
series near zero) costs tens of microseconds a call, and ICP makes several a frame. Equal to scipy's
to rounding (tests/test_tracking.py)."""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from scipy.spatial.transform import Rotation

from shelfscan._numba import NJIT_OPTIONS

SMALL_ANGLE_RAD = 1e-3  # below it, the series of angle / sin(angle / 2) and its inverse (as scipy)


@njit(**NJIT_OPTIONS)
def _quaternion(R):
    """(x, y, z, w) of a rotation matrix, w >= 0 (Markley 2008, as scipy's from_matrix)."""
    trace = R[0, 0] + R[1, 1] + R[2, 2]
    q = np.empty(4)
    choice, best = 0, R[0, 0]  # the first largest of (R00, R11, R22, trace), as numpy's argmax
    for i in range(1, 3):
        if R[i, i] > best:
            choice, best = i, R[i, i]
    if trace > best:
        choice = 3
    if choice == 3:
        q[0] = R[2, 1] - R[1, 2]
        q[1] = R[0, 2] - R[2, 0]
        q[2] = R[1, 0] - R[0, 1]
        q[3] = 1.0 + trace
    else:
        i = choice
        j = (i + 1) % 3
        k = (j + 1) % 3
        q[i] = 1.0 - trace + 2.0 * R[i, i]
        q[j] = R[j, i] + R[i, j]
        q[k] = R[k, i] + R[i, k]
        q[3] = R[k, j] - R[j, k]
    norm = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    sign = -1.0 if q[3] < 0.0 else 1.0
    for a in range(4):
        q[a] = sign * q[a] / norm
    return q


@njit(**NJIT_OPTIONS)
def _rotvec(R):
    q = _quaternion(R)
    v = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2])
    angle = 2.0 * math.atan2(v, q[3])
    if angle <= SMALL_ANGLE_RAD:
        angle2 = angle * angle
        scale = 2.0 + angle2 / 12.0 + 7.0 * angle2 * angle2 / 2880.0
    else:
        scale = angle / math.sin(angle / 2.0)
    out = np.empty(3)
    for a in range(3):
        out[a] = scale * q[a]
    return out


@njit(**NJIT_OPTIONS)
def _matrix(w):
    angle = math.sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2])
    if angle <= SMALL_ANGLE_RAD:
        angle2 = angle * angle
        scale = 0.5 - angle2 / 48.0 + angle2 * angle2 / 3840.0
    else:
        scale = math.sin(angle / 2.0) / angle
    x, y, z, r = scale * w[0], scale * w[1], scale * w[2], math.cos(angle / 2.0)
    R = np.empty((3, 3))
    R[0, 0] = x * x - y * y - z * z + r * r
    R[1, 0] = 2.0 * (x * y + z * r)
    R[2, 0] = 2.0 * (x * z - y * r)
    R[0, 1] = 2.0 * (x * y - z * r)
    R[1, 1] = -x * x + y * y - z * z + r * r
    R[2, 1] = 2.0 * (y * z + x * r)
    R[0, 2] = 2.0 * (x * z + y * r)
    R[1, 2] = 2.0 * (y * z - x * r)
    R[2, 2] = -x * x - y * y + z * z + r * r
    return R


@njit(**NJIT_OPTIONS)
def _orthogonal(R):
    """Whether scipy's from_matrix takes R as it is: R R^T within 1e-12 of the identity (numpy's
    isclose, rtol 1e-5) and det R > 0; it orthogonalises any other matrix first."""
    for i in range(3):
        for j in range(3):
            g = R[i, 0] * R[j, 0] + R[i, 1] * R[j, 1] + R[i, 2] * R[j, 2]
            e = 1.0 if i == j else 0.0
            if not abs(g - e) <= 1e-12 + 1e-5 * e:
                return False
    return np.linalg.det(R) > 0.0


def _valid(R: np.ndarray) -> np.ndarray | None:
    R = np.ascontiguousarray(R, dtype=np.float64)
    return R if _orthogonal(R) else None


def rotvec_from_matrix(R: np.ndarray) -> np.ndarray:
    """The rotation vector (axis x angle, rad) of a 3x3 rotation matrix (scipy's, for a matrix
    scipy would orthogonalise first)."""
    valid = _valid(R)
    return Rotation.from_matrix(R).as_rotvec() if valid is None else _rotvec(valid)


def matrix_from_rotvec(w: np.ndarray) -> np.ndarray:
    """The 3x3 rotation matrix of a rotation vector (axis x angle, rad)."""
    return _matrix(np.ascontiguousarray(w, dtype=np.float64))


def angle_of(R: np.ndarray) -> float:
    """The rotation angle of a 3x3 rotation matrix, rad (scipy's magnitude())."""
    valid = _valid(R)
    if valid is None:
        return float(Rotation.from_matrix(R).magnitude())
    q = _quaternion(valid)
    return 2.0 * math.atan2(math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2]), q[3])
