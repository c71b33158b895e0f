"""Truth and scores of box detection: the front faces a camera moving in the front plane can see,
from a simulated scene's cuboids, and how well a detector's faces match them.

Truth: the compartment's front side is rasterised at 1 mm; each raster cell sees the solid whose
front (largest y) is nearest among those whose x-z footprint holds it. A box's visible face is the
bounding box of the cells it is seen in; a box partly hidden behind another's front (seen over less
than 95 % of that rectangle): the largest rectangle of what is visible, where a suction cup can
reach. Its pick point is that rectangle's centre, its distance from the front side exact. Visible parts
smaller than `min_face_m` in x or z are no face.

Faces that touch at the same depth cannot be told apart in the map, so scores come both ways:
per face (every box its own face) and per region (visible faces that touch, within the detector's
depth step, merged into one; the detected faces merged by the same rule).

Scores: detections are matched one-to-one to truth faces at IoU >= 0.5 in the x-z plane, highest
IoU first. precision = matched / detected (1 where nothing was detected), recall = matched / true
(1 where nothing is there); pick errors in x, z and depth (mm) of the matched pairs; a true face is
`pickable` when its match's pick point lies within `pick_tolerance_m` in each axis;
pick_success = pickable / true faces (1 for an empty compartment) — what a robot picking every
visible box would achieve.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy import ndimage

from shelfscan.config import DetectParams
from shelfscan.detection.boxes import BoxFace, depth_step_m, largest_rectangle, merge_touching
from shelfscan.sim.scene import Scene

RASTER_M = 0.001
IOU_MATCH = 0.5
HIDDEN_FILL = 0.95  # a box face seen over less of its rectangle than this is partly hidden


def _visible_labels(scene: Scene) -> tuple[np.ndarray, np.ndarray, np.ndarray, list]:
    """(x centres, z centres, label per raster cell: index into boxes or -1, boxes)."""
    x_end, y_end, z_end = scene.params.compartment.half_extents_m
    xs = np.arange(-x_end + RASTER_M / 2, x_end, RASTER_M)
    zs = np.arange(-z_end + RASTER_M / 2, z_end, RASTER_M)
    best_y = np.full((len(xs), len(zs)), -np.inf)
    label = np.full((len(xs), len(zs)), -1, np.int64)
    boxes = scene.boxes
    for cuboid in scene.cuboids:
        front = cuboid.front_y(xs)  # per raster column (a turned box's front varies along x)
        inside = np.outer(np.isfinite(front), (zs >= cuboid.lo[2]) & (zs <= cuboid.hi[2]))
        nearer = inside & (front[:, None] > best_y)
        best_y = np.where(nearer, front[:, None], best_y)
        # a box's face is where its front face is what is seen (not the sliver of a turned box's side)
        on_face = np.isclose(cuboid.front_face_y(xs), front, rtol=0.0, atol=1e-9)[:, None]
        label[nearer] = -1
        if cuboid.kind == "box":
            label[nearer & on_face] = boxes.index(cuboid)
    return xs, zs, label, boxes


def _fill(mask: np.ndarray) -> float:
    """The share of its bounding box a mask covers."""
    i_cells, k_cells = np.nonzero(mask)
    return mask.sum() / ((np.ptp(i_cells) + 1) * (np.ptp(k_cells) + 1))


def _face(mask: np.ndarray, xs: np.ndarray, zs: np.ndarray, distance_m: float) -> BoxFace:
    i_cells, k_cells = np.nonzero(mask)
    return BoxFace(
        x_min_m=float(xs[i_cells.min()] - RASTER_M / 2),
        x_max_m=float(xs[i_cells.max()] + RASTER_M / 2),
        z_min_m=float(zs[k_cells.min()] - RASTER_M / 2),
        z_max_m=float(zs[k_cells.max()] + RASTER_M / 2),
        distance_m=distance_m,
    )


def true_faces(
    scene: Scene, voxel_size_m: float, params: DetectParams = DetectParams(), *, merged: bool = False
) -> list[BoxFace]:
    """The visible box front faces; merged: faces that touch within the detector's depth step at this
    voxel size as one region."""
    step_m = depth_step_m(params, voxel_size_m)
    xs, zs, label, boxes = _visible_labels(scene)
    y_end = scene.params.compartment.half_extents_m[1]
    # distance from the front side at the face's centre (a turned box's front slopes)
    distance = [y_end - float(b.front_y((b.lo[0] + b.hi[0]) / 2)) for b in boxes]
    masks = {n: label == n for n in range(len(boxes)) if (label == n).any()}
    groups = [[n] for n in masks]
    if merged:
        parent = {n: n for n in masks}

        def root(n):
            while parent[n] != n:
                n = parent[n]
            return n

        grown = {n: ndimage.binary_dilation(m) for n, m in masks.items()}
        for a in masks:
            for b in masks:
                if a < b and abs(distance[a] - distance[b]) <= step_m and (grown[a] & masks[b]).any():
                    parent[root(b)] = root(a)
        by_root: dict[int, list[int]] = {}
        for n in masks:
            by_root.setdefault(root(n), []).append(n)
        groups = list(by_root.values())
    faces = []
    for group in groups:
        mask = np.logical_or.reduce([masks[n] for n in group])
        if len(group) == 1 and _fill(mask) < HIDDEN_FILL:
            # partly hidden behind a box in front: its largest visible rectangle
            i0, i1, k0, k1 = largest_rectangle(mask)
            mask = np.zeros_like(mask)
            mask[i0 : i1 + 1, k0 : k1 + 1] = True
        face = _face(mask, xs, zs, float(np.mean([distance[n] for n in group])))
        if len(group) == 1 and boxes[group[0]].yaw_deg:  # the sloping front's distance at the pick point
            face = dataclasses.replace(face, distance_m=y_end - float(boxes[group[0]].front_y(face.pick_point[0])))
        if min(face.x_max_m - face.x_min_m, face.z_max_m - face.z_min_m) >= params.min_face_m:
            faces.append(face)
    return faces


def match(detected: list[BoxFace], truth: list[BoxFace]) -> list[tuple[int, int]]:
    """One-to-one (detected index, true index) pairs at IoU >= 0.5, highest IoU first."""
    pairs = sorted(
        ((d.iou(t), i, j) for i, d in enumerate(detected) for j, t in enumerate(truth)),
        reverse=True,
    )
    used_d, used_t, out = set(), set(), []
    for iou, i, j in pairs:
        if iou < IOU_MATCH:
            break
        if i not in used_d and j not in used_t:
            used_d.add(i)
            used_t.add(j)
            out.append((i, j))
    return out


def pickable_faces(detected: list[BoxFace], truth: list[BoxFace], params: DetectParams = DetectParams()) -> np.ndarray:
    """Per true face: whether its matched detection's pick point lies within the tolerance."""
    out = np.zeros(len(truth), bool)
    for i, j in match(detected, truth):
        out[j] = bool(
            np.all(np.abs(np.subtract(detected[i].pick_point, truth[j].pick_point)) <= params.pick_tolerance_m + 1e-9)
        )
    return out


def score_faces(detected: list[BoxFace], truth: list[BoxFace], params: DetectParams = DetectParams()) -> dict:
    pairs = match(detected, truth)
    errors = np.array([np.subtract(detected[i].pick_point, truth[j].pick_point) for i, j in pairs], np.float64).reshape(
        -1, 3
    )
    pickable = int(pickable_faces(detected, truth, params).sum())
    out = {
        "true": len(truth),
        "detected": len(detected),
        "matched": len(pairs),
        "precision": len(pairs) / len(detected) if detected else 1.0,
        "recall": len(pairs) / len(truth) if truth else 1.0,
        "pickable": pickable,
        "pick_success": pickable / len(truth) if truth else 1.0,
    }
    for axis, name in enumerate(("x", "z", "depth")):
        column = np.abs(errors[:, axis]) * 1e3
        out[f"pick_error_{name}_mm_median"] = float(np.median(column)) if len(column) else float("nan")
        out[f"pick_error_{name}_mm_max"] = float(column.max()) if len(column) else float("nan")
    return out


def score_detection(
    detected: list[BoxFace], scene: Scene, voxel_size_m: float, params: DetectParams = DetectParams()
) -> dict:
    """Scores per face and per region (touching same-depth faces merged)."""
    # regions: touching faces at one depth merged, on both sides by the same rule
    regions = merge_touching(detected, depth_step_m(params, voxel_size_m), 1.5 * voxel_size_m)
    return {
        "faces": score_faces(detected, true_faces(scene, voxel_size_m, params), params),
        "regions": score_faces(regions, true_faces(scene, voxel_size_m, params, merged=True), params),
    }
