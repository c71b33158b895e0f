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
# fx, fy, cx, cy by camera (the benchmark's "File Formats" page). Its depth images are registered to
# the colour camera by the OpenNI driver's factory calibration, and the benchmark advises its default
# intrinsics for them; the calibrated values of a Freiburg camera hold for undistorted images only
# (shelfscan does not undistort). bench/results/tum-ablation.md measures both on the real sequences.
CAMERA_PRESETS: dict[str, tuple[float, float, float, float]] = {
    "default": (525.0, 525.0, 319.5, 239.5),
    "fr1": (517.3, 516.5, 318.6, 255.3),
    "fr2": (520.9, 521.0, 325.1, 249.7),
    "fr3": (535.4, 539.2, 320.1, 247.6),
}
DEFAULT_INTRINSICS = CAMERA_PRESETS["default"]
GT_MAX_DIFF_NS = 20_000_000  # 0.02 s, as the benchmark's associate tool
OPTICAL_FRAME = "openni_depth_optical_frame"
TUM_REGION = "world"  # a TUM RGB-D folder's one model: a volume in the ground truth's frame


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

    def first_truth_index(self, downsample: int = 1) -> int | None:
        """The first depth image read (every downsample-th) that has a ground-truth pose (None: the
        folder has no ground truth); an InputError where the ground truth covers none of them."""
        if self.gt_stamps_ns is None:
            return None
        stamps = np.array([stamp for stamp, _ in self.entries[::downsample]])
        listed, _ = associate(stamps, self.gt_stamps_ns, GT_MAX_DIFF_NS)
        if not len(listed):
            raise InputError(
                f"{self.folder / 'groundtruth.txt'}: no pose within {GT_MAX_DIFF_NS / 1e9:g} s of any image "
                "read from depth.txt"
            )
        return int(listed[0]) * downsample

    def ground_truth_at(self, stamp_ns: int) -> np.ndarray | None:
        """The ground-truth pose nearest in time (within 0.02 s), or None."""
        if self.gt_stamps_ns is None:
            return None
        est, ref = associate(np.array([stamp_ns]), self.gt_stamps_ns, GT_MAX_DIFF_NS)
        return self.gt_poses[ref[0]] if len(est) else None

    def frames(self, downsample: int = 1, start: int = 0) -> Iterator[DepthFrame | FrameError]:
        """The depth images, every downsample-th; those before `start` (the first with a ground-truth
        pose) are not read: each is a FrameError (before_ground_truth), counted as skipped."""
        from PIL import Image

        fx, fy, cx, cy = self.intrinsics
        for n, (stamp, name) in enumerate(self.entries):
            if n % downsample:
                continue
            path = self.folder / name
            if n < start:
                yield FrameError(
                    f"{path}: before the ground truth begins (its first pose is near image {start + 1})",
                    reason=SkipReason.BEFORE_GROUND_TRUTH,
                )
                continue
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
