"""Parting one face region of a front-side map into the boxes it holds: where its fronts step in
depth between flat bands (stacked or side-by-side boxes whose fronts differ), and, where the
compartment names the articles it stores, where the region's extent is a whole multiple of an
article's width (boxes side by side, cut in x) or height (a stack, cut in z).

A part is (mask, split, article): its cells in the region's window, how it was parted ("none",
"depth", "outline", "article") and the article it is ("" when none matched)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shelfscan.compartment import Article

SPLITS = ("none", "depth", "outline", "article")


@dataclass(frozen=True)
class StepRule:
    """When two bands of a region are different fronts: their depths differ by at least step_m and
    nine lines in ten lie within flat_m of their band's depth."""

    step_m: float
    flat_m: float


def nan_medians(values: np.ndarray) -> np.ndarray:
    """Each row's median over its non-NaN entries (NaN where it has none), as np.median of those
    entries gives: one sort of the whole array (np.nanmedian goes through masked arrays, 10x slower)."""
    ordered = np.sort(values, axis=1)  # NaN sorts last
    n = np.count_nonzero(~np.isnan(values), axis=1)
    lo = np.take_along_axis(ordered, np.maximum((n - 1) // 2, 0)[:, None], axis=1)[:, 0]
    hi = np.take_along_axis(ordered, np.maximum(n // 2, 0)[:, None], axis=1)[:, 0]
    out = (lo + hi) / 2
    out[n == 0] = np.nan
    return out


def line_medians(mask: np.ndarray, depths: np.ndarray, axis: int) -> np.ndarray:
    """The median depth of each line of the mask across `axis` (axis 1: rows k', axis 0: columns i');
    NaN for lines with fewer than 3 cells."""
    lines = mask.T if axis == 1 else mask
    values = depths.T if axis == 1 else depths
    medians = nan_medians(np.where(lines, values, np.nan))
    medians[lines.sum(axis=1) < 3] = np.nan
    return medians


def _cut(mask: np.ndarray, at: int, axis: int) -> tuple[np.ndarray, np.ndarray]:
    """The mask's lines before `at` along axis (0: columns i', 1: rows k') and from it on."""
    before, after = np.zeros_like(mask), np.zeros_like(mask)
    if axis == 0:
        before[:at, :], after[at:, :] = mask[:at, :], mask[at:, :]
    else:
        before[:, :at], after[:, at:] = mask[:, :at], mask[:, at:]
    return before, after


def split_at_steps(mask: np.ndarray, depths: np.ndarray, min_cells: int, rule: StepRule, axis: int) -> list[np.ndarray]:
    """Cut a face where its lines (rows for axis 1: stacked boxes; columns for axis 0: boxes side by
    side) step in depth between two flat bands, recursively. A turned box's front slopes along x:
    no two flat bands, no cut."""
    medians = line_medians(mask, depths, axis)
    present = np.flatnonzero(np.isfinite(medians))
    if len(present) < 2 * min_cells:
        return [mask]
    m = medians[present]
    if m.max() - m.min() < rule.step_m:  # no two bands can be a step apart (most faces: flat)
        return [mask]
    # the seam: the cut that fits two flat bands best (least absolute deviation from their depths),
    # every cut at once: row c of `before` holds m[:cuts[c]], of `after` m[cuts[c]:], NaN elsewhere
    cuts = np.arange(min_cells, len(m) - min_cells + 1)
    before = np.where(np.arange(len(m))[None, :] < cuts[:, None], m[None, :], np.nan)
    after = np.where(np.isnan(before), m[None, :], np.nan)
    low_all, high_all = nan_medians(before), nan_medians(after)
    costs = np.nansum(np.abs(before - low_all[:, None]), axis=1) + np.nansum(np.abs(after - high_all[:, None]), axis=1)
    best = int(np.argmin(costs))  # the first of equal costs: the lowest cut
    c, low, high = int(cuts[best]), low_all[best], high_all[best]
    off = np.concatenate([np.abs(m[:c] - low), np.abs(m[c:] - high)]) >= rule.flat_m
    if abs(low - high) < rule.step_m or off.mean() > 0.1:
        return [mask]
    first, second = _cut(mask, int(present[c]), axis)
    return split_at_steps(first, depths, min_cells, rule, axis) + split_at_steps(second, depths, min_cells, rule, axis)


# --- articles -------------------------------------------------------------------------------------


def article_tolerance_m(extent_m: float, voxel_m: float) -> float:
    """How far a region's extent may miss a whole multiple of an article's: each edge of a map
    region is found to about a voxel, and a stacked box stands up to a centimetre askew; 3 voxels,
    or 8 % of the article's side where that is more (a region 1.5 articles high misses by half one)."""
    return max(3 * voxel_m, 0.08 * extent_m)


def _multiple(extent_m: float, size_m: float, voxel_m: float) -> int:
    """n >= 1 where extent_m is n article sizes within the tolerance, else 0."""
    n = int(round(extent_m / size_m))
    return n if n >= 1 and abs(extent_m - n * size_m) <= article_tolerance_m(size_m, voxel_m) else 0


def match_article(width_m: float, height_m: float, articles: tuple[Article, ...], voxel_m: float):
    """(article, n_x, n_z) of the article whose front face the extent is a whole multiple of, fewest
    boxes first, then the closest fit; None where none fits (the region is reported as it is)."""
    fits = []
    for article in articles:
        n_x = _multiple(width_m, article.width_m, voxel_m)
        n_z = _multiple(height_m, article.height_m, voxel_m)
        if n_x and n_z:
            miss = abs(width_m - n_x * article.width_m) / article.width_m
            miss += abs(height_m - n_z * article.height_m) / article.height_m
            fits.append((n_x * n_z, miss, article.name, article, n_x, n_z))
    if not fits:
        return None
    _, _, _, article, n_x, n_z = min(fits)
    return article, n_x, n_z


def _line_stats(mask: np.ndarray, depths: np.ndarray, axis: int):
    """Per line along axis: its median depth, whether it has cells, and its first and last cell across."""
    lines = mask if axis == 0 else mask.T
    present = lines.any(axis=1)
    first = np.where(present, lines.argmax(axis=1), -1)
    last = np.where(present, lines.shape[1] - 1 - lines[:, ::-1].argmax(axis=1), -1)
    return line_medians(mask, depths, axis), present, first, last


def _seam(stats, at: float, window: int, rule: StepRule):
    """Where to cut near line `at` (the article multiple): the line the map supports best within
    `window` lines, a depth step between the lines either side (>= rule.step_m), else a notch in the
    outline (the lines' extent across changes by 2 cells or more), else `at` itself. (line, split)."""
    medians, present, first, last = stats
    n = len(medians)
    centre = int(round(at))
    best = None
    for c in range(max(centre - window, 1), min(centre + window, n - 1) + 1):
        below, above = medians[max(c - 2, 0) : c], medians[c : c + 2]
        if np.isfinite(below).any() and np.isfinite(above).any():
            step = abs(np.nanmean(below) - np.nanmean(above))
            if step >= rule.step_m and (best is None or (best[0] == "depth" and step > best[1])):
                best = ("depth", step, c)
        if best is None or best[0] == "outline":
            notch = max(abs(int(first[c]) - int(first[c - 1])), abs(int(last[c]) - int(last[c - 1])))
            if notch >= 2 and present[c] and present[c - 1] and (best is None or notch > best[1]):
                best = ("outline", notch, c)
    if best is None:
        return centre, "article"
    return best[2], best[0]


def article_fit(mask: np.ndarray, articles: tuple[Article, ...], voxel_m: float):
    """((article, n_x, n_z), (i0, i1, k0, k1)) where the mask's bounding box is a whole multiple of an
    article's front face (match_article), else None."""
    i_cells, k_cells = np.nonzero(mask)
    if not len(i_cells) or not articles:
        return None
    i0, i1, k0, k1 = i_cells.min(), i_cells.max(), k_cells.min(), k_cells.max()
    fit = match_article((i1 - i0 + 1) * voxel_m, (k1 - k0 + 1) * voxel_m, articles, voxel_m)
    return None if fit is None else (fit, (i0, i1, k0, k1))


def split_by_article(
    mask: np.ndarray, depths: np.ndarray, articles: tuple[Article, ...], voxel_m: float, rule: StepRule
) -> list[tuple[np.ndarray, str, str]]:
    """Parts (mask, split, article) of a face whose extent is a whole multiple of an article's:
    cut into article-sized faces along the seams the map supports best (_seam), in x for boxes side
    by side, in z for stacks. A single article's extent is named, not cut; no fit: as it is."""
    fit = article_fit(mask, articles, voxel_m)
    if fit is None:
        return [(mask, "none", "")]
    (article, n_x, n_z), (i0, i1, k0, k1) = fit
    parts = [(mask, "none")]
    for axis, n, lo, hi in ((0, n_x, i0, i1), (1, n_z, k0, k1)):
        if n < 2:
            continue
        size_cells = (hi - lo + 1) / n  # the measured extent shared evenly: its error spread over the seams
        side_m = article.width_m if axis == 0 else article.height_m
        window = max(int(article_tolerance_m(side_m, voxel_m) / voxel_m), 1)
        cut_parts = []
        for part, _ in parts:
            rest, pieces, kinds = part, [], []
            stats = _line_stats(part, depths, axis)  # the lines beyond a cut are the part's own
            for m in range(1, n):
                at, kind = _seam(stats, lo + m * size_cells, window, rule)
                piece, rest = _cut(rest, at, axis)
                pieces.append(piece)
                kinds.append(kind)
            pieces.append(rest)
            # each piece says how the seam above (the last: below) it was found
            cut_parts += [(piece, kinds[min(m, n - 2)]) for m, piece in enumerate(pieces)]
        parts = cut_parts
    return [(part, split, article.name) for part, split in parts]
