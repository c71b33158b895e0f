"""Parameter grids of the sweep (thesis §3.3): recordings x approaches x parameter values.

A grid is a mapping (built in, or a YAML file of the same shape):

    downsample: [1, 2, 4, 8]
    tf_drift_z_m_per_s: [0.0]       # optional: Fig. 4.7's artificial tf drift (ReplayOptions)
    recordings: all                 # or a list of recording names
    approaches:
      assisted: {voxel_size_m: [0.002, 0.003, 0.004, 0.005]}
      kinfu:    {voxel_size_m: [...], icp_iterations: [[5, 3, 2], [10, 6, 4]], raycast_step_factor: [0.25]}

Every approach registered in shelfscan.recon.approaches.APPROACHES can appear; each listed parameter is
an axis, every other parameter keeps its default.
"""

from __future__ import annotations

import hashlib
import itertools
import json
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from shelfscan import code_version
from shelfscan.config import ReplayOptions, make_params, params_to_dict
from shelfscan.errors import ConfigError
from shelfscan.files import load_yaml
from shelfscan.recon.approaches import approach
from shelfscan.sweep.thesis_tables import AXIS_VALUES

VOXELS = AXIS_VALUES["voxel"]
GRIDS: dict[str, dict] = {
    # 448 Assisted + 1792 KinectFusion runs on the 28 recordings (thesis §3.3), on the axes of its tables
    "thesis": {
        "downsample": AXIS_VALUES["downsample"],
        "recordings": "all",
        "approaches": {
            # the thesis's Alg. 1 (f = 1) and its map, quantised to whole voxels (eq. 2.13)
            "assisted": {"voxel_size_m": VOXELS, "update": ["binary"], "front_map": ["quantised"]},
            "kinfu": {
                "voxel_size_m": VOXELS,
                "icp_iterations": AXIS_VALUES["iterations"],
                "raycast_step_factor": [0.25],
                # the thesis's KinectFusion: tf for the first pose only, no recovery from it, ICP from the last pose
                "recover": [False],
                "predict_rotation": [False],
                "front_map": ["quantised"],
            },
        },
    },
    # the report's whole story: the thesis grid as it is, plus Fused (ours, its sub-voxel map) on the
    # same voxel and downsampling axes, so every table and figure shows it beside the thesis's two
    "thesis-fused": {},  # filled below from "thesis"
    # Fig. 4.7: the same recordings with a constant upward drift injected into tf (0 to ~19 cm over a
    # 4.8 s scan at 0.3 m/s), on an empty, a sparse and a full realistic recording, every approach at 4 mm
    "drift": {
        "downsample": [1],
        "tf_drift_z_m_per_s": [0.0, 0.005, 0.01, 0.02, 0.04],
        "recordings": ["realistic_left_empty", "realistic_left_2-boxes", "realistic_right_4-stacks"],
        "approaches": {
            "assisted": {"voxel_size_m": [0.004], "update": ["binary"], "front_map": ["quantised"]},
            # Fig. 4.7's KinectFusion never reads tf again (and tracks from the last pose, as the thesis's)
            "kinfu": {
                "voxel_size_m": [0.004],
                "recover": [False],
                "predict_rotation": [False],
                "front_map": ["quantised"],
            },
            "fused": {"voxel_size_m": [0.004]},
        },
    },
    # the Fused approach's acceptance runs (issue #6): every recording, beside both Assisted update rules
    "fused": {
        "downsample": [1],
        "recordings": "all",
        "approaches": {
            "assisted": {"voxel_size_m": [0.004], "update": ["binary", "hits"]},
            "fused": {"voxel_size_m": [0.004]},
        },
    },
    # small enough for tests on the smoke data set
    "smoke": {
        "downsample": [1, 2],
        "recordings": "all",
        "approaches": {
            "assisted": {"voxel_size_m": [0.01], "update": ["binary"]},
            "kinfu": {"voxel_size_m": [0.01], "icp_iterations": [[5, 3, 2], [10, 6, 4]]},
        },
    },
}


GRIDS["thesis-fused"] = {
    **GRIDS["thesis"],
    "approaches": {**GRIDS["thesis"]["approaches"], "fused": {"voxel_size_m": VOXELS}},
}


@dataclass(frozen=True)
class RunSpec:
    recording: str  # NAME of NAME.yaml / NAME.bag in the dataset folder
    approach: str
    params: tuple[tuple[str, Any], ...]  # the grid's axes only, sorted; the rest are defaults
    downsample: int
    tf_drift_z_m_per_s: float = 0.0

    @property
    def key(self) -> str:
        """Unique over recording + approach + parameters + replay options + code version."""
        fields = [self.recording, self.approach, list(self.params), self.downsample, code_version()]
        if self.tf_drift_z_m_per_s:  # runs without drift keep the keys they had before the axis existed
            fields.append(self.tf_drift_z_m_per_s)
        return hashlib.sha256(json.dumps(fields).encode()).hexdigest()[:20]

    def replay_options(self) -> ReplayOptions:
        return ReplayOptions(downsample=self.downsample, tf_drift_z_m_per_s=self.tf_drift_z_m_per_s)

    def make_params(self):
        return make_params(approach(self.approach).params_type, dict(self.params), f"grid: approaches.{self.approach}")

    def params_dict(self) -> dict:
        return params_to_dict(self.make_params())


def load_grid(grid: str | Path) -> dict:
    if str(grid) in GRIDS:
        return GRIDS[str(grid)]
    data = load_yaml(grid)
    if not isinstance(data, Mapping) or not isinstance(data.get("approaches"), Mapping):
        raise ConfigError(f"{grid}: a grid needs an 'approaches' mapping (see shelfscan.sweep.grid)")
    return dict(data)


def _tuple(value):
    return tuple(value) if isinstance(value, list) else value


def _axis(values, where: str, kind=None) -> list:
    """A grid axis: a non-empty list of values (of kind, where given), else a ConfigError naming it."""
    if not isinstance(values, list) or not values:
        raise ConfigError(f"grid: {where}: expected a non-empty list of values, got {values!r}")
    if kind is None:
        return values
    out = []
    for value in values:
        whole = kind is int and isinstance(value, float) and value.is_integer()
        if (
            isinstance(value, bool)
            or not isinstance(value, (int, float))
            or (kind is int and not (isinstance(value, int) or whole))
        ):
            raise ConfigError(f"grid: {where}: expected {'whole ' if kind is int else ''}numbers, got {value!r}")
        out.append(kind(value))
    return out


def expand(grid: Mapping, recordings: list[str]) -> list[RunSpec]:
    """Every run of the grid over the given recordings (a grid's list, if any, selects among them)."""
    chosen = grid.get("recordings", "all")
    if chosen != "all":
        if not isinstance(chosen, list) or not all(isinstance(r, str) for r in chosen):
            raise ConfigError(f"grid: recordings: expected 'all' or a list of recording names, got {chosen!r}")
        unknown = sorted(set(chosen) - set(recordings))
        if unknown:
            raise ConfigError(f"grid: recordings: '{unknown[0]}' is not in the dataset")
        recordings = [r for r in recordings if r in chosen]
    downsamples = _axis(grid.get("downsample", [1]), "downsample", int)
    drifts = _axis(grid.get("tf_drift_z_m_per_s", [0.0]), "tf_drift_z_m_per_s", float)
    runs = []
    for name, axes in grid["approaches"].items():
        approach(name)  # unknown approach -> ConfigError naming it
        if axes is not None and not isinstance(axes, Mapping):
            raise ConfigError(f"grid: approaches.{name}: expected a mapping of parameter axes, got {axes!r}")
        axes = {n: _axis(values, f"approaches.{name}.{n}") for n, values in (axes or {}).items()}
        names = sorted(axes)
        for values in itertools.product(*(axes[n] for n in names)):
            params = tuple((n, _tuple(v)) for n, v in zip(names, values))
            for recording, downsample, drift in itertools.product(recordings, downsamples, drifts):
                spec = RunSpec(recording, name, params, downsample, drift)
                spec.make_params()  # a bad value fails here, before any run starts
                spec.replay_options()
                runs.append(spec)
    return runs
