"""The robot's motion, its tf tree, and the localisation and tower errors of the realistic mode.

Frames (REP 105 style):  map -> odom -> base_link -> tower_link -> lift_link -> camera_link ->
camera_depth_optical_frame, and map -> shelf -> compartment. /tf carries map->odom (localisation),
odom->base_link (wheel odometry) and tower_link->lift_link (lift height); the rest is /tf_static.
Tower sway moves the true sensor but is published nowhere, as on the real robot (thesis §1.3).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from shelfscan import geometry

# camera_link (x forward, z up) -> optical frame (z forward, x right, y down), REP 103
T_CAMERA_OPTICAL = geometry.from_quat((0, 0, 0), (-0.5, 0.5, -0.5, 0.5))


@dataclass(frozen=True, kw_only=True)
class RobotParams:
    speed_mps: float = 0.3
    standoff_m: float = 0.45  # optical centre in front of the compartment's front side
    camera_height_m: float = 0.15  # optical centre above the compartment's centre
    camera_pitch_deg: float = 20.0  # down, so floor edge to back-panel top are in view
    tf_rate_hz: float = 50.0
    localisation_rate_hz: float = 20.0
    lead_in_s: float = 0.5  # tf recorded before the first image (robot already at speed)
    lead_out_s: float = 0.3
    compartment_height_above_floor_m: float = 1.05
    base_to_tower_m: tuple[float, float, float] = (0.0, 0.20, 0.30)
    lift_to_camera_m: tuple[float, float, float] = (0.0, 0.25, 0.10)
    lift_max_m: float = 2.0
    map_to_shelf_xyz_yaw: tuple[float, float, float, float] = (4.0, 1.5, 0.0, 0.3)
    frame_map: str = "map"
    frame_odom: str = "odom"
    frame_base: str = "base_link"
    frame_tower: str = "tower_link"
    frame_lift: str = "lift_link"
    frame_camera: str = "camera_link"
    frame_optical: str = "camera_depth_optical_frame"
    frame_shelf: str = "shelf_1"


@dataclass(frozen=True, kw_only=True)
class RobotErrorParams:
    """Realistic-mode errors of localisation, tower and clock. Zero in ideal mode. Sources in README."""

    odom_scale_sigma: float = 0.015  # wheel odometry distance error, 1 sigma (1.5 %)
    odom_yaw_bias_sigma_dps: float = 0.1  # gyro/wheel heading drift, deg/s
    correction_interval_s: tuple[float, float] = (0.7, 1.3)  # laser/marker localisation updates
    correction_sigma_m: float = 0.0025  # per axis, of each refined position
    correction_yaw_sigma_deg: float = 0.05
    sway_freq_hz: float = 1.8
    sway_decay_s: float = 1.5  # after the acceleration phase that ended `lead_in_s` before recording
    sway_amp_rad_at_top: float = 0.006  # just after the acceleration, with the lift at `lift_max_m`
    sway_floor_rad_at_top: float = 0.0008  # kept up by floor unevenness while driving
    stamp_jitter_sigma_s: float = 0.001

    @classmethod
    def ideal(cls) -> RobotErrorParams:
        return cls(
            odom_scale_sigma=0.0,
            odom_yaw_bias_sigma_dps=0.0,
            correction_sigma_m=0.0,
            correction_yaw_sigma_deg=0.0,
            sway_amp_rad_at_top=0.0,
            sway_floor_rad_at_top=0.0,
            stamp_jitter_sigma_s=0.0,
        )


class RobotRun:
    """One scan: constant-velocity travel along the shelf from one pillar's centre to the other's."""

    def __init__(
        self,
        robot: RobotParams,
        errors: RobotErrorParams,
        *,
        x_start_m: float,
        x_end_m: float,
        front_y_m: float,
        t0_s: float,
        rng: np.random.Generator,
    ) -> None:
        self.robot, self.errors = robot, errors
        self.x_start_m, self.x_end_m = x_start_m, x_end_m
        self.direction = 1.0 if x_end_m > x_start_m else -1.0
        self.t0_s = t0_s
        self.duration_s = abs(x_end_m - x_start_m) / robot.speed_mps
        r = robot
        mx, my, mz, myaw = r.map_to_shelf_xyz_yaw
        self.T_map_shelf = geometry.from_euler((mx, my, mz), yaw=myaw)
        self.T_shelf_comp = geometry.transform(None, (0.0, 0.0, r.compartment_height_above_floor_m))
        self.T_map_comp = self.T_map_shelf @ self.T_shelf_comp
        self.T_base_tower = geometry.transform(None, r.base_to_tower_m)
        self.T_lift_camera = geometry.from_euler(
            r.lift_to_camera_m, pitch=math.radians(r.camera_pitch_deg), yaw=math.pi / 2
        )
        # Base placement from the wanted optical centre: the base faces along the shelf (yaw 180 deg in
        # the compartment frame), so its +y points into the shelf where tower and gripper reach.
        self.base_y_m = front_y_m + r.standoff_m + r.base_to_tower_m[1] + r.lift_to_camera_m[1]
        self.lift_m = (
            r.compartment_height_above_floor_m + r.camera_height_m - r.base_to_tower_m[2] - r.lift_to_camera_m[2]
        )
        # odometry errors for this run
        self.odom_scale = 1.0 + rng.normal(0.0, errors.odom_scale_sigma)
        self.odom_yaw_bias = math.radians(rng.normal(0.0, errors.odom_yaw_bias_sigma_dps))
        t_first = t0_s - r.lead_in_s - 1.0
        times, t = [], t_first
        lo, hi = errors.correction_interval_s
        t += rng.uniform(0, hi)
        while t < t0_s + self.duration_s + r.lead_out_s:
            times.append(t)
            t += rng.uniform(lo, hi)
        self.correction_times = np.array([t_first] + times)
        n = len(self.correction_times)
        self.correction_noise = np.column_stack(
            [
                rng.normal(0, errors.correction_sigma_m, n),
                rng.normal(0, errors.correction_sigma_m, n),
                np.radians(rng.normal(0, errors.correction_yaw_sigma_deg, n)),
            ]
        )
        self.correction_noise[0] = 0.0
        self.odom_start_s = t_first
        self.sway_phase = rng.uniform(0, 2 * math.pi, 2)

    # --- true motion -------------------------------------------------------------------------
    def x_at(self, t: float) -> float:
        return self.x_start_m + self.direction * self.robot.speed_mps * (t - self.t0_s)

    def T_comp_base_true(self, t: float) -> np.ndarray:
        return geometry.from_euler(
            (self.x_at(t), self.base_y_m, -self.robot.compartment_height_above_floor_m), yaw=math.pi
        )

    def T_map_base_true(self, t: float) -> np.ndarray:
        return self.T_map_comp @ self.T_comp_base_true(t)

    def T_tower_lift(self) -> np.ndarray:
        return geometry.transform(None, (0.0, 0.0, self.lift_m))

    def sway(self, t: float) -> np.ndarray:
        """Tower sway about the tower's foot (tilt along and across the driving direction)."""
        e = self.errors
        scale = self.lift_m / self.robot.lift_max_m
        since = t - (self.t0_s - self.robot.lead_in_s)
        w = 2 * math.pi * e.sway_freq_hz
        along = scale * (
            e.sway_amp_rad_at_top * math.exp(-max(since, 0.0) / e.sway_decay_s) * math.sin(w * since)
            + e.sway_floor_rad_at_top * math.sin(0.7 * w * t + self.sway_phase[0])
        )
        across = scale * 0.5 * e.sway_floor_rad_at_top * math.sin(1.3 * w * t + self.sway_phase[1])
        # driving is along base x: acceleration tilts the tower about base y
        return geometry.from_euler(roll=across, pitch=along)

    def T_base_optical(self, t: float | None) -> np.ndarray:
        """Base -> optical; with a time, includes the (unpublished) sway; None gives the published chain."""
        sway = np.eye(4) if t is None else self.sway(t)
        return self.T_base_tower @ sway @ self.T_tower_lift() @ self.T_lift_camera @ T_CAMERA_OPTICAL

    def T_comp_optical_true(self, t: float) -> np.ndarray:
        return self.T_comp_base_true(t) @ self.T_base_optical(t)

    # --- what the robot believes -------------------------------------------------------------
    def T_odom_base(self, t: float) -> np.ndarray:
        """Wheel odometry: odom coincides with map at `odom_start_s`; distance scaled, heading drifting."""
        T0 = self.T_map_base_true(self.odom_start_s)
        yaw0 = math.atan2(T0[1, 0], T0[0, 0])
        v_body = self.odom_scale * self.robot.speed_mps * (-self.direction)  # base x = compartment -x
        tau = t - self.odom_start_s
        b = self.odom_yaw_bias
        if abs(b) < 1e-12:
            dx, dy = v_body * tau * math.cos(yaw0), v_body * tau * math.sin(yaw0)
        else:
            dx = v_body / b * (math.sin(yaw0 + b * tau) - math.sin(yaw0))
            dy = -v_body / b * (math.cos(yaw0 + b * tau) - math.cos(yaw0))
        return geometry.from_euler((T0[0, 3] + dx, T0[1, 3] + dy, T0[2, 3]), yaw=yaw0 + b * tau)

    def T_map_odom(self, t: float) -> np.ndarray:
        """Localisation: at each correction, map->odom is reset so the base lands on a noisy true pose."""
        n = max(int(np.searchsorted(self.correction_times, t, side="right")) - 1, 0)
        tc = self.correction_times[n]
        dx, dy, dyaw = self.correction_noise[n]
        T_map_base_est = self.T_map_base_true(tc) @ geometry.from_euler((dx, dy, 0.0), yaw=dyaw)
        return T_map_base_est @ geometry.inverse(self.T_odom_base(tc))

    def T_comp_optical_tf(self, t: float) -> np.ndarray:
        T_map_base = self.T_map_odom(t) @ self.T_odom_base(t)
        return geometry.inverse(self.T_map_comp) @ T_map_base @ self.T_base_optical(None)
