"""Depth rendering of the analytic scene and the depth sensor's error model (realistic mode)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit, prange

from shelfscan._numba import NJIT_PARALLEL_OPTIONS
from shelfscan.geometry import PinholeCamera


@dataclass(frozen=True, kw_only=True)
class SensorParams:
    width: int = 640
    height: int = 480
    fx: float = 525.0
    fy: float = 525.0
    rate_hz: float = 30.0
    encoding: str = "16UC1"
    max_range_m: float = 4.0

    @property
    def camera(self) -> PinholeCamera:
        return PinholeCamera(self.width, self.height, self.fx, self.fy, (self.width - 1) / 2, (self.height - 1) / 2)


@dataclass(frozen=True, kw_only=True)
class DepthNoiseParams:
    """Magnitudes of a structured-light depth sensor (Kinect v1 class, as on TORU 5). Sources in README."""

    # Axial noise sigma(z) = a + b (z - c)^2  [Nguyen, Izadi, Lovell, 3DIMPVT 2012, Kinect v1]
    axial_a_m: float = 0.0012
    axial_b_per_m: float = 0.0019
    axial_c_m: float = 0.4
    # Disparity quantisation: z = f b / d with d in 1/8 px  [Khoshelham & Elberink, Sensors 2012],
    # at the sensor's native focal length whatever resolution the images are delivered in
    native_focal_px: float = 525.0
    baseline_m: float = 0.075
    disparity_subpixel: float = 8.0
    # Missing returns: probability rises from 0 at `grazing_start_deg` to 1 at `grazing_full_deg`
    # incidence (box sides, boards seen edge-on), plus a small uniform dropout.
    grazing_start_deg: float = 60.0
    grazing_full_deg: float = 82.0
    dropout_prob: float = 0.005
    # Flying pixels: at depth steps above `edge_step_m`, this share of edge pixels takes a depth
    # between the two surfaces (mixed returns) [Reynolds et al., CVPR 2011].
    edge_step_m: float = 0.03
    flying_pixel_prob: float = 0.5


@njit(**NJIT_PARALLEL_OPTIONS)
def _render(R, origin, x_over_z, y_over_z, lo, hi, centre_xy, cos_yaw, sin_yaw, max_range, depth, cos_incidence):
    height = y_over_z.shape[0]
    width = x_over_z.shape[0]
    n = lo.shape[0]
    for v in prange(height):
        for u in range(width):
            # ray direction in the scene frame, scaled so its optical z component is 1: t = depth
            cx_, cy_ = x_over_z[u], y_over_z[v]
            d0 = R[0, 0] * cx_ + R[0, 1] * cy_ + R[0, 2]
            d1 = R[1, 0] * cx_ + R[1, 1] * cy_ + R[1, 2]
            d2 = R[2, 0] * cx_ + R[2, 1] * cy_ + R[2, 2]
            norm = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
            best = max_range
            best_cos = -1.0
            for b in range(n):
                if sin_yaw[b] != 0.0:
                    # a box turned about its vertical axis: the ray in the box's own frame (the
                    # scene turned back by the yaw about the box's centre); t is unchanged
                    c, s_ = cos_yaw[b], sin_yaw[b]
                    px, py = origin[0] - centre_xy[b, 0], origin[1] - centre_xy[b, 1]
                    o = (c * px + s_ * py + centre_xy[b, 0], -s_ * px + c * py + centre_xy[b, 1], origin[2])
                    dirs = (c * d0 + s_ * d1, -s_ * d0 + c * d1, d2)
                else:
                    o = (origin[0], origin[1], origin[2])
                    dirs = (d0, d1, d2)
                t_near = -np.inf
                t_far = np.inf
                axis_near = -1
                hit = True
                for a in range(3):
                    da = dirs[a]
                    oa = o[a]
                    if da == 0.0:
                        if oa < lo[b, a] or oa > hi[b, a]:
                            hit = False
                            break
                        continue
                    t1 = (lo[b, a] - oa) / da
                    t2 = (hi[b, a] - oa) / da
                    if t1 > t2:
                        t1, t2 = t2, t1
                    if t1 > t_near:
                        t_near = t1
                        axis_near = a
                    if t2 < t_far:
                        t_far = t2
                    if t_near > t_far:
                        hit = False
                        break
                if hit and t_near > 0.0 and t_near < best:
                    best = t_near
                    best_cos = abs(dirs[axis_near]) / norm
            if best_cos < 0.0:
                depth[v, u] = np.nan
                cos_incidence[v, u] = 0.0
            else:
                depth[v, u] = best
                cos_incidence[v, u] = best_cos


def render_depth(
    camera: PinholeCamera,
    T_W_S: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    max_range_m: float,
    yaw_rad: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Exact depth (float64, NaN = nothing within range) and |cos| of the incidence angle per pixel.
    lo, hi: (n, 3) box bounds; yaw_rad: (n,) each box's turn about the vertical axis through the
    centre of its x-y bounds (None: none turned)."""
    x_over_z, y_over_z = camera.rays()
    depth = np.empty((camera.height, camera.width), np.float64)
    cos_incidence = np.empty_like(depth)
    yaw = np.zeros(len(lo)) if yaw_rad is None else np.asarray(yaw_rad, np.float64)
    centre_xy = np.ascontiguousarray((np.asarray(lo)[:, :2] + np.asarray(hi)[:, :2]) / 2)
    _render(
        np.ascontiguousarray(T_W_S[:3, :3]),
        np.ascontiguousarray(T_W_S[:3, 3]),
        x_over_z,
        y_over_z,
        lo,
        hi,
        centre_xy,
        np.cos(yaw),
        np.where(yaw == 0.0, 0.0, np.sin(yaw)),
        float(max_range_m),
        depth,
        cos_incidence,
    )
    return depth, cos_incidence


def apply_depth_noise(
    depth: np.ndarray, cos_incidence: np.ndarray, noise: DepthNoiseParams, rng: np.random.Generator
) -> np.ndarray:
    """The realistic sensor: mixed edge returns, grazing-angle dropouts, axial noise, quantisation."""
    out = depth.copy()
    valid = np.isfinite(out)
    # flying pixels at depth steps (to either horizontal or vertical neighbour)
    for axis in (0, 1):
        nxt = np.roll(out, -1, axis=axis)
        step = np.abs(nxt - out)
        edge = valid & np.isfinite(nxt) & (step > noise.edge_step_m)
        edge &= rng.random(out.shape) < noise.flying_pixel_prob
        mix = rng.random(out.shape)
        out = np.where(edge, out + mix * (nxt - out), out)
    # missing returns at grazing incidence and random dropouts
    angle = np.degrees(np.arccos(np.clip(cos_incidence, 0.0, 1.0)))
    p_miss = np.clip((angle - noise.grazing_start_deg) / (noise.grazing_full_deg - noise.grazing_start_deg), 0, 1)
    p_miss = np.maximum(p_miss, noise.dropout_prob)
    out[rng.random(out.shape) < p_miss] = np.nan
    # axial noise growing with distance, then disparity quantisation
    sigma = noise.axial_a_m + noise.axial_b_per_m * (out - noise.axial_c_m) ** 2
    out = out + rng.standard_normal(out.shape) * np.nan_to_num(sigma)
    fb = noise.native_focal_px * noise.baseline_m
    with np.errstate(divide="ignore", invalid="ignore"):
        disparity = np.round(fb / out * noise.disparity_subpixel) / noise.disparity_subpixel
        out = fb / disparity
    out[~(out > 0)] = np.nan
    return out
