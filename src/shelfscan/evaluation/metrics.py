"""Trajectory and projection scores (thesis §3.4) plus the true-trajectory ATE."""

from __future__ import annotations

import numpy as np

from shelfscan.io.tum import associate

MISMATCH_THRESHOLD_M = 0.10  # thesis §3.4: pixels differing by more than ten centimetres diverge
MAP_GROSS_M = 0.01  # a cell further than this from the true distance shows another surface (the detector's depth step)


def rmse(differences: np.ndarray) -> float:
    if len(differences) == 0:
        return float("nan")
    return float(np.sqrt(np.mean(np.sum(np.asarray(differences) ** 2, axis=1))))


def ate_true(est_stamps_ns, est_poses, ref_stamps_ns, ref_poses) -> float:
    """RMSE of position differences against the true trajectory, no alignment (evo_ape's default)."""
    i, j = associate(est_stamps_ns, ref_stamps_ns)
    return rmse(est_poses[i, :3, 3] - ref_poses[j, :3, 3])


def ate_thesis(est_stamps_ns, est_poses, start_stamp_ns: int, start_position, end_stamp_ns: int, end_position) -> float:
    """Thesis §3.4: ground truth is the straight line between the localisation's start and end
    estimates, linear in time; RMSE of the position differences, no alignment."""
    stamps = np.asarray(est_stamps_ns, np.int64)
    alpha = ((stamps - start_stamp_ns) / (end_stamp_ns - start_stamp_ns))[:, None]
    line = (1 - alpha) * np.asarray(start_position, float) + alpha * np.asarray(end_position, float)
    return rmse(np.asarray(est_poses)[:, :3, 3] - line)


def travel_length(poses: np.ndarray) -> float:
    """Straight distance from the first to the last position: compression shows up here directly."""
    if len(poses) < 2:
        return 0.0
    return float(np.linalg.norm(poses[-1, :3, 3] - poses[0, :3, 3]))


def true_travel(est_stamps_ns, ref_stamps_ns, ref_poses) -> float:
    """The true distance between the first and the last estimated frame (a downsampled run ends up
    to N-1 images before the recording's last one, and would read as compressed against the whole
    recording's length); nan when no estimate matches the truth's stamps."""
    i, j = associate(est_stamps_ns, ref_stamps_ns)
    if len(j) == 0:
        return float("nan")
    return float(np.linalg.norm(ref_poses[j[-1], :3, 3] - ref_poses[j[0], :3, 3]))


def mismatch_ratio(
    D: np.ndarray, D_ref: np.ndarray, *, threshold_m: float = MISMATCH_THRESHOLD_M, exclude: np.ndarray | None = None
) -> float:
    """Share of cells whose values differ by more than threshold (thesis §3.4)."""
    if D.shape != D_ref.shape:
        raise ValueError(f"projection shapes differ: {D.shape} vs {D_ref.shape}")
    keep = np.ones(D.shape, bool) if exclude is None else ~exclude
    return float(np.mean(np.abs(D[keep] - D_ref[keep]) > threshold_m))


def map_error_mm(
    D: np.ndarray, D_ref: np.ndarray, exclude: np.ndarray | None = None, gross_m: float = MAP_GROSS_M
) -> dict:
    """Where the map puts the surfaces, against a reference map, over the cells not excluded (the
    edges, where the true answer flips between neighbouring cells): RMS and 95th percentile (mm) of
    |D - D_ref| over the cells within gross_m of the reference (the same surface), and the share of
    cells beyond it (another surface: a wrong or missing one, which no sub-voxel accuracy mends)."""
    keep = np.ones(D.shape, bool) if exclude is None else ~exclude
    error = np.abs(D[keep].astype(np.float64) - D_ref[keep].astype(np.float64))
    same = error[error <= gross_m] * 1e3
    if not len(same):  # no cell to score (NaN), or none of them on the right surface
        gross = 1.0 if len(error) else float("nan")
        return {"map_error_rms_mm": float("nan"), "map_error_p95_mm": float("nan"), "map_error_gross": gross}
    return {
        "map_error_rms_mm": float(np.sqrt(np.mean(same**2))),
        "map_error_p95_mm": float(np.percentile(same, 95)),
        "map_error_gross": float(np.mean(error > gross_m)),
    }


def within_ratio(D: np.ndarray, D_ref: np.ndarray, tolerance_m: float, exclude: np.ndarray | None = None) -> float:
    keep = np.ones(D.shape, bool) if exclude is None else ~exclude
    return float(np.mean(np.abs(D[keep] - D_ref[keep]) <= tolerance_m + 1e-6))
