"""An artificial localisation error for experiments (thesis Fig. 4.7): tf that drifts upwards."""

from __future__ import annotations

import numpy as np

from shelfscan.tf.buffer import TfBuffer


class DriftingTf:
    """Looks like a TfBuffer to the aggregator; every pose it gives is raised along the target frame's z
    (a compartment's z is up) by drift_z_m_per_s times the time since the first lookup's stamp."""

    def __init__(self, tf: TfBuffer, drift_z_m_per_s: float) -> None:
        self.tf = tf
        self.drift_z_m_per_s = float(drift_z_m_per_s)
        self._start_ns: int | None = None

    def lookup(self, target: str, source: str, stamp_ns: int) -> np.ndarray:
        T = self.tf.lookup(target, source, stamp_ns).copy()
        if self._start_ns is None:
            self._start_ns = stamp_ns
        T[2, 3] += self.drift_z_m_per_s * (stamp_ns - self._start_ns) * 1e-9
        return T
