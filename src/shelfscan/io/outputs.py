"""Run artefacts: projection (.npy + .png for people), point cloud (.ply), summary (.json)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from shelfscan.compartment import Compartment
from shelfscan.errors import InputError


def front_view(D: np.ndarray) -> np.ndarray:
    """D[i', j'] (eq. 2.13) as the robot sees the shelf: rows top (+z) to bottom, columns from the
    robot's left (+x, the compartment frame's x points to the robot's left) to its right."""
    return D.T[::-1, ::-1]


COLOURMAP = "viridis_r"  # nearer = brighter, for every picture of a projection
PLAIN_PNG_PIXELS_PER_CELL = 2  # a plain picture shows each projection cell as 2x2 pixels


def save_projection_png(
    path: Path | str, D: np.ndarray, compartment: Compartment, *, title: str = "", annotated: bool = True
) -> None:
    """The projection as the robot sees it, nearer = brighter (viridis_r over the compartment depth).

    annotated: axes, title and colour bar (a matplotlib figure, ~0.3 s); otherwise the bare image,
    written in milliseconds, for sweeps that keep thousands of them."""
    if not annotated:
        import matplotlib.image

        scale = PLAIN_PNG_PIXELS_PER_CELL
        view = np.repeat(np.repeat(front_view(D), scale, axis=0), scale, axis=1)
        matplotlib.image.imsave(path, view, cmap=COLOURMAP, vmin=0.0, vmax=compartment.depth_m)
        return
    from matplotlib.figure import Figure  # no pyplot: no process-wide backend or figure list

    x_end, y_end, z_end = compartment.half_extents_m
    fig = Figure(figsize=(8, 8 * compartment.height_m / compartment.width_m + 1.8), dpi=100, layout="constrained")
    ax = fig.subplots()
    image = ax.imshow(
        front_view(D),
        cmap=COLOURMAP,
        vmin=0.0,
        vmax=compartment.depth_m,
        extent=(x_end, -x_end, -z_end, z_end),
        interpolation="nearest",
        aspect="equal",
    )
    ax.set_xlabel("x in the compartment frame [m] (robot's left → right)")
    ax.set_ylabel("z [m]")
    ax.set_title(title or f"{compartment.frame_id}: distance from the front side, as the robot sees it")
    bar = fig.colorbar(image, ax=ax, orientation="horizontal", pad=0.02, fraction=0.08, aspect=40)
    bar.set_label("distance from the front side to the first surface [m]")
    fig.savefig(path)


def save_trajectory_png(
    path: Path | str, stamps_ns: np.ndarray, positions: np.ndarray, true_positions: np.ndarray, *, title: str = ""
) -> None:
    """The estimated and the true trajectory (x-y from above and z over time), and the error per
    axis over time, in mm: what `evaluate` draws beside metrics.json. positions, true_positions:
    (N, 3) at the same stamps."""
    from matplotlib.figure import Figure

    t = (np.asarray(stamps_ns, np.int64) - int(stamps_ns[0])) / 1e9 if len(stamps_ns) else np.zeros(0)
    fig = Figure(figsize=(11, 7), dpi=100, layout="constrained")
    top, side, error = fig.add_subplot(2, 2, 1), fig.add_subplot(2, 2, 2), fig.add_subplot(2, 1, 2)
    top.plot(true_positions[:, 0], true_positions[:, 1], "k-", lw=2, alpha=0.5, label="truth")
    top.plot(positions[:, 0], positions[:, 1], "C0.-", ms=3, lw=1, label="estimate")
    top.set_xlabel("x [m]")
    top.set_ylabel("y [m]")
    top.set_title("from above (compartment frame)")
    top.legend(loc="best", fontsize=8)
    side.plot(t, true_positions[:, 2], "k-", lw=2, alpha=0.5, label="truth")
    side.plot(t, positions[:, 2], "C0.-", ms=3, lw=1, label="estimate")
    side.set_xlabel("time since the first image [s]")
    side.set_ylabel("z [m]")
    side.set_title("height over time")
    for axis, name in enumerate("xyz"):
        error.plot(t, (positions[:, axis] - true_positions[:, axis]) * 1e3, f"C{axis}-", label=f"{name} error")
    error.axhline(0.0, color="k", lw=0.5)
    error.set_xlabel("time since the first image [s]")
    error.set_ylabel("estimate - truth [mm]")
    error.legend(loc="best", fontsize=8)
    fig.suptitle(title or "trajectory")
    fig.savefig(path)


def colour_image(D: np.ndarray, depth_m: float) -> np.ndarray:
    """rgb8 picture of a projection as the robot sees the shelf, in the PNGs' colours (the node's image topic)."""
    from matplotlib import colormaps

    values = np.clip(front_view(D) / depth_m, 0.0, 1.0)
    return (colormaps[COLOURMAP](values)[..., :3] * 255).astype(np.uint8)


def write_ply(
    path: Path | str,
    points: np.ndarray,
    *,
    normals: np.ndarray | None = None,
    scalars: dict[str, np.ndarray] | None = None,
    triangles: np.ndarray | None = None,
) -> None:
    """Binary little-endian PLY with float32 x y z [nx ny nz] [named scalars] per vertex, and faces
    (vertex_indices, three int32 each) where triangles are given: a mesh."""
    points = np.asarray(points, np.float32).reshape(-1, 3)
    fields = [("x", "f4"), ("y", "f4"), ("z", "f4")]
    if normals is not None:
        fields += [("nx", "f4"), ("ny", "f4"), ("nz", "f4")]
    scalars = scalars or {}
    fields += [(name, "f4") for name in scalars]
    rows = np.empty(len(points), dtype=[(n, "<" + t) for n, t in fields])
    rows["x"], rows["y"], rows["z"] = points.T
    if normals is not None:
        normals = np.asarray(normals, np.float32).reshape(-1, 3)
        rows["nx"], rows["ny"], rows["nz"] = normals.T
    for name, values in scalars.items():
        rows[name] = values
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {len(points)}"]
    header += [f"property float {n}" for n, _ in fields]
    faces = None
    if triangles is not None:
        triangles = np.asarray(triangles).reshape(-1, 3)
        faces = np.empty(len(triangles), dtype=[("n", "u1"), ("v", "<i4", (3,))])
        faces["n"], faces["v"] = 3, triangles
        header += [f"element face {len(triangles)}", "property list uchar int vertex_indices"]
    header += ["end_header"]
    with open(path, "wb") as fh:
        fh.write(("\n".join(header) + "\n").encode("ascii"))
        fh.write(rows.tobytes())
        if faces is not None:
            fh.write(faces.tobytes())


def read_ply(path: Path | str) -> dict[str, np.ndarray]:
    """Read back what write_ply writes (float properties, binary little endian)."""
    data = Path(path).read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    lines = data[:end].decode("ascii").splitlines()
    count = next(int(line.split()[-1]) for line in lines if line.startswith("element vertex"))
    names = [line.split()[-1] for line in lines if line.startswith("property float")]
    rows = np.frombuffer(data[end:], dtype=[(n, "<f4") for n in names], count=count)
    return {n: rows[n] for n in names}


def read_json(path: Path | str) -> dict:
    """A run's JSON file (summary.json, metrics.json); an unreadable one is one InputError."""
    try:
        return json.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise InputError(f"{path}: cannot read ({err})") from err


def write_json(path: Path | str, payload: dict) -> None:
    """Atomic: a reader never sees a half-written file."""
    path = Path(path)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(payload, indent=2, sort_keys=False, default=_json_default) + "\n")
    os.replace(tmp, path)


def _json_default(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")
