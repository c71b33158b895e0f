"""Sweep throughput: the thesis grid's runs on a sample of recordings, on 1 and on 2 Dask workers,
same run; with --full, then the whole thesis grid on 2 workers.

    python bench/sweep.py [--recordings NAME ...] [--full] [--work DIR]

The sample is every run of whole recordings (default: the ideal and realistic scans of one
arrangement, 160 runs, ~13 min here), as the sweep's queue takes a recording's runs in a row and
each worker replays them from memory: a sample of single runs from many recordings would read and
preprocess each again. What a long sweep pays once is paid before the clock starts: numba's on-disk
cache is filled, every worker loads its kernels, and the ground-truth projections the sample needs
(one per ideal recording and voxel size, shared by all runs of a store: 56 in the whole grid) are
made and timed apart. The whole grid then extrapolates as: per approach, mean seconds per run x
runs (a run's own seconds: those it shared with its group's first are counted once), plus the 56
references, divided by the 2-worker speed-up. --full measures it instead (about 55 min here): a
fresh store, the sweep's own engine, references and all, on warmed workers. Prints wall times,
runs/s, the speed-up, the full-grid time and, per voxel size, where KinectFusion's seconds went;
writes bench/results/sweep.md (sweep-full.md with --full).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

from shelfscan.files import load_yaml
from shelfscan.sim.datasets import ensure_recordings
from shelfscan.sweep.grid import GRIDS, expand
from shelfscan.sweep.runner import REFERENCE_FOLDER, execute, expected_cost_s, reference_projection, run_one
from shelfscan.sweep.store import Store

RESULTS = Path(__file__).parent / "results"


def _warm_worker(specs, dataset: str) -> None:
    """One cheap run of each approach in this worker: its kernels load from numba's cache."""
    scratch = tempfile.mkdtemp(prefix="sweep-bench-warm-")
    for spec in specs:
        run_one(spec, dataset, scratch)
    shutil.rmtree(scratch, ignore_errors=True)


def stage_seconds(store: Store) -> dict[float, dict[str, float]]:
    """Per voxel size, the KinectFusion runs' seconds in each stage (their summaries' per-frame
    timings, the frames they computed themselves, and the direct projection)."""
    stages: dict[float, dict[str, float]] = {}
    for row in store.rows():
        if row["approach"] != "kinfu" or row["status"] != "ok":
            continue
        summary = json.loads(next((store.artefacts / row["key"]).glob("*/summary.json")).read_text())
        seconds = stages.setdefault(row["param_voxel_size_m"], dict.fromkeys(STAGES, 0.0) | {"run": 0.0})
        # per_frame lists integrated frames; the shared ones (integrated, all of them) come first
        for frame in summary["per_frame"][int(row["frames_shared"] or 0) :]:
            for stage in STAGES[:-1]:
                seconds[stage] += frame.get(f"{stage}_ms", 0.0) / 1e3
        seconds["projection"] += summary["timings_ms"]["projection"] / 1e3
        seconds["run"] += row["run_time_s"] - (row["shared_s"] or 0.0)
    return stages


STAGES = ("preprocess", "track", "integrate", "raycast", "projection")


def timed_sweep(specs, data: Path, workers: int, references: Path | None, warm_specs) -> tuple[float, Store]:
    """Wall seconds of `specs` on a LocalCluster of `workers` warmed workers, and the store; it
    starts with the given references (None: the runs make their own, as a real sweep does)."""
    from distributed import Client, LocalCluster

    store = Store(Path(tempfile.mkdtemp(prefix=f"sweep-bench-{workers}-")) / "r.sqlite")
    if references is not None:
        shutil.copytree(references, store.artefacts / REFERENCE_FOLDER)
    with (
        LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None) as cluster,
        Client(cluster) as client,
    ):
        client.run(_warm_worker, warm_specs, str(data))
        start = time.perf_counter()
        execute(specs, data, store, scheduler=cluster.scheduler_address, progress=False)  # the sweep's own engine
        wall = time.perf_counter() - start
    return wall, store


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument(
        "--recordings",
        nargs="+",
        default=["ideal_left_2-boxes", "realistic_left_2-boxes"],
        help="the recordings whose runs are the sample",
    )
    parser.add_argument("--full", action="store_true", help="then the whole thesis grid on 2 workers (~55 min)")
    parser.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "shelfscan-calibration")
    args = parser.parse_args()
    data = (args.work / "thesis").resolve()
    names = ensure_recordings(data, "thesis")
    full = expand(GRIDS["thesis"], names)
    unknown = sorted(set(args.recordings) - set(names))
    if unknown:
        parser.error(f"--recordings: {', '.join(unknown)} not in the thesis dataset ({', '.join(names)})")
    sample = [s for s in full if s.recording in args.recordings]
    # warmed on a recording outside the sample: its workers' first recordings are read on the clock
    warm_specs = [
        min((s for s in full if s.approach == a and s.recording not in args.recordings), key=expected_cost_s)
        for a in sorted({s.approach for s in full})
    ]

    # numba's cache, then the sample's references, each timed
    _warm_worker(warm_specs, str(data))
    references = Path(tempfile.mkdtemp(prefix="sweep-bench-ref-")) / REFERENCE_FOLDER
    reference_s = []
    needed = {}  # one reference per arrangement, direction and voxel size
    for spec in sample:
        meta = load_yaml(data / f"{spec.recording}.yaml")
        needed.setdefault((meta["direction"], meta["arrangement"], spec.make_params().voxel_size_m), meta)
    for (_, _, voxel), meta in sorted(needed.items()):
        start = time.perf_counter()
        if reference_projection(data, meta, voxel, references) is not None:
            reference_s.append(time.perf_counter() - start)
    # one per ideal recording (each is its arrangement and direction's ground truth) and voxel size
    grid_references = sum(n.startswith("ideal_") for n in names) * len({s.make_params().voxel_size_m for s in full})

    results = {}
    for workers in (1, 2):
        wall, store = timed_sweep(sample, data, workers, references, warm_specs)
        rows = store.rows()
        if workers == 1:
            stages = stage_seconds(store)
        per_approach = {}
        for row in rows:
            # its own seconds: a run that shared frames with its group's first (run_group) counts them as
            # on its own, though they were computed once
            per_approach.setdefault(row["approach"], []).append(row["run_time_s"] - (row["shared_s"] or 0.0))
        results[workers] = (wall, rows, per_approach)
        print(f"{workers} worker(s): {len(rows)} runs in {wall:.1f} s", file=sys.stderr)
    wall1, rows1, per = results[1]
    wall2, rows2, _ = results[2]
    mean = {a: sum(v) / len(v) for a, v in per.items()}
    counts = {a: sum(s.approach == a for s in full) for a in mean}
    mean_reference = sum(reference_s) / max(1, len(reference_s))
    serial = sum(mean[a] * counts[a] for a in mean) + grid_references * mean_reference
    speedup = wall1 / wall2
    lines = [
        "Sweep throughput on this machine (2 cores), `python bench/sweep.py --recordings "
        f"{' '.join(args.recordings)}`: every thesis-grid run of these recordings, one sweep with 1 and "
        "one with 2 Dask workers (warmed workers; the sample's references made beforehand).",
        "",
        "| workers | runs | wall s | runs/s |",
        "|---:|---:|---:|---:|",
        f"| 1 | {len(rows1)} | {wall1:.1f} | {len(rows1) / wall1:.3f} |",
        f"| 2 | {len(rows2)} | {wall2:.1f} | {len(rows2) / wall2:.3f} |",
        "",
        f"Speed-up of 2 workers over 1: {speedup:.2f}x.",
        "Mean seconds per run (1 worker): "
        + ", ".join(f"{a} {m:.2f} s" for a, m in mean.items())
        + f"; a reference {mean_reference:.2f} s ({grid_references} in the grid).",
        f"Extrapolated full thesis grid ({len(full)} runs): {serial / 3600:.2f} h on 1 worker, "
        f"{serial / speedup / 60:.0f} min on 2 (target: 45 min).",
        "",
        "Where the KinectFusion runs' own seconds went (1 worker; per-frame timings of the frames each "
        "computed itself, and the direct projection):",
        "",
        "| voxel | " + " | ".join(STAGES) + " | rest | run |",
        "|---:" * (len(STAGES) + 3) + "|",
    ]
    for voxel, seconds in sorted(stages.items()):
        rest = seconds["run"] - sum(seconds[stage] for stage in STAGES)
        lines.append(
            f"| {1e3 * voxel:g} mm | "
            + " | ".join(f"{seconds[stage]:.1f}" for stage in STAGES)
            + f" | {rest:.1f} | {seconds['run']:.1f} |"
        )
    text = "\n".join(lines)
    print(text)
    (RESULTS / "sweep.md").write_text(text + "\n")

    if args.full:
        wall, store = timed_sweep(full, data, 2, None, warm_specs)
        rows = store.rows()
        failed = sum(r["status"] != "ok" for r in rows)
        text = (
            f"Whole thesis grid on this machine (2 cores), `python bench/sweep.py --full`: {len(rows)} runs "
            f"({failed} failed) on 2 warmed Dask workers, a fresh store, references made by the runs: "
            f"{wall:.0f} s = {wall / 60:.1f} min wall, {len(rows) / wall:.3f} runs/s (target: 45 min; "
            f"the sample above extrapolated {serial / speedup / 60:.0f} min)."
        )
        print(text)
        (RESULTS / "sweep-full.md").write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
