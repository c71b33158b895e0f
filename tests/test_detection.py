"""The box detector, step by step on constructed maps where the answer is known, its truth from the
scene's cuboids, its scores, and the whole chain on simulated recordings."""

import numpy as np
import pytest

from shelfscan.compartment import Compartment
from shelfscan.config import AssistedParams, DetectParams
from shelfscan.detection.boxes import BoxFace, detect_boxes, face_components, structure_mask
from shelfscan.errors import ConfigError, InputError
from shelfscan.evaluation.boxes import match, score_detection, score_faces, true_faces
from shelfscan.recon.grid import VoxelGrid, cell_index
from shelfscan.sim.scene import Cuboid, Scene, SceneParams, analytic_projection, build_scene

V = 0.004
COMPARTMENT = Compartment("c", 1.4, 0.5, 0.36)
GRID = VoxelGrid.for_compartment(COMPARTMENT, V)


def _map(boxes=(), *, border=True, fill=None):
    """A map of the back panel (or `fill`), boards and pillars in the border cells, and boxes
    (x0, x1, z0, z1, distance) painted over the cells they cover."""
    D = np.full(GRID.projection_shape, COMPARTMENT.depth_m if fill is None else fill, np.float32)
    for x0, x1, z0, z1, d in boxes:
        i0, i1 = cell_index(x0, V) - GRID.i_min, cell_index(x1 - 1e-9, V) - GRID.i_min
        k0, k1 = cell_index(z0, V) - GRID.k_min, cell_index(z1 - 1e-9, V) - GRID.k_min
        D[max(i0, 0) : i1 + 1, max(k0, 0) : k1 + 1] = d
    if border:
        D[0, :] = D[-1, :] = D[:, 0] = D[:, -1] = 0.0
    return D


def _close(face: BoxFace, x0, x1, z0, z1, d, tol=V + 1e-9):
    got = (face.x_min_m, face.x_max_m, face.z_min_m, face.z_max_m, face.distance_m)
    assert np.allclose(got, (x0, x1, z0, z1, d), atol=tol), got


def test_an_empty_compartment_and_a_map_of_nothing_have_no_boxes():
    assert detect_boxes(_map(), GRID, COMPARTMENT) == []
    assert detect_boxes(_map(border=False), GRID, COMPARTMENT) == []  # all back panel
    assert detect_boxes(_map(fill=GRID.fall_through_m), GRID, COMPARTMENT) == []  # nothing seen
    assert detect_boxes(np.full(GRID.projection_shape, np.nan, np.float32), GRID, COMPARTMENT) == []


def test_one_box_is_one_face_with_its_centre_as_pick_point():
    faces = detect_boxes(_map([(-0.1, 0.1, -0.18, -0.06, 0.12)]), GRID, COMPARTMENT)
    assert len(faces) == 1
    _close(faces[0], -0.1, 0.1, -0.18 + V, -0.06, 0.12)  # the floor board's cells hide the lowest row
    x, z, d = faces[0].pick_point
    assert abs(x) <= V and abs(z + 0.12) <= V and d == pytest.approx(0.12)
    assert 0.9 < faces[0].confidence <= 1.0


def test_nan_cells_inside_a_face_leave_it_one_face():
    D = _map([(-0.1, 0.1, -0.1, 0.05, 0.08)])
    rng = np.random.default_rng(0)
    holes = rng.random(D.shape) < 0.1
    D[holes] = np.nan
    faces = detect_boxes(D, GRID, COMPARTMENT)
    assert len(faces) == 1
    _close(faces[0], -0.1, 0.1, -0.1, 0.05, 0.08)


def test_boxes_touching_the_border_end_at_the_compartment_boundary():
    x_end = COMPARTMENT.width_m / 2
    faces = detect_boxes(
        _map([(-x_end, -x_end + 0.2, -0.18, 0.0, 0.05), (x_end - 0.2, x_end, -0.1, 0.18, 0.2)]), GRID, COMPARTMENT
    )
    assert len(faces) == 2
    by_x = sorted(faces, key=lambda f: f.x_min_m)
    _close(by_x[0], -x_end, -x_end + 0.2, -0.18, 0.0, 0.05, tol=V + 1e-6)
    _close(by_x[1], x_end - 0.2, x_end, -0.1, 0.18, 0.2, tol=V + 1e-6)
    assert by_x[0].x_min_m >= -x_end and by_x[1].x_max_m <= x_end


def test_depth_discontinuities_separate_touching_faces():
    D = _map([(-0.2, 0.0, -0.18, -0.06, 0.05), (0.0, 0.2, -0.18, -0.06, 0.10)])
    faces = sorted(detect_boxes(D, GRID, COMPARTMENT), key=lambda f: f.x_min_m)
    assert len(faces) == 2
    _close(faces[0], -0.2, 0.0, -0.18, -0.06, 0.05)
    _close(faces[1], 0.0, 0.2, -0.18, -0.06, 0.10)


def test_touching_faces_of_different_heights_are_cut_at_the_step_and_equal_ones_are_one_region():
    stepped = detect_boxes(_map([(-0.2, 0.0, -0.18, 0.0, 0.05), (0.0, 0.2, -0.18, -0.06, 0.05)]), GRID, COMPARTMENT)
    assert len(stepped) == 2
    flush = detect_boxes(_map([(-0.2, 0.0, -0.18, -0.06, 0.05), (0.0, 0.2, -0.18, -0.06, 0.05)]), GRID, COMPARTMENT)
    assert len(flush) == 1  # the map alone cannot part them
    _close(flush[0], -0.2, 0.2, -0.18, -0.06, 0.05)


def test_noise_specks_and_structure_are_no_boxes():
    rng = np.random.default_rng(1)
    D = _map([(-0.3, -0.1, -0.15, 0.0, 0.1)])
    D += rng.normal(0, 0.001, D.shape).astype(np.float32)  # 1 mm noise everywhere
    D[100, 40] = 0.2  # one stray cell
    faces = detect_boxes(D, GRID, COMPARTMENT)
    assert len(faces) == 1
    _close(faces[0], -0.3, -0.1, -0.15, 0.0, 0.1, tol=V + 0.002)
    assert structure_mask(_map(), GRID, DetectParams()).sum() == 2 * (D.shape[0] + D.shape[1]) - 4


def test_components_join_cells_within_the_step_only():
    D = np.array([[0.10, 0.105, 0.2], [0.10, 0.11, 0.2]], np.float32)
    labels = face_components(D, np.ones_like(D, bool), 0.01)
    assert labels[0, 0] == labels[0, 1] == labels[1, 0] == labels[1, 1] != labels[0, 2] == labels[1, 2]
    assert (face_components(D, np.zeros_like(D, bool), 0.01) == 0).all()


def test_wrong_inputs_are_refused():
    with pytest.raises(InputError, match="shape"):
        detect_boxes(np.zeros((3, 3), np.float32), GRID, COMPARTMENT)
    with pytest.raises(ConfigError, match="min_fill"):
        DetectParams(min_fill=0)


def _scene(cuboids):
    params = SceneParams(frame_id="c")
    walls = [c for c in build_scene("empty", params, np.random.default_rng(0)).cuboids if c.kind != "box"]
    return Scene(params, "constructed", tuple(walls + [Cuboid(lo, hi, "box") for lo, hi in cuboids]))


def test_truth_is_the_visible_part_and_touching_same_depth_faces_merge_as_regions():
    # a box set back behind another's front, half hidden; two flush boxes side by side
    scene = _scene(
        [
            ((-0.5, -0.1, -0.18), (-0.3, 0.2, -0.06)),  # front: distance 0.05
            ((-0.4, -0.2, -0.18), (-0.2, 0.1, -0.06)),  # behind it, x -0.3..-0.2 visible
            ((0.1, -0.2, -0.18), (0.3, 0.1, -0.06)),
            ((0.3, -0.2, -0.18), (0.5, 0.1, -0.06)),
        ]
    )
    faces = sorted(true_faces(scene, V), key=lambda f: f.x_min_m)
    assert len(faces) == 4
    _close(faces[1], -0.3, -0.2, -0.18, -0.06, 0.15, tol=0.0011)  # only the visible part
    regions = true_faces(scene, V, merged=True)
    assert len(regions) == 3  # the flush pair is one region; the set-back one differs in depth


def test_scores_count_matches_misses_and_false_boxes():
    truth = [BoxFace(0.0, 0.2, 0.0, 0.1, 0.1), BoxFace(0.3, 0.5, 0.0, 0.1, 0.1)]
    exact = score_faces(truth, truth)
    assert exact["precision"] == exact["recall"] == exact["pick_success"] == 1.0
    shifted = [BoxFace(0.02, 0.22, 0.0, 0.1, 0.1), BoxFace(0.6, 0.8, 0.0, 0.1, 0.1)]
    s = score_faces(shifted, truth)
    assert s["matched"] == 1 and s["precision"] == 0.5 and s["recall"] == 0.5
    assert s["pickable"] == 0 and s["pick_error_x_mm_max"] == pytest.approx(20.0)  # 20 mm > 10 mm
    assert score_faces(shifted, truth, DetectParams(pick_tolerance_m=0.025))["pickable"] == 1
    assert score_faces([], [])["pick_success"] == 1.0 and score_faces([], [])["precision"] == 1.0
    assert match([], truth) == []


@pytest.mark.parametrize("arrangement", ["1-box", "2-boxes", "4-boxes", "2-stacks", "4-stacks"])
def test_the_analytic_map_of_every_thesis_arrangement_gives_its_regions(arrangement):
    scene = build_scene(arrangement, SceneParams(), np.random.default_rng(3))
    compartment = scene.params.compartment
    for v in (0.004, 0.01):
        grid = VoxelGrid.for_compartment(compartment, v)
        faces = detect_boxes(analytic_projection(scene, v), grid, compartment)
        regions = score_detection(faces, scene, v)["regions"]
        assert regions["precision"] == regions["recall"] == 1.0, (v, regions)
        assert max(regions[f"pick_error_{a}_mm_max"] for a in ("x", "z", "depth")) <= v * 1e3 + 1e-6


def test_ideal_assisted_recording_precision_recall_and_pick_error_within_a_voxel(thesis_pair):
    """640x480 ideal scan of 4 stacks, Assisted with hits: every region found, pick points within one
    voxel (stacked faces are flush, so one region each: the faces' own scores are in metrics.json)."""
    from shelfscan.compartment import load_compartments
    from shelfscan.run import run_recording

    name = "ideal_left_4-stacks"
    result = run_recording(
        thesis_pair / f"{name}.bag",
        approach="assisted",
        params=AssistedParams(voxel_size_m=V, update="hits"),
        compartments=load_compartments(thesis_pair / f"{name}.yaml"),
        truth=thesis_pair / f"{name}.yaml",
    )
    scores = result.scores["shelf_1_c2"]["boxes"]["regions"]
    assert scores["precision"] == scores["recall"] == 1.0, scores
    assert max(scores[f"pick_error_{a}_mm_max"] for a in ("x", "z", "depth")) <= V * 1e3 + 1e-6, scores


@pytest.mark.parametrize("arrangement", ["mixed-sizes", "narrow-gaps", "set-back", "flush-pair", "rotated"])
def test_the_detection_arrangements_simulate_and_score(tmp_path, arrangement):
    """Each picking arrangement as a (small) recording: written, read back as truth, its boxes inside
    the compartment and apart, and the analytic map's faces scored."""
    import dataclasses

    from shelfscan.evaluation.evaluate import Truth
    from shelfscan.sim.datasets import DATASETS, simulate_recording

    spec = dataclasses.replace(DATASETS["picking"], sensor=DATASETS["smoke"].sensor)
    truth = Truth.load(simulate_recording(tmp_path, spec, "ideal", "left", arrangement))
    boxes = truth.scene.boxes
    x_end, y_end, z_end = truth.scene.params.compartment.half_extents_m

    def bounds(c):  # the scene-frame bounds (a turned box's footprint's)
        return (c.x_range[0], c.y_range[0], c.lo[2]), (c.x_range[1], c.y_range[1], c.hi[2])

    for n, box in enumerate(boxes):
        lo, hi = bounds(box)
        assert -x_end <= lo[0] and hi[0] <= x_end and -y_end <= lo[1] and hi[1] <= y_end
        assert -z_end <= lo[2] and hi[2] <= z_end
        for other in boxes[n + 1 :]:  # solids never overlap (their bounds are apart)
            o_lo, o_hi = bounds(other)
            assert any(hi[a] <= o_lo[a] + 1e-9 or o_hi[a] <= lo[a] + 1e-9 for a in range(3))
    if arrangement == "rotated":  # the turn survives the recording's YAML
        assert all(2.0 <= abs(b.yaw_deg) <= 5.0 for b in boxes)
    faces = true_faces(truth.scene, V)
    assert len(faces) == len(boxes)
    regions = true_faces(truth.scene, V, merged=True)
    assert len(regions) == (1 if arrangement == "flush-pair" else len(boxes))
    compartment = truth.scene.params.compartment
    grid = VoxelGrid.for_compartment(compartment, V)
    scores = score_detection(detect_boxes(analytic_projection(truth.scene, V), grid, compartment), truth.scene, V)
    assert scores["regions"]["recall"] == 1.0


def test_the_analytic_map_of_turned_boxes_equals_their_sampled_solids():
    """Eq. 2.13 on turned boxes, against points sampled densely through the solids."""
    scene = build_scene("rotated", SceneParams(), np.random.default_rng(2))
    v = 0.01
    grid = VoxelGrid.for_compartment(scene.params.compartment, v)
    D = analytic_projection(scene, v)
    rng = np.random.default_rng(0)
    for box in scene.boxes:
        local = rng.uniform(box.lo, box.hi, (200_000, 3))
        c, s = np.cos(np.radians(box.yaw_deg)), np.sin(np.radians(box.yaw_deg))
        cx, cy = (box.lo[0] + box.hi[0]) / 2, (box.lo[1] + box.hi[1]) / 2
        x = cx + c * (local[:, 0] - cx) - s * (local[:, 1] - cy)
        y = cy + s * (local[:, 0] - cx) + c * (local[:, 1] - cy)
        i = np.floor(x / v).astype(int) - grid.i_min
        k = np.floor(local[:, 2] / v).astype(int) - grid.k_min
        j = np.floor(y / v).astype(int)
        best = np.full(grid.projection_shape, grid.j_min - 1)
        np.maximum.at(best, (i, k), j)
        # cells the box fills (not at its top or bottom rows, where a sample's z decides): the
        # projection is at least as near as the box's sampled front there, and at most a voxel off
        rows = (
            (best >= grid.j_min)
            & (np.arange(grid.projection_shape[1]) > k.min())[None]
            & (np.arange(grid.projection_shape[1]) < k.max())[None]
        )
        sampled = v * (grid.j_max - best)
        assert (D[rows] <= sampled[rows] + 1e-6).all()  # never behind a point of the solid
        # and within a voxel of the densest samples: the columns behind the front face (at the
        # turned box's side corners the solid is a thin wedge, sparsely sampled)
        front_x = sorted(box.corners_xy()[2:, 0])
        x0 = (np.arange(grid.projection_shape[0]) + grid.i_min) * v
        under_face = ((x0 >= front_x[0]) & (x0 + v <= front_x[1]))[:, None] & rows
        assert under_face.sum() > 100 and (sampled[under_face] - D[under_face] <= v + 1e-6).all()


def test_largest_rectangle_equals_a_brute_force_search():
    from shelfscan.detection.boxes import largest_rectangle

    rng = np.random.default_rng(5)
    for _ in range(30):
        mask = rng.random((rng.integers(1, 9), rng.integers(1, 9))) < 0.7
        best = 0
        for i0 in range(mask.shape[0]):
            for i1 in range(i0, mask.shape[0]):
                for k0 in range(mask.shape[1]):
                    for k1 in range(k0, mask.shape[1]):
                        if mask[i0 : i1 + 1, k0 : k1 + 1].all():
                            best = max(best, (i1 - i0 + 1) * (k1 - k0 + 1))
        i0, i1, k0, k1 = largest_rectangle(mask)
        area = (i1 - i0 + 1) * (k1 - k0 + 1) if i1 >= i0 else 0
        assert area == best and (best == 0 or mask[i0 : i1 + 1, k0 : k1 + 1].all())


def test_a_face_partly_hidden_by_a_box_in_front_is_its_largest_visible_rectangle():
    # the rear face 0.0..0.2 x -0.18..-0.06 at 0.15; a small box in front covers its lower left corner
    D = _map([(0.0, 0.2, -0.18, -0.06, 0.15), (-0.05, 0.08, -0.18, -0.10, 0.02)])
    faces = sorted(detect_boxes(D, GRID, COMPARTMENT), key=lambda f: f.distance_m)
    assert len(faces) == 2
    _close(faces[0], -0.05, 0.08, -0.18 + V, -0.10, 0.02)
    _close(faces[1], 0.08, 0.2, -0.18 + V, -0.06, 0.15)  # right of the small box, full height


def test_row_medians_and_outline_runs_equal_plain_loops():
    """The vectorised helpers against the loops they replace: NaN rows, empty rows, single lines."""
    from shelfscan.detection.boxes import _runs
    from shelfscan.detection.split import nan_medians

    rng = np.random.default_rng(11)
    for _ in range(200):
        values = rng.normal(0.1, 0.01, (rng.integers(1, 7), rng.integers(1, 9)))
        values[rng.random(values.shape) < 0.4] = np.nan
        expected = [np.median(row[~np.isnan(row)]) if (~np.isnan(row)).any() else np.nan for row in values]
        np.testing.assert_array_equal(nan_medians(values), expected)

        n = int(rng.integers(1, 12))
        present = rng.random(n) < 0.7
        lo, hi = rng.integers(0, 6, n), rng.integers(6, 12, n)
        runs, start = [], None  # the plain loop
        for m in range(n):
            if not present[m]:
                if start is not None:
                    runs.append((start, m - 1))
                start = None
            elif start is None:
                start = m
            elif abs(lo[m] - lo[m - 1]) > 2 or abs(hi[m] - hi[m - 1]) > 2:
                runs.append((start, m - 1))
                start = m
        if start is not None:
            runs.append((start, n - 1))
        assert _runs(lo, hi, present, 2) == runs
