"""Compartments: the boxes in the tf tree whose front-side maps shelfscan builds (thesis §2.1, §3).

A compartment frame C has its origin at the compartment's centre, z up, y towards the front (the
robot), x completing a right-handed frame (towards the robot's left).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from shelfscan.errors import InputError
from shelfscan.files import load_yaml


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


def _positive_float(value: Any, where: str) -> float:
    if isinstance(value, str):  # YAML 1.1 reads 1e-9 (no dot) as a string
        try:
            value = float(value)
        except ValueError:
            pass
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


def load_compartments(path: Path | str) -> list[Compartment]:
    return parse_compartments(load_yaml(path), str(path))
