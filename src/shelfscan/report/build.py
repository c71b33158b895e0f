"""`shelfscan report`: one self-contained HTML page (its figures embedded) of a sweep store, beside the thesis.

Tables 4.1-4.9 with the thesis's rows and columns, ours next to its published numbers, plus a
column for every further approach in the store; Fig. 4.1, 4.2/4.3, 4.4 and 4.6 redrawn from our
runs, Fig. 4.7 from runs with an artificial tf drift; an automatic summary of where we agree or
disagree with the thesis's conclusions.
"""

from __future__ import annotations

import base64
import datetime
import html
import io
import json
import os
import platform
from collections import defaultdict
from pathlib import Path

import numpy as np

from shelfscan import code_version
from shelfscan.compartment import Compartment
from shelfscan.errors import InputError
from shelfscan.io.outputs import save_projection_png
from shelfscan.recon.approaches import APPROACHES
from shelfscan.report.picking import mean as _mean
from shelfscan.report.picking import pick_section
from shelfscan.sweep.runner import REFERENCE_APPROACH
from shelfscan.sweep.store import Store
from shelfscan.sweep.thesis_tables import ARRANGEMENT_ROWS, AXIS_VALUES, FIGURES, TABLES

THESIS_APPROACH = {"AA": "assisted", "KinFu": "kinfu"}
ATE_BANDS_M = tuple(FIGURES["ate_bands_m"])
THESIS_KINFU_BANDS = tuple(FIGURES["kinfu_ate_band_shares"])
THESIS_MISMATCH_MEAN, THESIS_MISMATCH_STD = FIGURES["kinfu_mismatch_mean"], FIGURES["kinfu_mismatch_std"]


def _axis_value(row: dict, axis: str):
    params = row["params"]
    if axis == "voxel":
        return round(float(params.get("voxel_size_m", np.nan)), 6)
    if axis == "iterations":
        iterations = params.get("icp_iterations")
        return list(iterations) if iterations is not None else None
    return int(row["downsample"])


def _group(row: dict) -> tuple:
    return row["recording"], row["approach"], row["params_json"], row["downsample"]


def _fmt(value, metric: str) -> str:
    if value is None or (isinstance(value, float) and not np.isfinite(value)):
        return "–"
    return f"{100 * value:.1f}%" if metric == "mismatch" else f"{value:.3f}"


SMALL_SAMPLE_RUNS = 100  # fewer runs of an approach than this: the summary says its verdicts are a smoke test's


def run_caption(row: dict) -> str:
    """A run in a few words: recording, voxel size, downsampling, and what else tells its approach's
    runs apart (Assisted's update rule, KinectFusion's ICP iterations)."""
    params = row["params"]
    parts = [row["recording"]]
    if params.get("voxel_size_m"):
        parts.append(f"{params['voxel_size_m'] * 1e3:g} mm")
    parts.append(f"1 in {row.get('downsample') or 1}")
    if "update" in params:
        parts.append(str(params["update"]))
    if row["approach"] == "kinfu" and params.get("icp_iterations"):
        parts.append("ICP " + "-".join(map(str, params["icp_iterations"])))
    return ", ".join(parts)


class Report:
    def __init__(self, db: Path | str, out_dir: Path | str) -> None:
        self.store = Store(db, create=False)
        self.out = Path(out_dir)
        self.out.mkdir(parents=True, exist_ok=True)
        ok = []
        for row in self.store.rows():
            if row["status"] == "ok":
                row["params"] = json.loads(row["params_json"])
                row["tf_drift_z_m_per_s"] = float(row.get("tf_drift_z_m_per_s") or 0.0)
                ok.append(row)
        if not ok:
            raise InputError(f"{db}: holds no successful runs to report")
        self.runs_ok = len(ok)
        self.code_versions = sorted({r.get("code_version") or "?" for r in ok})
        # the thesis's tables and figures use undisturbed tf; Fig. 4.7 takes every run of a
        # (recording, approach, parameters) group that was also run with drift
        self.rows = [r for r in ok if r["tf_drift_z_m_per_s"] == 0.0] or ok
        drifted = {_group(r) for r in ok if r["tf_drift_z_m_per_s"] != 0.0}
        self.drift_rows = [r for r in ok if _group(r) in drifted]
        present = {r["approach"] for r in self.rows}
        self.approaches = [a for a in APPROACHES if a in present] + sorted(present - set(APPROACHES))
        self.images: list[str] = []

    # --- tables ---------------------------------------------------------------------------
    def _ours(self, approach, data, arrangement, axis, value, metric):
        field = "ate_thesis_m" if metric == "ate" else "mismatch_reference"
        picked = [
            r[field]
            for r in self.rows
            if r["approach"] == approach
            and r["mode"] == data
            and (arrangement is None or r["arrangement"] == arrangement)
            and (_axis_value(r, axis) in (value, None))
        ]  # an approach without the axis: all its runs
        return _mean(picked)

    def table_html(self, number: str) -> str:
        t = TABLES[number]
        axis, metric, data = t["axis"], t["metric"], t["data"]
        values = AXIS_VALUES[axis]
        thesis_cols = t["columns"][: len(t["columns"]) // len(values)]
        label = {
            "voxel": lambda v: f"{v * 1000:g} mm",
            "iterations": lambda v: "-".join(map(str, v)),
            "downsample": lambda v: f"1 in {v}",
        }[axis]
        # the mismatch is against the reference approach's ideal projection: it has no column of its own
        approaches = self.approaches if metric == "ate" else [a for a in self.approaches if a != REFERENCE_APPROACH]
        rows = [*ARRANGEMENT_ROWS.items(), ("Average", None)]
        ours = {
            (thesis_row, n, approach): (
                _mean([self._ours(approach, data, a, axis, value, metric) for a in ARRANGEMENT_ROWS.values()])
                if arrangement is None
                else self._ours(approach, data, arrangement, axis, value, metric)
            )
            for thesis_row, arrangement in rows
            for n, value in enumerate(values)
            for approach in approaches
        }
        what = (
            "ATE (thesis definition), m" if metric == "ate" else "pixel mismatch against the ideal Assisted projection"
        )
        note = f"{what}; our {data} recordings."
        if all(v is None for v in ours.values()):
            # nothing of ours fits (no run of this data, axis or approach): the thesis's columns alone
            note += (
                f" No run in this store fits this table (it takes {data} recordings at "
                f"{', '.join(label(v) for v in values)}); the thesis's numbers only."
            )
            approaches = []
        head1 = "".join(f'<th colspan="{len(thesis_cols) + len(approaches)}">{label(v)}</th>' for v in values)
        sub = "".join(f"<th>thesis {c}</th>" for c in thesis_cols) + "".join(f"<th>ours {a}</th>" for a in approaches)
        body = []
        for thesis_row, _ in rows:
            cells = []
            for n, _value in enumerate(values):
                published = t["rows"][thesis_row][n * len(thesis_cols) : (n + 1) * len(thesis_cols)]
                cells += [f"<td class='thesis'>{_fmt(v, metric)}</td>" for v in published]
                cells += [f"<td>{_fmt(ours[thesis_row, n, a], metric)}</td>" for a in approaches]
            body.append(f"<tr><th>{thesis_row}</th>{''.join(cells)}</tr>")
        return (
            f"<h3>Table {number}: {html.escape(t['caption'])}</h3>"
            f"<p class='note'>{note}</p>"
            f"<table><tr><th rowspan='2'></th>{head1}</tr><tr>{sub * len(values)}</tr>{''.join(body)}</table>"
        )

    # --- figures --------------------------------------------------------------------------
    def _embed(self, name: str, png: bytes) -> str:
        """An <img> holding the PNG itself: the page is one file, to mail or attach to a ticket."""
        self.images.append(name)
        return f"<img src='data:image/png;base64,{base64.b64encode(png).decode()}' alt='{name}'>"

    def _figure(self, name: str, draw) -> str:
        from matplotlib.figure import Figure  # no pyplot: no process-wide backend or figure list
        from matplotlib.ticker import MaxNLocator

        fig = Figure(figsize=(7, 3.6), dpi=100, layout="constrained")
        ax = fig.subplots()
        draw(ax)
        if ax.get_ylabel() == "runs":
            ax.yaxis.set_major_locator(MaxNLocator(integer=True))  # counts of runs are whole
        buffer = io.BytesIO()
        fig.savefig(buffer, format="png")
        return self._embed(name, buffer.getvalue())

    def _projection_figure(self, name: str, row: dict, title: str) -> str | None:
        """A run's projection with axes and colour bar, drawn from its projection.npy (a sweep keeps
        bare pictures only)."""
        source = self.store.artefacts / row["key"]
        arrays = sorted(source.glob("*/projection.npy"))
        if not arrays:
            return None
        summary = json.loads((arrays[0].parent / "summary.json").read_text())
        width, depth, height = summary["compartment"]["size"]
        compartment = Compartment(summary["compartment"]["frame_id"], width, depth, height)
        buffer = io.BytesIO()
        save_projection_png(buffer, np.load(arrays[0]), compartment, title=title)
        return self._embed(name, buffer.getvalue())

    def fig_mismatch(self) -> str:
        def draw(ax):
            for approach in self.approaches:
                if approach == REFERENCE_APPROACH:
                    continue
                values = [
                    r["mismatch_reference"]
                    for r in self.rows
                    if r["approach"] == approach and r["mode"] == "ideal" and r["mismatch_reference"] is not None
                ]
                if values:
                    ax.hist(
                        np.array(values) * 100,
                        bins=20,
                        histtype="step",  # outlines: no approach's bars hide another's
                        linewidth=1.8,
                        label=f"{approach} (mean {100 * np.mean(values):.1f}%)",
                    )
            ax.axvline(
                THESIS_MISMATCH_MEAN * 100,
                color="k",
                ls="--",
                label=f"thesis KinFu mean {100 * THESIS_MISMATCH_MEAN:.2f}%",
            )
            ax.set_xlabel("pixel mismatch ratio against the ideal Assisted projection [%]")
            ax.set_ylabel("runs")
            ax.legend(fontsize=8)

        return self._figure("fig4_1_mismatch.png", draw)

    def _bands(self, approach):
        ate = np.array(
            [r["ate_thesis_m"] for r in self.rows if r["approach"] == approach and r["ate_thesis_m"] is not None]
        )
        if not len(ate):
            return None
        lo, hi = ATE_BANDS_M
        return (np.mean(ate < lo), np.mean((ate >= lo) & (ate <= hi)), np.mean(ate > hi))

    def fig_bands(self) -> str:
        def draw(ax):
            labels, shares = ["thesis KinFu"], [THESIS_KINFU_BANDS]
            for approach in self.approaches:
                bands = self._bands(approach)
                if bands:
                    labels.append(approach)
                    shares.append(bands)
            shares = np.array(shares) * 100
            left = np.zeros(len(labels))
            for n, (name, colour) in enumerate(
                zip(("ATE < 5 cm", "5-10 cm", "> 10 cm"), ("#4caf50", "#ffb300", "#e53935"))
            ):
                ax.barh(labels, shares[:, n], left=left, color=colour, label=name)
                left += shares[:, n]
            ax.set_xlabel("share of runs [%]")
            ax.legend(fontsize=8, loc="lower right")

        return self._figure("fig4_4_ate_bands.png", draw)

    def fig_ate_histograms(self) -> str:
        def draw(ax):
            every = [r["ate_thesis_m"] for r in self.rows if r["ate_thesis_m"] is not None]
            floor = 1e-5  # an ATE of 0 (ideal data) is drawn in the lowest bin
            positive = [a for a in every if a > floor] or [1e-3]
            bins = np.logspace(np.log10(min(positive)) - 0.1, np.log10(max(positive)) + 0.1, 30)
            for approach in self.approaches:
                ate = [
                    r["ate_thesis_m"] for r in self.rows if r["approach"] == approach and r["ate_thesis_m"] is not None
                ]
                if ate:
                    ax.hist(np.clip(ate, bins[0], bins[-1]), bins=bins, histtype="step", linewidth=1.8, label=approach)
            ax.set_xscale("log")
            ax.set_xlabel("ATE (thesis definition) [m]")
            ax.set_ylabel("runs")
            ax.legend(fontsize=8)

        return self._figure("fig4_6_ate_histograms.png", draw)

    def best_and_worst(self) -> str:
        parts = []
        for approach in self.approaches:
            scored = [r for r in self.rows if r["approach"] == approach and r["mismatch_reference"] is not None]
            if not scored:
                continue
            scored.sort(key=lambda r: r["mismatch_reference"])
            for which, row in (("best", scored[0]), ("worst", scored[-1])):
                name = f"fig4_{'2' if which == 'best' else '3'}_{approach}_{which}.png"
                image = self._projection_figure(name, row, f"{approach}, {which}: {row['recording']}")
                if image:
                    parts.append(
                        f"<figure>{image}<figcaption>{html.escape(run_caption(row))}, mismatch "
                        f"{100 * row['mismatch_reference']:.1f}%</figcaption></figure>"
                    )
        return "".join(parts) or "<p>No projections with a reference in this store.</p>"

    def _drift_curve(self, approach: str, field: str):
        """(rates, mean of `field` over the recordings at each rate) for one approach."""
        by_rate = defaultdict(list)
        for r in self.drift_rows:
            if r["approach"] == approach and r[field] is not None:
                by_rate[r["tf_drift_z_m_per_s"]].append(r[field])
        rates = sorted(by_rate)
        return rates, [float(np.mean(by_rate[x])) for x in rates]

    def fig_drift(self) -> str:
        """Fig. 4.7: error against the rate of an artificial upward drift injected into tf."""
        if not self.drift_rows:
            return (
                "<p>This store has no runs with an artificial tf drift. To draw Fig. 4.7, add an axis such as "
                "<code>tf_drift_z_m_per_s: [0.0, 0.02]</code> to the grid, or run the built-in "
                "<code>--grid drift</code> on the thesis data set (<code>shelfscan simulate DIR --dataset "
                "thesis</code>; it names three of its recordings).</p>"
            )
        approaches = [a for a in self.approaches if any(r["approach"] == a for r in self.drift_rows)]
        parts = []
        for field, label, name in (
            ("ate_true_m", "true ATE [mm]", "fig4_7_drift_ate.png"),
            ("mismatch_analytic", "mismatch vs analytic [%]", "fig4_7_drift_mismatch.png"),
        ):
            scale = 1e3 if field == "ate_true_m" else 100.0

            def draw(ax, field=field, label=label, scale=scale):
                for approach in approaches:
                    rates, values = self._drift_curve(approach, field)
                    ax.plot(np.array(rates) * 1e3, np.array(values) * scale, marker="o", label=approach)
                ax.set_xlabel("tf drift in z [mm/s]")
                ax.set_ylabel(label)
                ax.legend(fontsize=8)

            parts.append(self._figure(name, draw))
        rates = sorted({r["tf_drift_z_m_per_s"] for r in self.drift_rows})
        head = "".join(f"<th>{1e3 * x:g} mm/s</th>" for x in rates)
        body = []
        for approach in approaches:
            _, ate = self._drift_curve(approach, "ate_true_m")
            _, mismatch = self._drift_curve(approach, "mismatch_analytic")
            cells = "".join(f"<td>{1e3 * a:.1f} mm / {100 * m:.1f}%</td>" for a, m in zip(ate, mismatch))
            body.append(f"<tr><th>{approach}</th>{cells}</tr>")
        recordings = sorted({r["recording"] for r in self.drift_rows})
        parts.append(
            f"<p class='note'>Mean over {html.escape(', '.join(recordings))}: true ATE / mismatch against "
            f"the analytic projection.</p><table><tr><th></th>{head}</tr>{''.join(body)}</table>"
        )
        worst = max(rates)
        for approach in approaches:
            row = next(
                (r for r in self.drift_rows if r["approach"] == approach and r["tf_drift_z_m_per_s"] == worst), None
            )
            image = row and self._projection_figure(
                f"fig4_7_{approach}_drift.png", row, f"{approach}, {1e3 * worst:g} mm/s drift: {row['recording']}"
            )
            if image:
                parts.append(
                    f"<figure>{image}<figcaption>{html.escape(approach)} at {1e3 * worst:g} mm/s drift: "
                    f"{html.escape(row['recording'])}</figcaption></figure>"
                )
        return "".join(parts)

    def _drift_sentence(self) -> str:
        if not self.drift_rows:
            return "Fig. 4.7 (artificial tf drift) needs a drift axis in the grid, which this store does not have."
        words = []
        for approach in self.approaches:
            rates, ate = self._drift_curve(approach, "ate_true_m")
            if len(rates) > 1:
                words.append(f"{approach} {1e3 * ate[0]:.1f} → {1e3 * ate[-1]:.1f} mm")
        return (
            f"Fig. 4.7: the thesis saw the Assisted error grow without bound with tf drift while KinectFusion "
            f"stayed unaffected; here, true ATE from no drift to "
            f"{1e3 * max(r['tf_drift_z_m_per_s'] for r in self.drift_rows):g} "
            f"mm/s: {', '.join(words)}."
        )

    # --- summary ----------------------------------------------------------------------------
    def summary(self) -> str:
        points = []
        by = defaultdict(list)
        for r in self.rows:
            if r["ate_thesis_m"] is not None:
                by[r["approach"]].append(r["ate_thesis_m"])
        if "assisted" in by and "kinfu" in by:
            ratio = np.median(by["kinfu"]) / max(np.median(by["assisted"]), 1e-9)
            agree = "agrees" if ratio >= 10 else "disagrees"
            runs = min(len(by["kinfu"]), len(by["assisted"]))
            caveat = (
                f" (from only {len(by['kinfu'])} KinectFusion and {len(by['assisted'])} Assisted runs: a smoke "
                "test, not a verdict; the thesis's grid has 1792 and 448)"
                if runs < SMALL_SAMPLE_RUNS
                else ""
            )
            points.append(
                f"The thesis found the Assisted ATE below KinectFusion's by one to two orders of magnitude; "
                f"here the median KinectFusion ATE is {ratio:.1f}× the Assisted one — this {agree}{caveat}."
            )
        if "kinfu" in by:
            bands = self._bands("kinfu")
            points.append(f"Usable KinectFusion runs (ATE < 5 cm): thesis 7.1 %, here {100 * bands[0]:.1f} %.")
        mismatch = [
            r["mismatch_reference"]
            for r in self.rows
            if r["approach"] == "kinfu" and r["mode"] == "ideal" and r["mismatch_reference"] is not None
        ]
        if mismatch:
            points.append(
                f"KinectFusion mismatch against the ideal Assisted projection: thesis "
                f"{100 * THESIS_MISMATCH_MEAN:.2f} % ± {100 * THESIS_MISMATCH_STD:.1f} %, "
                f"here {100 * np.mean(mismatch):.1f} % ± {100 * np.std(mismatch):.1f} %."
            )

        def realistic(name):
            return [
                r["ate_true_m"]
                for r in self.rows
                if r["approach"] == name and r["mode"] == "realistic" and r["ate_true_m"] is not None
            ]

        for approach in self.approaches:
            if approach in ("assisted", "kinfu") or "assisted" not in by:
                continue
            if realistic(approach) and realistic("assisted"):
                points.append(
                    f"{approach}: mean true ATE on realistic recordings {1e3 * np.mean(realistic(approach)):.2f} mm "
                    f"against Assisted's {1e3 * np.mean(realistic('assisted')):.2f} mm."
                )
        points.append(self._drift_sentence())
        return "<ul>" + "".join(f"<li>{html.escape(p)}</li>" for p in points) + "</ul>"

    def build(self) -> Path:
        sections = [f"<h2>Summary</h2>{self.summary()}", "<h2>Trajectory error (Tables 4.1–4.6)</h2>"]
        sections += [self.table_html(n) for n in ("4.1", "4.2", "4.3", "4.4", "4.5", "4.6")]
        sections += ["<h2>Pixel mismatch (Tables 4.7–4.9, Fig. 4.1)</h2>"]
        sections += [self.table_html(n) for n in ("4.7", "4.8", "4.9")]
        sections += [
            self.fig_mismatch(),
            "<h2>Best and worst projections (Fig. 4.2, 4.3)</h2>",
            self.best_and_worst(),
            "<h2>Quality classes (Fig. 4.4) and ATE histograms (Fig. 4.6)</h2>",
            self.fig_bands(),
            self.fig_ate_histograms(),
            "<h2>Artificial tf drift (Fig. 4.7)</h2>",
            self.fig_drift(),
            "<h2>Box detection and pick success (not in the thesis)</h2>",
            pick_section(self.rows, self.approaches),
        ]
        counts = ", ".join(f"{sum(r['approach'] == a for r in self.rows)} {a}" for a in self.approaches)
        drifted = sum(r["tf_drift_z_m_per_s"] != 0.0 for r in self.drift_rows)
        drift_words = f", {drifted} with an artificial tf drift for Fig. 4.7" if drifted else ""
        made = (
            f"Made {datetime.datetime.now().astimezone():%Y-%m-%d %H:%M %Z} by shelfscan {code_version()} "
            f"(<code>shelfscan report {html.escape(str(self.store.path))} --out {html.escape(str(self.out))}</code>) "
            f"on {html.escape(platform.node())} ({platform.machine()}, {os.cpu_count()} cores, Python "
            f"{platform.python_version()}); the runs were made by "
            f"{html.escape(', '.join(self.code_versions))}."
        )
        page = f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>shelfscan report</title>
<style>body{{font-family:sans-serif;max-width:1200px;margin:2em auto}}
table{{border-collapse:collapse;font-size:12px;margin-bottom:1em}}
td,th{{border:1px solid #ccc;padding:2px 5px;text-align:right}} td.thesis{{color:#777}}
.note{{color:#555;font-size:12px}}
img{{max-width:100%}} figure{{display:inline-block;width:48%;margin:0}}</style></head>
<body data-images="{len(self.images)}"><h1>shelfscan results beside the thesis's chapter 4</h1>
<p>{self.runs_ok} successful runs in <code>{html.escape(str(self.store.path))}</code>: {len(self.rows)} with
undisturbed tf ({counts}) for the tables and Fig. 4.1–4.6{drift_words}.
Grey columns are the thesis's published numbers; ours beside them.</p>
<p class="note">{made}</p>
{"".join(sections)}
<script>window.addEventListener('load', () => {{
  const imgs = [...document.images];
  document.body.dataset.imagesLoaded = imgs.filter(i => i.complete && i.naturalWidth > 0).length;
}});</script></body></html>"""
        index = self.out / "index.html"
        index.write_text(page)
        return index


def build_report(db: Path | str, out_dir: Path | str) -> Path:
    return Report(db, out_dir).build()
