"""The approaches, registered once: name -> (parameter record, model class). A new approach is a
model (base.Model) and a parameter record in shelfscan.config, registered here and nowhere else."""

from __future__ import annotations

from dataclasses import dataclass

from shelfscan.config import AssistedParams, FusedParams, KinfuParams
from shelfscan.errors import ConfigError
from shelfscan.recon.approaches.assisted import AssistedModel
from shelfscan.recon.approaches.fused import FusedModel
from shelfscan.recon.approaches.kinfu import KinfuModel


@dataclass(frozen=True, kw_only=True)
class Approach:
    name: str
    params_type: type
    model_type: type
    summary: str  # one line for --help and the report
    # tf gives its first pose only: it runs on a recording without tf (a TUM RGB-D folder)
    first_pose_only: bool
    # a run's rough cost on one core, cost_s = run_s + run_s_mm2 / v^2 + frames (frame_s + frame_s_mm2 / v^2)
    # with v the voxel in mm: a least-squares fit to the whole thesis grid on a 2-core machine (2240
    # runs, median error 10 %); it only orders the sweep's queue and weighs its ETA
    cost: tuple[float, float, float, float]

    @property
    def bounded_params(self) -> tuple[str, ...]:
        """The parameters whose values its runs can share frames across (none: every run alone)."""
        return self.model_type.bounded_params


APPROACHES: dict[str, Approach] = {
    a.name: a
    for a in (
        Approach(
            name="assisted",
            params_type=AssistedParams,
            model_type=AssistedModel,
            summary="tf poses + occupancy voxels (thesis Alg. 1-2)",
            first_pose_only=False,
            cost=(0.25, 0.0, 0.0035, 0.0),
        ),
        Approach(
            name="kinfu",
            params_type=KinfuParams,
            model_type=KinfuModel,
            summary="KinectFusion: TSDF + ICP, tf for the first pose only",
            first_pose_only=True,
            cost=(0.4, 5.7, 0.034, 0.22),
        ),
        Approach(
            name="fused",
            params_type=FusedParams,
            model_type=FusedModel,
            summary="depth alignment with tf as the prior where the shelf cannot constrain it",
            first_pose_only=False,
            cost=(0.4, 5.7, 0.034, 0.22),
        ),
    )
}


def approach(name: str) -> Approach:
    try:
        return APPROACHES[name]
    except KeyError:
        raise ConfigError(f"approach: unknown '{name}' (available: {', '.join(APPROACHES)})") from None
