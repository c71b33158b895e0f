"""Frozen parameter records and YAML loading: the one place the reconstruction defaults live."""

from __future__ import annotations

import dataclasses
import enum
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from shelfscan.errors import ConfigError, InputError


@dataclass(frozen=True)
class Compartment:
    """A compartment frame: origin at the centre, z up, y towards the front (the robot)."""

    frame_id: str
    width_m: float  # along x
    depth_m: float  # along y
    height_m: float  # along z

    @property
    def half_extents_m(self) -> tuple[float, float, float]:
        return (self.width_m / 2, self.depth_m / 2, self.height_m / 2)

    def to_yaml_entry(self) -> dict[str, Any]:
        return {"frame_id": self.frame_id, "size": [self.width_m, self.depth_m, self.height_m]}


class UpdateRule(str, enum.Enum):
    """Alg. 1's update function f."""

    BINARY = "binary"  # the thesis's f = 1: one point marks a voxel occupied
    HITS = "hits"  # probabilistic option: occupied once `min_hits` points fell into it


@dataclass(frozen=True)
class Topics:
    image: str = "/image_rect"
    camera_info: str = "/camera_info"
    tf: str = "/tf"
    tf_static: str = "/tf_static"


@dataclass(frozen=True, kw_only=True)
class AssistedParams:
    voxel_size_m: float = 0.004
    update: UpdateRule = UpdateRule.BINARY
    min_hits: int = 3  # only for UpdateRule.HITS
    # Refuse a voxel grid above this size before allocating it (uint16 hit counts per voxel).
    max_grid_bytes: int = 2 * 1024**3

    def __post_init__(self) -> None:
        if not (math.isfinite(self.voxel_size_m) and self.voxel_size_m > 0):
            raise ConfigError(f"voxel_size_m: must be a positive number of metres, got {self.voxel_size_m!r}")
        object.__setattr__(self, "update", UpdateRule(self.update))
        if self.min_hits < 1:
            raise ConfigError(f"min_hits: must be >= 1, got {self.min_hits!r}")


@dataclass(frozen=True, kw_only=True)
class ReplayOptions:
    """How a recording is read: which topics, which images."""

    topics: Topics = field(default_factory=Topics)
    downsample: int = 1  # keep every N-th image (thesis §3.3)

    def __post_init__(self) -> None:
        if self.downsample < 1:
            raise ConfigError(f"downsample: must be >= 1, got {self.downsample!r}")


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


def _positive_float(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
        raise InputError(f"{where}: expected a positive number of metres, got {value!r}")
    return float(value)


def parse_compartments(data: Any, source: str) -> list[Compartment]:
    """Validate the `compartments:` list (fixed format, thesis §3) and name the bad field."""
    if not isinstance(data, Mapping) or "compartments" not in data:
        raise InputError(f"{source}: missing top-level key 'compartments'")
    entries = data["compartments"]
    if not isinstance(entries, list) or not entries:
        raise InputError(f"{source}: 'compartments' must be a non-empty list")
    compartments = []
    seen = set()
    for n, entry in enumerate(entries):
        where = f"{source}: compartments[{n}]"
        if not isinstance(entry, Mapping):
            raise InputError(f"{where}: expected a mapping with 'frame_id' and 'size'")
        frame_id = entry.get("frame_id")
        if not isinstance(frame_id, str) or not frame_id.strip():
            raise InputError(f"{where}.frame_id: expected a non-empty frame name, got {frame_id!r}")
        frame_id = frame_id.lstrip("/")
        if frame_id in seen:
            raise InputError(f"{where}.frame_id: '{frame_id}' is listed twice")
        seen.add(frame_id)
        size = entry.get("size")
        if not isinstance(size, list) or len(size) != 3:
            raise InputError(f"{where}.size: expected [width, depth, height] in metres, got {size!r}")
        width, depth, height = (_positive_float(v, f"{where}.size[{i}]") for i, v in enumerate(size))
        compartments.append(Compartment(frame_id, width, depth, height))
    return compartments


def load_yaml(path: Path | str) -> Any:
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as err:
        raise InputError(f"{path}: cannot read ({err.strerror or err})") from err
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        at = f" at line {mark.line + 1}" if mark is not None else ""
        raise InputError(f"{path}: not valid YAML{at}") from err


def load_compartments(path: Path | str) -> list[Compartment]:
    return parse_compartments(load_yaml(path), str(path))
