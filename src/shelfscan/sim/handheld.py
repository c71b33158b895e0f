"""The `handheld` scene: a furnished room seen by a handheld depth camera that walks along it and
turns ±60° about the vertical at TUM fr1 speed, with the Kinect-like noise of the shelf scans,
written as a TUM RGB-D folder (depth/*.png at 1/5000 m, depth.txt, groundtruth.txt) for KinectFusion
on data that leaves any volume placed in front of its first view.

World frame W: the room's corner, z up; the room spans x 0..6 m, y 0..5 m, z 0..2.6 m. The camera
starts at (1.5, 1.2, 1.4) looking towards +y, walks 0.2 m/s along +x, its heading swinging ±60°
with a 6 s period (at most 63°/s, as fr1/rpy), its pitch and roll wobbling a few degrees (a hand).
Poses in groundtruth.txt: the depth camera's optical frame (x right, y down, z forward) in W.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from shelfscan.io import tum
from shelfscan.io.tum_rgbd import DEPTH_SCALE
from shelfscan.sim.scene import Cuboid
from shelfscan.sim.sensor import DepthNoiseParams, SensorParams, apply_depth_noise, render_depth

T_BODY_OPTICAL = np.array(  # the optical frame (z forward, x right, y down) in a body frame (x forward, z up)
    [[0.0, 0.0, 1.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
)


@dataclass(frozen=True, kw_only=True)
class HandheldParams:
    duration_s: float = 20.0
    rate_hz: float = 30.0
    start_m: tuple[float, float, float] = (1.5, 1.2, 1.4)
    walk_m_per_s: float = 0.2  # along +x
    heading_deg: float = 90.0  # towards +y, the furnished far side
    swing_deg: float = 60.0  # heading = heading_deg + swing_deg sin(2 pi t / swing_period_s)
    swing_period_s: float = 6.0
    pitch_deg: float = -12.0  # looking a little down, wobbling by pitch_wobble_deg
    pitch_wobble_deg: float = 4.0
    roll_wobble_deg: float = 3.0
    max_range_m: float = 5.0
    stamp0_ns: int = 1_700_000_000_000_000_000


def room() -> tuple[Cuboid, ...]:
    """Walls, floor, ceiling and furniture as cuboids (kind "structure" and "box")."""

    def c(lo, hi, kind="structure", yaw=0.0):
        return Cuboid(tuple(lo), tuple(hi), kind, yaw)

    return (
        c((0, 0, -0.05), (6, 5, 0)),  # floor
        c((0, 0, 2.6), (6, 5, 2.65)),  # ceiling
        c((-0.05, 0, 0), (0, 5, 2.6)),  # walls
        c((6, 0, 0), (6.05, 5, 2.6)),
        c((0, 5, 0), (6, 5.05, 2.6)),
        c((0, -0.05, 0), (6, 0, 2.6)),
        c((2.3, 2.6, 0.72), (3.7, 3.5, 0.76), "box"),  # a table top on four legs
        *(c((x, y, 0), (x + 0.06, y + 0.06, 0.72), "box") for x in (2.35, 3.59) for y in (2.65, 3.39)),
        c((2.5, 2.8, 0.76), (2.9, 3.1, 1.0), "box", 15.0),  # boxes on the table
        c((3.2, 2.9, 0.76), (3.5, 3.3, 0.9), "box", -10.0),
        c((0.3, 4.45, 0), (1.3, 4.95, 1.9), "box"),  # a cabinet against the far wall
        c((4.0, 4.0, 0), (5.9, 4.9, 0.45), "box"),  # a sofa: seat and back
        c((4.0, 4.7, 0.45), (5.9, 4.9, 0.9), "box"),
        c((0.0, 2.0, 0), (0.4, 3.6, 2.0), "box"),  # a bookshelf against the left wall, two boards
        c((0.4, 2.0, 0.6), (0.42, 3.6, 0.62), "box"),
        c((5.6, 1.0, 0), (6.0, 1.6, 1.1), "box"),  # a chest of drawers on the right
        c((2.0, 4.6, 0.9), (3.4, 4.7, 1.8), "box"),  # a picture frame / screen on the far wall
        c((1.2, 2.9, 0), (1.5, 3.2, 2.6), "box"),  # a column
    )


def pose(t: float, p: HandheldParams) -> np.ndarray:
    """T_W_S: the optical frame's pose at time t."""
    heading = p.heading_deg + p.swing_deg * np.sin(2 * np.pi * t / p.swing_period_s)
    pitch = p.pitch_deg + p.pitch_wobble_deg * np.sin(2 * np.pi * t / 3.7)
    roll = p.roll_wobble_deg * np.sin(2 * np.pi * t / 2.9)
    T_W_B = np.eye(4)
    # body: x forward; heading about z, then pitch about the body's y (down is positive for
    # scipy's y rotation of x towards -z), then roll about x
    T_W_B[:3, :3] = Rotation.from_euler("ZYX", [heading, -pitch, roll], degrees=True).as_matrix()
    T_W_B[:3, 3] = np.array(p.start_m) + np.array([p.walk_m_per_s * t, 0.0, 0.0])
    return T_W_B @ T_BODY_OPTICAL


def simulate_handheld(
    folder: Path | str,
    *,
    seed: int = 0,
    params: HandheldParams = HandheldParams(),
    sensor: SensorParams = SensorParams(),
    noise: DepthNoiseParams | None = DepthNoiseParams(),
) -> Path:
    """Write the sequence as a TUM RGB-D folder; returns it."""
    from PIL import Image

    folder = Path(folder)
    (folder / "depth").mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    cuboids = room()
    lo = np.array([c.lo for c in cuboids], np.float64)
    hi = np.array([c.hi for c in cuboids], np.float64)
    yaw = np.radians([c.yaw_deg for c in cuboids])
    camera = sensor.camera
    n = int(round(params.duration_s * params.rate_hz))
    stamps, poses, listing = [], [], ["# depth maps: shelfscan handheld simulation", "# timestamp filename"]
    for k in range(n):
        t = k / params.rate_hz
        T_W_S = pose(t, params)
        depth, cos_incidence = render_depth(camera, T_W_S, lo, hi, params.max_range_m, yaw)
        if noise is not None:
            depth = apply_depth_noise(depth, cos_incidence, noise, rng)
        png = np.where(np.isfinite(depth), np.round(depth * DEPTH_SCALE), 0).clip(0, 65535).astype(np.uint16)
        stamp = params.stamp0_ns + int(round(t * 1e9))
        name = f"depth/{tum.format_stamp(stamp)}.png"
        Image.fromarray(png).save(folder / name)
        listing.append(f"{tum.format_stamp(stamp)} {name}")
        stamps.append(stamp)
        poses.append(T_W_S)
    (folder / "depth.txt").write_text("\n".join(listing) + "\n")
    tum.write_tum(folder / "groundtruth.txt", np.array(stamps, np.int64), np.array(poses))
    return folder
