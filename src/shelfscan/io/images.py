"""sensor_msgs/Image depth encodings <-> float32 metres (NaN = no return)."""

from __future__ import annotations

import numpy as np

from shelfscan.errors import FrameError, SkipReason
from shelfscan.geometry import PinholeCamera

# encoding -> (numpy scalar type, metres per unit)
DEPTH_ENCODINGS: dict[str, tuple[str, float]] = {
    "16UC1": ("u2", 1e-3),
    "mono16": ("u2", 1e-3),
    "32FC1": ("f4", 1.0),
}
MAX_IMAGE_SIDE = 16384  # pixels: larger is a corrupt header, not a depth camera


def decode_depth(*, encoding: str, height: int, width: int, step: int, is_bigendian: bool, data) -> np.ndarray:
    """Decode an Image message's fields, honouring `step` (row padding) and `is_bigendian`."""
    if encoding not in DEPTH_ENCODINGS:
        raise FrameError(
            f"image encoding '{encoding}' is not a depth encoding (supported: {', '.join(DEPTH_ENCODINGS)})",
            reason=SkipReason.UNSUPPORTED_ENCODING,
        )
    kind, scale = DEPTH_ENCODINGS[encoding]
    bytes_per_px = int(kind[1])
    if height <= 0 or width <= 0:
        raise FrameError(f"image has no pixels ({width}x{height})", reason=SkipReason.BROKEN_IMAGE)
    if step < width * bytes_per_px:
        raise FrameError(
            f"image step {step} is shorter than width*{bytes_per_px} = {width * bytes_per_px}",
            reason=SkipReason.BROKEN_IMAGE,
        )
    raw = np.frombuffer(memoryview(data), dtype=np.uint8)
    if raw.size < step * height:
        raise FrameError(
            f"image data has {raw.size} bytes, step*height needs {step * height}", reason=SkipReason.BROKEN_IMAGE
        )
    rows = raw[: step * height].reshape(height, step)[:, : width * bytes_per_px]
    dtype = np.dtype(kind).newbyteorder(">" if is_bigendian else "<")
    values = np.ascontiguousarray(rows).view(dtype).reshape(height, width)
    depth = values.astype(np.float32) * np.float32(scale)
    depth[~(np.isfinite(depth) & (depth > 0))] = np.nan
    return depth


def require_depth(depth_m: np.ndarray, what: str) -> None:
    """FrameError (no_depth) for an image in which every pixel is no return."""
    if not np.isfinite(depth_m).any():
        raise FrameError(f"{what}: every pixel is no return (NaN, 0, negative or inf)", reason=SkipReason.NO_DEPTH)


def encode_depth(depth_m: np.ndarray, encoding: str, *, is_bigendian: bool = False, row_padding: int = 0):
    """(data bytes, step) for a depth image; NaN becomes 0 in 16UC1 and stays NaN in 32FC1."""
    kind, scale = DEPTH_ENCODINGS[encoding]
    dtype = np.dtype(kind).newbyteorder(">" if is_bigendian else "<")
    if kind == "u2":
        mm = np.where(np.isfinite(depth_m), np.round(depth_m / scale), 0)
        values = np.clip(mm, 0, 65535).astype(dtype)
    else:
        values = depth_m.astype(dtype)
    height, width = values.shape
    step = width * dtype.itemsize + row_padding
    buf = np.zeros((height, step), np.uint8)
    buf[:, : width * dtype.itemsize] = values.view(np.uint8).reshape(height, -1)
    return buf.reshape(-1), step


def camera_from_info(*, width: int, height: int, K, P) -> PinholeCamera:
    """Intrinsics of a rectified image: P's projection (what /image_rect is rectified to), else K."""
    P = np.asarray(P, dtype=float).reshape(-1)
    K = np.asarray(K, dtype=float).reshape(-1)

    def usable(fx, fy, cx, cy):
        return np.isfinite([fx, fy, cx, cy]).all() and fx > 0 and fy > 0

    if P.size == 12 and usable(P[0], P[5], P[2], P[6]):
        fx, fy, cx, cy = P[0], P[5], P[2], P[6]
    elif K.size == 9 and usable(K[0], K[4], K[2], K[5]):
        fx, fy, cx, cy = K[0], K[4], K[2], K[5]
    else:
        raise FrameError(
            "camera_info has neither a valid P nor K matrix (focal lengths must be finite and > 0)",
            reason=SkipReason.BAD_CAMERA_INFO,
        )
    if not (0 < int(width) <= MAX_IMAGE_SIDE and 0 < int(height) <= MAX_IMAGE_SIDE):
        raise FrameError(
            f"camera_info size {width}x{height}: each side must be 1..{MAX_IMAGE_SIDE} pixels",
            reason=SkipReason.BAD_CAMERA_INFO,
        )
    return PinholeCamera(int(width), int(height), float(fx), float(fy), float(cx), float(cy))
