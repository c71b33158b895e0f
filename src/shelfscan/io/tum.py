"""TUM trajectory files: `stamp tx ty tz qx qy qz qw`, stamps in seconds (kept exact in ns)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from shelfscan import geometry
from shelfscan.errors import InputError


def format_stamp(stamp_ns: int) -> str:
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    return f"{sec}.{nsec:09d}"


def parse_stamp(text: str) -> int:
    """Seconds as text -> integer ns without a float round trip."""
    sign = -1 if text.startswith("-") else 1
    whole, _, frac = text.lstrip("+-").partition(".")
    if "e" in text.lower():
        return int(round(float(text) * 1e9))
    return sign * (int(whole or 0) * 1_000_000_000 + int((frac + "000000000")[:9] or 0))


def write_tum(path: Path | str, stamps_ns, poses: np.ndarray) -> None:
    poses = np.asarray(poses).reshape(-1, 4, 4)
    lines = []
    if len(poses):
        t, q = geometry.to_quat(poses)
        for stamp, tr, qu in zip(stamps_ns, t, q):
            lines.append(f"{format_stamp(stamp)} " + " ".join(f"{v:.9f}" for v in (*tr, *qu)))
    Path(path).write_text("".join(line + "\n" for line in lines))


def read_tum(path: Path | str) -> tuple[np.ndarray, np.ndarray]:
    """(stamps_ns (N,) int64, poses (N, 4, 4)). Comment lines (#) are skipped."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as err:
        raise InputError(f"{path}: cannot read ({err.strerror or err})") from err
    stamps, poses = [], []
    for n, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        fields = line.replace(",", " ").split()
        if len(fields) != 8:
            raise InputError(f"{path}:{n}: expected 8 fields 'stamp tx ty tz qx qy qz qw', got {len(fields)}")
        try:
            values = [float(v) for v in fields[1:]]
            stamps.append(parse_stamp(fields[0]))
        except ValueError as err:
            raise InputError(f"{path}:{n}: not a number ({err})") from err
        poses.append(geometry.from_quat(values[:3], values[3:]))
    return np.asarray(stamps, dtype=np.int64), np.asarray(poses).reshape(-1, 4, 4)


ASSOCIATION_MAX_DIFF_NS = 10_000_000  # 10 ms, evo's default for matching stamps


def associate(
    est_stamps_ns: np.ndarray, ref_stamps_ns: np.ndarray, max_diff_ns: int = ASSOCIATION_MAX_DIFF_NS
) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (est, ref) of the nearest reference stamp within max_diff (each est at most once)."""
    ref = np.asarray(ref_stamps_ns, np.int64)
    est = np.asarray(est_stamps_ns, np.int64)
    if len(ref) == 0 or len(est) == 0:
        return np.zeros(0, int), np.zeros(0, int)
    right = np.clip(np.searchsorted(ref, est), 0, len(ref) - 1)
    left = np.clip(right - 1, 0, len(ref) - 1)
    nearest = np.where(np.abs(ref[left] - est) <= np.abs(ref[right] - est), left, right)
    ok = np.abs(ref[nearest] - est) <= max_diff_ns
    return np.nonzero(ok)[0], nearest[ok]
