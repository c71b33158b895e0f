"""The approaches, registered once: name -> (parameter record, model class). A new approach is a
model (base.Model) and a parameter record in shelfscan.config, registered here and nowhere else."""

from __future__ import annotations

from dataclasses import dataclass

from shelfscan.config import AssistedParams, FusedParams, KinfuParams
from shelfscan.errors import ConfigError
from shelfscan.recon.approaches.assisted import AssistedModel
from shelfscan.recon.approaches.fused import FusedModel
from shelfscan.recon.approaches.kinfu import KinfuModel


@dataclass(frozen=True)
class Approach:
    name: str
    params_type: type
    model_type: type
    summary: str  # one line for --help and the report

    @property
    def bounded_params(self) -> tuple[str, ...]:
        """The parameters whose values its runs can share frames across (none: every run alone)."""
        return self.model_type.bounded_params


APPROACHES: dict[str, Approach] = {a.name: a for a in (
    Approach("assisted", AssistedParams, AssistedModel, "tf poses + occupancy voxels (thesis Alg. 1-2)"),
    Approach("kinfu", KinfuParams, KinfuModel, "KinectFusion: TSDF + ICP, tf for the first pose only"),
    Approach("fused", FusedParams, FusedModel, "depth alignment with tf as the prior where the shelf cannot constrain it"),
)}


def approach(name: str) -> Approach:
    try:
        return APPROACHES[name]
    except KeyError:
        raise ConfigError(f"approach: unknown '{name}' (available: {', '.join(APPROACHES)})") from None
