"""Input checks of the kernels' public wrappers: a wrong dtype or shape is a clear TypeError or
ValueError naming the argument, never a numba typing error or a silent wrong answer."""

from __future__ import annotations

import numpy as np

from shelfscan.geometry import PinholeCamera


def depth_image(depth_m: np.ndarray, camera: PinholeCamera | None = None, name: str = "depth_m") -> np.ndarray:
    if not isinstance(depth_m, np.ndarray) or depth_m.dtype != np.float32 or depth_m.ndim != 2:
        raise TypeError(
            f"{name} must be a 2-D float32 array, got {getattr(depth_m, 'dtype', type(depth_m))} "
            f"{getattr(depth_m, 'shape', '')}"
        )
    if camera is not None and depth_m.shape != (camera.height, camera.width):
        raise ValueError(
            f"{name} is {depth_m.shape[1]}x{depth_m.shape[0]} but the camera is {camera.width}x{camera.height}"
        )
    return depth_m


def transform(T: np.ndarray, name: str) -> np.ndarray:
    T = np.ascontiguousarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"{name} must be 4x4, got {T.shape}")
    return T


def array(a: np.ndarray, name: str, dtype, ndim: int, shape: tuple | None = None) -> np.ndarray:
    if not isinstance(a, np.ndarray) or a.dtype != np.dtype(dtype) or a.ndim != ndim:
        raise TypeError(
            f"{name} must be a {ndim}-D {np.dtype(dtype)} array, got "
            f"{getattr(a, 'dtype', type(a))} {getattr(a, 'shape', '')}"
        )
    if shape is not None and a.shape != tuple(shape):
        raise ValueError(f"{name} must have shape {tuple(shape)}, got {a.shape}")
    return a


def positive(value: float, name: str) -> float:
    value = float(value)
    if not value > 0.0:
        raise ValueError(f"{name} must be > 0, got {value}")
    return value
