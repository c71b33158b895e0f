"""mesh.ply: a valid binary PLY mesh (read back with plyfile, an independent reader), vertex
normals of unit length pointing out of the solids, and on an ideal recording close to the analytic
scene."""

import numpy as np
import pytest
from plyfile import PlyData

from shelfscan.compartment import load_compartments
from shelfscan.config import AssistedParams, FusedParams, KinfuParams, UpdateRule
from shelfscan.files import load_yaml
from shelfscan.geometry import vertex_normals
from shelfscan.io.outputs import write_ply
from shelfscan.run import run_recording
from shelfscan.sim.datasets import scene_from_yaml

NAME = "ideal_left_2-boxes"
V = 0.01


def _distance_to_scene(points: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Unsigned distance from each point to the nearest cuboid's surface (numpy, exact)."""
    best = np.full(len(points), np.inf)
    for a, b in zip(lo, hi, strict=True):
        outside = np.linalg.norm(np.maximum(np.maximum(a - points, points - b), 0), axis=1)
        inside = np.all((points >= a) & (points <= b), axis=1)
        to_face = np.min(np.minimum(points - a, b - points), axis=1)
        best = np.minimum(best, np.where(inside, to_face, outside))
    return best


def _inside_any(points, lo, hi):
    return np.any([np.all((points > a) & (points < b), axis=1) for a, b in zip(lo, hi, strict=True)], axis=0)


@pytest.mark.parametrize(
    "approach, params, within",
    [
        # the occupied voxels' surface lies on voxel faces: within a voxel of the true surface,
        # sqrt(1 + 1/4) voxels at edges; the occupancy is a shell one voxel thick, so half its
        # surface faces into the solid (no "out" to check)
        ("assisted", AssistedParams(voxel_size_m=V, update=UpdateRule.HITS), 0.80),
        ("fused", FusedParams(voxel_size_m=V), 0.97),
        ("kinfu", KinfuParams(voxel_size_m=V), 0.93),
    ],
)
def test_mesh_is_valid_and_near_the_analytic_scene(smoke_dir, tmp_path, approach, params, within):
    run_recording(
        smoke_dir / f"{NAME}.bag",
        approach=approach,
        params=params,
        compartments=load_compartments(smoke_dir / f"{NAME}.yaml"),
        out_dir=tmp_path,
    )
    ply = PlyData.read(str(tmp_path / "shelf_1_c2" / "mesh.ply"))
    vertices = np.stack([ply["vertex"][k] for k in ("x", "y", "z")], axis=1).astype(np.float64)
    normals = np.stack([ply["vertex"][k] for k in ("nx", "ny", "nz")], axis=1).astype(np.float64)
    faces = np.stack(ply["face"]["vertex_indices"])
    assert len(vertices) > 1000 and faces.shape[1] == 3
    assert faces.min() >= 0 and faces.max() < len(vertices)  # faces index existing vertices
    assert np.allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-3)
    # faces are wound (right-hand rule) the way the vertex normals point
    assert np.mean((vertex_normals(vertices, faces) * normals).sum(axis=1) > 0) >= 0.95
    lo, hi, _ = scene_from_yaml(load_yaml(smoke_dir / f"{NAME}.yaml")).as_arrays()
    distance = _distance_to_scene(vertices, lo, hi)
    # ideal data: the bulk within one voxel; the rest are surfaces the camera never saw squarely
    # (the gaps behind the boxes, seen edge-on), measured in the README
    assert np.mean(distance <= V) >= within, np.mean(distance <= V)
    assert np.median(distance) <= V / 2 + 1e-6  # float32 vertices
    if approach == "assisted":
        assert distance.max() <= np.sqrt(1.25) * V + 1e-6
    else:  # a signed TSDF's normals point out of the solids: half a voxel along them is outside
        assert np.mean(~_inside_any(vertices + 0.5 * V * normals, lo, hi)) >= 0.95


def test_ply_mesh_round_trip_and_vertex_normals(tmp_path):
    # a unit square in z = 0 as two triangles wound counter-clockwise seen from +z
    vertices = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], np.float64)
    triangles = np.array([[0, 1, 2], [0, 2, 3]])
    normals = vertex_normals(vertices, triangles)
    np.testing.assert_allclose(normals, [[0, 0, 1]] * 4)
    write_ply(tmp_path / "m.ply", vertices, normals=normals, triangles=triangles)
    ply = PlyData.read(str(tmp_path / "m.ply"))
    assert ply["vertex"].count == 4 and ply["face"].count == 2
    np.testing.assert_array_equal(np.stack(ply["face"]["vertex_indices"]), triangles)
    assert vertex_normals(vertices, np.zeros((0, 3), int)).tolist() == [[0.0, 0.0, 0.0]] * 4
