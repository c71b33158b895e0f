"""The report's pick section (not in the thesis): box detection on each run's map, scored per face
and per region, from the map alone and with the compartment's articles (evaluation/boxes.py)."""

from __future__ import annotations

import html

import numpy as np

COLUMNS = (
    ("pick_success", "pick success, faces, map alone [%]"),
    ("pick_success_articles", "pick success, faces, with articles [%]"),
    ("region_pick_success", "pick success, regions [%]"),
    ("box_recall", "recall, map alone [%]"),
    ("box_precision", "precision, map alone [%]"),
    ("box_precision_articles", "precision, with articles [%]"),
)


def mean(values):
    values = [v for v in values if v is not None and np.isfinite(v)]
    return float(np.mean(values)) if values else None


def _cell(value) -> str:
    return "<td>–</td>" if value is None else f"<td>{value * 100:.1f}</td>"


def pick_section(rows: list[dict], approaches: list[str]) -> str:
    """Pick success by approach (Assisted's update rule and the map's kind told apart), voxel size
    and downsampling, with and without articles, and how the thesis's ATE < 5 cm class predicts it."""
    rows = [r for r in rows if r.get("pick_success") is not None]
    if not rows:
        return "<p class='note'>This store has no detection scores (made before they existed).</p>"
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        params = r["params"]
        label = r["approach"] + (f" ({params['update']})" if "update" in params else "")
        label += f", {params.get('front_map', 'quantised')}"
        groups.setdefault((label, params.get("voxel_size_m"), r.get("downsample") or 1), []).append(r)
    order = {a: n for n, a in enumerate(approaches)}
    body = []
    for (approach, voxel, downsample), group in sorted(
        groups.items(),
        key=lambda kv: (order.get(kv[0][0].split(" ")[0].rstrip(","), 99), kv[0][0], kv[0][1] or 0, kv[0][2]),
    ):
        cells = "".join(_cell(mean([r.get(k) for r in group])) for k, _ in COLUMNS)
        voxel_text = f"{voxel * 1e3:g} mm" if voxel else "–"
        body.append(
            f"<tr class='pick'><th>{html.escape(approach)}</th><td>{voxel_text}</td><td>1 in {downsample}</td>"
            f"<td>{len(group)}</td>{cells}</tr>"
        )
    header = "".join(f"<th>{html.escape(title)}</th>" for _, title in COLUMNS)
    table = (
        "<table><tr><th>approach, map</th><th>voxel</th><th>downsampling</th><th>runs</th>"
        f"{header}</tr>{''.join(body)}</table>"
    )
    classes = []
    for label, test in (("ATE < 5 cm", lambda a: a < 0.05), ("ATE ≥ 5 cm", lambda a: a >= 0.05)):
        members = [r for r in rows if r["ate_true_m"] is not None and test(r["ate_true_m"])]
        if members:
            every = np.mean([r["pick_success"] >= 1.0 for r in members]) * 100
            classes.append(
                f"<tr><th>{html.escape(label)}</th><td>{len(members)}</td>"
                f"<td>{mean([r['pick_success'] for r in members]) * 100:.1f}</td><td>{every:.1f}</td>"
                f"{_cell(mean([r.get('pick_success_articles') for r in members]))}</tr>"
            )
    return (
        "<p class='note'>The reference detector (shelfscan detect) on each run's map, scored against the "
        "scene's visible box faces: a face is pickable when its pick point lies within the tolerance "
        "(10 mm) in x, z and depth. Faces: every box its own face; regions: touching faces at one depth "
        "merged. Map alone: the detector parts boxes where their fronts step (a sub-voxel step on the "
        "sub-voxel map); with articles: also where a region is a whole multiple of an article the "
        "compartment stores (– for runs scored before articles existed).</p>"
        f"{table}<h3>Does the thesis's ATE &lt; 5 cm class predict pick success?</h3>"
        "<table><tr><th>class (true ATE)</th><th>runs</th><th>mean pick success, map alone [%]</th>"
        "<th>runs picking every box [%]</th><th>mean pick success, with articles [%]</th></tr>"
        f"{''.join(classes)}</table>"
    )
