"""The thesis's 28 test scans (§3.1-3.3) and a tiny smoke set, written as bags + truth + YAML."""

from __future__ import annotations

import dataclasses
import hashlib
import math
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from shelfscan import geometry
from shelfscan.config import Topics, params_to_dict
from shelfscan.errors import ConfigError
from shelfscan.io import tum
from shelfscan.io.bag_writer import RecordingWriter, bag_path
from shelfscan.sim.robot import T_CAMERA_OPTICAL, RobotErrorParams, RobotParams, RobotRun
from shelfscan.sim.scene import ARRANGEMENTS, PICKING_ARRANGEMENTS, Cuboid, Scene, SceneParams, build_scene
from shelfscan.sim.sensor import DepthNoiseParams, SensorParams, apply_depth_noise, render_depth

MODES = ("ideal", "realistic")
DIRECTIONS = ("left", "right")  # left: towards the robot's left = the compartment's +x
RECORD_EPOCH_S = 1_700_000_000.0


@dataclass(frozen=True)
class DatasetSpec:
    name: str
    sensor: SensorParams
    recordings: tuple[tuple[str, str, str], ...]  # (mode, direction, arrangement)
    scene: SceneParams = field(default_factory=SceneParams)
    robot: RobotParams = field(default_factory=RobotParams)


def recording_name(mode: str, direction: str, arrangement: str) -> str:
    return f"{mode}_{direction}_{arrangement}"


# the handheld room (sim/handheld.py): one TUM RGB-D folder, not a set of bags
HANDHELD = "handheld"
HANDHELD_NAME = "handheld_room"

DATASETS = {
    "thesis": DatasetSpec(
        "thesis", SensorParams(), tuple((m, d, a) for m in MODES for d in DIRECTIONS for a in ARRANGEMENTS)
    ),
    # the detection arrangements at the thesis's sensor, ideal and realistic, scanned to the left
    "picking": DatasetSpec(
        "picking", SensorParams(), tuple((m, "left", a) for m in MODES for a in PICKING_ARRANGEMENTS)
    ),
    # 160x120 at 10 Hz: 48 small frames a recording, made in about a second.
    "smoke": DatasetSpec(
        "smoke",
        SensorParams(width=160, height=120, fx=131.25, fy=131.25, rate_hz=10.0),
        (
            ("ideal", "left", "2-boxes"),
            ("realistic", "left", "2-boxes"),
            ("ideal", "right", "4-stacks"),
            ("realistic", "right", "empty"),
        ),
    ),
}


def _seed(seed: int, *keys: str) -> np.random.Generator:
    """An independent stream per (seed, keys): every recording and scene draws its own errors."""
    words = [int.from_bytes(hashlib.sha256(k.encode()).digest()[:8], "little") for k in keys]
    return np.random.default_rng(np.random.SeedSequence([seed, *words]))


def _pose_yaml(stamp_ns: int, T: np.ndarray) -> dict:
    t, q = geometry.to_quat(T)
    return {
        "stamp": tum.format_stamp(stamp_ns),
        "position": [float(v) for v in t],
        "orientation_xyzw": [float(v) for v in q],
    }


def simulate_recording(
    out_dir: Path,
    spec: DatasetSpec,
    mode: str,
    direction: str,
    arrangement: str,
    *,
    seed: int = 0,
    fmt: str = "ros1",
    topics: Topics = Topics(),
) -> Path:
    """Write NAME.bag (or NAME/ for ROS 2), NAME.gt.tum and NAME.yaml; returns the YAML path."""
    name = recording_name(mode, direction, arrangement)
    out_dir.mkdir(parents=True, exist_ok=True)
    # ideal and realistic scans of one arrangement share the scene: the ideal Assisted projection is
    # the thesis's ground truth for the realistic one (§3.4)
    scene = build_scene(arrangement, spec.scene, _seed(seed, "scene", arrangement))
    rng = _seed(seed, name)
    errors = RobotErrorParams() if mode == "realistic" else RobotErrorParams.ideal()
    noise = DepthNoiseParams() if mode == "realistic" else None
    sp, rp = spec.scene, spec.robot
    pillar_centre = sp.width_m / 2 + sp.pillar_width_m / 2
    sign = 1.0 if direction == "left" else -1.0
    run = RobotRun(
        rp,
        errors,
        x_start_m=-sign * pillar_centre,
        x_end_m=sign * pillar_centre,
        front_y_m=sp.depth_m / 2,
        t0_s=RECORD_EPOCH_S,
        rng=rng,
    )
    camera = spec.sensor.camera
    n_images = int(math.floor(run.duration_s * spec.sensor.rate_hz + 1e-9)) + 1
    capture_s = run.t0_s + np.arange(n_images) / spec.sensor.rate_hz
    jitter_s = np.clip(rng.normal(0, errors.stamp_jitter_sigma_s, n_images), -3e-3, 3e-3)
    stamps_ns = np.round((capture_s + jitter_s) * 1e9).astype(np.int64)
    lo, hi, _ = scene.as_arrays()
    path = bag_path(out_dir / name, fmt)
    # written beside, then moved over any earlier recording: re-simulating replaces, and an
    # interrupted run leaves no half bag under the real name
    partial = path.with_name(path.name + ".partial")
    _remove(partial)
    truth = []
    tf_ns = lambda t: int(round(t * 1e9))  # noqa: E731
    with RecordingWriter(partial, fmt, topics) as writer:
        t_begin = run.t0_s - rp.lead_in_s
        t_stop = capture_s[-1] + rp.lead_out_s
        writer.write_tf(
            tf_ns(t_begin),
            [
                (rp.frame_map, rp.frame_shelf, run.T_map_shelf),
                (rp.frame_shelf, sp.frame_id, run.T_shelf_comp),
                (rp.frame_base, rp.frame_tower, run.T_base_tower),
                (rp.frame_lift, rp.frame_camera, run.T_lift_camera),
                (rp.frame_camera, rp.frame_optical, T_CAMERA_OPTICAL),
            ],
            static=True,
        )
        # dynamic tf: odometry and lift at tf_rate_hz, localisation at its own rate plus both sides of
        # every correction so the jump stays a jump under interpolation
        events = []
        for t in np.arange(t_begin, t_stop, 1.0 / rp.tf_rate_hz):
            events.append((t, "odom"))
        for t in np.arange(t_begin, t_stop, 1.0 / rp.localisation_rate_hz):
            events.append((t, "loc"))
        for tc in run.correction_times:
            if t_begin < tc < t_stop:
                events += [(tc - 1e-6, "loc"), (tc, "loc")]
        image_index = 0
        for t, kind in sorted(events):
            while image_index < n_images and capture_s[image_index] <= t:
                truth.append(
                    _write_image(
                        writer,
                        run,
                        scene,
                        spec.sensor,
                        camera,
                        noise,
                        rng,
                        lo,
                        hi,
                        rp,
                        capture_s[image_index],
                        int(stamps_ns[image_index]),
                    )
                )
                image_index += 1
            if kind == "odom":
                writer.write_tf(
                    tf_ns(t),
                    [
                        (rp.frame_odom, rp.frame_base, run.T_odom_base(t)),
                        (rp.frame_tower, rp.frame_lift, run.T_tower_lift()),
                    ],
                )
            else:
                writer.write_tf(tf_ns(t), [(rp.frame_map, rp.frame_odom, run.T_map_odom(t))])
        while image_index < n_images:
            truth.append(
                _write_image(
                    writer,
                    run,
                    scene,
                    spec.sensor,
                    camera,
                    noise,
                    rng,
                    lo,
                    hi,
                    rp,
                    capture_s[image_index],
                    int(stamps_ns[image_index]),
                )
            )
            image_index += 1
    _remove(path)
    os.replace(partial, path)
    true_poses = np.array(truth)
    tum.write_tum(out_dir / f"{name}.gt.tum", stamps_ns, true_poses)
    start_est = run.T_comp_optical_tf(stamps_ns[0] / 1e9)
    end_est = run.T_comp_optical_tf(stamps_ns[-1] / 1e9)
    meta = {
        "name": name,
        "dataset": spec.name,
        "mode": mode,
        "direction": direction,
        "arrangement": arrangement,
        "seed": seed,
        "bag": path.name,
        "ground_truth": f"{name}.gt.tum",
        "format": fmt,
        "topics": params_to_dict(topics),
        "frames": {"map": rp.frame_map, "optical": rp.frame_optical, "compartment": sp.frame_id},
        "images": n_images,
        "true_travel_m": float(np.linalg.norm(true_poses[-1, :3, 3] - true_poses[0, :3, 3])),
        "localisation_estimates": {
            "start": _pose_yaml(stamps_ns[0], start_est),
            "end": _pose_yaml(stamps_ns[-1], end_est),
        },
        "scene": {**params_to_dict(sp), "cuboids": [c.to_yaml() for c in scene.cuboids]},
        "sensor": params_to_dict(spec.sensor),
        "robot": params_to_dict(rp),
        "errors": {"robot": params_to_dict(errors), "depth": params_to_dict(noise) if noise else None},
        "compartments": [scene.compartment.to_yaml_entry()],
    }
    yaml_path = out_dir / f"{name}.yaml"
    yaml_path.write_text(yaml.safe_dump(meta, sort_keys=False))
    return yaml_path


def _remove(path: Path) -> None:
    """A ROS 1 bag is a file, a ROS 2 bag a folder."""
    if path.is_dir():
        shutil.rmtree(path)
    elif path.exists():
        path.unlink()


def _write_image(writer, run, scene, sensor, camera, noise, rng, lo, hi, rp, t_capture, stamp_ns):
    T_C_S = run.T_comp_optical_true(t_capture)
    depth, cos_incidence = render_depth(camera, T_C_S, lo, hi, sensor.max_range_m, scene.yaw_rad())
    if noise is not None:
        depth = apply_depth_noise(depth, cos_incidence, noise, rng)
    writer.write_depth(
        stamp_ns, rp.frame_optical, depth.astype(np.float32), encoding=sensor.encoding, record_ns=stamp_ns + 10_000_000
    )  # the driver publishes ~10 ms after capture
    writer.write_camera_info(stamp_ns, rp.frame_optical, camera, record_ns=stamp_ns + 10_000_000)
    return T_C_S


def simulate_dataset(
    out_dir: Path | str, dataset: str, *, seed: int = 0, fmt: str = "ros1", only: list[str] | None = None, progress=None
) -> list[Path]:
    if dataset == HANDHELD:
        from shelfscan.sim.handheld import simulate_handheld

        if fmt != "ros1":
            raise ConfigError(f"--format {fmt}: the {HANDHELD} set is a TUM RGB-D folder (no bag format to choose)")
        if only and HANDHELD_NAME not in only:
            return []
        written = [simulate_handheld(Path(out_dir) / HANDHELD_NAME, seed=seed)]
        if progress:
            progress(HANDHELD_NAME)
        return written
    spec = DATASETS[dataset]
    out_dir = Path(out_dir)
    written = []
    for mode, direction, arrangement in spec.recordings:
        name = recording_name(mode, direction, arrangement)
        if only and name not in only:
            continue
        written.append(simulate_recording(out_dir, spec, mode, direction, arrangement, seed=seed, fmt=fmt))
        if progress:
            progress(name)
    return written


def ensure_recordings(out_dir: Path | str, dataset: str, names: list[str] | None = None) -> list[str]:
    """Simulate those of the dataset's recordings (all of them, or `names`) that out_dir lacks;
    returns the names (the benchmarks' shared set-up)."""
    out_dir = Path(out_dir)
    names = names or [recording_name(*r) for r in DATASETS[dataset].recordings]
    missing = [n for n in names if not (out_dir / f"{n}.yaml").exists()]
    if missing:
        simulate_dataset(out_dir, dataset, only=missing)
    return names


def scene_from_yaml(meta: dict):
    """Rebuild the analytic Scene from a recording's YAML (for evaluation)."""
    scene_meta = dict(meta["scene"])
    cuboids = tuple(
        Cuboid(tuple(c["min"]), tuple(c["max"]), c["kind"], float(c.get("yaw_deg", 0.0)))
        for c in scene_meta.pop("cuboids")
    )
    names = {f.name for f in dataclasses.fields(SceneParams)}
    kwargs = {k: (tuple(v) if isinstance(v, list) else v) for k, v in scene_meta.items() if k in names}
    return Scene(SceneParams(**kwargs), meta["arrangement"], cuboids)
