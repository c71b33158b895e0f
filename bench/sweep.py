"""Sweep throughput: a stratified sample of the thesis grid on 1 and on 2 Dask workers, same run.

    python bench/sweep.py [--sample 24] [--work DIR]

The full grid (448 Assisted + 1792 KinectFusion runs on 28 full-resolution recordings) takes hours
on 2 cores at today's KinectFusion speed, so this times a sample — every n-th run of the grid's
order, so all approaches, voxel sizes, downsampling rates and iteration counts appear — and
extrapolates with each approach's measured seconds per run. Prints wall times, runs/s, the 2-worker
speed-up and the extrapolated full-grid time; writes bench/results/sweep.md.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

from shelfscan.sim.datasets import ensure_recordings
from shelfscan.sweep.grid import GRIDS, expand
from shelfscan.sweep.runner import execute, expected_cost_s
from shelfscan.sweep.store import Store


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sample", type=int, default=24, help="runs in the sample")
    parser.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "shelfscan-calibration")
    args = parser.parse_args()
    data = args.work / "thesis"
    names = ensure_recordings(data, "thesis")
    full = expand(GRIDS["thesis"], names)
    sample = full[:: max(1, len(full) // args.sample)][: args.sample]
    # compile every kernel into numba's on-disk cache first, so that no timed worker compiles
    warm = Path(tempfile.mkdtemp(prefix="sweep-bench-warm-"))
    execute([min((s for s in full if s.approach == a), key=expected_cost_s) for a in {s.approach for s in sample}],
            data, Store(warm / "r.sqlite"), workers=1, progress=False)
    results = {}
    for workers in (1, 2):
        out = Path(tempfile.mkdtemp(prefix=f"sweep-bench-{workers}-"))
        store = Store(out / "r.sqlite")
        start = time.perf_counter()
        execute(sample, data, store, dask_local=workers, progress=False)  # the sweep's own engine
        wall = time.perf_counter() - start
        rows = store.rows()
        per_approach = {}
        for row in rows:
            per_approach.setdefault(row["approach"], []).append(row["run_time_s"])
        results[workers] = (wall, rows, per_approach)
        print(f"{workers} worker(s): {len(rows)} runs in {wall:.1f} s", file=sys.stderr)
    wall1, rows1, per = results[1]
    wall2, rows2, _ = results[2]
    mean = {a: sum(v) / len(v) for a, v in per.items()}
    counts = {a: sum(s.approach == a for s in full) for a in mean}
    serial = sum(mean[a] * counts[a] for a in mean)
    speedup = wall1 / wall2
    lines = ["Sweep throughput on this machine (2 cores), `python bench/sweep.py --sample "
             f"{args.sample}`: a sample of the thesis grid, one run with 1 and one with 2 Dask workers.", "",
             "| workers | runs | wall s | runs/s |", "|---:|---:|---:|---:|",
             f"| 1 | {len(rows1)} | {wall1:.1f} | {len(rows1) / wall1:.3f} |",
             f"| 2 | {len(rows2)} | {wall2:.1f} | {len(rows2) / wall2:.3f} |", "",
             f"Speed-up of 2 workers over 1: {speedup:.2f}x.",
             "Mean seconds per run (1 worker): " + ", ".join(f"{a} {m:.1f} s" for a, m in mean.items()) + ".",
             f"Extrapolated full thesis grid ({len(full)} runs): {serial / 3600:.1f} h on 1 worker, "
             f"{serial / speedup / 3600:.1f} h on 2 (target: 45 min)."]
    text = "\n".join(lines)
    print(text)
    (Path(__file__).parent / "results" / "sweep.md").write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
