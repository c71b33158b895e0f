"""Boxes parted one by one: the articles' schema (every bad value refused with one line, exit 2), the
detector's splits on constructed sub-voxel maps (flush stacks of 2 and 3, a flush pair, an offset
stack, a region 1.5 articles high left whole, two articles in one compartment), and the stored-article
arrangements simulated, scored from their analytic maps."""

import subprocess
import sys

import numpy as np
import pytest
import yaml

from shelfscan.compartment import Article, Compartment, compartment_from_entry, load_compartments
from shelfscan.config import FrontMap
from shelfscan.detection.boxes import detect_boxes
from shelfscan.errors import InputError
from shelfscan.evaluation.boxes import score_detection
from shelfscan.recon.grid import VoxelGrid, cell_index
from shelfscan.sim.scene import SceneParams, analytic_projection, build_scene

V = 0.004
BOX = Article("box_200x320x120", 0.20, 0.32, 0.12)
WIDE = Article("wide", 0.26, 0.30, 0.16)
COMPARTMENT = Compartment("c", 1.4, 0.5, 0.36, (BOX,))
GRID = VoxelGrid.for_compartment(COMPARTMENT, V)
FLOOR = -0.18


def _map(boxes, *, noise_m=0.0, seed=0):
    """A sub-voxel map: the back panel, boards and pillars on the border, boxes (x0, x1, z0, z1,
    distance) painted over the cells whose centres they cover, and Gaussian noise."""
    D = np.full(GRID.projection_shape, COMPARTMENT.depth_m, np.float32)
    for x0, x1, z0, z1, d in boxes:
        i0, i1 = cell_index(x0 + V / 2, V) - GRID.i_min, cell_index(x1 - V / 2, V) - GRID.i_min
        k0, k1 = cell_index(z0 + V / 2, V) - GRID.k_min, cell_index(z1 - V / 2, V) - GRID.k_min
        D[max(i0, 0) : i1 + 1, max(k0, 0) : k1 + 1] = d
    D += np.random.default_rng(seed).normal(0, noise_m, D.shape).astype(np.float32)
    D[0, :] = D[-1, :] = D[:, 0] = D[:, -1] = 0.0
    return D


def _stack(x0, d, levels, article=BOX, set_back=0.0):
    return [
        (x0, x0 + article.width_m, FLOOR + n * article.height_m, FLOOR + (n + 1) * article.height_m, d + n * set_back)
        for n in range(levels)
    ]


def _faces(D, compartment=COMPARTMENT, articles=None):
    return sorted(detect_boxes(D, GRID, compartment, articles=articles), key=lambda f: (f.x_min_m, f.z_min_m))


def _same(face, box, tol=1.5 * V):
    x0, x1, z0, z1, d = box
    got = (face.x_min_m, face.x_max_m, face.z_min_m, face.z_max_m)
    assert np.allclose(got, (x0, x1, z0, z1), atol=tol), (got, box)
    assert abs(face.distance_m - d) < 0.002


@pytest.mark.parametrize("levels", [2, 3])
def test_a_flush_stack_is_one_region_alone_and_its_boxes_with_the_article(levels):
    boxes = _stack(-0.3, 0.05, levels)
    D = _map(boxes, noise_m=0.0003)
    alone = _faces(D, articles=())
    assert len(alone) == 1 and alone[0].split == "none" and alone[0].article == ""  # not guessed
    parted = sorted(_faces(D), key=lambda f: f.z_min_m)
    assert len(parted) == levels
    for face, box in zip(parted, boxes):
        _same(face, box)
        assert face.article == BOX.name and face.split == "article"


def test_a_flush_pair_side_by_side_is_cut_in_x():
    boxes = [(-0.1, 0.1, FLOOR, FLOOR + 0.12, 0.08), (0.1, 0.3, FLOOR, FLOOR + 0.12, 0.08)]
    D = _map(boxes, noise_m=0.0003)
    assert len(_faces(D, articles=())) == 1
    parted = _faces(D)
    assert len(parted) == 2
    for face, box in zip(parted, boxes):
        _same(face, box)


def test_a_full_row_of_five_is_five_faces():
    boxes = [(-0.5 + 0.2 * n, -0.3 + 0.2 * n, FLOOR, FLOOR + 0.12, 0.04) for n in range(5)]
    parted = _faces(_map(boxes, noise_m=0.0003))
    assert len(parted) == 5
    for face, box in zip(parted, boxes):
        _same(face, box)


@pytest.mark.parametrize("set_back_m", [0.002, 0.003])
def test_an_offset_stack_is_parted_by_its_sub_voxel_step_without_articles(set_back_m):
    """Fronts 2-3 mm apart (under a voxel): the sub-voxel map alone parts them (split "depth"); the
    same map quantised to whole voxels cannot."""
    boxes = _stack(0.1, 0.061, 2, set_back=set_back_m)
    D = _map(boxes, noise_m=0.0002)
    parted = sorted(_faces(D, articles=()), key=lambda f: f.z_min_m)
    assert len(parted) == 2
    for face, box in zip(parted, boxes):
        _same(face, box)
        assert face.split == "depth" and face.article == ""
    with_articles = _faces(D)
    assert len(with_articles) == 2 and {f.split for f in with_articles} == {"depth"}
    assert {f.article for f in with_articles} == {BOX.name}  # each part is named, not cut again
    quantised = V * np.floor(D / V)
    assert len(detect_boxes(quantised, GRID, COMPARTMENT, front_map=FrontMap.QUANTISED, articles=())) == 1


def test_a_region_one_and_a_half_articles_high_is_left_whole():
    D = _map([(-0.2, 0.0, FLOOR, FLOOR + 0.18, 0.05)], noise_m=0.0003)
    faces = _faces(D)
    assert len(faces) == 1 and faces[0].article == "" and faces[0].split == "none"


def test_two_articles_in_one_compartment_are_each_parted_by_their_own_size():
    compartment = Compartment("c", 1.4, 0.5, 0.36, (BOX, WIDE))
    stack = _stack(-0.55, 0.03, 2)
    pair = [(0.0, 0.26, FLOOR, FLOOR + 0.16, 0.07), (0.26, 0.52, FLOOR, FLOOR + 0.16, 0.07)]
    faces = _faces(_map(stack + pair, noise_m=0.0003), compartment)
    assert len(faces) == 4
    for face, box in zip(faces, stack + pair):
        _same(face, box)
    assert [f.article for f in faces] == [BOX.name, BOX.name, WIDE.name, WIDE.name]


def test_a_single_box_is_named_not_cut():
    faces = _faces(_map([(-0.1, 0.1, FLOOR, FLOOR + 0.12, 0.05)]))
    assert len(faces) == 1 and faces[0].article == BOX.name and faces[0].split == "none"


@pytest.mark.parametrize("arrangement", ["flush-stack", "offset-stack", "mixed-articles", "full-row"])
def test_the_article_arrangements_are_picked_whole_from_their_analytic_maps(arrangement):
    scene = build_scene(arrangement, SceneParams(), np.random.default_rng(4))
    compartment = scene.compartment
    assert compartment.articles  # the sizes the scene holds
    grid = VoxelGrid.for_compartment(compartment, V)
    D = analytic_projection(scene, V, FrontMap.SUBVOXEL)
    scores = score_detection(detect_boxes(D, grid, compartment), scene, V)
    assert scores["faces"]["pick_success"] == 1.0 and scores["faces"]["precision"] == 1.0, scores["faces"]
    alone = score_detection(detect_boxes(D, grid, compartment, articles=()), scene, V)
    if arrangement == "offset-stack":  # fronts 1-4 mm apart: parted from the sub-voxel map alone where >= 2 mm
        assert alone["faces"]["pickable"] >= 3
    else:  # flush: one region, never guessed
        assert alone["regions"]["pick_success"] == 1.0


# --- the schema -------------------------------------------------------------------------------------


def _entry(**changes):
    entry = {"frame_id": "c", "size": [1.4, 0.5, 0.36], "articles": [{"name": "shoebox", "size": [0.18, 0.3, 0.12]}]}
    entry.update(changes)
    return entry


def test_articles_are_read_and_written_back():
    compartment = compartment_from_entry(_entry(), "test")
    assert compartment.articles == (Article("shoebox", 0.18, 0.3, 0.12),)
    assert compartment_from_entry(compartment.to_yaml_entry(), "again") == compartment
    assert compartment_from_entry({"frame_id": "c", "size": [1, 1, 1]}, "none").articles == ()


@pytest.mark.parametrize(
    "articles, message",
    [
        ([{"name": "a", "size": [-0.1, 0.3, 0.12]}], r"articles\[0\]\.size\[0\]: expected a positive"),
        ([{"name": "a", "size": [0.2, 0, 0.12]}], r"articles\[0\]\.size\[1\]: expected a positive"),
        ([{"name": "a", "size": [0.2, 0.3, float("nan")]}], r"articles\[0\]\.size\[2\]: expected a positive"),
        ([{"name": "a", "size": ["wide", 0.3, 0.12]}], r"size\[0\]: expected a positive"),
        ([{"name": "a", "size": [0.2, 0.3]}], r"articles\[0\]\.size: expected \[width, depth, height\]"),
        ([{"name": "", "size": [0.2, 0.3, 0.1]}], r"articles\[0\]\.name: expected a non-empty name"),
        ([{"name": "x" * 300, "size": [0.2, 0.3, 0.1]}], r"articles\[0\]\.name: expected a non-empty name"),
        ([{"name": 3, "size": [0.2, 0.3, 0.1]}], r"articles\[0\]\.name"),
        ([{"name": "a", "sizee": [0.2, 0.3, 0.1]}], r"articles\[0\]\.sizee: unknown key \(known: name, size\)"),
        ([{"name": "a", "size": [0.2, 0.3, 0.1]}] * 2, r"articles\[1\]\.name: 'a' is listed twice"),
        ("shoebox", r"articles: expected a list"),
        (["shoebox"], r"articles\[0\]: expected a mapping"),
    ],
)
def test_bad_articles_are_refused_naming_the_field(articles, message):
    with pytest.raises(InputError, match=message):
        compartment_from_entry(_entry(articles=articles), "f.yaml")


def test_an_unknown_key_in_a_compartment_entry_is_refused_naming_the_known_ones():
    entry = _entry()
    entry["articels"] = entry.pop("articles")
    with pytest.raises(
        InputError, match=r"compartments\[0\]\.articels: unknown key \(known: frame_id, size, articles\)"
    ):
        compartment_from_entry(entry, "f.yaml")


def test_the_cli_refuses_a_bad_article_with_one_line_and_exit_2(tmp_path):
    path = tmp_path / "compartments.yaml"
    path.write_text(yaml.safe_dump({"compartments": [_entry(articles=[{"name": "a", "size": [0.2, -1, 0.1]}])]}))
    with pytest.raises(InputError):
        load_compartments(path)
    bag = tmp_path / "missing.bag"
    bag.write_bytes(b"")
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "shelfscan.cli",
            "reconstruct",
            str(bag),
            "--compartments",
            str(path),
            "--out",
            str(tmp_path / "o"),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 2, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "articles[0].size[1]" in lines[0] and "Traceback" not in done.stderr
