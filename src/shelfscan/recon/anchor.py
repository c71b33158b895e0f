"""Where a tracker's model frame M sits in the compartment frame C (the Fused approach's anchor).

M is where the first frame's tf pose put it, so it carries that one localisation error. TfAnchor
re-anchors it from every integrated frame's tf pose (their mean offset, but the first frame's along
an axis where tf drifts), so the first frame's error is averaged out rather than inherited; then
the compartment's own faces (pillars, back panel, floor, ceiling) seen in the model fix its
position absolutely, where tf's average over a scan cannot (structure_offset).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from shelfscan import geometry
from shelfscan.compartment import Compartment


class TfAnchor:
    """Running sums over the integrated frames' (tf, tracked) pose pairs: a node running for hours
    holds a few dozen numbers."""

    def __init__(self) -> None:
        # quaternion outer products, tf and tracked positions, and those times t (s since the first
        # frame); the first stamp
        self._quat_outer = np.zeros((4, 4))
        self._sums = {key: np.zeros(3) for key in ("hint", "tracked", "t_hint", "t_tracked")}
        self._t = np.zeros(2)  # sum of t, of t^2
        self.frames = 0
        self._first_ns: int | None = None
        self._last_s = 0.0
        # per translation axis: the summed share of it that lay in the depth's degenerate directions
        self._degenerate_sum = np.zeros(3)
        self._tracked_lo, self._tracked_hi = np.full(3, np.inf), np.full(3, -np.inf)
        self._tracked_with_prior = 0

    @property
    def travel_axis(self) -> int | None:
        """The model axis along which the tracked sensor travelled farthest (None before a frame)."""
        extent = self._tracked_hi - self._tracked_lo
        return int(np.argmax(extent)) if np.isfinite(extent).all() else None

    @property
    def degenerate_share(self) -> np.ndarray:
        """Per translation axis (x, y, z): the mean over the frames tracked with a prior of how much
        of that axis lay in directions the depth could not constrain (1 = always taken from tf)."""
        return self._degenerate_sum / max(self._tracked_with_prior, 1)

    def add_degenerate(self, degenerate_xyz: np.ndarray) -> None:
        """A frame tracked with a prior: how much of each translation axis came from the prior."""
        self._degenerate_sum += degenerate_xyz
        self._tracked_with_prior += 1

    def add(self, stamp_ns: int, T_C_S_tf: np.ndarray, T_M_S: np.ndarray) -> None:
        """One integrated frame: its tf pose in the compartment and its tracked pose in M."""
        if self._first_ns is None:
            self._first_ns = stamp_ns
        t = (stamp_ns - self._first_ns) * 1e-9
        q = Rotation.from_matrix(T_C_S_tf[:3, :3] @ T_M_S[:3, :3].T).as_quat()
        self._quat_outer += np.outer(q, q)  # sign-free: q and -q give the same outer product
        sums = self._sums
        sums["hint"] += T_C_S_tf[:3, 3]
        sums["tracked"] += T_M_S[:3, 3]
        self._tracked_lo = np.minimum(self._tracked_lo, T_M_S[:3, 3])
        self._tracked_hi = np.maximum(self._tracked_hi, T_M_S[:3, 3])
        sums["t_hint"] += t * T_C_S_tf[:3, 3]
        sums["t_tracked"] += t * T_M_S[:3, 3]
        self._t += (t, t * t)
        self.frames += 1
        self._last_s = t

    def T_C_M(self, max_trend_m: float) -> np.ndarray:
        """The anchor that fits all frames: the mean of R_tf R_M^T (the chordal mean: the principal
        eigenvector of the summed quaternion outer products), then, per axis, the mean of the
        residuals r = t_tf - R t_M. Unless tf drifts: where r trends by more than max_trend_m over
        the scan (a localisation that fixes itself every second or so does not; one that has lost
        itself does, Fig. 4.7), that axis keeps the trend line's value at the first frame, as
        KinectFusion keeps its first pose. Identity before the second frame."""
        n = self.frames
        if n < 2:
            return np.eye(4)
        _, vectors = np.linalg.eigh(self._quat_outer)
        R = Rotation.from_quat(vectors[:, -1]).as_matrix()
        sums = self._sums
        sum_r = sums["hint"] - R @ sums["tracked"]
        sum_tr = sums["t_hint"] - R @ sums["t_tracked"]
        sum_t, sum_tt = self._t
        spread = n * sum_tt - sum_t**2
        slope = (n * sum_tr - sum_t * sum_r) / spread if spread > 0 else np.zeros(3)
        mean_r, mean_t = sum_r / n, sum_t / n
        drifting = np.abs(slope * self._last_s) > max_trend_m
        t = np.where(drifting, mean_r - slope * mean_t, mean_r)
        return geometry.transform(R, t)


def compartment_faces(compartment: Compartment) -> list[tuple[int, float, int]]:
    """The faces bounding a compartment, as (axis, coordinate, sign of the normal facing into it)."""
    w, d, h = compartment.half_extents_m
    return [(0, -w, +1), (0, w, -1), (1, -d, +1), (2, -h, +1), (2, h, -1)]  # the front (+y) is open


def structure_offset(
    points_C: np.ndarray,
    normals_C: np.ndarray,
    compartment: Compartment,
    window_m: float,
    min_points: int,
    min_cos: float = 0.9,
    travel_axis: int | None = None,
) -> tuple[np.ndarray, list[int]]:
    """Translation that puts the model's compartment faces onto the compartment's, per axis: the
    votes (face coordinate - point coordinate) of the surface points within window_m of a face of
    that axis whose normal is within acos(min_cos) of the face's. Along the travel axis the faces at
    either end are seen by different stretches of the scan, and the offset that fits the whole scan
    lies between theirs: there each face with at least min_points votes gives its median and the
    axis their mean. Across it every frame sees both faces (the floor far better than the ceiling
    just above the camera): the median of all the axis's votes, if at least min_points. An axis
    without enough votes gets 0. Returns (offset, votes per axis)."""
    offset, counts = np.zeros(3), []
    for axis in range(3):
        per_face = []
        for a, coord, sign in compartment_faces(compartment):
            if a == axis:
                sel = (np.abs(points_C[:, axis] - coord) < window_m) & (normals_C[:, axis] * sign > min_cos)
                per_face.append(coord - points_C[sel, axis])
        votes = np.concatenate(per_face) if per_face else np.zeros(0)
        counts.append(int(len(votes)))
        if axis == travel_axis:
            medians = [float(np.median(v)) for v in per_face if len(v) >= min_points]
            if medians:
                offset[axis] = float(np.mean(medians))
        elif len(votes) >= min_points:
            offset[axis] = float(np.median(votes))
    return offset, counts
