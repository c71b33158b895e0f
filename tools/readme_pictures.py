"""The README's pictures (docs/images/): Fused at 4 mm on a simulated 640x480 scan of four stacks of
boxes, its projection.png and a view of its mesh.ply. Run: .venv/bin/python tools/readme_pictures.py"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import numpy as np

from shelfscan.compartment import load_compartments
from shelfscan.config import FusedParams
from shelfscan.io import outputs
from shelfscan.run import run_recording
from shelfscan.sim.datasets import simulate_dataset

RECORDING = "realistic_left_4-stacks"
IMAGES = Path(__file__).resolve().parent.parent / "docs" / "images"


def draw_mesh(ply: Path, out: Path) -> None:
    """The mesh from the front and a little above, shaded by its normals (matplotlib's 3D axes)."""
    from matplotlib.figure import Figure
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection
    from plyfile import PlyData  # the test extra's PLY reader

    mesh = PlyData.read(str(ply))
    vertex = mesh["vertex"]
    vertices = np.column_stack([vertex["x"], vertex["y"], vertex["z"]])
    triangles = np.stack(mesh["face"]["vertex_indices"])
    normals = np.column_stack([vertex["nx"], vertex["ny"], vertex["nz"]])[triangles].mean(axis=1)
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    toward_light = np.array([0.35, 0.8, 0.5])  # from the front (+y), the right and above
    shade = 0.3 + 0.7 * np.clip(normals @ (toward_light / np.linalg.norm(toward_light)), 0, 1)
    colours = np.column_stack([np.outer(shade, [0.55, 0.7, 0.9]), np.ones(len(shade))])
    fig = Figure(figsize=(6.4, 3.4), dpi=110)
    fig.subplots_adjust(0, 0, 1, 1)
    ax = fig.add_subplot(projection="3d")
    ax.add_collection3d(
        # edges in the faces' colour close the hairline gaps between neighbouring triangles
        Poly3DCollection(vertices[triangles], facecolors=colours, edgecolors=colours, linewidths=0.4)
    )
    low, high = vertices.min(axis=0), vertices.max(axis=0)
    ax.set_xlim(low[0], high[0])
    ax.set_ylim(low[1], high[1])
    ax.set_zlim(low[2], high[2])
    ax.set_box_aspect(high - low, zoom=1.1)
    ax.view_init(elev=20, azim=70)  # from the front (+y, where the robot is), a little to its right and above
    ax.set_axis_off()
    fig.savefig(out)


def main() -> int:
    IMAGES.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        data = Path(tmp) / "data"
        simulate_dataset(data, "thesis", only=[RECORDING])
        run_recording(
            data / f"{RECORDING}.bag",
            approach="fused",
            params=FusedParams(voxel_size_m=0.004),
            compartments=load_compartments(data / f"{RECORDING}.yaml"),
            out_dir=Path(tmp) / "run",
        )
        folder = Path(tmp) / "run" / "shelf_1_c2"
        compartment = load_compartments(data / f"{RECORDING}.yaml")[0]
        outputs.save_projection_png(
            IMAGES / "projection.png", np.load(folder / "projection.npy"), compartment, title="shelf_1_c2, Fused, 4 mm"
        )
        draw_mesh(folder / "mesh.ply", IMAGES / "mesh.png")
    print(f"wrote {IMAGES / 'projection.png'} and {IMAGES / 'mesh.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
