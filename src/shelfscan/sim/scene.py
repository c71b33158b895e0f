"""The analytic shelf scene: every part is an axis-aligned cuboid in the compartment frame.

The same description renders the depth images (sim/sensor.py) and yields the exact ground-truth
projection (`analytic_projection`), so tests compare against geometry, not against a reconstruction.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from shelfscan.compartment import Article, Compartment
from shelfscan.config import FrontMap
from shelfscan.recon.grid import VoxelGrid, cell_index

ARRANGEMENTS = ("empty", "1-box", "1-stack", "2-boxes", "2-stacks", "4-boxes", "4-stacks")
# Beyond the thesis's seven, for box detection (README "Box detection"): boxes of different sizes
# side by side, gaps narrower than a box, a box set back behind a smaller one's front (partly
# hidden), two boxes flush side by side (one region in the map), and boxes turned a few degrees.
# And stored as warehouses store articles (the compartment names them): flush stacks two and three
# high, stacks whose upper box stands 1-4 mm further back, two articles in one compartment, a full
# row of five flush side by side.
PICKING_ARRANGEMENTS = (
    "mixed-sizes",
    "narrow-gaps",
    "set-back",
    "flush-pair",
    "rotated",
    "flush-stack",
    "offset-stack",
    "mixed-articles",
    "full-row",
)
SHOEBOX_M = (0.18, 0.30, 0.11)  # a smaller article: three stand 0.33 m high, under a 0.36 m compartment


@dataclass(frozen=True, kw_only=True)
class SceneParams:
    frame_id: str = "shelf_1_c2"
    width_m: float = 1.40
    depth_m: float = 0.50
    height_m: float = 0.36
    pillar_width_m: float = 0.05
    board_thickness_m: float = 0.02
    box_size_m: tuple[float, float, float] = (0.20, 0.32, 0.12)  # width (x), depth (y), height (z)
    # Front faces of boxes sit this far behind the compartment's front side (seeded uniform draw).
    box_front_offset_m: tuple[float, float] = (0.01, 0.15)
    box_x_jitter_m: float = 0.02
    stack_jitter_m: float = 0.01
    neighbour_width_m: float = 0.60  # visible part of each neighbouring compartment

    @property
    def compartment(self) -> Compartment:
        return Compartment(self.frame_id, self.width_m, self.depth_m, self.height_m)


@dataclass(frozen=True)
class Cuboid:
    """lo, hi: the bounds in the cuboid's own frame; yaw_deg: that frame turned about the vertical
    axis through the centre of its x-y bounds (a box standing a little askew; 0 for the rest)."""

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]
    kind: str  # "box" (in the compartment), "structure" (boards, pillars, back), "neighbour"
    yaw_deg: float = 0.0

    def to_yaml(self) -> dict:
        entry = {
            "kind": self.kind,
            "min": [round(float(v), 6) for v in self.lo],
            "max": [round(float(v), 6) for v in self.hi],
        }
        if self.yaw_deg:
            entry["yaw_deg"] = round(float(self.yaw_deg), 6)
        return entry

    def corners_xy(self) -> np.ndarray:
        """(4, 2): the footprint's corners in the scene's x-y, in order round it."""
        cx, cy = (self.lo[0] + self.hi[0]) / 2, (self.lo[1] + self.hi[1]) / 2
        a, b = (self.hi[0] - self.lo[0]) / 2, (self.hi[1] - self.lo[1]) / 2
        c, s = np.cos(np.radians(self.yaw_deg)), np.sin(np.radians(self.yaw_deg))
        local = np.array([(-a, -b), (a, -b), (a, b), (-a, b)])
        return np.array([cx, cy]) + local @ np.array([[c, -s], [s, c]]).T

    @property
    def x_range(self) -> tuple[float, float]:
        if not self.yaw_deg:
            return self.lo[0], self.hi[0]
        xs = self.corners_xy()[:, 0]
        return float(xs.min()), float(xs.max())

    @property
    def y_range(self) -> tuple[float, float]:
        if not self.yaw_deg:
            return self.lo[1], self.hi[1]
        ys = self.corners_xy()[:, 1]
        return float(ys.min()), float(ys.max())

    def front_face_y(self, x) -> np.ndarray:
        """The y of the front face (its local +y side) on the line x; -inf off its x-range. The
        front of a turned box also shows a sliver of its side, which is no front face."""
        x = np.asarray(x, np.float64)
        if not self.yaw_deg:
            return np.where((x >= self.lo[0]) & (x <= self.hi[0]), self.hi[1], -np.inf)
        p, q = self.corners_xy()[2], self.corners_xy()[3]
        t = (x - p[0]) / (q[0] - p[0])
        return np.where((t >= 0) & (t <= 1), p[1] + t * (q[1] - p[1]), -np.inf)

    def front_y(self, x0, x1=None) -> np.ndarray:
        """The largest y of the footprint over x in [x0, x1] (x1 None: on the line x = x0); -inf
        where the footprint has no point there. Arrays of x broadcast."""
        x0 = np.asarray(x0, np.float64)
        x1 = x0 if x1 is None else np.asarray(x1, np.float64)
        if not self.yaw_deg:
            return np.where((x1 >= self.lo[0]) & (x0 <= self.hi[0]), self.hi[1], -np.inf)
        corners = self.corners_xy()
        best = np.full(np.broadcast(x0, x1).shape, -np.inf)
        for n in range(4):
            p, q = corners[n], corners[(n + 1) % 4]
            best = np.where((p[0] >= x0) & (p[0] <= x1), np.maximum(best, p[1]), best)
            if p[0] != q[0]:
                for x in (x0, x1):  # where the edge crosses the slab's sides
                    t = (x - p[0]) / (q[0] - p[0])
                    best = np.where((t >= 0) & (t <= 1), np.maximum(best, p[1] + t * (q[1] - p[1])), best)
        return best


@dataclass(frozen=True)
class Scene:
    params: SceneParams
    arrangement: str
    cuboids: tuple[Cuboid, ...]

    @property
    def boxes(self) -> list[Cuboid]:
        return [c for c in self.cuboids if c.kind == "box"]

    @property
    def compartment(self) -> Compartment:
        """The compartment with the articles it stores: each box size the scene holds (the
        scene's standard box where it holds none), as the warehouse's records would list them."""
        sizes = sorted({tuple(round(hi - lo, 6) for lo, hi in zip(b.lo, b.hi)) for b in self.boxes})
        sizes = sizes or [tuple(self.params.box_size_m)]
        articles = tuple(
            Article("box_" + "x".join(f"{1000 * v:.0f}" for v in size), *map(float, size)) for size in sizes
        )
        return Compartment(*dataclasses.astuple(self.params.compartment)[:4], articles)

    def yaw_rad(self) -> np.ndarray:
        return np.radians(np.array([c.yaw_deg for c in self.cuboids], np.float64))

    def as_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        lo = np.array([c.lo for c in self.cuboids], np.float64)
        hi = np.array([c.hi for c in self.cuboids], np.float64)
        kinds = np.array([KINDS.index(c.kind) for c in self.cuboids], np.int64)
        return lo, hi, kinds


def _box_slots(arrangement: str) -> tuple[int, int]:
    """(boxes side by side, boxes per stack)."""
    if arrangement == "empty":
        return 0, 0
    count, _, kind = arrangement.partition("-")
    return int(count), (2 if kind.startswith("stack") else 1)


def _box(xc: float, front_y: float, z0: float, size: tuple[float, float, float]) -> Cuboid:
    w, d, h = size
    return Cuboid((xc - w / 2, front_y - d, z0), (xc + w / 2, front_y, z0 + h), "box")


def _picking_boxes(arrangement: str, params: SceneParams, rng: np.random.Generator) -> list[Cuboid]:
    """The PICKING_ARRANGEMENTS: fixed layouts with seeded jitter of position and set-back."""
    y_end, z_end = params.depth_m / 2, params.height_m / 2
    lo_off, hi_off = params.box_front_offset_m
    floor = -z_end
    jitter = lambda: rng.uniform(-params.box_x_jitter_m, params.box_x_jitter_m)  # noqa: E731
    front = lambda: y_end - rng.uniform(lo_off, hi_off)  # noqa: E731
    if arrangement == "mixed-sizes":
        sizes = [(0.30, 0.30, 0.20), (0.15, 0.25, 0.10), (0.25, 0.35, 0.30)]
        centres = [-0.4, 0.0, 0.4]
        return [_box(xc + jitter(), front(), floor, size) for xc, size in zip(centres, sizes, strict=True)]
    if arrangement == "narrow-gaps":
        w = params.box_size_m[0]
        gaps = rng.uniform(0.02, 0.05, 3)  # narrower than a box
        x = -(4 * w + gaps.sum()) / 2
        boxes = []
        for n in range(4):
            boxes.append(_box(x + w / 2, front(), floor, params.box_size_m))
            x += w + (gaps[n] if n < 3 else 0.0)
        return boxes
    if arrangement == "set-back":
        # a small shallow box in front, a standard one behind it, half of it hidden
        small = (0.16, 0.10, 0.08)
        xc = -0.2 + jitter()
        front_small = y_end - rng.uniform(0.01, 0.03)
        behind = y_end - rng.uniform(0.14, 0.16)
        return [_box(xc, front_small, floor, small), _box(xc + 0.1, behind, floor, params.box_size_m)]
    if arrangement == "flush-pair":
        w = params.box_size_m[0]
        xc, y = 0.1 + jitter(), front()
        return [_box(xc - w / 2, y, floor, params.box_size_m), _box(xc + w / 2, y, floor, params.box_size_m)]
    if arrangement == "rotated":
        # three boxes turned 2-5 degrees either way about their vertical axes
        boxes = []
        for xc in (-0.45, 0.0, 0.45):
            box = _box(xc + jitter(), y_end - rng.uniform(0.03, 0.12), floor, params.box_size_m)
            yaw = rng.choice([-1.0, 1.0]) * rng.uniform(2.0, 5.0)
            boxes.append(Cuboid(box.lo, box.hi, "box", yaw_deg=float(yaw)))
        return boxes
    return _article_boxes(arrangement, params, rng, front, jitter)


def _stack(xc: float, front_y: float, floor: float, size, levels: int, set_back_m=(0.0, 0.0), rng=None) -> list:
    """A stack of `levels` boxes of one size, each set back from the one below by a draw from set_back_m."""
    boxes, z0 = [], floor
    for level in range(levels):
        if level and rng is not None:
            front_y -= rng.uniform(*set_back_m)
        boxes.append(_box(xc, front_y, z0, size))
        z0 += size[2]
    return boxes


def _article_boxes(arrangement: str, params: SceneParams, rng: np.random.Generator, front, jitter) -> list[Cuboid]:
    """The arrangements of stored articles (flush or nearly so: the map alone cannot part them all)."""
    floor = -params.height_m / 2
    if arrangement == "flush-stack":  # two and three high, each box's front flush with the one below
        return _stack(-0.3 + jitter(), front(), floor, SHOEBOX_M, 2) + _stack(
            0.25 + jitter(), front(), floor, SHOEBOX_M, 3
        )
    if arrangement == "offset-stack":  # each upper box 1-4 mm behind the one below
        return [
            box
            for xc in (-0.45, 0.0, 0.45)
            for box in _stack(xc + jitter(), front(), floor, params.box_size_m, 2, (0.001, 0.004), rng)
        ]
    if arrangement == "mixed-articles":  # a flush stack of one article, a flush pair of another
        wide = (0.26, 0.30, 0.16)
        xc, y = 0.25 + jitter(), front()
        pair = [_box(xc - wide[0] / 2, y, floor, wide), _box(xc + wide[0] / 2, y, floor, wide)]
        return _stack(-0.45 + jitter(), front(), floor, params.box_size_m, 2) + pair
    if arrangement == "full-row":  # five side by side, flush
        w, y = params.box_size_m[0], front()
        x0 = -2 * w + jitter()
        return [_box(x0 + n * w, y, floor, params.box_size_m) for n in range(5)]
    raise ValueError(f"arrangement must be one of {ARRANGEMENTS + PICKING_ARRANGEMENTS}, got {arrangement!r}")


def build_scene(arrangement: str, params: SceneParams, rng: np.random.Generator) -> Scene:
    if arrangement not in ARRANGEMENTS + PICKING_ARRANGEMENTS:
        raise ValueError(f"arrangement must be one of {ARRANGEMENTS + PICKING_ARRANGEMENTS}, got {arrangement!r}")
    x_end, y_end, z_end = params.width_m / 2, params.depth_m / 2, params.height_m / 2
    t, pw, nw = params.board_thickness_m, params.pillar_width_m, params.neighbour_width_m
    outer = x_end + pw + nw  # the shelf continues into the neighbouring compartments
    parts = [
        Cuboid((-outer, -y_end, -z_end - t), (outer, y_end, -z_end), "structure"),  # floor board
        Cuboid((-outer, -y_end, z_end), (outer, y_end, z_end + t), "structure"),  # ceiling board
        Cuboid((-outer, -y_end - t, -z_end - 3 * t), (outer, -y_end, z_end + 3 * t), "structure"),  # back panel
        Cuboid((x_end, -y_end, -z_end - t), (x_end + pw, y_end, z_end + t), "structure"),  # pillar at +x
        Cuboid((-x_end - pw, -y_end, -z_end - t), (-x_end, y_end, z_end + t), "structure"),  # pillar at -x
    ]
    bw, bd, bh = params.box_size_m
    lo_off, hi_off = params.box_front_offset_m
    if arrangement in PICKING_ARRANGEMENTS:
        parts += _picking_boxes(arrangement, params, rng)
    side_by_side, per_stack = _box_slots(arrangement) if arrangement in ARRANGEMENTS else (0, 0)
    for n in range(side_by_side):
        # "placed uniformly": slot centres split the width into equal parts
        xc = -x_end + (n + 0.5) * params.width_m / side_by_side
        xc += rng.uniform(-params.box_x_jitter_m, params.box_x_jitter_m)
        front = y_end - rng.uniform(lo_off, hi_off)
        for level in range(per_stack):
            if level:
                # a stacked box sits a little askew and set back, never overhanging forwards: an
                # overhang would hide a strip of the box below from any camera above it
                xc += rng.uniform(-params.stack_jitter_m, params.stack_jitter_m)
                front -= rng.uniform(0.0, params.stack_jitter_m)
            z0 = -z_end + level * bh
            parts.append(Cuboid((xc - bw / 2, front - bd, z0), (xc + bw / 2, front, z0 + bh), "box"))
    # Neighbouring compartments hold a box each so the view beyond the pillars is not empty.
    for side in (-1, 1):
        xc = side * (x_end + pw + rng.uniform(0.15, nw - 0.15))
        front = y_end - rng.uniform(lo_off, hi_off)
        parts.append(Cuboid((xc - bw / 2, front - bd, -z_end), (xc + bw / 2, front, -z_end + bh), "neighbour"))
    return Scene(params, arrangement, tuple(parts))


def _fronts(scene: Scene, voxel_size_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per voxel row (i, k): the front-most voxel j that any solid intersects (cells half-open
    [iv, (i+1)v), solids closed; j_min - 1 where none), that solid's front y, and its kind (the index
    into KINDS; -1 where none)."""
    grid = VoxelGrid.for_compartment(scene.params.compartment, voxel_size_m)
    v = voxel_size_m
    n_x, n_y, n_z = grid.shape
    best_j = np.full((n_x, n_z), grid.j_min - 1, np.int64)
    best_y = np.full((n_x, n_z), -np.inf)
    kind = np.full((n_x, n_z), -1, np.int64)
    for c in scene.cuboids:
        (x_lo, x_hi), (y_lo, y_hi) = c.x_range, c.y_range
        i0, i1 = max(cell_index(x_lo, v), grid.i_min), min(cell_index(x_hi, v), grid.i_max)
        k0, k1 = max(cell_index(c.lo[2], v), grid.k_min), min(cell_index(c.hi[2], v), grid.k_max)
        j_front = min(cell_index(y_hi, v), grid.j_max)
        if i0 > i1 or k0 > k1 or j_front < grid.j_min or cell_index(y_lo, v) > grid.j_max:
            continue
        cells = (slice(i0 - grid.i_min, i1 - grid.i_min + 1), slice(k0 - grid.k_min, k1 - grid.k_min + 1))
        if c.yaw_deg:  # turned: the front is highest over each column's x-interval, column by column
            i = np.arange(i0, i1 + 1)
            front = c.front_y(i * v, (i + 1) * v * (1 - 1e-12))
            j_column = [min(cell_index(y, v), grid.j_max) if np.isfinite(y) else grid.j_min - 1 for y in front]
            j_here, y_here = np.asarray(j_column)[:, None], front[:, None]
        else:
            j_here, y_here = np.int64(j_front), y_hi
        nearer = y_here > best_y[cells]
        kind[cells] = np.where(nearer, KINDS.index(c.kind), kind[cells])
        best_j[cells] = np.maximum(best_j[cells], j_here)
        best_y[cells] = np.maximum(best_y[cells], y_here)
    return best_j, best_y, kind


KINDS = ("box", "structure", "neighbour")


def analytic_projection(scene: Scene, voxel_size_m: float, front_map: FrontMap = FrontMap.QUANTISED) -> np.ndarray:
    """Eq. 2.13 evaluated on the true solids: for each voxel row (i, k), the front-most voxel j that
    any solid intersects (cells half-open [iv, (i+1)v), solids closed), as Alg. 2 would find it;
    sub-voxel: the distance from the front side back to the front-most solid's front in the cell."""
    grid = VoxelGrid.for_compartment(scene.params.compartment, voxel_size_m)
    best_j, best_y, _ = _fronts(scene, voxel_size_m)
    if front_map is FrontMap.SUBVOXEL:
        D = np.maximum(scene.params.depth_m / 2 - best_y, 0.0)
    else:
        D = voxel_size_m * (grid.j_max - best_j)
    D[best_j < grid.j_min] = grid.fall_through_m  # no solid in the row
    return D.astype(np.float32)


def box_front_cells(scene: Scene, voxel_size_m: float) -> np.ndarray:
    """The projection cells whose first surface is a box's (what a picker reads the map for)."""
    return _fronts(scene, voxel_size_m)[2] == KINDS.index("box")


def edge_mask(scene: Scene, voxel_size_m: float, margin_cells: int = 1) -> np.ndarray:
    """True for projection cells within `margin_cells` of a solid's x or z edge or the grid border:
    there the true answer flips between neighbouring voxels under sub-millimetre changes."""
    grid = VoxelGrid.for_compartment(scene.params.compartment, voxel_size_m)
    v = voxel_size_m
    n_x, n_z = grid.projection_shape
    mask = np.zeros((n_x, n_z), bool)
    m = margin_cells
    mask[: m + 1, :] = mask[-m - 1 :, :] = True
    mask[:, : m + 1] = mask[:, -m - 1 :] = True
    for c in scene.cuboids:
        (x_lo, x_hi), (y_lo, y_hi) = c.x_range, c.y_range
        if cell_index(y_lo, v) > grid.j_max or cell_index(y_hi, v) < grid.j_min:
            continue
        k0, k1 = cell_index(c.lo[2], v) - grid.k_min, cell_index(c.hi[2], v) - grid.k_min
        i0, i1 = cell_index(x_lo, v) - grid.i_min, cell_index(x_hi, v) - grid.i_min
        ks = slice(max(k0 - m, 0), max(min(k1 + m + 1, n_z), 0))
        is_ = slice(max(i0 - m, 0), max(min(i1 + m + 1, n_x), 0))
        for edge in (i0, i1):
            mask[max(edge - m, 0) : max(min(edge + m + 1, n_x), 0), ks] = True
        for edge in (k0, k1):
            mask[is_, max(edge - m, 0) : max(min(edge + m + 1, n_z), 0)] = True
    return mask
