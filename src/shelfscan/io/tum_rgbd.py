"""TUM RGB-D benchmark folders: depth.txt, depth/*.png (1/5000 m, 0 = no return), groundtruth.txt."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from shelfscan.errors import FrameError, InputError, SkipReason
from shelfscan.frames import DepthFrame
from shelfscan.geometry import PinholeCamera
from shelfscan.io import tum
from shelfscan.io.images import require_depth
from shelfscan.io.tum import associate

DEPTH_SCALE = 5000.0  # PNG units per metre
# The benchmark's default depth intrinsics (its README); --intrinsics gives calibrated ones.
DEFAULT_INTRINSICS = (525.0, 525.0, 319.5, 239.5)
GT_MAX_DIFF_NS = 20_000_000  # 0.02 s, as the benchmark's associate tool
OPTICAL_FRAME = "openni_depth_optical_frame"


def is_tum_folder(path: Path) -> bool:
    return path.is_dir() and (path / "depth.txt").is_file()


@dataclass
class TumSequence:
    folder: Path
    entries: list[tuple[int, str]]  # (stamp_ns, relative png path)
    intrinsics: tuple[float, float, float, float]
    gt_stamps_ns: np.ndarray | None
    gt_poses: np.ndarray | None

    @classmethod
    def open(cls, folder: Path | str, intrinsics=None) -> TumSequence:
        folder = Path(folder)
        listing = folder / "depth.txt"
        entries = []
        try:
            lines = listing.read_text().splitlines()
        except OSError as err:
            raise InputError(f"{listing}: cannot read ({err.strerror or err})") from err
        for n, line in enumerate(lines, 1):
            line = line.strip()
            if not line or line.startswith("#"):
                continue
            fields = line.split()
            if len(fields) != 2:
                raise InputError(f"{listing}:{n}: expected 'timestamp filename', got {line!r}")
            try:
                entries.append((tum.parse_stamp(fields[0]), fields[1]))
            except ValueError as err:
                raise InputError(f"{listing}:{n}: bad timestamp {fields[0]!r}") from err
        if not entries:
            raise InputError(f"{listing}: lists no depth images")
        gt_stamps = gt_poses = None
        if (folder / "groundtruth.txt").exists():
            gt_stamps, gt_poses = tum.read_tum(folder / "groundtruth.txt")
        return cls(folder, entries, tuple(intrinsics or DEFAULT_INTRINSICS), gt_stamps, gt_poses)

    def ground_truth_at(self, stamp_ns: int) -> np.ndarray | None:
        """The ground-truth pose nearest in time (within 0.02 s), or None."""
        if self.gt_stamps_ns is None:
            return None
        est, ref = associate(np.array([stamp_ns]), self.gt_stamps_ns, GT_MAX_DIFF_NS)
        return self.gt_poses[ref[0]] if len(est) else None

    def frames(self, downsample: int = 1) -> Iterator[DepthFrame | FrameError]:
        from PIL import Image

        fx, fy, cx, cy = self.intrinsics
        for n, (stamp, name) in enumerate(self.entries):
            if n % downsample:
                continue
            path = self.folder / name
            try:
                with Image.open(path) as image:
                    raw = np.asarray(image)
            except (OSError, ValueError) as err:
                yield FrameError(f"{path}: cannot read the depth PNG ({err})", reason=SkipReason.BROKEN_IMAGE)
                continue
            if raw.ndim != 2 or raw.dtype not in (np.uint16, np.int32, np.uint8):
                yield FrameError(
                    f"{path}: expected a 16-bit single-channel PNG, got {raw.dtype} {raw.shape}",
                    reason=SkipReason.UNSUPPORTED_ENCODING,
                )
                continue
            depth = raw.astype(np.float32) / np.float32(DEPTH_SCALE)
            depth[depth <= 0] = np.nan
            try:
                require_depth(depth, str(path))
            except FrameError as err:
                yield err
                continue
            h, w = depth.shape
            yield DepthFrame(depth, PinholeCamera(w, h, fx, fy, cx, cy), stamp, OPTICAL_FRAME)
