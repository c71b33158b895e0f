"""reconstruct --rerun: the .rrd file read back with Rerun's own reader (rerun.chunk.RrdReader)."""

import os

import numpy as np
import pytest

from shelfscan.io import outputs, tum

if not os.environ.get("CI"):  # CI must have the viz extra (make test installs it)
    pytest.importorskip("rerun")

NAME = "realistic_left_2-boxes"


def _columns(path, entity: str) -> dict[str, list]:
    """Every row's values of an entity's components (and the frame index), in logging order."""
    from rerun.chunk import RrdReader

    out: dict[str, list] = {}
    for chunk in RrdReader(path).stream().collect().stream():
        if chunk.entity_path != entity:
            continue
        batch = chunk.to_record_batch()
        for name in batch.schema.names:
            if ":" in name or name == "frame":
                out.setdefault(name, []).extend(batch.column(name).to_pylist())
    return out


@pytest.mark.parametrize("approach", ["assisted", "fused"])
def test_rerun_recording_holds_the_run(smoke_dir, tmp_path, approach):
    from conftest import run_cli

    rrd = tmp_path / "run.rrd"
    run_cli(
        "reconstruct",
        smoke_dir / f"{NAME}.bag",
        "--compartments",
        smoke_dir / f"{NAME}.yaml",
        "--approach",
        approach,
        "--voxel-size",
        "0.01",
        "--truth",
        smoke_dir / f"{NAME}.yaml",
        "--rerun",
        rrd,
        "--out",
        tmp_path / "run",
        check_rc=0,
    )
    from rerun.chunk import RrdReader

    entities = set(RrdReader(rrd).stream().collect().schema().entity_paths())
    c = "/shelf_1_c2"
    assert {
        f"{c}/{e}" for e in ("box", "camera", "camera/depth", "camera_true", "trajectory", "mesh", "projection")
    } <= (entities)
    stamps, poses = tum.read_tum(tmp_path / "run" / "shelf_1_c2" / "trajectory.tum")
    camera = _columns(rrd, f"{c}/camera")
    translations = np.array([t[0] for t in camera["Transform3D:translation"]])
    assert len(translations) == len(stamps) == 49 and camera["frame"][:3] == [1, 2, 3]
    # the last trajectory logged is trajectory.tum's; the camera poses are it too where the model
    # never moves (Assisted), Fused's the estimates as they stood (re-anchoring moves them later)
    final = np.array(_columns(rrd, f"{c}/trajectory")["LineStrips3D:strips"][-1][0])
    np.testing.assert_allclose(final, poses[:, :3, 3], atol=2e-6)  # TUM's 9 decimals, Rerun's float32
    if approach == "assisted":
        np.testing.assert_allclose(translations, poses[:, :3, 3], atol=2e-6)
    else:
        assert np.abs(translations - poses[:, :3, 3]).max() < 0.01
    truth_stamps, truth_poses = tum.read_tum(smoke_dir / f"{NAME}.gt.tum")
    true = np.array([t[0] for t in _columns(rrd, f"{c}/camera_true")["Transform3D:translation"]])
    expected = truth_poses[np.searchsorted(truth_stamps, stamps)][:, :3, 3]
    np.testing.assert_allclose(true, expected, atol=2e-6)
    # the depth image and its pinhole; the mesh's faces index its vertices; the projection's picture
    depth = _columns(rrd, f"{c}/camera/depth")
    assert len(depth["DepthImage:buffer"]) == 49
    mesh = _columns(rrd, f"{c}/mesh")
    vertices = np.array(mesh["Mesh3D:vertex_positions"][-1])
    triangles = np.array(mesh["Mesh3D:triangle_indices"][-1])
    assert len(triangles) > 100 and triangles.max() < len(vertices)
    D = np.load(tmp_path / "run" / "shelf_1_c2" / "projection.npy")
    picture = _columns(rrd, f"{c}/projection")["Image:buffer"][-1][0]
    assert len(picture) == outputs.front_view(D).size * 3


def test_rerun_without_the_extra_or_to_an_unwritable_file_is_a_one_line_error(smoke_dir, tmp_path):
    from conftest import message_lines, run_cli

    proc = run_cli(
        "reconstruct",
        smoke_dir / f"{NAME}.bag",
        "--compartments",
        smoke_dir / f"{NAME}.yaml",
        "--rerun",
        tmp_path,  # a folder
        "--out",
        tmp_path / "run",
    )
    lines = message_lines(proc.stderr)
    assert proc.returncode == 2 and len(lines) == 1 and "--rerun" in lines[0] and "is a folder" in lines[0]
    assert not (tmp_path / "run").exists()  # refused before any work
