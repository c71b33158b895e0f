"""Frozen parameter records and YAML loading: the one place the reconstruction defaults live."""

from __future__ import annotations

import dataclasses
import enum
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar

import yaml

from shelfscan.errors import ConfigError


def check_ranges(record) -> None:
    """Every field named in the record's RANGES lies in its interval ("(0, 1]", "[1, 255]", ...;
    a tuple's every element), else a ConfigError naming the field and its range."""
    for name, interval in type(record).RANGES.items():
        value = getattr(record, name)
        for item in value if isinstance(value, tuple) else (value,):
            if not in_interval(item, interval):
                raise ConfigError(f"{name}: must be in {interval}, got {value!r}")


def range_max(record, name: str) -> float:
    """The upper end of a parameter's range (RANGES)."""
    return float(type(record).RANGES[name][1:-1].split(",")[1])


def in_interval(value, interval: str) -> bool:
    lo_text, hi_text = interval[1:-1].split(",")
    lo, hi = float(lo_text), float(hi_text)
    if isinstance(value, bool) or not isinstance(value, (int, float)) or math.isnan(value):
        return False
    above = value > lo if interval[0] == "(" else value >= lo
    below = value < hi if interval[-1] == ")" else value <= hi
    return above and below


class UpdateRule(enum.StrEnum):
    """Alg. 1's update function f."""

    BINARY = "binary"  # the thesis's f = 1: one point marks a voxel occupied
    HITS = "hits"  # probabilistic option: occupied once `min_hits` points fell into it


class ProjectionMethod(enum.StrEnum):
    """How a TSDF model becomes eq. 2.13's array."""

    DIRECT = "direct"  # orthographic march through the TSDF from the front side
    POINTS = "points"  # thesis Alg. 3 over the extracted surface points


class FrontMap(enum.StrEnum):
    """What eq. 2.13's array holds in a cell with a surface."""

    # the distance from the front side back to where the surface is (the mean of the points in the
    # first occupied voxel; a TSDF's interpolated zero crossing): fronts closer than a voxel apart
    # stay apart, so the detector parts boxes stacked a millimetre or two behind each other
    SUBVOXEL = "subvoxel"
    QUANTISED = "quantised"  # the thesis's v * (j_max - j) of the voxel holding it (the thesis grids)


@dataclass(frozen=True)
class Topics:
    image: str = "/image_rect"
    camera_info: str = "/camera_info"
    tf: str = "/tf"
    tf_static: str = "/tf_static"


@dataclass(frozen=True, kw_only=True)
class AssistedParams:
    voxel_size_m: float = 0.004
    # hits: a voxel needs min_hits points, which keeps single noisy returns out (the thesis's f = 1,
    # BINARY, is what the thesis grids and the mismatch reference run)
    update: UpdateRule = UpdateRule.HITS
    min_hits: int = 3  # only for UpdateRule.HITS
    front_map: FrontMap = FrontMap.SUBVOXEL  # sub-voxel: a float32 sum of y per voxel besides the counts
    # Refuse a voxel grid above this size before allocating it (uint16 hit counts per voxel).
    max_grid_bytes: int = 2 * 1024**3

    RANGES: ClassVar[dict[str, str]] = {
        "voxel_size_m": "(0, 1]",
        "min_hits": "[1, 65535]",
        "max_grid_bytes": "[1, 1099511627776]",
    }

    def __post_init__(self) -> None:
        check_ranges(self)
        object.__setattr__(self, "update", UpdateRule(self.update))
        object.__setattr__(self, "front_map", FrontMap(self.front_map))


RAYCAST_RANGE_M = 10.0  # the farthest a TSDF model is raycast (a Kinect-class camera sees less)


@dataclass(frozen=True, kw_only=True)
class TsdfParams:
    """What the TSDF approaches (KinectFusion, Fused) share; defaults as OpenCV's
    kinfu::Params::defaultParams where it has the parameter."""

    voxel_size_m: float = 0.004
    truncation_voxels: float = 7.0  # truncation distance = 7 voxels
    # Voxels are updated up to this share of the truncation distance behind the surface
    # (KinectFusion and OpenCV: 1, symmetric)
    truncation_behind_fraction: float = 1.0
    max_weight: int = 64
    raycast_step_factor: float = 0.25  # raycast step = truncation distance x factor
    icp_iterations: tuple[int, ...] = (10, 5, 4)  # per pyramid level, fine -> coarse (3 levels)
    icp_distance_threshold_m: float = 0.1
    icp_angle_threshold_deg: float = 30.0
    # weight each ICP residual by the Kinect's axial noise at its depth, (sigma(1 m) / sigma(z))^2
    # (Nguyen et al. 2012; tracking.icp.axial_noise_m): on for TUM folders (run.TUM_PARAM_DEFAULTS),
    # off for shelf scans, whose near boards it weights 2.4x (bench/results/tum-ablation.md)
    icp_noise_weights: bool = False
    huber_delta_m: float = 0.0  # robust (Huber) weights on the ICP residuals beyond this; 0 = off
    bilateral_kernel_size: int = 7
    bilateral_sigma_depth_m: float = 0.04
    bilateral_sigma_spatial_px: float = 4.5
    # drop depth beyond this (0 keeps all): a Kinect-class camera's returns beyond 3 m are mostly noise
    # at 1 cm voxels (as Open3D's pipeline's depth_max); a shelf scan never sees that far
    depth_truncation_m: float = 3.0
    volume_margin_m: float = 0.10  # around the compartment, so boards, back panel and pillars are modelled
    # Also update the seen blocks a ray crosses in front of its surface, as a dense volume (OpenCV's)
    # updates every voxel in view; without it a spurious surface (flying pixels) in a block no later
    # surface band reaches stays for good; lower mismatch, same ATE (bench/results/design-measurements.md)
    free_space_carving: bool = True
    # The model is raycast at every model_stride-th pixel for tracking (1 = every pixel, as KinFu on a
    # GPU); 4 costs a sixteenth and ICP associates each frame pixel with its 4x4 block's ray: on
    # planar shelf surfaces the point-to-plane residual is the same (bench/results/design-measurements.md).
    model_stride: int = 4
    projection: ProjectionMethod = ProjectionMethod.DIRECT
    front_map: FrontMap = FrontMap.SUBVOXEL
    # a level's iterations stop early once an update moves less than this (m and rad): 0.3 mm and
    # 0.017 deg are far below voxel and sensor noise, and the update is applied before stopping;
    # the same ATE as smaller thresholds in half the iterations (bench/results/design-measurements.md)
    icp_convergence: float = 3e-4
    # ... and once an update undoes the one before to within icp_convergence, taking half of it: the
    # projective association then flips between two sets and the pose between two states, one update
    # apart, until the iterations run out (seen on ideal scans at the finest level: +-7e-4 ten times)
    icp_stop_on_cycle: bool = True
    # tracking failure: too few correspondences, a (near) singular system, an implausible jump
    min_inlier_fraction: float = 0.05  # of the finest level's pixels with a normal
    min_eigenvalue_ratio: float = 1e-12
    max_jump_m: float = 0.10
    max_jump_deg: float = 15.0
    max_grid_bytes: int = 2 * 1024**3

    # every parameter's range, checked before any work (a tuple's every element)
    RANGES: ClassVar[dict[str, str]] = {
        "voxel_size_m": "(0, 1]",
        "truncation_voxels": "[1, 100]",
        "truncation_behind_fraction": "(0, 1]",
        "max_weight": "[1, 255]",
        "raycast_step_factor": "(0, 1]",
        "icp_iterations": "[0, 1000]",
        "icp_distance_threshold_m": "(0, 10]",
        "icp_angle_threshold_deg": "(0, 180]",
        "huber_delta_m": "[0, 10]",
        "bilateral_kernel_size": "[1, 31]",
        "bilateral_sigma_depth_m": "(0, 10]",
        "bilateral_sigma_spatial_px": "(0, 100]",
        "depth_truncation_m": "[0, 100]",
        "volume_margin_m": "[0, 10]",
        "model_stride": "[1, 16]",
        "icp_convergence": "(0, 1]",
        "min_inlier_fraction": "[0, 1]",
        "min_eigenvalue_ratio": "[0, 1)",
        "max_jump_m": "(0, 100]",
        "max_jump_deg": "(0, 180]",
        "max_grid_bytes": "[1, 1099511627776]",
    }
    MAX_PYRAMID_LEVELS: ClassVar[int] = 5  # a 640x480 image's fifth level is 40x30 pixels

    def __post_init__(self) -> None:
        if isinstance(self.icp_iterations, (int, float, str)) or not all(
            isinstance(n, int) and not isinstance(n, bool) for n in self.icp_iterations
        ):
            raise ConfigError(
                f"icp_iterations: expected whole counts per level (fine -> coarse), got {self.icp_iterations!r}"
            )
        object.__setattr__(self, "icp_iterations", tuple(self.icp_iterations))
        if not 1 <= len(self.icp_iterations) <= self.MAX_PYRAMID_LEVELS:
            raise ConfigError(
                f"icp_iterations: expected 1 to {self.MAX_PYRAMID_LEVELS} levels, got {self.icp_iterations!r}"
            )
        check_ranges(self)
        object.__setattr__(self, "projection", ProjectionMethod(self.projection))
        object.__setattr__(self, "front_map", FrontMap(self.front_map))
        if self.bilateral_kernel_size % 2 == 0:
            raise ConfigError(f"bilateral_kernel_size: must be odd, got {self.bilateral_kernel_size}")

    @property
    def pyramid_levels(self) -> int:
        return len(self.icp_iterations)

    @property
    def truncation_distance_m(self) -> float:
        return self.truncation_voxels * self.voxel_size_m

    @property
    def correspondence_reach_m(self) -> float:
        """The farthest a model point may lie from a frame point it is matched with."""
        return self.icp_distance_threshold_m

    @property
    def model_range_m(self) -> float:
        """How far the model is raycast for tracking: past the depth kept by more than a match can
        reach, no model point can match a frame point (RAYCAST_RANGE_M without a depth limit)."""
        if self.depth_truncation_m <= 0:
            return RAYCAST_RANGE_M
        return min(RAYCAST_RANGE_M, self.depth_truncation_m + self.correspondence_reach_m)


@dataclass(frozen=True, kw_only=True)
class KinfuParams(TsdfParams):
    """KinectFusion (Newcombe et al. 2011), with recovery after lost frames (tracking.icp.recover_kinfu)."""

    # After a lost frame the next ones are tracked again with a widened search, from tf's pose where
    # the recording has tf, else from the last good pose; a pose is integrated only once verified.
    recover: bool = True
    # Track from the last pose turned on by the rotation between the last two frames (constant angular
    # velocity, scaled by the frame intervals): a handheld camera turning 2 deg a frame starts ICP that
    # much off, 10 cm at 3 m, where ICP can settle on a wrong pose. Translation is not predicted: along
    # a direction the depth cannot fix ICP keeps its start, so a predicted error there would be carried
    # on frame after frame (bench/results/design-measurements.md)
    predict_rotation: bool = True
    recovery_iteration_factor: int = 3  # each level's ICP iterations x this
    recovery_distance_threshold_m: float = 0.3
    recovery_angle_threshold_deg: float = 45.0
    # verification: this share of the finest level's pixels with a normal must correspond (tracking
    # itself needs min_inlier_fraction), and ordinary tracking from the pose found must stay put
    recovery_min_inlier_fraction: float = 0.25

    RANGES: ClassVar[dict[str, str]] = {
        **TsdfParams.RANGES,
        "recovery_iteration_factor": "[1, 100]",
        "recovery_distance_threshold_m": "(0, 10]",
        "recovery_angle_threshold_deg": "(0, 180]",
        "recovery_min_inlier_fraction": "[0, 1]",
    }

    @property
    def correspondence_reach_m(self) -> float:
        """The normal search's reach, or the recovery's where it is wider."""
        return max(self.icp_distance_threshold_m, self.recovery_distance_threshold_m if self.recover else 0.0)


@dataclass(frozen=True, kw_only=True)
class FusedParams(TsdfParams):
    """Fused: KinectFusion's parts, with the tf/odometry increment as a prior and as the fallback in
    the directions the depth cannot constrain (solution remapping, Zhang, Kaess & Singh 2016)."""

    # Expected error of the tf increment between two images, 1 sigma: a share of the distance
    # travelled plus a rate (localisation corrections arrive as jumps), with a floor.
    odom_sigma_per_m: float = 0.02
    odom_sigma_m_per_s: float = 0.004
    odom_sigma_floor_m: float = 0.0005
    odom_sigma_deg_per_m: float = 0.5
    odom_sigma_deg_per_s: float = 2.0  # tower sway turns the sensor at up to ~2 deg/s, unseen by tf
    odom_sigma_floor_deg: float = 0.02
    # The depth's information: residual noise, and how many independent points one image is worth
    # (neighbouring correspondences share their errors; counting 10^5 of them as independent would
    # make the depth's noise look like information along the shelf).
    icp_sigma_m: float = 0.003
    icp_effective_points: float = 1000.0
    # A direction is degenerate when the depth's information along it is below this many times the
    # prior's: there the prior's value is taken instead of the ICP solution.
    degeneracy_factor: float = 0.1
    # ... and a translation axis is degenerate where less than this share of the model's surface in
    # view faces along it (normal within ~32 deg): well above an empty compartment's share between the
    # pillars, well below a view with a pillar's or a box's side in it (bench/results/design-measurements.md)
    facing_min_fraction: float = 0.01
    # Optional motion model of this robot: the sensor moves in the shelf's vertical plane, so between
    # two frames it neither turns nor moves across the shelf but for the tower sway (1 sigma rates);
    # fused with the tf increment's prior. Off by default: it left the true ATE as it was and raised
    # the mismatch a little (bench/results/design-measurements.md): the depth already pins turns and
    # the distance to the shelf; the model only adds sway-sized doubt to tf's increment.
    plane_motion_prior: bool = False
    plane_sigma_deg_per_s: float = 2.0
    plane_sigma_m_per_s: float = 0.01
    huber_delta_m: float = 0.01  # robust weights against flying pixels and missing returns; 0 = off
    # The plain convergence test only: Fused's measured numbers (bench/results/fused-thesis.md) were
    # taken without KinectFusion's cycle stop, which is not yet measured with the prior's ICP.
    icp_stop_on_cycle: bool = False
    use_prior: bool = True  # ablation switches
    degeneracy_handling: bool = True
    reanchor: bool = True  # place the model by every frame's tf (their mean offset), not the first's alone
    # ... except along an axis where tf's offset from the tracked poses trends by more than this
    # over the scan: there tf is drifting and the first frame's offset is kept
    reanchor_max_trend_m: float = 0.01
    # Half the band behind the surface: a box's corner lies behind the box in oblique views, and a
    # full-depth negative band there outvotes the views that see past it, so the projection grew
    # every box by 1-3 cells; half trades a little ATE for a third less mismatch (bench/results/design-measurements.md)
    truncation_behind_fraction: float = 0.5
    # The compartment's own faces as the absolute reference: after re-anchoring, the model is moved
    # so that its pillar faces, back panel, floor and ceiling lie where the compartment says they are
    # (x = +-width/2, y = -depth/2, z = +-height/2). Surface points within the window of a face,
    # normal facing into the compartment, vote per axis (median); an axis with fewer votes keeps
    # the tf anchor. Assumes the compartment definition matches the shelf to a millimetre.
    structure_anchor: bool = True
    structure_window_m: float = 0.015
    structure_min_points: int = 200
    # ... weighted, per axis, by the share of frames whose depth constrained that axis (the rest of the
    # weight stays with tf's mean): in an empty compartment the pillars fix only the frames seeing them
    structure_weight_by_constraint: bool = True
    # A projection cell the scan never observed shows the empty compartment: its boards and pillars
    # (distance 0) in the outermost rows and columns, the back panel elsewhere
    structure_prior: bool = True

    RANGES: ClassVar[dict[str, str]] = {
        **TsdfParams.RANGES,
        "odom_sigma_per_m": "[0, 10]",
        "odom_sigma_m_per_s": "[0, 10]",
        "odom_sigma_floor_m": "(0, 1]",
        "odom_sigma_deg_per_m": "[0, 360]",
        "odom_sigma_deg_per_s": "[0, 360]",
        "odom_sigma_floor_deg": "(0, 90]",
        "icp_sigma_m": "(0, 1]",
        "icp_effective_points": "(0, 1000000000]",
        "degeneracy_factor": "[0, 1000000]",
        "facing_min_fraction": "[0, 1]",
        "plane_sigma_deg_per_s": "(0, 360]",
        "plane_sigma_m_per_s": "(0, 10]",
        "reanchor_max_trend_m": "[0, 100]",
        "structure_window_m": "(0, 1]",
        "structure_min_points": "[1, 1000000000]",
    }


@dataclass(frozen=True, kw_only=True)
class ReplayOptions:
    """How a recording is read: which topics, which images, and any error injected into its tf."""

    topics: Topics = field(default_factory=Topics)
    downsample: int = 1  # keep every N-th image (thesis §3.3)
    # Fig. 4.7's experiment: every tf pose of the sensor in a compartment is moved up by this rate
    # times the time since the first image, as a localisation drifting in z would (0 = off)
    tf_drift_z_m_per_s: float = 0.0

    RANGES: ClassVar[dict[str, str]] = {"downsample": "[1, 100000]", "tf_drift_z_m_per_s": "[-10, 10]"}

    def __post_init__(self) -> None:
        check_ranges(self)


@dataclass(frozen=True, kw_only=True)
class DetectParams:
    """The box detector on a compartment's front-side map (detection/boxes.py)."""

    # neighbouring cells further apart in depth than this (and at least 2 voxels, the map's own
    # quantisation) belong to different surfaces
    depth_step_m: float = 0.01
    # cells this close to the back panel (or beyond: nothing seen) are background
    back_margin_m: float = 0.03
    # cells this close to the front side that touch the map's border are boards or pillars
    structure_depth_m: float = 0.005
    # on a sub-voxel map, fronts this far apart in depth are different boxes when their bands are
    # flat to subvoxel_flat_m (fronts 2 mm apart part, flush fronts stay one region)
    subvoxel_step_m: float = 0.0012
    subvoxel_flat_m: float = 0.0006
    min_face_m: float = 0.03  # a face narrower or lower than this is noise
    min_fill: float = 0.5  # share of its bounding box a face's cells must cover
    pick_tolerance_m: float = 0.010  # scoring: a pick point within this in x, z and depth is pickable

    RANGES: ClassVar[dict[str, str]] = {
        "depth_step_m": "(0, 1]",
        "back_margin_m": "[0, 1]",
        "structure_depth_m": "[0, 1]",
        "subvoxel_step_m": "(0, 1]",
        "subvoxel_flat_m": "(0, 1]",
        "min_face_m": "(0, 10]",
        "min_fill": "(0, 1]",
        "pick_tolerance_m": "(0, 1]",
    }

    def __post_init__(self) -> None:
        check_ranges(self)


def make_params(cls, values: Any, where: str):
    """A parameter record from a mapping (YAML, ROS parameters, --set), naming any bad field."""
    if values is None:
        return cls()
    if not isinstance(values, Mapping):
        raise ConfigError(f"{where}: expected a mapping of {cls.__name__} fields")
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - names)
    if unknown:
        raise ConfigError(f"{where}.{unknown[0]}: unknown field (known: {', '.join(sorted(names))})")
    values = dict(values)
    for f in dataclasses.fields(cls):
        if f.name not in values:
            continue
        value = values[f.name]
        if isinstance(value, str) and "tuple" in str(f.type) and "," in value:
            values[f.name] = tuple(yaml.safe_load(v) for v in value.split(","))  # "10,5,4"
        elif str(f.type) in ("float", "int", "bool"):
            values[f.name] = _scalar(value, str(f.type), f"{where}.{f.name}")
    try:
        return cls(**values)
    except ConfigError:
        raise
    except (TypeError, ValueError) as err:
        raise ConfigError(f"{where}: {err}") from err


def _scalar(value: Any, kind: str, where: str):
    """A float/int/bool field's value; YAML 1.1 reads 3e-4 (no dot) as a string, so numbers in
    strings are accepted."""
    if kind == "bool":
        if isinstance(value, bool):
            return value
        raise ConfigError(f"{where}: expected true or false, got {value!r}")
    if isinstance(value, str):
        try:
            value = float(value)
        except ValueError:
            raise ConfigError(f"{where}: expected a number, got {value!r}") from None
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"{where}: expected a number, got {value!r}")
    if kind == "int":
        if value != int(value):
            raise ConfigError(f"{where}: expected a whole number, got {value!r}")
        return int(value)
    return float(value)


def params_to_dict(params: Any) -> dict[str, Any]:
    """A JSON/YAML-friendly view of a parameter record (enums as their values)."""
    out = {}
    for f in dataclasses.fields(params):
        value = getattr(params, f.name)
        if dataclasses.is_dataclass(value):
            value = params_to_dict(value)
        elif isinstance(value, enum.Enum):
            value = value.value
        out[f.name] = value
    return out
