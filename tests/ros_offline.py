"""What a node's replies are compared with: the offline model of the same bag, whole or after its
first N images (both node test modules)."""

from pathlib import Path

import numpy as np

from shelfscan.aggregator import SceneAggregator
from shelfscan.compartment import load_compartments
from shelfscan.io.bag import BagRecording
from shelfscan.replay import replay
from shelfscan.tf import TfBuffer

FRAME = "shelf_1_c2"


def offline_state(bag: Path, recording_yaml: Path, approach: str, params):
    """The compartment's state after `shelfscan reconstruct`'s replay of the whole bag."""
    return replay(bag, load_compartments(recording_yaml), approach, params).aggregator.states[FRAME]


def offline_prefixes(bag: Path, recording_yaml: Path, approach: str, params, counts: set[int]) -> dict[int, np.ndarray]:
    """The offline model's projection after the first N images, for each N in counts."""
    tf = TfBuffer()
    out = {}
    with BagRecording(bag) as recording:
        cameras = recording.read_tf_and_camera_info(tf)
        agg = SceneAggregator(load_compartments(recording_yaml), approach, params, tf)
        if 0 in counts:
            out[0] = agg.snapshot(FRAME).projection
        for frame in recording.frames(cameras):
            agg.process(frame)
            n = agg.states[FRAME].frames_integrated
            if n in counts:
                out[n] = agg.snapshot(FRAME).projection
    return out


BOX_FIELDS = ("x_min_m", "x_max_m", "z_min_m", "z_max_m", "distance_m", "confidence")


def box_numbers(box: dict) -> list[float]:
    """A box as a flat list of numbers (pytest.approx compares no nested values)."""
    return [box[k] for k in BOX_FIELDS] + list(box["pick_point"])


def offline_boxes(state) -> list[dict]:
    """The detector on an offline state's projection, as the node's ~detect_boxes reports it."""
    from shelfscan.detection.boxes import detect_boxes
    from shelfscan.recon.grid import VoxelGrid

    compartment = state.compartment
    grid = VoxelGrid.for_compartment(compartment, state.model.grid.voxel_size_m)
    out = []
    for face in detect_boxes(state.model.projection(), grid, compartment):
        entry = {k: v for k, v in face.to_json().items() if k != "pick_point_m"}
        x, z, d = face.pick_point
        out.append({**entry, "pick_point": [x, compartment.depth_m / 2 - d, z]})
    return out
