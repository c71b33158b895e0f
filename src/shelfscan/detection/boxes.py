"""A reference box detector on one compartment's front-side map D[i', k'] (eq. 2.13), classical and
documented, no learned model:

1. Background: cells with no surface (the grid's fall-through), the back panel and anything within
   `back_margin_m` of it.
2. Structure: cells within `structure_depth_m` (at least one voxel) of the front side that are
   connected to the map's border: the boards and pillars, which lie exactly on the compartment's
   boundary (eq. 2.5-2.7 put them in the border cells).
3. Faces: the remaining cells, joined where 4-neighbours differ in depth by at most the depth step
   (`depth_step_m`, at least 2 voxels): a box's front face is near-planar and parallel to the front
   side, so its cells are one such component, and depth discontinuities separate faces.
4. A component whose outline steps (its columns' or rows' extent changes by more than `min_face_m`)
   is either one face partly hidden by a box in front of it (the cells its rectangle leaves out are
   mostly nearer): then its largest visible rectangle is the face, where a suction cup can reach;
   or two touching boxes of different sizes: then it is cut there into rectangles.
5. A face whose rows (stacked boxes) or columns (boxes side by side) step in depth between two
   flat bands is cut at the step (split "depth"): fronts closer than the depth step. On a sub-voxel
   map a step of `subvoxel_step_m` parts them; on the quantised map, a voxel (split.StepRule). A
   turned box's front slopes along x: no two flat bands, no cut.
6. Where the compartment names its articles, a region whose extent is a whole multiple of an
   article's width (side by side) or height (a stack) is cut into article-sized faces along the
   seam the map supports best: a sub-voxel depth step, a notch in the outline, else the multiple
   (split.split_by_article), instead of at its depth steps (5: a pose drifting along the scan
   leaves a step across a flush row); a region that fits no article is cut at its depth steps,
   then each piece as the articles say. Each face says which article it is and how it was parted.
7. Each rectangle narrower or lower than `min_face_m`, or covering less than `min_fill` of its
   bounding box, is dropped; the others are faces: their x and z extent in the compartment frame,
   distance from the front side (the median of the cells), the pick point (the face's centre) and a
   confidence (fill x planarity: 1 - residual RMS of a plane fit over the depth step).

Faces that touch at the same depth are one component: the map alone cannot separate them without
the articles (evaluation scores both ways, with and without articles).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from scipy import ndimage

from shelfscan.compartment import Article, Compartment
from shelfscan.config import DetectParams, FrontMap
from shelfscan.detection.split import StepRule, article_fit, split_at_steps, split_by_article
from shelfscan.errors import InputError
from shelfscan.recon.grid import VoxelGrid


@dataclass(frozen=True)
class BoxFace:
    """A box front face in the compartment frame (m); distance_m is from the front side back."""

    x_min_m: float
    x_max_m: float
    z_min_m: float
    z_max_m: float
    distance_m: float
    confidence: float = 1.0
    article: str = ""  # the compartment's article this face matched ("" where none did)
    split: str = "none"  # how the face was parted from its region: none, depth, outline, article

    @property
    def pick_point(self) -> tuple[float, float, float]:
        """(x, z, distance): the face's centre, where a suction cup goes."""
        return ((self.x_min_m + self.x_max_m) / 2, (self.z_min_m + self.z_max_m) / 2, self.distance_m)

    @property
    def area_m2(self) -> float:
        return max(self.x_max_m - self.x_min_m, 0.0) * max(self.z_max_m - self.z_min_m, 0.0)

    def iou(self, other: BoxFace) -> float:
        """Intersection over union of the two faces' rectangles in the x-z plane."""
        w = min(self.x_max_m, other.x_max_m) - max(self.x_min_m, other.x_min_m)
        h = min(self.z_max_m, other.z_max_m) - max(self.z_min_m, other.z_min_m)
        inter = max(w, 0.0) * max(h, 0.0)
        union = self.area_m2 + other.area_m2 - inter
        return inter / union if union > 0 else 0.0

    def to_json(self) -> dict:
        x, z, d = self.pick_point
        return {
            **{k: round(v, 6) if isinstance(v, float) else v for k, v in asdict(self).items()},
            "pick_point_m": [round(x, 6), round(z, 6), round(d, 6)],
        }


def depth_step_m(params: DetectParams, voxel_size_m: float) -> float:
    """Neighbours further apart in depth than this are different surfaces: the parameter, but at
    least two voxels (the map's own quantisation)."""
    return max(params.depth_step_m, 2 * voxel_size_m)


def structure_mask(D: np.ndarray, grid: VoxelGrid, params: DetectParams) -> np.ndarray:
    """Near-front cells connected to the map's border: boards and pillars."""
    near_front = np.isfinite(D) & (D <= max(params.structure_depth_m, grid.voxel_size_m))
    labels, _ = ndimage.label(near_front)
    border = np.unique(np.concatenate([labels[0, :], labels[-1, :], labels[:, 0], labels[:, -1]]))
    return np.isin(labels, border[border > 0])


def face_components(D: np.ndarray, candidates: np.ndarray, step_m: float) -> np.ndarray:
    """Labels (0 = none, 1..n) of the candidate cells joined where 4-neighbours differ by <= step_m."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    n_x, n_z = D.shape
    index = np.arange(n_x * n_z).reshape(n_x, n_z)
    with np.errstate(invalid="ignore"):
        along_x = candidates[:-1, :] & candidates[1:, :] & (np.abs(D[:-1, :] - D[1:, :]) <= step_m)
        along_z = candidates[:, :-1] & candidates[:, 1:] & (np.abs(D[:, :-1] - D[:, 1:]) <= step_m)
    rows = np.concatenate([index[:-1, :][along_x], index[:, :-1][along_z]])
    cols = np.concatenate([index[1:, :][along_x], index[:, 1:][along_z]])
    graph = coo_matrix((np.ones(len(rows), np.int8), (rows, cols)), shape=(n_x * n_z, n_x * n_z))
    _, labels = connected_components(graph, directed=False)
    # renumber the candidates' components 1..n (every other cell is its own component: 0)
    labels = labels.reshape(n_x, n_z)
    out = np.zeros((n_x, n_z), np.int64)
    _, out[candidates] = np.unique(labels[candidates], return_inverse=True)
    out[candidates] += 1
    return out


def _runs(extent_lo: np.ndarray, extent_hi: np.ndarray, present: np.ndarray, jump: int) -> list[tuple[int, int]]:
    """Runs (first, last) of consecutive present lines whose [lo, hi] extent changes by at most
    `jump` cells from one line to the next."""
    lines = np.flatnonzero(present)
    if not len(lines):
        return []
    steps = np.zeros(len(present), bool)
    steps[1:] = (np.abs(np.diff(extent_lo)) > jump) | (np.abs(np.diff(extent_hi)) > jump)
    starts = np.ones(len(lines), bool)
    starts[1:] = (np.diff(lines) > 1) | steps[lines[1:]]
    ends = np.append(starts[1:], True)
    return list(zip(lines[starts].tolist(), lines[ends].tolist()))


def _rectangles(mask: np.ndarray, jump: int, depth: int = 0) -> list[np.ndarray]:
    """Cut a component's mask where its columns' (then rows') extent steps by more than `jump`."""
    for axis in (0, 1):
        lines = mask if axis == 0 else mask.T
        present = lines.any(axis=1)
        first = np.where(present, lines.argmax(axis=1), 0)
        last = np.where(present, lines.shape[1] - 1 - lines[:, ::-1].argmax(axis=1), 0)
        runs = _runs(first, last, present, jump)
        if len(runs) > 1 and depth < 4:
            parts = []
            for a, b in runs:
                part = np.zeros_like(mask)
                if axis == 0:
                    part[a : b + 1, :] = mask[a : b + 1, :]
                else:
                    part[:, a : b + 1] = mask[:, a : b + 1]
                parts += _rectangles(part, jump, depth + 1)
            return parts
    return [mask]


def largest_rectangle(mask: np.ndarray) -> tuple[int, int, int, int]:
    """(i0, i1, k0, k1), inclusive: the largest axis-aligned rectangle of True cells (the classic
    histogram sweep, O(cells)); where a face is partly hidden, the part a suction cup can reach."""
    n_x, n_z = mask.shape
    heights = np.zeros(n_z, np.int64)
    best, best_area = (0, -1, 0, -1), 0
    for i in range(n_x):
        heights = np.where(mask[i], heights + 1, 0)
        stack: list[int] = []
        for k in range(n_z + 1):
            h = heights[k] if k < n_z else 0
            while stack and heights[stack[-1]] >= h:
                top = stack.pop()
                left = stack[-1] + 1 if stack else 0
                area = int(heights[top]) * (k - left)
                if area > best_area:
                    best_area, best = area, (i - int(heights[top]) + 1, i, left, k - 1)
            stack.append(k)
    return best


def merge_touching(faces: list[BoxFace], step_m: float, gap_m: float) -> list[BoxFace]:
    """Faces whose rectangles touch (within gap_m) and whose distances differ by at most step_m,
    merged into one: the regions of touching faces at one depth (how evaluation scores regions)."""
    merged = list(faces)
    n = 0
    while n < len(merged):
        for m in range(n + 1, len(merged)):
            f, g = merged[n], merged[m]
            touch = (
                f.x_min_m <= g.x_max_m + gap_m
                and g.x_min_m <= f.x_max_m + gap_m
                and f.z_min_m <= g.z_max_m + gap_m
                and g.z_min_m <= f.z_max_m + gap_m
            )
            if touch and abs(f.distance_m - g.distance_m) <= step_m:
                weight = f.area_m2 / max(f.area_m2 + g.area_m2, 1e-12)
                merged[n] = BoxFace(
                    x_min_m=min(f.x_min_m, g.x_min_m),
                    x_max_m=max(f.x_max_m, g.x_max_m),
                    z_min_m=min(f.z_min_m, g.z_min_m),
                    z_max_m=max(f.z_max_m, g.z_max_m),
                    distance_m=weight * f.distance_m + (1 - weight) * g.distance_m,
                    confidence=min(f.confidence, g.confidence),
                )
                del merged[m]
                break
        else:
            n += 1
    return merged


def _hidden_by_nearer(component: np.ndarray, depths: np.ndarray, distance_m: float, step_m: float) -> bool:
    """Is the part of its bounding box a component leaves out mostly nearer surface (a box in front:
    one face partly hidden), rather than background or deeper faces (two faces of one depth)?"""
    notch = ~component
    if not notch.any():
        return False
    with np.errstate(invalid="ignore"):
        nearer = np.isfinite(depths) & (depths < distance_m - step_m)
    return bool(nearer[notch].mean() >= 0.5)


def step_rule(params: DetectParams, voxel_size_m: float, front_map: FrontMap) -> StepRule:
    """When a face's bands are different fronts: a sub-voxel map resolves subvoxel_step_m; the
    quantised map moves in whole voxels, so a step is a voxel or more (0.75 v of row medians) and
    its bands are flat to half a voxel."""
    if front_map is FrontMap.SUBVOXEL:
        return StepRule(params.subvoxel_step_m, params.subvoxel_flat_m)
    return StepRule(0.75 * voxel_size_m, 0.5 * voxel_size_m)


def detect_boxes(
    D: np.ndarray,
    grid: VoxelGrid,
    compartment: Compartment,
    params: DetectParams = DetectParams(),
    *,
    front_map: FrontMap = FrontMap.SUBVOXEL,
    articles: tuple[Article, ...] | None = None,
) -> list[BoxFace]:
    """The visible box front faces of one compartment's map (sub-voxel or quantised, as front_map
    says), largest first; articles: those to part regions by (None: the compartment's, (): none)."""
    articles = compartment.articles if articles is None else tuple(articles)
    rule = step_rule(params, grid.voxel_size_m, front_map)
    D = np.asarray(D)
    if D.shape != grid.projection_shape:
        raise InputError(f"projection: shape {D.shape}, the compartment's grid gives {grid.projection_shape}")
    v = grid.voxel_size_m
    step_m = depth_step_m(params, v)
    finite = np.isfinite(D)
    with np.errstate(invalid="ignore"):
        background = ~finite | (D >= min(compartment.depth_m - params.back_margin_m, grid.fall_through_m - v / 2))
    candidates = ~background & ~structure_mask(D, grid, params)
    labels = face_components(D, candidates, step_m)
    x_end, _, z_end = compartment.half_extents_m
    min_cells = max(int(np.floor(params.min_face_m / v)), 1)
    faces = []
    for n, window in enumerate(ndimage.find_objects(labels), start=1):
        if window is None:
            continue
        component = labels[window] == n
        depths_window = D[window]
        outline = _rectangles(component, jump=min_cells)
        split = "outline" if len(outline) > 1 else "none"
        if len(outline) > 1 and _hidden_by_nearer(
            component, depths_window, float(np.median(depths_window[component])), step_m
        ):
            # one face, partly hidden by a box in front: its largest visible rectangle
            i0, i1, k0, k1 = largest_rectangle(component)
            outline = [np.zeros_like(component)]
            outline[0][i0 : i1 + 1, k0 : k1 + 1] = True
            split = "none"
        parts = []
        for part in outline:
            if article_fit(part, articles, v) is not None:
                # the articles say what the region holds: parted at their multiples, along the
                # seams the map supports (a depth step there among them), not at every depth step a
                # drifting pose leaves across a flush row
                stepped, kind = [part], split
            else:
                stepped = [
                    column
                    for row in split_at_steps(part, depths_window, min_cells, rule, axis=1)
                    for column in split_at_steps(row, depths_window, min_cells, rule, axis=0)
                ]
                kind = "depth" if len(stepped) > 1 else split
            for piece in stepped:  # each piece as the articles say (as it is where none fits)
                parts += [
                    (mask, kind if how == "none" else how, name)
                    for mask, how, name in split_by_article(piece, depths_window, articles, v, rule)
                ]
        for mask, how, article in parts:
            if not mask.any():
                continue
            i_cells, k_cells = np.nonzero(mask)
            i0, i1 = i_cells.min(), i_cells.max()
            k0, k1 = k_cells.min(), k_cells.max()
            if (i1 - i0 + 1) * v < params.min_face_m or (k1 - k0 + 1) * v < params.min_face_m:
                continue
            fill = mask.sum() / ((i1 - i0 + 1) * (k1 - k0 + 1))
            if fill < params.min_fill:
                continue
            depths = D[window][mask].astype(np.float64)
            # planarity: a plane d = a + b i + c k fitted to the cells
            A = np.column_stack([np.ones(len(depths)), i_cells, k_cells]).astype(np.float64)
            residual = depths - A @ np.linalg.lstsq(A, depths, rcond=None)[0]
            rms = float(np.sqrt(np.mean(residual**2)))
            i_first, k_first = window[0].start + i0, window[1].start + k0
            i_last, k_last = window[0].start + i1, window[1].start + k1
            faces.append(
                BoxFace(
                    x_min_m=float(max((grid.i_min + i_first) * v, -x_end)),
                    x_max_m=float(min((grid.i_min + i_last + 1) * v, x_end)),
                    z_min_m=float(max((grid.k_min + k_first) * v, -z_end)),
                    z_max_m=float(min((grid.k_min + k_last + 1) * v, z_end)),
                    distance_m=float(np.median(depths)),
                    confidence=float(fill * max(0.0, 1.0 - rms / step_m)),
                    article=article,
                    split=how,
                )
            )
    return sorted(faces, key=lambda f: -f.area_m2)
